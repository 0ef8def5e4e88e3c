"""Painted blend weights: a per-vertex weight map per concept, and the brush that edits them.

:class:`WeightMaps` holds ``values`` (N, n_concepts) in [0, 1] with sum_j w_j(v) <= 1 (the scalar
weights' rule, per vertex), a ``painted`` mask of the same shape so that "never painted" is told
apart from "painted 0", and the geometry hash of the mesh it belongs to. Every edit (a brush
stroke, a fill, a grow, a normalisation, an assignment) is one undoable step. The viewer's brush
calls these methods and draws the results; the maths lives here.

Brush distances (``Brush.distance``):

- ``"geodesic"`` (default): the larger of two lower bounds of the surface distance, the straight
  line and the edge path over ``EDGE_PATH_EXCESS``, over the vertices an edge-graph Dijkstra
  limited to ``EDGE_PATH_EXCESS * radius`` reaches from the brush centre. On smooth parts that is
  the straight line (a round footprint, where edge paths alone give a polygon); across a thin gap
  nothing is reached (no edge crosses it), and across a fold the edge path dominates.
  meshup_nb.geodesic's heat method is closer to the true distance but costs 70 ms a query at 41k
  vertices against this one's milliseconds, too slow for a stroke.
- ``"euclidean"``: the straight line, so a brush paints every part within its ball.

Files (:meth:`WeightMaps.save`, :meth:`WeightMaps.load`, :func:`load_weight_map`):

- ``.npy``: the (N, n) float64 ``values`` alone (any tool reads it; ``--weight-map j=FILE`` takes an
  (N,) one or a column of an (N, n) one);
- ``.npz``: everything: ``values``, ``painted``, ``names`` and ``geometry`` (checked on load);
- ``.ply``: the mesh with one ``property float weight_<name>`` per concept and the active concept's
  map again as ``quality`` (MeshLab's per-vertex scalar); Blender 4.1+ imports each as a float
  attribute. A ``comment meshup_nb geometry <hash>`` line lets a load check the mesh.
"""
from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from meshup_nb.mesh import edge_length_graph, unit_box, vertex_components
from meshup_nb.names import NAME_RULE, is_plain

__all__ = ["BRUSH_MODES", "DISTANCES", "EDGE_PATH_EXCESS", "FALLOFFS", "SUM_TOLERANCE", "Brush", "WeightMapError",
           "WeightMaps", "geometry_hash", "load_weight_map"]

BRUSH_MODES = ("mix", "add", "subtract", "smooth")
DISTANCES = ("geodesic", "euclidean")
FALLOFFS = ("smooth", "linear", "constant")
# edge paths overestimate the surface distance by up to 2/sqrt(3) on equilateral meshes and sqrt(2)
# along the unsplit diagonal of right-triangle grids (scans, CAD tessellations); dividing by the larger
# keeps the edge bound below the surface distance on both
EDGE_PATH_EXCESS = float(np.sqrt(2.0))
# weights written in decimal (0.7 + 0.2 + 0.1) sum a few ulps above 1; that is not "above 1"
SUM_TOLERANCE = 1e-9
# a drag stroke is sampled every quarter radius between the points the backend sends: the footprint's
# edge then departs from the true swept band by under 1% of the radius
_STROKE_SPACING = 0.25
_PLY_PREFIX = "weight_"
_PLY_COMMENT = "meshup_nb geometry "
UNDO_STEPS = 200  # Blender keeps 32 undo steps by default; strokes here are small (touched rows only)


class WeightMapError(ValueError):
    """A weight map that cannot be used: the message names the concept, what is wrong and the fix."""


