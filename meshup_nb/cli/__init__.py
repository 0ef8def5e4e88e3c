"""The `meshup-nb` command: demo, deform, keyframes, bench.

One module per job: ``parser`` (the grammar), ``options`` (what the shared flags mean),
``sources`` (the source mesh and --control files), ``concept_inputs`` (concepts and the cache of
learned ones), ``output`` (which --out folders may be written), and one per command."""
from __future__ import annotations

import sys

from meshup_nb.cli.concept_inputs import cached_artifact
from meshup_nb.cli.options import CLIError, config_from_args
from meshup_nb.cli.output import check_output, output_folder, prepare_output
from meshup_nb.cli.parser import attach_negative_control, build_parser
from meshup_nb.cli.sources import parse_control, read_ids
from meshup_nb.fileio import OWNER_MARK

__all__ = ["main", "build_parser", "CLIError", "OWNER_MARK", "output_folder", "check_output", "prepare_output"]

# the names these had when the command was one module, which tests and notebooks import
_cached_artifact, _config_from_args, _parse_control, _read_ids = cached_artifact, config_from_args, parse_control, read_ids


def main(argv: list[str] | None = None) -> int:
    from meshup_nb.checkpoint import CheckpointError
    from meshup_nb.concepts import ConceptArtifactError
    from meshup_nb.fileio import FolderInUseError

    parser = build_parser()
    args = parser.parse_args(attach_negative_control(sys.argv[1:] if argv is None else list(argv)))
    try:
        return args.func(args)
    except (CLIError, FolderInUseError, CheckpointError, ConceptArtifactError) as exc:
        print(f"meshup-nb {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a read-only folder, a full disk: the file and the reason, not a traceback
        print(f"meshup-nb {args.command}: error: {exc}; check that the output folder is writable and the disk "
              f"has space", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"meshup-nb {args.command}: interrupted; rerun the same command (with --resume for deform and "
              f"keyframes --field) to resume", file=sys.stderr)
        return 130
