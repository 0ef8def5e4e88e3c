"""The bundled model's architecture, narrowed, with seeded random weights: the same code paths as
the shipped model without its weights, for tests that check mechanics rather than quality."""
import torch

from meshup_nb.guidance import Denoiser
from meshup_nb.models.tiny import TinyModelConfig, alphas_cumprod, build_text_encoder, build_unet
from meshup_nb.models.tiny.profile import TINY_V1_PROFILE


def random_tiny_denoiser(seed: int = 0) -> Denoiser:
    torch.manual_seed(seed)
    config = TinyModelConfig(block_out_channels=(16, 32, 32), norm_num_groups=8)
    unet = build_unet(config).eval().requires_grad_(False)
    text = build_text_encoder(config).eval().requires_grad_(False)
    return Denoiser(unet, text, alphas_cumprod(config), resolution=32, suffix=config.suffix,
                    default_guidance_scale=10.0, name="tiny", profile=TINY_V1_PROFILE)


def random_tiny2_denoiser(seed: int = 0) -> Denoiser:
    """The second-generation (latent, 32 px here) architecture, narrowed, with seeded random weights."""
    from meshup_nb.models.tiny2 import Tiny2Config, build_text_encoder, build_unet, build_vae, make_denoiser

    torch.manual_seed(seed)
    config = Tiny2Config(resolution=32, vae_block_out_channels=(8, 16, 16), vae_norm_num_groups=8,
                         unet_block_out_channels=(16, 32, 32), cross_attention_dim=32)
    return make_denoiser(build_vae(config), build_unet(config), build_text_encoder(config), config)
