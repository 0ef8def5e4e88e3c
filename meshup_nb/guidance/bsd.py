"""Score Distillation Sampling and Blended Score Distillation (the paper's core).

One step: the renders are prepared (resize, [-1,1], VAE for latent models), noised once with a
shared epsilon and timestep, and passed through the UNet as branches stacked along the batch:

    [target_1 ... target_N | blend (null prompt, receives the blend) | plain (null prompt)]

The plain branch is the unconditional pass of classifier-free guidance and runs *without*
blending (the official code leaves its blending hooks active there).  Guidance:

* ``cfg="standard"``: eps_hat = eps_plain + s (eps_blend - eps_plain)
* ``cfg="modified"`` (paper supplement, self-blending): eps_hat = eps + s (eps_blend - eps_plain)
  with eps the sampled noise, so the SDS gradient w(t) (eps_hat - eps) is exactly zero at w = 0.

The SDS gradient g = w(t) (eps_hat - eps) is returned as a loss with d loss / d x0 = g / B and
value 0.5 |g|^2 / B: the official code's ``0.5 sum((x0 - (x0 - g).detach())^2) / B``, written so
that the gradient is g / B to the last bit.  Autograd carries it from x0 back to the images.
"""
from __future__ import annotations

import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal, get_args

import torch

from meshup_nb.config import check_fields
from meshup_nb.guidance.adapters import RowScaledAdapters
from meshup_nb.guidance.attention import TEXT_EMBEDDING_LAYER, AttentionControl, Segment, controlled_attention
from meshup_nb.guidance.denoiser import Denoiser

WEIGHT_SUM_TOLERANCE = 1e-6
# "auto": the modified CFG for one target below weight 1 (self-blending), standard otherwise
CfgMode = Literal["auto", "standard", "modified"]
Weighting = Literal["sds", "uniform", "fantasia3d"]
NonfinitePolicy = Literal["zero", "raise"]
CFG_MODES = tuple(m for m in get_args(CfgMode) if m != "auto")  # the two guidance formulas


def resolve_cfg(cfg: CfgMode, weights: Sequence[float]) -> str:
    """The CFG formula a step uses: ``cfg`` itself, or for "auto" the modified CFG when one target
    has weight below 1 (self-blending: zero gradient at weight 0, paper supplement) or every weight
    is 0, else standard."""
    if cfg != "auto":
        return cfg
    # all weights 0 is the blend simplex's source corner: with the standard formula the null
    # prompt's unconditional guidance would still move the mesh, the same whatever the concepts
    idle = all(float(w) == 0.0 for w in weights)
    return "modified" if idle or (len(weights) == 1 and float(weights[0]) < 1.0) else "standard"


