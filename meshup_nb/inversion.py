"""Textual inversion: learn a new word of the denoiser's text encoder from a few images.

Gal et al. 2022, as the paper uses it for image targets: a new token's input embedding v (D,) is
optimised with the denoising objective  E_{x0, t, eps} |eps_theta(x_t, t, c(v)) - eps|^2  while the
text encoder and the UNet stay frozen. The learned token then works anywhere a word does
("a <concept0>", blends with text prompts), because the only thing that changes is one row of the
encoder's token-embedding table.

During optimisation v lives in a separate parameter that a forward hook substitutes for the
token's slot in the embedding lookup, so gradients reach v alone and no other row can move; at the
end v is written into its row (which also invalidates the denoiser's prompt cache).

Token slots. The bundled model reserves ``<concept0>`` ... ``<concept15>``; a concept claims the
first free one. T5 (DeepFloyd IF) and CLIP (Stable Diffusion) tokenizers get a new added token and
the embedding table grows by a row when it has no spare one.
"""
from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from meshup_nb.fileio import atomic_path, read_safetensors
from meshup_nb.guidance import Denoiser
from meshup_nb.tokens import (
    ModelMismatchError,
    check_identity,
    claim_token,
    init_vector,
    model_fingerprint,
    release_token,
    token_id,
)

__all__ = [
    "InversionConfig",
    "LearnedEmbedding",
    "LearnedToken",
    "ModelMismatchError",
    "TextualInversion",
    "claim_token",
    "install_embedding",
    "invert_images",
    "load_embedding",
    "model_fingerprint",
    "prepare_images",
    "release_token",
]

FILE_FORMAT = "meshup_nb.embedding"
FILE_VERSION = "2"  # 2: diffusers' {token: (D,)} layout; 1: {"embedding": (D,)}
MIN_IMAGE_SIDE = 8  # here: below this an image carries no shape to learn


@dataclass
class InversionConfig:
    """Settings of one textual inversion."""

    # None: the denoiser's ModelProfile.inversion_steps (bundled models 400, measured; hub models 3000, diffusers README)
    steps: int | None = None
    lr: float = 5e-3  # Adam: Gal et al.'s base rate (2e-2 measured no better on the bundled model)
    batch_size: int = 8  # images per step, drawn with replacement: here
    t_range: tuple[float, float] = (0.02, 0.98)  # x T; the SDS range the token will be used at (official randint(20, 980))
    template: str = "a {}"  # prompt the token is learned in; the denoiser adds its suffix
    init: str | None = None  # start from this word's embedding; None: mean of the table (here)
    flip: float = 0.5  # probability of a horizontal flip: diffusers textual_inversion flip_p
    # random zoom (side fraction kept); off, as diffusers textual_inversion (center crop only). A zoom
    # of (0.85, 1) measured harmful on the bundled model, whose objects' size on screen is a cue:
    # held-out capsule loss 0.0100 with it vs 0.00745 without ("a capsule" itself: 0.00756)
    crop_scale: tuple[float, float] = (1.0, 1.0)
    seed: int = 0

    def __post_init__(self) -> None:
        if "{}" not in self.template:
            raise ValueError(f"template must contain '{{}}' where the token goes, got {self.template!r}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        lo, hi = self.t_range
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"t_range must satisfy 0 <= lo <= hi <= 1, got {self.t_range}")
        lo, hi = self.crop_scale
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError(f"crop_scale must satisfy 0 < lo <= hi <= 1, got {self.crop_scale}")
        if not 0.0 <= self.flip <= 1.0:
            raise ValueError(f"flip is a probability, got {self.flip}")

    def resolved(self, denoiser: Denoiser) -> InversionConfig:
        if self.steps is not None:
            return self
        return replace(self, steps=denoiser.profile.inversion_steps)


