"""The notebook dependencies (pyproject's [viz] extra) are in environment.yml with the same bounds."""
import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def _key(requirement: str) -> tuple[str, str | None]:
    name = re.split(r"[<>=!~ ]", requirement, maxsplit=1)[0].strip().lower()
    bound = re.search(r">=\s*([0-9][^,\s]*)", requirement)
    return name, bound.group(1) if bound else None


def test_viz_extra_matches_environment_yml():
    viz = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["viz"]
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    pip = [req for dep in env["dependencies"] if isinstance(dep, dict) for req in dep["pip"]]
    listed = dict(_key(r) for r in pip if not r.startswith("-e"))
    for req in viz:
        name, bound = _key(req)
        assert listed.get(name, "missing") == bound, f"{req} (pyproject [viz]) vs environment.yml {listed.get(name)}"


def test_dev_extra_has_the_browser_test_driver():
    dev = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["dev"]
    assert any(r.startswith("playwright") for r in dev)
