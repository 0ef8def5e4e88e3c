"""The `meshup-nb` command: demo, deform, keyframes, bench."""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from meshup_nb.fileio import OWNER_MARK  # marks folders meshup-nb wrote, so reruns may replace them

if TYPE_CHECKING:
    from meshup_nb.mesh import Mesh

MODEL_ALIASES = {"tiny": "tiny", "if": "if-xl", "sd": "sd-1.5"}


def _model_name(given: str) -> str:
    """--model's value as ``load_denoiser`` takes it: the short aliases resolved, anything else as given."""
    return MODEL_ALIASES.get(given, given)

# each keyframe is a whole deformation run (minutes on the bundled model): a grid past this is a
# typo, and enumerating it would hang before anything is printed
MAX_KEYFRAMES = 1000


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
    from meshup_nb.mesh import MeshError

    numbering = numbering or default_numbering
    n = source.n_file_vertex_ids if numbering == "file" else source.n_vertices
    bad = ids[(ids < 0) | (ids >= n)]
    if bad.size:
        raise CLIError(f"control vertex file {path}: {numbering}-numbered ids {bad[:5].tolist()} are out of range "
                       f"for {n} vertices (valid 0-based ids 0..{n - 1})"
                       + (" (--control-numbering geometry reads welded ids)" if numbering == "file" else ""))
    if numbering != "file":
        return ids
    try:
        return np.unique(source.to_geometry_ids(ids))
    except MeshError as exc:  # an id of a vertex no face uses
        raise CLIError(f"control vertex file {path}: {str(exc).partition(': ')[2]}") from exc


def _attach_negative_control(argv: list[str]) -> list[str]:
    """``--control -1:FILE`` as ``--control=-1:FILE``: argparse takes a value starting with '-' and
    not a plain number for an option and stops with "expected one argument", where the index
    deserves _parse_control's message naming the valid range."""
    out, k = [], 0
    while k < len(argv):
        if argv[k] == "--control" and k + 1 < len(argv) and argv[k + 1][:1] == "-" and argv[k + 1][1:2].isdigit():
            out.append(f"--control={argv[k + 1]}")
            k += 2
        else:
            out.append(argv[k])
            k += 1
    return out


def _parse_control(items: list[str], n_concepts: int, source: Mesh,
                   default_numbering: str = "file") -> dict[int, np.ndarray]:
    control = {}
    for item in items or []:
        index, sep, path = item.partition(":")
        if not sep or not (index[1:] if index[:1] == "-" else index).isdigit():
            raise CLIError(f"--control takes CONCEPT_INDEX:FILE (e.g. 0:head_ids.txt), got {item!r}")
        if not 0 <= int(index) < n_concepts:
            raise CLIError(f"--control {item!r}: concept index {index} out of range for {n_concepts} concept(s): "
                           f"give 0..{n_concepts - 1}, the 0-based position of the concept on the command line")
        if int(index) in control:
            raise CLIError(f"--control {item!r}: concept {index} already has a --control file; give one file per "
                           f"concept (merge the ids into one file)")
        control[int(index)] = _read_ids(path, source, default_numbering)
    return control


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


def _config_from_args(args, denoiser=None):
    """DeformConfig from --iters, --seed and each --set PATH=VALUE, in order. PATH is any dotted
    path through the config tree (guidance.max_batch, roi.threshold, camera.elevation, ...); VALUE
    is parsed as JSON when it is JSON (numbers, [lists], {objects}, null, true), else taken as a
    string, and checked against the field's type. The tree is checked once all are applied, so
    settings checked together may come in any order. A path into a section the model fills
    (camera.elevation) starts from ``denoiser``'s own section (deform_config.apply_settings);
    without one, from the class defaults: call it again with the model once it is loaded."""
    from meshup_nb.config import ConfigError, replace_path
    from meshup_nb.deform_config import DeformConfig, apply_settings

    config = DeformConfig()
    for flag, path, value in (("--iters", "iterations", args.iters), ("--seed", "seed", args.seed)):
        try:
            config = replace_path(config, path, value)
        except ConfigError as exc:
            raise CLIError(f"{flag} {value}: {str(exc).partition(': ')[2]}") from exc
    items = []
    for item in getattr(args, "set", None) or []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CLIError(f"--set {item!r}: expected PATH=VALUE, e.g. --set guidance.guidance_scale=20")
        try:
            items.append((key, json.loads(raw)))
        except json.JSONDecodeError:
            items.append((key, raw))
    try:
        return apply_settings(config, items, denoiser)
    except ConfigError as exc:
        raise CLIError(f"--set {exc}") from exc


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp")


