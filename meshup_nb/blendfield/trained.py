"""A trained field and its source mesh, evaluated without a model: J(w), then one Poisson solve."""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from meshup_nb.mesh import Mesh
from meshup_nb.solver import PoissonSolver

from .field import BernsteinField, BlendFieldError, check_weights
from .files import geometry_hash, load_field, save_field


# ------------------------------------------------------------------ a field without its model
class BlendField:
    """A trained field and what evaluating it needs, without a model: J(w), then one Poisson solve
    (the notebook's sliders, exports). ``Deformer.blend_field()`` builds one from a run,
    :meth:`load` from :meth:`save`'s file and the source mesh.

    field : the BernsteinField;  source : the source Mesh (the field is over its unit-box copy);
    names : one name per concept;  weights : the default w (n,) of :meth:`vertices`;
    keep : (F,) bool faces the final masked solve keeps (single-target localisation), or None;
    outside : how it treats the others (``roi.masked_solve_outside``: "identity" resets J to I
    there, "fixed" holds their vertices at the source);  meta : :func:`save_field`'s metadata
    (geometry hash, model, fingerprint, ...);  solver : the source's PoissonSolver, if built already.
    """

    def __init__(self, field: BernsteinField, source: Mesh, *, names, weights=None, keep=None,
                 outside: str = "identity", meta: Mapping[str, Any] | None = None, solver: PoissonSolver | None = None):
        self.field, self.source, self.names = field, source, [str(n) for n in names]
        if len(self.names) != field.n_concepts:
            raise BlendFieldError(f"BlendField: {len(self.names)} names {self.names} for a field over "
                                  f"{field.n_concepts} concepts; give one per concept")
        self.mesh, self.normalization = source.normalized()
        self.solver = solver if solver is not None else PoissonSolver(self.mesh.vertices, self.mesh.faces)
        if weights is None:
            weights = [1.0 / field.n_concepts] * field.n_concepts
        self.weights = check_weights(weights, field.n_concepts, full=field.full)
        self.keep = None if keep is None else torch.as_tensor(keep, dtype=torch.bool, device=field.control.device)
        if self.keep is not None and self.keep.shape != (field.n_faces,):
            raise BlendFieldError(f"BlendField: keep must be ({field.n_faces},) bool, got {tuple(self.keep.shape)}")
        self.outside, self.meta = outside, dict(meta or {})
        self._control_meshes: np.ndarray | None = None
        self._control_version = -1

    @property
    def n_concepts(self) -> int:
        return self.field.n_concepts

    def jacobians(self, w=None) -> torch.Tensor:
        """J(w) (F,3,3) (default w: ``weights``), checked to lie on the field's simplex."""
        with torch.no_grad():
            return self.field.jacobians(self.weights if w is None else w)

    def vertices(self, w=None, *, source_units: bool = True) -> np.ndarray:
        """(N,3) float64 mesh at w (n,) (default ``weights``), or (B,N,3) for a batch (B,n): the
        solve of J(w), with the final masked solve where the run used it.

        Evaluated as sum_alpha B_alpha(w) V_alpha over ``control_meshes`` (V_alpha the solve of
        control set alpha): every solve here is affine in J (the masked ones too) and the Bernstein
        basis sums to 1, so that is the solve of J(w) itself, to float rounding, at the cost of K
        multiply-adds per vertex instead of a solve."""
        rows = check_weights(self.weights if w is None else w, self.n_concepts, full=self.field.full)
        batched = rows.ndim == 2
        basis = self.field.basis(rows if batched else rows[None]).double().cpu().numpy()  # (B,K)
        out = np.einsum("bk,knd->bnd", basis, self.control_meshes())
        V = np.stack([self.normalization.undo(v) if source_units else v for v in out])
        return V if batched else V[0]

    def control_meshes(self) -> np.ndarray:
        """(K,N,3) float64 the solve of each control set (unit-box units), computed on first use
        (K solves) and kept until the control sets change in place (their tensor version)."""
        version = self.field.control._version
        if self._control_meshes is None or self._control_version != version:
            with torch.no_grad():
                self._control_meshes = np.stack([self._solve(C) for C in self.field.control])
            self._control_version = version
        return self._control_meshes

    def solved_vertices(self, w=None) -> np.ndarray:
        """(N,3) the direct solve of J(w) in unit-box units (what ``vertices`` equals to rounding)."""
        return self._solve(self.jacobians(w))

    def _solve(self, J: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            if self.keep is None:
                V = self.solver.solve(J)
            elif self.outside == "fixed":
                V = self.solver.solve_fixed_outside(J, self.keep)
            else:
                V = self.solver.solve(J, keep=self.keep)
        return V.cpu().double().numpy()

    def save(self, path: str | os.PathLike) -> Path:
        """:func:`save_field` with this field's names, default weights and final-solve mask."""
        meta = dict(self.meta, names=self.names, weights=self.weights.tolist(), masked_solve_outside=self.outside,
                    final_faces=None if self.keep is None else self.keep.nonzero()[:, 0].tolist())
        meta.setdefault("concepts", self.names)
        return save_field(path, self.field, meta)

    @classmethod
    def load(cls, path: str | os.PathLike, source: Mesh, *, n_concepts: int | None = None,
             model: str | None = None, model_fingerprint: str | None = None, device=None) -> BlendField:
        """:meth:`save`'s file for ``source`` (the mesh it was trained on: refused otherwise, as is
        another concept count or, given ``model_fingerprint``, another model)."""
        if not isinstance(source, Mesh):
            raise TypeError(f"BlendField.load: source must be a Mesh, got {type(source).__name__}")
        field, meta = load_field(path, n_concepts=n_concepts, n_faces=source.n_faces,
                                 geometry_hash=geometry_hash(source.vertices, source.faces), model=model,
                                 model_fingerprint=model_fingerprint, device=device)
        keep = meta.get("final_faces")
        if keep is not None:
            keep = torch.zeros(field.n_faces, dtype=torch.bool).index_fill_(0, torch.as_tensor(keep, dtype=torch.long),
                                                                           True)
        names = meta.get("names") or [str(c) for c in meta["concepts"]]
        return cls(field, source, names=names, weights=meta.get("weights"), keep=keep,
                   outside=meta.get("masked_solve_outside", "identity"), meta=meta)
