"""The blend simplex's weights and the Jacobian parameterisations over it: the protocol a Deformer
optimises, :class:`ConstantJacobians` (one J) and :class:`BernsteinField` (J(w), see the package docstring)."""
from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

SIMPLEX_TOLERANCE = 1e-6  # the same slack guidance.bsd gives a weight sum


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


def check_domain(n_concepts, full: bool, what: str) -> int:
    """The number m of barycentric coordinates of the domain ``full`` over ``n_concepts`` concepts
    (n, or n + 1 with the source corner); BlendFieldError, prefixed with ``what``, for no such domain."""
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
    """J(w) as a Bernstein-Bezier simplex of Jacobian control sets (see the package docstring).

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
        m = check_domain(n_concepts, full, "BernsteinField")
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
