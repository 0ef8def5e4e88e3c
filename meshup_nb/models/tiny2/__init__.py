"""The second-generation bundled model (in development): latent diffusion at 64 px over a shape
world with attachments.

A small diffusers ``AutoencoderKL`` maps 64x64 renders to a 16x16x4 latent; a diffusers
``UNet2DConditionModel`` with cross-attention at every level denoises the latents, conditioned on
the word-level text encoder of :mod:`meshup_nb.models.tiny`. :func:`make_denoiser` wraps the parts in
the :class:`meshup_nb.guidance.Denoiser` latent path, as Stable Diffusion is wrapped. See
MODEL_CARD.md for the probe training and its measurements. Today's default ``tiny`` is unchanged.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from meshup_nb.models.tiny import TinyModelConfig, alphas_cumprod
from meshup_nb.models.tiny.shapes import MODIFIER_WORDS, OBJECT_WORDS
from meshup_nb.models.tiny.text import FILLER, N_RESERVED, PAD, SUFFIX, TinyTextEncoder, WordTokenizer
from meshup_nb.models.tiny2.shapes import ATTACHMENT_WORDS, PLACE_WORDS

PACKAGE_DIR = Path(__file__).resolve().parent
# words of the attachment phrases: "with a spike on top", "with a bump on the side", "with horns"
PHRASE_WORDS = ("with", "on", "the")


def default_vocabulary() -> list[str]:
    """Today's vocabulary (same order, same reserved tokens) followed by the attachment words, so
    every caption of today's model tokenises to the same ids."""
    today = [PAD, *FILLER, *OBJECT_WORDS, *MODIFIER_WORDS, *(f"<concept{i}>" for i in range(N_RESERVED))]
    return today + [*PHRASE_WORDS, *ATTACHMENT_WORDS, *PLACE_WORDS]


@dataclass
class Tiny2Config:
    resolution: int = 64  # issue 18: 64 px detail
    # Autoencoder: 3 blocks -> 64/4 = 16 px latent with 4 channels (issue 18). One layer per block
    # and no mid-block attention keep the encoder light: SDS backpropagates through it every step.
    vae_block_out_channels: tuple[int, ...] = (32, 64, 64)
    vae_layers_per_block: int = 1
    latent_channels: int = 4  # issue 18 (as Stable Diffusion)
    vae_norm_num_groups: int = 16
    scaling_factor: float = 1.0  # set after the autoencoder is trained: 1 / std of the latents
    unet_block_out_channels: tuple[int, ...] = (64, 128, 192)  # 10.99M parameters: fits the 30 MB budget in fp16
    cross_attention_dim: int = 64  # today's text width
    attention_head_dim: int = 8  # diffusers reads this as the number of heads (as today's model)
    norm_num_groups: int = 8
    text_layers: int = 2
    text_heads: int = 4
    # longest caption: "a tall cube with a spike on the side , a 3d rendering" is 13 tokens
    max_length: int = 16
    vocabulary: list[str] = field(default_factory=default_vocabulary)
    num_train_timesteps: int = 1000
    beta_schedule: str = "squaredcos_cap_v2"  # today's model
    guidance_scale: float = 10.0  # today's model's SDS guidance; to be re-measured
    sample_guidance_scale: float = 1.5  # to be re-measured
    suffix: str = SUFFIX
    # the camera distribution of today's model (the Deformer samples the same)
    elevation: tuple[float, float] = TinyModelConfig.elevation
    azimuth: tuple[float, float] = TinyModelConfig.azimuth
    distance: tuple[float, float] = TinyModelConfig.distance
    fov: tuple[float, float] = TinyModelConfig.fov

    @property
    def latent_resolution(self) -> int:
        return self.resolution // 2 ** (len(self.vae_block_out_channels) - 1)

    @classmethod
    def from_dict(cls, data: dict) -> Tiny2Config:
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        for key, value in known.items():
            if isinstance(value, list) and key != "vocabulary":
                known[key] = tuple(value)
        return cls(**known)

    @classmethod
    def load(cls, path: Path) -> Tiny2Config:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    def camera_config(self):
        from meshup_nb.render import CameraConfig

        return CameraConfig(elevation=self.elevation, azimuth=self.azimuth, distance=self.distance, fov=self.fov)


