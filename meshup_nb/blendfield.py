"""Blend fields: Jacobians as a function of the blend weights, J(w), over the whole blend simplex.

The paper runs its optimisation once per weight vector and, for a continuous concept space, falls
back on keyframes with vertex interpolation between them (supplement, "Continuous Concept Space").
A blend field is trained by BSD in one run instead: each step draws a weight vector w from a
:class:`WeightSchedule`, solves the mesh from ``field.jacobians(w)``, applies BSD at exactly those
weights and lets Adam update ``field.parameters()``. Afterwards any w gives its mesh with one
evaluation and one Poisson solve.

Both parameterisations here share one protocol (:class:`JacobianParameterisation`):

* :class:`ConstantJacobians` holds one J and ignores w: today's single run.
* :class:`BernsteinField` is a Bernstein-Bezier simplex of Jacobian control sets C_alpha, one per
  multi-index |alpha| = degree over the barycentric coordinates b of the blend simplex:

      J(w) = sum_alpha B_alpha(b) C_alpha,   B_alpha(b) = degree! / prod_i alpha_i!  prod_i b_i^alpha_i

  polynomial in w, exact at the corners (B_alpha(e_j) is 1 for alpha = degree e_j and 0 otherwise),
  and a partition of unity (sum_alpha B_alpha = (sum_i b_i)^degree = 1), so a field whose control
  sets are all I is the identity everywhere.

Domains (``full``, as in ``keyframes.simplex_grid``): ``full=True`` is the keyframes' simplex, the
concepts share all the weight (sum w = 1, at least two concepts); ``full=False`` is the whole BSD
domain sum w <= 1 (``guidance.bsd.validate_weights``), whose barycentric coordinates are
(w, 1 - sum w): its extra corner, all zeros, is the source itself, and one concept self-blends
over w in [0, 1].

Files (:func:`save_field` / :func:`load_field`): safetensors with the control sets and JSON
metadata (concepts, degree, the mesh's face count and geometry hash, the model and its
fingerprint); a field from another mesh or model, or for another number of concepts, is refused.

Even steps (:class:`ShapePath`): the shape's arc length along a path through the simplex, measured
by Chamfer between neighbouring samples, and the raw weights that equal arc-length steps stand for.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping
from fractions import Fraction
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from meshup_nb.config import check_fields, ranged
from meshup_nb.fileio import atomic_path, read_safetensors
from meshup_nb.mesh import Mesh
from meshup_nb.metrics import chamfer_distance
from meshup_nb.solver import PoissonSolver

__all__ = ["BlendFieldError", "JacobianParameterisation", "ConstantJacobians", "BernsteinField", "multi_indices",
           "check_weights", "WeightSchedule", "FixedWeights", "geometry_hash", "save_field", "load_field",
           "path_weights", "shape_steps", "step_ratio", "ShapePath", "FIELD_FORMAT", "FIELD_VERSION",
           "SIMPLEX_TOLERANCE", "FieldConfig", "BlendField"]

SIMPLEX_TOLERANCE = 1e-6  # the same slack guidance.bsd gives a weight sum
FIELD_FORMAT = "meshup_nb.blendfield"
FIELD_VERSION = "1"


class BlendFieldError(ValueError):
    """Weights off the blend simplex, or a field file that belongs to another mesh, model or concept set."""


# ---------------------------------------------------------------------------------- weights
def _as_rows(w, n_concepts: int, full: bool) -> tuple[torch.Tensor, bool]:
    """w (n,) or (B,n) -> ((B,n) float64 CPU tensor, batched), checked by :func:`check_weights`'s rule."""
    what = "blend field weights"
    if isinstance(w, torch.Tensor):
        rows = w.detach().to("cpu", torch.float64)
    else:
        try:
            rows = torch.as_tensor(np.asarray(w, dtype=np.float64))
        except (TypeError, ValueError) as exc:
            raise BlendFieldError(f"{what} must be numbers, one per concept, got {w!r} ({exc})") from exc
    batched = rows.ndim == 2
    if rows.ndim not in (1, 2) or rows.shape[-1] != n_concepts:
        raise BlendFieldError(f"{what} {_shown(rows)} have shape {tuple(rows.shape)}; give {n_concepts} weights "
                              f"(one per concept), or a (B, {n_concepts}) batch")
    flat = rows.reshape(-1, n_concepts)
    if not torch.isfinite(flat).all():
        raise BlendFieldError(f"{what} {_shown(rows)} are not all finite; give finite weights on the blend simplex")
    low = flat.min()
    if low < -SIMPLEX_TOLERANCE:
        raise BlendFieldError(f"{what} {_shown(rows)} hold {low.item():.6g} < 0; every weight must be >= 0 "
                              f"(within {SIMPLEX_TOLERANCE:g})")
    sums = flat.sum(-1)
    if full:
        worst = (sums - 1.0).abs().argmax()
        if (sums[worst] - 1.0).abs() > SIMPLEX_TOLERANCE:
            raise BlendFieldError(f"{what} {_shown(flat[worst])} sum to {sums[worst].item():.9g}, not 1 (within "
                                  f"{SIMPLEX_TOLERANCE:g}): the concepts share all the weight; rescale them to sum to 1")
    elif sums.max() > 1.0 + SIMPLEX_TOLERANCE:
        worst = sums.argmax()
        raise BlendFieldError(f"{what} {_shown(flat[worst])} sum to {sums[worst].item():.9g} > 1 (within "
                              f"{SIMPLEX_TOLERANCE:g}); rescale them to sum to at most 1")
    return flat, batched


