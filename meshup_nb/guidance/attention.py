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

Processors are installed with ``unet.set_attn_processor`` inside :func:`controlled_attention`, which
always puts the original processor objects back, even when the body raises.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from fnmatch import fnmatch

import torch
import torch.nn.functional as F
from torch import nn

BRANCH_ROLES = ("target", "blend", "plain")
TEXT_EMBEDDING_LAYER = "add_embedding"  # name used for IF's attention-pooled text embedding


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


def attention_layers(unet: nn.Module) -> dict[str, str]:
    """Attention layers of a diffusers UNet: name (processor key without ".processor") -> kind.

    kind : "self" (SD ``attn1``), "cross" (SD ``attn2``, or added-KV with only text keys) or
    "joint" (IF's added-KV attention over ``[text; image]``).
    """
    modules = dict(unet.named_modules())
    kinds = {}
    for key in unet.attn_processors:
        name = key.removesuffix(".processor")
        attn = modules[name]
        if getattr(attn, "added_kv_proj_dim", None) is not None:
            kinds[name] = "cross" if attn.only_cross_attention else "joint"
        else:
            kinds[name] = "cross" if attn.is_cross_attention else "self"
    return kinds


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
    capture_pixels : (B,P) long flat indices into the UNet input grid (H,W); -1 gives a zero row.
    capture_branch : ("plain" | "blend" | "target", index) of the branch whose rows are captured.
    blend_layers, mask_layers, capture_layers : fnmatch patterns of layer names; None = all layers
        of a kind that supports the operation.
    blend_text_embedding : blend IF's attention-pooled text embedding (added to the time
        embedding) like an attention layer, so that w = 1 reproduces the target branch exactly.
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
        capture_pixels: torch.Tensor | None = None,
        capture_branch: tuple[str, int] = ("plain", -1),
        blend_layers: Sequence[str] | None = None,
        mask_layers: Sequence[str] | None = None,
        capture_layers: Sequence[str] | None = None,
        blend_text_embedding: bool = True,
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
        self.binary_masks = bool(binary_masks)
        self.capture_pixels = capture_pixels
        self.capture_branch = capture_branch
        self.blend_layers, self.mask_layers, self.capture_layers = blend_layers, mask_layers, capture_layers
        self.blend_text_embedding = blend_text_embedding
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
        """(blend, mask, capture) for a layer."""
        blend = bool(self.weights) and _selected(name, self.blend_layers)
        mask = bool(self.masks) and kind in ("cross", "joint") and _selected(name, self.mask_layers)
        capture = self.capture_pixels is not None and kind in ("self", "joint") and _selected(name, self.capture_layers)
        return blend, mask, capture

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
    def blend(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """x (N,...) rows of this call -> rows with the blending branch's rows blended."""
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
        for s in segments:
            if s.role != "blend":
                continue
            acc = self._own_share * x[s.row : s.row + s.size]
            for j, w in self.weights.items():
                acc = acc + w * self._target_rows(name, x, j, s.start, s.stop)
            pieces += [x[last : s.row], acc]
            last = s.row + s.size
        if not pieces:
            return x
        pieces.append(x[last:])
        return torch.cat(pieces)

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
            m = self.masks[j].float()[:, None]
            if hw[0] <= m.shape[-2] and hw[1] <= m.shape[-1]:
                m = _pool_binary(m, hw) if self.binary_masks else F.adaptive_avg_pool2d(m, hw)
            else:
                m = F.interpolate(m, size=hw, mode="nearest")
            self._mask_cache[key] = m.reshape(m.shape[0], -1)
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


class ControlledAttnProcessor:
    """Processor with diffusers' ``AttnProcessor2_0`` (SD-style) or ``AttnAddedKVProcessor2_0``
    (IF) semantics that also blends / masks / captures as its :class:`AttentionControl` says.

    Attention runs in the stock (B, heads, L, d) layout through the fused
    ``scaled_dot_product_attention``, as the stock processors do: torch 2.13's CPU kernel is 3-8x
    slower per row on the (B*heads, L, d) layout of ``head_to_batch_dim`` (measured here at the
    bundled model's sizes).  Masks and captures touch only the rows (and, for captures, the
    query pixels) they concern, so a layer or a call without them costs what the stock one does.
    Outside ``control.call(...)`` it computes plain attention.
    """

    def __init__(self, control: AttentionControl, name: str, kind: str, added_kv: bool):
        self.control, self.name, self.kind, self.added_kv = control, name, kind, added_kv
        self.do_blend, self.do_mask, self.do_capture = control.roles(name, kind)

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kwargs):
        if self.added_kv:
            return self._added_kv(attn, hidden_states, encoder_hidden_states, attention_mask)
        return self._standard(attn, hidden_states, encoder_hidden_states, attention_mask, temb)

    # AttnProcessor2_0 semantics (diffusers 0.43)
    def _standard(self, attn, hidden_states, encoder_hidden_states, attention_mask, temb):
        residual = hidden_states
        if attn.spatial_norm is not None:
            hidden_states = attn.spatial_norm(hidden_states, temb)
        input_ndim = hidden_states.ndim
        if input_ndim == 4:
            batch_size, channel, height, width = hidden_states.shape
            hidden_states = hidden_states.view(batch_size, channel, height * width).transpose(1, 2)
        batch_size, sequence_length, _ = (
            hidden_states.shape if encoder_hidden_states is None else encoder_hidden_states.shape
        )
        if attention_mask is not None:
            attention_mask = attn.prepare_attention_mask(attention_mask, sequence_length, batch_size)
            attention_mask = attention_mask.view(batch_size, attn.heads, -1, attention_mask.shape[-1])
        if attn.group_norm is not None:
            hidden_states = attn.group_norm(hidden_states.transpose(1, 2)).transpose(1, 2)
        query = attn.to_q(hidden_states)
        text_keys = encoder_hidden_states is not None
        if encoder_hidden_states is None:
            encoder_hidden_states = hidden_states
        elif attn.norm_cross:
            encoder_hidden_states = attn.norm_encoder_hidden_states(encoder_hidden_states)
        key, value = attn.to_k(encoder_hidden_states), attn.to_v(encoder_hidden_states)
        head_dim = key.shape[-1] // attn.heads
        query, key, value = (x.view(batch_size, -1, attn.heads, head_dim).transpose(1, 2) for x in (query, key, value))
        if attn.norm_q is not None:
            query = attn.norm_q(query)
        if attn.norm_k is not None:
            key = attn.norm_k(key)
        n_text = key.shape[2] if text_keys else 0
        phi = self._attend(attn, query, key, value, attention_mask, n_text=n_text, joint=False)
        phi = phi.transpose(1, 2).reshape(batch_size, -1, attn.heads * head_dim).to(query.dtype)
        hidden_states = self._project(attn, phi)
        if input_ndim == 4:
            hidden_states = hidden_states.transpose(-1, -2).reshape(batch_size, channel, height, width)
        if attn.residual_connection:
            hidden_states = hidden_states + residual
        return hidden_states / attn.rescale_output_factor

    # AttnAddedKVProcessor2_0 semantics (diffusers 0.43): keys/values = [text; image]
    def _added_kv(self, attn, hidden_states, encoder_hidden_states, attention_mask):
        residual = hidden_states
        hidden_states = hidden_states.view(hidden_states.shape[0], hidden_states.shape[1], -1).transpose(1, 2)
        batch_size, sequence_length, _ = hidden_states.shape
        attention_mask = attn.prepare_attention_mask(attention_mask, sequence_length, batch_size, out_dim=4)
        if encoder_hidden_states is None:
            encoder_hidden_states = hidden_states
        elif attn.norm_cross:
            encoder_hidden_states = attn.norm_encoder_hidden_states(encoder_hidden_states)
        hidden_states = attn.group_norm(hidden_states.transpose(1, 2)).transpose(1, 2)
        query = attn.head_to_batch_dim(attn.to_q(hidden_states), out_dim=4)
        text_key = attn.head_to_batch_dim(attn.add_k_proj(encoder_hidden_states), out_dim=4)
        text_value = attn.head_to_batch_dim(attn.add_v_proj(encoder_hidden_states), out_dim=4)
        n_text = text_key.shape[2]
        if not attn.only_cross_attention:
            key = torch.cat([text_key, attn.head_to_batch_dim(attn.to_k(hidden_states), out_dim=4)], dim=2)
            value = torch.cat([text_value, attn.head_to_batch_dim(attn.to_v(hidden_states), out_dim=4)], dim=2)
        else:
            key, value = text_key, text_value
        phi = self._attend(
            attn, query, key, value, attention_mask, n_text=n_text, joint=not attn.only_cross_attention
        )
        phi = phi.transpose(1, 2).reshape(batch_size, -1, residual.shape[1])
        hidden_states = self._project(attn, phi)
        hidden_states = hidden_states.transpose(-1, -2).reshape(residual.shape)
        return hidden_states + residual

    def _project(self, attn, phi: torch.Tensor) -> torch.Tensor:
        """The output projection, with the blending branch's rows blended after it (module docstring)."""
        out = attn.to_out[0](phi)
        if self.do_blend and self.control.active:
            out = self.control.blend(self.name, out)
        return attn.to_out[1](out)

    def _attend(self, attn, query, key, value, bias, *, n_text: int, joint: bool) -> torch.Tensor:
        """M V (N,heads,Lq,d) from query (N,heads,Lq,d), key/value (N,heads,Lk,d), with the masks
        of this call applied and its captured rows recorded."""
        control = self.control
        masked, captures = [], []
        if control.active and (self.do_mask or self.do_capture):
            hw = control.layer_grid(self.name, query.shape[2])
            if self.do_mask and n_text > 0:
                masked = control.mask_segments(hw, query.device)
            if self.do_capture:
                captures = control.capture_targets(self.name, hw)
        slice_heads = max(1, attn.heads // 2) if control.attention_slice == "auto" else None
        # the kernel's own default 1/sqrt(d) where attn.scale is that (stock: bit for bit)
        scale = None if attn.scale == query.shape[-1] ** -0.5 else attn.scale
        if masked and joint:
            phi = self._joint_masked(query, key, value, bias, masked, n_text, scale, slice_heads)
        else:
            phi = _sdpa(query, key, value, bias, scale, slice_heads)
            if masked:
                # a separate softmax over text keys only: probabilities times a per-pixel mask,
                # not renormalised, is the read-out times the mask (mask constant along a row)
                pieces, last = [], 0
                for row, stop, m in masked:
                    pieces += [phi[last:row], phi[row:stop] * m[:, None, :, None].to(phi.dtype)]
                    last = stop
                phi = torch.cat(pieces + [phi[last:]])
        for row, image, pix in captures:
            self._capture(attn, query[row], key[row], None if bias is None else bias[row], image, pix, n_text, joint)
        return phi

    @staticmethod
    def _joint_masked(query, key, value, bias, masked, n_text, scale, slice_heads):
        """Added-KV attention where masked rows get log(mask) added to their text logits: the
        text part of the joint softmax times the mask, renormalised (module docstring)."""
        pieces, last = [], 0

        def plain(lo, hi):
            if hi > lo:
                b = None if bias is None else bias[lo:hi]
                pieces.append(_sdpa(query[lo:hi], key[lo:hi], value[lo:hi], b, scale, slice_heads))

        for row, stop, m in masked:
            plain(last, row)
            # log(0) = -inf: a zero mask removes the text keys from the joint softmax
            log_m = torch.log(m).to(query.dtype)[:, None, :, None].expand(-1, 1, -1, n_text)
            text_bias = torch.cat([log_m, log_m.new_zeros(*log_m.shape[:3], key.shape[2] - n_text)], dim=-1)
            b = text_bias if bias is None else text_bias + bias[row:stop]
            pieces.append(_sdpa(query[row:stop], key[row:stop], value[row:stop], b, scale, slice_heads))
            last = stop
        plain(last, query.shape[0])
        return torch.cat(pieces)

    def _capture(self, attn, query, key, bias, image, pix, n_text, joint):
        """Self-attention rows (P, Lk) of one image's pixels pix (P,), averaged over heads; only
        those P queries are scored.  query (heads,Lq,d), key (heads,Lk,d)."""
        index = pix.clamp(min=0).to(query.device)
        q = query[:, index]
        b = None if bias is None else bias.expand(query.shape[0], query.shape[1], key.shape[1])[:, index]
        probs = _attention_probs(attn, q, key, b)
        if joint:
            # the image->image block renormalised: independent of the text logits, so of masks too
            probs = probs[..., n_text:]
            probs = probs / probs.sum(-1, keepdim=True)
        rows = probs.float().sum(0) / attn.heads
        rows[(pix < 0).to(rows.device)] = 0.0
        self.control.add_capture(self.name, image, rows)


def _pool_binary(m: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """(B,1,H,W) binary-region mask -> (B,1,h,w) at a coarser grid, still binary in its region
    (AttentionControl's ``binary_masks``): values of 1 are the region, values below it the outside."""
    inside = (m >= 1.0).to(m.dtype)
    region = F.adaptive_avg_pool2d(inside, hw) >= 0.5
    # where the region wins half a layer pixel or more, the outside values under it do not count
    outside = F.adaptive_avg_pool2d(m * (1.0 - inside), hw) / F.adaptive_avg_pool2d(1.0 - inside, hw).clamp(min=1e-12)
    return torch.where(region, torch.ones_like(outside), outside)


def _sdpa(query, key, value, bias, scale, slice_heads):
    """Fused attention (N,heads,Lq,d); slice_heads: heads per call (attention slicing) or None."""
    if slice_heads is None or slice_heads >= query.shape[1]:
        return F.scaled_dot_product_attention(query, key, value, attn_mask=bias, scale=scale)
    out = []
    for lo in range(0, query.shape[1], slice_heads):
        hi = lo + slice_heads
        b = None if bias is None else (bias if bias.shape[1] == 1 else bias[:, lo:hi])
        out.append(F.scaled_dot_product_attention(query[:, lo:hi], key[:, lo:hi], value[:, lo:hi], attn_mask=b, scale=scale))
    return torch.cat(out, dim=1)


def _attention_probs(attn, query, key, bias):
    """``Attention.get_attention_scores``: query (n,Lq,d), key (n,Lk,d), bias None or (n,Lq,Lk)
    -> probabilities (n,Lq,Lk)."""
    dtype = query.dtype
    if attn.upcast_attention:
        query, key = query.float(), key.float()
    if bias is None:
        base = torch.empty(query.shape[0], query.shape[1], key.shape[1], dtype=query.dtype, device=query.device)
        scores = torch.baddbmm(base, query, key.transpose(-1, -2), beta=0, alpha=attn.scale)
    else:
        scores = torch.baddbmm(bias.to(query.dtype), query, key.transpose(-1, -2), beta=1, alpha=attn.scale)
    if attn.upcast_softmax:
        scores = scores.float()
    return scores.softmax(dim=-1).to(dtype)


@contextmanager
def controlled_attention(unet: nn.Module, control: AttentionControl) -> Iterator[dict[str, str]]:
    """Install :class:`ControlledAttnProcessor` on the layers ``control`` uses; yield their kinds.

    Layers with nothing to do keep their processors.  On exit (also on error) the exact original
    processor objects are set back and the text-embedding hook is removed.
    """
    kinds = attention_layers(unet)
    originals = unet.attn_processors
    modules = dict(unet.named_modules())
    new = {}
    for key, proc in originals.items():
        name = key.removesuffix(".processor")
        if any(control.roles(name, kinds[name])):
            added_kv = getattr(modules[name], "added_kv_proj_dim", None) is not None
            new[key] = ControlledAttnProcessor(control, name, kinds[name], added_kv)
        else:
            new[key] = proc
    handle = None
    # everything installed inside the try: a failing install must not leave the hook behind
    try:
        if (
            control.blend_text_embedding
            and control.weights
            and getattr(unet.config, "addition_embed_type", None) == "text"
        ):
            def hook(module, args, output):
                return control.blend(TEXT_EMBEDDING_LAYER, output) if control.active else output

            handle = unet.add_embedding.register_forward_hook(hook)
        unet.set_attn_processor(dict(new))
        yield kinds
    finally:
        if handle is not None:
            handle.remove()
        unet.set_attn_processor(dict(originals))

