"""Persistence and output of a Deformer: the checkpoint (checkpoint.py) and export (export.py)
methods it inherits, so the Deformer class itself holds the optimisation."""
from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Self

import numpy as np
import torch

from meshup_nb import checkpoint as checkpoint_io
from meshup_nb import export as export_io
from meshup_nb.blendfield import BlendField, BlendFieldError, geometry_hash
from meshup_nb.concepts import Concept, as_concepts
from meshup_nb.deform_checks import as_source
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
        weight_maps=None,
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
        weight_maps : the run's painted maps, to check (default: the checkpoint's): other maps, or
            maps where the run had none, are refused with a CheckpointError.
        """
        return checkpoint_io.resume(cls, path, source=source, denoiser=denoiser, device=device,
                                 source_lora=source_lora, concepts=concepts, weight_maps=weight_maps)

    # ------------------------------------------------------------------------- blend field (meshup_nb.blendfield)
    def blend_field(self) -> BlendField:
        """The trained field and what evaluating it needs, without the model (the notebook's
        sliders): a copy of its control sets, the source, the solver, the default weights and the
        final masked solve's faces. BlendFieldError for a plain run, which has one mesh."""
        if not self.is_field:
            raise BlendFieldError(f"this is a plain run at weights {self.weights}: it has one mesh, not a field; "
                                  f"train one with config field.degree >= 1 (e.g. --set field.degree=3)")
        setup = checkpoint_io.setup_record(self.denoiser, self.source_lora)
        meta = dict(concepts=[c.prompt for c in self.concepts], model=setup["denoiser"],
                    model_fingerprint=setup["model_fingerprint"], dtype=setup["dtype"], step=self.step_count,
                    geometry_hash=geometry_hash(self.source.vertices, self.source.faces))
        return BlendField(copy.deepcopy(self.param).requires_grad_(False), self.source,
                          names=[c.name for c in self.concepts], weights=self.weights,
                          keep=self.localizer.final_face_mask(), outside=self.config.roi.masked_solve_outside,
                          meta=meta, solver=self.solver)

    def save_field(self, path: str | os.PathLike) -> Path:
        """Write the field (blendfield.save_field: safetensors with its control sets, the concepts,
        the source's geometry hash, the model and its fingerprint, the final solve's faces);
        ``Deformer.load_field`` reads it back."""
        return self.blend_field().save(path)

    @staticmethod
    def load_field(path: str | os.PathLike, source: Mesh | str | os.PathLike, *, denoiser: Denoiser | None = None,
                   concepts: Sequence[str | Concept] | None = None) -> BlendField:
        """``save_field``'s file as a BlendField for ``source`` (a Mesh or mesh file), which
        evaluates without a model. BlendFieldError when it was trained on another mesh, with
        another model than ``denoiser`` (checked when given), or for another number of
        ``concepts`` (checked when given)."""
        mesh = as_source(source)
        model = fingerprint = None
        if denoiser is not None:
            if not isinstance(denoiser, Denoiser):
                raise TypeError(f"load_field: denoiser must be a Denoiser (to check the field's model), got "
                                f"{type(denoiser).__name__}")
            setup = checkpoint_io.setup_record(denoiser, None)
            model, fingerprint = setup["denoiser"], setup["model_fingerprint"]
        n = None if concepts is None else len(as_concepts(concepts))
        return BlendField.load(path, mesh, n_concepts=n, model=model, model_fingerprint=fingerprint)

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
