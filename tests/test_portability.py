"""What must hold on any machine: the dtype "auto" picks on both CPU classes (with and without native
bfloat16) and the line the CLI prints about it, --set applied as a whole, and models added with
register_loader reaching spawned workers."""
import argparse
import json

import numpy as np
import pytest

from meshup_nb import cli, registry
from meshup_nb.deform import DeformConfig
from meshup_nb.mesh import icosphere

TINY_RUN = ["--iters", "1", "--set", "views=1", "--set", "raster_res=32", "--device", "cpu", "--no-progress"]


@pytest.mark.parametrize("native, dtype, reason", [
    (True, "bfloat16", "(auto: this CPU computes bfloat16 natively (AVX512-BF16/AMX))"),
    (False, "float32", "(auto: this CPU has no native bfloat16 (AVX512-BF16/AMX); bfloat16 would be emulated and "
                       "slower)"),
])
def test_auto_dtype_follows_the_cpu_and_the_cli_says_why(monkeypatch, tmp_path, capsys, native, dtype, reason):
    # the capability check decides; bfloat16 on a CPU without it is emulated, slow but computable
    monkeypatch.setattr(registry, "native_bfloat16", lambda: native)
    out = tmp_path / dtype
    assert cli.main(["deform", "icosphere:1", "--concept", "a cube", *TINY_RUN, "--out", str(out)]) == 0
    assert f"dtype: {dtype} on cpu {reason}\n" in capsys.readouterr().out
    assert json.loads((out / "config.json").read_text())["dtype"] == dtype


def test_the_dtype_reason_names_an_emulated_bfloat16_and_the_gpu_choice(monkeypatch):
    monkeypatch.setattr(registry, "native_bfloat16", lambda: False)
    assert registry.dtype_reason("bfloat16", "cpu") == ("as asked; this CPU has no native bfloat16, so it is "
                                                       "emulated, slower than float32")
    assert registry.dtype_reason("float32", "cpu") == "as asked"
    assert registry.dtype_reason("auto", "cuda") == "auto: half precision, a GPU's usual one"
    monkeypatch.setattr(registry, "native_bfloat16", lambda: True)
    assert registry.dtype_reason("bfloat16", "cpu") == "as asked"


def _settings(*items, denoiser=None):
    return cli._config_from_args(argparse.Namespace(iters=None, seed=0, set=list(items)), denoiser)


def test_set_is_checked_once_all_are_applied():
    forward = _settings("guidance.t_max_final=0.5", "guidance.anneal_start=100", "guidance.anneal_end=500")
    backward = _settings("guidance.anneal_end=500", "guidance.anneal_start=100", "guidance.t_max_final=0.5")
    assert forward == backward and (forward.guidance.anneal_start, forward.guidance.anneal_end) == (100, 500)
    with pytest.raises(cli.CLIError, match="--set guidance: anneal_end 50 is before anneal_start 100"):
        _settings("guidance.t_max_final=0.5", "guidance.anneal_start=100", "guidance.anneal_end=50")
    # a later --set of a field wins, also inside an object given earlier
    assert _settings('camera={"fov": [40, 50]}', "camera.fov=[41, 51]").camera.fov == (41.0, 51.0)


def test_set_camera_keeps_the_bundled_models_training_views(tmp_path):
    den = registry.load_denoiser("tiny")
    trained = den.camera_config()
    camera = _settings("camera.elevation=[0,30]", denoiser=den).camera  # the CLI help's own example
    assert (camera.elevation, camera.distance, camera.fov) == ((0.0, 30.0), trained.distance, trained.fov)
    out = tmp_path / "o"
    assert cli.main(["deform", "icosphere:1", "--concept", "a cube", *TINY_RUN, "--set", "camera.elevation=[0,30]",
                     "--out", str(out)]) == 0
    recorded = json.loads((out / "config.json").read_text())["config"]["camera"]
    assert recorded["elevation"] == [0.0, 30.0] and recorded["distance"] == list(trained.distance)
    assert recorded["fov"] == list(trained.fov)


