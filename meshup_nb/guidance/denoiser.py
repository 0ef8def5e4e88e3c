"""One interface over a diffusers ``UNet2DConditionModel``, its text encoder and noise schedule.

The same :class:`Denoiser` drives DeepFloyd IF stage I (pixel space, T5, added-KV attention),
Stable Diffusion (latent space through the VAE, CLIP, separate self/cross attention) and the
bundled offline model (pixel space, standard attention).  Everything above this module (BSD,
localisation, textual inversion, LoRA) talks only to a ``Denoiser``.
"""
from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import nn

from meshup_nb.backend import GENERIC_PROFILE, IF_PROFILE, SD_PROFILE, LoaderOptions, ModelProfile
from meshup_nb.prompts import PROMPT_SUFFIX

# name -> Hugging Face model id
MODEL_IDS = {
    "if-xl": "DeepFloyd/IF-I-XL-v1.0",
    "if-l": "DeepFloyd/IF-I-L-v1.0",
    "if-m": "DeepFloyd/IF-I-M-v1.0",
    "sd-1.5": "stable-diffusion-v1-5/stable-diffusion-v1-5",
    # 512 px epsilon-prediction model, as threestudio uses; the 768 px v-model works as a directory
    "sd-2.1": "stabilityai/stable-diffusion-2-1-base",
}
HUB_GUIDANCE_SCALE = 100.0  # paper (supplement, SDS section) and official config for IF
IF_MAX_LENGTH = 77  # diffusers IFPipeline.encode_prompt


class WeightsNotFoundError(FileNotFoundError):
    """The weights of a pretrained model are neither in a local directory nor in the HF cache."""


@runtime_checkable
class TextEncoder(Protocol):
    """What :class:`Denoiser` needs from a text encoder.

    ``__call__(prompts) -> (B,L,D)`` float tensor, computed with the ambient grad mode (textual
    inversion needs gradients through it); ``tokenizer``; ``embedding`` the input token
    ``nn.Embedding`` whose rows textual inversion edits.
    """

    tokenizer: Any
    embedding: nn.Embedding

    def __call__(self, prompts: list[str]) -> torch.Tensor: ...


def _module_device(module: nn.Module) -> torch.device:
    return next(module.parameters()).device


class T5TextEncoder:
    """DeepFloyd IF's text path: lower-case, pad to 77 tokens, T5 encoder with the padding mask.

    As in diffusers' IFPipeline the attention mask is passed to T5 only; the UNet sees all 77
    positions (padding positions included), so the null prompt is 77 mostly-padding embeddings.
    """

    def __init__(self, model: nn.Module, tokenizer: Any, max_length: int = IF_MAX_LENGTH):
        self.model, self.tokenizer, self.max_length = model, tokenizer, max_length

    @property
    def embedding(self) -> nn.Embedding:
        return self.model.get_input_embeddings()

    def __call__(self, prompts: list[str]) -> torch.Tensor:
        # IFPipeline._text_preprocessing with clean_caption=False
        texts = [p.lower().strip() for p in prompts]
        tokens = self.tokenizer(
            texts,
            padding="max_length",
            max_length=self.max_length,
            truncation=True,
            add_special_tokens=True,
            return_attention_mask=True,
            return_tensors="pt",
        )
        device = _module_device(self.model)
        return self.model(
            tokens.input_ids.to(device), attention_mask=tokens.attention_mask.to(device)
        )[0]


class CLIPTextEncoder:
    """Stable Diffusion's text path: pad to the tokenizer's max length, last hidden state."""

    def __init__(self, model: nn.Module, tokenizer: Any):
        self.model, self.tokenizer = model, tokenizer

    @property
    def embedding(self) -> nn.Embedding:
        return self.model.get_input_embeddings()

    def __call__(self, prompts: list[str]) -> torch.Tensor:
        tokens = self.tokenizer(
            list(prompts),
            padding="max_length",
            max_length=self.tokenizer.model_max_length,
            truncation=True,
            return_tensors="pt",
        )
        device = _module_device(self.model)
        # StableDiffusionPipeline passes the mask only to encoders configured to use one
        mask = tokens.attention_mask.to(device) if getattr(self.model.config, "use_attention_mask", False) else None
        return self.model(tokens.input_ids.to(device), attention_mask=mask)[0]


