"""A coarse stand-in for a triangle mesh, for drawing it cheaply while it moves.

V : (N,3) float, F : (F,3) int.
"""
from __future__ import annotations

import numpy as np

from meshup_nb.mesh.geometry import unit_box

__all__ = ["cluster_vertices"]


def cluster_vertices(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A coarse stand-in for a mesh by vertex clustering on a grid (one vertex kept per cell), at
    most ``max_faces`` faces. Its vertices are a subset of the mesh's, so it follows any new
    positions of the mesh: ``V[keep]``.

    vertices : (N,3), faces : (F,3) -> keep : (K,) vertex ids, faces : (F',3) int over keep.
    """
    F = np.asarray(faces, dtype=np.int64)
    X = unit_box(vertices, "cluster_vertices").apply(vertices) + 0.5  # in [0, 1]: cell k of n is [k/n, (k+1)/n)

    def cluster(cells_per_side: float):
        keys = np.floor(X * cells_per_side).astype(np.int64)
        _, first, label = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        G = label.ravel()[F]
        G = G[(G[:, 0] != G[:, 1]) & (G[:, 1] != G[:, 2]) & (G[:, 0] != G[:, 2])]
        _, unique_rows = np.unique(np.sort(G, axis=1), axis=0, return_index=True)
        return first, G[np.sort(unique_rows)]

    lo_res, hi_res = 1.0, float(np.sqrt(max(len(F), 1)))  # finest useful grid: ~one vertex per cell
    best = cluster(lo_res)
    for _ in range(12):  # the face count grows with the grid resolution: bisect for the largest that fits
        mid = 0.5 * (lo_res + hi_res)
        first, G = cluster(mid)
        if len(G) <= max_faces:
            lo_res, best = mid, (first, G)
        else:
            hi_res = mid
    first, G = best
    used = np.unique(G)
    remap = np.full(len(first), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return first[used].astype(np.int64), remap[G]
