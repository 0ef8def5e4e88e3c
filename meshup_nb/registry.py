"""Denoisers by name: the registry of loaders (name -> ``load(options: LoaderOptions) -> Denoiser``)
and of the model profiles that go with them.

It sits above the Denoiser interface (guidance.denoiser, meshup_nb.backend) and the models that fill
it (the bundled models in models/tiny and models/tiny2, the diffusers hub models through
``guidance.denoiser.load_pretrained``), so neither imports the other. ``register_loader`` adds a
name, with its :class:`~meshup_nb.backend.ModelProfile`; ``load_denoiser`` resolves names,
Hugging Face ids, local diffusers folders and folders of second-generation bundled weights
(``models.tiny2.export_weights``).
"""
from __future__ import annotations

import dataclasses
import inspect
import os
import warnings

import torch

from meshup_nb.backend import GENERIC_PROFILE, GenericProfileWarning, Loader, LoaderOptions, ModelProfile
from meshup_nb.guidance.denoiser import MODEL_IDS, Denoiser, load_pretrained
from meshup_nb.models import tiny, tiny2
from meshup_nb.models.tiny.profile import TINY_V1_PROFILE

__all__ = ["LOADERS", "register_loader", "load_denoiser", "model_names", "resolve_device", "resolve_dtype", "dtype_name",
           "DeviceError", "registered_loaders", "restore_loaders", "native_bfloat16", "dtype_reason", "LoaderOptions",
           "ModelProfile"]

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def _load_tiny_v1(options: LoaderOptions) -> Denoiser:
    """The first-generation bundled model (models/tiny): 32 px pixel diffusion, no hub options."""
    parts = tiny.load_components(device=options.device, dtype=options.dtype)
    return Denoiser(parts["unet"], parts["text_encoder"], parts["alphas_cumprod"], resolution=parts["resolution"],
                    suffix=parts["suffix"], default_guidance_scale=parts["guidance_scale"], device=options.device,
                    name="tiny-v1", profile=dataclasses.replace(TINY_V1_PROFILE, camera=parts.get("camera")))


def _load_tiny2(options: LoaderOptions) -> Denoiser:
    """The second-generation bundled model (models/tiny2): 64 px latent diffusion, weights in the package."""
    return tiny2.load_exported_denoiser(tiny2.PACKAGE_DIR, device=options.device, dtype=options.dtype)


def _is_tiny2_folder(path: str) -> bool:
    """A folder holding the weights ``models.tiny2.export_weights`` writes."""
    return os.path.isfile(os.path.join(path, tiny2.WEIGHTS_NAME))


def _hub_loader(model_id: str) -> Loader:
    def load(options: LoaderOptions) -> Denoiser:
        return load_pretrained(model_id, options)

    load.__doc__ = f"{model_id} from a local diffusers folder or the Hugging Face cache."
    return load


# "tiny" is the default bundled model, today the second generation; "tiny2" and "tiny-v1" pin a
# generation, so results can be compared across them (models/tiny2/MODEL_CARD.md)
LOADERS: dict[str, Loader] = {"tiny": _load_tiny2, "tiny2": _load_tiny2, "tiny-v1": _load_tiny_v1,
                              **{name: _hub_loader(mid) for name, mid in MODEL_IDS.items()}}


BUILT_IN = frozenset(LOADERS)
# name -> ("module:function" of each loader added with register_loader (None: not importable), its
# profile or None), so the process pools of keyframes and bench, whose spawned workers start with
# LOADERS as above, can register them again (registered_loaders, restore_loaders)
_ADDED: dict[str, tuple[str | None, ModelProfile | None]] = {}


def _import_path(loader: Loader) -> str | None:
    """"module:qualname" of a function another process can import, else None (a lambda, a nested
    function, one defined in a notebook or a script's __main__)."""
    module, qualname = getattr(loader, "__module__", None), getattr(loader, "__qualname__", "")
    if not module or module in ("__main__", "__mp_main__") or "<" in qualname:
        return None
    return f"{module}:{qualname}"


def _identity(loader: Loader):
    qualname = getattr(loader, "__qualname__", "<")
    return id(loader) if "<" in qualname else (getattr(loader, "__module__", None), qualname)


def _import_loader(spec: str) -> Loader:
    import importlib

    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"loader {spec!r} is not an import path: give 'package.module:function'")
    try:
        found = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"loader {spec!r}: cannot import module {module!r} ({exc})") from exc
    for part in attr.split("."):
        if not hasattr(found, part):
            raise ValueError(f"loader {spec!r}: {module!r} has no {attr!r}")
        found = getattr(found, part)
    if not callable(found):
        raise ValueError(f"loader {spec!r} is a {type(found).__name__}, not a function")
    return found


def _unreachable(name: str) -> Loader:
    def load(options: LoaderOptions) -> Denoiser:
        raise ValueError(f"model {name!r} was registered in the parent process with a function this worker cannot "
                         f"import (a lambda, or one defined in a notebook or __main__); register it by import path: "
                         f"register_loader({name!r}, 'package.module:function')")
    return load


