"""Attention processors for Blended Score Distillation, through diffusers' processor protocol.

One UNet call holds several *branches* stacked along the batch: target branches (one per concept),
the blending branch (null prompt) and the plain unconditional branch.  At every selected attention
layer the processors here can

* **blend**: replace the blending branch's activation by
  ``phi_blend <- sum_j w_j phi_j + (1 - sum_j w_j) phi_blend``;
* **mask**: multiply a target branch's cross-attention probabilities by a per-pixel mask;
* **capture**: keep self-attention rows of chosen pixels, averaged over heads.

phi, the activation, is the attention layer's output after its output projection (before the
residual).  The paper's supplement blends ``M V`` before the projection; for text concepts that is
the same thing, because the projection is affine, equal in every branch, and the blend weights sum
to one.  A mesh concept's LoRA changes the projection in its own branch only
(:mod:`meshup_nb.guidance.adapters`), and blending after it is what keeps
``phi_blend = w phi_j + (1 - w) phi_null`` linear in w: before it, the blending branch would need the
adapter at some scale of its own, and any scale but 0 breaks w = 0 (no deformation) while 0 breaks
w = 1 (the target's output).

Masks. Separate cross-attention (SD-style ``attn2``): probabilities are multiplied by the mask and
*not* renormalised (a row over text tokens only would just be undone); a masked pixel gets no text
read-out.  IF's added-KV attention has one softmax over keys ``[text; image]``: the text part is
multiplied by the mask and each row renormalised (done as a log-mask bias on the text logits), so
a fully masked pixel attends to image tokens only, with the plain self-attention softmax.

Capture. SD-style ``attn1`` rows already sum to one.  For added-KV the image->image block of a row
is renormalised to sum to one (its text share removed), so both styles give distributions over
the layer's pixels.

Cost. Every layer runs the fused ``scaled_dot_product_attention`` in the stock (B, heads, L, d)
layout, as diffusers' ``AttnProcessor2_0`` does, and no probabilities are materialised: a
separate cross-attention mask is constant along a probability row, so it multiplies the read-out;
a joint mask is a log-mask bias on the text logits of the masked rows only; a capture scores only
the captured query pixels of the captured branch's rows.  Rows, layers and calls without a mask
or a capture pay nothing for them.

Where. The processors, one class per kind of diffusers attention module, and their registry are
in :mod:`meshup_nb.guidance.attention_variants`.  Besides attention layers, a *blend point*
(:class:`BlendPoint`, registry :data:`BLEND_POINTS`) is any other module whose output is blended by
the same rule and selected by the same ``blend_layers`` patterns, under its own name: IF's
attention-pooled text embedding, added to the time embedding, is the blend point
``"add_embedding"``.  :func:`install_attention` is the one way processors and blend hooks go on a
model (guidance, token maps and recorders alike); it always puts the original processor objects
back and removes its hooks, even when installing or the body raises.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from fnmatch import fnmatch

import torch
import torch.nn.functional as F
from torch import nn

from meshup_nb.guidance.attention_variants import (
    KIND_OPERATIONS,
    AttentionLayer,
    ControlledAttnProcessor,
    Registry,
    attention_layers,
    find_attention_layers,
)

__all__ = [
    "BLEND_POINTS",
    "AttentionControl",
    "BlendPoint",
    "ControlledAttnProcessor",
    "Segment",
    "attention_layers",
    "controlled_attention",
    "install_attention",
]

BRANCH_ROLES = ("target", "blend", "plain")
TEXT_EMBEDDING_LAYER = "add_embedding"  # the blend point of IF's attention-pooled text embedding


@dataclass(frozen=True)
class BlendPoint:
    """A module of the denoiser, besides its attention layers, whose output (N, ...) is blended by
    :meth:`AttentionControl.blend`; ``blend_layers`` selects it by ``name``.

    locate : the model -> its module for this point, or None where the model has none.
    """

    name: str
    locate: Callable[[nn.Module], nn.Module | None]


def _text_embedding(unet: nn.Module) -> nn.Module | None:
    # IF: the attention-pooled text embedding is added to the time embedding, so w = 1 reproduces
    # the target branch only if it is blended too
    if getattr(getattr(unet, "config", None), "addition_embed_type", None) == "text":
        return unet.add_embedding
    return None


BLEND_POINTS: Registry[BlendPoint] = Registry("blend point", [BlendPoint(TEXT_EMBEDDING_LAYER, _text_embedding)])


@dataclass(frozen=True)
class Segment:
    """Rows ``row : row + (stop - start)`` of one UNet call hold images ``start:stop`` of a branch.

    role : "target" | "blend" | "plain"; target : the target's index for role "target", else -1.
    """

    role: str
    target: int
    start: int
    stop: int
    row: int

    @property
    def size(self) -> int:
        return self.stop - self.start


def _selected(name: str, patterns: Sequence[str] | None) -> bool:
    return patterns is None or any(fnmatch(name, p) for p in patterns)


class AttentionControl:
    """State the processors of one UNet share during a guidance step.

    n_images : B, images per branch.
    weights : {target index: w_j} of the targets that blend into the blending branch.
    masks : {target index: (B,H,W) float in [0,1]} cross-attention masks at any resolution; each
        layer gets them resized to its own grid (area average down, nearest up).
    binary_masks : the masks are binary regions (1 inside; outside 0, or the inverse-mask term's
        floor below 1) and stay so at every coarser layer: a layer pixel is inside where at least
        half its area is, else the mean outside value under it (area averaging alone would give
        every coarser layer soft edges).
    pixel_weights : {target index: (B,H,W) float in [0,1]} per-pixel blend weights w_j(p) at any
        resolution, for targets of ``weights`` (their scalar there only says that they blend): each
        attention layer gets them area-averaged to its grid (nearest up, as the masks) and blends
        every pixel by the rule above with its own w_j(p) and 1 - sum_j w_j(p); a blend point, which
        has no pixels (IF's pooled text embedding), uses each view's mean of the map.
    capture_pixels : (B,P) long flat indices into the UNet input grid (H,W); -1 gives a zero row.
    capture_branch : ("plain" | "blend" | "target", index) of the branch whose rows are captured.
    blend_layers, mask_layers, capture_layers : fnmatch patterns of layer names; None = all layers
        of a kind that supports the operation.  blend_layers also selects the blend points by their
        names (:data:`BLEND_POINTS`; IF's pooled text embedding is "add_embedding").
    blend_exclude : fnmatch patterns of layers and blend points never blended, whatever
        blend_layers says; ``("add_embedding",)`` is the official code's IF blending.
    attention_slice : None or "auto" (half the heads per slice).

    After a step, ``captured`` maps layer name -> (B,P,h,w) float32 rows, and ``layer_hw`` the
    grid of every layer that ran.
    """

    def __init__(
        self,
        *,
        n_images: int,
        weights: dict[int, float] | None = None,
        masks: dict[int, torch.Tensor] | None = None,
        pixel_weights: dict[int, torch.Tensor] | None = None,
        capture_pixels: torch.Tensor | None = None,
        capture_branch: tuple[str, int] = ("plain", -1),
        blend_layers: Sequence[str] | None = None,
        mask_layers: Sequence[str] | None = None,
        capture_layers: Sequence[str] | None = None,
        blend_exclude: Sequence[str] = (),
        attention_slice: str | None = None,
        binary_masks: bool = False,
    ):
        if capture_branch[0] not in BRANCH_ROLES:
            raise ValueError(f"capture_branch role must be one of {BRANCH_ROLES}, got {capture_branch!r}")
        if capture_pixels is not None and (capture_pixels.ndim != 2 or capture_pixels.shape[0] != n_images):
            raise ValueError(
                f"capture_pixels must be (B={n_images}, P) long indices, got shape {tuple(capture_pixels.shape)}"
            )
        self.n_images = int(n_images)
        self.weights = {int(j): float(w) for j, w in (weights or {}).items()}
        total = sum(self.weights.values())
        self._own_share = max(0.0, 1.0 - total)
        self.masks = dict(masks or {})
        self.pixel_weights = {int(j): m for j, m in (pixel_weights or {}).items()}
        unknown = sorted(set(self.pixel_weights) - set(self.weights))
        if unknown:
            raise ValueError(f"pixel_weights given for targets {unknown}, which are not blended (weights: "
                             f"{sorted(self.weights)}); give each mapped target a weight above 0")
        self._weight_cache: dict[tuple[int, ...], tuple[torch.Tensor, dict[int, torch.Tensor]]] = {}
        self.binary_masks = bool(binary_masks)
        self.capture_pixels = capture_pixels
        self.capture_branch = capture_branch
        self.blend_layers, self.mask_layers, self.capture_layers = blend_layers, mask_layers, capture_layers
        self.blend_exclude = tuple(blend_exclude)
        self.attention_slice = attention_slice
        self.captured: dict[str, torch.Tensor] = {}
        self.layer_hw: dict[str, tuple[int, int]] = {}
        self._capture_flat: dict[str, torch.Tensor] = {}
        self._store: dict[tuple[str, int], torch.Tensor] = {}
        self._mask_cache: dict[tuple[int, int, int], torch.Tensor] = {}
        self._segments: list[Segment] | None = None
        self._sample_hw: tuple[int, int] | None = None
        self._persist = False

    # ---- what each layer does -----------------------------------------------------------------
    def roles(self, name: str, kind: str) -> tuple[bool, bool, bool]:
        """(blend, mask, capture) for a layer of a kind in KIND_OPERATIONS."""
        ops = KIND_OPERATIONS[kind]
        mask = bool(self.masks) and "mask" in ops and _selected(name, self.mask_layers)
        capture = self.capture_pixels is not None and "capture" in ops and _selected(name, self.capture_layers)
        return "blend" in ops and self.blends(name), mask, capture

    def blends(self, name: str) -> bool:
        """Whether the layer or blend point ``name`` is blended."""
        return (bool(self.weights) and _selected(name, self.blend_layers)
                and not any(fnmatch(name, p) for p in self.blend_exclude))

    # ---- one UNet call ------------------------------------------------------------------------
    @contextmanager
    def call(self, segments: list[Segment], sample_hw: tuple[int, int], persist: bool) -> Iterator[None]:
        """Describe the batch of the UNet call made inside the block.

        persist : the step spans several UNet calls, so target activations are kept for the
        blending rows of a later call (targets always run before the blending branch).
        """
        self._segments, self._sample_hw, self._persist = segments, tuple(sample_hw), persist
        try:
            yield
        finally:
            self._segments = None

    def finish(self) -> None:
        """Turn captured rows into (B,P,h,w) and free the per-step buffers."""
        for name, flat in self._capture_flat.items():
            h, w = self.layer_hw[name]
            self.captured[name] = flat.reshape(*flat.shape[:2], h, w)
        self._capture_flat.clear()
        self._store.clear()
        self._mask_cache.clear()
        self._weight_cache.clear()

    @property
    def active(self) -> bool:
        return self._segments is not None

    def layer_grid(self, name: str, n_tokens: int) -> tuple[int, int]:
        """Grid (h,w) of a layer with n_tokens pixels, from the UNet input grid."""
        if name not in self.layer_hw:
            H, W = self._sample_hw
            scale = 1
            while scale <= max(H, W):
                h, w = math.ceil(H / scale), math.ceil(W / scale)
                if h * w == n_tokens:
                    break
                scale *= 2
            else:
                raise ValueError(f"layer {name} has {n_tokens} tokens, not a downsampling of the {H}x{W} input")
            self.layer_hw[name] = (h, w)
        return self.layer_hw[name]

    # ---- blending -----------------------------------------------------------------------------
    def blend(self, name: str, x: torch.Tensor, spatial: bool = False) -> torch.Tensor:
        """x (N,...) rows of this call -> rows with the blending branch's rows blended.
        spatial : x is (N, h*w, C), the image tokens of an attention layer (per-pixel weights then
        apply pixel by pixel); otherwise x has no pixels (a blend point)."""
        segments = self._segments
        if self._persist:
            for s in segments:
                if s.role == "target" and s.target in self.weights:
                    buf = self._store.get((name, s.target))
                    if buf is None:
                        buf = x.new_empty((self.n_images, *x.shape[1:]))
                        self._store[(name, s.target)] = buf
                    buf[s.start : s.stop] = x[s.row : s.row + s.size]
        pieces, last = [], 0
        own, weights = self._blend_weights(name, x, spatial)
        for s in segments:
            if s.role != "blend":
                continue
            acc = _rows(own, s) * x[s.row : s.row + s.size]
            for j, w in weights.items():
                acc = acc + _rows(w, s) * self._target_rows(name, x, j, s.start, s.stop)
            pieces += [x[last : s.row], acc]
            last = s.row + s.size
        if not pieces:
            return x
        pieces.append(x[last:])
        return torch.cat(pieces)

    def _blend_weights(self, name: str, x: torch.Tensor, spatial: bool):
        """(own share, {target: weight}) for blending x: floats without pixel_weights (the scalar
        rule, bit for bit as before), else tensors (B,L,1) at a layer's grid, or (B,1,...) per-view
        means for a blend point, in x's dtype."""
        if not self.pixel_weights:
            return self._own_share, self.weights
        key = self.layer_grid(name, x.shape[1]) if spatial else (x.ndim,)
        if key not in self._weight_cache:
            shape = (self.n_images, -1, 1) if spatial else (self.n_images, *([1] * (x.ndim - 1)))
            weights = {}
            for j, w in self.weights.items():
                m = self.pixel_weights.get(j)
                if m is None:
                    weights[j] = torch.full((self.n_images, 1, 1) if spatial else shape, w, device=x.device)
                else:
                    m = m.to(x.device).float()
                    weights[j] = (_resize(m, key, binary=False) if spatial else m.mean((-2, -1))).reshape(shape)
            own = (1.0 - sum(weights.values())).clamp(min=0.0)
            self._weight_cache[key] = (own.to(x.dtype), {j: w.to(x.dtype) for j, w in weights.items()})
        return self._weight_cache[key]

    def _target_rows(self, name: str, x: torch.Tensor, j: int, start: int, stop: int) -> torch.Tensor:
        if self._persist:
            return self._store[(name, j)][start:stop]
        for s in self._segments:
            if s.role == "target" and s.target == j and s.start <= start and stop <= s.stop:
                return x[s.row + start - s.start : s.row + stop - s.start]
        raise RuntimeError(f"target {j} images {start}:{stop} are not in this UNet call (layer {name})")

    # ---- masks --------------------------------------------------------------------------------
    def mask_segments(self, hw: tuple[int, int], device) -> list[tuple[int, int, torch.Tensor]]:
        """[(first row, stop row, mask (stop - first, h*w))] of the masked target rows in this
        call, in row order; unmasked rows are not listed (they cost nothing)."""
        out = []
        for s in self._segments:
            if s.role == "target" and s.target in self.masks:
                out.append((s.row, s.row + s.size, self._layer_mask(s.target, hw)[s.start : s.stop].to(device)))
        return sorted(out, key=lambda item: item[0])

    def _layer_mask(self, j: int, hw: tuple[int, int]) -> torch.Tensor:
        key = (j, *hw)
        if key not in self._mask_cache:
            self._mask_cache[key] = _resize(self.masks[j].float(), hw, self.binary_masks)
        return self._mask_cache[key]

    # ---- capture ------------------------------------------------------------------------------
    def capture_targets(self, name: str, hw: tuple[int, int]) -> list[tuple[int, int, torch.Tensor]]:
        """[(row in this call, image index, pixel indices (P,) at the layer grid or -1)]."""
        role, index = self.capture_branch
        H, W = self._sample_hw
        out = []
        for s in self._segments:
            if s.role != role or (role == "target" and s.target != index):
                continue
            if name not in self._capture_flat:
                self._capture_flat[name] = torch.zeros(self.n_images, self.capture_pixels.shape[1], hw[0] * hw[1])
            pix = self.capture_pixels[s.start : s.stop].long().cpu()
            r, c = pix // W, pix % W
            layer_pix = torch.where(pix >= 0, (r * hw[0] // H) * hw[1] + c * hw[1] // W, -1)
            out += [(s.row + i, s.start + i, layer_pix[i]) for i in range(s.size)]
        return out

    def add_capture(self, name: str, image: int, rows: torch.Tensor) -> None:
        """Accumulate rows (P, h*w) (already divided by the number of heads) for one image."""
        self._capture_flat[name][image] += rows.float().cpu()


def _rows(w, s: Segment):
    """A blend weight for the images of segment s: a float as it is, a tensor's rows s.start:s.stop."""
    return w if isinstance(w, float) else w[s.start : s.stop]


def _resize(m: torch.Tensor, hw: tuple[int, int], binary: bool) -> torch.Tensor:
    """(B,H,W) per-pixel map -> (B, h*w) at a layer grid: area average down (binary regions kept
    binary, _pool_binary), nearest up."""
    m = m[:, None]
    if hw[0] <= m.shape[-2] and hw[1] <= m.shape[-1]:
        m = _pool_binary(m, hw) if binary else F.adaptive_avg_pool2d(m, hw)
    else:
        m = F.interpolate(m, size=hw, mode="nearest")
    return m.reshape(m.shape[0], -1)


def _pool_binary(m: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """(B,1,H,W) binary-region mask -> (B,1,h,w) at a coarser grid, still binary in its region
    (AttentionControl's ``binary_masks``): values of 1 are the region, values below it the outside."""
    inside = (m >= 1.0).to(m.dtype)
    region = F.adaptive_avg_pool2d(inside, hw) >= 0.5
    # where the region wins half a layer pixel or more, the outside values under it do not count
    outside = F.adaptive_avg_pool2d(m * (1.0 - inside), hw) / F.adaptive_avg_pool2d(1.0 - inside, hw).clamp(min=1e-12)
    return torch.where(region, torch.ones_like(outside), outside)


@contextmanager
def install_attention(
    unet: nn.Module,
    processor_for: Callable[[AttentionLayer], object | None],
    output_hooks: Sequence[tuple[nn.Module, Callable]] = (),
) -> Iterator[dict[str, str]]:
    """Inside the block, every attention layer of ``unet`` runs ``processor_for(layer)`` (an
    :class:`~meshup_nb.guidance.attention_variants.AttentionLayer`), or keeps its own processor
    where that is None, and each (module, hook) of ``output_hooks`` is a forward hook.  Yields
    {layer name: kind}.  On exit, also when installing or the body raises, the exact original
    processor objects are set back and the hooks removed."""
    layers = find_attention_layers(unet)
    originals = unet.attn_processors
    new = {}
    for layer in layers:
        processor = processor_for(layer)
        new[layer.key] = layer.processor if processor is None else processor
    handles = []
    # everything installed inside the try: a failing install must leave nothing behind
    try:
        for module, hook in output_hooks:
            handles.append(module.register_forward_hook(hook))
        unet.set_attn_processor(new)  # diffusers pops the entries it sets: this dict is spent
        yield {layer.name: layer.kind for layer in layers}
    finally:
        for handle in handles:
            handle.remove()
        unet.set_attn_processor(dict(originals))


@contextmanager
def controlled_attention(unet: nn.Module, control: AttentionControl) -> Iterator[dict[str, str]]:
    """Install each layer's variant (:data:`~meshup_nb.guidance.attention_variants.ATTENTION_VARIANTS`)
    where ``control`` gives the layer something to do, and a blending hook on each selected blend
    point the model has; yield the layers' kinds.  Layers with nothing to do keep their processors.
    On exit (also on error) everything is put back as :func:`install_attention` does."""

    def processor_for(layer: AttentionLayer) -> ControlledAttnProcessor | None:
        if any(control.roles(layer.name, layer.kind)):
            return layer.variant(control, layer.name, layer.kind)
        return None

    hooks = []
    for point in BLEND_POINTS:
        module = point.locate(unet) if control.blends(point.name) else None
        if module is not None:
            hooks.append((module, _blend_hook(control, point.name)))
    with install_attention(unet, processor_for, hooks) as kinds:
        yield kinds


def _blend_hook(control: AttentionControl, name: str) -> Callable:
    def hook(module, args, output):
        return control.blend(name, output) if control.active else output

    return hook
