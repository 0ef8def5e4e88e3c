"""Distances along a triangle surface from a set of source vertices.

Used by the control-vertex brush and the ROI's proximity prior. Three methods:

- ``"heat"`` (default): the heat method of Crane, Weischedel and Wardetzky, "Geodesics in Heat"
  (ACM TOG 2013), through libigl's ``heat_geodesics_precompute``/``heat_geodesics_solve``. One
  factorisation per mesh, then one solve per query (measured here, one thread: 0.37 s once and 7 ms
  a query at 10k vertices, 0.52 s and 70 ms at 41k; mean error 0.009 on the unit sphere, where
  great-circle distances reach pi). Edge Dijkstra limited to a brush radius of 0.2 takes 2.4 ms at
  41k vertices, but its error is the triangulation's, not the surface's.
- ``"exact"``: the exact polyhedral geodesics of Mitchell, Mount and Papadimitriou (libigl's
  ``exact_geodesic``): mean error 0.0002 on the same sphere but 3.2 s a query.
- ``"edges"``: Dijkstra along mesh edges. It overestimates (0.12 mean error on that sphere: paths
  zig-zag along edges) and depends on the triangulation; kept for comparison.

Vertices in a connected component that holds no source, and vertices no face uses, are at +inf.
"""
from __future__ import annotations

from typing import Literal

import igl
import numpy as np
from scipy.sparse.csgraph import connected_components, dijkstra

from meshup_nb.mesh import edge_length_graph

__all__ = ["GEODESIC_METHODS", "GeodesicMethod", "SurfaceDistance"]

GeodesicMethod = Literal["heat", "exact", "edges"]
GEODESIC_METHODS: tuple[str, ...] = ("heat", "exact", "edges")


class SurfaceDistance:
    """Geodesic distance queries on one mesh; the per-mesh precomputation is done once.

    vertices : (N,3) float, faces : (F,3) int.  ``distance(sources)`` -> (N,) float64.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, method: GeodesicMethod = "heat"):
        if method not in GEODESIC_METHODS:
            raise ValueError(f"geodesic method must be one of {GEODESIC_METHODS}, got {method!r}")
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"SurfaceDistance needs vertices (N,3) and faces (F,3), got {self.vertices.shape} "
                             f"and {self.faces.shape}")
        self.method = method
        self._graph = edge_length_graph(self.vertices, self.faces)
        n = len(self.vertices)
        used = np.zeros(n, dtype=bool)
        used[self.faces.ravel()] = True
        _, component = connected_components(self._graph, directed=False)
        self._component = np.where(used, component, -1)
        self._pieces: dict[int, tuple[np.ndarray, np.ndarray, object]] = {}

    def __call__(self, sources) -> np.ndarray:
        """sources : (K,) vertex ids -> (N,) distance of every vertex to the nearest source."""
        sources = np.unique(np.asarray(sources, dtype=np.int64).ravel())
        n = len(self.vertices)
        if sources.size == 0:
            raise ValueError("geodesic distance needs at least one source vertex")
        if sources.min() < 0 or sources.max() >= n:
            bad = sources[(sources < 0) | (sources >= n)]
            raise ValueError(f"source vertex ids must lie in 0..{n - 1}, got {bad[:5].tolist()}")
        d = np.full(n, np.inf)
        if self.method == "edges":
            d = dijkstra(self._graph, directed=False, indices=sources, min_only=True)
            d[self._component < 0] = np.inf
        else:
            # libigl wants one connected mesh with every vertex used (its heat precomputation fails
            # or crashes otherwise), so each component with a source is solved on its own
            for c in np.unique(self._component[sources]):
                if c < 0:
                    continue
                ids, local_faces, heat = self._piece(int(c))
                local_sources = np.searchsorted(ids, sources[self._component[sources] == c])
                if heat is None:
                    local = igl.exact_geodesic(self.vertices[ids], local_faces, VS=local_sources,
                                               VT=np.arange(len(ids), dtype=np.int64))
                else:
                    local = igl.heat_geodesics_solve(heat, local_sources)
                d[ids] = local
        d = np.maximum(np.asarray(d, dtype=np.float64), 0.0)  # the heat method can dip just below 0
        d[sources[self._component[sources] >= 0]] = 0.0
        return d

    def _piece(self, c: int):
        """(vertex ids, faces over them, heat data or None for exact) of component c, built once."""
        if c not in self._pieces:
            ids = np.flatnonzero(self._component == c)
            faces = self.faces[np.isin(self.faces[:, 0], ids)]
            local_faces = np.searchsorted(ids, faces)
            heat = None
            # libigl's heat precomputation crashed here on a lone triangle: tiny pieces go exact,
            # which costs nothing at that size
            if self.method == "heat" and len(faces) >= _MIN_HEAT_FACES:
                heat = igl.HeatGeodesicsData()
                try:
                    igl.heat_geodesics_precompute(self.vertices[ids], local_faces, heat)
                except RuntimeError:  # "Precomputation failed": fall back to the exact method
                    heat = None
            self._pieces[c] = (ids, local_faces, heat)
        return self._pieces[c]


_MIN_HEAT_FACES = 16