@dataclass(frozen=True)
class GuidanceConfig:
    """Settings of one SDS / BSD guidance step (frozen: ``dataclasses.replace`` to change)."""

    guidance_scale: float | None = None  # None: the denoiser's default (IF 100: paper; tiny: its card)
    cfg: CfgMode = "standard"  # "modified" for self-blending: paper supplement; "auto": resolve_cfg
    t_min: float = 0.02  # x T; official code randint(20, 980), threestudio 0.02
    t_max: float = 0.98  # x T; official code and threestudio
    # "per_step": one t for every view of a step; "per_view": one t per view (official code, its
    # batched randint). Every branch of a view shares its t (paper). None: "per_step" here, the
    # denoiser's default in a DeformConfig (IF/SD "per_view": official; bundled model: measured)
    timesteps: Literal["per_step", "per_view"] | None = None
    t_max_final: float | None = None  # linear annealing of t_max: threestudio max_step_percent
    anneal_start: int = 0  # step where annealing starts (threestudio)
    anneal_end: int = 0  # step where t_max reaches t_max_final (threestudio)
    weighting: Weighting = "sds"  # w(t) = 1 - alpha_bar: official code; threestudio's default too
    grad_clip: float | None = None  # elementwise clamp of the SDS gradient: threestudio, optional
    nonfinite: NonfinitePolicy = "zero"  # official code nan_to_num; here also counted and warned ("raise" to stop)
    max_batch: int | None = None  # images per UNet call; None = all branches in one call (official)
    # fnmatch patterns of attention layers and blend points (IF's pooled text embedding:
    # "add_embedding"); None = every one (paper)
    blend_layers: tuple[str, ...] | None = None
    mask_layers: tuple[str, ...] | None = None  # None = every cross-attention map (paper)
    capture_layers: tuple[str, ...] | None = None  # None = every self-attention layer (paper)
    capture_branch: Literal["plain", "blend"] | int = "plain"  # whose self-attention feeds the ROI map: here
    # blend IF's pooled-text time embedding ("add_embedding") where blend_layers selects it: here
    # (see attention.py); False leaves it out whatever blend_layers says (the official code)
    blend_text_embedding: bool = True

    def __post_init__(self):
        check_fields(self)
        final = self.t_max if self.t_max_final is None else self.t_max_final
        if not 0.0 <= self.t_min <= min(self.t_max, final) <= max(self.t_max, final) <= 1.0:
            raise ValueError(
                f"need 0 <= t_min <= t_max, t_max_final <= 1, got t_min={self.t_min}, t_max={self.t_max}, "
                f"t_max_final={self.t_max_final}"
            )
        if self.t_max_final is not None and self.anneal_end < self.anneal_start:
            raise ValueError(f"anneal_end {self.anneal_end} is before anneal_start {self.anneal_start}")
        if self.max_batch is not None and self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1 or None, got {self.max_batch}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"grad_clip must be > 0 or None, got {self.grad_clip}")


@dataclass
class GuidanceOutput:
    """loss : scalar, d loss / d x0 = SDS gradient / B; grad_norm : |g|;
    t : the timestep used (a list, one per view, with ``timesteps="per_view"``);
    nonfinite : non-finite gradient entries that were zeroed; attention_rows : {layer: (B,P,h,w)}
    captured self-attention rows, or None."""

    loss: torch.Tensor
    t: int | list[int]
    grad_norm: float
    nonfinite: int = 0
    attention_rows: dict[str, torch.Tensor] | None = None


@dataclass
class BranchPredictions:
    """epsilon predictions (B,C,h,w): blend, plain (unconditional), targets {index: eps} of the
    target branches that ran, and captured rows {layer: (B,P,h,w)}."""

    blend: torch.Tensor
    plain: torch.Tensor
    targets: dict[int, torch.Tensor] = field(default_factory=dict)
    attention_rows: dict[str, torch.Tensor] | None = None


def validate_weights(weights: Sequence[float] | torch.Tensor, n_targets: int) -> list[float]:
    """One non-negative finite weight per target, summing to at most 1 (+1e-6)."""
    if isinstance(weights, torch.Tensor):
        weights = weights.detach().flatten().tolist()
    try:
        items = None if isinstance(weights, (str, bytes)) else list(weights)
    except TypeError:  # a number, a 0-d array
        items = None
    if items is None:
        raise TypeError(f"weights must be a list with one weight per target, got {type(weights).__name__} "
                        f"{weights!r}; for one target write [{weights!r}]")
    nested = [w for w in items if isinstance(w, (str, bytes)) or hasattr(w, "__len__")]
    if nested:
        raise ValueError(f"weights must be a flat list of numbers, one per target, got {weights!r} (holding "
                         f"{nested[0]!r}); e.g. [0.5, 0.5]")
    try:
        weights = [float(w) for w in items]
    except (TypeError, ValueError) as exc:
        raise TypeError(f"weights must be numbers, got {items!r} ({exc})") from exc
    if len(weights) != n_targets:
        raise ValueError(f"got {len(weights)} weights {weights} for {n_targets} targets; give one weight per target")
    bad = [w for w in weights if not (w >= 0.0 and w != float("inf"))]
    if bad:
        raise ValueError(f"blend weights must be finite and non-negative, got {weights} (bad: {bad})")
    total = sum(weights)
    if total > 1.0 + WEIGHT_SUM_TOLERANCE:
        raise ValueError(
            f"blend weights {weights} sum to {total:.6g} > 1: the blending branch's own share "
            f"1 - sum(w) would be negative. Rescale them to sum to at most 1."
        )
    return weights


