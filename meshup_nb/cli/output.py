"""--out: which folders a command may write into, and marking the ones it wrote."""
from __future__ import annotations

from pathlib import Path

from meshup_nb.cli.options import CLIError
from meshup_nb.fileio import OWNER_MARK  # marks folders meshup-nb wrote, so reruns may replace them


def output_folder(value: str) -> Path:
    """--out as a folder; an empty or blank value is refused: it would mean the current folder,
    whose files --overwrite then replaces."""
    if not value.strip():
        raise CLIError(f"--out {value!r} names no folder; give one (e.g. --out runs/cube), or --out . to write "
                       f"into the current folder")
    return Path(value)


def check_output(out: Path, overwrite: bool, resume: bool) -> None:
    """Refuse a folder holding someone else's files unless --overwrite, and an --out below a file."""
    from meshup_nb.fileio import foreign_entries

    for parent in [out, *out.parents]:
        if parent.exists() and not parent.is_dir():
            raise CLIError(f"--out {out}: {parent} exists and is not a folder; choose another --out")
        if parent.exists():
            break
    if foreign_entries(out):
        ours = (out / OWNER_MARK).is_file()
        if not (ours and resume) and not overwrite:
            owner = "an earlier meshup-nb run" if ours else "files meshup-nb did not write"
            raise CLIError(
                f"--out {out} already holds {owner}; pass --resume to continue that run, --overwrite to "
                f"replace it, or choose another folder"
            )


def prepare_output(out: Path, overwrite: bool, resume: bool) -> None:
    """``check_output``, then create the folder and mark it as this command's."""
    from meshup_nb.fileio import mark_own

    check_output(out, overwrite, resume)
    out.mkdir(parents=True, exist_ok=True)
    mark_own(out)
