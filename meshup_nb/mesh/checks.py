"""Array checks shared by every way a mesh comes in (files, arrays, vertex overrides): each names
the file or call and the problem in a :class:`MeshError`."""
from __future__ import annotations

import numpy as np

__all__ = ["MeshError", "as_colors", "as_faces", "as_per_vertex", "as_vertices"]


class MeshError(ValueError):
    """A mesh that cannot be used: the message names the file (or call) and the problem."""


def as_vertices(vertices, where: str) -> np.ndarray:
    """(N,3) float64 contiguous positions from an array or tensor; MeshError for another shape, none, or NaN/inf."""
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


def as_faces(faces, n_vertices: int, where: str) -> np.ndarray:
    """(F,3) int64 contiguous triangles over ``n_vertices`` vertices; MeshError naming a bad face."""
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


def as_per_vertex(values, n: int, width: int, what: str, where: str) -> np.ndarray:
    """``values`` as an (n, width) array (dtype kept)."""
    a = np.asarray(values)
    if a.shape != (n, width):
        raise MeshError(f"{where}: {what} must have shape ({n},{width}), got {a.shape}")
    return a


def as_colors(colors, n: int, where: str) -> np.ndarray:
    """(n,4) uint8 RGBA from (n,3|4) uint8 or float in [0,1] colours."""
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise MeshError(f"{where}: vertex_colors must have shape ({n},3) or ({n},4), got {c.shape}")
    if np.issubdtype(c.dtype, np.floating):
        c = np.round(np.clip(c, 0.0, 1.0) * 255.0)
    c = c.astype(np.uint8)
    if c.shape[1] == 3:
        c = np.concatenate([c, np.full((n, 1), 255, np.uint8)], axis=1)
    return c

