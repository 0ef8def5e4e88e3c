"""Tiny seeded components of both attention styles (diffusers' get_dummy_components way).

IF-style: added-KV attention over [text; image], T5 text encoder, encoder_hid_dim text projection,
attention-pooled text added to the time embedding, learned variance (6 output channels).
SD-style: separate attn1 / attn2, CLIP text encoder; pixel space, or latent with a tiny VAE.
"""
from __future__ import annotations

import torch

from meshup_nb.backend import IF_PROFILE, SD_PROFILE
from meshup_nb.guidance import CLIPTextEncoder, Denoiser, T5TextEncoder

WORDS = ["<pad>", "</s>", "<unk>", "<s>", "a", "dog", "cat", "turtle", "bunny", ",", "3d", "rendering", "red", "blue"]
TEXT_DIM = 12
SUFFIX = ", a 3d rendering"


def make_tokenizer(bos: bool = False, max_length: int = 77):
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    if bos:
        tok.post_processor = processors.TemplateProcessing(
            single="<s> $A </s>", special_tokens=[("<s>", 3), ("</s>", 1)]
        )
    else:
        tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>", model_max_length=max_length
    )


def make_t5():
    from transformers import T5Config, T5EncoderModel

    torch.manual_seed(0)
    config = T5Config(
        vocab_size=len(WORDS), d_model=TEXT_DIM, d_kv=6, d_ff=16, num_layers=1, num_heads=2,
        pad_token_id=0, eos_token_id=1, decoder_start_token_id=0,
    )
    return T5EncoderModel(config).eval().requires_grad_(False)


def make_clip(max_length: int = 8):
    from transformers import CLIPTextConfig, CLIPTextModel

    torch.manual_seed(1)
    config = CLIPTextConfig(
        vocab_size=len(WORDS), hidden_size=TEXT_DIM, intermediate_size=16, num_hidden_layers=1,
        num_attention_heads=2, max_position_embeddings=max_length, pad_token_id=0, bos_token_id=3, eos_token_id=1,
    )
    return CLIPTextModel(config).eval().requires_grad_(False)


def make_if_unet():
    from diffusers import UNet2DConditionModel

    torch.manual_seed(2)
    unet = UNet2DConditionModel(
        sample_size=16, in_channels=3, out_channels=6, layers_per_block=1, block_out_channels=(16, 32),
        down_block_types=("ResnetDownsampleBlock2D", "SimpleCrossAttnDownBlock2D"),
        up_block_types=("SimpleCrossAttnUpBlock2D", "ResnetUpsampleBlock2D"),
        mid_block_type="UNetMidBlock2DSimpleCrossAttn", cross_attention_dim=32, attention_head_dim=8,
        encoder_hid_dim=TEXT_DIM, encoder_hid_dim_type="text_proj", addition_embed_type="text",
        addition_embed_type_num_heads=2, resnet_time_scale_shift="scale_shift", norm_num_groups=8,
        act_fn="gelu", cross_attention_norm="group_norm",
    )
    return unet.eval().requires_grad_(False)


def make_sd_unet(in_channels: int = 3, sample_size: int = 16):
    from diffusers import UNet2DConditionModel

    torch.manual_seed(3)
    unet = UNet2DConditionModel(
        sample_size=sample_size, in_channels=in_channels, out_channels=in_channels, layers_per_block=1,
        block_out_channels=(16, 32), down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=TEXT_DIM,
        attention_head_dim=2, norm_num_groups=8,
    )
    return unet.eval().requires_grad_(False)


def make_vae():
    from diffusers import AutoencoderKL

    torch.manual_seed(4)
    vae = AutoencoderKL(
        in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(8, 16),
        down_block_types=("DownEncoderBlock2D", "DownEncoderBlock2D"),
        up_block_types=("UpDecoderBlock2D", "UpDecoderBlock2D"), norm_num_groups=8, sample_size=16,
    )
    return vae.eval().requires_grad_(False)


def alphas_cumprod():
    from diffusers import DDPMScheduler

    return DDPMScheduler(num_train_timesteps=1000).alphas_cumprod.float()


def if_denoiser() -> Denoiser:
    return Denoiser(
        make_if_unet(), T5TextEncoder(make_t5(), make_tokenizer()), alphas_cumprod(),
        resolution=16, suffix=SUFFIX, default_guidance_scale=100.0, profile=IF_PROFILE,
    )


def sd_denoiser() -> Denoiser:
    return Denoiser(
        make_sd_unet(), CLIPTextEncoder(make_clip(), make_tokenizer(bos=True, max_length=8)), alphas_cumprod(),
        resolution=16, suffix=SUFFIX, default_guidance_scale=7.5, profile=SD_PROFILE,
    )


def sd_latent_denoiser() -> Denoiser:
    return Denoiser(
        make_sd_unet(in_channels=4, sample_size=8), CLIPTextEncoder(make_clip(), make_tokenizer(bos=True, max_length=8)),
        alphas_cumprod(), resolution=16, vae=make_vae(), suffix=SUFFIX, default_guidance_scale=7.5, profile=SD_PROFILE,
    )


def noisy(denoiser: Denoiser, images: torch.Tensor, t: int = 500, seed: int = 6) -> torch.Tensor:
    x0 = denoiser.prepare(images)
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(seed))
    return denoiser.add_noise(x0, noise, t)
