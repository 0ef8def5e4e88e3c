"""A blend field's samples out of the notebook: the GLB with morph targets and the GIF or MP4 along a
path in the simplex that keyframes export (keyframes.morph), sampled from the field instead of
interpolated between keyframes. It sits beside keyframes because it reuses their writers; the field
file itself is ``BlendField.save`` / ``Deformer.save_field``, a layer below."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from meshup_nb.blendfield import BlendField, check_weights
from meshup_nb.keyframes import closed_path, export_glb_morph, render_morph_animation, simplex_grid
from meshup_nb.names import check_name, inside

__all__ = ["export_field_samples", "FieldSpace"]


class FieldSpace:
    """What ``render_morph_animation`` asks of a blend space, answered by a field: ``vertices``
    (K,N,3) its samples (the frames' common box), ``interpolate(w)`` the field's mesh at w."""

    def __init__(self, field: BlendField, samples: np.ndarray):
        self.field, self.vertices = field, samples

    @property
    def n_concepts(self) -> int:
        return self.field.n_concepts

    def interpolate(self, w, clamp: bool = False) -> np.ndarray:
        """(N,3) the field's mesh at w in the source's units (w is checked: there is nothing to clamp to)."""
        return self.field.vertices(w)


def export_field_samples(field: BlendField, out_dir: str | os.PathLike, *, density: int = 4, name: str = "blend_field",
                         path: np.ndarray | None = None, gif: bool = True, mp4: bool = False,
                         frames_per_leg: int = 8) -> dict[str, Path]:
    """Write ``field`` (a BlendField: ``Deformer.blend_field()`` or ``Deformer.load_field``) into
    ``out_dir``: the field file, a GLB whose morph targets are its meshes at ``simplex_grid(n,
    density)`` (named by their weights), and a GIF (and/or MP4) along ``path`` (P,n) weight vectors
    (default: a closed path through the simplex's corners, ``frames_per_leg`` frames each leg).
    Returns {what: path}; a path off the field's simplex is a BlendFieldError before anything is written."""
    check_name(name, "export name")
    out = Path(out_dir)
    weights = simplex_grid(field.n_concepts, density, full=field.field.full)
    if path is None:
        path = closed_path(simplex_grid(field.n_concepts, 1, full=field.field.full), frames_per_leg)
    path = np.atleast_2d(check_weights(path, field.n_concepts, full=field.field.full).numpy())
    samples = field.vertices(weights)
    targets = [" + ".join(f"{n} {x:.2f}" for n, x in zip(field.names, w) if x > 0) or "source" for w in weights]
    out.mkdir(parents=True, exist_ok=True)
    paths = {"field": field.save(inside(out, f"{name}.safetensors")),
             "glb": export_glb_morph(field.source, samples, inside(out, f"{name}.glb"), target_names=targets)}
    space = FieldSpace(field, samples)
    for kind, enabled in (("gif", gif), ("mp4", mp4)):
        if enabled:
            paths[kind] = render_morph_animation(field.source, space, path, inside(out, f"{name}_path.{kind}"),
                                                 labels=field.names)
    return paths
