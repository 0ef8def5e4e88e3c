"""The first-generation bundled model ("tiny-v1"): a small text-conditioned pixel diffusion model of
a shape world, and the shape world, word tokenizer and text encoder the second generation
(:mod:`meshup_nb.models.tiny2`, the default "tiny") builds on.

It exists so that meshup_nb runs with no network and no GPU (laptops, CI). The
architecture is a diffusers ``UNet2DConditionModel`` with standard self/cross attention, so the
same attention processors drive it as Stable Diffusion's UNet. See MODEL_CARD.md for how it was
trained and how well it does.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

from meshup_nb.fileio import atomic_write_text
from meshup_nb.models.tiny.text import (
    SUFFIX,
    TinyTextEncoder,
    WordTokenizer,
    default_vocabulary,
)
from meshup_nb.render import CameraConfig

PACKAGE_DIR = Path(__file__).resolve().parent
WEIGHTS_PATH = PACKAGE_DIR / "tiny.safetensors"
CONFIG_PATH = PACKAGE_DIR / "config.json"


@dataclass
class TinyModelConfig:
    resolution: int = 32  # 32x32 trains in CPU hours (a 2787-step feasibility run here: 40 min)
    block_out_channels: tuple[int, ...] = (32, 64, 128)  # ~4.1 M parameters, 1 layer per block
    cross_attention_dim: int = 64  # word-embedding width of the feasibility run here
    attention_head_dim: int = 8
    norm_num_groups: int = 8
    text_layers: int = 2
    text_heads: int = 4
    max_length: int = 12  # longest caption: "a tall twisted cube, a 3d rendering" is 8 words
    vocabulary: list[str] = field(default_factory=default_vocabulary)
    num_train_timesteps: int = 1000
    beta_schedule: str = "squaredcos_cap_v2"  # cosine schedule, as in the feasibility run here
    # SDS guidance: free-image SDS reached the target at 7.5 and 20, saturated at 50-100 (measured
    # here); 0.81 SDS image consistency (MODEL_CARD.md)
    guidance_scale: float = 10.0
    sample_guidance_scale: float = 1.25  # DDIM sampling guidance: best of bench tiny-model's sweep at 12.5k steps (MODEL_CARD.md)
    suffix: str = SUFFIX
    # The camera distribution the training renders were drawn from; the Deformer uses the same.
    elevation: tuple[float, float] = (0.0, 60.0)  # official MeshUp code
    azimuth: tuple[float, float] = (0.0, 360.0)  # official MeshUp code
    # x bbox half-extent. Official code: distance (2.5, 3.5), fov (30, 90); at 32 px that crops
    # the object at one end and shrinks it to a few pixels at the other, so the range is narrowed.
    distance: tuple[float, float] = (3.0, 4.0)
    fov: tuple[float, float] = (45.0, 60.0)

    @classmethod
    def load(cls, path: Path = CONFIG_PATH) -> TinyModelConfig:
        data = json.loads(Path(path).read_text())
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        for key in ("block_out_channels", "elevation", "azimuth", "distance", "fov"):
            if key in known:
                known[key] = tuple(known[key])
        return cls(**known)

    def camera_config(self):
        """The render CameraConfig of the training distribution (the Deformer samples the same)."""

        return CameraConfig(elevation=self.elevation, azimuth=self.azimuth, distance=self.distance, fov=self.fov)

    def save(self, path: Path = CONFIG_PATH) -> None:
        from dataclasses import asdict

        atomic_write_text(path, json.dumps(asdict(self), indent=2) + "\n")


def build_unet(config: TinyModelConfig):
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel(
        sample_size=config.resolution,
        in_channels=3,
        out_channels=3,
        block_out_channels=tuple(config.block_out_channels),
        layers_per_block=1,
        # cross-attention only at 16x16 and 8x8: those layers give localisation its maps
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=config.cross_attention_dim,
        attention_head_dim=config.attention_head_dim,
        norm_num_groups=config.norm_num_groups,
    )


def build_text_encoder(config: TinyModelConfig) -> TinyTextEncoder:
    tokenizer = WordTokenizer(config.vocabulary, max_length=config.max_length)
    return TinyTextEncoder(
        tokenizer, dim=config.cross_attention_dim, layers=config.text_layers, heads=config.text_heads
    )


def alphas_cumprod(config: TinyModelConfig) -> torch.Tensor:
    """(T,) float32 cumulative product of alphas of the training noise schedule."""
    from diffusers import DDPMScheduler

    scheduler = DDPMScheduler(num_train_timesteps=config.num_train_timesteps, beta_schedule=config.beta_schedule)
    return scheduler.alphas_cumprod.clone().float()


def read_weights(path: Path) -> dict[str, torch.Tensor]:
    """Load a safetensors file, turning a corrupt or truncated file into a clear error."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"first-generation model weights not found at {path}. The wheel ships only the default "
            f"model's weights; these are in the source repository (an editable install of a clone, "
            f"`pip install -e .`, has them), or retrain them with `python -m meshup_nb.models.tiny.train`."
        )
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(
            f"the weights file {path} is corrupt or truncated ({exc}). Reinstall meshup_nb, or "
            f"retrain with `python -m meshup_nb.models.tiny.train`."
        ) from exc


def load_components(
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    weights: str | Path | None = None,
    config: TinyModelConfig | None = None,
) -> dict:
    """The first-generation model's parts for ``meshup_nb.guidance.load_denoiser("tiny-v1")``.

    Returns dict(unet, text_encoder, alphas_cumprod (T,), resolution, guidance_scale, suffix,
    camera (render.CameraConfig), config); both modules are in eval mode with gradients off.
    """
    config = config or TinyModelConfig.load()
    state = read_weights(Path(weights) if weights is not None else WEIGHTS_PATH)
    unet, text_encoder = build_unet(config), build_text_encoder(config)
    for prefix, module in (("unet.", unet), ("text_encoder.", text_encoder)):
        part = {k[len(prefix):]: v.float() for k, v in state.items() if k.startswith(prefix)}
        missing, unexpected = module.load_state_dict(part, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"weights file does not match the bundled model's architecture: "
                f"{len(missing)} missing keys (e.g. {missing[:3]}), {len(unexpected)} unexpected "
                f"(e.g. {unexpected[:3]}). Was it written by another version of meshup_nb?"
            )
    for module in (unet, text_encoder):
        module.to(device=device).eval().requires_grad_(False)
        if dtype != torch.float32:
            # torch's own cast: diffusers' ModelMixin.to warns about "modules to keep in float32"
            # on every cast, and these models have none
            torch.nn.Module.to(module, dtype=dtype)
    return dict(
        unet=unet,
        text_encoder=text_encoder,
        alphas_cumprod=alphas_cumprod(config).to(device),
        resolution=config.resolution,
        guidance_scale=config.guidance_scale,
        suffix=config.suffix,
        camera=config.camera_config(),
        config=config,
    )


__all__ = [
    "TinyModelConfig",
    "WordTokenizer",
    "TinyTextEncoder",
    "build_unet",
    "build_text_encoder",
    "alphas_cumprod",
    "load_components",
    "WEIGHTS_PATH",
]