def split_weights(weights, n_targets: int, n_images: int) -> tuple[list[float], dict[int, torch.Tensor]]:
    """A guidance call's ``weights``, per target a number or a (B,H,W) / (B,1,H,W) per-pixel map
    in [0,1], as (numbers, {target: (B,H,W) float32 map}). A map that is one value everywhere is
    that number (the scalar rule, bit for bit); a mapped target's number is its map's largest value
    (it runs where that is above 0). Numbers alone are checked by ``validate_weights``; with maps,
    every pixel's total, maps and numbers together, must be at most 1 (+1e-6)."""
    items = None if isinstance(weights, (str, bytes, torch.Tensor)) else weights
    if items is None or not any(isinstance(w, torch.Tensor) and w.ndim >= 2 for w in items):
        return validate_weights(weights, n_targets), {}
    items = list(items)
    if len(items) != n_targets:
        raise ValueError(f"got {len(items)} weights for {n_targets} targets; give one weight or map per target")
    numbers, maps, shape = [], {}, None
    for j, w in enumerate(items):
        if not (isinstance(w, torch.Tensor) and w.ndim >= 2):
            numbers.append(w)
            continue
        m = w[:, 0] if w.ndim == 4 and w.shape[1] == 1 else w
        if m.ndim != 3 or m.shape[0] != n_images or (shape is not None and m.shape != shape):
            expected = f"(B={n_images}, H, W)" if shape is None else f"{tuple(shape)}, the other maps' shape"
            raise ValueError(f"weight map of target {j} has shape {tuple(w.shape)}; expected {expected}")
        shape, lo, hi = m.shape, float(m.min()), float(m.max())
        if not 0.0 <= lo <= hi <= 1.0:  # NaN fails too
            raise ValueError(f"weight map of target {j} has values in [{lo}, {hi}]; maps hold weights in [0, 1]")
        numbers.append(0.0 if lo < hi else hi)
        if lo < hi:
            maps[j] = m.float()
    numbers = validate_weights(numbers, n_targets)
    if maps:
        total = sum(maps.values()) + sum(numbers)
        if float(total.max()) > 1.0 + WEIGHT_SUM_TOLERANCE:
            raise ValueError(f"blend weights sum to {float(total.max()):.6g} > 1 at some pixel (maps of targets "
                             f"{sorted(maps)}): the blending branch's own share would be negative there; keep "
                             f"every pixel's total at most 1")
        for j, m in maps.items():
            numbers[j] = float(m.max())
    return numbers, maps


def cfg_weights(numbers: Sequence[float], maps: dict[int, torch.Tensor]) -> list[float]:
    """What ``resolve_cfg`` reads for weights with maps (split_weights), one per target: with one
    target its map's least value (one target below 1 anywhere self-blends, and the modified CFG
    keeps the gradient of its zero-weight pixels at zero), with several their largest values (all
    0 is the source corner). The formula stays one per call: CFG is not chosen per pixel."""
    if len(numbers) == 1 and 0 in maps:
        return [float(maps[0].min())]
    return list(numbers)


