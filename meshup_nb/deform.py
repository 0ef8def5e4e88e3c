"""The Deformer: one MeshUp run as a state object a notebook cell can step, inspect and resume.

Per step (paper, section 3):  J (F,3,3) --solver--> V (N,3) --renderer--> B views --BSD--> SDS
gradient, for ``grad_accum`` passes of views; loss = SDS + reg_weight * L_I (``reg_norm``: the
official mean((J - I)^2) or the paper's sum_i ||J_i - I||); one Adam step on J. Each pass reads
solve -> render -> plan -> guidance -> backward -> update: the Localizer (roi.py) plans what the
guidance call needs (``before_guidance``: the masks R'_m, the pixels to capture, and its own UNet
passes) and afterwards splats the captured self-attention rows into the 3D ROI map V_R
(``after_guidance``); with one localised target J outside the mask is reset to I and re-solved at
the end. A pass's timestep and noise are drawn once, before the plan: all its UNet passes share them.
"""
from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from meshup_nb.blendfield import check_weights
from meshup_nb.checkpoint import CheckpointError
from meshup_nb.concepts import Concept, as_concepts, prepare_concepts
from meshup_nb.deform_checks import as_source, check_control, check_iterations, check_setup, with_control
from meshup_nb.deform_config import DeformConfig, denoiser_defaults, resolve_config
from meshup_nb.deform_field import FieldMethods
from meshup_nb.deform_io import DeformerIO
from meshup_nb.deform_localize import LocalizerViews
from meshup_nb.guidance import BlendedScoreDistillation, Denoiser, GuidanceOutput
from meshup_nb.localize_passes import LocalizePasses
from meshup_nb.lora import attach_adapter
from meshup_nb.mesh import Mesh
from meshup_nb.painted import constant_columns, run_cfg, run_weights, view_weights
from meshup_nb.registry import load_denoiser, resolve_device
from meshup_nb.render import RenderCache, render, sample_cameras
from meshup_nb.rng import RunGenerators
from meshup_nb.roi import LocalizePlan, Localizer
from meshup_nb.solver import PoissonSolver
from meshup_nb.step_state import PHASES, PhaseClock, StepSnapshot, run_steps, step_record

__all__ = ["DeformConfig", "Deformer", "CheckpointError", "denoiser_defaults", "as_source", "check_control",
           "check_iterations"]


