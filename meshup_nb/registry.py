"""Denoisers by name: the registry of loaders (name -> function returning a :class:`Denoiser`).

It sits above the Denoiser interface (guidance.denoiser) and the models that fill it (the bundled
models in models/tiny and models/tiny2, the diffusers hub models through
``guidance.denoiser.load_pretrained``), so neither imports the other. ``register_loader`` adds a
name; ``load_denoiser`` resolves names, Hugging Face ids, local diffusers folders and folders of
second-generation bundled weights (``models.tiny2.export_weights``).
"""
from __future__ import annotations

import os
from collections.abc import Callable

import torch

from meshup_nb.guidance.denoiser import MODEL_IDS, Denoiser, load_pretrained
from meshup_nb.models import tiny, tiny2

__all__ = ["LOADERS", "register_loader", "load_denoiser", "model_names", "resolve_device", "resolve_dtype", "dtype_name"]

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}

# loader(device=, dtype=, offload=, local_files_only=, variant=, cache_dir=) -> Denoiser
Loader = Callable[..., Denoiser]


def _load_tiny_v1(*, device, dtype, **_) -> Denoiser:
    """The first-generation bundled model (models/tiny): 32 px pixel diffusion, no hub options."""
    parts = tiny.load_components(device=device, dtype=dtype)
    return Denoiser(parts["unet"], parts["text_encoder"], parts["alphas_cumprod"], resolution=parts["resolution"],
                    suffix=parts["suffix"], default_guidance_scale=parts["guidance_scale"], device=device,
                    name="tiny-v1", camera=parts.get("camera"), bundled="tiny-v1")


def _load_tiny2(*, device, dtype, **_) -> Denoiser:
    """The second-generation bundled model (models/tiny2): 64 px latent diffusion, weights in the package."""
    return tiny2.load_exported_denoiser(tiny2.PACKAGE_DIR, device=device, dtype=dtype)


def _is_tiny2_folder(path: str) -> bool:
    """A folder holding the weights ``models.tiny2.export_weights`` writes."""
    return os.path.isfile(os.path.join(path, tiny2.WEIGHTS_NAME))


def _hub_loader(model_id: str) -> Loader:
    def load(*, device, dtype, offload, local_files_only, variant, cache_dir) -> Denoiser:
        return load_pretrained(model_id, device=device, dtype=dtype, offload=offload,
                               local_files_only=local_files_only, variant=variant, cache_dir=cache_dir)

    load.__doc__ = f"{model_id} from a local diffusers folder or the Hugging Face cache."
    return load


# "tiny" is the default bundled model, today the second generation; "tiny2" and "tiny-v1" pin a
# generation, so results can be compared across them (models/tiny2/MODEL_CARD.md)
LOADERS: dict[str, Loader] = {"tiny": _load_tiny2, "tiny2": _load_tiny2, "tiny-v1": _load_tiny_v1,
                              **{name: _hub_loader(mid) for name, mid in MODEL_IDS.items()}}


def register_loader(name: str, loader: Loader) -> None:
    """Make ``load_denoiser(name)`` call ``loader`` (keyword arguments as in LOADERS)."""
    if not name or os.sep in name:
        raise ValueError(f"a model name must be non-empty and hold no {os.sep!r}, got {name!r}")
    LOADERS[name] = loader


def resolve_device(spec: str | torch.device = "auto") -> torch.device:
    """``spec`` as a device; "auto": CUDA when torch sees a GPU, else the CPU."""
    if isinstance(spec, str) and spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(spec)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device {spec!r} is not a torch device; use auto, cpu, cuda or cuda:N") from exc


def native_bfloat16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX), through oneDNN."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_dtype(spec: str | torch.dtype, device: str | torch.device = "cpu") -> torch.dtype:
    """The weights' dtype for ``spec`` ("float32" | "bfloat16" | "float16" | "auto", or a dtype).

    "auto": float16 on a GPU (IF and Stable Diffusion's usual precision); on the CPU bfloat16 where
    it is native, which runs the bundled model's UNet 1.7x faster here with the same results
    (1280-face icosphere, 200 steps, seed 0, rel. Chamfer to the cube: single 0.9317 in float32 and
    0.9188 in bfloat16; the (cube, cone) blend 0.6445 / 1.1443 and 0.6504 / 1.1373), else float32.
    """
    if isinstance(spec, torch.dtype):
        return spec
    if spec == "auto":
        if torch.device(device).type == "cuda":
            return torch.float16
        return torch.bfloat16 if native_bfloat16() else torch.float32
    if spec not in DTYPES:
        raise ValueError(f"dtype {spec!r} is not one of auto, {', '.join(DTYPES)}")
    return DTYPES[spec]


def dtype_name(dtype: torch.dtype) -> str:
    """``dtype`` as --dtype spells it ("bfloat16"), as config.json and manifests record it."""
    return str(dtype).removeprefix("torch.")


def model_names() -> list[str]:
    return list(LOADERS)


def load_denoiser(
    name_or_path: str | os.PathLike,
    *,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    offload: bool = False,
    attention_slicing: bool = False,
    local_files_only: bool = True,
    variant: str | None = None,
    cache_dir: str | os.PathLike | None = None,
    suffix: str | None = None,
    guidance_scale: float | None = None,
) -> Denoiser:
    """Load a :class:`Denoiser`.

    name_or_path : a registered name ("tiny": the bundled offline model, today "tiny2", the
        second generation; "tiny-v1" the first; "if-xl" | "if-l" | "if-m": DeepFloyd IF stage I;
        "sd-1.5" | "sd-2.1"), a Hugging Face model id, a local directory in the diffusers layout
        (unet/, text_encoder/, tokenizer/, scheduler/, and vae/ for latent models), or a directory
        of second-generation bundled weights (tiny2.safetensors and config.json, as
        ``models.tiny2.export_weights`` writes them).
    variant : weight file variant, e.g. "fp16" for the IF repositories' half-precision files.
    offload : keep modules on the CPU and move each to ``device`` while it runs (accelerate).
    attention_slicing : compute attention in slices of half the heads (less memory, slower).
    suffix, guidance_scale : override the model's defaults (", a 3d rendering" and 100 for
        hub models; the bundled model's own values for "tiny").
    Raises :class:`WeightsNotFoundError` naming the model id when weights are missing.
    """
    device = torch.device(device)
    name = os.fspath(name_or_path)
    hub = dict(device=device, dtype=dtype, offload=offload, local_files_only=local_files_only, variant=variant,
               cache_dir=cache_dir)
    if name in LOADERS:
        den = LOADERS[name](**hub)
    elif _is_tiny2_folder(name):
        den = tiny2.load_exported_denoiser(name, device=device, dtype=dtype)
    else:
        if not os.path.isdir(name) and (os.path.isabs(name) or name.startswith(".") or name.count("/") != 1):
            raise FileNotFoundError(
                f"{name!r} is neither a model name ({', '.join(LOADERS)}), a Hugging "
                f"Face id like 'org/model', nor an existing directory"
            )
        den = _hub_loader(name)(**hub)
    den.name = name
    if suffix is not None:
        den.suffix = suffix
    if guidance_scale is not None:
        den.default_guidance_scale = float(guidance_scale)
    if attention_slicing:
        den.unet.set_attention_slice("auto")
        den.attention_slice = "auto"
    return den
