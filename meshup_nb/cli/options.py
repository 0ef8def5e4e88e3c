"""What the shared flags mean: --model's aliases, --device / --dtype, and --iters / --seed / --set
as a DeformConfig; CLIError, the error every command reports as one line."""
from __future__ import annotations

import argparse
import json

MODEL_ALIASES = {"tiny": "tiny", "if": "if-xl", "sd": "sd-1.5"}


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def model_name(given: str) -> str:
    """--model's value as ``load_denoiser`` takes it: the short aliases resolved, anything else as given."""
    return MODEL_ALIASES.get(given, given)


def device_and_dtype(args: argparse.Namespace):
    """(torch.device, torch.dtype) of --device / --dtype ("auto": see registry.resolve_dtype)."""
    from meshup_nb.registry import DeviceError, resolve_device, resolve_dtype

    try:
        device = resolve_device(args.device, label=f"--device {args.device!r}")
    except DeviceError as exc:
        raise CLIError(str(exc)) from exc
    return device, resolve_dtype(args.dtype, device)


def load_model(args: argparse.Namespace):
    """(denoiser, device, dtype) of --model, --device and --dtype; a model that cannot be loaded is a CLIError."""
    from meshup_nb.registry import load_denoiser

    try:
        device, dtype = device_and_dtype(args)
        return load_denoiser(model_name(args.model), device=device, dtype=dtype), device, dtype
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from exc


def precision(denoiser, requested: str) -> str:
    """The line naming the weights' dtype and device and why --dtype ``requested`` gave them: on a
    CPU without native bfloat16 "auto" runs float32, about 2x slower than bfloat16 where it is native."""
    from meshup_nb.registry import dtype_name, dtype_reason

    return f"dtype: {dtype_name(denoiser.dtype)} on {denoiser.device} ({dtype_reason(requested, denoiser.device)})"


def config_from_args(args, denoiser=None):
    """DeformConfig from --iters, --seed and each --set PATH=VALUE, in order. PATH is any dotted
    path through the config tree (guidance.max_batch, roi.threshold, camera.elevation, ...); VALUE
    is parsed as JSON when it is JSON (numbers, [lists], {objects}, null, true), else taken as a
    string, and checked against the field's type. The tree is checked once all are applied, so
    settings checked together may come in any order. A path into a section the model fills
    (camera.elevation) starts from ``denoiser``'s own section (deform_config.apply_settings);
    without one, from the class defaults: call it again with the model once it is loaded."""
    from meshup_nb.config import ConfigError, replace_path
    from meshup_nb.deform_config import DeformConfig, apply_settings

    config = DeformConfig()
    for flag, path, value in (("--iters", "iterations", args.iters), ("--seed", "seed", args.seed)):
        try:
            config = replace_path(config, path, value)
        except ConfigError as exc:
            raise CLIError(f"{flag} {value}: {str(exc).partition(': ')[2]}") from exc
    items = []
    for item in getattr(args, "set", None) or []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CLIError(f"--set {item!r}: expected PATH=VALUE, e.g. --set guidance.guidance_scale=20")
        try:
            items.append((key, json.loads(raw)))
        except json.JSONDecodeError:
            items.append((key, raw))
    try:
        return apply_settings(config, items, denoiser)
    except ConfigError as exc:
        raise CLIError(f"--set {exc}") from exc