class _ConceptAction(argparse.Action):
    """--concept / --image-concept / --mesh-concept append (kind, value) to one list, so the
    concepts keep the command line's order (weights and --control indices follow it)."""

    def __call__(self, parser, namespace, values, option_string=None):
        items = list(getattr(namespace, self.dest, None) or [])
        items.append((self.const, values))
        setattr(namespace, self.dest, items)


def _named(spec: str, flag: str) -> tuple[str, str]:
    """(NAME, PATH) of NAME=PATH; NAME must be a plain name, as it labels the learned artifact."""
    from meshup_nb.names import check_name, shorten

    name, sep, value = spec.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise CLIError(f"{flag} takes NAME=PATH (e.g. {flag} mug=photos/), got {shorten(spec)}")
    try:
        check_name(name.strip(), f"{flag} {shorten(spec)}: the name")
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    return name.strip(), value.strip()


def _check_concept_args(args) -> None:
    """Every --concept / --image-concept / --mesh-concept well formed and every name given once,
    before anything is loaded, learned or written."""
    from meshup_nb.names import shorten

    names = {}
    for kind, spec in args.concepts or []:
        if kind == "text":
            if not spec.strip():
                raise CLIError(f"--concept {shorten(spec)} is an empty prompt; give words such as --concept 'a cube'")
            continue
        flag = f"--{kind}-concept"
        name, _ = _named(spec, flag)
        if name in names:
            raise CLIError(f"{flag} {shorten(spec)}: a concept named {name!r} is already given ({names[name]}); "
                           f"use distinct names")
        names[name] = f"{flag} {shorten(spec)}"


def _image_files(value: str, flag: str) -> list[Path]:
    """The image files of DIR or of FILE[,FILE...] (sorted, so the cache key is stable)."""
    paths = [Path(v) for v in value.split(",") if v]
    files = []
    for p in paths:
        if p.is_dir():
            try:
                found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES and q.is_file())
            except OSError as exc:
                raise CLIError(f"{flag}: cannot list the folder {p} ({exc.strerror or exc})") from exc
            if not found:
                raise CLIError(f"{flag}: folder {p} holds no images ({', '.join(IMAGE_SUFFIXES)})")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise CLIError(f"{flag}: {p} does not exist")
    return files


def _cache_key(*parts) -> str:
    import hashlib

    h = hashlib.sha256()
    for part in parts:
        h.update(part if isinstance(part, bytes) else Path(part).read_bytes() if isinstance(part, Path)
                 else repr(part).encode())
        h.update(b"\0")
    return h.hexdigest()


def _cached_artifact(out: Path, name: str, key: str, learn, load):
    """The artifact cached as out/concepts/NAME-KEY.safetensors (KEY: the head of ``key``, the hash
    of everything it is learned from) when it exists, else ``learn()`` saved there; returns what
    ``load(path)`` gives. Both files are checked to resolve inside ``out``."""
    from meshup_nb.fileio import atomic_write_text
    from meshup_nb.names import check_name, inside

    stem = f"{check_name(name, 'concept name')}-{key[:16]}"
    try:
        path, meta = inside(out, "concepts", f"{stem}.safetensors"), inside(out, "concepts", f"{stem}.json")
    except ValueError as exc:
        raise CLIError(f"--out {out}: {exc}") from exc
    if path.is_file() and meta.is_file():
        try:
            if json.loads(meta.read_text()).get("key") == key:
                print(f"concept {name}: reusing {path}")
                return load(path)
        except (ValueError, OSError):
            pass  # a damaged cache entry is learned again
    print(f"concept {name}: learning it (cached in {path})")
    learn().save(path)
    atomic_write_text(meta, json.dumps({"key": key}) + "\n")
    return load(path)