def geometry_hash(vertices, faces) -> str:
    """``"<N>:<hex>"``: the vertex count and a hash of the faces and of the vertices in their unit box
    (rounded to 1e-6 of it), so the mesh as loaded and as the Deformer normalises it hash alike."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    used = V[np.unique(F)] if F.size else V
    grid = np.round(unit_box(used, "geometry_hash").apply(V) * 1e6).astype(np.int64)
    digest = hashlib.sha256(np.ascontiguousarray(grid).tobytes() + F.tobytes()).hexdigest()[:16]
    return f"{len(V)}:{digest}"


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
        if not (_is_number(self.radius) and np.isfinite(self.radius) and self.radius > 0):
            raise WeightMapError(f"brush radius must be a positive number, got {self.radius!r}")
        for what in ("strength", "value"):
            x = getattr(self, what)
            if not (_is_number(x) and 0.0 <= x <= 1.0):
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


@dataclass
class _Edit:
    rows: np.ndarray  # (k,) vertex ids
    before: tuple[np.ndarray, np.ndarray]  # (k, n) values, (k, n) painted
    after: tuple[np.ndarray, np.ndarray]


class WeightMaps:
    """Per-vertex weights of each concept over one mesh, with undoable edits.

    Build with :meth:`constant`, :meth:`from_arrays` or :meth:`load`. Concepts are named (plain
    names) and addressed by index or name. ``auto_normalize`` (default on, as Blender's Auto
    Normalize): after each edit, the other concepts are scaled down at the touched vertices so the
    sum stays <= 1 with the edited concept locked. Off, an edit may leave sums above 1 until
    :meth:`normalize`; :meth:`checked_values` refuses them.
    """

    def __init__(self, mesh, values: np.ndarray, painted: np.ndarray, names: Sequence[str], *,
                 auto_normalize: bool = True):
        self.vertices, self.faces = _geometry_of(mesh)
        self._values = np.array(values, dtype=np.float64)
        self._painted = np.array(painted, dtype=bool)
        if self._values.ndim != 2 or len(self._values) != len(self.vertices) or self._painted.shape != self._values.shape:
            raise WeightMapError(f"WeightMaps needs values and painted of shape ({len(self.vertices)}, n), got "
                                 f"{self._values.shape} and {self._painted.shape}; build with WeightMaps.from_arrays")
        self.names = _checked_names(names, self._values.shape[1])
        self.geometry = geometry_hash(self.vertices, self.faces)
        self.auto_normalize = bool(auto_normalize)
        self._undo: list[_Edit] = []
        self._redo: list[_Edit] = []
        self._cache: dict = {}
        # (concept, brush, last point, rows, footprint, whether it made an edit) of a stroke to extend
        self._open: tuple | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def constant(cls, mesh, weights, names: Sequence[str] | None = None, **kwargs) -> WeightMaps:
        """Constant maps from scalar weights (a sequence, or a dict name -> weight), marked never painted."""
        names, weights = _names_and_items(weights, names)
        w = np.array([_checked_scalar(x, name) for name, x in zip(names, weights)], dtype=np.float64)
        if w.sum() > 1.0 + SUM_TOLERANCE:
            raise WeightMapError(f"weights {dict(zip(names, w.tolist()))} sum to {w.sum():g}, above 1; lower them so "
                                 "they sum to at most 1")
        n = len(_geometry_of(mesh)[0])
        return cls(mesh, np.tile(w, (n, 1)), np.zeros((n, len(w)), dtype=bool), names, **kwargs)

    @classmethod
    def from_arrays(cls, mesh, maps, names: Sequence[str] | None = None, *, normalize: bool = False,
                    **kwargs) -> WeightMaps:
        """Maps from one (N,) array per concept (a sequence, a dict name -> array, or an (N, n) array),
        marked painted. Sums above 1 are refused unless ``normalize=True`` scales them down there."""
        if isinstance(maps, np.ndarray) and maps.ndim == 2:
            maps = list(maps.T)
        names, maps = _names_and_items(maps, names)
        n = len(_geometry_of(mesh)[0])
        values = np.stack([_checked_map(m, n, name) for name, m in zip(names, maps)], axis=1)
        made = cls(mesh, values, np.ones_like(values, dtype=bool), names, **kwargs)
        made._sums_or_normalize(normalize, "from_arrays")
        return made

    @classmethod
    def load(cls, path, mesh, names: Sequence[str] | None = None, *, normalize: bool = False,
             **kwargs) -> WeightMaps:
        """Maps saved by :meth:`save` (.npz with everything, .npy values, .ply weight_<name>
        attributes) for ``mesh``; another mesh (vertex count, or the geometry hash the file stores)
        is refused."""
        path = Path(path)
        n = len(_geometry_of(mesh)[0])
        suffix = path.suffix.lower()
        painted, stored = None, None
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                values, painted = data["values"], data["painted"]
                names = names or [str(x) for x in data["names"]]
                stored = str(data["geometry"])
        elif suffix == ".npy":
            values = np.load(path, allow_pickle=False)
            values = values[:, None] if values.ndim == 1 else values
        elif suffix == ".ply":
            columns, stored = _read_ply_vertices(path)
            found = [c for c in columns if c.startswith(_PLY_PREFIX)]
            if not found:
                raise WeightMapError(f"{path}: no {_PLY_PREFIX}<name> vertex attribute (it has {list(columns)}); read "
                                     "one attribute with load_weight_map(path, attribute=...)")
            values = np.stack([columns[c] for c in found], axis=1)
            names = names or [c[len(_PLY_PREFIX):] for c in found]
        else:
            raise WeightMapError(f"{path}: weight maps are read from .npz, .npy or .ply, not {suffix!r}")
        values = np.asarray(values)
        if values.ndim != 2 or len(values) != n:
            raise WeightMapError(f"{path}: holds maps of shape {values.shape} but the mesh has {n} vertices; load maps "
                                 "saved for this mesh")
        made = cls.from_arrays(mesh, values, names, normalize=normalize, **kwargs)
        if stored is not None and stored != made.geometry:
            raise WeightMapError(f"{path}: painted on another mesh (geometry {stored}, this mesh {made.geometry}); "
                                 "load maps saved for this mesh")
        if painted is not None:
            made._painted = np.asarray(painted, dtype=bool).reshape(made._values.shape)
        return made

    # ------------------------------------------------------------------ queries
    @property
    def values(self) -> np.ndarray:
        """(N, n) float64, read-only view; :meth:`checked_values` for a run."""
        view = self._values.view()
        view.flags.writeable = False
        return view

    @property
    def painted(self) -> np.ndarray:
        """(N, n) bool, read-only view: whether any edit has set the vertex's weight for the concept."""
        view = self._painted.view()
        view.flags.writeable = False
        return view

    @property
    def n_vertices(self) -> int:
        return len(self._values)

    @property
    def n_concepts(self) -> int:
        return self._values.shape[1]

    def index(self, concept) -> int:
        """The column of ``concept`` (an index or a name)."""
        if isinstance(concept, str):
            if concept not in self.names:
                raise WeightMapError(f"no concept {concept!r}: the maps have {self.names}")
            return self.names.index(concept)
        if isinstance(concept, (int, np.integer)) and not isinstance(concept, bool) and 0 <= concept < self.n_concepts:
            return int(concept)
        raise WeightMapError(f"concept {concept!r} out of range: give an index 0..{self.n_concepts - 1} or a name "
                             f"of {self.names}")

    def map(self, concept) -> np.ndarray:
        """(N,) float64 copy of one concept's map."""
        return self._values[:, self.index(concept)].copy()

    def is_constant(self) -> bool:
        """Whether every map holds one value at every vertex (then the scalar path applies exactly)."""
        return bool(np.all(self._values == self._values[:1]))

    def constant_weights(self) -> tuple[float, ...]:
        """The scalar weights of constant maps (raises when a map varies)."""
        if not self.is_constant():
            varying = [self.names[j] for j in range(self.n_concepts) if np.ptp(self._values[:, j]) > 0]
            raise WeightMapError(f"maps of {varying} vary over the surface; use the maps themselves, or fill them with "
                                 "one value for scalar weights")
        return tuple(float(x) for x in self._values[0])

    def checked_values(self) -> np.ndarray:
        """(N, n) float64 copy for a run; refuses sums above 1 (left by edits with auto_normalize off)."""
        self._check_sums("the maps", "call normalize(locked=<the concept to keep>) first")
        return self._values.copy()

    def check_mesh(self, mesh) -> None:
        """Raise unless ``mesh`` is the mesh these maps were painted on (vertex count and geometry hash)."""
        V, F = _geometry_of(mesh)
        other = geometry_hash(V, F)
        if other != self.geometry:
            raise WeightMapError(f"the weight maps belong to another mesh (geometry {self.geometry}, this mesh "
                                 f"{other}); paint or load maps for this mesh")

    # ------------------------------------------------------------------ edits
    def assign(self, concept, values, *, normalize: bool = False) -> None:
        """Replace one concept's map with an (N,) array (validated; one undoable edit). Sums above 1 are
        refused unless ``normalize=True`` scales the other concepts down there (this one locked)."""
        j = self.index(concept)
        w = _checked_map(values, self.n_vertices, self.names[j])
        others = np.delete(self._values, j, axis=1).sum(axis=1)
        over = w + others > 1.0 + SUM_TOLERANCE
        if over.any() and not normalize:
            raise WeightMapError(f"map {self.names[j]!r} would make the weights sum above 1 at {int(over.sum())} of "
                                 f"{self.n_vertices} vertices (max {float((w + others).max()):g}); lower it or pass "
                                 "normalize=True to scale the other concepts down there")
        rows = np.arange(self.n_vertices)
        self._edit(rows, j, w, np.ones(len(rows), dtype=bool), force=normalize)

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
            rows, f = _max_union(open_rows, open_f, *self._footprint_rows(brush, np.vstack([last, P])))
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
        if not _is_number(reach) or not reach >= 0:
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

    def redo(self) -> bool:
        """Redo the last undone edit; False when there is none (a new edit clears what could be redone)."""
        return self._step(self._redo, self._undo, "after")

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    # ------------------------------------------------------------------ mirror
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

    # ------------------------------------------------------------------ files
    def save(self, path, *, active=0) -> Path:
        """Write the maps: ``.npy`` (values), ``.npz`` (values, painted, names, geometry) or ``.ply``
        (the mesh with weight_<name> attributes and ``active``'s map as ``quality``). Returns the path."""
        path = Path(path)
        suffix = path.suffix.lower()
        path.parent.mkdir(parents=True, exist_ok=True)
        if suffix == ".npy":
            np.save(path, self._values)
        elif suffix == ".npz":
            np.savez(path, values=self._values, painted=self._painted, names=np.array(self.names),
                     geometry=np.array(self.geometry))
        elif suffix == ".ply":
            _write_ply(path, self, self.index(active))
        else:
            raise WeightMapError(f"{path}: weight maps are saved as .npy, .npz or .ply, not {suffix!r}")
        return path

    # ------------------------------------------------------------------ internals
    def _edit(self, rows, j, new, painted, *, force: bool = False) -> bool:
        """Set column j at ``rows`` and record one edit; with auto_normalize (or ``force``) the other
        concepts are scaled down there so the sum stays <= 1 with j locked."""
        before = (self._values[rows].copy(), self._painted[rows].copy())
        self._values[rows, j] = new
        self._painted[rows, j] |= painted
        if self.auto_normalize or force:
            others = np.ones(self.n_concepts, dtype=bool)
            others[j] = False
            rest = self._values[rows][:, others]
            total = rest.sum(axis=1)
            over = new + total > 1.0  # not the input tolerance: edits must not creep above 1
            scale = np.where(over, (1.0 - new) / np.where(total > 0, total, 1.0), 1.0)
            scaled = rest * scale[:, None]
            self._painted[np.ix_(rows, others)] |= scaled != rest
            self._values[np.ix_(rows, others)] = scaled
        return self._record(rows, before)

    def _record(self, rows, before) -> bool:
        """Record one edit of ``rows``; False (nothing recorded) when nothing changed."""
        self._open = None
        after = (self._values[rows].copy(), self._painted[rows].copy())
        if np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1]):
            return False
        self._undo.append(_Edit(rows, before, after))
        del self._undo[:-UNDO_STEPS]
        self._redo.clear()
        return True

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
        v = _checked_scalar(value, self.names[j])
        self._edit(rows, j, np.full(len(rows), v), np.ones(len(rows), dtype=bool))
        return len(rows)

    def _sums_or_normalize(self, normalize: bool, where: str) -> None:
        if normalize:
            self.normalize()
            self._undo.clear()  # the maps as built are the start, not an edit
        else:
            self._check_sums(f"{where}: the maps", "lower them, or pass normalize=True to scale them down there")

    def _check_sums(self, what: str, fix: str) -> None:
        total = self._values.sum(axis=1)
        over = total > 1.0 + SUM_TOLERANCE
        if over.any():
            raise WeightMapError(f"{what} {self.names} sum above 1 at {int(over.sum())} of {self.n_vertices} vertices "
                                 f"(max {float(total.max()):g}); {fix}")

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
            rows, f = _max_union(rows, f, *self._segment_rows(brush, P[i:i + 2]))
        if brush.mirror_x:
            rows, f = _max_union(rows, f, self.mirror_map()[0][rows], f)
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