# ---- images ------------------------------------------------------------------------------------
def _pil_array(im, where: str) -> np.ndarray:
    """A PIL image of any mode -> (H,W) grey, (H,W,3) RGB or (H,W,4) RGBA, uint8 or float32 in [0,1].

    16- and 32-bit greys ("I;16*", "I", "F") are scaled by their range here: PIL's own conversion to
    RGB clips every value above 255, which turns a 16-bit photo white. An "I" image is read as
    16-bit when any value exceeds 255 (PNG's 16-bit greys), else as 8-bit; floats as [0, 1] or, when
    beyond 1, as [0, 255].
    """
    mode = im.mode
    if mode in ("I", "F") or mode.startswith("I;16"):
        arr = np.asarray(im, dtype=np.float64)
        lo, hi = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
        if mode.startswith("I;16"):
            scale = 65535.0
        elif mode == "I":
            scale = 255.0 if hi <= 255 else 65535.0
        else:
            scale = 1.0 if hi <= 1 else 255.0
        if not np.isfinite(arr).all() or lo < 0 or hi > scale:
            raise ValueError(f"{where}: {mode} image values lie in [{lo:.6g}, {hi:.6g}]; expected 8-bit (0..255), "
                             f"16-bit (0..65535) or float (0..1) greys; save it as an 8- or 16-bit PNG")
        return (arr / scale).astype(np.float32)
    target = "RGBA" if ("A" in im.getbands() or "a" in im.getbands() or "transparency" in im.info) else \
        "L" if mode in ("L", "1") else "RGB"
    try:
        return np.array(im if mode == target else im.convert(target))
    except ValueError as exc:  # a mode PIL cannot convert (e.g. LAB without a colour profile)
        raise ValueError(f"{where}: cannot convert a {mode} image to {target} ({exc}); save it as RGB") from exc


