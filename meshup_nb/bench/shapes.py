"""Reference shapes and surface samples shared by the benchmarks that measure where a mesh went.

Distances to a shape-world word use every turn of its reference about the vertical axis: the
bundled model is trained on shapes at random turns (its cameras cover all azimuths), so a cube
turned by 40 degrees is as right as an axis-aligned one. Points are centred and scaled to an RMS
radius of 0.5 (``metrics.normalize_points``), which, unlike a bounding box, does not change size
when the shape turns. Figures from this metric are not comparable with the unit-box, axis-aligned
Chamfer distances that earlier benchmark runs reported.
"""
from __future__ import annotations

import numpy as np

from meshup_nb.metrics import (
    chamfer_distance,
    normalize_points,
    normalize_to_unit_box,
    sample_surface,
    yaw_aligned_chamfer,
    yaw_aligned_references,
)
from meshup_nb.models.tiny.shapes import shape_mesh

SAMPLES = 4000
TURNS = 36  # every 10 degrees


def surface_points(V: np.ndarray, F: np.ndarray, seed: int = 2) -> np.ndarray:
    """(SAMPLES,3) points on the mesh (fixed seed), centred and scaled by ``normalize_points``
    (RMS radius 0.5), a normalisation that does not change when the shape turns."""

    return normalize_points(sample_surface(V, F, SAMPLES, seed=seed))


def word_references(words) -> dict[str, list[np.ndarray]]:
    """word -> its reference shape's point sets, one per turn about the vertical axis."""

    return {w: yaw_aligned_references(surface_points(*shape_mesh(w), seed=1), angles=TURNS) for w in words}


def distances(points: np.ndarray, references: dict[str, list[np.ndarray]]) -> dict[str, float]:
    """word -> Chamfer distance from ``points`` to the nearest turn of that word's reference."""

    return {w: yaw_aligned_chamfer(points, refs) for w, refs in references.items()}


def unit_box_references(words) -> dict[str, np.ndarray]:
    """word -> reference points in the unit box, axis-aligned: the metric of earlier benchmark
    runs, still reported beside the turn-aligned one for comparison."""

    out = {}
    for w in words:
        V, F = shape_mesh(w)
        out[w] = sample_surface(normalize_to_unit_box(V), F, SAMPLES, seed=1)
    return out


def unit_box_distances(V: np.ndarray, F: np.ndarray, references: dict[str, np.ndarray]) -> dict[str, float]:
    """word -> Chamfer distance from the mesh (V,F), normalised to the unit box, to each reference."""

    P = sample_surface(normalize_to_unit_box(V), F, SAMPLES, seed=2)
    return {w: chamfer_distance(P, R) for w, R in references.items()}
