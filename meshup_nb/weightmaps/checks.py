"""What every part of the weight maps checks: the error type, the sum tolerance, the mesh's
geometry hash and the validation of meshes, scalars and (N,) maps."""
from __future__ import annotations

import hashlib

import numpy as np

from meshup_nb.mesh import unit_box

__all__ = ["SUM_TOLERANCE", "WeightMapError", "checked_map", "checked_scalar", "geometry_hash", "geometry_of",
           "is_number"]

# weights written in decimal (0.7 + 0.2 + 0.1) sum a few ulps above 1; that is not "above 1"
SUM_TOLERANCE = 1e-9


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


def geometry_of(mesh) -> tuple[np.ndarray, np.ndarray]:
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


def is_number(x) -> bool:
    return isinstance(x, (int, float, np.number)) and not isinstance(x, (bool, np.bool_))


def checked_scalar(x, name: str) -> float:
    if not is_number(x) or not 0.0 <= x <= 1.0:
        raise WeightMapError(f"weight of {name!r} must be a number in [0, 1], got {x!r}")
    return float(x)


def checked_map(values, n: int, name: str) -> np.ndarray:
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

