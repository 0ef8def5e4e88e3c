"""User-given names and the paths built from them: plain names only, and every written path checked
to stay inside the folder it was meant for (a name such as ``../../x`` or ``/etc/x``, or a symlink in
the folder, must never write elsewhere). Short echoes of user text for one-line errors.

This module imports nothing from the package, so every layer may use it.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

__all__ = ["NAME_RULE", "check_name", "inside", "is_plain", "shorten"]

NAME_RULE = "letters, digits, '-' and '_' only (e.g. my_mug)"
_PLAIN = re.compile(r"[A-Za-z0-9_-]{1,64}", re.ASCII)


def shorten(text: str, limit: int = 80) -> str:
    """``repr(text)`` cut to about ``limit`` characters, saying how long it was when cut."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


def is_plain(name) -> bool:
    """Whether ``name`` is a plain name: 1-64 of letters, digits, '-', '_' (ASCII)."""
    return isinstance(name, str) and _PLAIN.fullmatch(name) is not None


def check_name(name, what: str = "name") -> str:
    """``name`` when it is a plain name (1-64 of letters, digits, '-', '_'), else ValueError naming
    ``what`` (e.g. "--image-concept name") and the rule. Such a name can neither leave a folder
    nor make subfolders, whatever it is joined to."""
    if not is_plain(name):
        shown = shorten(name) if isinstance(name, str) else f"{name!r} ({type(name).__name__})"
        raise ValueError(f"{what} {shown} is not a plain name: use 1 to 64 {NAME_RULE}")
    return name


def inside(folder: str | os.PathLike, *parts: str) -> Path:
    """``folder/parts...``, after checking that it resolves (symlinks followed) to a path inside
    ``folder``; ValueError otherwise. Use it for every file written from a user-given name."""
    root = Path(folder)
    path = root.joinpath(*parts)
    resolved, base = path.resolve(), root.resolve()
    if resolved == base or not resolved.is_relative_to(base):
        raise ValueError(f"refusing to write {path}: it resolves to {resolved}, outside the folder {root} "
                         f"(a name with '..', '/' or a symlink leads there); use a plain name")
    return path
