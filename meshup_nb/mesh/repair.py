"""Validation and repair: from one vertex layout (as a file or array gives it) to the welded
geometry and its :class:`RepairReport`.

:func:`repaired_layouts` welds duplicates, drops degenerate and sliver faces and the vertices no
face uses, winds each connected piece one way, and numbers the file's own vertex records. Every
threshold uses the bounding box of the vertices faces use (:func:`face_frame`), so one stray point
far away changes nothing.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from meshup_nb.mesh.checks import MeshError
from meshup_nb.mesh.geometry import double_areas_and_normals, squared_edge_lengths, vertex_components

__all__ = ["DEGENERATE_TOL", "RepairReport", "diagnose", "face_defects", "face_frame", "repaired_layouts"]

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




def repaired_layouts(V, F, uv, colors, repair: bool, where: str, file_positions=None) -> dict:
    """The geometry and file-layout fields of a ``Mesh`` (vertices, faces, uv, vertex_colors,
    index_map, file_faces, face_map, file_vertex_map, report) from one layout as read.

    V : (M,3), F : (F0,3), uv : (M,2) | None, colors : (M,4) | None, checked already;
    file_positions : (K,3) the file's own vertex records (OBJ v lines, PLY vertices) when they
    may differ from the vertices trimesh returns (V): matched by position to number them.
    Warns (naming ``where``) about far stray points and mis-wound faces, pointing at the caller of
    ``Mesh.load`` / ``Mesh.from_arrays``."""
    used = np.zeros(len(V), dtype=bool)
    used[F.reshape(-1)] = True
    lo, hi, diag = face_frame(V, F, where)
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
    degenerate, slivers = _defects_in_frame(vertices, geo_faces, lo, diag)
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
    report = diagnose(vertices, faces, len(V) + len(unused) * repair, len(F), degenerate, repair)
    report.sliver_faces, report.dropped_vertices, report.far_vertices = slivers, unused, far
    report.flipped_faces = flipped
    return dict(vertices=vertices, faces=faces, uv=uv, vertex_colors=colors, index_map=index_map, file_faces=F,
                face_map=face_map, file_vertex_map=file_vertex_map, report=report)


def _weld(V: np.ndarray, lo: np.ndarray, diag: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge coincident vertices; ids keep the order of first occurrence. Returns (index_map, welded).

    lo : (3,) and diag: the faces' bounding-box corner and diagonal (see :func:`face_frame`)."""
    keys = np.round((V - lo) / (_WELD_TOL * diag)).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index_map = rank[inverse.reshape(-1)].astype(np.int64)
    return index_map, V[first[order]]


def face_frame(V: np.ndarray, F: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, float]:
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


def _defects_in_frame(V: np.ndarray, F: np.ndarray, lo: np.ndarray, diag: float) -> tuple[np.ndarray, np.ndarray]:
    """(degenerate, slivers): (D,), (S,) int64 face ids, thresholds relative to the frame (lo, diag)
    of :func:`face_frame`. See :func:`face_defects`."""
    X = (V - lo) / diag  # scale-free: thresholds relative to the faces' bounding-box diagonal
    double_areas = double_areas_and_normals(X, F)[0]
    longest2 = squared_edge_lengths(X, F).max(axis=1)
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
    lo, _, diag = face_frame(V, F, "face_defects")
    return _defects_in_frame(V, F, lo, diag)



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


def diagnose(V, F, n_file_vertices, n_file_faces, degenerate, repaired) -> RepairReport:
    """The report of a mesh's topology (edges, components, isolated vertices) with the counts given."""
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