class BlendedScoreDistillation:
    """SDS and BSD guidance over a :class:`Denoiser`.

    ``bsd(images, targets, weights)`` -> :class:`GuidanceOutput`; ``bsd.sds(images, target)`` is
    plain single-prompt SDS (text and unconditional branches only).
    """

    def __init__(self, denoiser: Denoiser, config: GuidanceConfig | None = None):
        self.denoiser = denoiser
        self.config = config or GuidanceConfig()

    @property
    def guidance_scale(self) -> float:
        s = self.config.guidance_scale
        return self.denoiser.default_guidance_scale if s is None else float(s)

    # ---- timesteps and weighting --------------------------------------------------------------
    def timestep_range(self, step: int | None = None) -> tuple[int, int]:
        """(lo, hi) inclusive integer timesteps at an optimisation step (annealed t_max)."""
        c = self.config
        t_max = c.t_max
        if c.t_max_final is not None and step is not None:
            span = max(1, c.anneal_end - c.anneal_start)
            frac = min(1.0, max(0.0, (step - c.anneal_start) / span))
            t_max = c.t_max + frac * (c.t_max_final - c.t_max)
        return self.denoiser.timestep_bounds(c.t_min, t_max)

    def sample_timestep(self, generator: torch.Generator | None = None, step: int | None = None) -> int:
        lo, hi = self.timestep_range(step)
        device = generator.device if generator is not None else "cpu"
        return int(torch.randint(lo, hi + 1, (1,), generator=generator, device=device))

    def sample_timesteps(self, n: int, generator: torch.Generator | None = None, step: int | None = None):
        """This step's timestep: an int ("per_step", also for None), or a (n,) long tensor, one per
        view ("per_view")."""
        if self.config.timesteps != "per_view":
            return self.sample_timestep(generator, step)
        lo, hi = self.timestep_range(step)
        device = generator.device if generator is not None else "cpu"
        return torch.randint(lo, hi + 1, (n,), generator=generator, device=device).cpu()

    def weight(self, t: int) -> float:
        abar = float(self.denoiser.alphas_cumprod[t])
        if self.config.weighting == "sds":
            return 1.0 - abar
        if self.config.weighting == "uniform":
            return 1.0
        return abar**0.5 * (1.0 - abar)  # fantasia3d, as threestudio

    def _weight_of(self, t, like: torch.Tensor):
        """w(t) as a float, or for a (B,) tensor of timesteps a (B,1,...) tensor shaped for ``like``."""
        if isinstance(t, int):
            return self.weight(t)
        w = torch.tensor([self.weight(int(ti)) for ti in t], dtype=like.dtype, device=like.device)
        return w.reshape(-1, *([1] * (like.ndim - 1)))

    # ---- public steps -------------------------------------------------------------------------
    def __call__(
        self,
        images: torch.Tensor,
        targets: Sequence[str | torch.Tensor],
        weights: Sequence[float] | torch.Tensor,
        *,
        masks: Sequence[torch.Tensor | None] | None = None,
        capture_pixels: torch.Tensor | None = None,
        adapters: Sequence[str | None] | None = None,
        generator: torch.Generator | None = None,
        step: int | None = None,
        binary_masks: bool = False,
        draw: tuple[int | torch.Tensor, torch.Tensor] | None = None,
    ) -> GuidanceOutput:
        """One BSD step.

        images : (B,3,H,W) float in [0,1] (renders; gradients flow back into them).
        targets : per concept a prompt (str) or embeddings (L,D) / (1,L,D) / (B,L,D).
        weights : one per target, >= 0, sum <= 1; or per target a number or a (B,H',W') per-pixel
            map w_j(p) in [0,1] (any resolution; all maps the same), every pixel's total <= 1: each
            pixel is then blended with its own weights (split_weights: what stays per call).
        masks : per target None or a (B,H',W') / (B,1,H',W') cross-attention mask in [0,1].
        capture_pixels : (B,P) long flat indices into the UNet input grid
            (``denoiser.model_resolution``^2), -1 for none; their self-attention rows are returned.
        adapters : per target None or the name of an attached, disabled LoRA adapter (a mesh
            concept) that acts on that target's branch; the blending branch receives it, like a
            text concept, through the blended activations.
        generator : drives t and the noise; step : optimisation step (t_max annealing).
        binary_masks : the masks are binary regions and stay binary at every attention layer
            (``roi.mask_edges="binary"``; AttentionControl).
        draw : (t, noise) from ``draw`` to use instead of drawing them here, when other passes of
            the step (the source LoRA's) must share this call's timestep and noise.
        """
        embeddings = self._target_embeddings(targets, images.shape[0])
        weights, maps = split_weights(weights, len(embeddings), images.shape[0])
        masks = self._validate_masks(masks, len(embeddings), images.shape[0])

        def predict(x_t, t):
            return self._predict(x_t, t, embeddings, weights, masks, capture_pixels, adapters, binary_masks, maps)

        return self._distill(images, predict, generator, step, resolve_cfg(self.config.cfg, cfg_weights(weights, maps)),
                             draw)

    def sds(
        self,
        images: torch.Tensor,
        target: str | torch.Tensor,
        *,
        adapter: str | None = None,
        generator: torch.Generator | None = None,
        step: int | None = None,
        draw: tuple[int | torch.Tensor, torch.Tensor] | None = None,
    ) -> GuidanceOutput:
        """Plain SDS towards one prompt: equal to BSD with weight 1, with one branch less.
        adapter : an attached LoRA adapter acting on the conditional branch only; draw : (t,
        noise) to use (see __call__)."""
        (emb,) = self._target_embeddings([target], images.shape[0])

        def predict(x_t, t):
            null = self.denoiser.encode([""])
            B = len(x_t)
            with torch.no_grad(), _branch_adapters(self.denoiser.unet, [adapter]) as rows:
                if rows is not None:
                    rows.set_rows({adapter: torch.cat([torch.ones(B), torch.zeros(B)])})
                eps = self.denoiser.predict_noise(
                    torch.cat([x_t, x_t]), t if isinstance(t, int) else torch.cat([t, t]),
                    torch.cat([emb.expand(B, -1, -1), null.expand(B, -1, -1)]),
                )
            return BranchPredictions(blend=eps[:B], plain=eps[B:])

        return self._distill(images, predict, generator, step, resolve_cfg(self.config.cfg, [1.0]), draw)

    def draw(self, n_images: int, generator: torch.Generator | None = None,
             step: int | None = None) -> tuple[int | torch.Tensor, torch.Tensor]:
        """(t, noise (n_images,C,h,w) float32): what a guidance call on ``n_images`` renders draws
        from ``generator``, in the same order, for passing as its ``draw=``."""
        r = self.denoiser.model_resolution
        return self._draw((n_images, self.denoiser.unet.config.in_channels, r, r), generator, step)

    def _draw(self, shape, generator, step):
        return self.sample_timesteps(shape[0], generator, step), self.denoiser.draw_noise(shape, generator)

    def _distill(self, images, predict, generator, step, cfg: str, draw=None) -> GuidanceOutput:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B,3,H,W) in [0,1], got shape {tuple(images.shape)}")
        if not torch.isfinite(images).all():
            raise ValueError("images contain NaN or inf; check the renderer / the deformation before guidance")
        den, c = self.denoiser, self.config
        x0 = den.prepare(images)
        t, noise = self._draw(x0.shape, generator, step) if draw is None else draw
        with torch.no_grad():
            x_t, noise = den.noised(x0.detach().float(), t, noise=noise)
            pred = predict(x_t, t)
            difference = pred.blend - pred.plain
            s, w = self.guidance_scale, self._weight_of(t, difference)
            if cfg == "modified":
                grad = (w * s) * difference  # w(t) ((eps + s d) - eps)
            else:
                grad = w * (pred.plain + s * difference - noise)
            finite = torch.isfinite(grad)
            nonfinite = int((~finite).sum())
            if nonfinite:
                message = f"{nonfinite} non-finite entries in the SDS gradient at t={t if isinstance(t, int) else t.tolist()}"
                if c.nonfinite == "raise":
                    raise FloatingPointError(message + " (GuidanceConfig.nonfinite='raise')")
                warnings.warn(message + "; they were set to zero", RuntimeWarning, stacklevel=3)
                grad = torch.where(finite, grad, torch.zeros_like(grad))
            if c.grad_clip is not None:
                grad = grad.clamp(-c.grad_clip, c.grad_clip)
        B = x0.shape[0]
        # value 0.5 |g|^2 / B and gradient g / B, like the official 0.5 |x0 - (x0 - g)|^2 / B, but
        # without its rounding (x0 - (x0 - g) != g in floats; exact zero only when g is)
        linear = (x0.float() * grad).sum() / B
        loss = linear - linear.detach() + 0.5 * (grad**2).sum() / B
        return GuidanceOutput(
            loss=loss, t=t if isinstance(t, int) else t.tolist(), grad_norm=float(grad.norm()), nonfinite=nonfinite,
            attention_rows=pred.attention_rows
        )

    # ---- branches -----------------------------------------------------------------------------
    def predict(
        self,
        x_t: torch.Tensor,
        t: int,
        target_embeddings: Sequence[torch.Tensor],
        weights: Sequence[float],
        *,
        masks: Sequence[torch.Tensor | None] | None = None,
        capture_pixels: torch.Tensor | None = None,
        adapters: Sequence[str | None] | None = None,
        binary_masks: bool = False,
    ) -> BranchPredictions:
        """Run the branches on x_t (B,C,h,w) at timestep t (an int, or (B,) one per image) under no_grad.

        target_embeddings : per target (1,L,D) or (B,L,D).  Targets with weight 0 are not run
        (they contribute nothing) unless their self-attention is captured; with all weights 0
        the blending branch equals the plain branch and is not run either.
        adapters : per target None or an attached LoRA adapter's name; binary_masks : see __call__;
        weights : numbers, or per-pixel maps as in __call__.
        """
        weights, maps = split_weights(weights, len(target_embeddings), x_t.shape[0])
        masks = self._validate_masks(masks, len(target_embeddings), x_t.shape[0])
        return self._predict(x_t, t, target_embeddings, weights, masks, capture_pixels, adapters, binary_masks, maps)

    def _predict(self, x_t, t, target_embeddings, weights, masks, capture_pixels, adapters,
                 binary_masks: bool = False, maps: dict[int, torch.Tensor] | None = None) -> BranchPredictions:
        """predict() on inputs already checked (weights, masks) at the public boundary; maps :
        {target: (B,H,W)} per-pixel weights (split_weights), weights then their largest values."""
        den, c = self.denoiser, self.config
        B = x_t.shape[0]
        adapters = list(adapters) if adapters is not None else [None] * len(target_embeddings)
        if len(adapters) != len(target_embeddings):
            raise ValueError(f"got {len(adapters)} adapters for {len(target_embeddings)} targets; give one (or None) per target")
        blend_weights = {j: w for j, w in enumerate(weights) if w > 0}
        capture = self._capture_branch(bool(blend_weights), len(target_embeddings))
        run_targets = sorted(set(blend_weights) | ({capture[1]} if capture[0] == "target" else set()))
        branches = [("target", j) for j in run_targets]
        if blend_weights:
            branches.append(("blend", -1))
        branches.append(("plain", -1))
        null = den.encode([""])
        embeddings = {("target", j): target_embeddings[j] for j in run_targets}
        embeddings[("blend", -1)] = embeddings[("plain", -1)] = null
        control = AttentionControl(
            n_images=B,
            weights=blend_weights,
            masks={j: m.to(den.device) for j, m in enumerate(masks) if m is not None and j in run_targets},
            pixel_weights={j: m.to(den.device) for j, m in (maps or {}).items() if j in blend_weights},
            capture_pixels=capture_pixels,
            capture_branch=capture,
            blend_layers=c.blend_layers,
            mask_layers=c.mask_layers,
            capture_layers=c.capture_layers,
            blend_exclude=() if c.blend_text_embedding else (TEXT_EMBEDDING_LAYER,),
            attention_slice=den.attention_slice,
            binary_masks=binary_masks,
        )
        calls = _plan_calls(branches, B, c.max_batch)
        outputs = {b: [None] * B for b in branches}
        with torch.no_grad(), controlled_attention(den.unet, control), _branch_adapters(den.unet, adapters) as rows:
            for segments in calls:
                xs = torch.cat([x_t[s.start : s.stop] for s in segments])
                emb = torch.cat([embeddings[(s.role, s.target)].expand(B, -1, -1)[s.start : s.stop] for s in segments])
                if rows is not None:
                    rows.set_rows(_adapter_rows(segments, adapters))
                ts = t if isinstance(t, int) else torch.cat([t[s.start : s.stop] for s in segments])
                with control.call(segments, x_t.shape[-2:], persist=len(calls) > 1):
                    eps = den.predict_noise(xs, ts, emb)
                for s in segments:
                    for i in range(s.size):
                        outputs[(s.role, s.target)][s.start + i] = eps[s.row + i]
        control.finish()
        stacked = {b: torch.stack(v) for b, v in outputs.items()}
        plain = stacked[("plain", -1)]
        return BranchPredictions(
            blend=stacked.get(("blend", -1), plain),
            plain=plain,
            targets={j: stacked[("target", j)] for j in run_targets},
            attention_rows=control.captured if capture_pixels is not None else None,
        )

    def _capture_branch(self, blending: bool, n_targets: int) -> tuple[str, int]:
        b = self.config.capture_branch
        if isinstance(b, int):
            if not 0 <= b < n_targets:
                raise ValueError(f"capture_branch {b} is not a target index (there are {n_targets} targets)")
            return ("target", b)
        if b == "blend" and not blending:
            return ("plain", -1)  # all weights 0: the blending branch is the plain branch
        return (b, -1)

    def _target_embeddings(self, targets, n_images: int) -> list[torch.Tensor]:
        if isinstance(targets, (str, torch.Tensor)) or len(targets) == 0:
            raise ValueError(f"targets must be a non-empty list of prompts or embeddings, got {type(targets).__name__}")
        null = self.denoiser.encode([""])
        out = []
        for j, target in enumerate(targets):
            emb = self.denoiser.encode([target]) if isinstance(target, str) else target
            if emb.ndim == 2:
                emb = emb[None]
            if emb.ndim != 3 or emb.shape[0] not in (1, n_images) or emb.shape[1:] != null.shape[1:]:
                raise ValueError(
                    f"target {j} embeddings have shape {tuple(emb.shape)}; expected (1 or B={n_images}, "
                    f"{null.shape[1]}, {null.shape[2]}) like the null prompt's"
                )
            out.append(emb.to(self.denoiser.device, self.denoiser.dtype))
        return out

    @staticmethod
    def _validate_masks(masks, n_targets: int, n_images: int) -> list[torch.Tensor | None]:
        if masks is None:
            return [None] * n_targets
        if len(masks) != n_targets:
            raise ValueError(f"got {len(masks)} masks for {n_targets} targets; give one (or None) per target")
        out = []
        for j, m in enumerate(masks):
            if m is not None:
                if m.ndim == 4 and m.shape[1] == 1:
                    m = m[:, 0]
                if m.ndim != 3 or m.shape[0] != n_images:
                    raise ValueError(f"mask {j} has shape {tuple(m.shape)}; expected (B={n_images}, H, W)")
                if float(m.min()) < 0.0 or float(m.max()) > 1.0:
                    raise ValueError(f"mask {j} has values in [{float(m.min())}, {float(m.max())}]; expected [0, 1]")
            out.append(m)
        return out