def _concepts_from_args(args, denoiser, out: Path, source: Mesh) -> list:
    """Concept objects of --concept / --image-concept / --mesh-concept, in command-line order;
    learned ones come from the output folder's cache when their inputs are unchanged. Every input
    (names, prompts, image and mesh files) is read and checked before the first one is learned."""
    from meshup_nb.concepts import Concept, check_prompt, load_concept
    from meshup_nb.inversion import InversionConfig, invert_images, prepare_images
    from meshup_nb.lora import LoRAConfig, fit_mesh_lora
    from meshup_nb.mesh import MeshError
    from meshup_nb.names import shorten
    from meshup_nb.tokens import model_fingerprint

    _check_concept_args(args)
    plans = []  # (flag and spec, a text Concept | (name, key, learn))
    steps = args.learn_steps
    fingerprint = model_fingerprint(denoiser)
    for kind, spec in args.concepts or []:
        flag = "--concept" if kind == "text" else f"--{kind}-concept"
        where = f"{flag} {shorten(spec)}"
        try:
            if kind == "text":
                check_prompt(denoiser, spec)
                plans.append((where, Concept(spec)))
                continue
            name, value = _named(spec, flag)
            if kind == "image":
                files = _image_files(value, flag)
                config = InversionConfig(steps=steps)
                key = _cache_key("image", name, fingerprint, config, *files)
                images = prepare_images([str(f) for f in files], denoiser.resolution)
                learn = lambda images=images, name=name, config=config: invert_images(  # noqa: E731
                    denoiser, images, name=name, config=config, progress=not args.no_progress)
            else:
                try:
                    mesh = _load_source(value)  # a mesh file, or icosphere[:LEVEL] as for the source
                except CLIError as exc:
                    raise CLIError(f"{where}: {exc}") from exc
                config = LoRAConfig(iterations=steps)
                # the LoRA sees the geometry only (lora._as_mesh), so that is what keys the cache
                key = _cache_key("mesh", name, fingerprint, config, mesh.vertices.tobytes(), mesh.faces.tobytes())
                learn = lambda mesh=mesh, config=config: fit_mesh_lora(  # noqa: E731
                    denoiser, mesh, config=config, progress=not args.no_progress)
        except (ValueError, MeshError) as exc:
            raise CLIError(f"{where}: {exc}") from exc
        except OSError as exc:  # an input that cannot be read (nothing is written yet)
            raise CLIError(f"{where}: cannot read {exc.filename or 'an input file'} ({exc.strerror or exc})") from exc
        plans.append((where, (name, key, learn)))
    concepts = []
    for where, plan in plans:
        if isinstance(plan, Concept):
            concepts.append(plan)
            continue
        name, key, learn = plan
        try:
            concepts.append(_cached_artifact(out, name, key, learn,
                                             lambda path, name=name: load_concept(denoiser, path, name=name)))
        except ValueError as exc:
            raise CLIError(f"{where}: {exc}") from exc
    if not concepts:
        raise CLIError("give at least one --concept, --image-concept or --mesh-concept")
    return concepts


def _source_lora(args, denoiser, out: Path, source: Mesh):
    """--source-lora FILE (a saved adapter) or 'fit' (fitted on the source, cached in --out)."""
    if not args.source_lora:
        return None
    from meshup_nb.lora import LoRAAdapter, LoRAConfig, fit_source_lora
    from meshup_nb.tokens import model_fingerprint

    try:
        if args.source_lora != "fit":
            return LoRAAdapter.load(args.source_lora)
        config = LoRAConfig.source()
        if args.learn_steps:
            config = dataclasses.replace(config, iterations=args.learn_steps)
        key = _cache_key("source", model_fingerprint(denoiser), config, source.vertices.tobytes(), source.faces.tobytes())
        return _cached_artifact(out, "source_lora", key,
                                lambda: fit_source_lora(denoiser, source, config=config, progress=not args.no_progress),
                                LoRAAdapter.load)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(f"--source-lora {args.source_lora}: {exc}") from exc


