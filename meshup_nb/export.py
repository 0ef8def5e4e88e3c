"""A Deformer's outputs: preview renders, the exported result folder, its metrics and description.

``export(deformer, out)`` writes the deformed mesh in the source's units with its connectivity,
UVs and texture, a correspondence-coloured PLY, before/after renders, ``metrics.json`` and
``config.json`` (the config tree, ``DeformConfig.to_dict``); a blend field run's mesh is the one
at its default weights, and the field itself is written beside it (``Deformer.save_field``), as
are a painted run's weight maps (``weight_maps.npy``, named with their sha256 in config.json).
JSON files are written atomically.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from meshup_nb.concepts import concept_records
from meshup_nb.fileio import OWNER_MARK, atomic_path, atomic_write_text, foreign_entries, mark_own
from meshup_nb.mesh import Mesh
from meshup_nb.names import check_name, inside
from meshup_nb.painted import maps_record
from meshup_nb.registry import dtype_name
from meshup_nb.render import Cameras, RenderCache, RenderConfig, render, ring_cameras

__all__ = ["render_preview", "preview_strip", "export", "output_paths", "check_not_source", "check_export_folder",
           "metrics", "describe", "MESH_SUFFIXES"]

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")  # what Mesh.save writes with UVs kept


def render_preview(vertices, faces, cameras: Cameras, resolution: int, colors=None, *,
                   cache: RenderCache | None = None) -> np.ndarray:
    """(B,res,res,3) uint8 renders of one mesh from every camera (no gradients), grey or in
    per-vertex ``colors``.

    vertices : (N,3) array or tensor;  faces : (F,3);  colors : optional (N,3) albedo in [0,1];
    cache : a ``RenderCache`` kept across previews of these faces (e.g. the frames of an animation)."""
    V = torch.as_tensor(np.asarray(vertices, dtype=np.float32))
    F = torch.as_tensor(np.asarray(faces), dtype=torch.long)
    C = None if colors is None else torch.as_tensor(np.asarray(colors, dtype=np.float32))
    with torch.no_grad():
        imgs = render(V, F, cameras, RenderConfig(raster_res=resolution, out_res=resolution), C, cache=cache).images
    return (imgs.clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)


def preview_strip(vertices, faces, *, n_views: int = 8, resolution: int = 128, colors=None) -> np.ndarray:
    """(res, n_views*res, 3) uint8: a horizontal strip of ring renders around the mesh
    (colors : optional (N,3) per-vertex albedo in [0,1])."""
    V = torch.as_tensor(np.asarray(vertices, dtype=np.float32))
    cams = ring_cameras(n_views, V, elevation=20.0, distance=3.2, fov=45.0)
    views = render_preview(V, faces, cams, resolution, colors)  # (B,res,res,3)
    return views.transpose(1, 0, 2, 3).reshape(resolution, n_views * resolution, 3)


def output_paths(deformer, out_dir: str | os.PathLike, *, name: str = "deformed") -> dict[str, Path]:
    """{what: path} of every file ``export`` writes into ``out_dir``. ``name`` (the mesh files'
    stem) must be a plain name, and every path is checked to stay inside ``out_dir`` (ValueError)."""
    check_name(name, "export name")
    out = Path(out_dir)
    src = deformer.source.source
    ext = Path(src).suffix.lower() if src else ".obj"
    ext = ext if ext in MESH_SUFFIXES else ".obj"
    files = {"mesh": f"{name}{ext}", "correspondence": f"{name}_correspondence.ply",
             "preview": f"{name}_before_after.png", "metrics": "metrics.json", "config": "config.json"}
    if deformer.is_field:
        files["field"] = f"{name}_field.safetensors"
    return {what: inside(out, file) for what, file in files.items()}


def check_export_folder(deformer, out_dir: str | os.PathLike, overwrite: bool = False) -> None:
    """ValueError, before anything is written, when ``out_dir`` is not a folder (or lies below a
    file), or holds files meshup_nb did not write and ``overwrite`` is false. The folder is the
    run's own when a meshup_nb export or command marked it, or it holds the run's checkpoint."""
    out = Path(out_dir)
    for parent in [out, *out.parents]:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"cannot export into {out}: {parent} is a file, not a folder; give a folder path")
        if parent.exists():
            break
    foreign = foreign_entries(out)
    ckpt = deformer.checkpoint_path
    own = (out / OWNER_MARK).is_file() or (ckpt is not None and out.resolve() == ckpt.parent.resolve())
    if foreign and not own and not overwrite:
        shown = ", ".join(p.name for p in foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise ValueError(f"export folder {out} already holds files meshup_nb did not write ({shown}); export into "
                         f"a new or empty folder, or pass overwrite=True to write into it (its metrics.json, "
                         f"config.json and same-named meshes are replaced)")


def check_not_source(paths, source: str | os.PathLike | None) -> None:
    """ValueError when any of ``paths`` is the ``source`` file (it would be overwritten)."""
    if not source:
        return
    src = Path(source).resolve()
    for path in paths:
        if Path(path).resolve() == src:
            raise ValueError(f"the output {path} would be written over the source {source}; choose another output "
                             f"folder (or move or rename the source)")


def export(deformer, out_dir: str | os.PathLike, *, name: str = "deformed", overwrite: bool = False) -> dict:
    """Write a Deformer's result into ``out_dir``; returns {what: path} (see the module docstring).

    Refuses (ValueError, before writing anything) a name that is not plain, a folder holding
    someone else's files unless ``overwrite`` (``check_export_folder``), and any output that would
    replace the source file. The folder is then marked as meshup_nb's, so a re-export may replace it."""
    from PIL import Image

    d = deformer
    out = Path(out_dir)
    targets = output_paths(d, out, name=name)
    check_export_folder(d, out, overwrite)
    check_not_source(targets.values(), d.source.source)
    out.mkdir(parents=True, exist_ok=True)
    mark_own(out)
    V_final = d.result_vertices(source_units=True)
    paths = {"mesh": d.source.save(targets["mesh"], vertices=V_final)}  # refuses to replace the source's own files
    # correspondence colours: each vertex coloured by where it started (dense correspondence is free)
    src = d.mesh.vertices
    colors = np.concatenate([(src - src.min(0)) / np.ptp(src, 0).clip(1e-9), np.ones((d.mesh.n_vertices, 1))], 1)
    corr = Mesh.from_arrays(V_final, d.mesh.faces, vertex_colors=(colors * 255).astype(np.uint8), repair=False)
    paths["correspondence"] = corr.save(targets["correspondence"])
    before = d.preview(vertices=src)
    after = d.preview(vertices=d.result_vertices(source_units=False))
    with atomic_path(targets["preview"]) as tmp:
        Image.fromarray(np.concatenate([before, after], axis=0)).save(tmp)
    paths["preview"] = targets["preview"]
    paths["metrics"] = atomic_write_text(targets["metrics"], json.dumps(metrics(d), indent=2) + "\n")
    paths["config"] = atomic_write_text(targets["config"], json.dumps(describe(d, out), indent=2, default=str) + "\n")
    if "field" in targets:
        paths["field"] = d.save_field(targets["field"])
    return paths