@contextmanager
def _branch_adapters(unet, adapters: Sequence[str | None]):
    names = {a for a in adapters if a is not None}
    if not names:
        yield None
        return
    with RowScaledAdapters(unet, names).installed() as rows:
        yield rows


def _adapter_rows(segments: list[Segment], adapters: Sequence[str | None]) -> dict[str, torch.Tensor]:
    """{adapter: (rows,) scale} for one call: 1 on its own target's rows, 0 elsewhere. The blending
    branch gets the concept through the blended activations alone, as a text concept's does
    (attention.py: they are blended after the output projection)."""
    rows = sum(s.size for s in segments)
    out = {}
    for name in {a for a in adapters if a is not None}:
        scale = torch.zeros(rows)
        for s in segments:
            if s.role == "target" and adapters[s.target] == name:
                scale[s.row : s.row + s.size] = 1.0
        out[name] = scale
    return out


def _plan_calls(branches: list[tuple[str, int]], n_images: int, max_batch: int | None) -> list[list[Segment]]:
    """Split the branch-major rows (every image of branch 0, then branch 1, ...) into UNet calls of
    at most max_batch rows.  Targets come first, so the blending rows of any call find all target
    activations of their images already computed."""
    total = len(branches) * n_images
    size = total if max_batch is None else max_batch
    calls = []
    for lo in range(0, total, size):
        hi = min(total, lo + size)
        segments = []
        for b, (role, j) in enumerate(branches):
            first, last = max(lo, b * n_images), min(hi, (b + 1) * n_images)
            if first < last:
                segments.append(Segment(role, j, first - b * n_images, last - b * n_images, first - lo))
        calls.append(segments)
    return calls
