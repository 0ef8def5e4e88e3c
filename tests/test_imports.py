"""Import structure: layers only import downwards, no private names cross modules, and the runtime
never loads the bundled model's training, model-card or evaluation tooling."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "meshup_nb"

TOOLING = ("meshup_nb.models.tiny.train", "meshup_nb.models.tiny.card", "meshup_nb.models.tiny.evaluate",
           "meshup_nb.models.tiny2.train", "meshup_nb.models.tiny2.card", "meshup_nb.models.tiny2.evaluate",
           "meshup_nb.models.tiny2.probe")
# lowest first; a module may import its own layer and those below (the package's layering rule)
LAYERS = [
    ("meshup_nb.config", "meshup_nb.fileio", "meshup_nb.prompts", "meshup_nb.names", "meshup_nb.rng"),
    ("meshup_nb.mesh",),
    ("meshup_nb.geodesic", "meshup_nb.weightmaps"),  # painted weight maps and their brush: numpy/scipy only
    ("meshup_nb.solver",),
    ("meshup_nb.render", "meshup_nb.extreme_weights"),  # extreme_weights: the paper's 1 - max(w) < 0.2, per pixel too
    ("meshup_nb.backend",),  # what a denoiser backend provides: loader options, model profiles, tokenizer adapters
    ("meshup_nb.models.tiny",),
    ("meshup_nb.guidance",),
    ("meshup_nb.models.tiny2",),  # the second model's definition and loaders wrap it in a Denoiser
    ("meshup_nb.registry", "meshup_nb.roi", "meshup_nb.metrics", "meshup_nb.tokens"),
    ("meshup_nb.blendfield",),  # J(w) over the blend simplex: Chamfer from metrics, used by deform
    ("meshup_nb.concepts", "meshup_nb.inversion", "meshup_nb.lora"),
    ("meshup_nb.localize_passes",),  # the source LoRA's passes use lora's adapters
    ("meshup_nb.deform_config", "meshup_nb.deform_checks", "meshup_nb.painted"),  # painted: a run's maps into views
    ("meshup_nb.checkpoint", "meshup_nb.export", "meshup_nb.step_state"),
    ("meshup_nb.deform_io", "meshup_nb.deform_field", "meshup_nb.deform_localize"),  # methods the Deformer inherits
    ("meshup_nb.deform",),
    ("meshup_nb.keyframes", "meshup_nb.field_export"),  # a field's samples through the keyframes' writers
    ("meshup_nb.widgets",),
    ("meshup_nb.cli", "meshup_nb.bench", *TOOLING),
]
# meshup_nb.guidance.load_denoiser: the old import path, resolved on first use (guidance/__init__.py)
UPWARD_ALLOWED = {("meshup_nb.guidance", "meshup_nb.registry")}
PRIVATE_ALLOWED: set[tuple[str, str]] = set()


def _rank(module: str) -> int:
    if module == "meshup_nb":
        return len(LAYERS)  # the package's lazy re-exports sit above everything
    best = None
    for i, group in enumerate(LAYERS):
        for name in group:
            if (module == name or module.startswith(name + ".")) and (best is None or len(name) > best[1]):
                best = (i, len(name))
    assert best is not None, f"{module} is in no layer; add it to LAYERS"
    return best[0]


def _imports():
    """(importer, imported module, names) for every import of the package's own modules."""
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        package = parts[:-1] if parts[-1] != "__init__" else parts[:-1]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        me = ".".join(parts)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("meshup_nb"):
                    continue
                for a in node.names:
                    sub = PACKAGE.parent.joinpath(*target.split("."), a.name)
                    if sub.with_suffix(".py").is_file() or sub.is_dir():  # from meshup_nb import checkpoint
                        yield me, f"{target}.{a.name}", []
                    else:
                        yield me, target, [a.name]
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("meshup_nb"):
                        yield me, a.name, []


def test_layers_only_import_downwards():
    upward = sorted({(me, t) for me, t, _ in _imports() if _rank(t) > _rank(me)} - UPWARD_ALLOWED)
    assert not upward, f"modules importing a higher layer: {upward}"


def test_no_private_names_cross_modules():
    crossing = sorted({(me, t, n) for me, t, names in _imports() for n in names
                       if n.startswith("_") and t != me and (me, t) not in PRIVATE_ALLOWED})
    assert not crossing, f"private names imported from other modules: {crossing}"


@pytest.mark.parametrize("module, absent", [
    ("meshup_nb.guidance", ("meshup_nb.models", "meshup_nb.registry", "meshup_nb.deform")),
    ("meshup_nb.deform", TOOLING + ("meshup_nb.widgets", "meshup_nb.keyframes", "meshup_nb.cli")),
    ("meshup_nb.models.tiny", ("meshup_nb.guidance",) + TOOLING),
])
def test_importing_a_module_loads_nothing_above_it(module, absent):
    code = f"import sys, {module}; print('\\n'.join(sorted(m for m in sys.modules if m.startswith('meshup_nb'))))"
    loaded = subprocess.run([sys.executable, "-c", code], cwd=PACKAGE.parent, capture_output=True, text=True,
                            check=True).stdout.split()
    assert module in loaded  # the package of this checkout, not another installed copy
    bad = [m for m in loaded if any(m == a or m.startswith(a + ".") for a in absent)]
    assert not bad, f"import {module} loaded {bad}"


def test_the_old_load_denoiser_import_path_still_works():
    from meshup_nb.guidance import load_denoiser
    from meshup_nb.registry import load_denoiser as registry_loader

    assert load_denoiser is registry_loader