def metrics(deformer) -> dict:
    """Steps, seconds, the mean loss of the last 50 steps, displacements and ROI sizes."""
    d = deformer
    hist = d.history
    last = hist[-50:]
    disp = np.linalg.norm(d.result_vertices(source_units=False) - d.mesh.vertices, axis=1)
    return dict(
        steps=d.step_count,
        seconds=round(sum(h["seconds"] for h in hist), 2),
        seconds_per_step=round(float(np.mean([h["seconds"] for h in last])), 4) if last else None,
        final_loss=float(np.mean([h["loss"] for h in last])) if last else None,
        mean_displacement=float(disp.mean()),
        max_displacement=float(disp.max()),
        roi_vertices={d.concepts[c].name: int(d.roi.vertex_mask(c).sum())
                      for c in d.localizer.mapped},
    )


def describe(deformer, folder: str | os.PathLike | None = None) -> dict:
    """config.json: the source, its size, the concepts (``Concept.to_dict``: learned artifacts by
    file and fingerprint, saved into ``folder`` when they have no file yet), weights, denoiser (with
    the dtype and device it ran in), the source LoRA's digest (checkpoint.adapter_digest; None
    without one), CFG used and config tree."""
    from meshup_nb.checkpoint import adapter_digest

    d = deformer
    return dict(
        source=d.source.source,
        vertices=d.mesh.n_vertices,
        faces=d.mesh.n_faces,
        concepts=concept_records(d.concepts, folder),
        weights=d.weights,
        weight_maps=maps_record(d.weight_maps, folder),  # painted weights: weight_maps.npy beside it
        denoiser=d.denoiser.name,
        dtype=dtype_name(d.denoiser.dtype),
        device=str(d.denoiser.device),
        source_lora=None if d.source_lora is None else adapter_digest(d.source_lora),
        cfg=d.guidance.config.cfg,
        config=d.config.to_dict(),
    )