def _shown(t: torch.Tensor) -> str:
    values = t.flatten()[:8].tolist()
    return str([round(v, 9) for v in values])[:-1] + (", ...]" if t.numel() > 8 else "]")


def check_weights(w, n_concepts: int, *, full: bool = True) -> torch.Tensor:
    """w as a (n,) or (B,n) float64 tensor after checking it lies on the blend simplex: one finite
    weight per concept, each >= 0, summing to 1 (``full``) or to at most 1, all within 1e-6.
    BlendFieldError names the value and the rule otherwise."""
    rows, batched = _as_rows(w, n_concepts, full)
    return rows if batched else rows[0]


def _barycentric(rows: torch.Tensor, full: bool) -> torch.Tensor:
    """(B,n) weights -> (B,m) barycentric coordinates of the field's simplex (m = n, or n + 1 with
    the source's share 1 - sum w last)."""
    return rows if full else torch.cat([rows, (1.0 - rows.sum(-1, keepdim=True)).clamp_min(0.0)], -1)


def _check_domain(n_concepts, full: bool, what: str) -> int:
    if isinstance(n_concepts, bool) or not isinstance(n_concepts, int) or n_concepts < 1:
        raise BlendFieldError(f"{what}: n_concepts must be a positive integer, got {n_concepts!r}")
    if full and n_concepts < 2:
        raise BlendFieldError(f"{what}: with full=True (weights summing to 1) one concept has a single weight "
                              f"vector; use full=False to blend one concept with the source over w in [0, 1]")
    return n_concepts + (0 if full else 1)


# ------------------------------------------------------------------------ parameterisations
@runtime_checkable
class JacobianParameterisation(Protocol):
    """What the Deformer optimises: ``jacobians(w)`` -> J (F,3,3), differentiable in
    ``parameters()`` (handed to Adam), with ``state_dict()`` / ``load_state_dict()`` for checkpoints."""

    def jacobians(self, w=None) -> torch.Tensor: ...

    def parameters(self): ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state) -> Any: ...


