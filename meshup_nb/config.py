"""Config trees of frozen dataclasses: type checks from the fields, dotted paths, dict round trips.

Every settings class (``DeformConfig`` and its sections ``guidance``, ``roi``, ``camera``, ...) is a
frozen dataclass whose ``__post_init__`` calls :func:`check_fields`: each value is checked against
its field's type hint (``Literal`` modes included, so a mode's allowed values live in its type and
nowhere else) and normalised (lists -> tuples, ints -> floats where a float is asked for).

    cfg = replace_path(cfg, "guidance.max_batch", 4)     # a new tree; the old one is unchanged
    data = to_dict(cfg); cfg == from_dict(type(cfg), data)

This module imports nothing from the package, so every layer may use it.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from typing import Any, Literal, Union

__all__ = ["ConfigError", "apply_paths", "check_fields", "describe_type", "field_types", "flat_dict", "from_dict",
           "get_path", "ranged", "replace_path", "to_dict"]


class ConfigError(ValueError):
    """A setting whose path, value or type is not allowed; the message names all three."""


_HINTS: dict[type, dict[str, Any]] = {}


def field_types(cls: type) -> dict[str, Any]:
    """{field name: resolved type hint} of a dataclass (``typing.get_type_hints``, cached)."""
    if cls not in _HINTS:
        hints = typing.get_type_hints(cls)
        _HINTS[cls] = {f.name: hints[f.name] for f in dataclasses.fields(cls)}
    return _HINTS[cls]


def describe_type(hint) -> str:
    """A short human name of a type hint: "'sum' | 'mean'", "float or None", "(float, float)"."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return " | ".join(repr(a) for a in args)
    if origin in (Union, types.UnionType):
        return " or ".join(describe_type(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {describe_type(args[0])}"
        return "(" + ", ".join(describe_type(a) for a in args) + ")"
    if hint is type(None):
        return "None"
    if dataclasses.is_dataclass(hint):
        return f"a {hint.__name__} object (JSON object of its fields)"
    return getattr(hint, "__name__", str(hint))


def coerce(hint, value, path: str):
    """``value`` checked against ``hint`` and normalised; ConfigError naming ``path`` otherwise."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (Union, types.UnionType):
        if value is None:
            if type(None) in args:
                return None
        else:
            errors = []
            # a Literal member is tried before a plain type, so "plain" stays the mode, not any str
            for arg in sorted((a for a in args if a is not type(None)), key=lambda a: typing.get_origin(a) is not Literal):
                try:
                    return coerce(arg, value, path)
                except ConfigError as exc:
                    errors.append(exc)
        raise ConfigError(f"{path}={value!r}: expected {describe_type(hint)}")
    if origin is Literal:
        if isinstance(value, bool) or value not in args:
            raise ConfigError(f"{path}={value!r}: allowed values are {describe_type(hint)}")
        return value
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            raise ConfigError(f"{path}={value!r}: expected {describe_type(hint)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}={value!r}: expected {len(args)} values {describe_type(hint)}")
        return tuple(coerce(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if isinstance(value, dict):
            return from_dict(hint, value, path=path)
        raise ConfigError(f"{path}={value!r}: expected {describe_type(hint)}")
    if hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):
            return int(value)
    elif hint is float:
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            return float(value)
    elif isinstance(hint, type):
        if isinstance(value, hint):
            return value
    else:
        raise TypeError(f"{path}: config fields of type {hint!r} are not supported")
    raise ConfigError(f"{path}={value!r}: expected {describe_type(hint)}, got {type(value).__name__}")


_BOUNDS = {"ge": (">=", lambda v, b: v >= b), "gt": (">", lambda v, b: v > b),
           "le": ("<=", lambda v, b: v <= b), "lt": ("<", lambda v, b: v < b)}


def ranged(default=dataclasses.MISSING, *, ge=None, gt=None, le=None, lt=None, allow_inf: bool = False,
           default_factory=dataclasses.MISSING) -> dataclasses.Field:
    """A dataclass field whose numeric value (each number inside a tuple too) :func:`check_fields`
    checks against bounds: ``lr: float = ranged(0.0025, gt=0)``. ``None`` values are not checked."""
    bounds = {k: v for k, v in dict(ge=ge, gt=gt, le=le, lt=lt).items() if v is not None}
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata={"bounds": bounds, "allow_inf": allow_inf})


def _numbers(value, path: str):
    """(path, number) of every int/float leaf of a checked value (tuples walked, sections not)."""
    if isinstance(value, bool):
        return
    if isinstance(value, numbers.Real):
        yield path, value
    elif isinstance(value, tuple):
        for i, v in enumerate(value):
            yield from _numbers(v, f"{path}[{i}]")


def check_value(f: dataclasses.Field, value, path: str) -> None:
    """Every number in ``value`` finite (unless the field allows inf; NaN never) and within the
    field's :func:`ranged` bounds; ConfigError naming ``path``, the value and the allowed range."""
    bounds = f.metadata.get("bounds", {})
    for where, v in _numbers(value, path):
        if math.isnan(v) or (math.isinf(v) and not f.metadata.get("allow_inf", False)):
            raise ConfigError(f"{where}={v!r}: must be a finite number")
        for key, bound in bounds.items():
            op, ok = _BOUNDS[key]
            if not ok(v, bound):
                allowed = " and ".join(f"{_BOUNDS[k][0]} {b}" for k, b in bounds.items())
                raise ConfigError(f"{where}={v!r}: must be {allowed}")


def check_fields(config) -> None:
    """Check and normalise every field of a (frozen) dataclass instance against its type hint, and
    its numbers as finite and within the field's :func:`ranged` bounds, so a new field gets the
    checks by its type and declaration alone.

    Call it first in ``__post_init__``; checks that involve several fields follow it."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    for name, hint in field_types(type(config)).items():
        value = getattr(config, name)
        checked = coerce(hint, value, name)
        check_value(fields[name], checked, name)
        if checked is not value:
            object.__setattr__(config, name, checked)


def to_dict(config) -> dict:
    """Plain JSON-able dict of a config tree (tuples become lists in JSON, and come back as tuples)."""
    return dataclasses.asdict(config)


def flat_dict(data, prefix: str = "") -> dict:
    """{dotted path: value} of a nested dict such as to_dict's: {"roi": {"threshold": 0.8}} gives
    {"roi.threshold": 0.8}."""
    if isinstance(data, dict):
        out = {}
        for k, v in data.items():
            out.update(flat_dict(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: data}


def from_dict(cls: type, data: dict, *, path: str = ""):
    """Rebuild a config tree from :func:`to_dict`'s output; unknown keys are an error naming the
    allowed ones, missing keys take the defaults."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path or cls.__name__}: expected a JSON object of {cls.__name__} fields, got {data!r}")
    hints = field_types(cls)
    unknown = sorted(set(data) - set(hints))
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(f"{', '.join(where + k for k in unknown)}: not a setting of {cls.__name__}; "
                          f"choose from {', '.join(sorted(hints))}")
    defaults = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in data.items():
        where = f"{path}.{key}" if path else key
        base = _default(defaults[key])
        if isinstance(value, dict) and dataclasses.is_dataclass(base):
            # a partial section keeps its parent's default for the fields it does not name
            value = from_dict(type(base), {**_shallow(base), **value}, path=where)
        elif isinstance(value, dict) and _section_type(hints[key]) is not None:
            # a section whose default is None ("the denoiser's"): built from its fields, so its own
            # checks (a range's ends in order) speak with the field's path
            value = from_dict(_section_type(hints[key]), value, path=where)
        values[key] = coerce(hints[key], value, where)
    try:
        return cls(**values)
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}" if path else str(exc)) from exc


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _shallow(config) -> dict:
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


