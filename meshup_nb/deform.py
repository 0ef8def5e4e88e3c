"""The Deformer: one MeshUp run as a state object a notebook cell can step, inspect and resume.

Per step (paper, section 3):  J (F,3,3) --solver--> V (N,3) --renderer--> B views --BSD--> SDS
gradient, for ``grad_accum`` passes of views; loss = SDS + reg_weight * L_I (``reg_norm``: the
official mean((J - I)^2) or the paper's sum_i ||J_i - I||); one Adam step on J. Localised concepts additionally
capture the self-attention rows of their control vertices' pixels, splat them into the 3D ROI map
V_R, and (several targets) mask their cross-attention by the rasterised 3D mask, or (one target)
reset J outside the mask to I and re-solve at the end.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from meshup_nb import checkpoint as checkpoint_io
from meshup_nb import export as export_io
from meshup_nb.checkpoint import CheckpointError
from meshup_nb.concepts import Concept, as_concepts, control_ids, prepare_concepts
from meshup_nb.deform_config import DeformConfig, denoiser_defaults, resolve_config
from meshup_nb.guidance import (
    BlendedScoreDistillation,
    Denoiser,
    GuidanceConfig,
    GuidanceOutput,
)
from meshup_nb.guidance.bsd import resolve_cfg, validate_weights
from meshup_nb.lora import attach_adapter, source_attention_rows, source_cross_attention
from meshup_nb.mesh import Mesh
from meshup_nb.registry import load_denoiser, resolve_device
from meshup_nb.render import RenderConfig, render, sample_cameras
from meshup_nb.roi import CaptureTargets, Localizer, ROIAccumulator
from meshup_nb.solver import PoissonSolver

__all__ = ["DeformConfig", "Deformer", "CheckpointError", "denoiser_defaults", "as_source", "check_control",
           "check_iterations"]


# Where a step's seconds go (``history[i]["phases"]``): the forward solve, rendering, the ROI's
# capture targets, masks and accumulation, the guidance call (model input preparation and the UNet
# branches), the backward pass (through the renderer and the solve into J), and the rest (Adam,
# the regulariser).
PHASES = ("solve", "render", "roi", "unet", "backward", "other")


class _PhaseClock:
    """Adds the seconds since the last lap to ``phases[name]``."""

    def __init__(self, phases: dict[str, float]):
        self.phases, self.last = phases, time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.phases[name] += now - self.last
        self.last = now


@contextlib.contextmanager
def _deferred_sigint():
    """While active (main thread only), the first SIGINT only sets a flag the run loop checks at the
    next step boundary; a second one raises KeyboardInterrupt at once. Yields ``pending()``."""
    hits = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return

    def handler(signum, frame):
        hits.append(signum)
        if len(hits) > 1:
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: bool(hits)
    finally:
        signal.signal(signal.SIGINT, previous)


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


class Deformer:
    """Deform ``source`` towards weighted ``concepts`` (text prompts or :class:`Concept`).

    source : a Mesh, a mesh file, or a trimesh.Trimesh.
    weights : one per concept, >= 0, sum <= 1 (default: equal shares summing to 1). All 0 is the
        source corner of the blend simplex: the mesh stays the source, for any number of concepts.
    control : optional {concept index: vertex ids, or a boolean mask of the N vertices} (or set
        Concept.control) for localised control.
    denoiser : a :class:`Denoiser` or a name for ``load_denoiser`` ("tiny", "if-xl", ...).
    device : "cpu", "cuda", "cuda:N" or "auto" (DeviceError when this machine has no such device).
    checkpoint : path written every ``config.checkpoint_every`` steps (atomically) and on Ctrl-C.
    source_lora : optional LoRAAdapter fitted to the source (meshup_nb.lora.fit_source_lora); the
        ROI's self-attention rows are then captured from it (paper: sharper maps).

    State to inspect between calls: ``step_count``, ``history`` (list of per-step dicts),
    ``vertices`` ((N,3) numpy, normalised space), ``roi_map(c)``.
    """

    def __init__(
        self,
        source: Mesh | str | os.PathLike,
        concepts: Sequence[str | Concept] | str | Concept,
        weights: Sequence[float] | None = None,
        *,
        control: dict[int, Sequence[int]] | None = None,
        denoiser: Denoiser | str = "tiny",
        config: DeformConfig | None = None,
        checkpoint: str | os.PathLike | None = None,
        device: str | torch.device = "cpu",
        source_lora=None,
    ):
        self.source = as_source(source)
        self.mesh, self.normalization = self.source.normalized()
        self.concepts = as_concepts(concepts)
        for index, ids in check_control(control, len(self.concepts), self.mesh.n_vertices).items():
            self.concepts[index] = dataclasses.replace(self.concepts[index], control=ids)
        for concept in self.concepts:
            concept.check_control(self.mesh.n_vertices)
        if weights is None:
            weights = [1.0 / len(self.concepts)] * len(self.concepts)
        self.weights = validate_weights(weights, len(self.concepts))
        if config is not None and not isinstance(config, DeformConfig):
            raise TypeError(f"config must be a DeformConfig (e.g. DeformConfig(iterations=100)), got "
                            f"{type(config).__name__} {config!r}"[:200])
        if not isinstance(denoiser, (Denoiser, str, os.PathLike)):
            raise TypeError(f"denoiser must be a Denoiser or a model name such as 'tiny', got {type(denoiser).__name__}")
        if checkpoint is not None and not isinstance(checkpoint, (str, os.PathLike)):
            raise TypeError(f"checkpoint must be a file path or None, got {type(checkpoint).__name__}")
        self.device = resolve_device(device)
        self.denoiser = denoiser if isinstance(denoiser, Denoiser) else load_denoiser(denoiser, device=self.device)
        self.config = resolve_config(config or DeformConfig(), self.denoiser)
        # learned tokens into the text encoder, mesh concepts' LoRA adapters onto the UNet (disabled)
        self.concepts = prepare_concepts(self.denoiser, self.concepts)
        self.source_lora = None
        if source_lora is not None:
            self.source_lora = attach_adapter(self.denoiser, source_lora)
        for concept in self.concepts:
            self.denoiser.encode([concept.prompt])  # unknown words fail here, not at step 1
        self.guidance = BlendedScoreDistillation(self.denoiser, self._guidance_config())

        self.solver = PoissonSolver(self.mesh.vertices, self.mesh.faces)
        self.faces = torch.as_tensor(self.mesh.faces, dtype=torch.long, device=self.device)
        self.J = torch.nn.Parameter(self.solver.identity_jacobians(dtype=torch.float32, device=self.device))
        self._identity = self.solver.identity_jacobians(dtype=torch.float32, device=self.device)
        self.optimizer = torch.optim.Adam([self.J], lr=self.config.lr)
        self.generator = torch.Generator(device="cpu").manual_seed(self.config.seed)
        self.localizer = Localizer(self.mesh.vertices, self.faces, [cn.control for cn in self.concepts], self.weights,
                                   self.config.roi, resolution=self.denoiser.model_resolution, device=self.device)
        self.step_count = 0
        self.history: list[dict] = []
        self.checkpoint_path = Path(checkpoint) if checkpoint is not None else None
        self.interrupted = False
        self._stop = False
        self._vertices: np.ndarray | None = self.mesh.vertices.astype(np.float32)  # None: solve on demand

    # ------------------------------------------------------------------------------- set-up
    def _guidance_config(self) -> GuidanceConfig:
        c = self.config
        # A single target below full weight is self-blending: the modified CFG gives zero
        # gradient at weight 0 and scales with w (paper supplement).
        return dataclasses.replace(c.guidance, cfg=resolve_cfg(c.guidance.cfg, self.weights))

    @property
    def localized(self) -> list[int]:
        """Indices of the concepts with control vertices."""
        return self.localizer.localized

    @property
    def roi(self) -> ROIAccumulator:
        """V_R of every concept (the Localizer's accumulator)."""
        return self.localizer.roi

    @property
    def uses_final_masked_solve(self) -> bool:
        return self.localizer.uses_final_masked_solve

    @property
    def uses_attention_masks(self) -> bool:
        return self.localizer.uses_attention_masks

    @property
    def uses_inverse_mask(self) -> bool:
        return self.localizer.uses_inverse_mask

    # ------------------------------------------------------------------------------ queries
    @property
    def vertices(self) -> np.ndarray:
        """(N,3) float32 current positions in the normalised (unit box) space."""
        if self._vertices is None:
            # solved when asked, not after every step: the next step's forward solve is the only
            # one the optimisation needs
            self._vertices = self.solve().cpu().numpy()
        return self._vertices

    def roi_map(self, concept: int = 0) -> np.ndarray:
        """(N,) float in [0,1]: the normalised 3D ROI map of a localised concept (all zeros until a
        step has seen its control vertices). A concept without control vertices has no map: it acts
        everywhere, and asking for one is a ValueError, as is an index that names no concept."""
        n = len(self.concepts)
        if isinstance(concept, bool) or not isinstance(concept, (int, np.integer)) or not 0 <= concept < n:
            raise ValueError(f"roi_map({concept!r}): give a concept index 0..{n - 1}")
        if concept not in self.localized:
            where = f"localised: {self.localized}" if self.localized else "none is localised"
            raise ValueError(f"roi_map({concept}): concept {concept} ({self.concepts[concept].name!r}) has no control "
                             f"vertices, so it acts everywhere and has no ROI map ({where}); localise it with "
                             f"control={{{concept}: vertex_ids}}")
        return self.roi.normalized(concept).cpu().numpy()

    def solve(self, final: bool = False) -> torch.Tensor:
        """(N,3) vertices for the current J; with ``final`` the masked re-solve is applied when the
        run uses it (single localised target: J outside the 3D mask reset to I)."""
        with torch.no_grad():
            keep = self.localizer.final_face_mask() if final else None
            if keep is not None:
                if self.config.roi.masked_solve_outside == "fixed":
                    return self.solver.solve_fixed_outside(self.J.detach(), keep)
                return self.solver.solve(self.J.detach(), keep=keep)
            return self.solver.solve(self.J.detach())

    def result_vertices(self, source_units: bool = True) -> np.ndarray:
        """(N,3) final positions (with the masked re-solve where it applies)."""
        V = self.solve(final=True).double().cpu().numpy()
        return self.normalization.undo(V) if source_units else V

    # ---------------------------------------------------------------------------- optimise
    def step(self) -> dict:
        """One optimisation step (paper, section 3): ``grad_accum`` passes of ``views`` renders, their
        gradients summed (averaged) into one Adam step; returns its losses and diagnostics.

        Any exception inside the step (a KeyboardInterrupt, running out of memory, an error in a
        renderer or model) undoes it before it propagates: J, Adam's state, the random generators,
        the ROI accumulators, the history and the step count are put back as they were, so the
        Deformer stays resumable and ``run()`` again continues exactly as an uninterrupted run."""
        saved = self._step_state()
        try:
            return self._step()
        except BaseException:
            self._restore_step_state(saved)
            raise

    def _step_state(self) -> dict:
        """Copies of everything a step changes (clones: J and the Adam moments are (F,3,3) each,
        V_R (n_concepts,N)), for undoing a step that fails half-way."""
        adam = {p: {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in state.items()}
                for p, state in self.optimizer.state.items()}
        return dict(J=self.J.detach().clone(), adam=adam, generator=self.generator.get_state(),
                    torch_rng=torch.get_rng_state(),
                    cuda_rng=torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
                    roi=self.localizer.state_dict(), step=self.step_count, history=len(self.history),
                    vertices=self._vertices)

    def _restore_step_state(self, saved: dict) -> None:
        with torch.no_grad():
            self.J.copy_(saved["J"])
        self.J.grad = None
        self.optimizer.state.clear()
        self.optimizer.state.update(saved["adam"])
        self.generator.set_state(saved["generator"])
        torch.set_rng_state(saved["torch_rng"])
        if saved["cuda_rng"] is not None:
            torch.cuda.set_rng_state(saved["cuda_rng"], self.device)
        self.localizer.load_state_dict(saved["roi"])
        self.step_count = saved["step"]
        del self.history[saved["history"]:]
        self._vertices = saved["vertices"]

    def _step(self) -> dict:
        t0 = time.perf_counter()
        c = self.config
        self.optimizer.zero_grad(set_to_none=True)
        phases = dict.fromkeys(PHASES, 0.0)
        passes = [self._accumulate_pass(c.grad_accum, phases) for _ in range(c.grad_accum)]
        reg = self.regularizer()
        (c.reg_weight * reg).backward()  # alpha L_I (reg_norm)
        self.optimizer.step()

        self.step_count += 1
        self._vertices = None
        sds = sum(p["sds"] for p in passes) / len(passes)
        ts = [p["t"] for p in passes]
        seconds = time.perf_counter() - t0
        phases["other"] = max(0.0, seconds - sum(phases.values()))
        record = dict(step=self.step_count, loss=sds + c.reg_weight * reg.item(), sds=sds, reg=reg.item(),
                      t=ts[0] if len(ts) == 1 else ts, grad_norm=max(p["grad_norm"] for p in passes),
                      masked=passes[0]["masked"], seconds=seconds, phases=phases)
        self.history.append(record)
        return record

    def regularizer(self) -> torch.Tensor:
        """L_I / alpha of the current J: mean_i ||J_i - I||_F^2 ("squared_mean", official code) or
        sum_i ||J_i - I||_F ("face_l2", paper); differentiable in J."""
        diff = self.J - self._identity
        if self.config.reg_norm == "squared_mean":
            return (diff**2).mean()
        return torch.linalg.matrix_norm(diff).sum()  # Frobenius per face; its gradient at J_i = I is 0

    def _accumulate_pass(self, n_passes: int, phases: dict[str, float]) -> dict:
        """Render ``views`` fresh views, back-propagate their SDS loss / n_passes into J.grad, and
        accumulate the ROI; returns this pass's diagnostics and adds its seconds to ``phases``."""
        c = self.config
        clock = _PhaseClock(phases)
        V = self.solver.solve(self.J)  # Poisson: the vertices of the current Jacobians
        clock.lap("solve")
        cameras = self._sample_views(V)
        out = render(V, self.faces, cameras, self._render_config)
        clock.lap("render")
        Vd = V.detach()
        loc, step = self.localizer, self.step_count
        capture = loc.capture_targets(Vd, cameras, out.fragments)  # control vertices -> pixels (P)
        # roi.mask_source="2d" (the paper's 3D-ROI ablation): this step's own R_m mask it, so its
        # rows come from a capture pass before the masked guidance call
        pre_pass = loc.masks_need_rows and loc.masks_active(step, c.iterations)
        # that pass and the source LoRA's read the guidance call's own t and noise (the paper's
        # branches share them), so they are drawn first, as the guidance call would draw them
        draw = None
        if pre_pass or (self.source_lora is not None and capture is not None):
            draw = self.guidance.draw(len(out.images), self.generator, step)
        rows = self._pre_rows(out.images, capture, draw) if pre_pass else None
        source_maps = None
        if self.source_lora is not None and loc.needs_source_maps(step, c.iterations, capture):
            source_maps = self._source_maps(out.images, draw)  # for the paper's inverse-mask term
        masks = loc.attention_masks(step, c.iterations, Vd, cameras, out.fragments,
                                    rows=rows, capture=capture, source_maps=source_maps)  # R'_m
        clock.lap("roi")
        g = self._distill(out.images, None if rows is not None else capture, masks, draw)  # BSD (SDS: one target at w=1)
        if rows is None:
            rows = g.attention_rows
            if capture is not None and self.source_lora is not None:
                rows = self._source_rows(out.images, draw, capture)
        clock.lap("unet")
        (g.loss / n_passes).backward()
        clock.lap("backward")
        if capture is not None and rows:
            self.localizer.accumulate(rows, capture, Vd, cameras, out.fragments)  # V_R += P^-1(R_m)
        clock.lap("roi")
        return dict(sds=g.loss.item(), t=g.t, grad_norm=g.grad_norm, masked=masks is not None)

    def _sample_views(self, V: torch.Tensor):
        """This step's random cameras: ``late_camera`` from ``late_camera_from`` x iterations on."""
        c = self.config
        late = self.step_count >= int(c.late_camera_from * c.iterations)
        return sample_cameras(c.views, V.detach(), c.late_camera if late else c.camera,
                              generator=self.generator).to(self.device)

    @property
    def _render_config(self) -> RenderConfig:
        res = self.denoiser.resolution
        return RenderConfig(raster_res=max(self.config.raster_res, res), out_res=res)

    @property
    def _adapters(self) -> list[str | None]:
        """Per concept the name of its LoRA adapter (a mesh concept), or None."""
        return [cn.extras["lora"].name if "lora" in cn.extras else None for cn in self.concepts]

    def _distill(self, images: torch.Tensor, capture: CaptureTargets | None, masks, draw=None) -> GuidanceOutput:
        """The step's guidance call; draw : its (t, noise) when drawn before it (BSD.draw)."""
        adapters = self._adapters
        if len(self.concepts) == 1 and self.weights[0] == 1.0 and capture is None:
            # w = 1: the blending branch equals the target branch, so plain SDS gives the same
            # gradient with one UNet branch fewer
            return self.guidance.sds(images, self.concepts[0].prompt, adapter=adapters[0], generator=self.generator,
                                     step=self.step_count, draw=draw)
        return self.guidance(
            images, [cn.prompt for cn in self.concepts], self.weights, masks=masks,
            capture_pixels=None if capture is None or self.source_lora is not None else capture.pixels,
            adapters=adapters, generator=self.generator, step=self.step_count,
            binary_masks=self.config.roi.mask_edges == "binary", draw=draw,
        )

    def _pre_rows(self, images: torch.Tensor, capture: CaptureTargets, draw) -> dict:
        """Self-attention rows of the capture pixels from a pass of their own before the masked
        guidance call, at its t and noise ``draw``: the source LoRA's model, or else the branch
        ``guidance.capture_branch`` names, unmasked (a target: its prompt and adapter, at weight 0;
        "blend": the blending branch with the run's weights; "plain": the null prompt)."""
        if self.source_lora is not None:
            return self._source_rows(images, draw, capture)
        den, (t, noise) = self.denoiser, draw
        weights = self.weights if self.guidance.config.capture_branch == "blend" else [0.0] * len(self.concepts)
        with torch.no_grad():
            x_t = den.add_noise(den.prepare(images.detach()), noise, t)
            pred = self.guidance.predict(x_t, t, [den.encode([cn.prompt]) for cn in self.concepts], weights,
                                         capture_pixels=capture.pixels, adapters=self._adapters)
        return pred.attention_rows or {}

    def _source_maps(self, images: torch.Tensor, draw) -> torch.Tensor:
        """(B,res,res) the source LoRA's cross-attention map of its token, at the step's t and noise."""
        t, noise = draw
        c = self.guidance.config
        return source_cross_attention(self.denoiser, self.source_lora, images, t, noise=noise, layers=c.mask_layers,
                                      max_batch=c.max_batch)

    def _source_rows(self, images: torch.Tensor, draw, capture: CaptureTargets) -> dict:
        """Self-attention rows of the capture pixels from the source LoRA's UNet (paper: sharper),
        at the step's t and noise ``draw``."""
        t, noise = draw
        c = self.guidance.config
        return source_attention_rows(self.denoiser, self.source_lora, images, t, capture.pixels, noise=noise,
                                     capture_layers=c.capture_layers, max_batch=c.max_batch)

    def stop(self) -> None:
        """Ask a running ``run`` to stop after the current step (widgets' Stop button)."""
        self._stop = True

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
        from tqdm.auto import tqdm

        check_iterations(iterations, self.config.iterations)
        if callable(callbacks):
            callbacks = [callbacks]
        target = self.config.iterations if iterations is None else self.step_count + int(iterations)
        if target is None:
            raise ValueError("config.iterations is None: resolve the config (Deformer does) or pass iterations")
        self._stop, self.interrupted = False, False
        start = self.step_count
        bar = tqdm(total=target, initial=self.step_count, desc="MeshUp", disable=not progress, leave=True)
        in_step = False  # an interrupt inside a step: the step undid itself
        with _deferred_sigint() as pending:
            try:
                while self.step_count < target and not self._stop:
                    in_step = True
                    record = self.step()
                    in_step = False
                    bar.update(1)
                    bar.set_postfix(loss=f"{record['loss']:.4g}", t=record["t"])
                    if self.checkpoint_path and self.step_count % self.config.checkpoint_every == 0:
                        self.save_checkpoint(self.checkpoint_path)
                    if pending():
                        raise KeyboardInterrupt
                    if any(cb(self, record) is False for cb in callbacks):
                        break
            except KeyboardInterrupt:
                self.interrupted = True
                if self.checkpoint_path:
                    self.save_checkpoint(self.checkpoint_path)
                where = (f"during step {self.step_count + 1}, which was undone: state at step {self.step_count}"
                         if in_step else f"at step {self.step_count}")
                message = (f"interrupted {where}"
                           + (f"; state saved to {self.checkpoint_path}" if self.checkpoint_path else "")
                           + "; call run() again to continue")
                warnings.warn(message, RuntimeWarning, stacklevel=2)
            finally:
                bar.close()
        # a resumed run that was already finished has nothing new to save
        if self.checkpoint_path and not self.interrupted and self.step_count > start:
            self.save_checkpoint(self.checkpoint_path)
        return self

    # ------------------------------------------------------------------- checkpoints (checkpoint.py)
    def state_dict(self) -> dict:
        """Everything a resume needs (J, Adam, V_R, RNG, step, history, config, concepts, mesh)."""
        return checkpoint_io.state_dict(self)

    def save_checkpoint(self, path: str | os.PathLike) -> Path:
        """Write the full state (J, Adam, ROI, RNG, step, config) atomically: write, then rename."""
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
    ) -> Deformer:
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

    def __repr__(self) -> str:
        names = ", ".join(f"{c.name}:{w:.2f}" for c, w in zip(self.concepts, self.weights))
        return f"Deformer({names}; step {self.step_count}/{self.config.iterations}; {self.mesh.n_faces} faces)"