class ConstantJacobians(nn.Module):
    """One set of Jacobians J (F,3,3), the same at every w: a plain run at fixed weights.

    ``J`` is kept as the parameter itself when it already is one (so a Deformer's ``J`` and this
    object's stay one tensor); otherwise it is copied into a new parameter.
    """

    def __init__(self, J: torch.Tensor):
        super().__init__()
        if not isinstance(J, torch.Tensor) or not J.is_floating_point() or J.ndim != 3 or J.shape[1:] != (3, 3):
            shown = tuple(J.shape) if isinstance(J, torch.Tensor) else type(J).__name__
            raise BlendFieldError(f"ConstantJacobians: J must be a float (F,3,3) tensor, got {shown}")
        self.J = J if isinstance(J, nn.Parameter) else nn.Parameter(J.detach().clone())

    @property
    def n_faces(self) -> int:
        return self.J.shape[0]

    def jacobians(self, w=None) -> torch.Tensor:
        """J (F,3,3), whatever ``w`` is."""
        return self.J


def multi_indices(n_coordinates: int, degree: int) -> torch.Tensor:
    """(K, n_coordinates) int64: every alpha >= 0 with |alpha| = degree, K = C(degree + n - 1, n - 1),
    in descending lexicographic order, so the corners' indices come first for the first concepts
    ((degree, 0, ...), then the ones leading with degree - 1, ...)."""
    rows = []

    def extend(prefix: list[int], left: int, slots: int):
        if slots == 1:
            rows.append(prefix + [left])
            return
        for first in range(left, -1, -1):
            extend(prefix + [first], left - first, slots - 1)

    extend([], degree, n_coordinates)
    return torch.tensor(rows, dtype=torch.int64)


class BernsteinField(nn.Module):
    """J(w) as a Bernstein-Bezier simplex of Jacobian control sets (see the module docstring).

    n_concepts : concepts the weights blend (w has one entry per concept).
    degree : polynomial degree in w (>= 1; 1 is linear interpolation between the corners).
    n_faces : the mesh's face count F, or its (F,3) faces.
    full : True for weights summing to 1 (the keyframes' simplex); False for the whole BSD domain
        sum w <= 1, with the source as the extra corner.
    init : (F,3,3) Jacobians every control set starts from (a constant field); None: the identity,
        which solves to the source mesh exactly.

    ``control`` : (K,F,3,3) parameter, K = C(degree + m - 1, m - 1) control sets for m barycentric
    coordinates; row k belongs to ``alphas[k]``. The control set of corner e_j is ``corner(j)``.
    """

    def __init__(self, n_concepts: int, degree: int, n_faces, *, full: bool = True, init: torch.Tensor | None = None,
                 device=None, dtype: torch.dtype = torch.float32):
        super().__init__()
        m = _check_domain(n_concepts, full, "BernsteinField")
        if isinstance(degree, bool) or not isinstance(degree, int) or degree < 1:
            raise BlendFieldError(f"BernsteinField: degree must be an integer >= 1, got {degree!r}; "
                                  f"a field constant in w is ConstantJacobians")
        F = _face_count(n_faces)
        self.n_concepts, self.degree, self.full = n_concepts, degree, bool(full)
        alphas = multi_indices(m, degree)
        coef = [math.factorial(degree) / math.prod(math.factorial(a) for a in row) for row in alphas.tolist()]
        # CPU float64 constants (not buffers, so .to() leaves them): the basis is computed there
        self.alphas, self._coef = alphas, torch.tensor(coef, dtype=torch.float64)
        if init is None:
            start = torch.eye(3, dtype=dtype, device=device).expand(F, 3, 3)
        else:
            if not isinstance(init, torch.Tensor) or tuple(init.shape) != (F, 3, 3):
                shown = tuple(init.shape) if isinstance(init, torch.Tensor) else type(init).__name__
                raise BlendFieldError(f"BernsteinField: init must be a ({F},3,3) tensor, got {shown}")
            start = init.detach().to(device=device, dtype=dtype)
        self.control = nn.Parameter(start.expand(len(alphas), F, 3, 3).clone())

    @property
    def n_faces(self) -> int:
        return self.control.shape[1]

    @property
    def n_controls(self) -> int:
        return self.control.shape[0]

    def corner_index(self, j: int) -> int:
        """Row of ``control`` that is J(e_j), the control set of concept j's corner."""
        if not 0 <= j < self.n_concepts:
            raise BlendFieldError(f"corner {j} out of range for a field over {self.n_concepts} concepts")
        target = torch.zeros(self.alphas.shape[1], dtype=torch.int64)
        target[j] = self.degree
        return int((self.alphas == target).all(-1).nonzero()[0, 0])

    def corner(self, j: int) -> torch.Tensor:
        """J(e_j) (F,3,3): the control set the field reproduces exactly at concept j's corner."""
        return self.control[self.corner_index(j)]

    def basis(self, w) -> torch.Tensor:
        """Bernstein basis values B_alpha(w): (K,) for w (n,), (B,K) for w (B,n); checked weights."""
        rows, batched = _as_rows(w, self.n_concepts, self.full)
        out = self._basis(rows)
        return out if batched else out[0]

    def _basis(self, rows: torch.Tensor) -> torch.Tensor:
        b = _barycentric(rows, self.full)  # (B, m), detached: J(w) is differentiable in the control sets only
        return self._coef * (b[:, None, :] ** self.alphas).prod(-1)  # 0 ** 0 = 1: exact at the corners

    def jacobians(self, w) -> torch.Tensor:
        """J(w): (F,3,3) for w (n,), (B,F,3,3) for a batch w (B,n); differentiable in ``control``
        (one matrix product over the control sets). w is checked to lie on the field's simplex."""
        rows, batched = _as_rows(w, self.n_concepts, self.full)
        basis = self._basis(rows).to(device=self.control.device, dtype=self.control.dtype)
        K, F = self.control.shape[:2]
        J = (basis @ self.control.reshape(K, F * 9)).reshape(-1, F, 3, 3)
        return J if batched else J[0]

    def extra_repr(self) -> str:
        return f"n_concepts={self.n_concepts}, degree={self.degree}, n_faces={self.n_faces}, full={self.full}"


