"""``meshup-nb deform``: one deformation run, resumable from the checkpoint in --out."""
from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path

from meshup_nb.cli.concept_inputs import check_concept_args, concepts_from_args, named, source_lora
from meshup_nb.cli.options import CLIError, config_from_args, load_model, precision
from meshup_nb.cli.output import check_output, output_folder, prepare_output
from meshup_nb.cli.sources import load_source, parse_control, parse_weight_maps


def _describe_concepts(concepts) -> list[str]:
    return [c.prompt if c.kind == "text" else f"{c.kind} concept {c.name!r}" for c in concepts]


def _check_resumed(args, deformer, checkpoint: Path, config, weights, control, maps) -> None:
    """CLIError naming each setting in which this command differs from the run it resumes."""
    from meshup_nb import checkpoint as checkpoint_io
    from meshup_nb.painted import maps_mismatch, run_weights

    asked = [c if kind == "text" else f"{kind} concept {named(c, '--' + kind + '-concept')[0]!r}"
             for kind, c in args.concepts]
    diffs = [] if asked == _describe_concepts(deformer.concepts) else [
        f"concepts: {asked} (checkpoint: {_describe_concepts(deformer.concepts)})"]
    n = len(deformer.concepts)
    if maps is not None and len(asked) == n:
        weights, painted = run_weights(None, maps, deformer.mesh.n_vertices, n)  # constant maps: their numbers
    else:
        weights, painted = weights if weights is not None else [1.0 / len(asked)] * len(asked), None
    if painted is not None or deformer.weight_maps is not None:
        # a painted run's weights are its maps' means: the maps say it all
        weights = None
        mismatch = maps_mismatch(painted, deformer.weight_maps, deformer.weights, deformer.mesh.n_vertices)
        diffs += [mismatch] if mismatch else []
    diffs += checkpoint_io.differences(deformer, weights=weights, config=config, control=control)
    if diffs:
        raise CLIError(f"--resume: this command differs from the run checkpointed in {checkpoint}: "
                       + "; ".join(diffs) + ". Repeat the original arguments to resume it, or start a new run "
                       "(another --out, or --overwrite)")


def checked_inputs(args):
    """(source, weights, control, weight maps) of the command, each checked before the model loads."""
    source = load_source(args.source)
    config_from_args(args)  # a bad --set fails before the model loads
    if not args.concepts:
        raise CLIError("give at least one --concept, --image-concept or --mesh-concept")
    weights = args.weights
    if weights is not None and len(weights) != len(args.concepts):
        raise CLIError(f"got {len(weights)} --weights {weights} for {len(args.concepts)} concept(s); give one weight "
                       f"per concept")
    control = parse_control(args.control, len(args.concepts), source, args.control_numbering)
    maps = parse_weight_maps(args.weight_map, len(args.concepts), source, weights, args.normalize_maps)
    return source, weights, control, maps


def build_deformer(args, out: Path):
    from meshup_nb.deform import CheckpointError, Deformer

    checkpoint = out / "checkpoint.pt"
    source, weights, control, maps = checked_inputs(args)
    denoiser, device, _ = load_model(args)
    config = config_from_args(args, denoiser)
    adapter = source_lora(args, denoiser, out, source)
    if args.resume and checkpoint.is_file():
        try:
            deformer = Deformer.resume(checkpoint, source=source, denoiser=denoiser, source_lora=adapter, device=device)
        except CheckpointError as exc:
            raise CLIError(str(exc)) from exc
        _check_resumed(args, deformer, checkpoint, config, weights, control, maps)
        return deformer
    concepts = concepts_from_args(args, denoiser, out)
    try:
        return Deformer(source, concepts, weights if maps is None else None, control=control, weight_maps=maps,
                        denoiser=denoiser, config=config, checkpoint=checkpoint, source_lora=adapter, device=device)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from exc


@contextlib.contextmanager
def locked_run(args: argparse.Namespace, out: Path, outputs: Callable) -> Iterator:
    """The run's Deformer, with ``out`` locked and prepared: for text concepts every input is checked
    (by building the Deformer) before anything is written; learned ones are cached in ``out``, so
    their inputs are checked first and the Deformer is built inside. ``outputs(deformer)`` are the
    paths the command will write, refused where one is the source file."""
    from meshup_nb.export import check_not_source
    from meshup_nb.fileio import locked_folder

    learned = any(kind != "text" for kind, _ in args.concepts or []) or getattr(args, "source_lora", None)
    deformer = None if learned or args.resume else build_deformer(args, out)
    if deformer is None:
        checked_inputs(args)  # nothing is written for a bad input
    with locked_folder(out):
        prepare_output(out, args.overwrite, resume=args.resume)
        if deformer is None:
            deformer = build_deformer(args, out)
        try:
            check_not_source(outputs(deformer), deformer.source.source)
        except ValueError as exc:
            raise CLIError(str(exc)) from exc
        yield deformer


def run_until_done(args: argparse.Namespace, deformer, out: Path) -> bool:
    """Print the dtype line and run to the end; False (with the resume hint printed) on Ctrl-C."""
    print(precision(deformer.denoiser, args.dtype))
    deformer.run(progress=not args.no_progress)
    if deformer.interrupted:
        print(f"interrupted at step {deformer.step_count}; rerun the same command with --resume to continue "
              f"(checkpoint in {out})")
        return False
    return True


def cmd_deform(args: argparse.Namespace) -> int:
    from meshup_nb.export import output_paths

    out = output_folder(args.out)
    check_concept_args(args)
    check_output(out, args.overwrite, resume=args.resume)
    with locked_run(args, out, lambda d: output_paths(d, out).values()) as deformer:
        print(f"{deformer} on model {deformer.denoiser.name}")
        if args.weight_map:
            print(f"weight maps: {', '.join(args.weight_map)}"
                  + ("" if deformer.weight_maps is not None else " (one value each throughout: the scalar-weight run)"))
        if not run_until_done(args, deformer, out):
            return 130
        paths = deformer.export(out)
    for what, path in paths.items():
        print(f"{what:>15}: {path}")
    return 0