def load_weight_map(path, attribute=None, mesh=None) -> np.ndarray:
    """(N,) float64 weight map from a file, for ``--weight-map j=FILE``.

    ``.npy``: an (N,) array, or a column (``attribute`` an int) of an (N, n) one. ``.npz`` (saved by
    :meth:`WeightMaps.save`): the concept named or indexed by ``attribute``. ``.ply``: the vertex
    attribute ``attribute`` (``weight_<name>``, ``<name>`` or ``quality``); with none named, the
    file's only weight_<name> attribute. With ``mesh``, a map in the mesh file's own vertex
    numbering (``mesh.file_vertex_map``: a PLY from Blender or MeshLab) is taken to the welded
    vertices, and any other length is refused. Values are checked (finite, in [0, 1])."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise WeightMapError(f"weight map file {path} does not exist")
    label = f"{path}" if attribute is None else f"{path}:{attribute}"
    if suffix in (".npy", ".npz"):
        if suffix == ".npy":
            data = np.load(path, allow_pickle=False)
            columns = {str(i): c for i, c in enumerate(data.T)} if data.ndim == 2 else {"0": data}
        else:
            with np.load(path, allow_pickle=False) as z:
                columns = dict(zip((str(x) for x in z["names"]), z["values"].T))
        values = _pick_column(columns, attribute, path, "column")
    elif suffix == ".ply":
        columns, _ = _read_ply_vertices(path)
        values = _pick_column(columns, attribute, path, "vertex attribute")
    else:
        raise WeightMapError(f"{path}: a weight map is read from .npy, .npz or .ply, not {suffix!r}")
    values = np.asarray(values, dtype=np.float64)
    if mesh is not None:
        n = len(_geometry_of(mesh)[0])
        file_map = getattr(mesh, "file_vertex_map", None)
        renumbered = file_map is not None and not np.array_equal(file_map, np.arange(n))
        if renumbered and len(values) == len(file_map):
            kept = file_map >= 0
            total = np.bincount(file_map[kept], weights=values[kept], minlength=n)
            values = total / np.maximum(np.bincount(file_map[kept], minlength=n), 1)
        if len(values) != n:
            raise WeightMapError(f"{label} has {len(values)} values but the mesh has {n} vertices"
                                 + (f" ({len(file_map)} in its file)" if file_map is not None else "")
                                 + "; give one value per vertex of this mesh")
    return _checked_map(values, len(values), label)


# ---------------------------------------------------------------------- helpers
def _max_union(rows_a, f_a, rows_b, f_b) -> tuple[np.ndarray, np.ndarray]:
    """(sorted unique rows of both, the larger footprint of the two at each)."""
    rows = np.concatenate([rows_a, rows_b])
    if not len(rows):
        return rows.astype(np.int64), np.zeros(0)
    order = np.argsort(rows, kind="stable")
    rows, f = rows[order], np.concatenate([f_a, f_b])[order]
    unique, first = np.unique(rows, return_index=True)
    return unique, np.maximum.reduceat(f, first)


def _geometry_of(mesh) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, tuple) and len(mesh) == 2:
        V, F = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        V, F = mesh.vertices, mesh.faces
    else:
        raise WeightMapError(f"weight maps need a mesh (a Mesh or a (vertices, faces) pair), got {type(mesh).__name__}")
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or not len(F):
        raise WeightMapError(f"weight maps need vertices (N,3) and faces (F,3), got {V.shape} and {F.shape}")
    return V, F


def _names_and_items(items, names) -> tuple[list[str], list]:
    if isinstance(items, dict):
        if names is not None:
            raise WeightMapError("give the concept names either as the dict's keys or as names=, not both")
        return list(items), list(items.values())
    items = list(items)
    return (list(names) if names is not None else [f"concept{j}" for j in range(len(items))]), items


def _checked_names(names, n: int) -> list[str]:
    names = [str(x) for x in names]
    if len(names) != n or n == 0:
        raise WeightMapError(f"{n} weight map(s) but {len(names)} concept name(s) {names}; give one name per map")
    bad = [x for x in names if not is_plain(x)]
    if bad:
        raise WeightMapError(f"concept names {bad} are not plain names: use {NAME_RULE} (they become PLY attributes)")
    if len(set(names)) < n:
        raise WeightMapError(f"concept names {names} repeat; give each concept its own name")
    return names


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.number)) and not isinstance(x, (bool, np.bool_))


def _checked_scalar(x, name: str) -> float:
    if not _is_number(x) or not 0.0 <= x <= 1.0:
        raise WeightMapError(f"weight of {name!r} must be a number in [0, 1], got {x!r}")
    return float(x)


def _checked_map(values, n: int, name: str) -> np.ndarray:
    """(n,) float64 from one concept's values: one per vertex, finite, in [0, 1]."""
    try:
        w = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise WeightMapError(f"weight map {name!r} must be numbers, got {type(values).__name__}") from None
    w = w.reshape(-1) if w.ndim == 2 and 1 in w.shape else w
    if w.shape != (n,):
        raise WeightMapError(f"weight map {name!r} has shape {w.shape} but the mesh has {n} vertices; give one value "
                             "per vertex (the mesh's welded vertices, in order)")
    bad = ~np.isfinite(w)
    if bad.any():
        raise WeightMapError(f"weight map {name!r} is NaN/inf at {int(bad.sum())} of {n} vertices (first ids "
                             f"{np.flatnonzero(bad)[:5].tolist()}); give finite values in [0, 1]")
    out = (w < 0) | (w > 1)
    if out.any():
        raise WeightMapError(f"weight map {name!r} lies outside [0, 1] at {int(out.sum())} of {n} vertices (range "
                             f"[{w.min():g}, {w.max():g}]); clip or rescale it into [0, 1]")
    return w


