"""What a denoiser backend provides besides its :class:`~meshup_nb.guidance.Denoiser`: the options
every loader takes (:class:`LoaderOptions`), and its :class:`ModelProfile`, the per-model knowledge
the layers above read (deformation, textual-inversion and LoRA defaults, the training views, a
:class:`TokenizerAdapter` over its tokenizer).

A new backend is a loader ``load(options: LoaderOptions) -> Denoiser`` and a profile, registered
together: ``registry.register_loader("mine", "my_pkg.models:load", profile=MY_PROFILE)``. Without a
profile a model runs with :data:`GENERIC_PROFILE`, and ``load_denoiser`` says so.

It sits below the models and the guidance layer (it imports only ``render.CameraConfig``), so the
bundled models' profiles (models/tiny/profile.py, models/tiny2/profile.py) and the hub models'
(here, chosen by ``guidance.denoiser.load_pretrained``) are written against it.
"""
from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from meshup_nb.render import CameraConfig

__all__ = ["GENERIC_PROFILE", "IF_PROFILE", "PAPER_DEFORM", "SD_PROFILE", "GenericProfileWarning", "HFTokenizerAdapter", "Loader",
           "LoaderOptions", "ModelProfile", "T5TokenizerAdapter", "TokenizerAdapter"]


# ---- the loader's contract --------------------------------------------------------------------
@dataclass(frozen=True)
class LoaderOptions:
    """The one argument of every loader (``registry.load_denoiser`` builds it from its keywords).

    A loader uses what applies to its model and ignores the rest (the bundled models read only
    ``device`` and ``dtype``): ``offload`` keeps modules on the CPU and moves each to ``device``
    while it runs; ``local_files_only``, ``variant`` ("fp16") and ``cache_dir`` are the Hugging Face
    hub's options."""

    device: torch.device = torch.device("cpu")
    dtype: torch.dtype = torch.float32
    offload: bool = False
    local_files_only: bool = True
    variant: str | None = None
    cache_dir: str | os.PathLike | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "device", torch.device(self.device))  # "cuda:0" as well as a device


@runtime_checkable
class Loader(Protocol):
    """``load(options) -> Denoiser``: what ``registry.register_loader`` takes."""

    def __call__(self, options: LoaderOptions): ...


# ---- tokenizers --------------------------------------------------------------------------------
@runtime_checkable
class TokenizerAdapter(Protocol):
    """The operations on a text encoder's tokenizer that learned tokens (tokens.py) and
    cross-attention maps (guidance.crossmaps) need, over any tokenizer. Built from the text encoder
    (``ModelProfile.tokenizer(text_encoder)``; ``Denoiser.tokenizer`` does it).

    reserved : the fixed slots learned tokens must use (the bundled models' ``<conceptK>``), or
        None when :meth:`add_token` grows the vocabulary.
    """

    reserved: tuple[str, ...] | None

    def ids(self, text: str, *, special: bool = True) -> list[int]:
        """The token ids of ``text``: with ``special``, as the text encoder reads them (its own
        normalisation and special tokens, index i = output position i); without, only the text's own."""

    def token_id(self, token: str) -> int:
        """The row of ``token`` in the text encoder's embedding table."""

    def knows(self, token: str) -> bool:
        """Whether ``token`` is in the vocabulary (its own words and added tokens)."""

    def add_token(self, token: str) -> int:
        """Make ``token`` a token of the vocabulary (growing the embedding table when it has no
        spare row) and return its row; ValueError when it cannot be learned (one of the
        tokenizer's own words, or no reserved slot)."""


class HFTokenizerAdapter:
    """A transformers tokenizer (Stable Diffusion's CLIP, and the default of a user's model): new
    tokens are added to it and the text encoder's ``model`` grows its embedding table."""

    reserved = None
    lowercase = False  # the text encoder's own normalisation of a prompt, repeated by ids()

    def __init__(self, text_encoder):
        self.encoder, self.tokenizer = text_encoder, text_encoder.tokenizer

    def ids(self, text: str, *, special: bool = True) -> list[int]:
        if self.lowercase:
            text = text.lower().strip()
        return [int(i) for i in self.tokenizer(text, add_special_tokens=special).input_ids]

    def token_id(self, token: str) -> int:
        return int(self.tokenizer.convert_tokens_to_ids(token))

    def knows(self, token: str) -> bool:
        return token in self.tokenizer.get_vocab()

    def add_token(self, token: str) -> int:
        tok = self.tokenizer
        if not hasattr(tok, "add_tokens"):
            raise TypeError(f"cannot add a token to a tokenizer of type {type(tok).__name__}: it has no add_tokens(); "
                            f"give the model's ModelProfile a tokenizer adapter that can (ModelProfile(tokenizer=...))")
        if self.knows(token) and token not in tok.get_added_vocab():
            raise ValueError(f"{token!r} is a word of the tokenizer's own vocabulary; learning it would change every "
                             f"prompt that uses it. Pick a new token such as '<my-concept>'")
        if not self.knows(token):
            tok.add_tokens([token])
        row = self.token_id(token)
        if row >= self.encoder.embedding.num_embeddings:
            self.encoder.model.resize_token_embeddings(row + 1, mean_resizing=False)
        return row


