"""Atomic file writes: a reader (a resumed run, a Dask worker, a notebook) sees the old file or the
new one, never half of one. Write to a temporary file beside the target, then rename it over the
target in one step (``os.replace``, atomic on POSIX and Windows within one file system).

    with atomic_path(out / "weights.safetensors") as tmp:
        save_file(tensors, str(tmp))

This module imports nothing from the package, so every layer may use it.
"""
from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["FolderInUseError", "atomic_path", "atomic_write_text", "atomic_write_bytes", "locked_folder", "read_safetensors",
           "OWNER_MARK", "foreign_entries", "mark_own"]


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that append one, like
    ``np.save``, keep the name); when the block ends without error it replaces ``path``, otherwise
    it is removed and ``path`` is untouched. Creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def read_safetensors(path: str | os.PathLike, file_format: str, version: str | tuple[str, ...],
                     what: str) -> tuple[dict, dict[str, str]]:
    """(tensors, metadata) of a meshup_nb safetensors file whose metadata names ``file_format`` and
    ``version`` (or one of several readable versions); FileNotFoundError / ValueError name the file
    and what is wrong (``what``: "embedding")."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} file at {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{path} is not a readable safetensors file ({exc}); was it truncated?") from exc
    if meta.get("format") != file_format:
        raise ValueError(f"{path} is not a meshup_nb {what} file (format {meta.get('format')!r}, "
                         f"expected {file_format!r})")
    versions = (version,) if isinstance(version, str) else tuple(version)
    if meta.get("version") not in versions:
        raise ValueError(f"{path} has {what} file version {meta.get('version')!r}; this meshup_nb reads "
                         f"{', '.join(versions)}")
    return tensors, meta


class FolderInUseError(RuntimeError):
    """Another live process holds the folder's lock; the message names its pid."""


LOCK_NAME = ".meshup_nb.lock"


@contextmanager
def locked_folder(folder: str | os.PathLike, what: str = "meshup-nb run") -> Iterator[Path]:
    """Hold ``folder/.meshup_nb.lock`` (holding this process's pid) for the block, so two runs
    never write into one folder. A lock whose pid is no longer alive (a killed run) is taken over;
    a live one raises FolderInUseError "in use by another meshup-nb run (pid N)"."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_NAME
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0  # unreadable or half-written: no live holder can be named
            if pid and pid != os.getpid() and _alive(pid):
                raise FolderInUseError(f"{folder} is in use by another {what} (pid {pid}); wait for it to finish, "
                                       f"stop it, or choose another folder") from None
            lock.unlink(missing_ok=True)  # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()}\n")
        break
    else:
        raise FolderInUseError(f"could not take the lock {lock}; another run keeps recreating it")
    try:
        yield lock
    finally:
        lock.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    except OverflowError:
        return False
    return True


# ---- folders meshup_nb owns ---------------------------------------------------------------------
OWNER_MARK = ".meshup_nb_output"  # marks folders meshup_nb wrote, so a rerun or re-export may replace them


def foreign_entries(folder: str | os.PathLike) -> list[Path]:
    """What ``folder`` holds besides meshup_nb's owner mark and lock (empty when it does not exist)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.name not in (OWNER_MARK, LOCK_NAME))


def mark_own(folder: str | os.PathLike) -> None:
    """Mark ``folder`` as written by meshup_nb (see OWNER_MARK)."""
    (Path(folder) / OWNER_MARK).write_text("written by meshup-nb\n")