def _read_image_file(path: Path, where: str) -> np.ndarray:
    """The pixels of an image file (see :func:`_pil_array`), with errors that name the file."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return _pil_array(im, where)
    except Image.DecompressionBombError as exc:
        raise ValueError(
            f"{where}: too large to open safely ({exc}). It is resized to the model's resolution anyway: "
            f"downscale the file first (e.g. to 1024 px a side), or, from Python, raise PIL.Image.MAX_IMAGE_PIXELS "
            f"if you trust it") from exc
    except (OSError, SyntaxError) as exc:  # not an image, truncated, unreadable; PIL raises SyntaxError for some
        raise ValueError(f"{where}: cannot read it as an image ({exc}); give PNG, JPEG, WebP or BMP files") from exc


def _one_image(item, where: str) -> torch.Tensor:
    """Any single image -> (C,H,W) float32 in [0,1], C in 1|3|4."""
    if isinstance(item, (str, os.PathLike)):
        path = Path(item)
        if not path.is_file():
            raise FileNotFoundError(f"{where}: no image file there")
        item = _read_image_file(path, where)
    if type(item).__module__.startswith("PIL."):
        item = _pil_array(item, where)
    if isinstance(item, np.ndarray):
        arr = item
        if arr.dtype == np.uint16:  # 16-bit images as numpy reads them
            arr = arr.astype(np.float32) / 65535.0
        if arr.dtype != np.uint8 and not np.issubdtype(arr.dtype, np.floating):
            raise TypeError(f"{where}: unsupported dtype {arr.dtype}; use uint8 (0..255), uint16 (0..65535) or "
                            f"float (0..1)")
        if arr.ndim == 3 and arr.shape[-1] in (1, 3, 4):
            arr = np.moveaxis(arr, -1, 0)  # numpy images are (H,W,C)
        x = torch.from_numpy(np.ascontiguousarray(arr))
    elif isinstance(item, torch.Tensor):
        x = item.detach().cpu()
    else:
        raise TypeError(
            f"{where}: expected an image path, PIL image, numpy array or torch tensor, got {type(item).__name__}"
        )
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3 or x.shape[0] not in (1, 3, 4):
        raise ValueError(
            f"{where}: image has shape {tuple(x.shape)}; expected (H,W), (H,W,C) for numpy or (C,H,W) for "
            f"torch, with C = 1 (grey), 3 (RGB) or 4 (RGBA)"
        )
    if x.numel() == 0:
        raise ValueError(f"{where}: image is empty (shape {tuple(x.shape)})")
    if x.dtype == torch.uint8:
        x = x.float() / 255.0
    elif x.dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
        x = x.float()
        if not torch.isfinite(x).all():
            raise ValueError(f"{where}: image contains NaN or inf")
        if float(x.min()) < 0.0 or float(x.max()) > 1.0:
            raise ValueError(
                f"{where}: float image values lie in [{float(x.min()):.3g}, {float(x.max()):.3g}]; expected "
                f"[0, 1] (divide uint8-range floats by 255)"
            )
    else:
        raise TypeError(f"{where}: unsupported dtype {x.dtype}; use uint8 (0..255) or float (0..1)")
    if min(x.shape[-2:]) < MIN_IMAGE_SIDE:
        raise ValueError(
            f"{where}: image is {x.shape[-2]}x{x.shape[-1]} pixels; need at least "
            f"{MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} to learn a shape from it"
        )
    return x


def prepare_images(images, resolution: int, background: float = 1.0) -> torch.Tensor:
    """Images -> (N,3,R,R) float32 in [0,1], ready for textual inversion or DreamBooth.

    images : a path, PIL image, numpy array ((H,W), (H,W,C) or (N,H,W,C); uint8 or float in [0,1]),
        torch tensor ((C,H,W) or (N,C,H,W)), or a list of these; any size, grey, RGB or RGBA.
    RGBA is composited over ``background`` (white, like the renders); non-square images are padded
    to a square with the background; then resized to ``resolution`` with antialiasing.
    """
    if isinstance(images, (np.ndarray, torch.Tensor)) and images.ndim == 4:
        items = list(images)
    elif isinstance(images, (list, tuple)):
        items = list(images)
    else:
        items = [images]
    if not items:
        raise ValueError("no images given; pass at least one image")
    out = []
    for k, item in enumerate(items):
        where = f"image {k}" + (f" ({item})" if isinstance(item, (str, os.PathLike)) else "")
        x = _one_image(item, where)
        if x.shape[0] == 1:
            x = x.expand(3, -1, -1)
        elif x.shape[0] == 4:
            alpha = x[3:]
            if float(alpha.max()) == 0.0:
                warnings.warn(f"{where} is fully transparent (alpha 0 everywhere), so it is learned as a blank "
                              f"background; check its alpha channel, or drop it", UserWarning, stacklevel=2)
            x = x[:3] * alpha + background * (1.0 - alpha)
        h, w = x.shape[-2:]
        side = max(h, w)
        if h != w:  # pad to a square: a crop could cut the object off
            top, left = (side - h) // 2, (side - w) // 2
            x = F.pad(x, (left, side - w - left, top, side - h - top), value=background)
        if side != resolution:
            x = F.interpolate(x[None], size=(resolution, resolution), mode="bilinear", align_corners=False,
                              antialias=True)[0]
        out.append(x.clamp(0.0, 1.0))
    return torch.stack(out)


# ---- the learned embedding ---------------------------------------------------------------------
class LearnedToken:
    """What a learned concept (an embedding, a LoRA adapter) prompts with: its ``token`` in its
    ``template``."""

    token: str
    template: str

    @property
    def prompt(self) -> str:
        """The prompt the concept is used with, e.g. "a <concept0>"."""
        return self.template.format(self.token)


@dataclass
class LearnedEmbedding(LearnedToken):
    """A textual-inversion result.

    token : the token it is installed as ("<concept0>"); prompt : e.g. "a <concept0>".
    vector : (D,) float32 embedding row.  model / fingerprint : the base model it belongs to.
    losses : per-step training losses.
    """

    token: str
    vector: torch.Tensor
    model: str | None
    fingerprint: str
    name: str = ""
    template: str = "a {}"
    losses: list[float] = field(default_factory=list, repr=False)

    def save(self, path: str | os.PathLike) -> Path:
        """Write a small safetensors file in diffusers' textual-inversion format - one tensor, named
        by the token: {token: (D,)}, which ``StableDiffusionPipeline.load_textual_inversion`` reads -
        with the base model's identity (model, fingerprint), name and template in its metadata."""
        from safetensors.torch import save_file

        path = Path(path)
        meta = dict(format=FILE_FORMAT, version=FILE_VERSION, token=self.token, model=json.dumps(self.model),
                    fingerprint=self.fingerprint, name=self.name, template=self.template)
        with atomic_path(path) as tmp:
            save_file({self.token: self.vector.detach().float().cpu().contiguous()}, str(tmp), metadata=meta)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> LearnedEmbedding:
        """Read a file written by :meth:`save` (not installed anywhere yet: see install_embedding);
        version 1 files (one tensor named "embedding") still load."""
        tensors, meta = read_safetensors(path, FILE_FORMAT, (FILE_VERSION, "1"), "textual-inversion embedding")
        key = "embedding" if meta["version"] == "1" else meta["token"]
        if set(tensors) != {key} or tensors[key].ndim != 1:
            raise ValueError(f"{path} does not hold one (D,) tensor named {key!r}; it is not a meshup_nb embedding file "
                             f"(it holds {sorted(tensors)})")
        return cls(token=meta["token"], vector=tensors[key].float(), model=json.loads(meta["model"]),
                   fingerprint=meta["fingerprint"], name=meta.get("name", ""), template=meta.get("template", "a {}"))


