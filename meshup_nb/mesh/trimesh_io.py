"""Mesh files in and out through trimesh: reading one file (with its material, texture and the
side files it names) into one vertex layout, and encoding a layout back into the bytes of every
file a save writes."""
from __future__ import annotations

import copy
import io
import os
import re
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh
from trimesh.exchange import gltf as _gltf
from trimesh.exchange import obj as _obj
from trimesh.exchange import ply as _ply

from meshup_nb.mesh.checks import MeshError, as_colors, as_faces, as_per_vertex, as_vertices
from meshup_nb.mesh.files import check_obj, check_ply, check_side_files, file_vertex_positions

__all__ = ["FORMATS", "Read", "encode", "read", "real_path", "visual_of"]

# file extensions Mesh.load / Mesh.save understand (all through trimesh)
FORMATS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")


class Read(NamedTuple):
    """One mesh file as read: V (M,3), F (F0,3), uv (M,2) | None, texture, colors (M,4) | None,
    material, files (every file read: the mesh and its side files), positions (the file's own
    vertex records, see ``files.file_vertex_positions``)."""

    V: np.ndarray
    F: np.ndarray
    uv: np.ndarray | None
    texture: object | None
    colors: np.ndarray | None
    material: object | None
    files: frozenset
    positions: np.ndarray | None


def read(path: Path) -> Read:
    """Read one mesh file (see ``Mesh.load``); MeshError for what cannot be used, warnings (pointing
    at the caller of ``Mesh.load``) for what is left out."""
    where = str(path)
    if path.is_dir():
        raise MeshError(f"{where}: is a directory, not a mesh file; give the path of the mesh file inside it")
    if path.suffix.lower() not in FORMATS:
        missing = "" if path.exists() else " (and no such file exists)"
        builtin = ("; icosphere[:LEVEL] is the built-in sphere only the command line's SOURCE takes: in Python "
                   "use meshup_nb.icosphere(LEVEL), elsewhere save it (Mesh.save) and give the file"
                   if re.fullmatch(r"icosphere(:.*)?", path.name) else "")
        raise MeshError(f"{where}: unsupported file type {path.suffix!r}{missing}; a mesh file ends in one of "
                        f"{', '.join(FORMATS)}{builtin}")
    if not path.is_file():
        raise MeshError(f"{where}: no such file")
    resolver = _RecordingResolver(str(path))
    source = str(path)
    kwargs = {}
    ext = path.suffix.lower()
    data = path.read_bytes() if ext in (".obj", ".ply") else b""
    if ext == ".obj":
        cleaned = check_obj(data, where)
        if cleaned is not None:  # comments or indentation trimesh misreads: hand it the tidied text
            source, kwargs, data = io.BytesIO(cleaned), {"file_type": "obj"}, cleaned
    elif ext == ".ply":
        as_ascii = check_ply(data, where)
        if as_ascii is not None:
            source, kwargs, data = io.BytesIO(as_ascii), {"file_type": "ply"}, as_ascii
    bad_side_files = check_side_files(data, ext, path, where)
    try:
        loaded = trimesh.load(source, process=False, resolver=resolver, **kwargs)
    except Exception as exc:  # trimesh raises many types for a malformed file
        hint = " (a face may reference a vertex the file does not have)" if isinstance(exc, IndexError) else ""
        raise MeshError(f"{where}: unreadable file{hint}: {type(exc).__name__}: {exc}") from exc
    tm = _single_trimesh(loaded, where)
    V = as_vertices(np.asarray(tm.vertices), where)
    F = as_faces(np.asarray(tm.faces), len(V), where)
    uv, texture, colors, material = visual_of(tm)
    if bad_side_files:  # what trimesh made up in place of a missing or unreadable file is not written back
        texture = None
        if "material" in bad_side_files:
            material = None
        elif material is not None:
            _set_texture(material, None)
    if uv is not None:
        uv = as_per_vertex(uv, len(V), 2, "uv", where).astype(np.float64)
        bad = ~np.isfinite(uv).all(axis=1)
        if bad.any():
            warnings.warn(
                f"{where}: {int(bad.sum())} of {len(uv)} texture coordinates are NaN/inf (first ids "
                f"{np.flatnonzero(bad)[:5].tolist()} as read): the UVs and the texture are dropped and the "
                "mesh loads untextured; fix the UVs (e.g. re-unwrap) in the modelling tool",
                stacklevel=3,
            )
            uv = texture = material = None
    if colors is not None:
        colors = as_colors(colors, len(V), where)
    files = frozenset({real_path(path)} | resolver.read)
    positions = file_vertex_positions(data, ext)
    return Read(V, F, uv, texture, colors, material, files, positions)