def build_vae(config: Tiny2Config):
    from diffusers import AutoencoderKL

    n = len(config.vae_block_out_channels)
    return AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * n,
        up_block_types=("UpDecoderBlock2D",) * n,
        block_out_channels=tuple(config.vae_block_out_channels),
        layers_per_block=config.vae_layers_per_block,
        latent_channels=config.latent_channels,
        norm_num_groups=config.vae_norm_num_groups,
        sample_size=config.resolution,
        scaling_factor=config.scaling_factor,
        mid_block_add_attention=False,
    )


def build_unet(config: Tiny2Config):
    from diffusers import UNet2DConditionModel

    n = len(config.unet_block_out_channels)
    return UNet2DConditionModel(
        sample_size=config.latent_resolution,
        in_channels=config.latent_channels,
        out_channels=config.latent_channels,
        block_out_channels=tuple(config.unet_block_out_channels),
        layers_per_block=1,
        # cross- and self-attention at every level (16, 8, 4 px): self-attention at 16x16 is
        # where localisation's maps have the most detail
        down_block_types=("CrossAttnDownBlock2D",) * n,
        up_block_types=("CrossAttnUpBlock2D",) * n,
        cross_attention_dim=config.cross_attention_dim,
        attention_head_dim=config.attention_head_dim,
        norm_num_groups=config.norm_num_groups,
    )


def build_text_encoder(config: Tiny2Config) -> TinyTextEncoder:
    tokenizer = WordTokenizer(config.vocabulary, max_length=config.max_length)
    return TinyTextEncoder(tokenizer, dim=config.cross_attention_dim, layers=config.text_layers, heads=config.text_heads)


def make_denoiser(vae, unet, text_encoder, config: Tiny2Config, device: str | torch.device = "cpu"):
    """A latent :class:`meshup_nb.guidance.Denoiser` over the three parts (all put in eval mode with
    gradients off); ``vae.config.scaling_factor`` must already hold the trained latent scale."""
    from meshup_nb.guidance import Denoiser

    for module in (vae, unet, text_encoder):
        module.to(device).eval().requires_grad_(False)
    return Denoiser(
        unet,
        text_encoder,
        alphas_cumprod(config).to(device),
        resolution=config.resolution,
        vae=vae,
        suffix=config.suffix,
        default_guidance_scale=config.guidance_scale,
        device=device,
        name="tiny2",
        camera=config.camera_config(),
    )


def load_checkpoint_denoiser(path: str | Path, device: str | torch.device = "cpu", ema: bool = True):
    """The Denoiser of a training checkpoint written by ``python -m meshup_nb.models.tiny2.train``
    (EMA weights unless ``ema=False``). Raises ValueError when the checkpoint has no trained UNet yet."""
    state = torch.load(Path(path), map_location="cpu", weights_only=False)
    if state.get("stage") != "unet":
        raise ValueError(
            f"{path} is at stage {state.get('stage')!r}: the autoencoder is still training, so there is "
            f"no UNet to measure yet. Resume training past --vae-steps first."
        )
    config = Tiny2Config.from_dict(state["config"])
    vae, unet, text = build_vae(config), build_unet(config), build_text_encoder(config)
    vae.load_state_dict(state["vae"])
    prefix = "ema_" if ema else ""
    unet.load_state_dict(state[prefix + "unet"])
    text.load_state_dict(state[prefix + "text"])
    den = make_denoiser(vae, unet, text, config, device)
    den.step = int(state["step"])
    return den


__all__ = [
    "Tiny2Config",
    "default_vocabulary",
    "build_vae",
    "build_unet",
    "build_text_encoder",
    "make_denoiser",
    "load_checkpoint_denoiser",
]
