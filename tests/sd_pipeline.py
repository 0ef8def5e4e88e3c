"""A tiny Stable Diffusion pipeline around a meshup_nb SD-style denoiser's own modules, so that
diffusers' loaders (load_textual_inversion, load_lora_weights) act on the same weights."""
from __future__ import annotations

import warnings

from guidance.guidance_components import make_vae


def sd_pipeline(denoiser):
    from diffusers import DDPMScheduler, StableDiffusionPipeline

    with warnings.catch_warnings():  # the tiny UNet's sample_size and scheduler config draw deprecation notes
        warnings.simplefilter("ignore")
        return StableDiffusionPipeline(
            vae=denoiser.vae if denoiser.vae is not None else make_vae(), text_encoder=denoiser.text_encoder.model,
            tokenizer=denoiser.text_encoder.tokenizer, unet=denoiser.unet, scheduler=DDPMScheduler(),
            safety_checker=None, feature_extractor=None, requires_safety_checker=False,
        )