def get_path(config, path: str):
    """The value at a dotted path ("roi.threshold")."""
    value = config
    for i, key in enumerate(path.split(".")):
        if not dataclasses.is_dataclass(value) or key not in field_types(type(value)):
            where = ".".join(path.split(".")[:i]) or type(config).__name__
            raise ConfigError(f"{path}: {key!r} is not a setting of {where}; choose from "
                              f"{', '.join(sorted(field_types(type(value))) if dataclasses.is_dataclass(value) else '')}")
        value = getattr(value, key)
    return value


def replace_path(config, path: str, value):
    """A copy of ``config`` with the field at dotted ``path`` set to ``value`` (type-checked).

    ``value`` may be a dict for a section: it changes the fields it names. A section that is
    ``None`` (e.g. ``camera``: "the denoiser's default") is started from its class defaults when a
    field inside it is set (``deform_config.apply_settings`` starts it from the denoiser's own)."""
    head, _, rest = path.partition(".")
    hints = field_types(type(config))
    if head not in hints:
        raise ConfigError(f"{path}: {head!r} is not a setting of {type(config).__name__}; choose from "
                          f"{', '.join(sorted(hints))}")
    if not rest:
        current = getattr(config, head)
        if isinstance(value, dict) and dataclasses.is_dataclass(current):
            # an object for a section changes the fields it names and keeps the others
            value = from_dict(type(current), {**_shallow(current), **value}, path=path)
        new = coerce(hints[head], value, path)
    else:
        section = getattr(config, head)
        if section is None:
            section_type = _section_type(hints[head])
            if section_type is None:
                raise ConfigError(f"{path}: {head} takes {describe_type(hints[head])}, it has no fields to set")
            section = section_type()
        if not dataclasses.is_dataclass(section):
            raise ConfigError(f"{path}: {head} takes {describe_type(hints[head])}, it has no fields to set")
        try:
            new = replace_path(section, rest, value)
        except ConfigError as exc:
            raise ConfigError(f"{head}.{exc}") from None
    try:
        return dataclasses.replace(config, **{head: new})
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(f"{path}={value!r}: {exc}") from exc