def _check_signature(name: str, loader: Loader) -> None:
    try:
        inspect.signature(loader).bind(LoaderOptions())
    except TypeError:
        raise ValueError(f"loader {getattr(loader, '__qualname__', loader)!r} for {name!r} must take one argument, the "
                         f"LoaderOptions: def load(options: LoaderOptions) -> Denoiser") from None
    except ValueError:  # a builtin without a signature: left to the call
        pass


def register_loader(name: str, loader: Loader | str, *, profile: ModelProfile | None = None,
                    replace: bool = False) -> None:
    """Make ``load_denoiser(name)`` call ``loader(options: LoaderOptions) -> Denoiser``: a function,
    or its import path "package.module:function".

    profile : the model's :class:`ModelProfile` (its deform / inversion / LoRA defaults, training
        views, tokenizer adapter); it replaces the one the loader's Denoiser carries. None: the
        loader's own, and where that is none, ``GENERIC_PROFILE`` (the paper's settings, measured
        on nothing here), which ``load_denoiser`` warns about (GenericProfileWarning).

    The keyframe and bench process pools register it again in their workers, by its import path,
    with its profile: a function of an importable module works there, one defined in a notebook
    or ``__main__`` (or a lambda) in this process and its threads only. Registering a name again
    with another loader or profile raises unless ``replace``; the built-in names cannot be replaced."""
    if not isinstance(name, str) or not name or os.sep in name:
        raise ValueError(f"a model name must be non-empty and hold no {os.sep!r}, got {name!r}")
    if name in BUILT_IN:
        raise ValueError(f"{name!r} is a built-in model name ({', '.join(sorted(BUILT_IN))}); register under "
                         f"another name")
    if isinstance(loader, str):
        spec, loader = loader, _import_loader(loader)
    elif callable(loader):
        spec = _import_path(loader)
    else:
        raise ValueError(f"loader for {name!r} must be a function or 'package.module:function', got {loader!r}")
    _check_signature(name, loader)
    if profile is not None and not isinstance(profile, ModelProfile):
        raise ValueError(f"profile for {name!r} must be a ModelProfile (meshup_nb.backend), got {profile!r}")
    # the same function again (a notebook cell run twice defines it anew) is no conflict
    if name in LOADERS and not replace:
        spec_before, profile_before = _ADDED.get(name, (None, None))
        if _identity(LOADERS[name]) != _identity(loader) or profile_before != profile:
            raise ValueError(f"model name {name!r} is already registered (with {spec_before or LOADERS[name]!r}, "
                             f"profile {getattr(profile_before, 'name', None)!r}); pass replace=True to change it")
    LOADERS[name] = loader
    _ADDED[name] = (spec, profile)


def registered_loaders() -> dict[str, tuple[str | None, ModelProfile | None]]:
    """{name: (import path, profile)} of the loaders added with :func:`register_loader`, as
    :func:`restore_loaders` takes them in another process (import path None: a loader it cannot
    import; profile None: none was given). It pickles: the profiles travel with the paths."""
    return dict(_ADDED)


def restore_loaders(added: dict[str, tuple[str | None, ModelProfile | None]]) -> None:
    """Register, in this process (a pool worker), the loaders ``registered_loaders`` gave in the
    parent, with their profiles; a name whose loader cannot be imported here raises a clear error
    when it is loaded."""
    for name, (spec, profile) in added.items():
        if spec is None:
            if name not in LOADERS:
                LOADERS[name] = _unreachable(name)
                _ADDED[name] = (None, profile)
        elif _ADDED.get(name) != (spec, profile):
            register_loader(name, spec, profile=profile, replace=True)


class DeviceError(ValueError):
    """A device this torch or this machine does not have; the message says what works instead."""


def resolve_device(spec: str | torch.device = "auto", *, label: str | None = None) -> torch.device:
    """``spec`` as a device that exists here; "auto": CUDA when torch sees a GPU, else Apple's MPS
    where torch reports it (Apple Silicon), else the CPU.

    The one check behind the CLI's --device, ``Deformer(device=)`` and ``MeshUpApp(device=)``:
    DeviceError names what is missing (a CPU build of torch, no visible GPU, an index past the GPU
    count) and what works. label : how the message names the value (default "device 'cuda:7'")."""
    label = label or f"device {str(spec)!r}"
    if isinstance(spec, str) and spec.strip() == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        return torch.device("mps" if torch.backends.mps.is_available() else "cpu")
    try:
        device = torch.device(spec.strip() if isinstance(spec, str) else spec)
    except (RuntimeError, TypeError) as exc:
        raise DeviceError(f"{label} is not a torch device; use auto, cpu, cuda or cuda:N") from exc
    if device.type == "cuda":
        if torch.version.cuda is None:
            raise DeviceError(f"{label}: this torch has no CUDA (a CPU build, {torch.__version__}); use cpu (or "
                              f"auto), or install a CUDA build of torch")
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise DeviceError(f"{label}: torch {torch.__version__} is built for CUDA {torch.version.cuda} but sees no "
                              f"GPU (driver missing, or CUDA_VISIBLE_DEVICES hides them); use cpu (or auto)")
        if device.index is not None and device.index >= count:
            valid = "cuda:0" if count == 1 else f"cuda:0..cuda:{count - 1}"
            raise DeviceError(f"{label}: this machine has {count} CUDA device{'s' if count > 1 else ''} ({valid}); "
                              f"use {'it' if count == 1 else 'one of them'}, or cpu")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise DeviceError(f"{label}: this torch or machine has no MPS (Apple GPU) backend; use cpu (or auto)")
    return device


