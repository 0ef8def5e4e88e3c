"""Even steps: the shape's arc length along a path through the blend simplex, and the raw weights
that equal arc-length steps stand for."""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from meshup_nb.metrics import chamfer_distance

from .field import BlendFieldError, check_weights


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


# ------------------------------------------------------------------ a trained field's paths
def corner_path(n_concepts: int, *, full: bool = True, concepts=None) -> np.ndarray:
    """(P,n) waypoints through the corners of ``concepts`` (default: all) in order, from the source
    (all zeros) first where the domain has it (``full=False``)."""
    chosen = list(range(n_concepts)) if concepts is None else [int(j) for j in concepts]
    corners = np.eye(n_concepts)[chosen]
    return corners if full else np.concatenate([np.zeros((1, n_concepts)), corners])


def field_path(field, waypoints=None, *, samples: int = 17, max_samples: int = 129) -> ShapePath:
    """The :class:`ShapePath` of a trained field's mesh (a BlendField: ``field.vertices(w)``, one
    solve each) along ``waypoints`` (P,n) (default: :func:`corner_path` over all its concepts)."""
    full = field.field.full
    if waypoints is None:
        waypoints = corner_path(field.n_concepts, full=full)
    return ShapePath(lambda w: field.vertices(w.numpy()), waypoints, samples=samples, max_samples=max_samples,
                     full=full)


def even_grid(field, waypoints=None, k: int = 4, **path_options) -> np.ndarray:
    """(k+1, n) weight vectors along ``waypoints`` that are ``k`` equal steps of the field's shape
    change (:meth:`ShapePath.even_weights`): a keyframe grid laid out evenly in shape space, e.g.
    ``KeyframeSet(source, concepts, even_grid(field, k=4), folder)``. ``path_options`` go to
    :func:`field_path`."""
    return field_path(field, waypoints, **path_options).even_weights(k)
