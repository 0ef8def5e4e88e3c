"""The `meshup-nb` command: demo, deform, keyframes, bench."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from meshup_nb.mesh import Mesh

MODEL_ALIASES = {"tiny": "tiny", "if": "if-xl", "sd": "sd-1.5"}
OWNER_MARK = ".meshup_nb_output"  # marks folders this command wrote, so reruns may replace them


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def _load_source(spec: str):
    from meshup_nb.mesh import Mesh, MeshError, icosphere

    if spec.startswith("icosphere"):
        _, _, level = spec.partition(":")
        try:
            return icosphere(int(level) if level else 4)
        except MeshError as exc:  # a level out of range
            raise CLIError(f"bad built-in source {spec!r}: {exc}") from exc
        except ValueError as exc:
            raise CLIError(f"bad built-in source {spec!r}: use icosphere or icosphere:LEVEL (e.g. icosphere:3)") from exc
    try:
        return Mesh.load(spec)
    except MeshError as exc:
        raise CLIError(str(exc)) from exc


def _read_ids(path: str, source: Mesh, default_numbering: str) -> np.ndarray:
    """Geometry (welded) vertex ids from a control file, mapped from the file's own numbering when
    the file says so or states nothing and ``default_numbering`` is "file"."""
    from meshup_nb.concepts import read_control_file

    try:
        ids, numbering = read_control_file(path)
    except (FileNotFoundError, ValueError) as exc:
        raise CLIError(f"control vertex file: {exc}") from exc
    if ids.size == 0:
        raise CLIError(f"control vertex file {path} holds no vertex ids")
    numbering = numbering or default_numbering
    n = len(source.index_map) if numbering == "file" else source.n_vertices
    bad = ids[(ids < 0) | (ids >= n)]
    if bad.size:
        raise CLIError(f"control vertex file {path}: {numbering}-numbered ids {bad[:5].tolist()} are out of range "
                       f"for {n} vertices (valid 0..{n - 1})"
                       + (" (--control-numbering geometry reads welded ids)" if numbering == "file" else ""))
    return np.unique(source.to_geometry_ids(ids)) if numbering == "file" else ids


def _parse_control(items: list[str], n_concepts: int, source: Mesh,
                   default_numbering: str = "file") -> dict[int, np.ndarray]:
    control = {}
    for item in items or []:
        index, sep, path = item.partition(":")
        if not sep or not index.isdigit():
            raise CLIError(f"--control takes CONCEPT_INDEX:FILE (e.g. 0:head_ids.txt), got {item!r}")
        if int(index) >= n_concepts:
            raise CLIError(f"--control {item!r}: concept index {index} out of range for {n_concepts} concept(s)")
        control[int(index)] = _read_ids(path, source, default_numbering)
    return control


def prepare_output(out: Path, overwrite: bool, resume: bool) -> None:
    """Refuse to write into a folder holding someone else's files unless --overwrite."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(p.name != OWNER_MARK for p in out.iterdir()):
        ours = (out / OWNER_MARK).is_file()
        if not (ours and resume) and not overwrite:
            owner = "an earlier meshup-nb run" if ours else "files meshup-nb did not write"
            raise CLIError(
                f"--out {out} already holds {owner}; pass --resume to continue that run, --overwrite to "
                f"replace it, or choose another folder"
            )
    out.mkdir(parents=True, exist_ok=True)
    (out / OWNER_MARK).write_text("written by meshup-nb\n")


def _config_from_args(args):
    """DeformConfig from --iters, --seed and each --set PATH=VALUE, in order. PATH is any dotted
    path through the config tree (guidance.max_batch, roi.threshold, camera.elevation, ...); VALUE
    is parsed as JSON when it is JSON (numbers, [lists], {objects}, null, true), else taken as a
    string, and checked against the field's type."""
    from meshup_nb.config import ConfigError, replace_path
    from meshup_nb.deform_config import LEGACY_PATHS, DeformConfig

    try:
        config = DeformConfig(iterations=args.iters, seed=args.seed)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    for item in getattr(args, "set", None) or []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CLIError(f"--set {item!r}: expected PATH=VALUE, e.g. --set guidance.guidance_scale=20")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        try:
            if key in LEGACY_PATHS or key == "t_range":  # the flat names from before the sections
                config = DeformConfig.apply_legacy(config, key, value)
            else:
                config = replace_path(config, key, value)
        except ConfigError as exc:
            raise CLIError(f"--set {exc}") from exc
    return config


