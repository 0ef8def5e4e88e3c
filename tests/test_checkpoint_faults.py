"""Damaged, hand-edited and foreign checkpoints: each is refused with a CheckpointError that says
what is wrong and what to do, before any of it reaches the optimisation (issue: fault campaign)."""
import errno

import numpy as np
import pytest
import torch
from tiny_random import random_tiny_denoiser

from meshup_nb import checkpoint as checkpoint_io
from meshup_nb.deform import CheckpointError, DeformConfig, Deformer
from meshup_nb.mesh import Mesh, icosphere


@pytest.fixture(scope="module")
def random_denoiser():
    return random_tiny_denoiser(0)


@pytest.fixture(scope="module")
def sphere():
    return icosphere(1)


@pytest.fixture(scope="module")
def saved(tmp_path_factory, sphere, random_denoiser):
    """(path, state) of a 2-step run's checkpoint."""
    path = tmp_path_factory.mktemp("ck") / "ck.pt"
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser,
                 config=DeformConfig(iterations=2, views=1, raster_res=32), checkpoint=path)
    d.run(progress=False)
    return path, torch.load(path, weights_only=False)


def test_flipped_bytes_are_caught_by_the_crc(saved, tmp_path):
    path, _ = saved
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    bad = tmp_path / "ck.pt"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"(damaged|corrupt).*earlier copy"):
        checkpoint_io.read(bad)


def _edited(saved, tmp_path, edit):
    state = {k: v for k, v in saved[1].items()}
    state = edit(state)
    path = tmp_path / "edited.pt"
    torch.save(state, path)  # a valid zip: only the content checks can catch these
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda s: 7, "holds a int, not a dict"),
    (lambda s: {k: v for k, v in s.items() if k != "history"}, r"missing \['history'\]"),
    (lambda s: {k: v for k, v in s.items() if k != "optimizer"}, r"missing \['optimizer'\]"),
    (lambda s: {**s, "generator": torch.zeros(3, dtype=torch.uint8)}, "random generator state is invalid"),
    (lambda s: {**s, "J": torch.full_like(s["J"], float("nan"))}, "non-finite entries; runs never save"),
    (lambda s: {**s, "J": s["J"] * 5100}, "magnitude 51[0-9][0-9] .*damaged or edited"),
    (lambda s: {**s, "weights": [3.0]}, "weights are invalid"),
    (lambda s: {**s, "step": -5}, "step -5 does not match its history of 2"),
    (lambda s: {**s, "step": 10**9}, "does not match its history"),
    (lambda s: {**s, "config": {**s["config"], "from_the_future": 1}}, "newer meshup_nb: upgrade"),
    (lambda s: {**s, "concepts": "a cube"}, "concepts must be a non-empty list"),
])
def test_hand_edited_checkpoints_are_refused_with_advice(saved, tmp_path, edit, message):
    with pytest.raises(CheckpointError, match=message):
        checkpoint_io.read(_edited(saved, tmp_path, edit))


def test_an_unchanged_checkpoint_reads(saved):
    assert checkpoint_io.read(saved[0])["step"] == 2