class T5TokenizerAdapter(HFTokenizerAdapter):
    """DeepFloyd IF's T5 tokenizer: its text encoder lower-cases and strips every prompt
    (guidance.denoiser.T5TextEncoder), so the ids here do too."""

    lowercase = True


# ---- profiles ----------------------------------------------------------------------------------
# the paper's and the official code's settings: the defaults of the hub models, which nobody has
# measured here, and of every setting a profile does not name
PAPER_DEFORM = {
    "lr": 0.0025,  # official code
    "iterations": 2400,  # paper
    "reg_weight": 500.0,  # official: 50000 * mean((J-I)^2) + 100 * sds
    "late_camera_from": 1.0,  # official: one range throughout
    "roi.proximity": 0.0,  # paper: the ROI comes from self-attention alone
    "guidance.timesteps": "per_view",  # official code (one t per view); the paper does not say
    "grad_accum": 2,  # paper: 16 renders per step; official code: 8 views x 2 accumulated steps (memory)
    "roi.reduction": "sum",  # paper: V_R = sum_m P^-1(R_m)
}


class GenericProfileWarning(UserWarning):
    """A model was loaded without a ModelProfile and runs with GENERIC_PROFILE's defaults."""


@dataclass(frozen=True)
class ModelProfile:
    """What the package knows about one model, beside its weights (frozen: ``dataclasses.replace``).

    name : how messages and reports name it ("deepfloyd-if", "tiny2", "generic").
    deform : {dotted DeformConfig path: default} for the settings a DeformConfig leaves ``None``
        (``deform_config.resolve_config``): lr, iterations, reg_weight, grad_accum,
        late_camera_from, guidance.timesteps, roi.proximity, roi.reduction, and
        guidance.guidance_scale where it is not the Denoiser's ``default_guidance_scale``. The
        paths it does not name take the paper's (PAPER_DEFORM). Stored as (path, value) pairs.
    inversion_steps : ``InversionConfig.steps`` when left None.
    lora_iterations, lora_lr : ``LoRAConfig.iterations`` / ``lr`` when left None.
    camera : the views renders for this model come from (its training distribution); None: the
        official MeshUp ranges (``CameraConfig()``).
    late_elevation : a view curriculum: from ``late_camera_from`` x iterations on, views from
        ``camera`` with this elevation range; None: the same views throughout.
    tokenizer : ``tokenizer(text_encoder) -> TokenizerAdapter`` (a class, so the profile pickles
        into spawned workers).
    bundled : whether this is one of the package's bundled models (the bench reads it).
    summary : one line on where its numbers come from.
    """

    name: str
    deform: Mapping[str, Any] | tuple[tuple[str, Any], ...]
    inversion_steps: int
    lora_iterations: int
    lora_lr: float
    camera: CameraConfig | None = None
    late_elevation: tuple[float, float] | None = None
    tokenizer: Callable[[Any], TokenizerAdapter] = HFTokenizerAdapter
    bundled: bool = False
    summary: str = ""

    def __post_init__(self) -> None:
        # pairs, not a dict: the profile stays immutable, comparable and picklable
        object.__setattr__(self, "deform", tuple({**PAPER_DEFORM, **dict(self.deform)}.items()))
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a ModelProfile needs a non-empty name, got {self.name!r}")
        if self.camera is not None and not isinstance(self.camera, CameraConfig):
            raise TypeError(f"ModelProfile {self.name!r}: camera must be a render.CameraConfig or None, "
                            f"got {type(self.camera).__name__}")
        if not callable(self.tokenizer):
            raise TypeError(f"ModelProfile {self.name!r}: tokenizer must be a TokenizerAdapter class, "
                            f"got {self.tokenizer!r}")
        for what, value in (("inversion_steps", self.inversion_steps), ("lora_iterations", self.lora_iterations)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ModelProfile {self.name!r}: {what}={value!r} must be an int >= 1")
        if not self.lora_lr > 0:
            raise ValueError(f"ModelProfile {self.name!r}: lora_lr={self.lora_lr!r} must be > 0")

    @property
    def deform_defaults(self) -> dict[str, Any]:
        return dict(self.deform)

    def camera_config(self) -> CameraConfig:
        return self.camera if self.camera is not None else CameraConfig()


_PAPER = dict(deform=PAPER_DEFORM,
              inversion_steps=3000,  # diffusers textual_inversion README
              lora_iterations=500, lora_lr=1e-4)  # diffusers DreamBooth-LoRA example

IF_PROFILE = ModelProfile("deepfloyd-if", tokenizer=T5TokenizerAdapter, **_PAPER,
                          summary="DeepFloyd IF stage I: the paper's model; its settings and the official code's")
SD_PROFILE = ModelProfile("stable-diffusion", **_PAPER,
                          summary="Stable Diffusion: the paper's settings for IF, not measured on SD here")
GENERIC_PROFILE = ModelProfile(
    "generic", **_PAPER,
    summary="no profile was registered for this model: the paper's settings for IF, the official camera ranges and "
            "a Hugging Face tokenizer, none of them measured on it")