def tiny_by_another_name(options):
    """A user's loader, in an importable module: the bundled model (its own profile with it)."""
    return registry.LOADERS["tiny"](options)


@pytest.fixture
def own_registry(monkeypatch):
    """register_loader's additions live in this test only."""
    monkeypatch.setattr(registry, "LOADERS", dict(registry.LOADERS))
    monkeypatch.setattr(registry, "_ADDED", {})


def test_register_loader_adds_a_name_and_refuses_conflicts(own_registry):
    registry.register_loader("mine", tiny_by_another_name)
    den = registry.load_denoiser("mine")
    assert den.name == "mine" and den.bundled == "tiny2" and "mine" in registry.model_names()
    assert registry.registered_loaders() == {"mine": ("test_portability:tiny_by_another_name", None)}
    registry.register_loader("mine", tiny_by_another_name)  # the same loader again: no conflict
    registry.register_loader("by-path", "test_portability:tiny_by_another_name")
    assert registry.LOADERS["by-path"] is tiny_by_another_name
    with pytest.raises(ValueError, match="'mine' is already registered .*replace=True"):
        registry.register_loader("mine", lambda options: None)
    registry.register_loader("mine", registry.LOADERS["tiny-v1"], replace=True)
    assert registry.load_denoiser("mine").bundled == "tiny-v1"
    for name, loader, message in [
        ("tiny", tiny_by_another_name, "'tiny' is a built-in model name"),
        ("", tiny_by_another_name, "must be non-empty"),
        ("x", "no_colon", "'no_colon' is not an import path: give 'package.module:function'"),
        ("x", "no_such_module_here:f", "cannot import module 'no_such_module_here'"),
        ("x", "test_portability:missing", "'test_portability' has no 'missing'"),
        ("x", "test_portability:TINY_RUN", "is a list, not a function"),
        ("x", 3, "must be a function or 'package.module:function', got 3"),
    ]:
        with pytest.raises(ValueError, match=message):
            registry.register_loader(name, loader)
    assert "x" not in registry.LOADERS


def test_restore_loaders_names_a_loader_a_worker_cannot_import(own_registry):
    registry.register_loader("here-only", lambda options: registry.LOADERS["tiny"](options))
    added = registry.registered_loaders()
    assert added == {"here-only": (None, None)}
    del registry.LOADERS["here-only"]  # as in a fresh worker
    registry.restore_loaders(added)
    with pytest.raises(ValueError, match="'here-only' was registered in the parent process with a function this "
                                         "worker cannot import.*register_loader\\('here-only', 'package.module"):
        registry.load_denoiser("here-only")


def test_a_spawned_keyframe_worker_loads_a_registered_model(own_registry, tmp_path):
    from meshup_nb.keyframes import KeyframeSet

    registry.register_loader("mine", tiny_by_another_name)
    ks = KeyframeSet(icosphere(1), ["a cube", "a cone"], [[0.5, 0.5]], tmp_path / "kf",
                     config=DeformConfig(iterations=1, views=1, raster_res=32), denoiser="mine")
    ks.run(progress=False, threads=1)  # its own pool: spawned processes, which start with the built-in names only
    manifest = json.loads(ks.manifest_path.read_text())
    assert manifest["denoiser"] == "mine" and manifest["keyframes"][0]["status"] == "done"
    assert np.isfinite(ks.vertices()).all()


def test_the_readme_deviation_rows_name_the_defaults_in_force():
    from pathlib import Path

    from meshup_nb.lora import LoRAConfig

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in readme.splitlines() if line.startswith("| ")}
    prior = next(line for name, line in rows.items() if "prior preservation" in name)
    assert "`LoRAConfig.prior_prompt=None`" in prior and LoRAConfig().prior_prompt is None
    cfg = next(line for name, line in rows.items() if name.startswith("Standard CFG"))
    # the code's standard CFG, plain + s (cond - plain), is replayed by tests/guidance/test_bsd.py
    assert "`ε_plain + s (ε_cond − ε_plain)`" in cfg and "α = s − 1" in cfg