def _face_count(n_faces) -> int:
    if isinstance(n_faces, (int, np.integer)) and not isinstance(n_faces, bool):
        F = int(n_faces)
    elif getattr(n_faces, "ndim", None) == 2 and n_faces.shape[1] == 3:
        F = int(n_faces.shape[0])
    else:
        raise BlendFieldError(f"BernsteinField: n_faces must be the face count or the (F,3) faces, got "
                              f"{getattr(n_faces, 'shape', n_faces)!r}")
    if F < 1:
        raise BlendFieldError(f"BernsteinField: a mesh needs at least one face, got {F}")
    return F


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
        m = _check_domain(n_concepts, full, "WeightSchedule")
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


# ------------------------------------------------------------------------------------- files
def geometry_hash(vertices, faces) -> str:
    """sha256 of a mesh's geometry as a field depends on it: vertex positions (float64) and faces (int64)."""
    def plain(a, dtype):
        a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else a
        return np.ascontiguousarray(a, dtype=dtype).tobytes()

    h = hashlib.sha256(plain(vertices, np.float64))
    h.update(plain(faces, np.int64))
    return h.hexdigest()


_REQUIRED_META = ("concepts", "geometry_hash", "model", "model_fingerprint")


def save_field(path: str | os.PathLike, field: BernsteinField, meta: Mapping[str, Any]) -> Path:
    """Write ``field`` to ``path`` (safetensors, atomically) with JSON metadata.

    meta : must hold ``concepts`` (one entry per concept: names, prompts or records), ``geometry_hash``
        (:func:`geometry_hash` of the source mesh), ``model`` and ``model_fingerprint``
        (``tokens.model_fingerprint``); more JSON-serialisable keys are kept. The field's own shape
        (n_concepts, degree, full, n_faces) is recorded from the field itself. Returns the path.
    """
    from safetensors.torch import save_file

    if not isinstance(field, BernsteinField):
        raise TypeError(f"save_field saves a BernsteinField, got {type(field).__name__}")
    missing = [k for k in _REQUIRED_META if k not in meta]
    if missing:
        raise BlendFieldError(f"save_field: meta lacks {missing}; give {list(_REQUIRED_META)} so a load can check "
                              f"the mesh, the model and the concepts")
    concepts = list(meta["concepts"])
    if len(concepts) != field.n_concepts:
        raise BlendFieldError(f"save_field: meta names {len(concepts)} concepts {concepts} for a field over "
                              f"{field.n_concepts}; give one entry per concept")
    shape = dict(n_concepts=field.n_concepts, degree=field.degree, full=field.full, n_faces=field.n_faces)
    try:
        text = json.dumps(dict(meta), sort_keys=True)
    except TypeError as exc:
        raise BlendFieldError(f"save_field: meta must be JSON-serialisable ({exc})") from exc
    header = dict(format=FIELD_FORMAT, version=FIELD_VERSION, field=json.dumps(shape), meta=text)
    path = Path(path)
    with atomic_path(path) as tmp:
        save_file({"control": field.control.detach().cpu().contiguous()}, str(tmp), metadata=header)
    return path


