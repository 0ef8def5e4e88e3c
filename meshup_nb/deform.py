"""The Deformer: one MeshUp run as a state object a notebook cell can step, inspect and resume.

Per step (paper, section 3):  J (F,3,3) --solver--> V (N,3) --renderer--> B views --BSD--> SDS
gradient; loss = SDS + reg_weight * mean((J - I)^2); Adam on J. Localised concepts additionally
capture the self-attention rows of their control vertices' pixels, splat them into the 3D ROI map
V_R, and (several targets) mask their cross-attention by the rasterised 3D mask, or (one target)
reset J outside the mask to I and re-solve at the end.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from meshup_nb.concepts import Concept, as_concepts, prepare_concepts
from meshup_nb.guidance import BlendedScoreDistillation, Denoiser, GuidanceConfig, load_denoiser
from meshup_nb.guidance.bsd import CFG_MODES, validate_weights
from meshup_nb.mesh import Mesh
from meshup_nb.render import (
    CameraConfig,
    RenderConfig,
    render,
    ring_cameras,
    sample_cameras,
    vertex_pixel_map,
)
from meshup_nb.roi import ROIAccumulator, ROIConfig, proximity_prior, roi_from_attention_rows
from meshup_nb.solver import PoissonSolver

__all__ = ["DeformConfig", "Deformer", "CheckpointError", "denoiser_defaults"]

CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not belong to this run."""


@dataclass
class DeformConfig:
    """Settings of one MeshUp run. ``None`` means "the denoiser's default" (see denoiser_defaults)."""

    iterations: int | None = None  # IF: 2400 (paper); tiny: measured, see denoiser_defaults
    lr: float = 0.0025  # Adam on J: official code
    views: int = 8  # renders per step: official code (paper: 16)
    # x mean((J-I)^2); IF: 500 = official 50000 / 100 (its SDS weight). Self-blending weights set how far
    # the mesh goes only where this binds (Adam evens out the step size): raise it to interpolate
    # (bench concepts: MESH_REG_WEIGHT on the bundled model)
    reg_weight: float | None = None
    guidance_scale: float | None = None  # IF: 100 (paper); tiny: its model card
    # "auto": modified CFG for one target below weight 1 (self-blending), standard otherwise (this
    # project's rule); "modified" for a whole self-blending sweep, weight 1 included, as the paper's
    # ablation (its Fig. "Modifying the classifier-free guidance", 0% to 100%); "standard"
    cfg: str = "auto"
    t_range: tuple[float, float] | None = None  # x T; official randint(20, 980)
    camera: CameraConfig | None = None  # None: the denoiser's training distribution / official ranges
    # A view curriculum: from `late_camera_from` x iterations on, views come from `late_camera`.
    # None: the denoiser's default (tiny: views from above after the first third, see
    # denoiser_defaults; IF/SD: no switch). An explicit `camera` alone also means no switch.
    late_camera: CameraConfig | None = None
    late_camera_from: float | None = None
    raster_res: int = 128  # measured here; the paper rasterises at 512
    roi: ROIConfig = field(default_factory=ROIConfig)
    # geodesic falloff (sigma, in units of the normalised mesh's longest side) multiplied into V_R
    # around the control vertices; 0: off (paper). None: the denoiser's default (see roi.py)
    roi_proximity: float | None = None
    roi_warmup: float = 0.25  # fraction of iterations V_R accumulates before masks are applied: here
    inverse_mask_weight: float = 0.8  # paper supplement (w_lora); 0: off. See _cross_attention_mask
    final_masked_solve: str = "auto"  # "auto": single localised target (paper) | "always" | "never"
    # outside the mask: "fixed" holds the vertices at the source exactly (measured drift 0); "identity"
    # is the paper's J = I re-solve in least squares (outside/inside displacement 0.41 measured)
    masked_solve_outside: str = "fixed"
    checkpoint_every: int = 50  # steps between checkpoints when a checkpoint path is set
    snapshot_every: int = 0  # keep vertex snapshots every k steps (0: none) for notebooks
    seed: int = 0

    def __post_init__(self) -> None:
        if self.final_masked_solve not in ("auto", "always", "never"):
            raise ValueError(f"final_masked_solve must be 'auto', 'always' or 'never', got {self.final_masked_solve!r}")
        if self.masked_solve_outside not in ("fixed", "identity"):
            raise ValueError(f"masked_solve_outside must be 'fixed' or 'identity', got {self.masked_solve_outside!r}")
        if self.views < 1:
            raise ValueError(f"views must be >= 1, got {self.views}")
        if self.cfg not in ("auto", *CFG_MODES):
            raise ValueError(f"cfg must be 'auto' or one of {CFG_MODES}, got {self.cfg!r}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0.0 <= self.inverse_mask_weight <= 1.0:
            raise ValueError(f"inverse_mask_weight must be in [0, 1] (0: off), got {self.inverse_mask_weight}")
        if self.roi_proximity is not None and self.roi_proximity < 0:
            raise ValueError(f"roi_proximity must be >= 0 (0: off), got {self.roi_proximity}")
        if self.late_camera_from is not None and not 0.0 <= self.late_camera_from <= 1.0:
            raise ValueError(f"late_camera_from is a fraction of the iterations in [0, 1] (1: no switch), "
                             f"got {self.late_camera_from}")
        if not 0.0 <= self.roi_warmup < 1.0:
            raise ValueError(f"roi_warmup is a fraction of the iterations in [0, 1), got {self.roi_warmup}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "DeformConfig":
        data = dict(data)
        for key in ("camera", "late_camera"):
            if data.get(key) is not None:
                data[key] = CameraConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data[key].items()})
        data["roi"] = ROIConfig(**data.get("roi", {}))
        if data.get("t_range") is not None:
            data["t_range"] = tuple(data["t_range"])
        return cls(**data)


