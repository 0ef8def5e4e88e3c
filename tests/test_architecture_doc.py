"""docs/ARCHITECTURE.md names files (`deform.py`, `guidance/bsd.py`, `blendfield/`) and public names
(`ATTENTION_VARIANTS`, `Localizer.before_guidance`): every one must exist, so the page a newcomer
starts from cannot go stale when code moves."""
from __future__ import annotations

import re
from pathlib import Path

import meshup_nb

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "ARCHITECTURE.md"
PACKAGE = Path(meshup_nb.__file__).parent
FILE = re.compile(r"`((?:[a-z0-9_]+/)*[a-z0-9_]+(?:\.py|/))`")
NAME = re.compile(r"`([A-Z][A-Za-z0-9_]+(?:\.[a-z_][A-Za-z0-9_]*)?)[`(]")


def _package_text() -> str:
    return "\n".join(p.read_text(encoding="utf-8") for p in PACKAGE.rglob("*.py"))


def test_every_file_the_architecture_page_names_exists():
    files = set(FILE.findall(PAGE.read_text(encoding="utf-8")))
    assert len(files) >= 12, f"only {len(files)} file names found: has the page's form changed?"
    missing = sorted(f for f in files if not (PACKAGE / f).exists() and not (ROOT / f).exists())
    assert not missing, f"docs/ARCHITECTURE.md names files that do not exist: {missing}"


def test_every_class_and_method_the_architecture_page_names_is_defined():
    names = set(NAME.findall(PAGE.read_text(encoding="utf-8")))
    assert len(names) >= 10, f"only {len(names)} names found: has the page's form changed?"
    code = _package_text()
    missing = []
    for name in sorted(names):
        owner, _, method = name.partition(".")
        defined = re.search(rf"^\s*(class {owner}\b|{owner}\s*[:=])", code, re.M)
        if not defined or (method and not re.search(rf"def {method}\(", code)):
            missing.append(name)
    assert not missing, f"docs/ARCHITECTURE.md names what the package does not define: {missing}"