def load_field(path: str | os.PathLike, *, n_concepts: int | None = None, n_faces: int | None = None,
               geometry_hash: str | None = None, model: str | None = None, model_fingerprint: str | None = None,
               device=None, dtype: torch.dtype | None = None) -> tuple[BernsteinField, dict]:
    """(field, meta) from :func:`save_field`'s file. Each of n_concepts, n_faces, geometry_hash and
    model_fingerprint that is given must match the file's (``model``, the current model's name,
    only goes into the message); BlendFieldError names both sides otherwise. meta holds the saved
    keys plus n_concepts, degree, full and n_faces. dtype: the saved one unless given."""
    tensors, header = read_safetensors(path, FIELD_FORMAT, FIELD_VERSION, "blend field")
    try:
        shape, meta = json.loads(header["field"]), json.loads(header["meta"])
        control = tensors["control"]
        k, F = int(shape["n_concepts"]), int(shape["n_faces"])
        degree, full = int(shape["degree"]), bool(shape["full"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path} is a damaged blend field file ({type(exc).__name__}: {exc}); save it again") from exc
    names = ", ".join(str(c) for c in meta.get("concepts", []))
    if n_concepts is not None and n_concepts != k:
        raise BlendFieldError(f"{path} is a field over {k} concepts ({names}), but {n_concepts} are given; give "
                              f"the same {k} concepts in the same order, or train a field for these")
    theirs_mesh = f"{F} faces, geometry {str(meta.get('geometry_hash'))[:12]}"
    if (n_faces is not None and n_faces != F) or (geometry_hash is not None and geometry_hash != meta.get("geometry_hash")):
        mine = f"{n_faces if n_faces is not None else '?'} faces, geometry {(geometry_hash or '?')[:12]}"
        raise BlendFieldError(f"{path} was trained on another mesh ({theirs_mesh}) than this one ({mine}); load the "
                              f"mesh it was trained on, or train a field on this one")
    if model_fingerprint is not None and model_fingerprint != meta.get("model_fingerprint"):
        raise BlendFieldError(f"{path} was trained with model {meta.get('model')!r} (fingerprint "
                              f"{meta.get('model_fingerprint')}), but this one is {model!r} (fingerprint "
                              f"{model_fingerprint}); load that model, or train a field with this one")
    field = BernsteinField(k, degree, F, full=full, device=device, dtype=dtype or control.dtype)
    if tuple(control.shape) != tuple(field.control.shape):
        raise ValueError(f"{path} is a damaged blend field file: control sets of shape {tuple(control.shape)} for "
                         f"{k} concepts, degree {degree}, {F} faces (expected {tuple(field.control.shape)}); save it again")
    with torch.no_grad():
        field.control.copy_(control)
    return field, dict(meta, **shape)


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


# ------------------------------------------------------------------ a field without its model
class BlendField:
    """A trained field and what evaluating it needs, without a model: J(w), then one Poisson solve
    (the notebook's sliders, exports). ``Deformer.blend_field()`` builds one from a run,
    :meth:`load` from :meth:`save`'s file and the source mesh.

    field : the BernsteinField;  source : the source Mesh (the field is over its unit-box copy);
    names : one name per concept;  weights : the default w (n,) of :meth:`vertices`;
    keep : (F,) bool faces the final masked solve keeps (single-target localisation), or None;
    outside : how it treats the others (``roi.masked_solve_outside``: "identity" resets J to I
    there, "fixed" holds their vertices at the source);  meta : :func:`save_field`'s metadata
    (geometry hash, model, fingerprint, ...);  solver : the source's PoissonSolver, if built already.
    """

    def __init__(self, field: BernsteinField, source: Mesh, *, names, weights=None, keep=None,
                 outside: str = "identity", meta: Mapping[str, Any] | None = None, solver: PoissonSolver | None = None):
        self.field, self.source, self.names = field, source, [str(n) for n in names]
        if len(self.names) != field.n_concepts:
            raise BlendFieldError(f"BlendField: {len(self.names)} names {self.names} for a field over "
                                  f"{field.n_concepts} concepts; give one per concept")
        self.mesh, self.normalization = source.normalized()
        self.solver = solver if solver is not None else PoissonSolver(self.mesh.vertices, self.mesh.faces)
        if weights is None:
            weights = [1.0 / field.n_concepts] * field.n_concepts
        self.weights = check_weights(weights, field.n_concepts, full=field.full)
        self.keep = None if keep is None else torch.as_tensor(keep, dtype=torch.bool, device=field.control.device)
        if self.keep is not None and self.keep.shape != (field.n_faces,):
            raise BlendFieldError(f"BlendField: keep must be ({field.n_faces},) bool, got {tuple(self.keep.shape)}")
        self.outside, self.meta = outside, dict(meta or {})

    @property
    def n_concepts(self) -> int:
        return self.field.n_concepts

    def jacobians(self, w=None) -> torch.Tensor:
        """J(w) (F,3,3) (default w: ``weights``), checked to lie on the field's simplex."""
        with torch.no_grad():
            return self.field.jacobians(self.weights if w is None else w)

    def vertices(self, w=None, *, source_units: bool = True) -> np.ndarray:
        """(N,3) float64 mesh at w (n,) (default ``weights``), or (B,N,3) for a batch (B,n): J(w),
        one Poisson solve each, with the final masked solve where the run used it."""
        rows = check_weights(self.weights if w is None else w, self.n_concepts, full=self.field.full)
        batched = rows.ndim == 2
        out = [self._solve(self.jacobians(row)) for row in (rows if batched else rows[None])]
        V = np.stack([self.normalization.undo(v) if source_units else v for v in out])
        return V if batched else V[0]

    def _solve(self, J: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            if self.keep is None:
                V = self.solver.solve(J)
            elif self.outside == "fixed":
                V = self.solver.solve_fixed_outside(J, self.keep)
            else:
                V = self.solver.solve(J, keep=self.keep)
        return V.double().cpu().numpy()

    def save(self, path: str | os.PathLike) -> Path:
        """:func:`save_field` with this field's names, default weights and final-solve mask."""
        meta = dict(self.meta, names=self.names, weights=self.weights.tolist(), masked_solve_outside=self.outside,
                    final_faces=None if self.keep is None else self.keep.nonzero()[:, 0].tolist())
        meta.setdefault("concepts", self.names)
        return save_field(path, self.field, meta)

    @classmethod
    def load(cls, path: str | os.PathLike, source: Mesh, *, n_concepts: int | None = None,
             model: str | None = None, model_fingerprint: str | None = None, device=None) -> BlendField:
        """:meth:`save`'s file for ``source`` (the mesh it was trained on: refused otherwise, as is
        another concept count or, given ``model_fingerprint``, another model)."""
        if not isinstance(source, Mesh):
            raise TypeError(f"BlendField.load: source must be a Mesh, got {type(source).__name__}")
        field, meta = load_field(path, n_concepts=n_concepts, n_faces=source.n_faces,
                                 geometry_hash=geometry_hash(source.vertices, source.faces), model=model,
                                 model_fingerprint=model_fingerprint, device=device)
        keep = meta.get("final_faces")
        if keep is not None:
            keep = torch.zeros(field.n_faces, dtype=torch.bool).index_fill_(0, torch.as_tensor(keep, dtype=torch.long),
                                                                           True)
        names = meta.get("names") or [str(c) for c in meta["concepts"]]
        return cls(field, source, names=names, weights=meta.get("weights"), keep=keep,
                   outside=meta.get("masked_solve_outside", "identity"), meta=meta)


# ---------------------------------------------------------------------- paths and even steps
def _waypoints(waypoints, full: bool) -> np.ndarray:
    P = np.asarray(waypoints.detach().cpu() if isinstance(waypoints, torch.Tensor) else waypoints, dtype=np.float64)
    if P.ndim != 2 or len(P) < 2:
        raise BlendFieldError(f"a path through the simplex needs (P,n) waypoints with P >= 2, got shape {P.shape}")
    check_weights(P, P.shape[1], full=full)
    moves = np.concatenate([[True], np.linalg.norm(np.diff(P, axis=0), axis=1) > 0])
    if moves.sum() < 2:
        raise BlendFieldError(f"path waypoints {P.tolist()} are all one weight vector; give a path that moves")
    return P[moves]  # a repeated waypoint is a segment of zero length, which no parameter can run along


def path_weights(waypoints, t, *, full: bool = True) -> np.ndarray:
    """Weights along the polyline through ``waypoints`` (P,n) at parameters t in [0,1] (by weight-space
    length, so t = 0 and t = 1 are the first and last waypoints exactly): (len(t), n) float64."""
    P = _waypoints(waypoints, full)
    t = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), 0.0, 1.0)
    lengths = np.linalg.norm(np.diff(P, axis=0), axis=1)
    knots = np.concatenate([[0.0], np.cumsum(lengths)]) / lengths.sum()
    seg = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(P) - 2)
    s = np.clip((t - knots[seg]) / (knots[seg + 1] - knots[seg]), 0.0, 1.0)[:, None]
    return (1.0 - s) * P[seg] + s * P[seg + 1]  # exact at both ends of each segment