def denoiser_defaults(denoiser: Denoiser) -> dict:
    """Defaults that depend on the denoiser, with where each comes from."""
    if denoiser.name == "tiny":
        camera = denoiser.camera_config()
        return dict(
            # measured here (icosphere -> "a cube", weights at 1.5k steps): lr 0.0025 still improving
            # at 150 steps (rel. Chamfer 0.73); lr 0.005 collapsed to another shape by 150.
            # 450 with the view curriculum below (MODEL_CARD.md: the cube reaches 0.523 at 450, 0.848 at 300)
            iterations=450,
            reg_weight=500.0,  # the official ratio; smooth, uncrumpled results at 32 px (measured)
            guidance_scale=denoiser.default_guidance_scale,  # the model card's SDS guidance
            t_range=(0.02, 0.98),  # official randint(20, 980)
            # the model's training views (elevation 0-60) first, then only views from above (30-60):
            # from a sphere, views from above reach the cube and side views the cone, and this order
            # reaches both (12500-step weights, 1280 faces: cube 0.523, cone 0.586; MODEL_CARD.md)
            camera=camera,
            late_camera=dataclasses.replace(camera, elevation=(30.0, 60.0)),
            late_camera_from=1 / 3,
            # its self-attention is not local (roi.py), so V_R gets a geodesic prior; 0.15 keeps
            # a flat V_R's mask within ~0.1 of the control vertices (threshold 0.8)
            roi_proximity=0.15,
        )
    return dict(
        iterations=2400,  # paper
        reg_weight=500.0,  # official: 50000 * mean((J-I)^2) + 100 * sds
        guidance_scale=denoiser.default_guidance_scale,  # IF: 100 (paper)
        t_range=(0.02, 0.98),  # official randint(20, 980)
        camera=denoiser.camera_config(),  # official ranges
        late_camera=denoiser.camera_config(),  # official: one range throughout
        late_camera_from=1.0,
        roi_proximity=0.0,  # paper: the ROI comes from self-attention alone
    )


