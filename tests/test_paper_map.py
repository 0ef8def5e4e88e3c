"""docs/PAPER.md names code as `module:function` or `module:Class.method`: every one must exist, so
the page cannot go stale when code is renamed."""
from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

PAPER = Path(__file__).resolve().parents[1] / "docs" / "PAPER.md"
REFERENCE = re.compile(r"`([A-Za-z_][\w.]*):([A-Za-z_][\w.]*)`")


def references(text: str) -> list[tuple[str, str]]:
    """(module as written, attribute path) of every `module:attr` span, in page order, without the
    page's own description of the form (`module:function`)."""
    return [ref for ref in REFERENCE.findall(text) if ref != ("module", "function")]


def resolve(module: str, attr: str, full_modules: set[str]):
    """The object `module:attr` names. A short module name ("bsd") is the page's full one that ends
    in it ("meshup_nb.guidance.bsd"), else the package's own submodule ("meshup_nb.bsd")."""
    if not module.startswith("meshup_nb"):
        matches = sorted(m for m in full_modules if m.endswith("." + module))
        if len(matches) > 1:
            raise LookupError(f"{module}:{attr}: {module!r} could be any of {matches}; write it in full")
        module = matches[0] if matches else f"meshup_nb.{module}"
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def test_every_code_reference_in_paper_md_exists():
    refs = references(PAPER.read_text(encoding="utf-8"))
    assert len(refs) >= 40, f"only {len(refs)} references found: has the page's `module:function` form changed?"
    full = {m for m, _ in refs if m.startswith("meshup_nb")}
    missing = []
    for module, attr in refs:
        try:
            resolve(module, attr, full)
        except (ImportError, AttributeError, LookupError) as exc:
            missing.append(f"`{module}:{attr}` ({type(exc).__name__}: {exc})")
    assert not missing, "docs/PAPER.md names code that does not exist:\n" + "\n".join(missing)


def test_a_renamed_function_would_be_caught():
    full = {"meshup_nb.guidance.attention"}
    assert resolve("attention", "AttentionControl.mask_segments", full) is not None
    with pytest.raises(AttributeError):
        resolve("attention", "AttentionControl.mask_rows", full)  # its name before a rename
    with pytest.raises(ImportError):
        resolve("no_such_module", "run", full)


def test_the_model_names_paper_md_gives_are_registered():
    from meshup_nb.registry import model_names

    line = next(line for line in PAPER.read_text(encoding="utf-8").splitlines() if "registry:load_denoiser" in line)
    names = re.findall(r'`"([\w.-]+)"`', line)
    assert names and set(names) <= set(model_names()), (names, model_names())
