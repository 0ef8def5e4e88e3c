"""The second-generation bundled model, the default ``load_denoiser("tiny")``: latent diffusion at
64 px over a shape world with attachments; its weights ship in this folder.

A small diffusers ``AutoencoderKL`` maps 64x64 renders to a 16x16x4 latent; a diffusers
``UNet2DConditionModel`` with cross-attention at every level denoises the latents, conditioned on
the word-level text encoder of :mod:`meshup_nb.models.tiny`. :func:`make_denoiser` wraps the parts in
the :class:`meshup_nb.guidance.Denoiser` latent path, as Stable Diffusion is wrapped. See
MODEL_CARD.md for its training and measurements.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from meshup_nb.models.tiny import TinyModelConfig, alphas_cumprod
from meshup_nb.models.tiny.shapes import MODIFIER_WORDS, OBJECT_WORDS
from meshup_nb.models.tiny.text import FILLER, N_RESERVED, PAD, SUFFIX, TinyTextEncoder, WordTokenizer
from meshup_nb.models.tiny2.shapes import ATTACHMENT_WORDS, PLACE_WORDS

PACKAGE_DIR = Path(__file__).resolve().parent
WEIGHTS_NAME = "tiny2.safetensors"
CONFIG_NAME = "config.json"
TRAINING_NAME = "training.json"
WEIGHTS_FORMAT, WEIGHTS_VERSION = "meshup_nb.tiny2", "1"
PARTS = ("vae", "unet", "text_encoder")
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
    # diffusers reads this as the number of heads (as today's model), one int or one per level
    attention_head_dim: int | tuple[int, ...] = 8
    norm_num_groups: int = 8
    text_layers: int = 2
    text_heads: int = 4
    # longest caption: "a tall cube with a spike on the side , a 3d rendering" is 13 tokens
    max_length: int = 16
    vocabulary: list[str] = field(default_factory=default_vocabulary)
    num_train_timesteps: int = 1000
    beta_schedule: str = "squaredcos_cap_v2"  # today's model
    # today's model's SDS guidance; at 10050 steps free-image SDS scored 1.0 with it (MODEL_CARD.md)
    guidance_scale: float = 10.0
    sample_guidance_scale: float = 3.0  # at 10050 steps: sample consistency 1.0, against 0.9375 at 1.5 (MODEL_CARD.md)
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
    from meshup_nb.models.tiny2.profile import TINY2_PROFILE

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
        profile=replace(TINY2_PROFILE, camera=config.camera_config()),
    )


def export_weights(checkpoint: str | Path, folder: str | Path, ema: bool = True) -> dict[str, Path]:
    """Write a training checkpoint's model as the package ships it: ``folder``/tiny2.safetensors
    (every part in float16, EMA weights unless ``ema=False``), config.json and training.json (steps,
    seconds, recent loss). Returns {"weights", "config", "training": path}."""
    from safetensors.torch import save_file

    from meshup_nb.fileio import atomic_path, atomic_write_text

    state = torch.load(Path(checkpoint), map_location="cpu", weights_only=False)
    if state.get("stage") != "unet":
        raise ValueError(f"{checkpoint} is at stage {state.get('stage')!r}: there is no trained UNet to export yet")
    prefix = "ema_" if ema else ""
    sources = {"vae": state["vae"], "unet": state[prefix + "unet"], "text_encoder": state[prefix + "text"]}
    tensors = {f"{part}.{k}": v.to(torch.float16).contiguous() for part, sd in sources.items() for k, v in sd.items()
               if v.is_floating_point()}
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"weights": folder / WEIGHTS_NAME, "config": folder / CONFIG_NAME, "training": folder / TRAINING_NAME}
    with atomic_path(paths["weights"]) as tmp:
        save_file(tensors, str(tmp), metadata={"format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION,
                                               "step": str(state["step"]), "ema": str(ema)})
    atomic_write_text(paths["config"], json.dumps(state["config"], indent=2) + "\n")
    recent = state["losses"]["unet"][-200:]
    training = dict(steps=int(state["step"]), vae_steps=int(state["vae_step"]), ema=ema,
                    seconds={k: round(v, 1) for k, v in state["elapsed"].items()},
                    loss_recent=round(sum(recent) / len(recent), 5) if recent else None,
                    settings={k: v for k, v in state["args"].items() if k not in ("out", "resume", "threads")})
    atomic_write_text(paths["training"], json.dumps(training, indent=2) + "\n")
    return paths


def load_exported_denoiser(folder: str | Path = PACKAGE_DIR, device: str | torch.device = "cpu",
                           dtype: torch.dtype = torch.float32):
    """The latent Denoiser of weights written by :func:`export_weights` (the package's own by
    default), with its parts in ``dtype``. FileNotFoundError / ValueError name a missing, corrupt
    or mismatching file."""
    from meshup_nb.fileio import read_safetensors

    folder = Path(folder)
    tensors, meta = read_safetensors(folder / WEIGHTS_NAME, WEIGHTS_FORMAT, WEIGHTS_VERSION, "tiny2 weights")
    config = Tiny2Config.load(folder / CONFIG_NAME)
    parts = {"vae": build_vae(config), "unet": build_unet(config), "text_encoder": build_text_encoder(config)}
    for part, module in parts.items():
        mine = {k[len(part) + 1:]: v.float() for k, v in tensors.items() if k.startswith(part + ".")}
        own = module.state_dict()
        missing, unexpected = module.load_state_dict(mine, strict=False)
        if [k for k in missing if own[k].is_floating_point()] or unexpected:
            raise ValueError(f"{folder / WEIGHTS_NAME} does not match its config.json's {part}: {len(missing)} missing "
                             f"(e.g. {missing[:3]}), {len(unexpected)} unexpected keys (e.g. {unexpected[:3]})")
        torch.nn.Module.to(module, dtype=dtype)  # without diffusers' "keep in float32" warning (none here)
    den = make_denoiser(parts["vae"], parts["unet"], parts["text_encoder"], config, device)
    den.step = int(meta.get("step", 0))
    return den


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
    "export_weights",
    "load_exported_denoiser",
]
