"""Checkpoints of a Deformer: what a resume needs, written atomically, read back with checks.

A checkpoint is one ``torch.save`` dict: J, the Adam state, V_R (the Localizer's accumulator), the
RNG, the step and history, the config tree (``DeformConfig.to_dict``; the flat dicts written before
the config had sections are read too), the concepts, the weights, the denoiser's name and the source
mesh. Learned concepts' tokens and adapters are not stored: a resume gets them as Concept objects.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from meshup_nb.concepts import Concept
from meshup_nb.config import ConfigError
from meshup_nb.deform_config import DeformConfig
from meshup_nb.fileio import atomic_path
from meshup_nb.mesh import Mesh

__all__ = ["CHECKPOINT_VERSION", "CheckpointError", "state_dict", "save", "load_state", "read", "resume"]

CHECKPOINT_VERSION = 2  # 2: the config is the nested tree; 1: the flat config (still read)
READABLE_VERSIONS = (1, 2)
REQUIRED_KEYS = ("version", "J", "optimizer", "roi", "generator", "step", "config", "concepts", "weights", "mesh")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not belong to this run."""


def state_dict(deformer) -> dict:
    """Everything ``resume`` needs to continue ``deformer`` bit for bit."""
    return dict(
        version=CHECKPOINT_VERSION,
        J=deformer.J.detach().cpu().clone(),
        optimizer=deformer.optimizer.state_dict(),
        roi=deformer.localizer.state_dict(),
        generator=deformer.generator.get_state(),
        step=deformer.step_count,
        history=list(deformer.history),
        config=deformer.config.to_dict(),
        concepts=[dict(prompt=c.prompt, control=None if c.control is None else c.control.tolist(),
                       kind=c.kind, name=c.name) for c in deformer.concepts],
        weights=list(deformer.weights),
        denoiser=deformer.denoiser.name,
        mesh=dict(vertices=deformer.source.vertices, faces=deformer.source.faces, path=deformer.source.source),
    )


def save(deformer, path: str | os.PathLike) -> Path:
    """Write ``state_dict(deformer)`` to ``path`` atomically (write beside it, then rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(state_dict(deformer), tmp)
    return path


def load_state(deformer, state: dict) -> None:
    """Put a checkpoint's optimisation state into a Deformer built for the same mesh and concepts."""
    if state["J"].shape != deformer.J.shape:
        raise CheckpointError(f"checkpoint Jacobians have shape {tuple(state['J'].shape)}, this mesh needs "
                              f"{tuple(deformer.J.shape)}: the checkpoint belongs to another mesh")
    with torch.no_grad():
        deformer.J.copy_(state["J"].to(deformer.J))
    deformer.optimizer.load_state_dict(state["optimizer"])
    deformer.localizer.load_state_dict(state["roi"])
    deformer.generator.set_state(state["generator"])
    deformer.step_count = int(state["step"])
    deformer.history = list(state["history"])
    with torch.no_grad():
        deformer._vertices = deformer.solver.solve(deformer.J.detach()).cpu().numpy()


def read(path: str | os.PathLike) -> dict:
    """The contents of a checkpoint file, checked: CheckpointError names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for a damaged zip/pickle
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({type(exc).__name__}: {exc}); delete it to "
            f"start over, or resume from an earlier copy"
        ) from exc
    missing = set(REQUIRED_KEYS) - set(state) if isinstance(state, dict) else set(REQUIRED_KEYS)
    if missing:
        raise CheckpointError(f"{path} is not a meshup_nb checkpoint (missing {sorted(missing)})")
    if state["version"] not in READABLE_VERSIONS:
        raise CheckpointError(f"{path} has checkpoint version {state['version']}, this meshup_nb reads versions "
                              f"{', '.join(map(str, READABLE_VERSIONS))}")
    return state


def resume(
    deformer_cls,
    path: str | os.PathLike,
    *,
    source: Mesh | str | os.PathLike | None = None,
    denoiser=None,
    device: str | torch.device = "cpu",
    source_lora=None,
    concepts: Sequence[Concept] | None = None,
):
    """Rebuild a ``deformer_cls`` (Deformer) from a checkpoint; see ``Deformer.resume``."""
    state = read(path)
    m = state["mesh"]
    if source is None:
        if m["path"] and Path(m["path"]).is_file():
            source = Mesh.load(m["path"])
        else:
            source = Mesh.from_arrays(m["vertices"], m["faces"], repair=False)
    mesh = source if isinstance(source, Mesh) else Mesh.load(source)
    if mesh.vertices.shape != m["vertices"].shape or not np.array_equal(mesh.faces, m["faces"]):
        raise CheckpointError(
            f"checkpoint {path} was written for a mesh with {len(m['vertices'])} vertices / {len(m['faces'])} "
            f"faces, not this one ({mesh.n_vertices} / {mesh.n_faces})"
        )
    if concepts is None:
        learned = [c["name"] for c in state["concepts"] if c["kind"] != "text"]
        if learned:
            raise CheckpointError(
                f"checkpoint {path} uses learned concepts {learned}, whose tokens and adapters are not "
                f"stored in it; pass concepts=[...] (the Concept objects from image_concept / mesh_concept "
                f"/ load_concept) to resume"
            )
        concepts = [Concept(prompt=c["prompt"], control=None if c["control"] is None else np.asarray(c["control"]),
                            kind=c["kind"], name=c["name"]) for c in state["concepts"]]
    elif [c.prompt for c in concepts] != [c["prompt"] for c in state["concepts"]]:
        raise CheckpointError(
            f"concepts {[c.prompt for c in concepts]} differ from the checkpoint's "
            f"{[c['prompt'] for c in state['concepts']]}"
        )
    try:
        config = DeformConfig.from_dict(state["config"])
    except ConfigError as exc:
        raise CheckpointError(f"checkpoint {path} holds a config this meshup_nb cannot read: {exc}") from exc
    deformer = deformer_cls(mesh, concepts, state["weights"], denoiser=denoiser or state["denoiser"], config=config,
                            checkpoint=path, device=device, source_lora=source_lora)
    load_state(deformer, state)
    return deformer
