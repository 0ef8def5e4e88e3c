"""The UNet passes localisation runs besides a step's guidance call (``roi.Localizer`` decides when).

Each runs at the step's own timestep and noise (the guidance call's ``draw``: the paper's
branches share them) and under ``torch.no_grad``:

- the 2D-ROI pre-pass: with ``roi.mask_source="2d"`` (the paper's 3D-ROI ablation) the step's own
  R_m mask its guidance call, so their self-attention rows come from a pass before it;
- the source LoRA's self-attention rows of the control pixels (paper: sharper maps than the base
  model's), captured instead of the guidance call's;
- the source LoRA's cross-attention map of its token, for the inverse-mask term.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

from meshup_nb.guidance import AttentionControl, BlendedScoreDistillation, Denoiser, controlled_attention
from meshup_nb.guidance.attention import Segment
from meshup_nb.guidance.crossmaps import image_chunks, timesteps_of, token_attention_maps
from meshup_nb.lora import LoRAAdapter, use_adapters

__all__ = ["LocalizePasses", "source_attention_rows", "source_cross_attention"]


class LocalizePasses:
    """The passes of one run. guidance : its BlendedScoreDistillation; prompts, weights,
    adapters : per concept its prompt, blend weight and LoRA adapter name (a mesh concept) or
    None; source_lora : a LoRAAdapter fitted to the source and attached (lora.attach_adapter), or
    None. ``draw`` below is the step's (t, noise) (BlendedScoreDistillation.draw)."""

    def __init__(self, guidance: BlendedScoreDistillation, prompts: Sequence[str], weights: Sequence[float],
                 adapters: Sequence[str | None], source_lora: LoRAAdapter | None = None):
        self.guidance, self.prompts, self.adapters = guidance, list(prompts), list(adapters)
        self.weights = [float(w) for w in weights]
        self.source_lora = source_lora

    def pre_rows(self, images: torch.Tensor, draw, pixels: torch.Tensor) -> dict[str, torch.Tensor]:
        """Self-attention rows {layer: (B,P,h,w)} of ``pixels`` (B,P) before the masked guidance
        call: the source LoRA's, or else those of the branch ``guidance.capture_branch`` names,
        unmasked (a target: its prompt and adapter, at weight 0; "blend": the blending branch
        with the run's weights; "plain": the null prompt)."""
        if self.source_lora is not None:
            return self.source_rows(images, draw, pixels)
        bsd, (t, noise) = self.guidance, draw
        den = bsd.denoiser
        weights = self.weights if bsd.config.capture_branch == "blend" else [0.0] * len(self.prompts)
        with torch.no_grad():
            x_t, _ = den.noised(den.prepare(images.detach()), t, noise=noise)
            pred = bsd.predict(x_t, t, [den.encode([p]) for p in self.prompts], weights, capture_pixels=pixels,
                               adapters=self.adapters)
        return pred.attention_rows or {}

    def source_rows(self, images: torch.Tensor, draw, pixels: torch.Tensor) -> dict[str, torch.Tensor]:
        """Self-attention rows of ``pixels`` from the source LoRA's UNet (source_attention_rows)."""
        t, noise = draw
        c = self.guidance.config
        return source_attention_rows(self.guidance.denoiser, self.source_lora, images, t, pixels, noise=noise,
                                     capture_layers=c.capture_layers, max_batch=c.max_batch)

    def source_maps(self, images: torch.Tensor, draw) -> torch.Tensor:
        """(B,res,res) the source LoRA's cross-attention map of its token (source_cross_attention)."""
        t, noise = draw
        c = self.guidance.config
        return source_cross_attention(self.guidance.denoiser, self.source_lora, images, t, noise=noise,
                                      layers=c.mask_layers, max_batch=c.max_batch)


def source_attention_rows(denoiser: Denoiser, adapter: LoRAAdapter, images: torch.Tensor, t: int | torch.Tensor,
                          capture_pixels: torch.Tensor, *, generator: torch.Generator | None = None,
                          capture_layers: tuple[str, ...] | None = None, noise: torch.Tensor | None = None,
                          max_batch: int | None = None) -> dict[str, torch.Tensor]:
    """Self-attention rows {layer: (B,P,h,w)} of ``capture_pixels`` (B,P) for renders ``images``
    (B,3,H,W), read from the source-LoRA model conditioned on its token at timestep ``t`` (an int,
    or (B,) one per view). noise : the model inputs' noise (B,C,h,w), e.g. the guidance step's
    (None: drawn from ``generator``); max_batch : images per UNet call (None: all in one)."""
    den = denoiser
    control = AttentionControl(n_images=len(images), capture_pixels=capture_pixels, capture_branch=("target", 0),
                               capture_layers=capture_layers, attention_slice=den.attention_slice)
    with torch.no_grad():
        x_t, _ = den.noised(den.prepare(images.detach()), t, generator, noise=noise)
        emb = den.encode([adapter.prompt])
        with use_adapters(den, [adapter]), controlled_attention(den.unet, control):
            for chunk in image_chunks(len(x_t), max_batch):
                x = x_t[chunk]
                with control.call([Segment("target", 0, chunk.start, chunk.stop, 0)], x_t.shape[-2:], persist=False):
                    den.predict_noise(x, timesteps_of(t, chunk), emb.expand(len(x), -1, -1))
    control.finish()
    return control.captured


def source_cross_attention(denoiser: Denoiser, adapter: LoRAAdapter, images: torch.Tensor, t: int | torch.Tensor, *,
                           generator: torch.Generator | None = None, layers: tuple[str, ...] | None = None,
                           noise: torch.Tensor | None = None, max_batch: int | None = None) -> torch.Tensor:
    """(B,res,res) in [0,1]: the source-LoRA model's cross-attention map of its token for renders
    ``images`` (B,3,H,W) at timestep ``t`` (each view divided by its maximum; see
    guidance.crossmaps.token_attention_maps). noise, max_batch : as source_attention_rows.
    The paper's inverse-mask term adds w_lora x (~R'_m) x this map to a low-weight target's mask."""
    den = denoiser
    with torch.no_grad():
        x_t, _ = den.noised(den.prepare(images.detach()), t, generator, noise=noise)
        with use_adapters(den, [adapter]):
            return token_attention_maps(den, x_t, t, adapter.prompt, adapter.token, layers=layers,
                                        max_batch=max_batch)
