"""WeightMaps: per-vertex weights of each concept over one mesh, with undoable edits."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from meshup_nb.names import NAME_RULE, is_plain
from meshup_nb.weightmaps.brush import BrushEdits
from meshup_nb.weightmaps.checks import SUM_TOLERANCE, WeightMapError, checked_map, checked_scalar, geometry_hash, geometry_of
from meshup_nb.weightmaps.distance import SurfaceDistances
from meshup_nb.weightmaps.files import MapFiles

__all__ = ["UNDO_STEPS", "WeightMaps"]

UNDO_STEPS = 200  # Blender keeps 32 undo steps by default; strokes here are small (touched rows only)


@dataclass
class _Edit:
    rows: np.ndarray  # (k,) vertex ids
    before: tuple[np.ndarray, np.ndarray]  # (k, n) values, (k, n) painted
    after: tuple[np.ndarray, np.ndarray]


class WeightMaps(BrushEdits, MapFiles, SurfaceDistances):
    """Per-vertex weights of each concept over one mesh, with undoable edits.

    Build with :meth:`constant`, :meth:`from_arrays` or :meth:`load`. Concepts are named (plain
    names) and addressed by index or name. ``auto_normalize`` (default on, as Blender's Auto
    Normalize): after each edit, the other concepts are scaled down at the touched vertices so the
    sum stays <= 1 with the edited concept locked. Off, an edit may leave sums above 1 until
    :meth:`normalize`; :meth:`checked_values` refuses them.
    """

    def __init__(self, mesh, values: np.ndarray, painted: np.ndarray, names: Sequence[str], *,
                 auto_normalize: bool = True):
        self.vertices, self.faces = geometry_of(mesh)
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
        w = np.array([checked_scalar(x, name) for name, x in zip(names, weights)], dtype=np.float64)
        if w.sum() > 1.0 + SUM_TOLERANCE:
            raise WeightMapError(f"weights {dict(zip(names, w.tolist()))} sum to {w.sum():g}, above 1; lower them so "
                                 "they sum to at most 1")
        n = len(geometry_of(mesh)[0])
        return cls(mesh, np.tile(w, (n, 1)), np.zeros((n, len(w)), dtype=bool), names, **kwargs)

    @classmethod
    def from_arrays(cls, mesh, maps, names: Sequence[str] | None = None, *, normalize: bool = False,
                    **kwargs) -> WeightMaps:
        """Maps from one (N,) array per concept (a sequence, a dict name -> array, or an (N, n) array),
        marked painted. Sums above 1 are refused unless ``normalize=True`` scales them down there."""
        if isinstance(maps, np.ndarray) and maps.ndim == 2:
            maps = list(maps.T)
        names, maps = _names_and_items(maps, names)
        n = len(geometry_of(mesh)[0])
        values = np.stack([checked_map(m, n, name) for name, m in zip(names, maps)], axis=1)
        made = cls(mesh, values, np.ones_like(values, dtype=bool), names, **kwargs)
        made._sums_or_normalize(normalize, "from_arrays")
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
        V, F = geometry_of(mesh)
        other = geometry_hash(V, F)
        if other != self.geometry:
            raise WeightMapError(f"the weight maps belong to another mesh (geometry {self.geometry}, this mesh "
                                 f"{other}); paint or load maps for this mesh")

    # ------------------------------------------------------------------ edits
    def assign(self, concept, values, *, normalize: bool = False) -> None:
        """Replace one concept's map with an (N,) array (validated; one undoable edit). Sums above 1 are
        refused unless ``normalize=True`` scales the other concepts down there (this one locked)."""
        j = self.index(concept)
        w = checked_map(values, self.n_vertices, self.names[j])
        others = np.delete(self._values, j, axis=1).sum(axis=1)
        over = w + others > 1.0 + SUM_TOLERANCE
        if over.any() and not normalize:
            raise WeightMapError(f"map {self.names[j]!r} would make the weights sum above 1 at {int(over.sum())} of "
                                 f"{self.n_vertices} vertices (max {float((w + others).max()):g}); lower it or pass "
                                 "normalize=True to scale the other concepts down there")
        rows = np.arange(self.n_vertices)
        self._edit(rows, j, w, np.ones(len(rows), dtype=bool), force=normalize)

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