def _vertices(shape: Callable, w: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        V = shape(torch.as_tensor(w, dtype=torch.float64))
    V = V.detach().to("cpu", torch.float64).numpy() if isinstance(V, torch.Tensor) else np.asarray(V, np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise BlendFieldError(f"the shape function must return (N,3) vertices, got shape {V.shape} at w={w.tolist()}")
    return V


def _distance(A: np.ndarray, B: np.ndarray) -> float:
    """Shape change between two vertex sets: the root of the symmetric Chamfer distance (squared
    units), so that changes add up along a path like lengths do."""
    return math.sqrt(chamfer_distance(A, B))


def shape_steps(shape: Callable, weights) -> np.ndarray:
    """(K-1,) shape change between neighbouring weight vectors of ``weights`` (K,n): root symmetric
    Chamfer between the vertices ``shape(w)`` (N,3) gives (the caller's field evaluation and solve)."""
    W = np.asarray(weights.detach().cpu() if isinstance(weights, torch.Tensor) else weights, dtype=np.float64)
    V = [_vertices(shape, w) for w in W]
    return np.array([_distance(a, b) for a, b in zip(V[:-1], V[1:])])


def step_ratio(shape: Callable, weights) -> float:
    """Largest over smallest neighbouring shape change along ``weights`` (K,n): 1 for equal steps,
    inf when some step changes nothing while another does (1 when none changes anything)."""
    steps = shape_steps(shape, weights)
    if steps.max() == 0:
        return 1.0
    return float(steps.max() / steps.min()) if steps.min() > 0 else math.inf


class ShapePath:
    """The shape's arc length along a path through the blend simplex, and its inverse.

    shape : w (n,) float64 tensor -> vertices (N,3) (tensor or array): the field's evaluation and
        one solve, supplied by the caller. waypoints : (P,n) weight vectors the path runs through
        (e.g. two corners). samples : the path starts with this many equally spaced parameters;
        every interval whose shape change exceeds length / (samples - 1) is then halved, until none
        is or ``max_samples`` shapes were evaluated, so a weight range where the shape snaps gets
        the samples it needs.

    ``t`` (S,) parameters, ``weights`` (S,n), ``steps`` (S-1,) root Chamfer between neighbours,
    ``arc`` (S,) cumulative arc length from t = 0, ``length`` the total.
    """

    def __init__(self, shape: Callable, waypoints, *, samples: int = 17, max_samples: int = 129, full: bool = True):
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2 or max_samples < samples:
            raise BlendFieldError(f"ShapePath: need samples >= 2 and max_samples >= samples, got {samples!r} and "
                                  f"{max_samples!r}")
        self.waypoints, self.full, self.shape = _waypoints(waypoints, full), bool(full), shape
        t = list(np.linspace(0.0, 1.0, samples))
        V = [_vertices(shape, w) for w in path_weights(self.waypoints, t, full=full)]
        steps = [_distance(a, b) for a, b in zip(V[:-1], V[1:])]
        while len(t) < max_samples:
            target = sum(steps) / (samples - 1)
            wide = [i for i, s in enumerate(steps) if s > target * (1 + 1e-9)]
            if not wide:
                break
            chosen = sorted(wide, key=lambda i: -steps[i])[: max_samples - len(t)]  # the widest, within budget
            for i in sorted(chosen, reverse=True):  # from the end, so the indices still to do stay put
                mid = 0.5 * (t[i] + t[i + 1])
                Vm = _vertices(shape, path_weights(self.waypoints, [mid], full=full)[0])
                t.insert(i + 1, mid)
                V.insert(i + 1, Vm)
                steps[i: i + 1] = [_distance(V[i], Vm), _distance(Vm, V[i + 2])]
        self.t = np.array(t)
        self.weights = path_weights(self.waypoints, self.t, full=full)
        self.steps = np.array(steps)
        self.arc = np.concatenate([[0.0], np.cumsum(self.steps)])
        self.length = float(self.arc[-1])

    def weights_at(self, t) -> np.ndarray:
        """Raw weights (len(t), n) at path parameters t in [0,1]."""
        return path_weights(self.waypoints, t, full=self.full)

    def even_t(self, steps: int) -> np.ndarray:
        """(steps+1,) path parameters splitting the shape's arc length into ``steps`` equal parts
        (piecewise-linear inverse of the measured arc length, monotone; equal in t where the shape
        does not change at all)."""
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise BlendFieldError(f"even steps: need a positive number of steps, got {steps!r}")
        if self.length == 0:
            return np.linspace(0.0, 1.0, steps + 1)
        out = np.interp(np.linspace(0.0, self.length, steps + 1), self.arc, self.t)
        out[0], out[-1] = 0.0, 1.0
        return np.maximum.accumulate(out)

    def even_weights(self, steps: int) -> np.ndarray:
        """The raw weights (steps+1, n) that ``steps`` equal arc-length slider steps stand for."""
        return self.weights_at(self.even_t(steps))

    def raw_weights(self, steps: int) -> np.ndarray:
        """(steps+1, n) weights at ``steps`` equal steps of the path parameter (the raw slider)."""
        return self.weights_at(np.linspace(0.0, 1.0, steps + 1))

    def step_ratios(self, steps: int = 10) -> dict[str, float]:
        """{"raw": ..., "even": ...}: largest over smallest shape change of ``steps`` raw and even
        slider steps, each measured by evaluating the shape at those weights."""
        return dict(raw=step_ratio(self.shape, self.raw_weights(steps)),
                    even=step_ratio(self.shape, self.even_weights(steps)))

