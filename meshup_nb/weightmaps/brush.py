"""The brush: what one stroke does (:class:`Brush`), and the edits that paint with it (strokes,
fill, grow, normalisation, undo and redo), each one undoable step of the maps."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import dijkstra

from meshup_nb.mesh import vertex_components
from meshup_nb.weightmaps.checks import SUM_TOLERANCE, WeightMapError, checked_scalar, is_number
from meshup_nb.weightmaps.distance import max_union

__all__ = ["BRUSH_MODES", "DISTANCES", "FALLOFFS", "Brush", "BrushEdits"]

BRUSH_MODES = ("mix", "add", "subtract", "smooth")
DISTANCES = ("geodesic", "euclidean")
FALLOFFS = ("smooth", "linear", "constant")


@dataclass(frozen=True)
class Brush:
    """What one stroke does.

    radius : reach in the mesh's units (the Deformer's unit box: 0.1 is a tenth of the object).
    strength : in [0, 1], how far one stroke moves a vertex at the centre towards its target.
    value : in [0, 1], the target of ``"mix"`` and the amount of ``"add"``/``"subtract"``.
    falloff : ``"smooth"`` (3t^2 - 2t^3 from the rim in), ``"linear"``, ``"constant"``, a callable
        f(t) on t = distance / radius in [0, 1] returning values in [0, 1], or an array of curve
        samples at evenly spaced t from 0 (centre) to 1 (rim).
    distance : ``"geodesic"`` (along the surface, see the module docstring) or ``"euclidean"``.
    mode : ``"mix"`` (towards ``value``), ``"add"``, ``"subtract"``, ``"smooth"`` (towards the
        mean of each vertex's neighbours).
    mirror_x : also paint the mirror image across the mesh's X mid-plane.
    """

    radius: float
    strength: float = 1.0
    value: float = 1.0
    falloff: str | Callable | Sequence[float] | np.ndarray = "smooth"
    distance: str = "geodesic"
    mode: str = "mix"
    mirror_x: bool = False

    def __post_init__(self) -> None:
        if not (is_number(self.radius) and np.isfinite(self.radius) and self.radius > 0):
            raise WeightMapError(f"brush radius must be a positive number, got {self.radius!r}")
        for what in ("strength", "value"):
            x = getattr(self, what)
            if not (is_number(x) and 0.0 <= x <= 1.0):
                raise WeightMapError(f"brush {what} must lie in [0, 1], got {x!r}")
        if self.mode not in BRUSH_MODES:
            raise WeightMapError(f"brush mode must be one of {BRUSH_MODES}, got {self.mode!r}")
        if self.distance not in DISTANCES:
            raise WeightMapError(f"brush distance must be one of {DISTANCES}, got {self.distance!r}")
        if isinstance(self.falloff, str):
            if self.falloff not in FALLOFFS:
                raise WeightMapError(f"brush falloff must be one of {FALLOFFS}, a callable f(t) or an array of "
                                     f"curve samples, got {self.falloff!r}")
        elif not callable(self.falloff):
            samples = np.asarray(self.falloff, dtype=np.float64)
            if samples.ndim != 1 or len(samples) < 2 or not np.all((samples >= 0) & (samples <= 1)):
                raise WeightMapError(f"a brush falloff array must hold 2 or more samples in [0, 1] from centre to rim, "
                                     f"got {np.asarray(self.falloff).tolist()!r}")
            object.__setattr__(self, "falloff", tuple(samples.tolist()))  # hashable, as a frozen brush must be
        self.curve(np.array([0.0, 1.0]))  # a bad callable fails here, not halfway through a stroke

    def curve(self, t) -> np.ndarray:
        """(K,) falloff at t = distance / radius (K,) in [0, 1]: 1 at the centre for the built-in curves."""
        t = np.asarray(t, dtype=np.float64)
        if isinstance(self.falloff, str):
            if self.falloff == "constant":
                return np.ones_like(t)
            if self.falloff == "linear":
                return 1.0 - t
            return 1.0 - t * t * (3.0 - 2.0 * t)
        if isinstance(self.falloff, tuple):
            samples = np.asarray(self.falloff, dtype=np.float64)
            return np.interp(t, np.linspace(0.0, 1.0, len(samples)), samples)
        f = np.asarray(self.falloff(t), dtype=np.float64)
        if f.shape != t.shape or not np.all((f >= 0) & (f <= 1)):
            raise WeightMapError(f"the brush falloff callable must map t (shape {t.shape}) to values in [0, 1] of the "
                                 f"same shape, got shape {f.shape} with range [{np.nanmin(f, initial=0):g}, "
                                 f"{np.nanmax(f, initial=0):g}]")
        return f


class BrushEdits:
    """The painting edits of :class:`~meshup_nb.weightmaps.WeightMaps`, each recorded by its ``_edit``."""

    def stroke(self, concept, brush: Brush, points, *, extend: bool = False) -> int:
        """Apply one stroke: a click (one point) or a drag (a polyline through the points), one undoable
        edit. ``points``: surface points (3,) or (K,3) float, or vertex ids (integer). Each vertex moves
        once, by the strongest falloff the stroke gives it (Blender's weight paint without Accumulate),
        so a drag's result does not depend on how densely the pointer was sampled.

        ``extend=True`` continues the last stroke from its last point (a drag painted live as the
        pointer moves): the result equals one stroke through all the points, still one edit.
        Returns how many vertices the stroke has touched."""
        j = self.index(concept)
        P = self._positions(points)
        if extend:
            if self._open is None or self._open[0] != j or self._open[1] != brush:
                raise WeightMapError("extend=True continues the last stroke, but the last edit was not a stroke of this "
                                     "concept with this brush; start the drag with extend=False")
            _, _, last, open_rows, open_f, recorded = self._open
            rows, f = max_union(open_rows, open_f, *self._footprint_rows(brush, np.vstack([last, P])))
            if recorded:  # the stroke so far is reverted and reapplied below with the longer footprint
                self.undo()
                self._redo.pop()
        else:
            rows, f = self._footprint_rows(brush, P)
        old = self._values[rows, j]
        if brush.mode == "mix":
            new = old + f * (brush.value - old)
        elif brush.mode == "add":
            new = old + f * brush.value
        elif brush.mode == "subtract":
            new = old - f * brush.value
        else:
            adjacency, degree = self._adjacency()
            mean = (adjacency[rows] @ self._values[:, j]) / np.maximum(degree[rows], 1)
            new = old + f * (mean - old)
        recorded = self._edit(rows, j, np.clip(new, 0.0, 1.0), np.ones(len(rows), dtype=bool))
        self._open = (j, brush, P[-1], rows, f, recorded)
        return len(rows)

    def footprint(self, brush: Brush, point) -> np.ndarray:
        """(N,) strength x falloff a stroke at ``point`` (surface point or vertex id) gives each vertex,
        mirror included: what the overlay draws as the brush's circle."""
        rows, f = self._footprint_rows(brush, point)
        out = np.zeros(self.n_vertices)
        out[rows] = f
        return out

    def fill_component(self, concept, vertex: int, value: float, *, mirror_x: bool = False) -> int:
        """Set ``value`` on the connected component holding ``vertex`` (one undoable edit); returns its size."""
        labels = self._cached("components", lambda: vertex_components(self.faces, len(self.vertices))[0])
        seeds = self._with_mirror(self._checked_vertices(vertex), mirror_x)
        rows = np.flatnonzero(np.isin(labels, labels[seeds][labels[seeds] >= 0]))
        return self._set_region(concept, np.union1d(rows, seeds), value)

    def grow(self, concept, vertex: int, reach, value: float, *, mirror_x: bool = False) -> int:
        """Set ``value`` on the region grown from ``vertex`` (one undoable edit): an int ``reach`` counts
        edge rings, a float is a surface distance (the geodesic brush's). Returns the region's size."""
        seeds = self._with_mirror(self._checked_vertices(vertex), mirror_x)
        if not is_number(reach) or not reach >= 0:
            raise WeightMapError(f"grow reach must be a ring count (int >= 0) or a distance (float >= 0), got {reach!r}")
        if isinstance(reach, (int, np.integer)):
            hops = dijkstra(self._graph(), directed=True, indices=seeds, unweighted=True, limit=reach + 0.5,
                            min_only=True)
            rows = np.flatnonzero(np.isfinite(hops))
        else:
            rows, d = self._surface_rows(self.vertices[seeds], seeds, float(reach))
            rows = rows[d <= reach]
        return self._set_region(concept, np.union1d(rows, seeds), value)

    def normalize(self, locked=None) -> int:
        """Scale weights down where they sum above 1 (one undoable edit): the ``locked`` concept (index
        or name) is kept (clipped to 1) and the others share what is left; with none locked all scale
        alike. Returns how many vertices changed."""
        j = None if locked is None else self.index(locked)
        rows = np.flatnonzero(self._values.sum(axis=1) > 1.0 + SUM_TOLERANCE)
        if j is None:
            before = (self._values[rows].copy(), self._painted[rows].copy())
            self._values[rows] /= self._values[rows].sum(axis=1, keepdims=True)
            self._painted[rows] |= self._values[rows] != before[0]
            self._record(rows, before)
            return len(rows)
        self._edit(rows, j, np.minimum(self._values[rows, j], 1.0), self._painted[rows, j], force=True)
        return len(rows)

    def undo(self) -> bool:
        """Undo the last edit; False when there is none."""
        return self._step(self._undo, self._redo, "before")

    @property
    def can_undo(self) -> bool:
        """Whether ``undo`` has an edit to take back."""
        return bool(self._undo)

    def redo(self) -> bool:
        """Redo the last undone edit; False when there is none (a new edit clears what could be redone)."""
        return self._step(self._redo, self._undo, "after")

    @property
    def can_redo(self) -> bool:
        """Whether ``redo`` has an undone edit to apply again."""
        return bool(self._redo)

    def _step(self, source: list, target: list, side: str) -> bool:
        if not source:
            return False
        self._open = None
        edit = source.pop()
        self._values[edit.rows], self._painted[edit.rows] = getattr(edit, side)
        target.append(edit)
        return True

    def _set_region(self, concept, rows, value) -> int:
        j = self.index(concept)
        v = checked_scalar(value, self.names[j])
        self._edit(rows, j, np.full(len(rows), v), np.ones(len(rows), dtype=bool))
        return len(rows)