def native_bfloat16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX), through oneDNN."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_dtype(spec: str | torch.dtype, device: str | torch.device = "cpu") -> torch.dtype:
    """The weights' dtype for ``spec`` ("float32" | "bfloat16" | "float16" | "auto", or a dtype).

    "auto": float16 on a CUDA GPU (IF and Stable Diffusion's usual precision); on the CPU bfloat16 where
    it is native, which runs the bundled model's UNet 1.7x faster here with the same results
    (1280-face icosphere, 200 steps, seed 0, rel. Chamfer to the cube: single 0.9317 in float32 and
    0.9188 in bfloat16; the (cube, cone) blend 0.6445 / 1.1443 and 0.6504 / 1.1373), else float32.
    On MPS float32: no run here measured float16 or bfloat16 on Apple GPUs (no such machine), and
    older macOS versions lack MPS bfloat16 altogether, so the precision measured on the CPU is kept.
    """
    if isinstance(spec, torch.dtype):
        return spec
    if spec == "auto":
        kind = torch.device(device).type
        if kind == "cuda":
            return torch.float16
        if kind == "mps":
            return torch.float32
        return torch.bfloat16 if native_bfloat16() else torch.float32
    if spec not in DTYPES:
        raise ValueError(f"dtype {spec!r} is not one of auto, {', '.join(DTYPES)}")
    return DTYPES[spec]


def dtype_reason(spec: str | torch.dtype, device: str | torch.device = "cpu") -> str:
    """Why ``resolve_dtype(spec, device)`` gives its dtype, in words (the CLI prints it)."""
    kind = torch.device(device).type
    gpu = kind in ("cuda", "mps")
    if isinstance(spec, str) and spec == "auto":
        if kind == "cuda":
            return "auto: half precision, a GPU's usual one"
        if kind == "mps":
            return "auto: float32 on MPS, the precision measured on the CPU (half precision is unmeasured on Apple GPUs)"
        if native_bfloat16():
            return "auto: this CPU computes bfloat16 natively (AVX512-BF16/AMX)"
        return "auto: this CPU has no native bfloat16 (AVX512-BF16/AMX); bfloat16 would be emulated and slower"
    if resolve_dtype(spec, device) == torch.bfloat16 and not gpu and not native_bfloat16():
        return "as asked; this CPU has no native bfloat16, so it is emulated, slower than float32"
    return "as asked"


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
    The Denoiser carries its ModelProfile (``Denoiser.profile``): the one ``register_loader`` gave,
    else the loader's; a registered model with neither gets ``GENERIC_PROFILE`` and a
    GenericProfileWarning.
    Raises :class:`WeightsNotFoundError` naming the model id when weights are missing, and
    :class:`DeviceError` for a device this machine does not have.
    """
    name = os.fspath(name_or_path)
    options = LoaderOptions(device=resolve_device(device), dtype=dtype, offload=offload,
                            local_files_only=local_files_only, variant=variant, cache_dir=cache_dir)
    if name in LOADERS:
        den = LOADERS[name](options)
        if not isinstance(den, Denoiser):
            raise TypeError(f"the loader of model {name!r} returned a {type(den).__name__}, not a Denoiser")
        profile = _ADDED.get(name, (None, None))[1]
        if profile is not None:
            den.profile = profile
        elif den.profile is GENERIC_PROFILE:
            warnings.warn(f"model {name!r} has no ModelProfile, so it runs with the generic one: "
                          f"{GENERIC_PROFILE.summary}. Register its own: register_loader({name!r}, loader, "
                          f"profile=ModelProfile(...)) (meshup_nb.backend)", GenericProfileWarning,
                          stacklevel=2)
    elif _is_tiny2_folder(name):
        den = tiny2.load_exported_denoiser(name, device=options.device, dtype=dtype)
    else:
        if not os.path.isdir(name) and (os.path.isabs(name) or name.startswith(".") or name.count("/") != 1):
            raise FileNotFoundError(
                f"{name!r} is neither a model name ({', '.join(LOADERS)}), a Hugging "
                f"Face id like 'org/model', nor an existing directory"
            )
        den = load_pretrained(name, options)
    den.name = name
    if suffix is not None:
        den.suffix = suffix
    if guidance_scale is not None:
        den.default_guidance_scale = float(guidance_scale)
    if attention_slicing:
        den.unet.set_attention_slice("auto")
        den.attention_slice = "auto"
    return den
