"""The blend-field side of a Deformer: what it optimises (one J, or a field J(w) over the blend
simplex), the weights it may be asked about, and a field's meshes and baked keyframes; methods the
Deformer inherits, so the Deformer class itself holds the optimisation."""
from __future__ import annotations

import dataclasses
from typing import Self

import numpy as np
import torch

from meshup_nb.blendfield import (
    SIMPLEX_TOLERANCE,
    BernsteinField,
    BlendFieldError,
    ConstantJacobians,
    FieldConfig,
    WeightSchedule,
    check_weights,
)
from meshup_nb.config import replace_path
from meshup_nb.deform_checks import check_iterations

__all__ = ["FieldMethods"]


class FieldMethods:
    """Blend-field methods of :class:`meshup_nb.deform.Deformer`."""

    def _parameterisation(self, field: FieldConfig):
        """(param, schedule): one J at the run's weights, drawn at every step, or a Bernstein field
        from the identity with its schedule, on a stream of its own (the primary's draws, cameras,
        timesteps and noise, stay those of a plain run)."""
        if not field.is_field:
            J = torch.nn.Parameter(self.solver.identity_jacobians(dtype=torch.float32, device=self.device))
            return ConstantJacobians(J), WeightSchedule.fixed(self.weights)
        n, full = len(self.concepts), field.domain(len(self.concepts))
        param = BernsteinField(n, field.degree, self.mesh.n_faces, full=full, device=self.device)
        schedule = WeightSchedule(n, corner_share=field.corner_share, strata=field.strata, full=full,
                                  generator=self.rngs["weights"])
        return param, schedule

    @property
    def is_field(self) -> bool:
        """Whether this run trains a blend field J(w) (config.field.degree >= 1)."""
        return isinstance(self.param, BernsteinField)

    @property
    def J(self) -> torch.nn.Parameter:
        """J (F,3,3): the Jacobians a plain run optimises (``param.J``, the same tensor)."""
        if self.is_field:
            raise AttributeError("a blend field run has no single J: J(w) is jacobians(w), its parameters are "
                                 "param.control")
        return self.param.J

    def jacobians(self, w=None) -> torch.Tensor:
        """J(w) (F,3,3), differentiable in ``param``'s parameters. w : (n,) weights on the run's
        simplex (default: ``weights``); a plain run has one J, at its own weights, and refuses others
        (BlendFieldError, as for weights off the simplex)."""
        return self.param.jacobians(self._checked_weights(w))

    def _checked_weights(self, w) -> torch.Tensor:
        """w (n,) as checked float64 weights of this run (None: ``weights``)."""
        n, mine = len(self.concepts), torch.tensor(self.weights, dtype=torch.float64)
        if w is None:
            return mine
        rows = check_weights(w, n, full=self.param.full if self.is_field else False)
        if rows.ndim != 1:
            raise BlendFieldError(f"give one weight vector of {n} weights, got shape {tuple(rows.shape)}; for a "
                                  f"batch use blend_field().vertices(W)")
        if not self.is_field and (rows - mine).abs().max() > SIMPLEX_TOLERANCE:
            raise BlendFieldError(f"this is a plain run at weights {self.weights}: its mesh at {rows.tolist()} needs a "
                                  f"blend field run (config field.degree >= 1, e.g. --set field.degree=3), or bake a "
                                  f"run at those weights")
        return rows

    def field_mesh(self, w=None, *, source_units: bool = True) -> np.ndarray:
        """(N,3) float64 mesh at weights w (n,) (default ``weights``): J(w), one Poisson solve, with
        the final masked solve where localisation uses it. BlendFieldError for w off the field's
        simplex (sum 1 for several concepts, <= 1 for one; see config.field.full)."""
        V = self.solve(final=True, w=w).cpu().double().numpy()
        return self.normalization.undo(V) if source_units else V

    def result_vertices(self, source_units: bool = True) -> np.ndarray:
        """(N,3) final positions (with the masked re-solve where it applies; a field: at ``weights``)."""
        return self.field_mesh(source_units=source_units)

    def bake(self, w=None, steps: int = 0, *, progress: bool = False) -> Self:
        """A plain run at weights w (default ``weights``) that starts from J(w): a gallery keyframe
        of a field, refined by ``steps`` more BSD steps at w (0: its mesh is ``field_mesh(w)``).

        It shares this run's denoiser, concepts, control vertices and config (``field`` a plain
        run's) and starts from this run's ROI map V_R, with the masks' warm-up over if it is over
        here; Adam starts afresh. A painted run's keyframe keeps its maps, a painted field's is
        painted with w_j m_j, the weights the field's steps at w blend with (meshup_nb.painted; its
        ``weights`` are then their means, as a painted run's)."""
        rows = self._checked_weights(w)
        check_iterations(steps)
        config = dataclasses.replace(self.config, field=FieldConfig())
        if self.localizer.masks_active(self.step_count, self.config.iterations):
            config = replace_path(config, "roi.warmup", 0.0)  # V_R is as warm as here: mask from the first step
        maps = None if self.weight_maps is None else self.weight_maps.cpu().double()
        if maps is not None:
            maps = (maps * rows if self.is_field else maps).numpy()  # a plain painted run's own maps
        baked = type(self)(self.source, self.concepts, rows.tolist() if maps is None else None, weight_maps=maps,
                           denoiser=self.denoiser, config=config, device=self.device, source_lora=self.source_lora)
        with torch.no_grad():
            baked.J.copy_(self.jacobians(rows))
        baked.localizer.load_state_dict(self.localizer.state_dict())
        baked.invalidate_vertices()
        if steps:
            baked.run(int(steps), progress=progress)
        return baked
