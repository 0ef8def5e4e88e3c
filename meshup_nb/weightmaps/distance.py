"""Where a brush reaches: radius-limited surface and straight-line distances from stroke points,
the footprint they give, and the X-mirror map.

Brush distances (``Brush.distance``):

- ``"geodesic"`` (default): the larger of two lower bounds of the surface distance, the straight
  line and the edge path over ``EDGE_PATH_EXCESS``, over the vertices an edge-graph Dijkstra
  limited to ``EDGE_PATH_EXCESS * radius`` reaches from the brush centre. On smooth parts that is
  the straight line (a round footprint, where edge paths alone give a polygon); across a thin gap
  nothing is reached (no edge crosses it), and across a fold the edge path dominates.
  meshup_nb.geodesic's heat method is closer to the true distance but costs 70 ms a query at 41k
  vertices against this one's milliseconds, too slow for a stroke.
- ``"euclidean"``: the straight line, so a brush paints every part within its ball.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from meshup_nb.mesh import edge_length_graph
from meshup_nb.weightmaps.checks import WeightMapError

if TYPE_CHECKING:
    from meshup_nb.weightmaps.brush import Brush

__all__ = ["EDGE_PATH_EXCESS", "SurfaceDistances", "max_union"]

# edge paths overestimate the surface distance by up to 2/sqrt(3) on equilateral meshes and sqrt(2)
# along the unsplit diagonal of right-triangle grids (scans, CAD tessellations); dividing by the larger
# keeps the edge bound below the surface distance on both
EDGE_PATH_EXCESS = float(np.sqrt(2.0))
# a drag stroke is sampled every quarter radius between the points the backend sends: the footprint's
# edge then departs from the true swept band by under 1% of the radius
_STROKE_SPACING = 0.25


class SurfaceDistances:
    """The distance queries of :class:`~meshup_nb.weightmaps.WeightMaps` (``vertices``, ``faces``
    and ``_cache`` are its own): built once per mesh and cached."""

    def mirror_map(self) -> tuple[np.ndarray, float]:
        """((N,) int64 mirror vertex of each vertex across the X mid-plane of the bounding box, largest
        distance between a vertex's mirror image and its match). Exact (distance 0, an involution) on
        an X-symmetric mesh; nearest vertices otherwise. Computed once per mesh."""
        def build():
            used = self.vertices[np.unique(self.faces)]
            centre = (used[:, 0].min() + used[:, 0].max()) / 2.0
            image = self.vertices * [-1.0, 1.0, 1.0] + [2.0 * centre, 0.0, 0.0]
            d, ids = self._tree().query(image)
            return ids.astype(np.int64), float(d.max())
        return self._cached("mirror", build)

    def _checked_vertices(self, ids) -> np.ndarray:
        a = np.atleast_1d(np.asarray(ids))
        if a.size == 0 or not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= self.n_vertices:
            raise WeightMapError(f"vertex ids must be integers in 0..{self.n_vertices - 1}, got {np.asarray(ids).tolist()!r}")
        return a.astype(np.int64).ravel()

    def _with_mirror(self, ids: np.ndarray, mirror_x: bool) -> np.ndarray:
        return np.union1d(ids, self.mirror_map()[0][ids]) if mirror_x else ids

    def _positions(self, points) -> np.ndarray:
        """(K,3) float64 positions of stroke points given as points or vertex ids."""
        a = np.asarray(points)
        if np.issubdtype(a.dtype, np.integer):
            P = self.vertices[self._checked_vertices(a)]
        elif a.dtype.kind == "f" and a.ndim in (1, 2) and a.size and a.shape[-1] == 3 and np.isfinite(a).all():
            P = a.reshape(-1, 3).astype(np.float64)
        else:
            raise WeightMapError(f"stroke points must be finite surface points (3,) or (K,3), or integer vertex ids; "
                                 f"got an array of shape {a.shape} and dtype {a.dtype}")
        return P

    def _stroke_points(self, P: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """((K,3) dab centres along the polyline P (K0,3), sampled every quarter radius, (K,) their
        nearest vertices)."""
        if len(P) > 1:
            gaps = np.linalg.norm(np.diff(P, axis=0), axis=1)
            steps = np.maximum(np.ceil(gaps / (_STROKE_SPACING * radius)).astype(np.int64), 1)
            t = np.concatenate([np.arange(s) / s for s in steps] + [[1.0]])
            seg = np.concatenate([np.full(s, i) for i, s in enumerate(steps)] + [[len(P) - 2]])
            P = P[seg] + t[:, None] * (P[seg + 1] - P[seg])
        return P, self._tree().query(P)[1].astype(np.int64)

    def _surface_rows(self, P, sources, radius) -> tuple[np.ndarray, np.ndarray]:
        """(vertex ids, their geodesic-brush distance) for the vertices the edge graph reaches from
        ``sources`` within EDGE_PATH_EXCESS * radius."""
        along = dijkstra(self._graph(), directed=True, indices=np.unique(sources), min_only=True,
                         limit=EDGE_PATH_EXCESS * radius)
        rows = np.flatnonzero(np.isfinite(along))
        straight = cKDTree(P).query(self.vertices[rows])[0]
        return rows, np.maximum(straight, along[rows] / EDGE_PATH_EXCESS)

    def _footprint_rows(self, brush: Brush, points) -> tuple[np.ndarray, np.ndarray]:
        """(vertex ids, strength x falloff > 0) of one stroke, mirror included: the strongest any of
        its segments gives, each measured on its own (the geodesic bound is tighter per segment, and
        a drag extended segment by segment then equals the whole stroke)."""
        P = self._positions(points)
        rows, f = np.zeros(0, dtype=np.int64), np.zeros(0)
        for i in range(max(len(P) - 1, 1)):
            rows, f = max_union(rows, f, *self._segment_rows(brush, P[i:i + 2]))
        if brush.mirror_x:
            rows, f = max_union(rows, f, self.mirror_map()[0][rows], f)
        keep = f > 0
        return rows[keep], f[keep]

    def _segment_rows(self, brush: Brush, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vertex ids, strength x falloff) of the segment (or point) ``ends`` (1 or 2, 3)."""
        P, sources = self._stroke_points(ends, brush.radius)
        if brush.distance == "geodesic":
            rows, d = self._surface_rows(P, sources, brush.radius)
        else:
            rows = np.unique(np.concatenate([np.asarray(r, dtype=np.int64) for r in
                                             self._tree().query_ball_point(P, brush.radius)]))
            d = cKDTree(P).query(self.vertices[rows])[0]
        inside = d <= brush.radius
        return rows[inside], brush.strength * brush.curve(d[inside] / brush.radius)

    def _cached(self, key: str, build):
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    def _graph(self) -> sp.csr_matrix:
        # both directions stored once, so each query skips scipy's per-call symmetrisation
        return self._cached("graph", lambda: (lambda g: (g + g.T).tocsr())(edge_length_graph(self.vertices, self.faces)))

    def _adjacency(self) -> tuple[sp.csr_matrix, np.ndarray]:
        def build():
            a = (self._graph() > 0).astype(np.float64).tocsr()
            return a, np.asarray(a.sum(axis=1)).ravel()
        return self._cached("adjacency", build)

    def _tree(self) -> cKDTree:
        return self._cached("tree", lambda: cKDTree(self.vertices))


def max_union(rows_a, f_a, rows_b, f_b) -> tuple[np.ndarray, np.ndarray]:
    """(sorted unique rows of both, the larger footprint of the two at each)."""
    rows = np.concatenate([rows_a, rows_b])
    if not len(rows):
        return rows.astype(np.int64), np.zeros(0)
    order = np.argsort(rows, kind="stable")
    rows, f = rows[order], np.concatenate([f_a, f_b])[order]
    unique, first = np.unique(rows, return_index=True)
    return unique, np.maximum.reduceat(f, first)

