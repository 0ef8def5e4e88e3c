"""--concept / --image-concept / --mesh-concept and --source-lora as Concept objects and adapters;
learned ones are cached in --out/concepts, keyed by everything they are learned from."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING

from meshup_nb.cli.options import CLIError
from meshup_nb.cli.sources import load_source

if TYPE_CHECKING:
    from meshup_nb.mesh import Mesh

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp")


def named(spec: str, flag: str) -> tuple[str, str]:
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


def check_concept_args(args) -> None:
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
        name, _ = named(spec, flag)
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


def cached_artifact(out: Path, name: str, key: str, learn, load):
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


def _learning_plan(kind: str, spec: str, args, denoiser, fingerprint: str):
    """(name, cache key, learn) of one --image-concept / --mesh-concept, its inputs read and checked."""
    from meshup_nb.inversion import InversionConfig, invert_images, prepare_images
    from meshup_nb.lora import LoRAConfig, fit_mesh_lora
    from meshup_nb.names import shorten

    flag = f"--{kind}-concept"
    name, value = named(spec, flag)
    if kind == "image":
        files = _image_files(value, flag)
        config = InversionConfig(steps=args.learn_steps)
        key = _cache_key("image", name, fingerprint, config, *files)
        images = prepare_images([str(f) for f in files], denoiser.resolution)
        return name, key, lambda: invert_images(denoiser, images, name=name, config=config,
                                                progress=not args.no_progress)
    try:
        mesh = load_source(value)  # a mesh file, or icosphere[:LEVEL] as for the source
    except CLIError as exc:
        raise CLIError(f"{flag} {shorten(spec)}: {exc}") from exc
    config = LoRAConfig(iterations=args.learn_steps)
    # the LoRA sees the geometry only (lora._as_mesh), so that is what keys the cache
    key = _cache_key("mesh", name, fingerprint, config, mesh.vertices.tobytes(), mesh.faces.tobytes())
    return name, key, lambda: fit_mesh_lora(denoiser, mesh, config=config, progress=not args.no_progress)


def concepts_from_args(args, denoiser, out: Path) -> list:
    """Concept objects of --concept / --image-concept / --mesh-concept, in command-line order;
    learned ones come from the output folder's cache when their inputs are unchanged. Every input
    (names, prompts, image and mesh files) is read and checked before the first one is learned."""
    from meshup_nb.concepts import Concept, check_prompt, load_concept
    from meshup_nb.mesh import MeshError
    from meshup_nb.names import shorten
    from meshup_nb.tokens import model_fingerprint

    check_concept_args(args)
    plans = []  # (flag and spec, a text Concept | (name, key, learn))
    fingerprint = model_fingerprint(denoiser)
    for kind, spec in args.concepts or []:
        flag = "--concept" if kind == "text" else f"--{kind}-concept"
        where = f"{flag} {shorten(spec)}"
        try:
            if kind == "text":
                check_prompt(denoiser, spec)
                plans.append((where, Concept(spec)))
            else:
                plans.append((where, _learning_plan(kind, spec, args, denoiser, fingerprint)))
        except (ValueError, MeshError) as exc:
            raise CLIError(f"{where}: {exc}") from exc
        except OSError as exc:  # an input that cannot be read (nothing is written yet)
            raise CLIError(f"{where}: cannot read {exc.filename or 'an input file'} ({exc.strerror or exc})") from exc
    concepts = []
    for where, plan in plans:
        if isinstance(plan, Concept):
            concepts.append(plan)
            continue
        name, key, learn = plan
        try:
            concepts.append(cached_artifact(out, name, key, learn,
                                            lambda path, name=name: load_concept(denoiser, path, name=name)))
        except ValueError as exc:
            raise CLIError(f"{where}: {exc}") from exc
    if not concepts:
        raise CLIError("give at least one --concept, --image-concept or --mesh-concept")
    return concepts


def source_lora(args, denoiser, out: Path, source: Mesh):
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
        return cached_artifact(out, "source_lora", key,
                               lambda: fit_source_lora(denoiser, source, config=config, progress=not args.no_progress),
                               LoRAAdapter.load)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(f"--source-lora {args.source_lora}: {exc}") from exc
