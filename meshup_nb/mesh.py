"""Triangle meshes in and out: load/save through trimesh, validation and repair, normalisation.

Two vertex layouts live side by side in a :class:`Mesh`:

* the *geometry* (``vertices`` (N,3), ``faces`` (F,3)): duplicates welded, degenerate faces dropped.
  This is what the solver, the renderer and every vertex id a user picks refer to.
* the *file layout* (``index_map`` (M,), ``file_faces`` (F0,3)): the vertices as the file (or
  trimesh's reading of it) had them, split at UV seams, with every face of the file. ``uv`` (M,2)
  and ``vertex_colors`` (M,4) are indexed like this, so that a deformed mesh is written back with
  exactly the input's connectivity, UVs and texture (the paper's texture transfer). Without seams or
  duplicates M == N, ``index_map`` is the identity and ``file_faces`` equals ``faces``. Repair drops
  vertices no face uses (stray scan points) from both layouts; ``report.dropped_vertices`` lists them.
* the *file's own numbering* (``file_vertex_map`` (K,)): the OBJ ``v`` lines and PLY vertex records
  in file order (as Blender and MeshLab number them; trimesh's reading for the other formats), each
  mapped to its geometry vertex, -1 where no face uses it. :meth:`Mesh.to_geometry_ids` reads it.

Repair also winds every connected piece one way (the majority winding of the piece kept, faces
reversed in both layouts with their order and corners kept): the renderer's face normals and the
Poisson solve's per-face frames assume it, and one reversed face shades dark and pulls its
Jacobian the other way.

Every threshold (welding, degeneracy, slivers) and the normalisation use the bounding box of the
vertices that faces use, so one stray point far away changes nothing.

Nothing here knows about torch.
"""
from __future__ import annotations

import base64
import copy
import dataclasses
import io
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components
from trimesh.exchange import gltf as _gltf
from trimesh.exchange import obj as _obj
from trimesh.exchange import ply as _ply

