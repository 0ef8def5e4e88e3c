"""The shape world of the bundled model: procedural genus-0 shapes with compositional captions.

Every shape is star-shaped about its centre, so each one is an icosphere whose unit directions d are
pushed out to the shape's boundary, r(d) * d. That gives every reference shape the same
connectivity as the icosphere deformations start from, which keeps Chamfer metrics honest (no
tessellation-density bias between shapes) and makes shapes cheap to build on the fly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OBJECT_WORDS = ("sphere", "cube", "cylinder", "cone", "pyramid", "octahedron", "capsule", "star")
MODIFIER_WORDS = ("tall", "flat", "twisted")

_BIG = 1e6


def _ray_polytope(d: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Distance along unit rays d (N,3) from the origin to the boundary of {x : n_k . x <= o_k}."""
    dots = d @ normals.T  # (N,K)
    with np.errstate(divide="ignore"):
        t = np.where(dots > 1e-9, offsets[None, :] / np.maximum(dots, 1e-9), _BIG)
    return t.min(axis=1)


def _ray_cylinder(d: np.ndarray, radius: float, half_height: float) -> np.ndarray:
    radial = np.linalg.norm(d[:, [0, 2]], axis=1)
    t_side = np.where(radial > 1e-9, radius / np.maximum(radial, 1e-9), _BIG)
    t_cap = np.where(np.abs(d[:, 1]) > 1e-9, half_height / np.maximum(np.abs(d[:, 1]), 1e-9), _BIG)
    return np.minimum(t_side, t_cap)


def _ray_cone(d: np.ndarray, radius: float, half_height: float) -> np.ndarray:
    """Cone with apex at +y*h and base disc of `radius` at -y*h."""
    h = half_height
    # side: radial(x) = radius * (h - y) / (2h)  ->  t * rho = radius * (h - t*dy) / (2h)
    rho = np.linalg.norm(d[:, [0, 2]], axis=1)
    denom = rho + radius * d[:, 1] / (2 * h)
    t_side = np.where(denom > 1e-9, (radius / 2) / np.maximum(denom, 1e-9), _BIG)
    t_base = np.where(d[:, 1] < -1e-9, h / np.maximum(-d[:, 1], 1e-9), _BIG)
    return np.minimum(t_side, t_base)


def _ray_capsule(d: np.ndarray, radius: float, half_length: float) -> np.ndarray:
    """Capsule along y: cylinder of `radius` over |y| <= half_length with hemispherical caps."""
    rho = np.linalg.norm(d[:, [0, 2]], axis=1)
    t_side = np.where(rho > 1e-9, radius / np.maximum(rho, 1e-9), _BIG)
    hits_side = np.abs(t_side * d[:, 1]) <= half_length
    # cap sphere centred at c = sign(dy) * half_length * e_y:  |t d - c|^2 = r^2, far root.
    c = np.sign(d[:, 1]) * half_length
    b = d[:, 1] * c
    disc = np.maximum(b * b - (c * c - radius * radius), 0.0)
    t_cap = b + np.sqrt(disc)
    return np.where(hits_side, t_side, t_cap)


def _star_radius(d: np.ndarray) -> np.ndarray:
    """Spiky ball: a core sphere with 14 spikes (cube corners + face centres)."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    faces = np.concatenate([np.eye(3), -np.eye(3)])
    spikes = np.concatenate([corners / np.sqrt(3.0), faces])
    align = np.clip(d @ spikes.T, 0.0, 1.0).max(axis=1)
    return 0.55 + 0.45 * align ** 24


def base_radius(word: str, d: np.ndarray) -> np.ndarray:
    if word == "sphere":
        return np.ones(len(d))
    if word == "cube":
        n = np.concatenate([np.eye(3), -np.eye(3)])
        return _ray_polytope(d, n, np.full(6, 0.6))
    if word == "octahedron":
        n = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return _ray_polytope(d, n / np.sqrt(3.0), np.full(8, 1.0 / np.sqrt(3.0)))
    if word == "pyramid":
        # square base at y=-0.6, apex at y=+0.9, base half-width 0.8
        h_base, h_apex, w = 0.6, 0.9, 0.8
        side_normals = []
        for axis, sign in ((0, 1), (0, -1), (2, 1), (2, -1)):
            n = np.zeros(3)
            n[axis] = sign * (h_apex + h_base)
            n[1] = w
            side_normals.append(n / np.linalg.norm(n))
        normals = np.array(side_normals + [[0.0, -1.0, 0.0]])
        apex = np.array([0.0, h_apex, 0.0])
        offsets = np.array([normals[k] @ apex for k in range(4)] + [h_base])
        return _ray_polytope(d, normals, offsets)
    if word == "cylinder":
        return _ray_cylinder(d, 0.6, 0.75)
    if word == "cone":
        return _ray_cone(d, 0.8, 0.75)
    if word == "capsule":
        return _ray_capsule(d, 0.45, 0.5)
    if word == "star":
        return _star_radius(d)
    raise ValueError(f"unknown shape word {word!r}; the shape world knows {', '.join(OBJECT_WORDS)}")


def apply_modifier(points: np.ndarray, modifier: str | None, strength: float) -> np.ndarray:
    p = points.copy()
    if modifier is None:
        return p
    if modifier == "tall":
        p[:, 1] *= 1.0 + 0.7 * strength
        p[:, [0, 2]] *= 1.0 - 0.2 * strength
    elif modifier == "flat":
        p[:, 1] *= 1.0 - 0.55 * strength
        p[:, [0, 2]] *= 1.0 + 0.15 * strength
    elif modifier == "twisted":
        span = np.ptp(p[:, 1]) + 1e-9
        angle = (p[:, 1] - p[:, 1].min()) / span * (np.pi / 2) * strength
        c, s = np.cos(angle), np.sin(angle)
        x, z = p[:, 0].copy(), p[:, 2].copy()
        p[:, 0], p[:, 2] = c * x - s * z, s * x + c * z
    else:
        raise ValueError(f"unknown modifier {modifier!r}; the shape world knows {', '.join(MODIFIER_WORDS)}")
    return p


def unit_icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    d = np.asarray(sphere.vertices, dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True), np.asarray(sphere.faces, dtype=np.int64)


@dataclass(frozen=True)
class ShapeSpec:
    """One caption-able shape: an object word with an optional modifier."""

    word: str
    modifier: str | None = None

    def caption(self) -> str:
        return f"a {self.modifier} {self.word}" if self.modifier else f"a {self.word}"


def shape_mesh(
    word: str,
    modifier: str | None = None,
    *,
    subdivisions: int = 4,
    strength: float = 1.0,
    jitter: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N,3) float64 centred in the unit box and faces (F,3) int64 of a shape-world shape.

    jitter : optional (3,) per-axis scale factors (data augmentation), applied before the modifier.
    The result is normalised so its bounding box is centred at the origin with half-extent 1.
    """
    d, faces = unit_icosphere(subdivisions)
    points = d * base_radius(word, d)[:, None]
    if jitter is not None:
        points = points * np.asarray(jitter, dtype=np.float64)[None, :]
    points = apply_modifier(points, modifier, strength)
    lo, hi = points.min(axis=0), points.max(axis=0)
    points = (points - (lo + hi) / 2) / ((hi - lo).max() / 2)
    return points, faces


def all_specs() -> list[ShapeSpec]:
    """Every caption of the shape world: each object word bare and with each modifier."""
    return [ShapeSpec(w, m) for w in OBJECT_WORDS for m in (None, *MODIFIER_WORDS)]
