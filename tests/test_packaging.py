"""The install contracts: environment.yml agrees with pyproject, README and CI agree with each other,
and the wheel stays within its size budget."""
import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
# conda package names that differ from their PyPI names
CONDA_NAME = {"torch": "pytorch", "libigl": "igl"}


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~\[ ]", requirement, maxsplit=1)[0].strip().lower()


def _lower_bound(requirement: str) -> str | None:
    match = re.search(r">=\s*([0-9][^,\s]*)", requirement)
    return match.group(1) if match else None


def test_environment_yml_matches_pyproject_dependencies():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    conda, pip = {}, {}
    for dep in env["dependencies"]:
        if isinstance(dep, dict):
            for req in dep["pip"]:
                pip[_name(req)] = req
        else:
            conda[_name(dep)] = dep
    for req in project["dependencies"]:
        name = _name(req)
        found = conda.get(CONDA_NAME.get(name, name)) or pip.get(name)
        assert found is not None, f"{name} is in pyproject.toml but not in environment.yml"
        assert _lower_bound(found) == _lower_bound(req), f"{name}: {found!r} vs pyproject {req!r}"
    assert "-e ." in pip.values(), "environment.yml must install meshup_nb itself"


def test_ci_runs_the_readme_commands():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", readme, flags=re.S)
    install, test = blocks[0].strip(), blocks[1].strip()
    assert install in ci and test in ci
    assert "torch==2.13.0" in (ROOT / "install.sh").read_text()


# imported only inside a try, each with a working path without it
OPTIONAL_IMPORTS = {
    "nvdiffrast": "the CUDA rasteriser, built from source by GPU users",
    "pymeshlab": "bench render: its bundled bunny.obj when installed, else a generated torus",
    "deodr": "bench render: an extra comparison when installed",
}


def test_every_third_party_import_of_the_package_is_declared():
    import ast
    import sys
    from importlib.metadata import packages_distributions

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = {_name(r) for r in project["dependencies"]}
    for extra in project["optional-dependencies"].values():
        declared |= {_name(r) for r in extra}
    declared = {d.replace("_", "-") for d in declared}
    distributions = packages_distributions()
    missing = {}
    for path in (ROOT / "meshup_nb").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top == "meshup_nb" or top in sys.stdlib_module_names:
                    continue
                if top in OPTIONAL_IMPORTS:
                    continue
                dists = {d.lower().replace("_", "-") for d in distributions.get(top, [top])}
                if not dists & declared:  # a module in several distributions: one declared is enough
                    missing.setdefault(top, set()).add(path.relative_to(ROOT).as_posix())
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


WHEEL_BUDGET = 30 * 2**20  # bytes, for everything the package ships (the bundled model's weights)


def _shipped_files() -> list[Path]:
    """Every file pyproject.toml's package-data patterns put in the wheel, less its exclusions."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    excluded = setuptools.get("exclude-package-data", {})
    files = set((ROOT / "meshup_nb").rglob("*.py"))
    for package, patterns in setuptools["package-data"].items():
        folder = ROOT.joinpath(*package.split("."))
        for pattern in patterns:
            files |= {p for p in folder.glob(pattern)
                      if not any(p.match(x) for x in excluded.get(package, []))}
    return sorted(files)


def test_the_wheel_ships_the_default_weights_within_the_budget():
    files = _shipped_files()
    names = {p.name for p in files}
    assert "tiny2.safetensors" in names and "tiny.safetensors" not in names
    total = sum(p.stat().st_size for p in files)
    assert total <= WHEEL_BUDGET, f"the wheel would ship {total / 2**20:.1f} MB"