def _pick_column(columns: dict, attribute, path: Path, what: str) -> np.ndarray:
    weights = [c for c in columns if c.startswith(_PLY_PREFIX)]
    if attribute is None:
        if len(columns) == 1:
            return next(iter(columns.values()))
        if len(weights) == 1:
            return columns[weights[0]]
        if not weights and "quality" in columns:
            return columns["quality"]  # MeshLab's per-vertex scalar
        raise WeightMapError(f"{path} holds several maps {list(columns)}; name the {what} (FILE:NAME)")
    key = str(attribute)
    for candidate in (key, _PLY_PREFIX + key):
        if candidate in columns:
            return columns[candidate]
    pool = weights or list(columns)
    if key.isdigit() and int(key) < len(pool):
        return columns[pool[int(key)]]
    raise WeightMapError(f"{path} has no {what} {key!r}; it has {list(columns)}")


def _read_ply_vertices(path: Path) -> tuple[dict[str, np.ndarray], str | None]:
    """({scalar vertex property: (K,) float64}, the meshup_nb geometry comment or None), read through
    trimesh's PLY parser, which keeps every property of the vertex element."""
    import trimesh

    with open(path, "rb") as f:
        header = f.read(65536).split(b"end_header", 1)[0].decode("ascii", "replace")
    stored = next((line.split(_PLY_COMMENT, 1)[1].strip() for line in header.splitlines()
                   if line.startswith("comment " + _PLY_COMMENT)), None)
    try:
        loaded = trimesh.load(str(path), file_type="ply", process=False)
        data = loaded.metadata["_ply_raw"]["vertex"]["data"]
    except Exception as exc:  # trimesh raises many types for a broken PLY
        raise WeightMapError(f"{path}: cannot read it as PLY ({exc}); give a PLY file with a vertex element") from None
    columns = {name: np.asarray(data[name], dtype=np.float64).reshape(-1) for name in data.dtype.names
               if data.dtype[name].shape == () and name not in ("x", "y", "z")}
    return columns, stored


def _write_ply(path: Path, maps: WeightMaps, active: int) -> None:
    props = [f"{_PLY_PREFIX}{name}" for name in maps.names] + ["quality"]
    header = ["ply", "format binary_little_endian 1.0", f"comment {_PLY_COMMENT}{maps.geometry}",
              f"element vertex {maps.n_vertices}", "property float x", "property float y", "property float z",
              *(f"property float {p}" for p in props), f"element face {len(maps.faces)}",
              "property list uchar int vertex_indices", "end_header"]
    vertex = np.empty(maps.n_vertices, dtype=[(c, "<f4") for c in ("x", "y", "z", *props)])
    for axis, c in enumerate("xyz"):
        vertex[c] = maps.vertices[:, axis]
    for j, p in enumerate(props[:-1]):
        vertex[p] = maps._values[:, j]
    vertex["quality"] = maps._values[:, active]
    face = np.empty(len(maps.faces), dtype=[("n", "u1"), ("ids", "<i4", (3,))])
    face["n"], face["ids"] = 3, maps.faces
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + vertex.tobytes() + face.tobytes())
