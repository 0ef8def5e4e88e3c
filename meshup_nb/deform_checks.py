"""The Deformer's argument checks: what a run is given, refused with one line naming the bad value
and the fix before anything is built."""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import numpy as np

from meshup_nb.concepts import Concept, control_ids
from meshup_nb.deform_config import DeformConfig
from meshup_nb.guidance import Denoiser
from meshup_nb.mesh import Mesh

__all__ = ["as_source", "check_control", "check_iterations", "check_setup", "default_weights", "with_control"]


def as_source(source) -> Mesh:
    """A run's source as a Mesh: a Mesh, a mesh file path, or a ``trimesh.Trimesh`` (its UVs,
    texture or vertex colours kept); TypeError naming anything else."""
    if isinstance(source, Mesh):
        return source
    if isinstance(source, (str, os.PathLike)):
        return Mesh.load(source)
    import trimesh

    if isinstance(source, trimesh.Trimesh):
        return Mesh.from_trimesh(source, name="trimesh.Trimesh source")
    hint = "; merge it first (scene.to_geometry()) or pass its file" if isinstance(source, trimesh.Scene) else ""
    raise TypeError(f"source must be a Mesh, a mesh file path or a trimesh.Trimesh, got "
                    f"{'None' if source is None else type(source).__name__}{hint}")


def check_control(control, n_concepts: int, n_vertices: int) -> dict[int, np.ndarray]:
    """``control`` ({concept index: vertex ids or a boolean mask of the N vertices}, or None) as
    {index: sorted unique int64 ids}; TypeError / ValueError naming the bad key or value."""
    if control is None:
        return {}
    if not isinstance(control, dict):
        raise TypeError(f"control must be a dict {{concept index: vertex ids}}, got a {type(control).__name__}; "
                        f"e.g. control={{0: [0, 1, 2]}} localises concept 0")
    out = {}
    for index, ids in control.items():
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"control keys are concept indices (ints 0..{n_concepts - 1}), got {index!r}")
        if not 0 <= index < n_concepts:
            raise ValueError(f"control given for concept {index}, but there are {n_concepts} concepts "
                             f"(indices 0..{n_concepts - 1})")
        out[int(index)] = control_ids(ids, f"control of concept {index}", n_vertices)
    return out


def check_iterations(iterations, planned: int | None = None) -> None:
    """ValueError unless ``iterations`` (``run``'s count of further steps) is None or a whole
    number >= 0; ``planned``: config.iterations, for the message."""
    if iterations is None:
        return
    whole = isinstance(iterations, (int, np.integer)) or (
        isinstance(iterations, (float, np.floating)) and float(iterations).is_integer())
    if isinstance(iterations, bool) or not whole or iterations < 0:
        default = "config.iterations" if planned is None else f"config.iterations = {planned}"
        raise ValueError(f"run({iterations!r}): iterations is the number of further steps, a whole number >= 0 "
                         f"(or None: up to {default})")


def with_control(concepts: list[Concept], control, n_vertices: int) -> list[Concept]:
    """``concepts`` with ``control`` (see check_control) set as their control vertices, each
    concept's control checked against the N vertices."""
    concepts = list(concepts)
    for index, ids in check_control(control, len(concepts), n_vertices).items():
        concepts[index] = dataclasses.replace(concepts[index], control=ids)
    for concept in concepts:
        concept.check_control(n_vertices)
    return concepts


def check_setup(config, denoiser, checkpoint) -> None:
    """TypeError unless config is a DeformConfig or None, denoiser a Denoiser or a model name, and
    checkpoint a file path or None."""
    if config is not None and not isinstance(config, DeformConfig):
        raise TypeError(f"config must be a DeformConfig (e.g. DeformConfig(iterations=100)), got "
                        f"{type(config).__name__} {config!r}"[:200])
    if not isinstance(denoiser, (Denoiser, str, os.PathLike)):
        raise TypeError(f"denoiser must be a Denoiser or a model name such as 'tiny', got {type(denoiser).__name__}")
    if checkpoint is not None and not isinstance(checkpoint, (str, os.PathLike)):
        raise TypeError(f"checkpoint must be a file path or None, got {type(checkpoint).__name__}")


def default_weights(weights: Sequence[float] | None, n_concepts: int) -> Sequence[float]:
    """The run's weights as given, or equal shares summing to 1."""
    return [1.0 / n_concepts] * n_concepts if weights is None else weights