class Denoiser:
    """A diffusers UNet with its text encoder, schedule and input space.

    unet : ``UNet2DConditionModel`` (any attention style); eval mode, gradients off.
    text_encoder : a :class:`TextEncoder`.
    alphas_cumprod : (T,) float tensor of the training schedule.
    resolution : side of the square images the model is fed (pixels; for latent models the
        VAE's input size, e.g. 512 for SD 1.5).
    vae : ``AutoencoderKL`` for latent models, ``None`` for pixel models.
    suffix : appended to every non-empty prompt (official MeshUp: ", a 3d rendering").
    default_guidance_scale : CFG scale BSD uses unless told otherwise.
    prediction_type : "epsilon" or "v_prediction" (scheduler config); ``predict_noise`` always
        returns epsilon.
    attention_slice : None, or "auto" to compute attention in slices of half the heads, also
        inside the guidance processors (memory for IF-XL on small GPUs).
    device : where inputs are put; with CPU offload the modules live on the CPU and move there
        on demand.
    profile : the model's :class:`~meshup_nb.backend.ModelProfile` (its defaults, training
        views and tokenizer adapter); None: ``GENERIC_PROFILE``, the paper's settings, measured on
        nothing here (``registry.load_denoiser`` warns when a registered model gets it).
    """

    def __init__(
        self,
        unet: nn.Module,
        text_encoder: TextEncoder,
        alphas_cumprod: torch.Tensor,
        *,
        resolution: int,
        vae: nn.Module | None = None,
        suffix: str = "",
        default_guidance_scale: float = HUB_GUIDANCE_SCALE,
        prediction_type: str = "epsilon",
        attention_slice: str | None = None,
        device: str | torch.device | None = None,
        name: str | None = None,
        profile: ModelProfile | None = None,
    ):
        if prediction_type not in ("epsilon", "v_prediction"):
            raise ValueError(
                f"prediction_type {prediction_type!r} is not supported; use a model trained for "
                f"'epsilon' or 'v_prediction'"
            )
        if alphas_cumprod.ndim != 1:
            raise ValueError(f"alphas_cumprod must be (T,), got shape {tuple(alphas_cumprod.shape)}")
        if attention_slice not in (None, "auto"):
            raise ValueError(f"attention_slice must be None or 'auto', got {attention_slice!r}")
        if profile is not None and not isinstance(profile, ModelProfile):
            raise TypeError(f"profile must be a ModelProfile (meshup_nb.backend) or None, got {type(profile).__name__}")
        self.unet, self.text_encoder, self.vae = unet, text_encoder, vae
        self.device = torch.device(device) if device is not None else _module_device(unet)
        self.alphas_cumprod = alphas_cumprod.to(self.device, torch.float32)
        self.resolution = int(resolution)
        self.suffix = suffix
        self.default_guidance_scale = float(default_guidance_scale)
        self.prediction_type = prediction_type
        self.attention_slice = attention_slice
        self.name = name
        self.profile = profile if profile is not None else GENERIC_PROFILE
        # {token: owner} of the learned tokens claimed on this text encoder (meshup_nb.tokens)
        self.tokens: dict[str, str] = {}
        self._cache: dict[str, torch.Tensor] = {}
        self._cache_key: tuple[int, int] | None = None

    # ---- properties -------------------------------------------------------------------------
    def camera_config(self):
        """The view distribution renders for this model come from: its profile's (the bundled
        models' training cameras), the official MeshUp ranges otherwise."""
        return self.profile.camera_config()

    @property
    def bundled(self) -> str | None:
        """Which bundled model this is ("tiny-v1", "tiny2"), None for hub and user models."""
        return self.profile.name if self.profile.bundled else None

    @property
    def tokenizer(self):
        """The profile's :class:`~meshup_nb.backend.TokenizerAdapter` over the text
        encoder's tokenizer: token ids, the vocabulary, new tokens."""
        return self.profile.tokenizer(self.text_encoder)

    @property
    def dtype(self) -> torch.dtype:
        return self.unet.dtype

    @property
    def num_train_timesteps(self) -> int:
        return int(self.alphas_cumprod.shape[0])

    def timestep_bounds(self, t_min: float, t_max: float) -> tuple[int, int]:
        """(lo, hi) inclusive integer timesteps of the fractions t_min <= t_max of T (rounded,
        within [0, T-1]; hi >= lo): the one rule SDS, textual inversion and LoRA share."""
        T = self.num_train_timesteps
        lo = min(T - 1, int(round(t_min * T)))
        return lo, max(lo, min(T - 1, int(round(t_max * T))))

    @property
    def latent(self) -> bool:
        return self.vae is not None

    @property
    def model_resolution(self) -> int:
        """Side of the UNet's input grid: ``resolution`` for pixel models, latent side otherwise."""
        if self.vae is None:
            return self.resolution
        return self.resolution // self._vae_factor()

    def _vae_factor(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    # ---- text --------------------------------------------------------------------------------
    def prompt_text(self, prompt: str) -> str:
        """The text actually encoded: the suffix goes on every prompt except the null prompt."""
        return prompt + self.suffix if prompt else ""

    def encode(self, prompts: str | Sequence[str]) -> torch.Tensor:
        """(B,L,D) embeddings of ``prompts`` in the UNet's dtype; "" is the null prompt.

        Results are cached by final prompt text; the cache is dropped automatically when the
        encoder's token embedding changes in place (textual inversion), or by ``clear_cache()``.
        """
        if isinstance(prompts, str):
            prompts = [prompts]
        if not prompts or not all(isinstance(p, str) for p in prompts):
            raise TypeError(f"prompts must be a non-empty list of str, got {prompts!r}")
        weight = self.text_encoder.embedding.weight
        key = (id(weight), weight._version)
        if key != self._cache_key:
            self._cache.clear()
            self._cache_key = key
        texts = [self.prompt_text(p) for p in prompts]
        missing = sorted({t for t in texts if t not in self._cache})
        if missing:
            with torch.no_grad():
                out = self.text_encoder(missing)
            for text, emb in zip(missing, out):
                self._cache[text] = emb.detach().to(self.device, self.dtype)
        return torch.stack([self._cache[t] for t in texts])

    def clear_cache(self) -> None:
        self._cache.clear()

    # ---- images ------------------------------------------------------------------------------
    def prepare(self, images: torch.Tensor) -> torch.Tensor:
        """images (B,3,H,W) in [0,1] -> model input x0 (B,C,h,w), differentiable.

        Pixel models: resized to ``resolution`` (bilinear, antialiased) and mapped to [-1,1].
        Latent models: the same, then the VAE posterior mean times ``scaling_factor``.
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B,3,H,W), got shape {tuple(images.shape)}")
        x = images.to(self.device, torch.float32)
        if x.shape[-2:] != (self.resolution, self.resolution):
            x = F.interpolate(
                x, size=(self.resolution, self.resolution), mode="bilinear", align_corners=False, antialias=True
            )
        x = x * 2.0 - 1.0
        if self.vae is None:
            return x
        posterior = self.vae.encode(x.to(self.vae.dtype)).latent_dist
        return posterior.mean.float() * self.vae.config.scaling_factor

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; t an int or (B,) long tensor."""
        abar = self._abar(t, x0)
        return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise

    def draw_noise(self, shape, generator: torch.Generator | None = None) -> torch.Tensor:
        """Standard normal noise of ``shape``, float32 on this model's device. It is drawn on the
        generator's own device, so a CPU generator gives the same numbers whichever device the
        model is on; without a generator, from the global generator of the model's device."""
        device = generator.device if generator is not None else self.device
        return torch.randn(shape, generator=generator, device=device).to(self.device, torch.float32)

    def noised(self, x0: torch.Tensor, t: torch.Tensor | int, generator: torch.Generator | None = None, *,
               noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(x_t, noise): model inputs x0 (B,C,h,w) noised to timestep ``t`` (an int or (B,)), with
        ``noise`` when given (another pass's, to share it) or noise drawn from ``generator``
        (draw_noise); the noise is returned in x0's dtype and device."""
        if noise is None:
            noise = self.draw_noise(x0.shape, generator)
        elif noise.shape != x0.shape:
            raise ValueError(f"noise has shape {tuple(noise.shape)}, but the model inputs have shape {tuple(x0.shape)}; "
                             f"draw it for these renders (BlendedScoreDistillation.draw(len(images)))")
        noise = noise.to(x0)
        return self.add_noise(x0, noise, t), noise

    def _abar(self, t: torch.Tensor | int, like: torch.Tensor) -> torch.Tensor:
        t = torch.as_tensor(t, device=self.device).long().reshape(-1)
        abar = self.alphas_cumprod[t].to(like.device, like.dtype)
        return abar.reshape(-1, *([1] * (like.ndim - 1)))

    def predict_noise(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor | int,
        embeddings: torch.Tensor,
        cross_attention_kwargs: dict | None = None,
    ) -> torch.Tensor:
        """epsilon prediction (B,C,h,w) float32 for x_t (B,C,h,w) at t, given embeddings (B,L,D).

        Learned-variance outputs (IF: 2C channels) are cut to the first C; v-predictions are
        converted to epsilon.  Runs with the ambient grad mode (BSD calls it under no_grad).
        """
        n = x_t.shape[0]
        t = torch.as_tensor(t, device=self.device).long().reshape(-1).expand(n)
        sample = x_t.to(self.device, self.dtype)
        out = self.unet(
            sample,
            t,
            encoder_hidden_states=embeddings.to(self.device, self.dtype),
            cross_attention_kwargs=cross_attention_kwargs,
            return_dict=False,
        )[0].float()
        channels = x_t.shape[1]
        if out.shape[1] == 2 * channels:
            out = out[:, :channels]
        if self.prediction_type == "v_prediction":
            abar = self._abar(t, out)
            out = abar.sqrt() * out + (1.0 - abar).sqrt() * x_t.float()
        return out

    def __repr__(self) -> str:
        space = "latent" if self.latent else "pixel"
        return (
            f"Denoiser({self.name or type(self.unet).__name__}, {space} {self.resolution}px, "
            f"T={self.num_train_timesteps}, {self.dtype}, {self.device}, profile {self.profile.name!r})"
        )


# ---- loaders ----------------------------------------------------------------------------------
def _weights_error(source: str, exc: BaseException) -> WeightsNotFoundError:
    if os.path.isdir(source):
        return WeightsNotFoundError(
            f"the directory {source!r} does not hold a complete diffusers model: {type(exc).__name__}: "
            f"{exc}\nExpected unet/, text_encoder/, tokenizer/, scheduler/ (and vae/ for latent "
            f"models), as written by save_pretrained. To run offline, use the bundled model: "
            f'load_denoiser("tiny").'
        )
    return WeightsNotFoundError(
        f"could not load the weights of {source!r}: {type(exc).__name__}: {exc}\n"
        f"They are neither a local diffusers directory nor in the Hugging Face cache. To fetch "
        f"them, pass local_files_only=False on a machine with network access. DeepFloyd IF "
        f"(DeepFloyd/IF-I-*) is gated: accept its licence on https://huggingface.co/{source} "
        f"and log in with `huggingface-cli login` first. To run offline, use the bundled model: "
        f'load_denoiser("tiny").'
    )


def load_pretrained(source: str | os.PathLike, options: LoaderOptions | None = None) -> Denoiser:
    """A :class:`Denoiser` from a diffusers model (IF: T5 text encoder, ``IF_PROFILE``; SD: CLIP
    and a VAE, ``SD_PROFILE``), a local folder in the diffusers layout or a Hugging Face id;
    ``registry.load_denoiser`` takes names too. Raises :class:`WeightsNotFoundError` naming the
    model when weights are missing."""
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import HFValidationError
    from transformers import AutoConfig, AutoTokenizer, CLIPTextModel, T5EncoderModel

    options = options or LoaderOptions()
    source, device, dtype, variant = os.fspath(source), torch.device(options.device), options.dtype, options.variant
    hub = dict(local_files_only=options.local_files_only, cache_dir=options.cache_dir)
    try:
        if os.path.isdir(source):
            latent = os.path.isdir(os.path.join(source, "vae"))
        else:
            with open(hf_hub_download(source, "model_index.json", **hub)) as f:
                latent = "vae" in json.load(f)
        te_type = AutoConfig.from_pretrained(source, subfolder="text_encoder", **hub).model_type
        encoder_cls = {"t5": T5EncoderModel, "clip_text_model": CLIPTextModel}.get(te_type)
        if encoder_cls is None:
            raise ValueError(
                f"text encoder of type {te_type!r} in {source!r} is not supported; expected a T5 "
                f"(DeepFloyd IF) or CLIP (Stable Diffusion) encoder"
            )
        unet = UNet2DConditionModel.from_pretrained(source, subfolder="unet", torch_dtype=dtype, variant=variant, **hub)
        scheduler = DDPMScheduler.from_config(DDPMScheduler.load_config(source, subfolder="scheduler", **hub))
        try:
            tokenizer = AutoTokenizer.from_pretrained(source, subfolder="tokenizer", **hub)
        except (ImportError, ValueError) as exc:
            raise ImportError(
                f"could not build the tokenizer of {source!r}: {exc}\nDeepFloyd IF's T5 tokenizer is "
                f"a SentencePiece model; install `pip install sentencepiece protobuf` and retry."
            ) from exc
        model = encoder_cls.from_pretrained(source, subfolder="text_encoder", dtype=dtype, variant=variant, **hub)
        vae = (
            AutoencoderKL.from_pretrained(source, subfolder="vae", torch_dtype=dtype, variant=variant, **hub)
            if latent
            else None
        )
    except (OSError, HFValidationError) as exc:
        raise _weights_error(source, exc) from exc

    modules = [m for m in (model, vae, unet) if m is not None]
    for m in modules:
        m.eval().requires_grad_(False)
    if options.offload:
        from accelerate import cpu_offload_with_hook

        hook = None
        for m in modules:  # text encoder, then VAE, then UNet: each call offloads the previous
            _, hook = cpu_offload_with_hook(m, device, prev_module_hook=hook)
    else:
        for m in modules:
            m.to(device)
    t5 = encoder_cls is T5EncoderModel
    text_encoder = T5TextEncoder(model, tokenizer) if t5 else CLIPTextEncoder(model, tokenizer)
    if latent:
        resolution = unet.config.sample_size * 2 ** (len(vae.config.block_out_channels) - 1)
    else:
        resolution = unet.config.sample_size
    return Denoiser(
        unet,
        text_encoder,
        scheduler.alphas_cumprod.float(),
        resolution=resolution,
        vae=vae,
        suffix=PROMPT_SUFFIX,
        default_guidance_scale=HUB_GUIDANCE_SCALE,
        prediction_type=scheduler.config.prediction_type,
        device=device,
        profile=IF_PROFILE if t5 else SD_PROFILE,
    )