def _write_row(denoiser: Denoiser, token: str, vector: torch.Tensor) -> None:
    weight = denoiser.text_encoder.embedding.weight
    with torch.no_grad():
        weight[token_id(denoiser, token)] = vector.to(weight)  # in place: bumps the version the cache watches
    denoiser.clear_cache()


def install_embedding(denoiser: Denoiser, embedding: LearnedEmbedding) -> LearnedEmbedding:
    """Write a learned embedding into ``denoiser``'s table; returns it with the token it got.

    Raises :class:`ModelMismatchError` if it was learned on another base model. Its own token is
    reused when free (or already holding this very vector); otherwise a free slot is claimed.
    """
    check_identity(denoiser, embedding.model, embedding.fingerprint, f"embedding {embedding.name or embedding.token!r}")
    dim = denoiser.text_encoder.embedding.embedding_dim
    if embedding.vector.shape != (dim,):
        raise ModelMismatchError(f"embedding has shape {tuple(embedding.vector.shape)}, this text encoder needs ({dim},)")
    registry = denoiser.tokens
    owner = embedding.name or embedding.token
    token = embedding.token
    if token in registry:
        if registry[token] == owner and _holds(denoiser, token, embedding.vector):
            return embedding  # already installed
        token = claim_token(denoiser, owner)
    else:
        try:
            claim_token(denoiser, owner, token=token)
        except ValueError:  # not a valid slot on this tokenizer
            token = claim_token(denoiser, owner)
    _write_row(denoiser, token, embedding.vector)
    return replace(embedding, token=token)


def _holds(denoiser: Denoiser, token: str, vector: torch.Tensor) -> bool:
    row = denoiser.text_encoder.embedding.weight[token_id(denoiser, token)].detach().cpu()
    return bool(torch.equal(row, vector.detach().to(row.dtype).cpu()))


def load_embedding(denoiser: Denoiser, path: str | os.PathLike) -> LearnedEmbedding:
    """Read an embedding file and install it into ``denoiser`` (see :func:`install_embedding`)."""
    return install_embedding(denoiser, LearnedEmbedding.load(path))


# ---- optimisation ------------------------------------------------------------------------------
def _lookup_modules(denoiser: Denoiser) -> list[nn.Embedding]:
    """Every embedding module that reads the token table (T5 keeps two modules on one weight)."""
    enc = denoiser.text_encoder
    weight = enc.embedding.weight
    root = enc if isinstance(enc, nn.Module) else getattr(enc, "model", None)
    found = [m for m in root.modules() if isinstance(m, nn.Embedding) and m.weight is weight] if root is not None else []
    return found or [enc.embedding]


@contextmanager
def _substitute(denoiser: Denoiser, token_id: int, vector: torch.Tensor):
    """Inside the block, lookups of ``token_id`` return ``vector`` (with its gradient)."""

    def hook(module, args, out):
        ids = args[0]
        return torch.where((ids == token_id)[..., None], vector.to(out.dtype), out)

    handles = [m.register_forward_hook(hook) for m in _lookup_modules(denoiser)]
    try:
        yield
    finally:
        for h in handles:
            h.remove()


def _augment(x: torch.Tensor, config: InversionConfig, g: torch.Generator, background: float = 1.0) -> torch.Tensor:
    """Random horizontal flip and a light random zoom-in (crop then resize back), per image."""
    B, _, H, W = x.shape
    flip = torch.rand(B, generator=g) < config.flip
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    lo, hi = config.crop_scale
    if lo == hi == 1.0:
        return x
    out = []
    for i in range(B):
        s = lo + (hi - lo) * float(torch.rand(1, generator=g))
        h, w = max(1, round(H * s)), max(1, round(W * s))
        top = int(torch.randint(0, H - h + 1, (1,), generator=g))
        left = int(torch.randint(0, W - w + 1, (1,), generator=g))
        crop = x[i : i + 1, :, top : top + h, left : left + w]
        out.append(F.interpolate(crop, size=(H, W), mode="bilinear", align_corners=False, antialias=True))
    return torch.cat(out)


