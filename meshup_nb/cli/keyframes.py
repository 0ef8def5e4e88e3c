"""``meshup-nb keyframes``: a grid of keyframes over the blend simplex, run (on a Dask cluster or
local workers), recorded in a manifest so a rerun resumes, and exported; with --field, one blend
field run instead (cli.field)."""
from __future__ import annotations

import argparse

from meshup_nb.cli.concept_inputs import check_concept_args, concepts_from_args
from meshup_nb.cli.field import FIELD_GRID, cmd_field, refuse_grid_only
from meshup_nb.cli.options import CLIError, config_from_args, load_model, model_name, precision
from meshup_nb.cli.output import check_output, output_folder, prepare_output
from meshup_nb.cli.sources import load_source

# each keyframe is a whole deformation run (minutes on the bundled model): a grid past this is a
# typo, and enumerating it would hang before anything is printed
MAX_KEYFRAMES = 1000


def _check_grid(args) -> None:
    from meshup_nb.keyframes import simplex_grid_size

    if len(args.concepts) < 2:
        raise CLIError("a blend space needs at least two concepts (--concept, --image-concept, --mesh-concept)")
    check_concept_args(args)
    if args.grid < 1:
        raise CLIError(f"--grid must be >= 1 (divisions of each simplex edge), got {args.grid}")
    n = len(args.concepts)
    count = simplex_grid_size(n, args.grid)
    if count > MAX_KEYFRAMES:
        largest = max((g for g in range(1, MAX_KEYFRAMES) if simplex_grid_size(n, g) <= MAX_KEYFRAMES), default=0)
        what = "morph targets sampled from the field" if args.field else "keyframes, each a full deformation run"
        raise CLIError(f"--grid {args.grid} means {count} {what} for {n} concepts; "
                       f"at most {MAX_KEYFRAMES} are allowed: "
                       + (f"use --grid {largest} or less" if largest else "use fewer concepts"))


def cmd_keyframes(args: argparse.Namespace) -> int:
    from meshup_nb.concepts import check_prompt
    from meshup_nb.fileio import locked_folder
    from meshup_nb.keyframes import KeyframeSet, simplex_grid
    from meshup_nb.names import shorten
    from meshup_nb.registry import dtype_name

    if args.grid is None:
        args.grid = FIELD_GRID if args.field else 2
    _check_grid(args)
    if args.field:
        return cmd_field(args)
    refuse_grid_only(args)
    out = output_folder(args.out)
    check_output(out, args.overwrite, resume=True)
    source = load_source(args.source)
    weights = simplex_grid(len(args.concepts), args.grid)
    config_from_args(args)  # a bad --set fails before the model loads
    denoiser, device, dtype = load_model(args)
    config = config_from_args(args, denoiser)
    for kind, concept in args.concepts:
        if kind == "text":  # an unknown word fails here, before the folder and manifest exist
            try:
                check_prompt(denoiser, concept)
            except ValueError as exc:
                raise CLIError(f"--concept {shorten(concept)}: {exc}") from exc
    printed_precision = precision(denoiser, args.dtype)  # each worker loads the model as the CLI resolved it

    def keyframe_set() -> KeyframeSet:
        # learned concepts are cached in --out/concepts; the manifest records them by file
        concepts = concepts_from_args(args, denoiser, out)
        try:
            keyframes = KeyframeSet(source, concepts, weights, out, config=config, denoiser=model_name(args.model),
                                    device=str(device), dtype=dtype_name(dtype))
            keyframes.manifest(denoiser=denoiser)  # refuses another run's folder before anything is written
        except ValueError as exc:
            raise CLIError(str(exc)) from exc
        return keyframes

    learned = any(kind != "text" for kind, _ in args.concepts)
    keyframes = None if learned else keyframe_set()
    with locked_folder(out):
        prepare_output(out, args.overwrite, resume=True)
        if keyframes is None:
            keyframes = keyframe_set()
        denoiser = None  # each keyframe loads the model in its own worker
        print(f"--grid {args.grid} over {len(args.concepts)} concepts: {len(weights)} keyframes, "
              f"{len(keyframes.pending())} to run, in {out}")
        print(printed_precision)
        return _run_and_export(args, keyframes, len(weights))


def _run_and_export(args, keyframes, total: int) -> int:
    """Run the pending keyframes (on --scheduler's cluster, else local workers), then export them; 130
    when interrupted, the finished ones recorded."""
    executor = None
    if args.scheduler:
        from dask.distributed import Client

        executor = Client(args.scheduler)
    try:
        keyframes.run(executor, threads=args.threads, progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"interrupted; {total - len(keyframes.pending())} of {total} keyframes are done and recorded in "
              f"{keyframes.manifest_path}; rerun the same command to resume")
        return 130
    try:
        paths = keyframes.export(keyframes.folder, mp4=args.mp4)
    except (ValueError, RuntimeError) as exc:
        raise CLIError(str(exc)) from exc
    for what in ("glb", "gif", "mp4"):
        if what in paths:
            print(f"{what:>5}: {paths[what]}")
    print(f"manifest: {keyframes.manifest_path}")
    return 0