def test_a_full_disk_leaves_the_old_checkpoint_and_no_temporary_file(saved, sphere, random_denoiser, tmp_path,
                                                                      monkeypatch):
    path = tmp_path / "ck.pt"
    path.write_bytes(saved[0].read_bytes())
    d = Deformer.resume(path, source=sphere, denoiser=random_denoiser)

    def full_disk(obj, f):
        with open(f, "wb") as fh:
            fh.write(b"PK\x03\x04 partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint_io.torch, "save", full_disk)
    with pytest.raises(OSError, match=f"could not write checkpoint {path}: No space left"):
        d.save_checkpoint(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pt"]
    monkeypatch.undo()
    assert checkpoint_io.read(path)["step"] == 2


def test_resuming_a_finished_run_does_not_rewrite_the_checkpoint(saved, sphere, random_denoiser, tmp_path,
                                                                monkeypatch):
    path = tmp_path / "ck.pt"
    path.write_bytes(saved[0].read_bytes())
    d = Deformer.resume(path, source=sphere, denoiser=random_denoiser)
    monkeypatch.setattr(checkpoint_io.torch, "save", lambda *a: pytest.fail("a finished run saved again"))
    d.run(progress=False)
    assert d.step_count == 2


def test_a_source_edited_between_interrupt_and_resume_is_refused(saved, sphere, random_denoiser):
    moved = Mesh.from_arrays(sphere.vertices + np.array([0.0, 0.0, 1e-3]) * (np.arange(sphere.n_vertices) == 3)[:, None],
                             sphere.faces, repair=False)
    with pytest.raises(CheckpointError, match="changed since checkpoint .* 1 vertices moved"):
        Deformer.resume(saved[0], source=moved, denoiser=random_denoiser)


def test_differences_name_every_changed_argument(saved, sphere, random_denoiser):
    d = Deformer.resume(saved[0], source=sphere, denoiser=random_denoiser)
    same = DeformConfig(iterations=2, views=1, raster_res=32)
    assert checkpoint_io.differences(d, concepts=["a cube"], weights=[1.0], config=same, control={}) == []
    diff = checkpoint_io.differences(d, concepts=["a cone"], weights=[0.5],
                                     config=DeformConfig(iterations=5, views=1, raster_res=32, lr=0.01),
                                     control={0: [1, 2]})
    assert diff == ["concepts: ['a cone'] (checkpoint: ['a cube'])", "weights: [0.5] (checkpoint: [1.0])",
                    "control of concept 0: 2 vertices (checkpoint: none)", "iterations: 5 (checkpoint: 2)",
                    "lr: 0.01 (checkpoint: 0.0025)"]


# ---- the model, dtype and source LoRA a run used are part of it (issue: --resume did not notice) -----
def test_a_checkpoint_records_the_model_dtype_and_source_lora(saved, random_denoiser):
    from meshup_nb.tokens import model_fingerprint

    state = saved[1]
    assert (state["denoiser"], state["dtype"], state["source_lora"]) == ("tiny", "float32", None)
    assert state["model_fingerprint"] == model_fingerprint(random_denoiser)


def test_resume_refuses_another_model_under_the_same_name(saved, sphere):
    # two models with one name and the same resolved defaults (as if-xl and if-l are): only the
    # weights tell them apart
    other = random_tiny_denoiser(1)
    assert other.name == "tiny"
    with pytest.raises(CheckpointError, match=r"another setup: model 'tiny' \(fingerprint [0-9a-f]+; checkpoint: "
                                              r"'tiny', fingerprint [0-9a-f]+\).*--model"):
        Deformer.resume(saved[0], source=sphere, denoiser=other)


@pytest.mark.parametrize("edit, message", [
    (lambda s: {**s, "dtype": "bfloat16"}, r"dtype float32 \(checkpoint: bfloat16\).*--dtype"),
    (lambda s: {**s, "source_lora": "ab" * 32}, r"source LoRA none \(checkpoint: sha256 abababababab\.\.\.\)"),
])
def test_resume_refuses_another_dtype_or_a_missing_source_lora(saved, sphere, random_denoiser, tmp_path, edit,
                                                              message):
    with pytest.raises(CheckpointError, match=message):
        Deformer.resume(_edited(saved, tmp_path, edit), source=sphere, denoiser=random_denoiser)


def test_a_checkpoint_from_before_the_setup_was_recorded_still_resumes(saved, sphere, random_denoiser, tmp_path):
    old = _edited(saved, tmp_path, lambda s: {k: v for k, v in s.items()
                                              if k not in ("model_fingerprint", "dtype", "source_lora")})
    d = Deformer.resume(old, source=sphere, denoiser=random_tiny_denoiser(1))  # nothing recorded to compare
    assert d.step_count == 2


def test_a_model_named_on_resume_loads_in_the_checkpoints_dtype(saved, sphere, tmp_path, monkeypatch):
    from meshup_nb import registry

    loads = []
    monkeypatch.setitem(registry.LOADERS, "recorded-model", lambda options: loads.append(options.dtype) or
                        random_tiny_denoiser(0))
    path = _edited(saved, tmp_path, lambda s: {**s, "denoiser": "recorded-model"})
    d = Deformer.resume(path, source=sphere)
    assert loads == [torch.float32] and d.denoiser.name == "recorded-model"
    with pytest.raises(CheckpointError, match=r"dtype float32 \(checkpoint: bfloat16\)"):
        # the loader above ignores the dtype it is asked for, so the check still sees float32
        Deformer.resume(_edited(saved, tmp_path, lambda s: {**s, "denoiser": "recorded-model", "dtype": "bfloat16"}),
                        source=sphere)
    assert loads[-1] == torch.bfloat16


def test_resume_refuses_a_changed_or_dropped_source_lora(sphere, random_denoiser, tmp_path):
    import dataclasses

    from meshup_nb.lora import LoRAConfig, fit_source_lora, remove_adapters

    lora = fit_source_lora(random_denoiser, sphere, progress=False,
                           config=LoRAConfig.source(iterations=1, views=1, raster_res=32))
    path = tmp_path / "ck.pt"
    try:
        Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: [0, 1, 2]}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=1, views=1, raster_res=32), checkpoint=path,
                 source_lora=lora).run(progress=False)
        assert Deformer.resume(path, source=sphere, denoiser=random_denoiser, source_lora=lora).step_count == 1
        with pytest.raises(CheckpointError, match=r"source LoRA none \(checkpoint: sha256"):
            Deformer.resume(path, source=sphere, denoiser=random_denoiser)
        changed = dataclasses.replace(lora, weights={k: v + 1e-3 for k, v in lora.weights.items()})
        with pytest.raises(CheckpointError, match=r"source LoRA sha256 [0-9a-f]{12}\.\.\. \(checkpoint: sha256"):
            Deformer.resume(path, source=sphere, denoiser=random_denoiser, source_lora=changed)
    finally:
        remove_adapters(random_denoiser)


def test_deform_resume_names_a_changed_dtype_or_model(tmp_path, capsys):
    from meshup_nb.cli import main

    args = ["deform", "icosphere:1", "--concept", "a cube", "--iters", "1", "--set", "views=1", "--set",
            "raster_res=32", "--no-progress", "--out", str(tmp_path / "out")]
    assert main([*args, "--dtype", "float32"]) == 0
    capsys.readouterr()
    assert main([*args, "--dtype", "bfloat16", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "dtype bfloat16 (checkpoint: float32)" in err and "--dtype" in err and "Traceback" not in err
    assert main([*args, "--dtype", "float32", "--model", "tiny-v1", "--resume"]) == 2
    assert "model 'tiny-v1' (fingerprint" in capsys.readouterr().err
