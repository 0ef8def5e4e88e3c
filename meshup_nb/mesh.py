"""Triangle meshes in and out: load/save through trimesh, validation and repair, normalisation.

Two vertex layouts live side by side in a :class:`Mesh`:

* the *geometry* (``vertices`` (N,3), ``faces`` (F,3)): duplicates welded, degenerate faces dropped.
  This is what the solver, the renderer and every vertex id a user picks refer to.
* the *file layout* (``index_map`` (M,), ``file_faces`` (F0,3)): the vertices as the file (or
  trimesh's reading of it) had them, split at UV seams, with every face of the file. ``uv`` (M,2)
  and ``vertex_colors`` (M,4) are indexed like this, so that a deformed mesh is written back with
  exactly the input's connectivity, UVs and texture (the paper's texture transfer). Without seams or
  duplicates M == N, ``index_map`` is the identity and ``file_faces`` equals ``faces``.

Nothing here knows about torch.
"""
from __future__ import annotations

import copy
import dataclasses
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import trimesh
from trimesh.exchange import gltf as _gltf, obj as _obj, ply as _ply
from scipy.sparse.csgraph import connected_components

__all__ = [
    "FORMATS",
    "Mesh",
    "MeshError",
    "Normalization",
    "RepairReport",
    "edge_length_graph",
    "icosphere",
]

# file extensions Mesh.load / Mesh.save understand (all through trimesh)
FORMATS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")

# Welding tolerance relative to the bounding-box diagonal: seam copies and STL triangle soups repeat
# coordinates bit for bit; the slack only absorbs text round-off in hand-written files.
_WELD_TOL = 1e-9
# Twice the area below which a face counts as degenerate, relative to diagonal**2: nine orders of
# magnitude below the faces of an 80k-face sphere, so only collapsed faces and needles (whose
# gradient operator entries blow up) fall under it.
DEGENERATE_TOL = 1e-14


class MeshError(ValueError):
    """A mesh that cannot be used: the message names the file (or call) and the problem."""


@dataclass
class RepairReport:
    """What validation found and what repair changed.

    File-layout ids (``degenerate_faces``) index the faces as read; geometry ids
    (``non_manifold_edges``, ``isolated_vertices``) index ``Mesh.vertices``.
    """

    repaired: bool
    n_file_vertices: int
    n_vertices: int
    n_file_faces: int
    n_faces: int
    degenerate_faces: np.ndarray  # (D,) file face ids with zero area; dropped when repaired
    non_manifold_edges: np.ndarray  # (E,2) vertex pairs shared by more than two faces
    n_boundary_edges: int
    n_components: int
    isolated_vertices: np.ndarray  # (I,) vertices no face references (the solver keeps them fixed)

    @property
    def merged_vertices(self) -> int:
        return self.n_file_vertices - self.n_vertices

    def __str__(self) -> str:
        action = "dropped" if self.repaired else "found (not dropped)"
        return (
            f"{self.n_vertices} vertices ({self.merged_vertices} duplicates merged), "
            f"{self.n_faces} faces ({len(self.degenerate_faces)} degenerate {action}), "
            f"{self.n_components} connected component(s), "
            f"{len(self.non_manifold_edges)} non-manifold edge(s), {self.n_boundary_edges} boundary edge(s), "
            f"{len(self.isolated_vertices)} isolated vertex(es)"
        )


@dataclass(frozen=True)
class Normalization:
    """Similarity taking source coordinates into the unit box: ``apply(V) = (V - center) * scale``.

    V : (..., 3) array. The largest bounding-box side becomes 1, centred at the origin.
    """

    center: np.ndarray  # (3,) bounding-box centre in source units
    scale: float  # 1 / largest bounding-box side

    def apply(self, V: np.ndarray) -> np.ndarray:
        return (np.asarray(V, dtype=np.float64) - self.center) * self.scale

    def undo(self, V: np.ndarray) -> np.ndarray:
        return np.asarray(V, dtype=np.float64) / self.scale + self.center


