"""``meshup-nb keyframes --field``: one blend field run J(w) over the simplex instead of one run per
keyframe, resumable from the checkpoint in --out like ``deform``, then exported with its samples
(field file, GLB morph targets on the --grid, GIF/MP4 along a closed path through the corners)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from meshup_nb.cli.concept_inputs import check_concept_args
from meshup_nb.cli.options import CLIError, config_from_args
from meshup_nb.cli.output import check_output, output_folder

# the --field default for --grid: samples of a field cost one solve each, so the morph targets can
# be denser than a keyframe grid (density 4: the keyframe comparison)
FIELD_GRID = 4
# the degree --field trains when neither --degree nor --set field.degree names one (FieldConfig's
# starting value for a field; bench blendfield measures it)
FIELD_DEGREE = 3
SAMPLES_NAME = "blend_field"  # export_field_samples' files: blend_field.safetensors, .glb, _path.gif


def refuse_grid_only(args) -> None:
    """CLIError for the --field options given to a keyframe grid run."""
    given = [flag for flag, value in (("--degree", args.degree), ("--weights", args.weights),
                                      ("--control", args.control)) if value]
    if given:
        raise CLIError(f"{', '.join(given)} belong to --field runs (one blend field over the simplex); a keyframe "
                       f"grid runs each keyframe at its own grid weights: add --field, or drop {', '.join(given)}")


def _field_degree_set(args) -> bool:
    return any(item.partition("=")[0].strip() == "field.degree" for item in args.set or [])


def check_field_args(args) -> None:
    """Every --field option checked against the others before the model loads: options with no
    meaning for one run, the degree, --weights on the field's simplex. Appends the degree to --set,
    where the Deformer's config reads it."""
    from meshup_nb.blendfield import BlendFieldError, check_weights

    if args.scheduler:
        raise CLIError(f"--scheduler {args.scheduler} spreads keyframes over a Dask cluster; a --field run is one "
                       f"optimisation in this process: drop --scheduler (or drop --field for a keyframe grid)")
    check_concept_args(args)
    if len(args.concepts) < 2:
        raise CLIError("a blend field needs at least two concepts (--concept, --image-concept, --mesh-concept)")
    config = config_from_args(args)  # a bad --set fails here, before the model loads
    if _field_degree_set(args):
        if args.degree is not None and args.degree != config.field.degree:
            raise CLIError(f"--degree {args.degree} and --set field.degree={config.field.degree} disagree; give the "
                           f"degree once")
        if not config.field.is_field:
            raise CLIError(f"--field trains a field of degree >= 1, got --set field.degree={config.field.degree}; "
                           f"drop it (default {FIELD_DEGREE}) or give --degree D")
    else:
        degree = FIELD_DEGREE if args.degree is None else args.degree
        if degree < 1:
            raise CLIError(f"--degree {degree}: a blend field's degree in w must be >= 1 (1 interpolates the corners "
                           f"linearly; default {FIELD_DEGREE})")
        args.set = [*(args.set or []), f"field.degree={degree}"]
        config = config_from_args(args)
    n = len(args.concepts)
    if args.weights is not None:
        if len(args.weights) != n:
            raise CLIError(f"got {len(args.weights)} --weights {args.weights} for {n} concept(s); give one weight per "
                           f"concept (the field's default weights)")
        try:
            check_weights(args.weights, n, full=config.field.domain(n))
        except BlendFieldError as exc:
            raise CLIError(f"--weights: {exc}") from exc


def _outputs(out: Path, mp4: bool) -> dict[str, Path]:
    names = {"field": f"{SAMPLES_NAME}.safetensors", "glb": f"{SAMPLES_NAME}.glb", "gif": f"{SAMPLES_NAME}_path.gif",
             "metrics": "metrics.json", "config": "config.json"}
    if mp4:
        names["mp4"] = f"{SAMPLES_NAME}_path.mp4"
    return {what: out / name for what, name in names.items()}


def _export(args, deformer, out: Path) -> dict[str, Path]:
    """The field and its samples (export_field_samples), metrics.json (the run's, with the field's
    shape and file size) and config.json (``Deformer.describe``)."""
    from meshup_nb.field_export import export_field_samples
    from meshup_nb.fileio import atomic_write_text

    field = deformer.blend_field()
    try:
        paths = export_field_samples(field, out, density=args.grid, name=SAMPLES_NAME, gif=True, mp4=args.mp4)
    except (ValueError, RuntimeError) as exc:
        raise CLIError(str(exc)) from exc
    files = _outputs(out, args.mp4)
    metrics = dict(deformer.metrics(), field=dict(
        degree=field.field.degree, control_sets=field.field.n_controls, grid=args.grid,
        morph_targets=_morph_count(field, args.grid), file_mb=round(paths["field"].stat().st_size / 1e6, 4)))
    paths["metrics"] = atomic_write_text(files["metrics"], json.dumps(metrics, indent=2) + "\n")
    paths["config"] = atomic_write_text(files["config"], json.dumps(deformer.describe(out), indent=2, default=str) + "\n")
    return paths


def _morph_count(field, grid: int) -> int:
    from meshup_nb.keyframes import simplex_grid_size

    return simplex_grid_size(field.n_concepts, grid, full=field.field.full)


def cmd_field(args: argparse.Namespace) -> int:
    import torch

    from meshup_nb.cli.deform import locked_run, run_until_done

    out = output_folder(args.out)
    check_field_args(args)
    check_output(out, args.overwrite, resume=args.resume)
    if args.threads:
        torch.set_num_threads(args.threads)
    with locked_run(args, out, lambda d: _outputs(out, args.mp4).values()) as deformer:
        print(f"{deformer} on model {deformer.denoiser.name}: one blend field over {len(deformer.concepts)} concepts "
              f"instead of a run per keyframe")
        if not run_until_done(args, deformer, out):
            return 130
        paths = _export(args, deformer, out)
    for what, path in paths.items():
        print(f"{what:>8}: {path}")
    print(f"checkpoint: {deformer.checkpoint_path}")
    return 0
