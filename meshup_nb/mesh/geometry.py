"""Per-face and per-edge quantities of a triangle mesh, its connected pieces, and the unit box.

Each is written once here for every layer above (repair, the Poisson solver, geodesics, metrics,
previews, the viewer); the renderer keeps torch versions of the normals for autograd.
V : (N,3) float, F : (F,3) int throughout.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from meshup_nb.mesh.checks import MeshError

__all__ = ["Normalization", "double_areas_and_normals", "edge_length_graph", "squared_edge_lengths", "unit_box",
           "vertex_components"]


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


def unit_box(points, where: str = "unit_box") -> Normalization:
    """The :class:`Normalization` of the bounding box of ``points`` (..., 3): centred on the box's
    centre, its largest side scaled to 1 (coordinates in [-0.5, 0.5]).

    Raises MeshError (naming ``where``) when all points coincide: there is no box to scale."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = P.min(axis=0), P.max(axis=0)
    side = float((hi - lo).max())
    if side <= 0.0:
        raise MeshError(f"{where}: all vertices coincide; cannot normalise")
    return Normalization(center=(lo + hi) / 2.0, scale=1.0 / side)


def double_areas_and_normals(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(twice the area (F,), unit normal (F,3)) of each face, counter-clockwise winding; a face of
    zero area gets a zero normal."""
    a = V[F[:, 0]]
    n = np.cross(V[F[:, 1]] - a, V[F[:, 2]] - a)
    double_areas = np.linalg.norm(n, axis=1)
    return double_areas, n / np.where(double_areas > 0.0, double_areas, 1.0)[:, None]


def squared_edge_lengths(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(F,3) squared length of each face's edges, edge k from corner k to corner k+1 (mod 3)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)], axis=1)


def edge_length_graph(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """(N,N) sparse graph of the mesh's edges, each stored once and weighted by its length, for
    shortest paths along the surface (``scipy.sparse.csgraph.dijkstra(..., directed=False)``).

    Shared by the ROI's proximity prior and the control-vertex brush."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    every = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)  # edge-major, as below
    e, first = np.unique(every, axis=0, return_index=True)
    lengths = np.sqrt(squared_edge_lengths(V, F).T.reshape(-1)[first])
    return sp.coo_matrix((lengths, (e[:, 0], e[:, 1])), shape=(len(V), len(V))).tocsr()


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