def _describe_concepts(concepts) -> list[str]:
    return [c.prompt if c.kind == "text" else f"{c.kind} concept {c.name!r}" for c in concepts]


def _build_deformer(args, out: Path):
    from meshup_nb import checkpoint as checkpoint_io
    from meshup_nb.deform import CheckpointError, Deformer
    from meshup_nb.registry import load_denoiser

    checkpoint = out / "checkpoint.pt"
    model = _model_name(args.model)
    source = _load_source(args.source)
    _config_from_args(args)  # a bad --set fails before the model loads
    if not args.concepts:
        raise CLIError("give at least one --concept, --image-concept or --mesh-concept")
    weights = args.weights
    if weights is not None and len(weights) != len(args.concepts):
        raise CLIError(f"got {len(weights)} --weights {weights} for {len(args.concepts)} concept(s); give one weight "
                       f"per concept")
    control = _parse_control(args.control, len(args.concepts), source, args.control_numbering)
    try:
        device, dtype = _device_and_dtype(args)
        denoiser = load_denoiser(model, device=device, dtype=dtype)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from exc
    config = _config_from_args(args, denoiser)
    source_lora = _source_lora(args, denoiser, out, source)
    if args.resume and checkpoint.is_file():
        try:
            deformer = Deformer.resume(checkpoint, source=source, denoiser=denoiser, source_lora=source_lora,
                                       device=device)
        except CheckpointError as exc:
            raise CLIError(str(exc)) from exc
        asked = [c if kind == "text" else f"{kind} concept {_named(c, '--' + kind + '-concept')[0]!r}"
                 for kind, c in args.concepts]
        diffs = [] if asked == _describe_concepts(deformer.concepts) else [
            f"concepts: {asked} (checkpoint: {_describe_concepts(deformer.concepts)})"]
        diffs += checkpoint_io.differences(
            deformer, weights=weights if weights is not None else [1.0 / len(asked)] * len(asked), config=config,
            control=control)
        if diffs:
            raise CLIError(f"--resume: this command differs from the run checkpointed in {checkpoint}: "
                           + "; ".join(diffs) + ". Repeat the original arguments to resume it, or start a new run "
                           "(another --out, or --overwrite)")
        return deformer
    concepts = _concepts_from_args(args, denoiser, out, source)
    try:
        return Deformer(source, concepts, weights, control=control, denoiser=denoiser, config=config,
                        checkpoint=checkpoint, source_lora=source_lora, device=device)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from exc


def _precision(denoiser, requested: str) -> str:
    """The line naming the weights' dtype and device and why --dtype ``requested`` gave them: on a
    CPU without native bfloat16 "auto" runs float32, about 2x slower than bfloat16 where it is native."""
    from meshup_nb.registry import dtype_name, dtype_reason

    return f"dtype: {dtype_name(denoiser.dtype)} on {denoiser.device} ({dtype_reason(requested, denoiser.device)})"


def _device_and_dtype(args: argparse.Namespace):
    """(torch.device, torch.dtype) of --device / --dtype ("auto": see registry.resolve_dtype)."""
    from meshup_nb.registry import DeviceError, resolve_device, resolve_dtype

    try:
        device = resolve_device(args.device, label=f"--device {args.device!r}")
    except DeviceError as exc:
        raise CLIError(str(exc)) from exc
    return device, resolve_dtype(args.dtype, device)