def _resolve(config: DeformConfig, denoiser: Denoiser) -> DeformConfig:
    defaults = denoiser_defaults(denoiser)
    if config.camera is not None and config.late_camera is None:
        defaults.update(late_camera=config.camera, late_camera_from=1.0)  # the user's views throughout
    values = {k: (defaults[k] if getattr(config, k) is None else getattr(config, k)) for k in defaults}
    return dataclasses.replace(config, **values)


def _atomic_save(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class Deformer:
    """Deform ``source`` towards weighted ``concepts`` (text prompts or :class:`Concept`).

    weights : one per concept, >= 0, sum <= 1 (default: equal shares summing to 1).
    control : optional {concept index: vertex ids} (or set Concept.control) for localised control.
    denoiser : a :class:`Denoiser` or a name for ``load_denoiser`` ("tiny", "if-xl", ...).
    checkpoint : path written every ``config.checkpoint_every`` steps (atomically) and on Ctrl-C.
    source_lora : optional LoRAAdapter fitted to the source (meshup_nb.lora.fit_source_lora); the
        ROI's self-attention rows are then captured from it (paper: sharper maps).

    State to inspect between calls: ``step_count``, ``history`` (list of per-step dicts),
    ``vertices`` ((N,3) numpy, normalised space), ``roi_map(c)``, ``snapshots``.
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
        self.source = source if isinstance(source, Mesh) else Mesh.load(source)
        self.mesh, self.normalization = self.source.normalized()
        self.concepts = as_concepts(concepts)
        for index, ids in (control or {}).items():
            if not 0 <= index < len(self.concepts):
                raise ValueError(f"control given for concept {index}, but there are {len(self.concepts)} concepts")
            self.concepts[index] = dataclasses.replace(self.concepts[index], control=np.asarray(ids))
        for concept in self.concepts:
            concept.check_control(self.mesh.n_vertices)
        if weights is None:
            weights = [1.0 / len(self.concepts)] * len(self.concepts)
        self.weights = validate_weights(weights, len(self.concepts))
        self.device = torch.device(device)
        self.denoiser = denoiser if isinstance(denoiser, Denoiser) else load_denoiser(denoiser, device=self.device)
        self.config = _resolve(config or DeformConfig(), self.denoiser)
        # learned tokens into the text encoder, mesh concepts' LoRA adapters onto the UNet (disabled)
        self.concepts = prepare_concepts(self.denoiser, self.concepts)
        self.source_lora = None
        if source_lora is not None:
            from meshup_nb.lora import attach_adapter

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
        self.roi = ROIAccumulator(self.mesh.n_vertices, len(self.concepts), self.config.roi, device=self.device)
        if self.config.roi_proximity > 0:
            for ci in self.localized:
                self.roi.set_prior(ci, proximity_prior(self.mesh.vertices, self.mesh.faces, self.concepts[ci].control,
                                                       self.config.roi_proximity))
        self.step_count = 0
        self.history: list[dict] = []
        self.snapshots: list[tuple[int, np.ndarray]] = []
        self.checkpoint_path = Path(checkpoint) if checkpoint is not None else None
        self.interrupted = False
        self._stop = False
        self._vertices = self.mesh.vertices.astype(np.float32)

    # ------------------------------------------------------------------------------- set-up
    def _guidance_config(self) -> GuidanceConfig:
        c = self.config
        # A single target below full weight is self-blending: the modified CFG gives zero
        # gradient at weight 0 and scales with w (paper supplement).
        cfg = c.cfg
        if cfg == "auto":
            cfg = "modified" if len(self.concepts) == 1 and self.weights[0] < 1.0 else "standard"
        return GuidanceConfig(guidance_scale=c.guidance_scale, cfg=cfg, t_min=c.t_range[0], t_max=c.t_range[1])

    @property
    def localized(self) -> list[int]:
        return [i for i, c in enumerate(self.concepts) if c.localized]

    @property
    def uses_final_masked_solve(self) -> bool:
        mode = self.config.final_masked_solve
        if mode == "auto":
            return len(self.concepts) == 1 and bool(self.localized)
        return mode == "always" and bool(self.localized)

    @property
    def uses_attention_masks(self) -> bool:
        return len(self.concepts) > 1 and bool(self.localized)

    # ------------------------------------------------------------------------------ queries
    @property
    def vertices(self) -> np.ndarray:
        """(N,3) float32 current positions in the normalised (unit box) space."""
        return self._vertices

    def roi_map(self, concept: int = 0) -> np.ndarray:
        """(N,) float in [0,1]: the normalised 3D ROI map of a localised concept."""
        return self.roi.normalized(concept).cpu().numpy()

    def solve(self, final: bool = False) -> torch.Tensor:
        """(N,3) vertices for the current J; with ``final`` the masked re-solve is applied when the
        run uses it (single localised target: J outside the 3D mask reset to I)."""
        with torch.no_grad():
            if final and self.uses_final_masked_solve and int(self.roi.updates[self.localized[0]]) > 0:
                keep = torch.zeros(self.mesh.n_faces, dtype=torch.bool, device=self.device)
                for c in self.localized:
                    keep |= self.roi.face_mask(c, self.faces)
                if self.config.masked_solve_outside == "fixed":
                    return self.solver.solve_fixed_outside(self.J.detach(), keep)
                return self.solver.solve(self.J.detach(), keep=keep)
            return self.solver.solve(self.J.detach())

    def result_vertices(self, source_units: bool = True) -> np.ndarray:
        """(N,3) final positions (with the masked re-solve where it applies)."""
        V = self.solve(final=True).double().cpu().numpy()
        return self.normalization.undo(V) if source_units else V

    # ---------------------------------------------------------------------------- optimise
    def step(self) -> dict:
        """One optimisation step; returns its losses and diagnostics."""
        t0 = time.perf_counter()
        c, den = self.config, self.denoiser
        V = self.solver.solve(self.J)
        late = self.step_count >= int(c.late_camera_from * c.iterations)
        cameras = sample_cameras(c.views, V.detach(), c.late_camera if late else c.camera,
                                 generator=self.generator).to(self.device)
        out = render(V, self.faces, cameras, RenderConfig(raster_res=max(c.raster_res, den.resolution), out_res=den.resolution))

        capture_pixels, slices = None, {}
        if self.localized:
            P = vertex_pixel_map(V.detach(), self.faces, cameras, den.model_resolution, fragments=out.fragments)
            parts, start = [], 0
            for ci in self.localized:
                ids = torch.as_tensor(self.concepts[ci].control, device=self.device)
                parts.append(P[:, ids])
                slices[ci] = slice(start, start + len(ids))
                start += len(ids)
            capture_pixels = torch.cat(parts, dim=1)

        masks = None
        if self.uses_attention_masks and self.step_count >= int(c.roi_warmup * c.iterations):
            masks = [
                self._cross_attention_mask(ci, V.detach(), cameras)
                if ci in slices and int(self.roi.updates[ci]) > 0 else None
                for ci in range(len(self.concepts))
            ]

        adapters = [cn.extras["lora"].name if "lora" in cn.extras else None for cn in self.concepts]
        if len(self.concepts) == 1 and self.weights[0] == 1.0 and capture_pixels is None:
            # w = 1: the blending branch equals the target branch, so plain SDS gives the same
            # gradient with one UNet branch fewer
            g = self.guidance.sds(out.images, self.concepts[0].prompt, adapter=adapters[0], generator=self.generator,
                                  step=self.step_count)
        else:
            g = self.guidance(
                out.images, [cn.prompt for cn in self.concepts], self.weights, masks=masks,
                capture_pixels=None if self.source_lora is not None else capture_pixels,
                adapters=adapters, generator=self.generator, step=self.step_count,
            )
        rows = g.attention_rows
        if capture_pixels is not None and self.source_lora is not None:
            from meshup_nb.lora import source_attention_rows

            rows = source_attention_rows(den, self.source_lora, out.images, g.t, capture_pixels,
                                         generator=self.generator, capture_layers=self.guidance.config.capture_layers)
        reg = ((self.J - self._identity) ** 2).mean()
        loss = g.loss + c.reg_weight * reg
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

        if capture_pixels is not None and rows:
            for ci, sl in slices.items():
                self._accumulate_roi(ci, rows, sl, capture_pixels[:, sl], V.detach(), cameras)

        self.step_count += 1
        with torch.no_grad():
            self._vertices = self.solver.solve(self.J.detach()).cpu().numpy()
        record = dict(step=self.step_count, loss=loss.item(), sds=g.loss.item(), reg=reg.item(), t=g.t,
                      grad_norm=g.grad_norm, masked=masks is not None, seconds=time.perf_counter() - t0)
        self.history.append(record)
        if c.snapshot_every and self.step_count % c.snapshot_every == 0:
            self.snapshots.append((self.step_count, self._vertices.copy()))
        return record

    @property
    def uses_inverse_mask(self) -> bool:
        """Paper supplement: when one weight is extreme, 1 - max(w) < 0.2, the low-weight targets'
        localised cross-attention would get almost no signal and the blend turns unstable."""
        return self.config.inverse_mask_weight > 0 and 1.0 - max(self.weights) < 0.2

    def _cross_attention_mask(self, concept: int, V: torch.Tensor, cameras) -> torch.Tensor:
        """(B,h,w) R'_m of one concept, plus the stabilising inverse-mask term where it applies.

        The paper adds w_inv x (~R'_m)-masked cross-attention of its source-fine-tuned UNet to the
        low-weight target's cross-attention. Here every branch runs through one UNet (the source
        LoRA serves the ROI capture pass only), so the term uses that target's own probabilities:
        outside its ROI a low-weight target keeps w_inv of its attention instead of none."""
        mask = self.roi.view_masks(concept, V, self.faces, cameras, self.denoiser.model_resolution)
        if self.uses_inverse_mask and self.weights[concept] < max(self.weights):
            w_inv = self.config.inverse_mask_weight
            mask = mask + w_inv * (1.0 - mask)
        return mask

    def _accumulate_roi(self, concept: int, rows: dict, sl: slice, pixels: torch.Tensor, V, cameras) -> None:
        visible = pixels >= 0  # (B,K)
        views = visible.any(dim=1)
        if not bool(views.any()):
            return  # no control vertex seen in any view this step
        weights = visible.float() / visible.float().sum(1, keepdim=True).clamp(min=1)
        per_layer = {
            name: (r[:, sl].flatten(2) * weights[:, :, None] * weights.shape[1])[views]
            for name, r in rows.items()
        }
        # R_m at the finest captured grid at least: SD-1.5's self-attention runs at 64x64 latent
        # pixels, and forming R_m at a coarser size would average its finest layers away
        finest = max(int(round(r.shape[-1] ** 0.5)) for r in per_layer.values())
        maps = roi_from_attention_rows(per_layer, max(self.config.roi.roi_resolution, finest))
        self.roi.add(concept, maps, V, self.faces, cameras[views.nonzero()[:, 0]])

    def stop(self) -> None:
        """Ask a running ``run`` to stop after the current step (widgets' Stop button)."""
        self._stop = True

    def run(
        self,
        iterations: int | None = None,
        *,
        callbacks: Sequence[Callable[["Deformer", dict], object]] = (),
        progress: bool = True,
    ) -> "Deformer":
        """Run up to ``iterations`` more steps (default: until config.iterations).

        Each callback gets (deformer, record) after every step; returning False stops the run.
        Ctrl-C / a kernel interrupt saves a checkpoint (when a path is set) and returns, so the
        run continues with another ``run()`` or ``Deformer.resume(path)``.
        """
        from tqdm.auto import tqdm

        target = self.config.iterations if iterations is None else self.step_count + int(iterations)
        self._stop, self.interrupted = False, False
        bar = tqdm(total=target, initial=self.step_count, desc="MeshUp", disable=not progress, leave=True)
        try:
            while self.step_count < target and not self._stop:
                record = self.step()
                bar.update(1)
                bar.set_postfix(loss=f"{record['loss']:.4g}", t=record["t"])
                if self.checkpoint_path and self.step_count % self.config.checkpoint_every == 0:
                    self.save_checkpoint(self.checkpoint_path)
                if any(cb(self, record) is False for cb in callbacks):
                    break
        except KeyboardInterrupt:
            self.interrupted = True
            if self.checkpoint_path:
                self.save_checkpoint(self.checkpoint_path)
            warnings.warn(
                f"interrupted at step {self.step_count}"
                + (f"; state saved to {self.checkpoint_path}" if self.checkpoint_path else "")
                + "; call run() again to continue", RuntimeWarning, stacklevel=2,
            )
        finally:
            bar.close()
        if self.checkpoint_path and not self.interrupted:
            self.save_checkpoint(self.checkpoint_path)
        return self

    # --------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return dict(
            version=CHECKPOINT_VERSION,
            J=self.J.detach().cpu().clone(),
            optimizer=self.optimizer.state_dict(),
            roi=self.roi.state_dict(),
            generator=self.generator.get_state(),
            step=self.step_count,
            history=list(self.history),
            config=self.config.to_dict(),
            concepts=[dict(prompt=c.prompt, control=None if c.control is None else c.control.tolist(),
                           kind=c.kind, name=c.name) for c in self.concepts],
            weights=list(self.weights),
            denoiser=self.denoiser.name,
            mesh=dict(vertices=self.source.vertices, faces=self.source.faces, path=self.source.source),
        )

    def save_checkpoint(self, path: str | os.PathLike) -> Path:
        """Write the full state (J, Adam, ROI, RNG, step, config) atomically: write, then rename."""
        path = Path(path)
        _atomic_save(self.state_dict(), path)
        return path

    def load_state_dict(self, state: dict) -> None:
        if state["J"].shape != self.J.shape:
            raise CheckpointError(f"checkpoint Jacobians have shape {tuple(state['J'].shape)}, this mesh needs "
                                  f"{tuple(self.J.shape)}: the checkpoint belongs to another mesh")
        with torch.no_grad():
            self.J.copy_(state["J"].to(self.J))
        self.optimizer.load_state_dict(state["optimizer"])
        self.roi.load_state_dict(state["roi"])
        self.generator.set_state(state["generator"])
        self.step_count = int(state["step"])
        self.history = list(state["history"])
        with torch.no_grad():
            self._vertices = self.solver.solve(self.J.detach()).cpu().numpy()

    @staticmethod
    def read_checkpoint(path: str | os.PathLike) -> dict:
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
        missing = {"version", "J", "optimizer", "roi", "generator", "step", "config", "concepts", "weights", "mesh"} - set(state)
        if not isinstance(state, dict) or missing:
            raise CheckpointError(f"{path} is not a meshup_nb checkpoint (missing {sorted(missing)})")
        if state["version"] != CHECKPOINT_VERSION:
            raise CheckpointError(f"{path} has checkpoint version {state['version']}, this meshup_nb reads {CHECKPOINT_VERSION}")
        return state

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
    ) -> "Deformer":
        """Rebuild a Deformer from a checkpoint and continue where it stopped.

        source : the source mesh (default: the file it was loaded from, else the stored geometry).
        source_lora : the source LoRA the run used, if any (adapters are not stored in checkpoints).
        """
        state = cls.read_checkpoint(path)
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
        deformer = cls(mesh, concepts, state["weights"], denoiser=denoiser or state["denoiser"],
                       config=DeformConfig.from_dict(state["config"]), checkpoint=path, device=device,
                       source_lora=source_lora)
        deformer.load_state_dict(state)
        return deformer

    # -------------------------------------------------------------------------------- output
    def preview(self, n_views: int = 8, resolution: int = 128, vertices: np.ndarray | None = None) -> np.ndarray:
        """(n_views*res... ) a horizontal strip (res, n_views*res, 3) uint8 of ring renders."""
        V = torch.as_tensor(self._vertices if vertices is None else vertices, dtype=torch.float32)
        cams = ring_cameras(n_views, V, elevation=20.0, distance=3.2, fov=45.0)
        with torch.no_grad():
            imgs = render(V, self.faces.cpu(), cams, RenderConfig(raster_res=resolution, out_res=resolution)).images
        strip = imgs.clamp(0, 1).permute(2, 0, 3, 1).reshape(resolution, n_views * resolution, 3)
        return (strip.numpy() * 255 + 0.5).astype(np.uint8)

    def export(self, out_dir: str | os.PathLike, *, name: str = "deformed") -> dict:
        """Write the result: mesh in the source's units with its UVs/texture, a correspondence-coloured
        PLY, preview renders, metrics.json and config.json. Returns {what: path}."""
        from PIL import Image

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        V_final = self.result_vertices(source_units=True)
        ext = Path(self.source.source).suffix.lower() if self.source.source else ".obj"
        ext = ext if ext in (".obj", ".ply", ".glb", ".gltf", ".off", ".stl") else ".obj"
        paths = {"mesh": self.source.save(out / f"{name}{ext}", vertices=V_final)}
        # correspondence colours: each vertex coloured by where it started (dense correspondence is free)
        colors = np.concatenate([(self.mesh.vertices - self.mesh.vertices.min(0)) / np.ptp(self.mesh.vertices, 0).clip(1e-9), np.ones((self.mesh.n_vertices, 1))], 1)
        corr = Mesh.from_arrays(V_final, self.mesh.faces, vertex_colors=(colors * 255).astype(np.uint8), repair=False)
        paths["correspondence"] = corr.save(out / f"{name}_correspondence.ply")
        before = self.preview(vertices=self.mesh.vertices)
        after = self.preview(vertices=self.result_vertices(source_units=False))
        Image.fromarray(np.concatenate([before, after], axis=0)).save(out / f"{name}_before_after.png")
        paths["preview"] = out / f"{name}_before_after.png"
        metrics = self.metrics()
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        (out / "config.json").write_text(json.dumps(self.describe(), indent=2, default=str) + "\n")
        paths["metrics"], paths["config"] = out / "metrics.json", out / "config.json"
        return paths

    def metrics(self) -> dict:
        hist = self.history
        last = hist[-50:]
        disp = np.linalg.norm(self.result_vertices(source_units=False) - self.mesh.vertices, axis=1)
        return dict(
            steps=self.step_count,
            seconds=round(sum(h["seconds"] for h in hist), 2),
            seconds_per_step=round(float(np.mean([h["seconds"] for h in last])), 4) if last else None,
            final_loss=float(np.mean([h["loss"] for h in last])) if last else None,
            mean_displacement=float(disp.mean()),
            max_displacement=float(disp.max()),
            roi_vertices={self.concepts[c].name: int(self.roi.vertex_mask(c).sum())
                          for c in self.localized if int(self.roi.updates[c]) > 0},
        )

    def describe(self) -> dict:
        return dict(
            source=self.source.source,
            vertices=self.mesh.n_vertices,
            faces=self.mesh.n_faces,
            concepts=[dict(prompt=c.prompt, kind=c.kind, control_vertices=0 if c.control is None else int(len(c.control)))
                      for c in self.concepts],
            weights=self.weights,
            denoiser=self.denoiser.name,
            cfg=self.guidance.config.cfg,
            config=self.config.to_dict(),
        )

    def __repr__(self) -> str:
        names = ", ".join(f"{c.name}:{w:.2f}" for c, w in zip(self.concepts, self.weights))
        return f"Deformer({names}; step {self.step_count}/{self.config.iterations}; {self.mesh.n_faces} faces)"