def encode(V, F, uv, texture, material, colors, path: Path) -> dict[Path, bytes]:
    """Bytes of every file a save of this layout to ``path`` writes, keyed by path (main file
    first). V : (M,3), F : (F0,3), uv : (M,2) | None, colors : (M,4) | None."""
    if uv is not None:
        material = copy.deepcopy(material) if material is not None else trimesh.visual.material.SimpleMaterial()
        if texture is not None:
            _set_texture(material, texture)
        visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    elif colors is not None:
        visual = trimesh.visual.ColorVisuals(vertex_colors=colors)
    else:
        visual = None
    tm = trimesh.Trimesh(vertices=V, faces=F, visual=visual, process=False)
    ext, stem, folder = path.suffix.lower(), path.stem, path.parent
    if ext == ".obj":
        if tm.visual.kind == "texture":
            tm.visual.material.name = stem  # side files become <stem>.mtl and <stem>.png
        text, side = _obj.export_obj(tm, return_texture=True, mtl_name=f"{stem}.mtl", digits=12)
        return {path: text.encode(), **{folder / name: data for name, data in side.items()}}
    if ext == ".ply":
        data = _ply.export_ply(tm, encoding="binary")
        image = _get_texture(tm.visual.material) if tm.visual.kind == "texture" else None
        if image is None:
            return {path: data}
        # MeshLab's header convention, which trimesh's reader follows
        line_end = data.index(b"\n", data.index(b"format")) + 1
        data = data[:line_end] + f"comment TextureFile {stem}.png\n".encode() + data[line_end:]
        buffer = io.BytesIO()
        image.save(buffer, format="PNG")
        return {path: data, folder / f"{stem}.png": buffer.getvalue()}
    if ext == ".glb":
        return {path: _gltf.export_glb(trimesh.Scene(tm))}
    if ext == ".gltf":
        out = _gltf.export_gltf(trimesh.Scene(tm), embed_buffers=True)
        return {path: out["model.gltf"]}
    data = tm.export(file_type=ext[1:])
    return {path: data.encode() if isinstance(data, str) else data}


def real_path(path) -> str:
    """The absolute path with links and ~ resolved: how files read and written are compared."""
    return os.path.realpath(os.path.expanduser(str(path)))



class _RecordingResolver(trimesh.resolvers.FilePathResolver):
    """Remembers every side file (mtl, texture, buffer) trimesh reads, so save() can protect it."""

    def __init__(self, source, read: set | None = None, **kwargs):
        super().__init__(source, **kwargs)
        self.read = set() if read is None else read

    def get(self, name):
        self.read.add(real_path(self.absolute(name)))
        return super().get(name)

    def namespaced(self, namespace):
        return _RecordingResolver(os.path.join(self.parent, namespace), self.read, allow_anywhere=self.allow_anywhere)


def _single_trimesh(loaded, where: str):
    if isinstance(loaded, trimesh.Scene):
        geometries = loaded.dump()  # scene-graph transforms applied
    else:
        geometries = [loaded]
    meshes = [g for g in geometries if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    if not meshes:
        clouds = [g for g in geometries if isinstance(g, trimesh.PointCloud) and len(g.vertices) > 0]
        if clouds:
            n = sum(len(c.vertices) for c in clouds)
            raise MeshError(
                f"{where}: a point cloud with no faces ({n} points); MeshUp deforms surfaces, "
                "reconstruct a triangle mesh first"
            )
        raise MeshError(f"{where}: empty mesh (the file holds no vertices or faces)")
    if len(meshes) == 1:
        return meshes[0]
    joined = trimesh.util.concatenate(meshes)
    textured = [m for m in meshes if visual_of(m)[0] is not None]
    if textured and visual_of(joined)[0] is None:
        def names(group):
            return ", ".join(repr(m.metadata.get("name", "?")) for m in group[:3]) + (", ..." if len(group) > 3 else "")
        plain = [m for m in meshes if visual_of(m)[0] is None]
        warnings.warn(
            f"{where}: {len(textured)} of its {len(meshes)} meshes are textured ({names(textured)}) and "
            f"{len(plain)} are not ({names(plain)}); one Mesh holds one UV set for all of them, so the "
            "textures and UVs are dropped and the meshes load untextured; give every mesh UVs and a "
            "texture, or export the textured part on its own",
            stacklevel=4,
        )
    return joined


def visual_of(tm):
    """(uv, texture, vertex_colors, material) of a trimesh.Trimesh, each possibly None."""
    visual = tm.visual
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None and len(visual.uv):
        material = visual.material
        return np.asarray(visual.uv), _get_texture(material), None, material
    if visual.kind == "vertex":
        return None, None, np.asarray(visual.vertex_colors), None
    return None, None, None, None


def _get_texture(material):
    for attr in ("image", "baseColorTexture"):
        image = getattr(material, attr, None)
        if image is not None:
            return image
    return None


def _set_texture(material, image) -> None:
    if hasattr(material, "baseColorTexture"):
        material.baseColorTexture = image
    else:
        material.image = image