def _build_deformer(args, out: Path):
    from meshup_nb.deform import CheckpointError, Deformer

    checkpoint = out / "checkpoint.pt"
    model = MODEL_ALIASES.get(args.model, args.model)
    if args.resume and checkpoint.is_file():
        try:
            return Deformer.resume(checkpoint, denoiser=model)
        except CheckpointError as exc:
            raise CLIError(str(exc)) from exc
    source = _load_source(args.source)
    concepts = args.concept
    if not concepts:
        raise CLIError("give at least one --concept")
    weights = args.weights
    if weights is not None and len(weights) != len(concepts):
        raise CLIError(f"got {len(weights)} --weights {weights} for {len(concepts)} --concept(s); give one weight per concept")
    control = _parse_control(args.control, len(concepts), source, args.control_numbering)
    config = _config_from_args(args)
    try:
        return Deformer(source, concepts, weights, control=control, denoiser=model, config=config, checkpoint=checkpoint)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from exc


def _cmd_deform(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.resume:
        prepare_output(out, args.overwrite, resume=True)
    deformer = _build_deformer(args, out)  # validates every input before anything is written
    src = deformer.source.source
    if src and Path(src).resolve().parent == out.resolve() and Path(src).stem == "deformed":
        raise CLIError(f"the result would be written over the source {src}; choose another --out")
    if not args.resume:
        prepare_output(out, args.overwrite, resume=False)
    print(deformer)
    deformer.run(progress=not args.no_progress)
    if deformer.interrupted:
        print(f"interrupted: resume with the same command plus --resume (checkpoint in {out})")
        return 130
    paths = deformer.export(out)
    for what, path in paths.items():
        print(f"{what:>15}: {path}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from meshup_nb.deform import DeformConfig, Deformer
    from meshup_nb.mesh import icosphere

    out = Path(args.out)
    # the demo's own earlier output is replaced; anything else in the folder is protected
    prepare_output(out, overwrite=args.overwrite or (out / OWNER_MARK).is_file(), resume=False)
    level, iters = (2, 6) if args.quick else (3, 200)
    source = icosphere(level)
    runs = [("single", ["a cube"], [1.0]), ("blend", ["a cube", "a cone"], [0.5, 0.5])]
    summary = []
    for name, concepts, weights in runs:
        deformer = Deformer(source, concepts, weights, config=DeformConfig(iterations=iters, seed=args.seed),
                            checkpoint=out / name / "checkpoint.pt")
        print(deformer)
        deformer.run(progress=not args.no_progress)
        paths = deformer.export(out / name)
        summary.append((name, concepts, weights, paths))
    print("\nmeshup-nb demo: results")
    for name, concepts, weights, paths in summary:
        blend = " + ".join(f"{w:g} x {c!r}" for c, w in zip(concepts, weights))
        print(f"  {name}: {blend}")
        for what, path in paths.items():
            print(f"    {what:>15}: {path}")
    return 0


def _cmd_keyframes(args: argparse.Namespace) -> int:
    from meshup_nb.keyframes import KeyframeSet, simplex_grid

    if len(args.concept) < 2:
        raise CLIError("a blend space needs at least two --concept")
    if args.grid < 1:
        raise CLIError(f"--grid must be >= 1 (divisions of each simplex edge), got {args.grid}")
    out = Path(args.out)
    prepare_output(out, args.overwrite, resume=True)
    source = _load_source(args.source)
    weights = simplex_grid(len(args.concept), args.grid)
    config = _config_from_args(args)
    try:
        keyframes = KeyframeSet(source, args.concept, weights, out, config=config,
                                denoiser=MODEL_ALIASES.get(args.model, args.model))
        keyframes.manifest()
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    print(f"{len(weights)} keyframes, {len(keyframes.pending())} to run, in {out}")
    executor = None
    if args.scheduler:
        from dask.distributed import Client

        executor = Client(args.scheduler)
    keyframes.run(executor, threads=args.threads, progress=not args.no_progress)
    paths = keyframes.export(out, mp4=args.mp4)
    for what in ("glb", "gif", "mp4"):
        if what in paths:
            print(f"{what:>5}: {paths[what]}")
    print(f"manifest: {keyframes.manifest_path}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from meshup_nb.bench import run_benchmark

    result = run_benchmark(args.name, quick=args.quick)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="meshup-nb", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    deform = sub.add_parser("deform", help="deform a mesh towards weighted concepts")
    deform.add_argument("source", help="mesh file (obj, ply, off, stl, glb, gltf) or icosphere[:LEVEL]")
    deform.add_argument("--concept", action="append", default=[], help="a target prompt; repeat for a blend")
    deform.add_argument("--weights", type=float, nargs="+", help="one weight per concept, >= 0, sum <= 1")
    deform.add_argument("--control", action="append", default=[], metavar="CONCEPT_INDEX:FILE",
                        help="localise a concept to the vertex ids in FILE (txt, json or npy)")
    deform.add_argument("--model", default="tiny", help="tiny | if | sd | a model id or diffusers folder")
    deform.add_argument("--control-numbering", choices=("file", "geometry"), default="file",
                        help="vertex numbering of --control files that do not state one: 'file' (the mesh "
                             "file's own order, as Blender and MeshLab number it; default) or 'geometry' "
                             "(meshup_nb's welded vertices). Files saved by the notebook picker state theirs")
    deform.add_argument("--iters", type=int, default=None, help="iterations (default: the model's)")
    deform.add_argument("--seed", type=int, default=0)
    deform.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                        help="any DeformConfig setting by its dotted path, e.g. views=16, guidance.guidance_scale=20, "
                             "guidance.max_batch=4, roi.threshold=0.7, camera.elevation=[0,30]")
    deform.add_argument("--out", required=True, help="output folder")
    deform.add_argument("--resume", action="store_true", help="continue the run checkpointed in --out")
    deform.add_argument("--overwrite", action="store_true", help="replace what --out holds")
    deform.add_argument("--no-progress", action="store_true")
    deform.set_defaults(func=_cmd_deform)

    demo = sub.add_parser("demo", help="the main job on the bundled model: a single concept and a blend")
    demo.add_argument("--out", default="meshup_demo")
    demo.add_argument("--quick", action="store_true", help="a few steps only (smoke test)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--overwrite", action="store_true")
    demo.add_argument("--no-progress", action="store_true")
    demo.set_defaults(func=_cmd_demo)

    kf = sub.add_parser("keyframes", help="run a grid of keyframes over the blend simplex and export it")
    kf.add_argument("source", help="mesh file or icosphere[:LEVEL]")
    kf.add_argument("--concept", action="append", default=[], help="a concept prompt; two or more")
    kf.add_argument("--grid", type=int, default=2, help="divisions per simplex edge (2: corners + midpoints)")
    kf.add_argument("--model", default="tiny")
    kf.add_argument("--iters", type=int, default=None)
    kf.add_argument("--seed", type=int, default=0)
    kf.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                    help="any DeformConfig setting by its dotted path (see deform --help)")
    kf.add_argument("--threads", type=int, default=None, help="torch threads per keyframe worker")
    kf.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://host:8786) to spread keyframes")
    kf.add_argument("--mp4", action="store_true", help="also write an MP4 of the blend path")
    kf.add_argument("--out", required=True)
    kf.add_argument("--overwrite", action="store_true")
    kf.add_argument("--no-progress", action="store_true")
    kf.set_defaults(func=_cmd_keyframes)

    bench = sub.add_parser("bench", help="run a benchmark and print its figures")
    bench.add_argument("name", help="solver | render | sds | tiny-model | deform | concepts | keyframes | ui | fullsize | gpu")
    bench.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    bench.add_argument("--quick", action="store_true", help="smaller sizes, for smoke tests")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CLIError as exc:
        print(f"meshup-nb {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