__all__ = [
    "FORMATS",
    "Mesh",
    "MeshError",
    "Normalization",
    "RepairReport",
    "edge_length_graph",
    "face_defects",
    "icosphere",
    "vertex_components",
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
# Slivers: faces with twice their area below this times their longest edge squared (height / longest
# edge; an equilateral triangle has 0.87). Such a face is kept where all three corners lie in one
# piece of well-shaped faces (it only adds a positive term there); elsewhere it alone holds a vertex
# or joins two pieces, and the solve conditions like 1/ratio**2. Measured here (icosphere plus one
# single-triangle sliver component, J = I solved back, error / diagonal): ratio 1e-4: 2e-10,
# 1e-5: 2e-9, 1e-6: 7e-7, 1e-8: 9e-3, 1e-9: the factorisation fails (SuperLU and CHOLMOD); a sliver
# of ratio 1e-10 embedded in the icosphere: 3e-9.
_SLIVER_TOL = 1e-5
# Largest bounding-box side a mesh may span: squared areas (side**4) stay inside float64's range
# (1e-308..1e308) with a wide margin, also in code that works on source units.
_SCALE_RANGE = (1e-50, 1e50)
# A vertex no face uses counts as "far" (reported with a warning) beyond this many diagonals of the
# faces' bounding box: a scan's stray points, not a detail of the model.
_FAR = 1.0
# icosphere(level) has 20 * 4**level faces: level 7 is 327,680 faces (about 1 s to build, 40 MB);
# level 8 (1.3M faces) is past what the renderer and solver handle interactively.
_MAX_ICOSPHERE_LEVEL = 7
# Mesh.thumbnail draws polygons up to this many faces, samples beyond: measured here, PIL draws about
# 37k polygons a second (5k faces 0.14 s, 82k faces 2.2 s), and at 20k faces most faces are already
# a pixel or two in a 256-pixel image.
_THUMBNAIL_POLYGONS = 20_000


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
    isolated_vertices: np.ndarray  # (I,) vertices no kept face references (the solver keeps them fixed)
    # (S,) file face ids of slivers (see face_defects); dropped when repaired
    sliver_faces: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    # (U,) ids (as read) of vertices no face uses: dropped when repaired, kept (isolated) otherwise
    dropped_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    # (R,) the subset of dropped_vertices farther than one faces' bounding-box diagonal from it
    far_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    # (W,) file face ids wound against the rest of their connected piece: reversed when repaired
    flipped_faces: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def merged_vertices(self) -> int:
        return self.n_file_vertices - len(self.dropped_vertices) * self.repaired - self.n_vertices

    def repairs(self) -> str:
        """What repair changed (or found, when not repairing), in a few words: 'nothing' if clean."""
        action = "dropped" if self.repaired else "found"
        parts = [f"{self.merged_vertices} duplicate vertices merged"] if self.merged_vertices else []
        for count, what in ((len(self.degenerate_faces), "degenerate faces"), (len(self.sliver_faces), "sliver faces"),
                            (len(self.dropped_vertices), "vertices no face uses")):
            if count:
                parts.append(f"{count} {what} {action}")
        if len(self.far_vertices):
            parts.append(f"{len(self.far_vertices)} of them far away")
        if len(self.flipped_faces):
            parts.append(f"{len(self.flipped_faces)} faces wound against their neighbours "
                         f"{'reversed' if self.repaired else 'found'}")
        return ", ".join(parts) if parts else "nothing"

    def __str__(self) -> str:
        return (
            f"{self.n_vertices} vertices, {self.n_faces} faces, {self.n_components} connected component(s), "
            f"{len(self.non_manifold_edges)} non-manifold edge(s), {self.n_boundary_edges} boundary edge(s), "
            f"{len(self.isolated_vertices)} isolated vertex(es); repair: {self.repairs()}"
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
    file_vertex_map : (K,) int64     the file's own vertex records -> geometry vertex, -1 where dropped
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
    file_vertex_map: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.index_map is None:
            self.index_map = np.arange(len(self.vertices), dtype=np.int64)
        if self.file_faces is None:
            self.file_faces = self.faces
        if self.face_map is None:
            self.face_map = np.arange(len(self.faces), dtype=np.int64)
        if self.file_vertex_map is None:
            self.file_vertex_map = self.index_map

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
    ) -> Mesh:
        """Build a mesh from arrays in one layout (the "file" layout); repair as in :meth:`load`.

        vertices : (M,3) float, faces : (F,3) int, uv : (M,2) | None, vertex_colors : (M,3|4) | None.
        ``name`` is used in error messages.
        """
        V = _as_vertices(vertices, name)
        F = _as_faces(faces, len(V), name)
        uv = None if uv is None else _as_per_vertex(uv, len(V), 2, "uv", name).astype(np.float64)
        if uv is not None and not np.isfinite(uv).all():
            bad = np.flatnonzero(~np.isfinite(uv).all(axis=1))
            raise MeshError(f"{name}: {len(bad)} of {len(uv)} uv rows are NaN/inf (first ids {bad[:5].tolist()}); "
                            "give finite texture coordinates, or uv=None for an untextured mesh")
        colors = None if vertex_colors is None else _as_colors(vertex_colors, len(V), name)
        return cls._assemble(V, F, uv, texture, colors, None, repair, name, None, frozenset())

    @classmethod
    def from_trimesh(cls, tm, *, repair: bool = True, name: str = "trimesh.Trimesh") -> Mesh:
        """A ``trimesh.Trimesh`` as a Mesh, its UVs and texture or vertex colours kept (as
        :meth:`from_arrays`)."""
        uv, texture, colors, _ = _visual_of(tm)
        return cls.from_arrays(tm.vertices, tm.faces, uv=uv, texture=texture, vertex_colors=colors, repair=repair,
                               name=name)

    @classmethod
    def load(cls, path, repair: bool = True) -> Mesh:
        """Read OBJ, PLY, OFF, STL, GLB or GLTF. ``repair`` welds duplicates, drops degenerate and
        sliver faces and the vertices no face uses, and winds each connected piece one way (see
        ``mesh.report``); validation errors are raised either way.

        Loads what it can and warns, naming the file, where it leaves something out: a missing or
        unreadable material library or texture (never replaced by a made-up image), UVs with
        NaN/inf values (dropped with the texture, so the mesh is untextured rather than sampled at
        garbage), a scene mixing textured and untextured meshes (loaded untextured)."""
        path = Path(path)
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
            cleaned = _check_obj(data, where)
            if cleaned is not None:  # comments or indentation trimesh misreads: hand it the tidied text
                source, kwargs, data = io.BytesIO(cleaned), {"file_type": "obj"}, cleaned
        elif ext == ".ply":
            as_ascii = _check_ply(data, where)
            if as_ascii is not None:
                source, kwargs, data = io.BytesIO(as_ascii), {"file_type": "ply"}, as_ascii
        bad_side_files = _check_side_files(data, ext, path, where)
        try:
            loaded = trimesh.load(source, process=False, resolver=resolver, **kwargs)
        except Exception as exc:  # trimesh raises many types for a malformed file
            hint = " (a face may reference a vertex the file does not have)" if isinstance(exc, IndexError) else ""
            raise MeshError(f"{where}: unreadable file{hint}: {type(exc).__name__}: {exc}") from exc
        tm = _single_trimesh(loaded, where)
        V = _as_vertices(np.asarray(tm.vertices), where)
        F = _as_faces(np.asarray(tm.faces), len(V), where)
        uv, texture, colors, material = _visual_of(tm)
        if bad_side_files:  # what trimesh made up in place of a missing or unreadable file is not written back
            texture = None
            if "material" in bad_side_files:
                material = None
            elif material is not None:
                _set_texture(material, None)
        if uv is not None:
            uv = _as_per_vertex(uv, len(V), 2, "uv", where).astype(np.float64)
            bad = ~np.isfinite(uv).all(axis=1)
            if bad.any():
                warnings.warn(
                    f"{where}: {int(bad.sum())} of {len(uv)} texture coordinates are NaN/inf (first ids "
                    f"{np.flatnonzero(bad)[:5].tolist()} as read): the UVs and the texture are dropped and the "
                    "mesh loads untextured; fix the UVs (e.g. re-unwrap) in the modelling tool",
                    stacklevel=2,
                )
                uv = texture = material = None
        if colors is not None:
            colors = _as_colors(colors, len(V), where)
        files = frozenset({_real(path)} | resolver.read)
        positions = _file_vertex_positions(data, ext)
        return cls._assemble(V, F, uv, texture, colors, material, repair, where, where, files, positions)

    @classmethod
    def _assemble(cls, V, F, uv, texture, colors, material, repair, where, source, files,
                  file_positions=None) -> Mesh:
        """file_positions : (K,3) the file's own vertex records (OBJ v lines, PLY vertices) when they
        may differ from the vertices trimesh returns (V): matched by position to number them."""
        used = np.zeros(len(V), dtype=bool)
        used[F.reshape(-1)] = True
        lo, hi, diag = _face_frame(V, F, where)
        unused = np.flatnonzero(~used).astype(np.int64)
        outside = np.maximum(np.maximum(lo - V[unused], V[unused] - hi), 0.0)
        far = unused[np.linalg.norm(outside, axis=1) > _FAR * diag]
        if len(far):
            action = "dropped" if repair else "kept as isolated vertices (repair=False)"
            warnings.warn(
                f"{where}: {len(far)} vertex(es) no face uses lie far outside the surface (first ids "
                f"{far[:5].tolist()}, e.g. {V[far[0]].tolist()}, surface box {lo.tolist()} .. "
                f"{hi.tolist()}): stray points, {action}; they take no part in welding, "
                "repair or normalisation",
                stacklevel=3,
            )
        read = V
        if repair and len(unused):  # stray points: out of both layouts
            keep_v = used
            remap = np.cumsum(keep_v) - 1
            V, F = V[keep_v], remap[F]
            uv = None if uv is None else uv[keep_v]
            colors = None if colors is None else colors[keep_v]
        if repair:
            index_map, vertices = _weld(V, lo, diag)
        else:
            index_map, vertices = np.arange(len(V), dtype=np.int64), V
        read_map = np.full(len(read), -1, dtype=np.int64)  # vertices as read -> geometry, -1 if dropped
        read_map[used if repair else slice(None)] = index_map
        if file_positions is None:
            file_vertex_map = read_map
        else:
            match = _match_rows(file_positions, read)
            file_vertex_map = np.where(match >= 0, read_map[match], -1)
        geo_faces = index_map[F]
        degenerate, slivers = _face_defects(vertices, geo_faces, lo, diag)
        keep = np.ones(len(F), dtype=bool)
        if repair:
            keep[degenerate] = False
            keep[slivers] = False
        if not keep.any():
            raise MeshError(
                f"{where}: all {len(F)} faces are degenerate ({len(degenerate)} of zero area) or slivers "
                f"({len(slivers)} thinner than {_SLIVER_TOL:g} of their longest edge and not part of a "
                "well-shaped surface); there is no surface to deform"
            )
        faces = geo_faces[keep]
        face_map = np.flatnonzero(keep).astype(np.int64)
        flip = _misoriented(faces, len(vertices))
        if flip.any():
            flipped = face_map[flip]
            action = ("reversed in both layouts (face order and corners kept)" if repair
                      else "kept as given (repair=False)")
            warnings.warn(
                f"{where}: {len(flipped)} of {len(faces)} faces are wound against the rest of their connected "
                f"piece (first file face ids {flipped[:5].tolist()}): {action}; the renderer's normals and the "
                "solver's per-face frames assume one winding",
                stacklevel=3,
            )
            if repair:
                faces = faces.copy()
                faces[flip] = faces[flip][:, [0, 2, 1]]
                F = F.copy()
                F[flipped] = F[flipped][:, [0, 2, 1]]
        else:
            flipped = np.zeros(0, np.int64)
        report = _diagnose(vertices, faces, len(V) + len(unused) * repair, len(F), degenerate, repair)
        report.sliver_faces, report.dropped_vertices, report.far_vertices = slivers, unused, far
        report.flipped_faces = flipped
        return cls(
            vertices=vertices,
            faces=faces,
            uv=uv,
            texture=texture,
            vertex_colors=colors,
            source=source,
            index_map=index_map,
            file_faces=F,
            face_map=face_map,
            material=material,
            report=report,
            source_files=files,
            file_vertex_map=file_vertex_map,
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
        """Map 0-based vertex ids in the file's own numbering (e.g. picked in Blender or MeshLab) to
        geometry vertex ids: ``file_vertex_map[ids]``.

        The ids count the file's vertex records (OBJ ``v`` lines, PLY vertices) in file order, also
        those no face uses; those have no geometry id (raises MeshError naming them)."""
        ids = np.asarray(file_vertex_ids, dtype=np.int64)
        n = self.n_file_vertex_ids
        if ids.size and (ids.min() < 0 or ids.max() >= n):
            bad = ids[(ids < 0) | (ids >= n)]
            raise MeshError(f"{self._where()}: file vertex ids {bad[:5].tolist()} are out of range: the file has "
                            f"{n} vertices, 0-based ids 0..{n - 1}")
        mapped = self.file_vertex_map[ids]
        gone = ids[mapped < 0]
        if gone.size:
            raise MeshError(
                f"{self._where()}: file vertex id(s) {np.unique(gone)[:5].tolist()} (0-based) belong to no face and "
                "were dropped on load; pick vertices of the surface"
            )
        return mapped

    @property
    def n_file_vertex_ids(self) -> int:
        """How many vertices the file's own numbering counts (see :meth:`to_geometry_ids`)."""
        return len(self.file_vertex_map)

    def normalized(self) -> tuple[Mesh, Normalization]:
        """A copy in the unit box around the bounding-box centre (largest side 1, so coordinates lie in
        [-0.5, 0.5]) and the :class:`Normalization` that undoes it.

        The box is that of the vertices faces use; isolated vertices (kept with repair=False) may lie
        outside it."""
        used = self.vertices[np.unique(self.faces)] if len(self.faces) else self.vertices
        lo, hi = used.min(axis=0), used.max(axis=0)
        side = float((hi - lo).max())
        if side <= 0.0:
            raise MeshError(f"{self._where()}: all vertices coincide; cannot normalise")
        norm = Normalization(center=(lo + hi) / 2.0, scale=1.0 / side)
        return dataclasses.replace(self, vertices=norm.apply(self.vertices)), norm

    # ------------------------------------------------------------------ display
    def _summary(self) -> list[tuple[str, str]]:
        report = self.report if self.report is not None else _diagnose(
            self.vertices, self.faces, len(self.vertices), len(self.faces), np.zeros(0, np.int64), False)
        uv = "no" if self.uv is None else "yes"
        texture = "no" if self.texture is None else "yes ({}x{})".format(*getattr(self.texture, "size", ("?", "?")))
        return [
            ("vertices", f"{self.n_vertices:,}"),
            ("faces", f"{self.n_faces:,}"),
            ("components", str(report.n_components)),
            ("boundary edges", f"{report.n_boundary_edges:,}"),
            ("UVs", uv),
            ("texture", texture),
            ("vertex colours", "no" if self.vertex_colors is None else "yes"),
            ("repair", report.repairs() if self.report is not None else "not run"),
        ]

    def __repr__(self) -> str:
        counted = ("vertices", "faces", "components", "boundary edges")
        items = ", ".join(f"{value} {key[:-1] if key == 'components' and value == '1' else key}" if key in counted
                          else f"{key}: {value}" for key, value in self._summary())
        name = f"{Path(self.source).name!r}, " if self.source else ""
        return f"Mesh({name}{items})"

    def _repr_html_(self) -> str:
        import html

        rows = "".join(f"<tr><th style='text-align:left'>{html.escape(k)}</th><td style='text-align:left'>"
                       f"{html.escape(v)}</td></tr>" for k, v in self._summary())
        title = html.escape(self.source or "Mesh")
        image = base64.b64encode(self.thumbnail()).decode()
        return (
            f"<div style='display:flex;gap:1em;align-items:flex-start'><img src='data:image/png;base64,{image}' "
            f"alt='mesh thumbnail' width='128' height='128'/><div><b>{title}</b><table>{rows}</table></div></div>"
        )

    def thumbnail(self, size: int = 128, vertices=None) -> bytes:
        """PNG bytes of a small flat-shaded view (from the front-right, slightly above).

        A sketch for notebook reprs that needs no torch (this module sits below the renderer): PIL
        polygons drawn far to near up to 20k faces, beyond that the nearest of seven samples per face
        in each pixel. vertices : (N,3) positions to show instead of ``self.vertices``."""
        from PIL import Image, ImageDraw

        V = self.vertices if vertices is None else self._checked_override(vertices)
        F = self.faces
        used = V[np.unique(F)]
        center = (used.min(axis=0) + used.max(axis=0)) / 2.0
        scale = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0))) or 1.0
        azimuth, elevation = np.radians(35.0), np.radians(20.0)  # y up, as the renderer's cameras
        ca, sa, ce, se = np.cos(azimuth), np.sin(azimuth), np.cos(elevation), np.sin(elevation)
        rotate = np.array([[ca, 0.0, -sa], [-sa * se, ce, -ca * se], [sa * ce, se, ca * ce]])
        X = (V - center) / scale @ rotate.T  # view coordinates: x right, y up, z towards the viewer
        tri = X[F]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        lengths = np.linalg.norm(normals, axis=1)
        shade = np.abs(normals[:, 2]) / np.where(lengths > 0, lengths, 1.0)  # two-sided head light
        supersample = 2
        pixels = size * supersample
        xy = (tri[:, :, :2] * np.array([1.0, -1.0]) * 0.95 + 0.5) * pixels
        grey = (60 + 170 * shade).astype(np.uint8)
        if len(F) <= _THUMBNAIL_POLYGONS:
            image = Image.new("RGB", (pixels, pixels), (255, 255, 255))
            draw = ImageDraw.Draw(image)
            for f in np.argsort(tri[:, :, 2].mean(axis=1)):  # far faces first
                g = int(grey[f])
                draw.polygon([tuple(p) for p in xy[f]], fill=(g, g, min(255, g + 20)))
        else:  # dense: splat corners, edge midpoints and centre of each face, the nearest sample per pixel
            weights = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [.5, .5, 0], [0, .5, .5], [.5, 0, .5], [1 / 3] * 3])
            points = (weights @ np.concatenate([xy, tri[:, :, 2:]], axis=2)).reshape(-1, 3)  # (7F,3)
            values = np.repeat(grey, len(weights))
            px = np.clip(points[:, :2].astype(np.int64), 0, pixels - 1)
            flat = px[:, 1] * pixels + px[:, 0]
            order = np.lexsort((-points[:, 2], flat))  # by pixel, nearest first
            first = order[np.r_[True, flat[order][1:] != flat[order][:-1]]]
            canvas = np.full((pixels * pixels, 3), 255, np.uint8)
            canvas[flat[first]] = np.stack([values[first], values[first], np.minimum(255, values[first] + 20)], axis=1)
            image = Image.fromarray(canvas.reshape(pixels, pixels, 3))
        buffer = io.BytesIO()
        image.resize((size, size), Image.LANCZOS).save(buffer, format="PNG")
        return buffer.getvalue()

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
    if not 0 <= subdivisions <= _MAX_ICOSPHERE_LEVEL:
        raise MeshError(
            f"icosphere: subdivisions must be 0..{_MAX_ICOSPHERE_LEVEL} (20 * 4**level faces: level "
            f"{_MAX_ICOSPHERE_LEVEL} has {20 * 4**_MAX_ICOSPHERE_LEVEL:,}), got {subdivisions}; for a denser "
            "sphere load a mesh file"
        )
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