class Deformer(FieldMethods, LocalizerViews, DeformerIO):
    """Deform ``source`` towards weighted ``concepts`` (text prompts or :class:`Concept`).

    source : a Mesh, a mesh file, or a trimesh.Trimesh.
    weights : one per concept, >= 0, sum <= 1 (default: equal shares summing to 1). All 0 is the
        source corner of the blend simplex: the mesh stays the source, for any number of concepts.
    control : optional {concept index: vertex ids, or a boolean mask of the N vertices} (or set
        Concept.control) for localised control.
    weight_maps : optional painted weights, an (N, n_concepts) array (then no ``weights``) or
        {concept index: (N,) array} with ``weights`` for the others: concept j's weight at each
        vertex, in [0, 1], every vertex's total <= 1 (meshup_nb.painted). Each step rasterises
        them into its views and BSD blends pixel by pixel; maps that are one value each are that
        scalar run exactly. Localisation acts as for a number: a localised concept's cross-attention
        is masked by its R'_m, so the 3D ROI mask multiplies what its map lets through; once the
        concept has a 3D mask (past the warm-up) its map is also multiplied by it per vertex, so
        outside its ROI its weight is 0. With a blend field a map says where its concept acts and
        the step's w how much: weight w_j m_j(p) (each map in [0, 1], rows may sum above 1, a
        concept a dict leaves out has the map 1, ``weights`` stays the field's default w); maps 1
        everywhere are the plain field, other constant maps c the field at the numbers w_j c_j.
    denoiser : a :class:`Denoiser` or a name for ``load_denoiser`` ("tiny", "if-xl", ...).
    device : "cpu", "cuda", "cuda:N" or "auto" (DeviceError when this machine has no such device).
    checkpoint : path written every ``config.checkpoint_every`` steps (atomically) and on Ctrl-C.
    source_lora : optional LoRAAdapter fitted to the source (meshup_nb.lora.fit_source_lora); the
        ROI's self-attention rows are then captured from it (paper: sharper maps).

    What it optimises is ``param`` (blendfield's protocol), each step at the weights ``schedule``
    gives: a plain run is one J at ``weights`` (``J``, ConstantJacobians); with
    ``config.field.degree >= 1`` a blend field J(w) over the simplex (BernsteinField), each step at
    a w its WeightSchedule draws (on the run's "weights" stream), with BSD, the localisation masks
    and the regulariser at that w. ``weights`` is then the field's default w (``field_mesh()``, the
    result, exports), on its simplex. After or between steps: ``field_mesh(w)``, ``bake(w, k)``,
    ``blend_field()``, ``save_field(path)``.

    State to inspect between calls: ``step_count``, ``history`` (list of per-step dicts, each with
    the ``weights`` it used), ``vertices`` ((N,3) numpy, normalised space), ``roi_map(c)``.
    """

    def __init__(
        self,
        source: Mesh | str | os.PathLike,
        concepts: Sequence[str | Concept] | str | Concept,
        weights: Sequence[float] | None = None,
        *,
        control: dict[int, Sequence[int]] | None = None,
        weight_maps=None,
        denoiser: Denoiser | str = "tiny",
        config: DeformConfig | None = None,
        checkpoint: str | os.PathLike | None = None,
        device: str | torch.device = "cpu",
        source_lora=None,
    ):
        self.source = as_source(source)
        self.mesh, self.normalization = self.source.normalized()
        self.concepts = with_control(as_concepts(concepts), control, self.mesh.n_vertices)
        check_setup(config, denoiser, checkpoint)
        field = (config or DeformConfig()).field
        self.weights, self.weight_maps = run_weights(weights, weight_maps, self.mesh.n_vertices, len(self.concepts),
                                                     field=field.is_field)
        if field.is_field:  # a field's default w (field_mesh, the result, exports) lies on its simplex
            check_weights(self.weights, len(self.concepts), full=field.domain(len(self.concepts)))
        self.device = resolve_device(device)
        self.denoiser = denoiser if isinstance(denoiser, Denoiser) else load_denoiser(denoiser, device=self.device)
        self.config = c = resolve_config(config or DeformConfig(), self.denoiser)
        # learned tokens into the text encoder, mesh concepts' LoRA adapters onto the UNet (disabled)
        self.concepts = prepare_concepts(self.denoiser, self.concepts)
        source_lora = None if source_lora is None else attach_adapter(self.denoiser, source_lora)
        for concept in self.concepts:
            self.denoiser.encode([concept.prompt])  # unknown words fail here, not at step 1
        # a single target below full weight is self-blending: the modified CFG gives zero gradient
        # at weight 0 and scales with w (paper supplement). A field over several concepts leaves
        # "auto" to each step's guidance call, at its w; over one, its whole sweep w in [0, 1]
        # self-blends and keeps one CFG, as a self-blending sweep does
        cfg_at = self.weights if not c.field.is_field else [0.0] if len(self.concepts) == 1 else None
        cfg = c.guidance.cfg if cfg_at is None else run_cfg(c.guidance.cfg, cfg_at,
                                                            None if c.field.is_field else self.weight_maps)
        guidance = dataclasses.replace(c.guidance, cfg=cfg)
        self.guidance = BlendedScoreDistillation(self.denoiser, guidance)
        self.solver = PoissonSolver(self.mesh.vertices, self.mesh.faces)
        self.faces = torch.as_tensor(self.mesh.faces, dtype=torch.long, device=self.device)
        self._render_cache = RenderCache()  # what every step's render of these faces shares
        self._identity = self.solver.identity_jacobians(dtype=torch.float32, device=self.device)
        self.rngs = RunGenerators(c.seed)
        self.param, self.schedule = self._parameterisation(c.field)
        # a painted field's step at w: w_j times map j, whose mean (a constant map's value) scales
        # the numbers the localisation reads; constant maps skip the rasterising
        maps = None if self.weight_maps is None or not c.field.is_field else self.weight_maps.cpu()
        self._map_means = None if maps is None else maps.double().mean(0)
        self._constant_maps = maps is not None and constant_columns(maps.numpy()) is not None
        self.optimizer = torch.optim.Adam(self.param.parameters(), lr=c.lr)
        passes = LocalizePasses(self.guidance, [cn.prompt for cn in self.concepts], self.weights, self._adapters,
                                source_lora)
        self.localizer = Localizer(self.mesh.vertices, self.faces, [cn.control for cn in self.concepts], self.weights,
                                   c.roi, resolution=self.denoiser.model_resolution, device=self.device,
                                   iterations=c.iterations, passes=passes)
        self.step_count = 0
        self.history: list[dict] = []
        self.checkpoint_path = Path(checkpoint) if checkpoint is not None else None
        self.interrupted = False  # the last run() ended at a Ctrl-C
        self.stop_requested = False  # stop(): the running run() ends after its step
        self._vertices: np.ndarray | None = self.mesh.vertices.astype(np.float32)  # None: solve on demand

    @property
    def generator(self) -> torch.Generator:
        """The run's primary generator: each pass's cameras, then its timestep and noise."""
        return self.rngs.primary

    # ------------------------------------------------------------------------------ queries
    @property
    def vertices(self) -> np.ndarray:
        """(N,3) float32 current positions in the normalised (unit box) space."""
        if self._vertices is None:
            # solved when asked, not after every step: the next step's forward solve is the only
            # one the optimisation needs
            self._vertices = self.solve().cpu().numpy()
        return self._vertices

    def invalidate_vertices(self) -> None:
        """Forget the cached ``vertices`` after J changed outside a step (a loaded checkpoint):
        they are solved again when next asked."""
        self._vertices = None

    def roi_map(self, concept: int = 0) -> np.ndarray:
        """(N,) float in [0,1]: the normalised 3D ROI map of a localised concept (all zeros until a
        step has seen its control vertices). A concept without control vertices has no map: it acts
        everywhere, and asking for one is a ValueError, as is an index that names no concept."""
        return self.localizer.roi_map(concept, [cn.name for cn in self.concepts]).cpu().numpy()

    def solve(self, final: bool = False, w=None) -> torch.Tensor:
        """(N,3) vertices of J(w) (default w: ``weights``; a plain run: its J); with ``final`` the
        masked re-solve is applied when the run uses it (single localised target: J outside the 3D
        mask reset to I)."""
        with torch.no_grad():
            J = self.jacobians(w).detach()
            V = self.localizer.final_solve(self.solver, J) if final else None
            return self.solver.solve(J) if V is None else V

    # ---------------------------------------------------------------------------- optimise
    def step(self) -> dict:
        """One optimisation step: ``grad_accum`` passes of ``views`` renders averaged into one Adam
        step; returns its record (losses, diagnostics). Any exception inside it (Ctrl-C, out of memory,
        a model error) first puts J, Adam, the generators, V_R, the history and the step count back,
        so ``run()`` again continues exactly as an uninterrupted run."""
        snapshot, cached = StepSnapshot(self), self._vertices
        try:
            return self._step()
        except BaseException:
            snapshot.restore(self)
            self._vertices = cached
            raise

    def _step(self) -> dict:
        t0, c = time.perf_counter(), self.config
        self.optimizer.zero_grad(set_to_none=True)
        phases = dict.fromkeys(PHASES, 0.0)
        w = self.schedule.next()  # this step's weights: a plain run's own, a field's drawn over its simplex
        self.localizer.set_weights(self._effective_weights(w).tolist())
        passes = [self._accumulate_pass(c.grad_accum, phases, w) for _ in range(c.grad_accum)]
        reg = self.regularizer(w)
        (c.reg_weight * reg).backward()  # alpha L_I (reg_norm)
        self.optimizer.step()
        self.step_count += 1
        self._vertices = None
        self.history.append(step_record(self.step_count, passes, reg.item(), c.reg_weight, t0, phases, w.tolist()))
        return self.history[-1]

    def _accumulate_pass(self, n_passes: int, phases: dict[str, float], w: torch.Tensor) -> dict:
        """Render ``views`` fresh views of the mesh of J(w), back-propagate their SDS loss at w /
        n_passes into the parameters' grads, and accumulate the ROI; returns this pass's
        diagnostics and adds its seconds to ``phases``."""
        clock, step = PhaseClock(phases), self.step_count
        V = self.solver.solve(self.param.jacobians(w))  # Poisson: the vertices of the current Jacobians
        clock.lap("solve")
        cameras = self._sample_views(V)
        out = render(V, self.faces, cameras, self.config.render, cache=self._render_cache)  # resolved once, in __init__
        draw = self.guidance.draw(len(out.images), self.generator, step)  # t, noise: all UNet passes here share them
        clock.lap("render")
        weights = self._step_weights(w, V, cameras, out.fragments)  # numbers, or per-pixel maps
        pixel_weights = None if isinstance(weights[0], float) else weights
        plan = self.localizer.before_guidance(V, cameras, out.fragments, out.images, draw, step,
                                              pixel_weights=pixel_weights)  # R'_m, pixels to capture
        clock.lap("roi")
        g = self._distill(out.images, plan, draw, weights)  # BSD at w
        clock.lap("unet")
        (g.loss / n_passes).backward()
        clock.lap("backward")
        self.localizer.after_guidance(plan, g)  # V_R += P^-1(R_m)
        clock.lap("roi")
        return dict(sds=g.loss.item(), t=g.t, grad_norm=g.grad_norm, masked=plan.masks is not None)

    def _effective_weights(self, w: torch.Tensor) -> torch.Tensor:
        """(n,) the step's weights as numbers: w, or in a painted field w_j times map j's mean."""
        return w if self._map_means is None else w * self._map_means

    def _step_weights(self, w: torch.Tensor, V: torch.Tensor, cameras, fragments) -> list:
        """The guidance call's weights: the step's w, or with ``weight_maps`` (N, n) each concept's
        column in these views (painted.view_weights, from the render's fragments), a map (B,res,res),
        times its 3D ROI mask per vertex once it has one (Localizer.map_masks); a field's are
        w_j times those (constant maps: the numbers w_j c_j)."""
        if self.weight_maps is None:
            return w.tolist()
        if self._constant_maps:
            return self._effective_weights(w).tolist()
        maps = self.weight_maps
        masks = self.localizer.map_masks(self.step_count)
        if masks:
            maps = maps.clone()
            for ci, mask in masks.items():
                maps[:, ci] *= mask.to(maps)
        views = view_weights(maps, V, self.faces, cameras, self.denoiser.model_resolution, fragments)
        return [wj * m for wj, m in zip(w.tolist(), views)] if self.is_field else views

    def _distill(self, images: torch.Tensor, plan: LocalizePlan, draw, weights: list) -> GuidanceOutput:
        """The step's guidance call at its (t, noise) ``draw`` and ``weights`` (numbers or per-pixel
        maps, _step_weights), with the localisation plan's masks and capture pixels."""
        adapters = self._adapters
        if len(self.concepts) == 1 and isinstance(weights[0], float) and weights[0] == 1.0 and plan.capture is None:
            # w = 1: the blending branch equals the target branch, so plain SDS gives the same
            # gradient with one UNet branch fewer
            return self.guidance.sds(images, self.concepts[0].prompt, adapter=adapters[0], draw=draw)
        return self.guidance(images, [cn.prompt for cn in self.concepts], weights, masks=plan.masks,
                             capture_pixels=plan.capture_pixels, adapters=adapters, binary_masks=plan.binary_masks,
                             draw=draw)

    def regularizer(self, w=None) -> torch.Tensor:
        """L_I / alpha of J(w) (``jacobians``; default w: ``weights``): mean_i ||J_i - I||_F^2
        ("squared_mean", official code) or sum_i ||J_i - I||_F ("face_l2", paper); differentiable
        in the parameters."""
        diff = self.jacobians(w) - self._identity
        if self.config.reg_norm == "squared_mean":
            return (diff**2).mean()
        return torch.linalg.matrix_norm(diff).sum()  # Frobenius per face; its gradient at J_i = I is 0

    def _sample_views(self, V: torch.Tensor):
        """This step's random cameras: ``late_camera`` from ``late_camera_from`` x iterations on."""
        c = self.config
        late = self.step_count >= int(c.late_camera_from * c.iterations)
        return sample_cameras(c.views, V.detach(), c.late_camera if late else c.camera,
                              generator=self.generator).to(self.device)

    @property
    def _adapters(self) -> list[str | None]:
        """Per concept the name of its LoRA adapter (a mesh concept), or None."""
        return [cn.extras["lora"].name if "lora" in cn.extras else None for cn in self.concepts]

    def stop(self) -> None:
        """Ask a running ``run`` to stop after the current step (widgets' Stop button)."""
        self.stop_requested = True

    def run(
        self,
        iterations: int | None = None,
        *,
        callbacks: Sequence[Callable[[Deformer, dict], object]] = (),
        progress: bool = True,
    ) -> Deformer:
        """Run up to ``iterations`` more steps (default: until config.iterations).

        iterations : a whole number >= 0 of further steps.
        callbacks : callables (or one) getting (deformer, record) after every step; returning False
            stops the run.
        Ctrl-C / a kernel interrupt (SIGINT) lets the current step finish, then saves a checkpoint
        (when a path is set) and returns, so ``run()`` again or ``Deformer.resume(path)`` continues
        exactly as an uninterrupted run would. A second Ctrl-C, or any exception inside a step,
        stops at once: the step is undone (see ``step``), so the same holds.
        """
        check_iterations(iterations, self.config.iterations)
        target = self.config.iterations if iterations is None else self.step_count + int(iterations)
        if target is None:
            raise ValueError("config.iterations is None: resolve the config (Deformer does) or pass iterations")
        run_steps(self, target, [callbacks] if callable(callbacks) else list(callbacks), progress)
        return self

    def __repr__(self) -> str:
        names = ", ".join(f"{c.name}:{w:.2f}" for c, w in zip(self.concepts, self.weights))
        kind = f"; blend field of degree {self.param.degree}" if self.is_field else ""
        return f"Deformer({names}{kind}; step {self.step_count}/{self.config.iterations}; {self.mesh.n_faces} faces)"