class TextualInversion:
    """One textual inversion as a state object (step it, inspect ``losses``, then ``finish()``).

    denoiser : the frozen model; images : anything :func:`prepare_images` takes.
    token : a slot to claim (default: the next free one); name : a label for the token registry.
    After ``finish()`` the vector is written into the token's row and a :class:`LearnedEmbedding`
    is returned.
    """

    def __init__(self, denoiser: Denoiser, images, *, token: str | None = None, name: str = "",
                 config: InversionConfig | None = None):
        self.denoiser = denoiser
        self.config = (config or InversionConfig()).resolved(denoiser)
        self.images = prepare_images(images, denoiser.resolution)
        self.name = name
        self.token = claim_token(denoiser, name, token=token, init=self.config.init)
        self.token_id = token_id(denoiser, self.token)
        start = init_vector(denoiser, self.config.init)
        self.vector = nn.Parameter(start.to(denoiser.text_encoder.embedding.weight.device, torch.float32))
        self.optimizer = torch.optim.Adam([self.vector], lr=self.config.lr)
        self.generator = torch.Generator().manual_seed(self.config.seed)
        self.prompt = self.config.template.format(self.token)
        self.losses: list[float] = []
        self.step_count = 0

    def loss(self, images: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Denoising loss of the current vector: images (B,3,R,R) in [0,1], t (B,) long, noise like
        the model input (B,C,h,w). Differentiable in ``self.vector`` only."""
        den = self.denoiser
        with torch.no_grad():
            x_t, _ = den.noised(den.prepare(images), t, noise=noise)
        with _substitute(den, self.token_id, self.vector):
            emb = den.text_encoder([den.prompt_text(self.prompt)])
        eps = den.predict_noise(x_t, t, emb.expand(len(images), -1, -1))
        return F.mse_loss(eps, noise.to(eps))

    def sample_batch(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A training batch (images, t, noise) drawn from the inversion's generator."""
        c, den, g = self.config, self.denoiser, self.generator
        idx = torch.randint(0, len(self.images), (c.batch_size,), generator=g)
        x = _augment(self.images[idx], c, g)
        lo, hi = den.timestep_bounds(*c.t_range)
        t = torch.randint(lo, hi + 1, (c.batch_size,), generator=g)
        side = den.model_resolution
        channels = den.unet.config.in_channels
        noise = torch.randn(c.batch_size, channels, side, side, generator=g)
        return x, t, noise

    def step(self) -> float:
        loss = self.loss(*self.sample_batch())
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.step_count += 1
        self.losses.append(float(loss.detach()))
        return self.losses[-1]

    def run(self, steps: int | None = None, *, callbacks: Sequence[Callable[[TextualInversion, float], object]] = (),
            progress: bool = True) -> LearnedEmbedding:
        """Run ``steps`` more steps (default: until config.steps), then :meth:`finish`.

        Each callback gets (inversion, loss) after every step; returning False stops early.
        """
        from tqdm.auto import tqdm

        target = self.config.steps if steps is None else self.step_count + int(steps)
        bar = tqdm(total=target, initial=self.step_count, desc=f"inversion {self.token}", disable=not progress)
        try:
            while self.step_count < target:
                loss = self.step()
                bar.update(1)
                bar.set_postfix(loss=f"{np.mean(self.losses[-20:]):.4f}")
                if any(cb(self, loss) is False for cb in callbacks):
                    break
        finally:
            bar.close()
        return self.finish()

    def finish(self) -> LearnedEmbedding:
        """Write the vector into the token's row and return the result."""
        vector = self.vector.detach().float().cpu().clone()
        _write_row(self.denoiser, self.token, vector)
        return LearnedEmbedding(token=self.token, vector=vector, model=self.denoiser.name,
                                fingerprint=model_fingerprint(self.denoiser), name=self.name,
                                template=self.config.template, losses=list(self.losses))


def invert_images(denoiser: Denoiser, images, *, name: str = "", token: str | None = None,
                  config: InversionConfig | None = None,
                  callbacks: Sequence[Callable[[TextualInversion, float], object]] = (),
                  progress: bool = True) -> LearnedEmbedding:
    """Learn a token for ``images`` (see :class:`TextualInversion`); it is installed on return."""
    return TextualInversion(denoiser, images, token=token, name=name, config=config).run(
        callbacks=callbacks, progress=progress)
