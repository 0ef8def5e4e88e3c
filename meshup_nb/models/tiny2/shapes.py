"""The second shape world: today's bodies and modifiers, plus attachments at places on the body.

"a cube with a spike on top", "a tall cone with a bump on the side", "a sphere with horns". An
attachment is a radial bump of the body's boundary about one direction, so every shape stays
star-shaped about its centre and keeps the icosphere's connectivity (as in
:mod:`meshup_nb.models.tiny.shapes`). Attachments give the renders parts that differ from place to
place, which is what a model's self-attention has to tell apart to be local.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshup_nb.models.tiny.shapes import (
    MODIFIER_WORDS,
    OBJECT_WORDS,
    apply_modifier,
    base_radius,
    unit_icosphere,
)

ATTACHMENT_WORDS = ("spike", "bump", "horns")
PLACE_WORDS = ("top", "side")
# horns are a pair on the top; a single horn on the side would be a spike
ATTACHMENT_PLACES = {"spike": PLACE_WORDS, "bump": PLACE_WORDS, "horns": ("top",)}
# (height as a fraction of the body's radius along the axis, angular half-width in radians).
# Chosen so that at 64 px from 3-4 bbox half-extents a spike is ~5 px wide and clearly pointed,
# and a bump is a rounded swelling about a third of the body's width.
_SPIKE = (0.75, 0.32)
_BUMP = (0.35, 0.65)
_HORN = (0.6, 0.22)
_HORN_TILT = np.deg2rad(40.0)  # each horn leans this far from the vertical, in opposite directions


@dataclass(frozen=True)
class Shape2Spec:
    """One caption-able shape: an object word, an optional modifier, an optional attachment and place."""

    word: str
    modifier: str | None = None
    attachment: str | None = None
    place: str | None = None

    def __post_init__(self):
        if self.word not in OBJECT_WORDS:
            raise ValueError(f"unknown shape word {self.word!r}; the shape world knows {', '.join(OBJECT_WORDS)}")
        if self.modifier is not None and self.modifier not in MODIFIER_WORDS:
            raise ValueError(f"unknown modifier {self.modifier!r}; the shape world knows {', '.join(MODIFIER_WORDS)}")
        if self.attachment is None:
            if self.place is not None:
                raise ValueError(f"place {self.place!r} given without an attachment; add one of {ATTACHMENT_WORDS}")
            return
        if self.attachment not in ATTACHMENT_WORDS:
            raise ValueError(
                f"unknown attachment {self.attachment!r}; the shape world knows {', '.join(ATTACHMENT_WORDS)}")
        if self.place not in ATTACHMENT_PLACES[self.attachment]:
            raise ValueError(
                f"attachment {self.attachment!r} goes at {ATTACHMENT_PLACES[self.attachment]}, got place "
                f"{self.place!r}")

    def body_caption(self) -> str:
        return f"a {self.modifier} {self.word}" if self.modifier else f"a {self.word}"

    def attachment_phrase(self) -> str:
        """"" for a bare body, else e.g. "with a spike on top", "with a bump on the side", "with horns"."""
        if self.attachment is None:
            return ""
        if self.attachment == "horns":
            return "with horns"
        where = "on top" if self.place == "top" else "on the side"
        return f"with a {self.attachment} {where}"

    def caption(self) -> str:
        phrase = self.attachment_phrase()
        return f"{self.body_caption()} {phrase}" if phrase else self.body_caption()


def all_specs() -> list[Shape2Spec]:
    """Every caption of the shape world: each body (word x modifier) bare and with each attachment."""
    attachments = [(None, None)] + [(a, p) for a in ATTACHMENT_WORDS for p in ATTACHMENT_PLACES[a]]
    return [Shape2Spec(w, m, a, p) for w in OBJECT_WORDS for m in (None, *MODIFIER_WORDS) for a, p in attachments]


def _axis(elevation: float, azimuth: float) -> np.ndarray:
    return np.array([np.cos(elevation) * np.sin(azimuth), np.sin(elevation), np.cos(elevation) * np.cos(azimuth)])


def attachment_axes(attachment: str, place: str, rng: np.random.Generator | None = None) -> list[np.ndarray]:
    """Unit directions (3,) the attachment grows along; rng jitters them (up to 12 degrees)."""
    jitter = (lambda: rng.uniform(-0.2, 0.2)) if rng is not None else (lambda: 0.0)
    if attachment == "horns":
        azimuth = jitter() * 5  # the pair's plane; the object is turned about y anyway
        return [_axis(np.pi / 2 - _HORN_TILT + jitter(), azimuth + turn) for turn in (0.0, np.pi)]
    if place == "top":
        return [_axis(np.pi / 2 - abs(jitter()), jitter() * 5)]
    return [_axis(jitter(), jitter() * 5)]


def _profile(cos_angle: np.ndarray, half_width: float, sharp: bool) -> np.ndarray:
    angle = np.arccos(np.clip(cos_angle, -1.0, 1.0))
    u = np.clip(1.0 - angle / half_width, 0.0, 1.0)
    # spike: a cone-like point (u^1.5); bump: a smooth cap with zero slope at its rim and top
    return u ** 1.5 if sharp else np.sin(u * np.pi / 2) ** 2


def attachment_radius(d: np.ndarray, base: np.ndarray, attachment: str, axes: list[np.ndarray],
                      scale: float = 1.0) -> np.ndarray:
    """Radius (N,) of the body `base` (N,) along unit rays d (N,3) with the attachment grown on it."""
    height, width = {"spike": _SPIKE, "bump": _BUMP, "horns": _HORN}[attachment]
    r = base.copy()
    for axis in axes:
        along = base[np.argmax(d @ axis)]  # the body's radius where the attachment stands
        r = np.maximum(r, base + scale * height * along * _profile(d @ axis, width, attachment != "bump"))
    return r


def shape_mesh(
    spec: Shape2Spec,
    *,
    subdivisions: int = 4,
    strength: float = 1.0,
    jitter: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N,3) float64 centred in the unit box and faces (F,3) int64 of a shape-world shape.

    jitter : optional (3,) per-axis scale factors, applied before the modifier. rng : optional,
    jitters the attachment's direction and size (data augmentation). The result is normalised so
    its bounding box is centred at the origin with half-extent 1.
    """
    d, faces = unit_icosphere(subdivisions)
    r = base_radius(spec.word, d)
    if spec.attachment is not None:
        axes = attachment_axes(spec.attachment, spec.place, rng)
        scale = rng.uniform(0.85, 1.15) if rng is not None else 1.0
        r = attachment_radius(d, r, spec.attachment, axes, scale)
    points = d * r[:, None]
    if jitter is not None:
        points = points * np.asarray(jitter, dtype=np.float64)[None, :]
    points = apply_modifier(points, spec.modifier, strength)
    lo, hi = points.min(axis=0), points.max(axis=0)
    points = (points - (lo + hi) / 2) / ((hi - lo).max() / 2)
    return points, faces