def _cmd_deform(args: argparse.Namespace) -> int:
    from meshup_nb.export import check_not_source, output_paths
    from meshup_nb.fileio import locked_folder

    out = output_folder(args.out)
    _check_concept_args(args)
    check_output(out, args.overwrite, resume=args.resume)
    learned = any(kind != "text" for kind, _ in args.concepts or []) or args.source_lora
    # text concepts: every input is checked before anything is written; learned ones are cached in --out
    deformer = None if learned or args.resume else _build_deformer(args, out)
    with locked_folder(out):
        prepare_output(out, args.overwrite, resume=args.resume)
        if deformer is None:
            deformer = _build_deformer(args, out)
        try:
            check_not_source(output_paths(deformer, out).values(), deformer.source.source)
        except ValueError as exc:
            raise CLIError(str(exc)) from exc
        print(f"{deformer} on model {deformer.denoiser.name}")
        print(_precision(deformer.denoiser, args.dtype))
        deformer.run(progress=not args.no_progress)
        if deformer.interrupted:
            print(f"interrupted at step {deformer.step_count}; rerun the same command with --resume to continue "
                  f"(checkpoint in {out})")
            return 130
        paths = deformer.export(out)
    for what, path in paths.items():
        print(f"{what:>15}: {path}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from meshup_nb.deform import DeformConfig, Deformer
    from meshup_nb.mesh import icosphere
    from meshup_nb.registry import load_denoiser

    out = output_folder(args.out)
    # the demo's own earlier output is replaced; anything else in the folder is protected
    prepare_output(out, overwrite=args.overwrite or (out / OWNER_MARK).is_file(), resume=False)
    level, iters = (2, 6) if args.quick else (3, 200)
    source = icosphere(level)
    runs = [("single", ["a cube"], [1.0]), ("blend", ["a cube", "a cone"], [0.5, 0.5])]
    summary = []
    try:
        device, dtype = _device_and_dtype(args)
        denoiser = load_denoiser(_model_name(args.model), device=device, dtype=dtype)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from exc
    print(_precision(denoiser, args.dtype))
    for name, concepts, weights in runs:
        deformer = Deformer(source, concepts, weights, config=DeformConfig(iterations=iters, seed=args.seed),
                            denoiser=denoiser, checkpoint=out / name / "checkpoint.pt", device=device)
        print(f"{deformer} on model {deformer.denoiser.name}")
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
    from meshup_nb.keyframes import KeyframeSet, simplex_grid, simplex_grid_size

    if len(args.concepts) < 2:
        raise CLIError("a blend space needs at least two concepts (--concept, --image-concept, --mesh-concept)")
    _check_concept_args(args)
    if args.grid < 1:
        raise CLIError(f"--grid must be >= 1 (divisions of each simplex edge), got {args.grid}")
    n = len(args.concepts)
    count = simplex_grid_size(n, args.grid)
    if count > MAX_KEYFRAMES:
        largest = max((g for g in range(1, MAX_KEYFRAMES) if simplex_grid_size(n, g) <= MAX_KEYFRAMES), default=0)
        raise CLIError(f"--grid {args.grid} means {count} keyframes for {n} concepts, each a full deformation run; "
                       f"at most {MAX_KEYFRAMES} are allowed: "
                       + (f"use --grid {largest} or less" if largest else "use fewer concepts"))
    from meshup_nb.concepts import check_prompt
    from meshup_nb.fileio import locked_folder
    from meshup_nb.names import shorten
    from meshup_nb.registry import dtype_name, load_denoiser

    out = output_folder(args.out)
    check_output(out, args.overwrite, resume=True)
    source = _load_source(args.source)
    weights = simplex_grid(len(args.concepts), args.grid)
    _config_from_args(args)  # a bad --set fails before the model loads
    model = _model_name(args.model)
    try:
        device, dtype = _device_and_dtype(args)
        denoiser = load_denoiser(model, device=device, dtype=dtype)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    config = _config_from_args(args, denoiser)
    for kind, concept in args.concepts:
        if kind == "text":  # an unknown word fails here, before the folder and manifest exist
            try:
                check_prompt(denoiser, concept)
            except ValueError as exc:
                raise CLIError(f"--concept {shorten(concept)}: {exc}") from exc
    precision = _precision(denoiser, args.dtype)  # each worker loads the model as the CLI resolved it

    def keyframe_set() -> KeyframeSet:
        # learned concepts are cached in --out/concepts; the manifest records them by file
        concepts = _concepts_from_args(args, denoiser, out, source)
        try:
            keyframes = KeyframeSet(source, concepts, weights, out, config=config, denoiser=model, device=str(device),
                                    dtype=dtype_name(dtype))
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
        print(f"--grid {args.grid} over {n} concepts: {len(weights)} keyframes, {len(keyframes.pending())} to run, "
              f"in {out}")
        print(precision)
        executor = None
        if args.scheduler:
            from dask.distributed import Client

            executor = Client(args.scheduler)
        try:
            keyframes.run(executor, threads=args.threads, progress=not args.no_progress)
        except KeyboardInterrupt:
            done = len(weights) - len(keyframes.pending())
            print(f"interrupted; {done} of {len(weights)} keyframes are done and recorded in "
                  f"{keyframes.manifest_path}; rerun the same command to resume")
            return 130
        try:
            paths = keyframes.export(out, mp4=args.mp4)
        except (ValueError, RuntimeError) as exc:
            raise CLIError(str(exc)) from exc
    for what in ("glb", "gif", "mp4"):
        if what in paths:
            print(f"{what:>5}: {paths[what]}")
    print(f"manifest: {keyframes.manifest_path}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from meshup_nb.bench import run_benchmark

    options = {}
    if args.only is not None:
        options["only"] = [part for part in args.only.split(",") if part]
    if args.model is not None:
        options["model"] = _model_name(args.model)
    if args.report is not None:
        options["report"] = args.report
    if args.workers is not None:
        options["workers"] = args.workers
    try:
        result = run_benchmark(args.name, quick=args.quick, **options)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="meshup-nb", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    deform = sub.add_parser("deform", help="deform a mesh towards weighted concepts")
    deform.add_argument("source", help="mesh file (obj, ply, off, stl, glb, gltf) or icosphere[:LEVEL]")
    deform.add_argument("--concept", dest="concepts", action=_ConceptAction, const="text", default=[],
                        help="a target prompt; repeat for a blend")
    deform.add_argument("--image-concept", dest="concepts", action=_ConceptAction, const="image",
                        metavar="NAME=DIR_OR_FILES",
                        help="an image target: textual inversion of the images in DIR (or FILE,FILE,...); "
                             "learned once and cached in --out/concepts")
    deform.add_argument("--mesh-concept", dest="concepts", action=_ConceptAction, const="mesh", metavar="NAME=MESH",
                        help="a mesh target: DreamBooth-LoRA on renders of MESH; cached in --out/concepts")
    deform.add_argument("--learn-steps", type=int, default=None,
                        help="steps of textual inversion / LoRA iterations for learned concepts (default: the model's)")
    deform.add_argument("--source-lora", default=None, metavar="FILE|fit",
                        help="localise with the self-attention of a LoRA fitted to the source: a saved adapter "
                             "file, or 'fit' to fit one (cached in --out/concepts)")
    deform.add_argument("--weights", type=float, nargs="+", help="one weight per concept, >= 0, sum <= 1")
    deform.add_argument("--control", action="append", default=[], metavar="CONCEPT_INDEX:FILE",
                        help="localise a concept (0-based, in command-line order) to the 0-based vertex ids in "
                             "FILE (txt, json or npy)")
    deform.add_argument("--model", default="tiny", help="tiny | if | sd | a model id or diffusers folder")
    deform.add_argument("--control-numbering", choices=("file", "geometry"), default="file",
                        help="vertex numbering of --control files that do not state one: 'file' (the mesh "
                             "file's own order of OBJ v lines / PLY vertices, as Blender and MeshLab number "
                             "it; default) or 'geometry' "
                             "(meshup_nb's welded vertices). Files saved by the notebook picker state theirs")
    deform.add_argument("--iters", type=int, default=None, help="iterations (default: the model's)")
    deform.add_argument("--device", default="auto", help="auto (CUDA when available) | cpu | cuda | cuda:N")
    deform.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16", "float16"),
                    help="the model's weights: auto = float16 on a GPU, bfloat16 on CPUs that compute it natively "
                         "(AVX512-BF16/AMX), else float32")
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
    demo.add_argument("--model", default="tiny", help="tiny | tiny-v1 | if | sd | a model id or folder (default: tiny)")
    demo.add_argument("--device", default="auto", help="auto (CUDA when available) | cpu | cuda | cuda:N")
    demo.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16", "float16"),
                    help="the model's weights: auto = float16 on a GPU, bfloat16 on CPUs that compute it natively "
                         "(AVX512-BF16/AMX), else float32")
    demo.add_argument("--overwrite", action="store_true")
    demo.add_argument("--no-progress", action="store_true")
    demo.set_defaults(func=_cmd_demo)

    kf = sub.add_parser("keyframes", help="run a grid of keyframes over the blend simplex and export it")
    kf.add_argument("source", help="mesh file or icosphere[:LEVEL]")
    kf.add_argument("--concept", dest="concepts", action=_ConceptAction, const="text", default=[],
                    help="a concept prompt; two or more concepts in all")
    kf.add_argument("--image-concept", dest="concepts", action=_ConceptAction, const="image",
                    metavar="NAME=DIR_OR_FILES", help="an image concept (textual inversion), cached in --out/concepts")
    kf.add_argument("--mesh-concept", dest="concepts", action=_ConceptAction, const="mesh", metavar="NAME=MESH",
                    help="a mesh concept (DreamBooth-LoRA on its renders), cached in --out/concepts")
    kf.add_argument("--learn-steps", type=int, default=None,
                    help="steps of textual inversion / LoRA iterations for learned concepts (default: the model's)")
    kf.add_argument("--grid", type=int, default=2,
                    help="divisions per simplex edge (2: corners + midpoints); a grid G over n concepts means "
                         f"C(G+n-1, n-1) keyframes (2 concepts: G+1; 3 concepts: (G+1)(G+2)/2), at most {MAX_KEYFRAMES}")
    kf.add_argument("--model", default="tiny")
    kf.add_argument("--iters", type=int, default=None)
    kf.add_argument("--device", default="auto", help="auto (CUDA when available) | cpu | cuda | cuda:N")
    kf.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16", "float16"),
                    help="the model's weights: auto = float16 on a GPU, bfloat16 on CPUs that compute it natively "
                         "(AVX512-BF16/AMX), else float32")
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
    bench.add_argument("name", help="solver | render | sds | tiny-model | deform | concepts | keyframes | ui | fullsize | "
                                    "gpu | paper")
    bench.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    bench.add_argument("--quick", action="store_true", help="smaller sizes, for smoke tests")
    bench.add_argument("--only", default=None, metavar="SECTION,...",
                       help="deform only: run these sections (single, blend, local, resume, step_breakdown, demo, "
                            "scaling)")
    bench.add_argument("--model", default=None,
                       help="paper, deform, tiny-model: tiny | tiny-v1 | if | sd | a model id, diffusers folder or "
                            "folder of exported bundled weights (default: tiny)")
    bench.add_argument("--report", default=None, metavar="DIR", help="paper only: write DIR/EVALUATION.md and its pictures")
    bench.add_argument("--workers", type=int, default=None, metavar="N",
                       help="paper only: processes running the deformations, one thread each (default: one per "
                            "CPU core, up to 8, for a bundled model on the CPU; 1 otherwise)")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    from meshup_nb.checkpoint import CheckpointError
    from meshup_nb.concepts import ConceptArtifactError
    from meshup_nb.fileio import FolderInUseError

    parser = build_parser()
    args = parser.parse_args(_attach_negative_control(sys.argv[1:] if argv is None else list(argv)))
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
        print(f"meshup-nb {args.command}: interrupted; rerun the same command (with --resume for deform) to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
