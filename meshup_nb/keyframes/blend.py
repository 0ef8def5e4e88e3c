"""The blend simplex and interpolation over keyframes (paper, "continuous concept space").

A few BSD runs at chosen weight vectors (keyframes) give meshes that share the source's
connectivity, so any weight vector inside their hull is reached by interpolating vertices:
barycentric within the Delaunay cell of the keyframe weights that contains it. Exact at
keyframes, continuous across cells, and cheap enough for a slider (a weighted sum of <= N+1 arrays).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["BlendSpace", "SIMPLEX_GRID_LIMIT", "closed_path", "describe_weights", "simplex_grid", "simplex_grid_size"]

SIMPLEX_GRID_LIMIT = 1_000_000  # ~8 MB per concept as float64: far past any grid of deformation runs


def simplex_grid(n_concepts: int, density: int = 2, *, full: bool = True) -> np.ndarray:
    """Weight vectors on the blend simplex: (K, n_concepts) float64.

    density : divisions per edge (1: corners only, 2: corners + edge midpoints, 4: quarters...).
    full : vectors summing to exactly 1 (the concepts share all the weight); otherwise the whole
        BSD domain sum <= 1, whose extra vertex, all zeros, is the source itself.
    """
    if n_concepts < 1 or density < 1:
        raise ValueError(f"need n_concepts >= 1 and density >= 1, got {n_concepts} and {density}")
    count = simplex_grid_size(n_concepts, density, full=full)
    if count > SIMPLEX_GRID_LIMIT:
        raise ValueError(f"simplex_grid({n_concepts}, {density}) has {count} points, more than {SIMPLEX_GRID_LIMIT}; "
                         f"choose a smaller density")
    return _compositions(n_concepts, density, exact=full).astype(np.float64) / density


def simplex_grid_size(n_concepts: int, density: int, *, full: bool = True) -> int:
    """How many weight vectors ``simplex_grid`` gives: C(density + n - 1, n - 1) summing to 1,
    C(density + n, n) with the sum <= 1 domain."""
    return math.comb(density + n_concepts - 1, n_concepts - 1) if full else math.comb(density + n_concepts, n_concepts)


def _compositions(n: int, total: int, exact: bool) -> np.ndarray:
    """(K, n) int64 tuples of non-negative integers summing to ``total`` (``exact``) or at most it,
    in descending lexicographic order (corners first), built directly rather than filtered from
    all (total+1)^n tuples."""
    if n == 1:
        last = [total] if exact else range(total, -1, -1)
        return np.array(list(last), dtype=np.int64)[:, None]
    blocks = []
    for first in range(total, -1, -1):
        rest = _compositions(n - 1, total - first, exact)
        blocks.append(np.column_stack([np.full(len(rest), first, dtype=np.int64), rest]))
    return np.concatenate(blocks)


class BlendSpace:
    """Vertex interpolation over keyframes.

    weights : (K,n) keyframe weight vectors; vertices : (K,N,3) their meshes (same connectivity).
    source : (N,3) the undeformed vertices (for the naive baseline).
    """

    def __init__(self, weights: np.ndarray, vertices: np.ndarray, source: np.ndarray | None = None, tol: float = 1e-7):
        W = np.asarray(weights, dtype=np.float64)
        Vk = np.asarray(vertices, dtype=np.float32)
        if W.ndim != 2 or Vk.ndim != 3 or Vk.shape[0] != W.shape[0] or Vk.shape[2] != 3:
            raise ValueError(f"need weights (K,n) and vertices (K,N,3) with the same K, got {W.shape} and {Vk.shape}")
        if len(np.unique(np.round(W, 9), axis=0)) != len(W):
            raise ValueError("two keyframes have the same weight vector; keep one of them")
        self.weights, self.vertices, self.source, self.tol = W, Vk, source, tol
        self._origin = W.mean(axis=0)
        _, s, vt = np.linalg.svd(W - self._origin, full_matrices=False)
        rank = int((s > 1e-9).sum())
        self._basis = vt[:rank].T  # (n, rank): coordinates inside the keyframes' affine hull
        coords = (W - self._origin) @ self._basis
        self._coords = coords
        if rank == 1:
            order = np.argsort(coords[:, 0])
            self._order, self._line = order, coords[order, 0]
        elif rank >= 2:
            from scipy.spatial import Delaunay

            self._delaunay = Delaunay(coords)

    @property
    def n_concepts(self) -> int:
        return self.weights.shape[1]

    def coefficients(self, w: Sequence[float], clamp: bool = False) -> np.ndarray:
        """(K,) barycentric coefficients of the keyframes at weight vector w (non-zero on one cell)."""
        w = np.asarray(w, dtype=np.float64)
        if w.shape != (self.n_concepts,):
            raise ValueError(f"weight vector {w.tolist()} has {w.size} entries; this blend space has {self.n_concepts} concepts")
        q = (w - self._origin) @ self._basis
        off_plane = np.linalg.norm(self._origin + self._basis @ q - w)
        if off_plane > 1e-6 and not clamp:
            raise ValueError(
                f"weight vector {w.tolist()} is off the keyframes' plane by {off_plane:.3g} (e.g. the keyframe "
                f"weights all sum to 1 and this one does not); pass clamp=True to project it"
            )
        lam = np.zeros(len(self.weights))
        rank = self._basis.shape[1]
        if rank == 0:
            lam[0] = 1.0
            return lam
        if rank == 1:
            x, line = float(q[0]), self._line
            if (x < line[0] - self.tol or x > line[-1] + self.tol) and not clamp:
                raise self._outside(w)
            x = min(max(x, line[0]), line[-1])
            i = int(np.clip(np.searchsorted(line, x) - 1, 0, len(line) - 2))
            t = (x - line[i]) / (line[i + 1] - line[i])
            lam[self._order[i]], lam[self._order[i + 1]] = 1 - t, t
            return lam
        tri = self._delaunay
        cell = int(tri.find_simplex(q, tol=self.tol))
        if cell < 0:
            if not clamp:
                raise self._outside(w)
            # the nearest keyframe cell: the one whose barycentrics are least negative
            T = tri.transform
            bary = np.einsum("cij,j->ci", T[:, :rank], q - T[:, rank])
            bary = np.concatenate([bary, 1 - bary.sum(1, keepdims=True)], 1)
            cell = int(np.argmax(bary.min(1)))
            b = np.clip(bary[cell], 0, None)
            b /= b.sum()
        else:
            T = tri.transform[cell]
            b = T[:rank] @ (q - T[rank])
            b = np.append(b, 1 - b.sum())
        lam[tri.simplices[cell]] = b
        return lam

    def _outside(self, w) -> ValueError:
        return ValueError(
            f"weight vector {np.asarray(w).tolist()} lies outside the hull of the keyframe weights "
            f"{self.weights.tolist()}; add keyframes there or pass clamp=True"
        )

    def reached(self, w: Sequence[float]) -> np.ndarray:
        """(n,) the weight vector ``interpolate(w, clamp=True)`` shows: the blend of keyframe weights
        it uses (w itself inside the keyframes' hull, the nearest cell's point outside it)."""
        return self.coefficients(w, clamp=True) @ self.weights

    def interpolate(self, w: Sequence[float], clamp: bool = False, out: np.ndarray | None = None) -> np.ndarray:
        """(N,3) float32 vertices at weight vector w."""
        lam = self.coefficients(w, clamp=clamp)
        idx = np.flatnonzero(lam > 1e-12)
        result = np.multiply(self.vertices[idx[0]], np.float32(lam[idx[0]]), out=out)
        for i in idx[1:]:
            result += np.float32(lam[i]) * self.vertices[i]
        return result

    def naive(self, w: Sequence[float]) -> np.ndarray:
        """The paper's naive baseline: blend the single-concept results (corner keyframes) and the
        source linearly, V = sum_j w_j V_j + (1 - sum_j w_j) V_source."""
        w = np.asarray(w, dtype=np.float64)
        V = np.zeros_like(self.vertices[0])
        for j in range(self.n_concepts):
            corner = np.flatnonzero(np.all(np.isclose(self.weights, np.eye(self.n_concepts)[j]), axis=1))
            if corner.size == 0:
                raise ValueError(f"the naive baseline needs the single-concept keyframe of concept {j} (weight 1)")
            V += np.float32(w[j]) * self.vertices[corner[0]]
        rest = 1.0 - w.sum()
        if rest > 1e-9:
            if self.source is None:
                raise ValueError("the naive baseline at sum(w) < 1 needs the source vertices")
            V += np.float32(rest) * self.source.astype(np.float32)
        return V


def closed_path(weights: np.ndarray, frames_per_leg: int = 8) -> np.ndarray:
    """(P, n) a closed path of weight vectors through ``weights`` (K, n) in the order given,
    ``frames_per_leg`` evenly spaced points from each to the next (the morph animation's frames)."""
    pts = list(weights) + [weights[0]]
    path = [a + (b - a) * t for a, b in zip(pts[:-1], pts[1:]) for t in np.linspace(0, 1, frames_per_leg, endpoint=False)]
    return np.array(path)


def _grid_of(weights: np.ndarray) -> int | None:
    """The density d with ``simplex_grid(n, d) == weights``, or None."""
    positive = weights[weights > 1e-12]
    if not positive.size:
        return None
    d = int(round(1.0 / positive.min()))
    n = weights.shape[1]
    if d < 1 or simplex_grid_size(n, d) != len(weights):
        return None
    return d if np.allclose(simplex_grid(n, d), weights, rtol=0, atol=1e-9) else None


def describe_weights(weights: np.ndarray) -> str:
    d = _grid_of(weights)
    if d is not None:
        return f"grid {d} (--grid {d}, simplex_grid({weights.shape[1]}, {d}))"
    shown = np.round(weights[:4], 4).tolist()
    return f"the weights {shown}{' ...' if len(weights) > 4 else ''}"