def _weld(V: np.ndarray, lo: np.ndarray, diag: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge coincident vertices; ids keep the order of first occurrence. Returns (index_map, welded).

    lo : (3,) and diag: the faces' bounding-box corner and diagonal (see :func:`_face_frame`)."""
    keys = np.round((V - lo) / (_WELD_TOL * diag)).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index_map = rank[inverse.reshape(-1)].astype(np.int64)
    return index_map, V[first[order]]


def _face_frame(V: np.ndarray, F: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(lo (3,), hi (3,), diagonal) of the bounding box of the vertices faces use.

    Raises MeshError for a surface too small or too large to compute with (see ``_SCALE_RANGE``) and
    for faces whose corners all coincide."""
    used = V[np.unique(F)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        side = float(np.max(hi - lo))
        diag = float(np.linalg.norm((hi - lo) / side)) * side if 0.0 < side < np.inf else side
    if side == 0.0:
        raise MeshError(
            f"{where}: all {len(F)} faces are degenerate (every corner lies at {lo.tolist()}); there is no "
            "surface to deform"
        )
    small, large = _SCALE_RANGE
    if not (small <= side <= large and np.isfinite(diag)):
        raise MeshError(
            f"{where}: the surface spans {side:.3g} units (largest bounding-box side), outside the "
            f"{small:g}..{large:g} this package computes with; the coordinates are likely in a wrong unit: "
            "rescale them (e.g. Mesh.from_arrays(V * s, F) with s bringing the size near 1) before loading"
        )
    return lo, hi, diag


def _face_defects(V: np.ndarray, F: np.ndarray, lo: np.ndarray, diag: float) -> tuple[np.ndarray, np.ndarray]:
    """(degenerate, slivers): (D,), (S,) int64 face ids. See :func:`face_defects`."""
    X = (V - lo) / diag  # scale-free: thresholds relative to the faces' bounding-box diagonal
    a, b, c = X[F[:, 0]], X[F[:, 1]], X[F[:, 2]]
    double_areas = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest2 = np.max(np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)]), axis=0)
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    degenerate = repeated | (double_areas <= DEGENERATE_TOL)
    thin = ~degenerate & (double_areas < _SLIVER_TOL * longest2)
    if not thin.any():
        return np.flatnonzero(degenerate).astype(np.int64), np.zeros(0, np.int64)
    # a thin face is harmless where its three corners already lie in one piece of well-shaped faces
    labels = vertex_components(F[~degenerate & ~thin], len(V))[0]
    la, lb, lc = labels[F[:, 0]], labels[F[:, 1]], labels[F[:, 2]]
    embedded = (la >= 0) & (la == lb) & (lb == lc)
    return np.flatnonzero(degenerate).astype(np.int64), np.flatnonzero(thin & ~embedded).astype(np.int64)


def face_defects(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Faces the Poisson solve cannot use: (degenerate (D,), slivers (S,)) int64 face ids.

    vertices : (N,3) float, faces : (F,3) int. Degenerate: a repeated corner, or twice the area at
    most 1e-14 of the squared bounding-box diagonal (of the vertices faces use). Sliver: height under
    1e-5 of the longest edge, unless all three corners lie in one connected piece of well-shaped
    faces (then the face only stiffens that piece). ``Mesh`` drops both when repairing; the solver
    refuses them."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    lo, _, diag = _face_frame(V, F, "face_defects")
    return _face_defects(V, F, lo, diag)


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


def _misoriented(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """(F,) bool: the faces to reverse so that each connected piece is wound one way.

    Faces connect across edges shared by exactly two faces; a pair is consistent when it runs the
    shared edge in opposite directions. Per piece the majority winding is kept. A non-orientable
    piece (a Moebius strip) has no consistent winding and is left as it is."""
    n = len(F)
    half = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)  # (3F,2) directed edges
    face = np.repeat(np.arange(n), 3)
    key = np.sort(half, axis=1)
    key = key[:, 0] * np.int64(n_vertices) + key[:, 1]
    order = np.argsort(key, kind="stable")
    key, half, face = key[order], half[order], face[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    a = starts[counts == 2]
    b = a + 1
    same = half[a, 0] == half[b, 0]  # both faces run the edge the same way: one of them is reversed
    flip = np.zeros(n, dtype=bool)
    if not same.any():
        return flip
    fa, fb = face[a], face[b]
    base = sp.coo_matrix((np.ones(len(a)), (fa, fb)), shape=(n, n))
    _, piece = connected_components(base, directed=False)
    # the double cover: node f is face f as wound, f + n face f reversed; its two sheets are the
    # piece's two consistent windings, one sheet when none exists
    rows = np.concatenate([fa, fa + n])
    cols = np.concatenate([np.where(same, fb + n, fb), np.where(same, fb, fb + n)])
    cover = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * n, 2 * n))
    _, sheet = connected_components(cover, directed=False)
    _, first = np.unique(piece, return_index=True)
    reference = sheet[first][piece]
    orientable = (sheet[first] != sheet[first + n])[piece]
    flip = (sheet[:n] != reference) & orientable
    size = np.bincount(piece)
    minority = np.bincount(piece, weights=flip) * 2 > size
    return flip ^ (minority[piece] & orientable)


def _match_rows(P: np.ndarray, V: np.ndarray) -> np.ndarray:
    """(K,) index of the first row of V equal to each row of P, -1 where none is."""
    both = np.concatenate([V, P]).astype(np.float64) + 0.0  # -0.0 and 0.0 as one
    _, inverse = np.unique(both, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    first = np.full(inverse.max() + 1, -1, dtype=np.int64)
    first[inverse[:len(V)][::-1]] = np.arange(len(V))[::-1]
    return first[inverse[len(V):]]


def _file_vertex_positions(data: bytes, ext: str) -> np.ndarray | None:
    """(K,3) the file's own vertex records in file order for OBJ and PLY, whose vertices trimesh
    splits at UV seams and drops when no face uses them; None for the other formats."""
    if ext == ".obj":
        rows = [line.split()[1:4] for line in _OBJ_COMMENT.sub("", data.decode("utf-8", errors="replace")).splitlines()
                if line.lstrip().startswith(("v ", "v\t"))]
        return np.array(rows, dtype=np.float64).reshape(-1, 3)
    if ext == ".ply":
        stream = io.BytesIO(data)
        try:
            elements, is_ascii, _ = _ply._parse_header(stream)
            (_ply._ply_ascii if is_ascii else _ply._ply_binary)(elements, stream)
            columns = elements["vertex"]["data"]
            return np.column_stack([np.asarray(columns[c], dtype=np.float64).reshape(-1) for c in "xyz"])
        except Exception:  # a layout trimesh reads in another way: its own order stands
            return None
    return None


def _check_side_files(data: bytes, ext: str, path: Path, where: str) -> set:
    """Warn about each material library or texture the file names that is missing or unreadable
    (trimesh drops these without a word, or puts a made-up image in place of the material).
    Returns what was lost: {"material"} when a material library is missing, {"texture"} for a
    texture alone, empty when everything is there."""
    from PIL import Image

    lost = set()
    folder = path.parent

    def texture(name: str, named_in: str) -> None:
        file = folder / name
        try:
            with Image.open(file) as image:
                image.load()  # a truncated file opens lazily and fails only here
        except FileNotFoundError:
            problem = "is missing"
        except Exception as exc:  # PIL raises many types for a damaged image
            problem = f"is unreadable ({type(exc).__name__}: {exc})"
        else:
            return
        lost.add("texture")
        warnings.warn(f"{where}: the texture {file} ({named_in}) {problem}: the mesh loads with its UVs but no "
                      "texture, and is written back without one; put the image there or fix the reference",
                      stacklevel=4)

    if ext == ".obj":
        text = data.decode("utf-8", errors="replace")
        found = re.search(r"^[ \t]*mtllib[ \t]+(.+?)[ \t]*$", text, flags=re.M)
        if found is None:  # trimesh reads the first mtllib only
            return lost
        library = folder / found.group(1)
        try:
            mtl = library.read_text(encoding="utf-8", errors="replace")
        except OSError as exc:
            problem = "is missing" if isinstance(exc, FileNotFoundError) else f"is unreadable ({exc.strerror})"
            warnings.warn(f"{where}: its material library {library} (mtllib) {problem}: the mesh loads with its "
                          "UVs but no material or texture, and is written back with a plain material; put the "
                          ".mtl file beside it", stacklevel=3)
            return {"material"}
        for line in mtl.splitlines():
            words = line.split(None, 1)
            if len(words) == 2 and words[0].lower() == "map_kd":
                texture(words[1].strip(), f"map_Kd in {library.name}")
    elif ext == ".ply":
        header = data[:data.find(b"end_header")].decode("ascii", errors="replace")
        found = re.search(r"^comment TextureFile (.+?)\s*$", header, flags=re.M)
        if found is not None:
            texture(found.group(1), "the header's TextureFile comment")
    return lost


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


# ---------------------------------------------------------------------- file checks before trimesh
# trimesh reads OBJ and ASCII PLY data as number blocks, so a malformed line shifts or drops data
# silently, or fails with a numpy message naming no line. These checks name the line instead.
_OBJ_COMMENT = re.compile(r"#.*")


def _obj_plainly_valid(lines: list[str]) -> bool:
    """The common case checked in bulk with numpy: no indentation or trailing comments, every v/vt/vn
    line of one width with numbers, every face of >= 3 corners of one form with positive indices in
    range. False sends the file to the line-by-line check (which names the line, or passes it)."""
    if any(line[:1] in (" ", "\t") for line in lines):
        return False
    counts = {}
    for key, (least, most) in (("v", (3, 7)), ("vt", (1, 3)), ("vn", (3, 3))):
        group = [line for line in lines if line.startswith(key + " ")]
        counts[key] = len(group)
        if not group:
            continue
        tokens = np.array(" ".join(group).split())
        width = len(tokens) // len(group)
        if len(tokens) % len(group) or not least <= width - 1 <= most or "#" in "".join(group):
            return False
        table = tokens.reshape(len(group), width)
        if (table[:, 0] != key).any() or (table[:, 1:] == key).any():
            return False
        try:
            table[:, 1:].astype(np.float64)
        except ValueError:
            return False
    faces = [line for line in lines if line.startswith("f ")]
    if not faces:
        return True
    tokens = np.array(" ".join(faces).split())
    starts = np.flatnonzero(tokens == "f")
    if len(starts) != len(faces) or np.diff(np.append(starts, len(tokens))).min() < 4 or "#" in "".join(faces):
        return False
    corners = tokens[tokens != "f"]
    if "/" in corners[0]:
        parts = [c.split("/") for c in corners.tolist()]
        width = len(parts[0])
        if width > 3 or any(len(p) != width for p in parts):
            return False
        table = np.array(parts)
    else:
        width, table = 1, corners[:, None]
    for column, key in zip(range(width), ("v", "vt", "vn")):
        cells = table[:, column]
        if (cells == "").all() and column > 0:
            continue
        try:
            index = cells.astype(np.int64)
        except ValueError:
            return False
        if index.min() < 1 or index.max() > counts[key]:
            return False
    return True


def _check_obj(data: bytes, where: str) -> bytes | None:
    """Validate OBJ text line by line; returns a tidied copy when trimesh would misread the layout
    (indented lines, comments after data), else None. Raises MeshError naming the line."""
    lines = data.decode("utf-8", errors="replace").splitlines()
    if _obj_plainly_valid(lines):
        return None
    counts = {"v": 0, "vt": 0, "vn": 0}
    for line in lines:
        head = line.lstrip()[:3]
        for key in ("v ", "vt ", "vn "):
            if head.startswith(key) or head.startswith(key.strip() + "\t"):
                counts[key.strip()] += 1
    seen = {"v": 0, "vt": 0, "vn": 0}
    v_width = None
    tidy = False
    for number, line in enumerate(lines, start=1):
        stripped = _OBJ_COMMENT.sub("", line).strip()
        if stripped != line.rstrip("\r\n") and stripped:
            tidy = True
        if not stripped:
            continue
        key, *tokens = stripped.split()
        if key in ("v", "vt", "vn"):
            least, most = {"v": (3, 7), "vt": (1, 3), "vn": (3, 3)}[key]
            for t in tokens:
                try:
                    float(t)
                except ValueError:
                    hint = " (a decimal comma? OBJ uses '.')" if "," in t else ""
                    raise MeshError(f"{where}: line {number} {line.strip()!r}: {t!r} is not a number{hint}") from None
            if not least <= len(tokens) <= most:
                raise MeshError(
                    f"{where}: line {number} {line.strip()!r}: a '{key}' line needs {least}"
                    f"{'' if least == most else f'..{most}'} numbers, got {len(tokens)}"
                )
            if key == "v":
                if v_width is not None and len(tokens) != v_width:
                    raise MeshError(
                        f"{where}: line {number} {line.strip()!r}: {len(tokens)} numbers where the earlier "
                        f"vertex lines have {v_width}; give every vertex the same fields"
                    )
                v_width = len(tokens)
            seen[key] += 1
        elif key == "f":
            if len(tokens) < 3:
                raise MeshError(
                    f"{where}: line {number} {line.strip()!r}: a face needs at least 3 vertices, got "
                    f"{len(tokens)}; remove the line or complete the face"
                )
            forms = {tuple(bool(part) for part in t.split("/")) for t in tokens}
            if len(forms) > 1:
                raise MeshError(
                    f"{where}: line {number} {line.strip()!r}: the corners mix index forms (v, v/vt, v//vn, "
                    "v/vt/vn); give every corner of a face the same form"
                )
            for t in tokens:
                parts = t.split("/")
                if len(parts) > 3 or not parts[0]:
                    raise MeshError(f"{where}: line {number} {line.strip()!r}: {t!r} is not a face corner (v[/vt[/vn]])")
                for part, what in zip(parts, ("v", "vt", "vn")):
                    if not part:
                        continue
                    try:
                        index = int(part)
                    except ValueError:
                        raise MeshError(
                            f"{where}: line {number} {line.strip()!r}: {part!r} is not an integer index"
                        ) from None
                    label = {"v": "vertex", "vt": "texture coordinate", "vn": "normal"}[what]
                    if index == 0:
                        raise MeshError(
                            f"{where}: line {number} {line.strip()!r}: {label} index 0; OBJ indices start at 1 "
                            "(negative ones count back from the latest)"
                        )
                    # positive indices may point ahead (trimesh reads all vertices first); negative
                    # ones count back from the vertices seen so far
                    total = counts[what] if index > 0 else seen[what]
                    if abs(index) > total:
                        raise MeshError(
                            f"{where}: line {number} {line.strip()!r}: {label} index {index} but the file has "
                            f"{counts[what]} {what} line(s)"
                            + (f" ({seen[what]} before this line)" if index < 0 else f" (valid 1..{counts[what]})")
                        )
    if not tidy:
        return None
    return "\n".join(_OBJ_COMMENT.sub("", line).strip() for line in lines).encode()


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _check_ply(data: bytes, where: str) -> bytes | None:
    """Check that the PLY data holds exactly the elements its header declares (ASCII and binary).

    Raises MeshError naming the counts for a truncated file, data left over, or a line whose number
    of values does not fit its element; and for a file of edges only. A header this cannot parse is
    left to trimesh (which then reports it unreadable). Returns an ASCII copy of a binary file whose
    faces have different lengths (trimesh's binary reader assumes one), else None."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        return None
    body_start = data.find(b"\n", end)
    body_start = len(data) if body_start < 0 else body_start + 1
    fmt, elements = None, []  # elements: [name, count, [(kind, types...)]]
    for raw in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), []])
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append(("list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
            elif words[0] == "property":
                elements[-1][2].append(("scalar", _PLY_TYPES[words[1]]))
        except (IndexError, KeyError, ValueError):
            return None
    declared = "element counts " + ", ".join(f"{name} {count}" for name, count, _ in elements)
    faces = sum(count for name, count, _ in elements if name == "face")
    edges = sum(count for name, count, _ in elements if name == "edge")
    if edges and not faces:
        raise MeshError(
            f"{where}: holds {edges} edges and no faces (a wireframe; header {declared}); MeshUp deforms "
            "surfaces, export the mesh with its faces"
        )
    if fmt == "ascii":
        _check_ply_ascii(data[body_start:], elements, declared, data[:body_start].count(b"\n"), where)
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        if not _check_ply_binary(data[body_start:], elements, declared, order, where):
            return _binary_ply_as_ascii(data[:body_start], data[body_start:], elements, order)
    return None


def _check_ply_ascii(body: bytes, elements, declared: str, header_lines: int, where: str) -> None:
    lines = [(n, line.split()) for n, line in enumerate(body.decode("ascii", errors="replace").splitlines(),
                                                       start=header_lines + 1) if line.strip()]
    expected = sum(count for _, count, _ in elements)
    if len(lines) != expected:
        what = "truncated: the data ends early" if len(lines) < expected else "the header's counts disagree with the data"
        raise MeshError(
            f"{where}: {what}: the header declares {declared} ({expected} data lines) but the file has "
            f"{len(lines)}; fix the element counts in the header or re-export the file"
        )
    at = 0
    for name, count, props in elements:
        for k in range(count):
            number, values = lines[at + k]
            need = 0
            for prop in props:
                if prop[0] == "list":
                    length = values[need] if need < len(values) else "nothing"
                    if not (isinstance(length, str) and length.isdigit()):
                        raise MeshError(
                            f"{where}: line {number} ({name} {k + 1} of {count}): the list length is {length!r}, "
                            f"not a count; the header's {declared} disagree with the data"
                        )
                    if name == "face" and int(length) < 3:
                        raise MeshError(
                            f"{where}: line {number} (face {k + 1} of {count}) has {length} corner(s), a face needs "
                            f"at least 3: the header's {declared} disagree with the data, or the file holds faces "
                            "of 1-2 vertices"
                        )
                    need += int(length)
                need += 1
            if need != len(values):
                raise MeshError(
                    f"{where}: line {number} ({name} {k + 1} of {count}) has {len(values)} values where its "
                    f"element takes {need}; the header's {declared} disagree with the data"
                )
        at += count


def _check_ply_binary(body: bytes, elements, declared: str, order: str, where: str) -> bool:
    """Raise MeshError unless the data has the declared size and every face at least 3 corners;
    returns whether every list element has rows of one length, the only layout trimesh's binary
    reader reads correctly."""
    at, uniform = 0, True
    for name, count, props in elements:
        if all(p[0] == "scalar" for p in props):
            at += count * sum(np.dtype(p[1]).itemsize for p in props)
        else:
            at, same, short = _walk_ply_lists(body, at, count, props, order, 3 if name == "face" else 0)
            uniform &= same
            if short is not None and at <= len(body):
                raise MeshError(
                    f"{where}: face {short[0] + 1} of {count} has {short[1]} corner(s), a face needs at least 3: "
                    f"the header's {declared} disagree with the data, or the file holds faces of 1-2 vertices"
                )
        if at > len(body):
            raise MeshError(
                f"{where}: truncated: the header declares {declared} but the data ends inside the "
                f"{name} element ({len(body)} bytes of data); re-export the file"
            )
    extra = body[at:]
    if extra:  # trimesh's reader, too, wants the exact size
        raise MeshError(
            f"{where}: the header's counts disagree with the data: {len(extra)} bytes are left after the "
            f"elements the header declares ({declared}); fix the element counts or re-export the file"
        )
    return uniform


def _walk_ply_lists(body, at, count, props, order, min_items) -> tuple[int, bool, tuple | None]:
    """(byte offset after ``count`` rows of an element with list properties, whether all rows have
    one length, (row, length) of the first list shorter than ``min_items`` or None); the offset is
    past the end when the data runs out."""
    sizes = [(p[0], np.dtype(order + p[1]), None if p[0] == "scalar" else np.dtype(order + p[2])) for p in props]
    if len(sizes) == 1 and count:  # the usual face element: try rows of one length first
        _, count_t, item_t = sizes[0]
        if at + count_t.itemsize <= len(body):
            first = int(np.frombuffer(body, count_t, 1, at)[0])
            row = count_t.itemsize + first * item_t.itemsize
            if first >= min_items and at + row * count <= len(body):
                lengths = np.ndarray((count,), count_t, body, at, (row,))
                if (lengths == first).all():
                    return at + row * count, True, None
    short = None
    for k in range(count):
        for kind, t, item in sizes:
            if kind == "scalar":
                at += t.itemsize
                continue
            if at + t.itemsize > len(body):
                return len(body) + 1, False, short
            n = int(np.frombuffer(body, t, 1, at)[0])
            if n < min_items and short is None:
                short = (k, n)
            at += t.itemsize + n * item.itemsize
    return at, False, short


def _binary_ply_as_ascii(header: bytes, body: bytes, elements, order: str) -> bytes:
    """The same PLY in ASCII (float32 values written exactly), for trimesh to read mixed-length faces."""
    lines, at = [], 0
    for _, count, props in elements:
        for _ in range(count):
            row = []
            for prop in props:
                t = np.dtype(order + prop[1])
                value = np.frombuffer(body, t, 1, at)[0]
                at += t.itemsize
                if prop[0] == "scalar":
                    row.append(repr(float(value)) if t.kind == "f" else str(int(value)))
                    continue
                item, n = np.dtype(order + prop[2]), int(value)
                items = np.frombuffer(body, item, n, at)
                at += n * item.itemsize
                row += [str(n)] + [repr(float(v)) if item.kind == "f" else str(int(v)) for v in items]
            lines.append(" ".join(row))
    header = re.sub(rb"format binary_(little|big)_endian", b"format ascii", header)
    return header + "\n".join(lines).encode() + b"\n"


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
    joined = trimesh.util.concatenate(meshes)
    textured = [m for m in meshes if _visual_of(m)[0] is not None]
    if textured and _visual_of(joined)[0] is None:
        def names(group):
            return ", ".join(repr(m.metadata.get("name", "?")) for m in group[:3]) + (", ..." if len(group) > 3 else "")
        plain = [m for m in meshes if _visual_of(m)[0] is None]
        warnings.warn(
            f"{where}: {len(textured)} of its {len(meshes)} meshes are textured ({names(textured)}) and "
            f"{len(plain)} are not ({names(plain)}); one Mesh holds one UV set for all of them, so the "
            "textures and UVs are dropped and the meshes load untextured; give every mesh UVs and a "
            "texture, or export the textured part on its own",
            stacklevel=3,
        )
    return joined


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
