"""The :class:`Mesh` type: a triangle mesh in its geometry and file layouts (see the package
docstring), built from arrays or a file, queried, normalised, shown in notebooks and saved."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from meshup_nb.mesh.checks import MeshError, as_colors, as_faces, as_per_vertex, as_vertices
from meshup_nb.mesh.geometry import Normalization, unit_box, vertex_components
from meshup_nb.mesh.repair import RepairReport, diagnose, repaired_layouts
from meshup_nb.mesh.trimesh_io import FORMATS, encode, read, real_path, visual_of

__all__ = ["Mesh", "icosphere"]

# icosphere(level) has 20 * 4**level faces: level 7 is 327,680 faces (about 1 s to build, 40 MB);
# level 8 (1.3M faces) is past what the renderer and solver handle interactively.
_MAX_ICOSPHERE_LEVEL = 7


@dataclass(eq=False)
class Mesh:
    """A triangle mesh with its visual attributes (see the package docstring for the layouts).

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
        V = as_vertices(vertices, name)
        F = as_faces(faces, len(V), name)
        uv = None if uv is None else as_per_vertex(uv, len(V), 2, "uv", name).astype(np.float64)
        if uv is not None and not np.isfinite(uv).all():
            bad = np.flatnonzero(~np.isfinite(uv).all(axis=1))
            raise MeshError(f"{name}: {len(bad)} of {len(uv)} uv rows are NaN/inf (first ids {bad[:5].tolist()}); "
                            "give finite texture coordinates, or uv=None for an untextured mesh")
        colors = None if vertex_colors is None else as_colors(vertex_colors, len(V), name)
        return cls(texture=texture, **repaired_layouts(V, F, uv, colors, repair, name))

    @classmethod
    def from_trimesh(cls, tm, *, repair: bool = True, name: str = "trimesh.Trimesh") -> Mesh:
        """A ``trimesh.Trimesh`` as a Mesh, its UVs and texture or vertex colours kept (as
        :meth:`from_arrays`)."""
        uv, texture, colors, _ = visual_of(tm)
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
        r = read(path)
        return cls(texture=r.texture, material=r.material, source=str(path), source_files=r.files,
                   **repaired_layouts(r.V, r.F, r.uv, r.colors, repair, str(path), r.positions))

    # ------------------------------------------------------------------ queries
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def components(self) -> np.ndarray:
        """(F,) int64 connected-component label of each face, 0..C-1 (faces sharing a vertex connect)."""
        return vertex_components(self.faces, len(self.vertices))[0][self.faces[:, 0]]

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
        norm = unit_box(used, self._where())
        return dataclasses.replace(self, vertices=norm.apply(self.vertices)), norm

    # ------------------------------------------------------------------ display
    def _summary(self) -> list[tuple[str, str]]:
        report = self.report if self.report is not None else diagnose(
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
        return f"<div><b>{html.escape(self.source or 'Mesh')}</b><table>{rows}</table></div>"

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
        files = encode(V, F, self.uv, self.texture, self.material, self.vertex_colors, path)
        if not overwrite:
            clash = sorted(str(p) for p in files if real_path(p) in self.source_files)
            if clash:
                raise MeshError(
                    f"{path}: refusing to write over the input file(s) {clash} of {self.source}; "
                    "choose another path or pass overwrite=True"
                )
        path.parent.mkdir(parents=True, exist_ok=True)
        for target, data in files.items():
            Path(target).write_bytes(data)
        return path

    def _checked_override(self, vertices) -> np.ndarray:
        V = as_vertices(vertices, f"{self._where()} (vertices override)")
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
