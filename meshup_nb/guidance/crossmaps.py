"""Cross-attention maps of chosen text tokens: how much each pixel attends to them, per view.

Used for the paper's inverse-mask term (supplement, localisation details): the cross-attention map
of the UNet fine-tuned on the source (the source LoRA's token), masked by ~R'_m and weighted by
w_lora, is added to a low-weight target's cross-attention mask (roi.Localizer.cross_attention_mask).

The maps are read by recorders that wrap the UNet's own processors (attention_variants.AttentionRecorder,
installed by attention.install_attention): each computes the probabilities of its layer once more
(``Attention.get_attention_scores``, on the queries and keys of the layer's attention variant) and
then calls the original processor, so the UNet's output is unchanged and the guidance processors
are not involved.
"""
from __future__ import annotations

from collections.abc import Sequence
from fnmatch import fnmatch

import torch
import torch.nn.functional as F
from torch import nn

from meshup_nb.guidance.attention import install_attention
from meshup_nb.guidance.attention_variants import KIND_OPERATIONS, AttentionLayer, AttentionRecorder
from meshup_nb.guidance.denoiser import Denoiser

__all__ = ["token_positions", "token_attention_maps", "image_chunks", "timesteps_of"]


def token_positions(denoiser: Denoiser, prompt: str, token: str) -> list[int]:
    """Positions of ``token`` among the text encoder's output positions for ``prompt`` (the
    suffix included, as ``Denoiser.encode`` encodes it); ValueError when it is not there."""
    tokenizer = denoiser.tokenizer  # the profile's TokenizerAdapter
    text = denoiser.prompt_text(prompt)
    token_id = tokenizer.token_id(token)
    positions = [i for i, t in enumerate(tokenizer.ids(text)) if t == token_id]
    if not positions:
        raise ValueError(f"token {token!r} is not in the encoding of {text!r}: it cannot give a cross-attention map")
    return positions


def _recording(unet: nn.Module, positions: Sequence[int], layers: Sequence[str] | None, store: list):
    """Inside the block, each selected layer with text keys appends (B, L) to ``store`` per call:
    the attention mass every query pixel gives the tokens at ``positions``, heads averaged."""

    def record(probs: torch.Tensor, n_text: int) -> None:
        store.append(probs[..., list(positions)].float().sum(-1).mean(1))

    def processor_for(layer: AttentionLayer):
        chosen = "mask" in KIND_OPERATIONS[layer.kind] and (layers is None or any(fnmatch(layer.name, p) for p in layers))
        return AttentionRecorder(layer.processor, layer.variant, record) if chosen else None

    return install_attention(unet, processor_for)


def image_chunks(n_images: int, max_batch: int | None) -> list[slice]:
    """Images 0..n_images-1 in UNet calls of at most ``max_batch`` (None: one call), as
    ``GuidanceConfig.max_batch`` splits a guidance call."""
    size = n_images if max_batch is None else max_batch
    if size < 1:
        raise ValueError(f"max_batch must be >= 1 or None, got {max_batch}")
    return [slice(lo, min(n_images, lo + size)) for lo in range(0, n_images, size)]


def timesteps_of(t, chunk: slice):
    """The timesteps of the images in ``chunk``: ``t`` itself for one shared t (an int or a 0-d
    tensor), else its entries there (one per image)."""
    return t if isinstance(t, int) or torch.as_tensor(t).ndim == 0 else t[chunk]


def token_attention_maps(denoiser: Denoiser, x_t: torch.Tensor, t, prompt: str, token: str, *,
                         layers: Sequence[str] | None = None, max_batch: int | None = None) -> torch.Tensor:
    """(B,res,res) in [0,1], res = ``denoiser.model_resolution``: the attention each pixel of x_t
    (B,C,h,w) gives ``token`` of ``prompt`` at timestep ``t`` (int or (B,)), averaged over heads and
    the cross-attention layers (fnmatch ``layers``; None: all), each view divided by its maximum.

    The maximum normalisation is this project's (the paper does not say how the map is scaled):
    each view's largest value is 1, so w_lora bounds the inverse-mask term as in the fallback,
    and only the map's shape counts, not how much of the softmax the token takes. The price: a
    diffuse map stays close to 1 everywhere, and the term then acts almost as the fallback
    (roi.Localizer.cross_attention_mask). Measured on the bundled model with a 40-iteration
    source LoRA of an icosphere: 0.79-1 over the object (median 0.88) at t = 200, 500, 800.

    Runs the UNet as it stands (attach and enable any adapter first), once per ``max_batch``
    images (None: one call for all)."""
    positions = token_positions(denoiser, prompt, token)
    store: list[torch.Tensor] = []
    res = denoiser.model_resolution
    chunks = []  # per UNet call, its layers' maps in the order they ran
    emb = denoiser.encode([prompt])
    with torch.no_grad(), _recording(denoiser.unet, positions, layers, store):
        for chunk in image_chunks(len(x_t), max_batch):
            x = x_t[chunk]
            denoiser.predict_noise(x, timesteps_of(t, chunk), emb.expand(len(x), -1, -1))
            chunks.append(list(store))
            store.clear()
    if not chunks or not chunks[0]:
        raise ValueError(f"no cross-attention layer matched {layers!r}: no map of {token!r} was recorded")
    maps = []
    for m in (torch.cat(per_layer) for per_layer in zip(*chunks)):
        side = int(round(m.shape[-1] ** 0.5))
        if side * side != m.shape[-1]:
            raise ValueError(f"a cross-attention layer has {m.shape[-1]} query pixels, not a square map")
        maps.append(F.interpolate(m.view(-1, 1, side, side), size=(res, res), mode="bilinear", align_corners=False))
    mean = torch.stack(maps).mean(0)[:, 0].clamp(min=0)
    return mean / mean.flatten(1).max(1).values.clamp(min=1e-12)[:, None, None]