@dataclass(eq=False)
class Mesh:
    """A triangle mesh with its visual attributes (see the module docstring for the two layouts).

    vertices : (N,3) float64         welded geometry
    faces : (F,3) int64              faces over ``vertices`` after repair
    uv : (M,2) float64 | None        texture coordinates per file-layout vertex
    texture : PIL.Image | None       the texture image, written back untouched
    vertex_colors : (M,4) uint8 | None  RGBA per file-layout vertex
    source : str | None              the file this came from (never overwritten by ``save``)
    index_map : (M,) int64           file-layout vertex -> geometry vertex
    file_faces : (F0,3) int64        the file's faces over file-layout vertices
    face_map : (F,) int64            file face id of each geometry face
    material : trimesh material | None   the file's material (PBR values etc.), reused on save
    report : RepairReport | None
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: object | None = None
    vertex_colors: np.ndarray | None = None
    source: str | None = None
    index_map: np.ndarray | None = None
    file_faces: np.ndarray | None = None
    face_map: np.ndarray | None = None
    material: object | None = None
    report: RepairReport | None = None
    # every file read while loading (the mesh plus its mtl/texture/buffers): save() never writes these
    source_files: frozenset = field(default_factory=frozenset, repr=False)

    def __post_init__(self) -> None:
        if self.index_map is None:
            self.index_map = np.arange(len(self.vertices), dtype=np.int64)
        if self.file_faces is None:
            self.file_faces = self.faces
        if self.face_map is None:
            self.face_map = np.arange(len(self.faces), dtype=np.int64)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(
        cls,
        vertices,
        faces,
        *,
        uv=None,
        texture=None,
        vertex_colors=None,
        repair: bool = True,
        name: str = "Mesh.from_arrays",
    ) -> "Mesh":
        """Build a mesh from arrays in one layout (the "file" layout); repair as in :meth:`load`.

        vertices : (M,3) float, faces : (F,3) int, uv : (M,2) | None, vertex_colors : (M,3|4) | None.
        ``name`` is used in error messages.
        """
        V = _as_vertices(vertices, name)
        F = _as_faces(faces, len(V), name)
        uv = None if uv is None else _as_per_vertex(uv, len(V), 2, "uv", name).astype(np.float64)
        colors = None if vertex_colors is None else _as_colors(vertex_colors, len(V), name)
        return cls._assemble(V, F, uv, texture, colors, None, repair, name, None, frozenset())

    @classmethod
    def load(cls, path, repair: bool = True) -> "Mesh":
        """Read OBJ, PLY, OFF, STL, GLB or GLTF. ``repair`` welds duplicates and drops degenerate
        faces (see ``mesh.report``); validation errors are raised either way."""
        path = Path(path)
        where = str(path)
        if path.suffix.lower() not in FORMATS:
            raise MeshError(f"{where}: unsupported file type {path.suffix!r}; use one of {', '.join(FORMATS)}")
        if not path.is_file():
            raise MeshError(f"{where}: no such file")
        resolver = _RecordingResolver(str(path))
        try:
            loaded = trimesh.load(str(path), process=False, resolver=resolver)
        except Exception as exc:  # trimesh raises many types for a malformed file
            hint = " (a face may reference a vertex the file does not have)" if isinstance(exc, IndexError) else ""
            raise MeshError(f"{where}: unreadable file{hint}: {type(exc).__name__}: {exc}") from exc
        tm = _single_trimesh(loaded, where)
        V = _as_vertices(np.asarray(tm.vertices), where)
        F = _as_faces(np.asarray(tm.faces), len(V), where)
        uv, texture, colors, material = _visual_of(tm)
        if uv is not None:
            uv = _as_per_vertex(uv, len(V), 2, "uv", where).astype(np.float64)
        if colors is not None:
            colors = _as_colors(colors, len(V), where)
        files = frozenset({_real(path)} | resolver.read)
        return cls._assemble(V, F, uv, texture, colors, material, repair, where, where, files)

    @classmethod
    def _assemble(cls, V, F, uv, texture, colors, material, repair, where, source, files) -> "Mesh":
        if repair:
            index_map, vertices = _weld(V)
        else:
            index_map, vertices = np.arange(len(V), dtype=np.int64), V
        geo_faces = index_map[F]
        degenerate = _degenerate_faces(vertices, geo_faces)
        keep = np.ones(len(F), dtype=bool)
        if repair:
            keep[degenerate] = False
        if not keep.any():
            raise MeshError(
                f"{where}: all {len(F)} faces are degenerate (zero area); there is no surface to deform"
            )
        faces = geo_faces[keep]
        report = _diagnose(vertices, faces, len(V), len(F), degenerate, repair)
        return cls(
            vertices=vertices,
            faces=faces,
            uv=uv,
            texture=texture,
            vertex_colors=colors,
            source=source,
            index_map=index_map,
            file_faces=F,
            face_map=np.flatnonzero(keep).astype(np.int64),
            material=material,
            report=report,
            source_files=files,
        )

    # ------------------------------------------------------------------ queries
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def components(self) -> np.ndarray:
        """(F,) int64 connected-component label of each face, 0..C-1 (faces sharing a vertex connect)."""
        return _face_components(self.faces, len(self.vertices))

    def file_layout(self, vertices=None) -> tuple[np.ndarray, np.ndarray]:
        """Positions and faces in the file layout: ((M,3) float64, (F0,3) int64).

        vertices : (N,3) geometry positions to use instead of ``self.vertices``.
        """
        V = self.vertices if vertices is None else self._checked_override(vertices)
        return V[self.index_map], self.file_faces

    def corner_uv(self) -> np.ndarray | None:
        """(F,3,2) texture coordinates of each corner of each geometry face (seams kept)."""
        if self.uv is None:
            return None
        return self.uv[self.file_faces[self.face_map]]

    def to_geometry_ids(self, file_vertex_ids) -> np.ndarray:
        """Map file-layout vertex ids (e.g. picked in another tool) to geometry vertex ids."""
        return self.index_map[np.asarray(file_vertex_ids, dtype=np.int64)]

    def normalized(self) -> tuple["Mesh", Normalization]:
        """A copy in the unit box around the bounding-box centre (largest side 1, so coordinates lie in
        [-0.5, 0.5]) and the :class:`Normalization` that undoes it."""
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        side = float((hi - lo).max())
        if side <= 0.0:
            raise MeshError(f"{self._where()}: all vertices coincide; cannot normalise")
        norm = Normalization(center=(lo + hi) / 2.0, scale=1.0 / side)
        return dataclasses.replace(self, vertices=norm.apply(self.vertices)), norm

    # ------------------------------------------------------------------ output
    def save(self, path, vertices=None, *, overwrite: bool = False) -> Path:
        """Write the mesh (file layout: same faces, UVs, texture, colours as loaded).

        vertices : (N,3) geometry positions to write instead of ``self.vertices`` (e.g. the solver's
        output, in source units: ``norm.undo(V)``). OBJ writes ``<stem>.mtl`` and ``<stem>.png`` beside
        the file, PLY a ``<stem>.png`` texture; GLTF embeds its buffers. Refuses to write over any file
        the mesh was loaded from unless ``overwrite=True``. Returns the path written.
        """
        path = Path(path)
        ext = path.suffix.lower()
        if ext not in FORMATS:
            raise MeshError(f"{path}: cannot save as {ext!r}; use one of {', '.join(FORMATS)}")
        V, F = self.file_layout(vertices)
        files = _encode(self._trimesh(V, F), path, ext)
        if not overwrite:
            clash = sorted(str(p) for p in files if _real(p) in self.source_files)
            if clash:
                raise MeshError(
                    f"{path}: refusing to write over the input file(s) {clash} of {self.source}; "
                    "choose another path or pass overwrite=True"
                )
        path.parent.mkdir(parents=True, exist_ok=True)
        for target, data in files.items():
            Path(target).write_bytes(data)
        return path

    def _trimesh(self, V, F):
        if self.uv is not None:
            material = copy.deepcopy(self.material) if self.material is not None else trimesh.visual.material.SimpleMaterial()
            if self.texture is not None:
                _set_texture(material, self.texture)
            visual = trimesh.visual.TextureVisuals(uv=self.uv, material=material)
        elif self.vertex_colors is not None:
            visual = trimesh.visual.ColorVisuals(vertex_colors=self.vertex_colors)
        else:
            visual = None
        return trimesh.Trimesh(vertices=V, faces=F, visual=visual, process=False)

    def _checked_override(self, vertices) -> np.ndarray:
        V = _as_vertices(vertices, f"{self._where()} (vertices override)")
        if V.shape != self.vertices.shape:
            raise MeshError(
                f"{self._where()}: vertices override has shape {V.shape}, expected {self.vertices.shape} "
                "(one row per geometry vertex, i.e. what the solver returns)"
            )
        return V

    def _where(self) -> str:
        return self.source or "Mesh"


def icosphere(subdivisions: int = 3, radius: float = 1.0) -> Mesh:
    """Icosphere centred at the origin, 20 * 4**subdivisions faces."""
    if subdivisions < 0:
        raise MeshError(f"icosphere: subdivisions must be >= 0, got {subdivisions}")
    tm = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=float(radius))
    return Mesh.from_arrays(tm.vertices, tm.faces, name=f"icosphere({subdivisions})")


# ---------------------------------------------------------------------- validation helpers
def _as_vertices(vertices, where: str) -> np.ndarray:
    if hasattr(vertices, "detach"):  # a torch tensor (e.g. the solver's output), without importing torch
        vertices = vertices.detach().cpu().numpy()
    V = np.asarray(vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"{where}: vertices must have shape (N,3), got {V.shape}")
    if len(V) == 0:
        raise MeshError(f"{where}: empty mesh (no vertices)")
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        ids = np.flatnonzero(bad)
        raise MeshError(
            f"{where}: {len(ids)} vertex(es) have NaN/inf coordinates (first ids {ids[:5].tolist()}, "
            f"e.g. {V[ids[0]].tolist()}); fix or remove them before loading"
        )
    return np.ascontiguousarray(V)


def _as_faces(faces, n_vertices: int, where: str) -> np.ndarray:
    F = np.asarray(faces)
    if F.size == 0:
        raise MeshError(
            f"{where}: no faces ({n_vertices} vertices only: a point cloud); MeshUp deforms surfaces, "
            "reconstruct a triangle mesh first"
        )
    if F.ndim != 2 or F.shape[1] != 3:
        raise MeshError(f"{where}: faces must be triangles of shape (F,3), got {F.shape}; triangulate first")
    if not np.issubdtype(F.dtype, np.integer):
        if not np.all(np.mod(F, 1) == 0):
            raise MeshError(f"{where}: face indices must be integers, got dtype {F.dtype}")
    F = F.astype(np.int64)
    bad = (F < 0) | (F >= n_vertices)
    if bad.any():
        f = int(np.flatnonzero(bad.any(axis=1))[0])
        raise MeshError(
            f"{where}: faces reference missing vertices: face {f} is {F[f].tolist()} but there are only "
            f"{n_vertices} vertices (valid ids 0..{n_vertices - 1}); {int(bad.any(axis=1).sum())} face(s) affected"
        )
    return np.ascontiguousarray(F)


def _as_per_vertex(values, n: int, width: int, what: str, where: str) -> np.ndarray:
    a = np.asarray(values)
    if a.shape != (n, width):
        raise MeshError(f"{where}: {what} must have shape ({n},{width}), got {a.shape}")
    return a


def _as_colors(colors, n: int, where: str) -> np.ndarray:
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise MeshError(f"{where}: vertex_colors must have shape ({n},3) or ({n},4), got {c.shape}")
    if np.issubdtype(c.dtype, np.floating):
        c = np.round(np.clip(c, 0.0, 1.0) * 255.0)
    c = c.astype(np.uint8)
    if c.shape[1] == 3:
        c = np.concatenate([c, np.full((n, 1), 255, np.uint8)], axis=1)
    return c


def _weld(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge coincident vertices; ids keep the order of first occurrence. Returns (index_map, welded)."""
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    tol = _WELD_TOL * diag if diag > 0 else 1.0
    keys = np.round((V - V.min(axis=0)) / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index_map = rank[inverse.reshape(-1)].astype(np.int64)
    return index_map, V[first[order]]


def _double_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def _degenerate_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    diag2 = float(np.sum((V.max(axis=0) - V.min(axis=0)) ** 2))
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    flat = _double_areas(V, F) <= DEGENERATE_TOL * diag2
    return np.flatnonzero(repeated | flat).astype(np.int64)


def vertex_components(F: np.ndarray, n_vertices: int) -> tuple[np.ndarray, int]:
    """((N,) component label of each vertex, 0..C-1, -1 where no face uses it; C).

    Faces sharing a vertex are connected. Shared with meshup_nb.solver, which pins one vertex per
    component."""
    rows = np.repeat(F[:, 0], 2)
    graph = sp.coo_matrix((np.ones(len(rows), np.int8), (rows, F[:, 1:].reshape(-1))), shape=(n_vertices, n_vertices))
    _, raw = connected_components(graph, directed=False)
    used = np.zeros(n_vertices, dtype=bool)
    used[F.reshape(-1)] = True
    kept, compact = np.unique(raw[used], return_inverse=True)
    labels = np.full(n_vertices, -1, dtype=np.int64)
    labels[used] = compact.reshape(-1)
    return labels, len(kept)


def edge_length_graph(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """(N,N) sparse graph of the mesh's edges, each stored once and weighted by its length, for
    shortest paths along the surface (``scipy.sparse.csgraph.dijkstra(..., directed=False)``).

    Shared by the ROI's proximity prior and the control-vertex brush."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    e = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    lengths = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    return sp.coo_matrix((lengths, (e[:, 0], e[:, 1])), shape=(len(V), len(V))).tocsr()


def _face_components(F: np.ndarray, n_vertices: int) -> np.ndarray:
    return vertex_components(F, n_vertices)[0][F[:, 0]]


def _diagnose(V, F, n_file_vertices, n_file_faces, degenerate, repaired) -> RepairReport:
    edges = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique_edges, counts = np.unique(edges, axis=0, return_counts=True)
    used = np.zeros(len(V), dtype=bool)
    used[F.reshape(-1)] = True
    return RepairReport(
        repaired=repaired,
        n_file_vertices=n_file_vertices,
        n_vertices=len(V),
        n_file_faces=n_file_faces,
        n_faces=len(F),
        degenerate_faces=degenerate,
        non_manifold_edges=unique_edges[counts > 2],
        n_boundary_edges=int((counts == 1).sum()),
        n_components=vertex_components(F, len(V))[1],
        isolated_vertices=np.flatnonzero(~used).astype(np.int64),
    )


def _real(path) -> str:
    return os.path.realpath(os.path.expanduser(str(path)))


# ---------------------------------------------------------------------- trimesh glue
class _RecordingResolver(trimesh.resolvers.FilePathResolver):
    """Remembers every side file (mtl, texture, buffer) trimesh reads, so save() can protect it."""

    def __init__(self, source, read: set | None = None, **kwargs):
        super().__init__(source, **kwargs)
        self.read = set() if read is None else read

    def get(self, name):
        self.read.add(_real(self.absolute(name)))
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
    return trimesh.util.concatenate(meshes)


def _visual_of(tm):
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


def _encode(tm, path: Path, ext: str) -> dict[Path, bytes]:
    """Bytes of every file a save writes, keyed by path (main file first)."""
    stem, folder = path.stem, path.parent
    if ext == ".obj":
        if tm.visual.kind == "texture":
            tm.visual.material.name = stem  # side files become <stem>.mtl and <stem>.png
        text, side = _obj.export_obj(tm, return_texture=True, mtl_name=f"{stem}.mtl", digits=12)
        return {path: text.encode(), **{folder / name: data for name, data in side.items()}}
    if ext == ".ply":
        data = _ply.export_ply(tm, encoding="binary")
        texture = _get_texture(tm.visual.material) if tm.visual.kind == "texture" else None
        if texture is None:
            return {path: data}
        # MeshLab's header convention, which trimesh's reader follows
        line_end = data.index(b"\n", data.index(b"format")) + 1
        data = data[:line_end] + f"comment TextureFile {stem}.png\n".encode() + data[line_end:]
        buffer = io.BytesIO()
        texture.save(buffer, format="PNG")
        return {path: data, folder / f"{stem}.png": buffer.getvalue()}
    if ext == ".glb":
        return {path: _gltf.export_glb(trimesh.Scene(tm))}
    if ext == ".gltf":
        out = _gltf.export_gltf(trimesh.Scene(tm), embed_buffers=True)
        return {path: out["model.gltf"]}
    data = tm.export(file_type=ext[1:])
    return {path: data.encode() if isinstance(data, str) else data}
