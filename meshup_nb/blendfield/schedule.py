"""The weights a blend field trains at (:class:`WeightSchedule`, :class:`FixedWeights` for a plain
run) and a run's field settings (:class:`FieldConfig`)."""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from fractions import Fraction

import numpy as np
import torch

from meshup_nb.config import check_fields, ranged

from .field import BlendFieldError, check_domain, check_weights

# --------------------------------------------------------------------------- weight schedule
# Not yet measured against BSD: a quarter of the steps at the corners is where `bench blendfield`
# starts; the corners carry the single-word targets, the interior the blends.
DEFAULT_CORNER_SHARE = 0.25
CELLS_PER_ROUND = 32  # about this many strata per round (cells per axis: round(32 ** (1 / dims)), >= 2)


class WeightSchedule:
    """The weights a blend field trains at, one vector per step, deterministic from a generator.

    A ``corner_share`` of the steps are corners e_j (exactly ceil(k * corner_share) of the first k
    steps, the first step being one), cycling through the concepts in a fresh random order each
    round. The other steps are stratified over the simplex: the unit cube of dimension
    m - 1 (m barycentric coordinates) is cut into ``strata`` ** (m - 1) equal cells, each round
    visits every cell once in random order at a uniform point inside it, and the cube maps to the
    simplex by the stick-breaking inverse CDF, which preserves volume, so every stratum has the
    same area on the simplex and one round covers the simplex evenly. With ``full=False`` the
    source corner (all weights 0) is a corner of the domain but never drawn as one: BSD's gradient
    there is zero by construction (modified CFG), the source is already its answer.

    generator : a CPU torch.Generator this schedule alone draws from (its state is part of
        ``state_dict``), or None for one seeded with ``seed``.
    ``next()`` -> (n,) float64 tensor; ``take(k)`` -> (k,n); iterating yields ``next()`` forever.
    """

    def __init__(self, n_concepts: int, *, corner_share: float = DEFAULT_CORNER_SHARE, strata: int | None = None,
                 full: bool = True, generator: torch.Generator | None = None, seed: int = 0):
        m = check_domain(n_concepts, full, "WeightSchedule")
        if isinstance(corner_share, bool) or not isinstance(corner_share, (int, float)) or not 0.0 <= corner_share <= 1.0:
            raise BlendFieldError(f"WeightSchedule: corner_share must be a number in [0, 1], got {corner_share!r}")
        if strata is None:
            strata = max(2, round(CELLS_PER_ROUND ** (1.0 / (m - 1))))
        if isinstance(strata, bool) or not isinstance(strata, int) or strata < 1:
            raise BlendFieldError(f"WeightSchedule: strata must be a positive integer (cells per axis), got {strata!r}")
        if strata ** (m - 1) > 1_000_000:
            raise BlendFieldError(f"WeightSchedule: strata={strata} over {m - 1} dimensions makes {strata ** (m - 1)} "
                                  f"cells per round; choose fewer")
        self.n_concepts, self.full, self.strata = n_concepts, bool(full), strata
        self.corner_share = float(corner_share)
        self._share = Fraction(self.corner_share).limit_denominator(1_000_000)
        self.generator = generator if generator is not None else torch.Generator(device="cpu").manual_seed(int(seed))
        self.steps = 0
        self._interior = torch.empty(0, n_concepts, dtype=torch.float64)
        self._corners = torch.empty(0, dtype=torch.int64)

    @staticmethod
    def fixed(w, *, full: bool = False) -> FixedWeights:
        """The schedule of a plain run: w at every step (BSD's rule by default: sum w <= 1)."""
        return FixedWeights(w, full=full)

    @property
    def cells(self) -> int:
        """Strata per round of interior draws."""
        return self.strata ** (self.n_concepts - (1 if self.full else 0))

    def is_corner(self, step: int) -> bool:
        """Whether step ``step`` (0-based) draws a corner."""
        return math.ceil((step + 1) * self._share) > math.ceil(step * self._share)

    def next(self) -> torch.Tensor:
        """The weights of the next step: (n,) float64, on the simplex."""
        if self.is_corner(self.steps):
            if not len(self._corners):
                self._corners = torch.randperm(self.n_concepts, generator=self.generator)
            w = torch.zeros(self.n_concepts, dtype=torch.float64)
            w[self._corners[0]] = 1.0
            self._corners = self._corners[1:]
        else:
            if not len(self._interior):
                self._interior = self._round()
            w, self._interior = self._interior[0].clone(), self._interior[1:]
        self.steps += 1
        return w

    __next__ = next

    def __iter__(self):
        return self

    def take(self, k: int) -> torch.Tensor:
        """The next k weight vectors: (k,n) float64."""
        return torch.stack([self.next() for _ in range(k)]) if k else torch.empty(0, self.n_concepts, dtype=torch.float64)

    def _round(self) -> torch.Tensor:
        """One round of stratified interior draws: (cells, n) float64, every cell once, in random order."""
        dims = self.n_concepts - (1 if self.full else 0)
        order = torch.randperm(self.cells, generator=self.generator)
        jitter = torch.rand(self.cells, dims, generator=self.generator, dtype=torch.float64)
        digits = torch.stack([(order // self.strata ** i) % self.strata for i in range(dims)], -1)
        u = (digits.to(torch.float64) + jitter) / self.strata
        b = _cube_to_simplex(u)
        return b if self.full else b[:, :-1]

    def state_dict(self) -> dict:
        """Everything the next draws depend on, so that ``load_state_dict`` resumes bit-identically."""
        return dict(steps=self.steps, generator=self.generator.get_state(), interior=self._interior.clone(),
                    corners=self._corners.clone(), n_concepts=self.n_concepts, full=self.full, strata=self.strata,
                    corner_share=self.corner_share)

    def load_state_dict(self, state: Mapping) -> None:
        mine = dict(n_concepts=self.n_concepts, full=self.full, strata=self.strata, corner_share=self.corner_share)
        theirs = {k: state.get(k) for k in mine}
        if theirs != mine:
            raise BlendFieldError(f"this weight schedule state belongs to a schedule with {theirs}, not {mine}; "
                                  f"build the schedule with the settings of the run it came from")
        self.steps = int(state["steps"])
        self.generator.set_state(state["generator"])
        self._interior = state["interior"].clone()
        self._corners = state["corners"].clone()


def _cube_to_simplex(u: torch.Tensor) -> torch.Tensor:
    """(B, m-1) points of [0,1)^(m-1) -> (B, m) barycentric coordinates, volume-preserving
    (stick breaking: coordinate k takes 1 - u_k^(1/(m-1-k)) of what is left, the Beta(1, m-1-k)
    inverse CDF), so uniform points map to uniform points on the simplex."""
    dims = u.shape[1]
    left = torch.ones(u.shape[0], dtype=u.dtype)
    out = []
    for k in range(dims):
        x = left * (1.0 - u[:, k] ** (1.0 / (dims - k)))
        out.append(x)
        left = left - x
    out.append(left)
    return torch.stack(out, -1)


class FixedWeights:
    """The weight schedule of a plain run: the same w at every step (:meth:`WeightSchedule.fixed`)."""

    def __init__(self, w, *, full: bool = False):
        n = np.shape(w.detach().cpu() if isinstance(w, torch.Tensor) else w)[-1:] or (1,)
        self.weights = check_weights(w, n[0], full=full)
        if self.weights.ndim != 1:
            raise BlendFieldError(f"fixed weights must be one weight vector, got shape {tuple(self.weights.shape)}")
        self.n_concepts, self.full, self.steps = n[0], bool(full), 0

    def next(self) -> torch.Tensor:
        self.steps += 1
        return self.weights.clone()

    __next__ = next

    def __iter__(self):
        return self

    def take(self, k: int) -> torch.Tensor:
        self.steps += k
        return self.weights.expand(k, -1).clone()

    def state_dict(self) -> dict:
        return dict(steps=self.steps, weights=self.weights.tolist())

    def load_state_dict(self, state: Mapping) -> None:
        if list(state.get("weights", [])) != self.weights.tolist():
            raise BlendFieldError(f"this schedule state is for fixed weights {state.get('weights')}, not "
                                  f"{self.weights.tolist()}; resume with the weights of the run it came from")
        self.steps = int(state["steps"])

# ------------------------------------------------------------------------- a run's settings
@dataclasses.dataclass(frozen=True)
class FieldConfig:
    """What a Deformer optimises (``DeformConfig.field``, ``--set field.degree=3``): degree 0 is a
    plain run at its fixed weights (:class:`ConstantJacobians`); degree >= 1 a :class:`BernsteinField`
    over the blend simplex, each step at the weights its :class:`WeightSchedule` draws."""

    # 0: a plain run, as before fields existed; for a field, 3 is the starting value, bench blendfield measures it
    degree: int = ranged(0, ge=0)
    corner_share: float = ranged(DEFAULT_CORNER_SHARE, ge=0, le=1)  # starting value, bench blendfield measures it
    # cells per axis of each round of interior draws; None: about CELLS_PER_ROUND cells (starting value,
    # bench blendfield measures it)
    strata: int | None = ranged(None, ge=1)
    # None: weights summing to 1 for two or more concepts (the keyframes' simplex), to at most 1 for one
    # (the whole BSD domain, where one concept self-blends with the source)
    full: bool | None = None

    def __post_init__(self) -> None:
        check_fields(self)

    @property
    def is_field(self) -> bool:
        return self.degree > 0

    def domain(self, n_concepts: int) -> bool:
        """``full`` resolved for ``n_concepts`` concepts."""
        return n_concepts >= 2 if self.full is None else self.full