def apply_paths(config, items, *, start=None):
    """A copy of ``config`` with every (dotted path, value) of ``items`` applied in order, and the
    tree built and checked once, at the end: settings checked together (``guidance.anneal_start``
    before ``guidance.anneal_end``) may come in any order. Each value's type is checked as it
    comes, naming its path; a dict for a section changes the fields it names.

    start : ``start(section_path)`` -> the section a path into a ``None`` section (``camera``: "the
    denoiser's default") starts from, or None for its class defaults (as replace_path)."""
    data = to_dict(config)
    for path, value in items:
        _set_in(data, type(config), path, value, "", start)
    return from_dict(type(config), data)


def _set_in(data: dict, cls: type, path: str, value, prefix: str, start) -> None:
    head, _, rest = path.partition(".")
    where, full = prefix + head, prefix + path
    hints = field_types(cls)
    if head not in hints:
        raise ConfigError(f"{full}: {head!r} is not a setting of {cls.__name__}; choose from {', '.join(sorted(hints))}")
    section_type = _section_type(hints[head])
    if not rest and not (isinstance(value, dict) and section_type is not None):
        f = next(f for f in dataclasses.fields(cls) if f.name == head)
        checked = coerce(hints[head], value, full)
        check_value(f, checked, full)
        data[head] = to_dict(checked) if dataclasses.is_dataclass(checked) else checked
        return
    if section_type is None:
        raise ConfigError(f"{full}: {head} takes {describe_type(hints[head])}, it has no fields to set")
    if data.get(head) is None:
        begin = start(where) if start is not None else None
        data[head] = to_dict(begin if begin is not None else section_type())
    if rest:
        _set_in(data[head], section_type, rest, value, where + ".", start)
    else:
        for key, v in value.items():
            _set_in(data[head], section_type, key, v, where + ".", start)


def _section_type(hint):
    candidates = [a for a in (typing.get_args(hint) or (hint,)) if dataclasses.is_dataclass(a)]
    return candidates[0] if len(candidates) == 1 else None
