"""Persistence and output of a Deformer: the checkpoint (checkpoint.py) and export (export.py)
methods it inherits, so the Deformer class itself holds the optimisation."""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Self

import numpy as np
import torch

from meshup_nb import checkpoint as checkpoint_io
from meshup_nb import export as export_io
from meshup_nb.concepts import Concept
from meshup_nb.guidance import Denoiser
from meshup_nb.mesh import Mesh

__all__ = ["DeformerIO"]


class DeformerIO:
    """Checkpoint and output methods of :class:`meshup_nb.deform.Deformer`."""

    # ------------------------------------------------------------------- checkpoints (checkpoint.py)
    def state_dict(self) -> dict:
        """Everything a resume needs (J, Adam, V_R, RNG, step, history, config, concepts, mesh)."""
        return checkpoint_io.state_dict(self)

    def save_checkpoint(self, path: str | os.PathLike) -> Path:
        """Write the full state (J, Adam, ROI, RNG, step, config) atomically: write, then rename.
        Learned concepts' artifacts without a file are saved beside it first, and the run records
        those files from then on (later checkpoints and exports name them)."""
        self.concepts = [c.save_artifact(Path(path).parent) for c in self.concepts]
        return checkpoint_io.save(self, path)

    def load_state_dict(self, state: dict) -> None:
        checkpoint_io.load_state(self, state)

    @staticmethod
    def read_checkpoint(path: str | os.PathLike) -> dict:
        """The checked contents of a checkpoint file (CheckpointError when it is not one)."""
        return checkpoint_io.read(path)

    @classmethod
    def resume(
        cls,
        path: str | os.PathLike,
        *,
        source: Mesh | str | os.PathLike | None = None,
        denoiser: Denoiser | str | None = None,
        device: str | torch.device = "cpu",
        source_lora=None,
        concepts: Sequence[Concept] | None = None,
    ) -> Self:
        """Rebuild a Deformer from a checkpoint and continue where it stopped.

        source : the source mesh (default: the file it was loaded from, else the stored geometry).
        denoiser : a Denoiser, or a model name loaded in the run's dtype (default: the run's model).
        source_lora : the source LoRA the run used, if any (adapters are not stored in checkpoints).
        A model (told apart by its weights' fingerprint, not its name), dtype or source LoRA other
        than the run's is refused with a CheckpointError naming each; checkpoints written before
        these were recorded resume without the check.
        concepts : Concept objects to use instead of the checkpoint's records (default: rebuilt from
            them; learned concepts' artifacts are read from the files the records name, checked by
            sha256 and base model).
        """
        return checkpoint_io.resume(cls, path, source=source, denoiser=denoiser, device=device,
                                 source_lora=source_lora, concepts=concepts)

    # ----------------------------------------------------------------------------- output (export.py)
    def preview(self, n_views: int = 8, resolution: int = 128, vertices: np.ndarray | None = None) -> np.ndarray:
        """(res, n_views*res, 3) uint8: a horizontal strip of ring renders of the current (or given) vertices."""
        return export_io.preview_strip(self.vertices if vertices is None else vertices, self.mesh.faces,
                                    n_views=n_views, resolution=resolution)

    def export(self, out_dir: str | os.PathLike, *, name: str = "deformed", overwrite: bool = False) -> dict:
        """Write the result: mesh in the source's units with its UVs/texture, a correspondence-coloured
        PLY, preview renders, metrics.json and config.json. Returns {what: path}.

        name : the mesh files' stem, a plain name (letters, digits, - and _; the format follows the
        source). A folder holding files meshup_nb did not write is refused unless ``overwrite``;
        one it wrote (an earlier export, a meshup-nb command, this run's checkpoint) is replaced."""
        return export_io.export(self, out_dir, name=name, overwrite=overwrite)

    def metrics(self) -> dict:
        """Steps, timings, final loss, displacements and ROI sizes of the run so far."""
        return export_io.metrics(self)

    def describe(self, folder: str | os.PathLike | None = None) -> dict:
        """What config.json records: source, sizes, concepts (learned ones by file and fingerprint,
        saved into ``folder`` when they have no file yet), weights, denoiser, CFG and config."""
        return export_io.describe(self, folder)
