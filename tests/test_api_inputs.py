"""The Python API's and the command's inputs from the reliability campaign (issue: round two): each
reproduction either works as a demanding user expects or stops with one line naming the argument
and the fix, and nothing is written where the user did not ask."""
import json

import numpy as np
import pytest
import torch
import trimesh
from tiny_random import random_tiny_denoiser

from meshup_nb.cli import main
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.mesh import icosphere
from meshup_nb.registry import DeviceError, resolve_device


@pytest.fixture(scope="module")
def random_denoiser():
    return random_tiny_denoiser(0)


@pytest.fixture(scope="module")
def ico():
    return icosphere(1)


CONFIG = DeformConfig(iterations=2, views=1, raster_res=32)


def _deformer(ico, random_denoiser, concepts=("a cube",), weights=None, **kw):
    return Deformer(ico, list(concepts), weights, denoiser=random_denoiser, config=CONFIG, **kw)


# ---- control ---------------------------------------------------------------------------------------
def test_a_boolean_mask_selects_its_true_vertices(ico, random_denoiser):
    mask = np.arange(ico.n_vertices) < 10
    d = _deformer(ico, random_denoiser, control={0: mask})
    np.testing.assert_array_equal(d.concepts[0].control, np.arange(10))  # not [0, 1]
    d = _deformer(ico, random_denoiser, control={0: torch.as_tensor(mask)})
    np.testing.assert_array_equal(d.concepts[0].control, np.arange(10))


def test_sets_and_whole_floats_are_ids(ico, random_denoiser):
    assert _deformer(ico, random_denoiser, control={0: {5, 1, 3}}).concepts[0].control.tolist() == [1, 3, 5]
    assert _deformer(ico, random_denoiser, control={0: np.array([2.0, 4.0])}).concepts[0].control.tolist() == [2, 4]


@pytest.mark.parametrize("control, error, message", [
    ({0: [0.5, 1.7]}, ValueError, r"control of concept 0: vertex ids must be whole numbers, got \[0.5, 1.7\]"),
    ({0: [1.0, float("nan")]}, ValueError, "must be whole numbers, got \\[nan\\]"),
    ({0: np.ones(10, dtype=bool)}, ValueError, r"a boolean mask needs the shape \(42 \(one per vertex\),\)"),
    ({0: np.zeros(42, dtype=bool)}, ValueError, "the control vertex set is empty"),
    ({0: ["a", "b"]}, TypeError, "must be integer vertex ids or a boolean mask, got <U1"),
    ({0: "0 1 2"}, TypeError, "must be vertex ids .* got a str"),
    ([0, 1, 2], TypeError, r"control must be a dict \{concept index: vertex ids\}, got a list; e.g. control=\{0:"),
    ({"0": [1, 2]}, TypeError, r"control keys are concept indices \(ints 0..0\), got '0'"),
    ({0.0: [1, 2]}, TypeError, r"control keys are concept indices \(ints 0..0\), got 0.0"),
    ({True: [1, 2]}, TypeError, "control keys are concept indices"),
    ({3: [1, 2]}, ValueError, r"control given for concept 3, but there are 1 concepts \(indices 0..0\)"),
])
def test_bad_control_is_named(ico, random_denoiser, control, error, message):
    with pytest.raises(error, match=message):
        _deformer(ico, random_denoiser, control=control)


# ---- sources, concepts, weights, config, devices ---------------------------------------------------------
def test_a_trimesh_source_is_converted_and_none_is_named(ico, random_denoiser):
    tm = trimesh.Trimesh(ico.vertices, ico.faces, process=False)
    d = _deformer(tm, random_denoiser)
    np.testing.assert_array_equal(d.source.vertices, ico.vertices)
    np.testing.assert_array_equal(d.source.faces, ico.faces)
    with pytest.raises(TypeError, match="source must be a Mesh, a mesh file path or a trimesh.Trimesh, got None"):
        _deformer(None, random_denoiser)
    with pytest.raises(TypeError, match=r"got Scene; merge it first \(scene.to_geometry\(\)\)"):
        _deformer(trimesh.Scene([tm]), random_denoiser)


def test_a_textured_trimesh_source_keeps_its_uvs_and_texture(seamed_cube, random_denoiser):
    V, F, uv, image = seamed_cube
    tm = trimesh.Trimesh(V, F, visual=trimesh.visual.TextureVisuals(uv=uv, image=image), process=False)
    d = _deformer(tm, random_denoiser)
    assert d.source.texture is not None
    np.testing.assert_array_equal(d.source.uv, uv)


@pytest.mark.parametrize("kw, error, message", [
    (dict(concepts=None), ValueError, "concepts must be a prompt, a Concept or a list of them, got NoneType"),
    (dict(weights=0.5), TypeError, r"weights must be a list with one weight per target, got float 0.5; for one "
                                   r"target write \[0.5\]"),
    (dict(weights=np.array([[0.5]])), ValueError, "weights must be a flat list of numbers, one per target"),
    (dict(weights="1"), TypeError, "weights must be a list"),
    (dict(config="fast"), TypeError, "config must be a DeformConfig .* got str 'fast'"),
    (dict(denoiser=object()), TypeError, "denoiser must be a Denoiser or a model name such as 'tiny', got object"),
    (dict(checkpoint=3), TypeError, "checkpoint must be a file path or None, got int"),
])
def test_wrong_argument_types_are_named(ico, random_denoiser, kw, error, message):
    args = dict(concepts=["a cube"], weights=None, denoiser=random_denoiser, config=CONFIG) | kw
    with pytest.raises(error, match=message):
        Deformer(ico, args.pop("concepts"), args.pop("weights"), **args)


def test_all_weights_zero_leave_the_source_alone_whatever_the_concepts(ico, random_denoiser):
    # the blend simplex's source corner: with two concepts as with one, the mesh stays the source
    # (the standard CFG used to follow the null prompt's guidance, the same whatever the words)
    for concepts in (["a cube", "a cone"], ["a star", "a cube", "a cone"], ["a cube"]):
        d = _deformer(ico, random_denoiser, concepts, [0.0] * len(concepts)).run(progress=False)
        assert d.guidance.config.cfg == "modified"
        assert torch.equal(d.J.detach(), d._identity) and all(h["grad_norm"] == 0.0 for h in d.history)
    assert _deformer(ico, random_denoiser, ["a cube", "a cone"], [0.0, 0.1]).guidance.config.cfg == "standard"


def _cuda_build(monkeypatch, gpus: int):
    monkeypatch.setattr(torch.version, "cuda", "12.1")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: gpus > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)


def test_a_device_this_machine_lacks_says_what_is_missing_and_what_works(monkeypatch, ico, random_denoiser):
    monkeypatch.setattr(torch.version, "cuda", None)
    with pytest.raises(DeviceError, match=r"device 'cuda': this torch has no CUDA \(a CPU build, .*\); use cpu "
                                          r"\(or auto\), or install a CUDA build of torch"):
        _deformer(ico, random_denoiser, device="cuda")
    _cuda_build(monkeypatch, 0)
    with pytest.raises(DeviceError, match="is built for CUDA 12.1 but sees no GPU"):
        resolve_device("cuda:0")
    _cuda_build(monkeypatch, 2)
    with pytest.raises(DeviceError, match=r"device 'cuda:7': this machine has 2 CUDA devices \(cuda:0..cuda:1\); "
                                          r"use one of them, or cpu"):
        resolve_device("cuda:7")
    assert resolve_device("cuda:1") == torch.device("cuda:1")
    with pytest.raises(DeviceError, match="'gpu' is not a torch device; use auto, cpu, cuda or cuda:N"):
        resolve_device("gpu")


def test_the_command_names_a_missing_cuda_in_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(torch.version, "cuda", None)
    code = main(["deform", "icosphere:1", "--concept", "a cube", "--device", "cuda", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert err.startswith("meshup-nb deform: error: --device 'cuda': this torch has no CUDA")


# ---- run ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [-3, float("nan"), float("inf"), 1.5, True, "2"])
def test_run_refuses_a_count_that_is_not_a_whole_number_of_steps(ico, random_denoiser, bad):
    d = _deformer(ico, random_denoiser)
    with pytest.raises((ValueError, TypeError), match=r"run\(.*\): iterations is the number of further steps"):
        d.run(bad, progress=False)
    assert d.step_count == 0
    assert d.run(1.0, progress=False).step_count == 1  # a whole float is a count


def test_roi_map_of_a_concept_without_control_is_an_error_not_zeros(ico, random_denoiser):
    d = _deformer(ico, random_denoiser, ["a cube", "a cone"], [0.5, 0.5], control={1: [0, 1, 2]})
    assert np.array_equal(d.roi_map(1), np.zeros(ico.n_vertices))  # localised, before its first step: zeros
    with pytest.raises(ValueError, match=r"roi_map\(0\): concept 0 \('cube'\) has no control vertices, so it acts "
                                         r"everywhere .*\(localised: \[1\]\); localise it with control=\{0: "):
        d.roi_map(0)
    with pytest.raises(ValueError, match=r"roi_map\(5\): give a concept index 0..1"):
        d.roi_map(5)


# ---- export ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["../../x", "/tmp/x", "a/b", "deformed.obj", "", " x", "..", 3])
def test_an_export_name_must_be_plain_and_nothing_is_written(ico, random_denoiser, tmp_path, name):
    d = _deformer(ico, random_denoiser)
    with pytest.raises(ValueError, match="export name .* not a plain name"):
        d.export(tmp_path / "a" / "b", name=name)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == []


def test_export_refuses_someone_elses_folder_unless_overwrite(ico, random_denoiser, tmp_path):
    user = tmp_path / "userdir"
    user.mkdir()
    (user / "metrics.json").write_text('{"mine": 1}\n')
    (user / "config.json").write_text('{"mine": 2}\n')
    d = _deformer(ico, random_denoiser)
    with pytest.raises(ValueError, match=r"export folder .*userdir already holds files meshup_nb did not write "
                                         r"\(config.json, metrics.json\).*overwrite=True"):
        d.export(user)
    assert json.loads((user / "metrics.json").read_text()) == {"mine": 1}  # untouched
    assert sorted(p.name for p in user.iterdir()) == ["config.json", "metrics.json"]
    paths = d.export(user, overwrite=True)  # asked for
    assert json.loads(paths["metrics"].read_text())["steps"] == 0
    d.export(user)  # now the folder is meshup_nb's: a re-export replaces its own files


def test_export_into_the_runs_own_checkpoint_folder_needs_no_overwrite(ico, random_denoiser, tmp_path):
    d = _deformer(ico, random_denoiser, checkpoint=tmp_path / "run" / "ck.pt")
    d.run(1, progress=False)
    assert d.export(tmp_path / "run")["mesh"].is_file()


def test_export_to_a_file_says_it_needs_a_folder(ico, random_denoiser, tmp_path):
    target = tmp_path / "result.obj"
    target.write_text("v 0 0 0\n")
    d = _deformer(ico, random_denoiser)
    for out in (target, target / "sub"):
        with pytest.raises(ValueError, match=r"cannot export into .*: .*result.obj is a file, not a folder"):
            d.export(out)
    assert target.read_text() == "v 0 0 0\n"


# ---- --out -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", [["deform", "icosphere:1", "--concept", "a cube"],
                                     ["keyframes", "icosphere:1", "--concept", "a cube", "--concept", "a cone"],
                                     ["demo"]])
@pytest.mark.parametrize("out", ["", "   "])
def test_an_empty_out_is_refused_before_anything_is_written(tmp_path, monkeypatch, capsys, command, out):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "deformed.obj").write_text("the user's own\n")
    assert main([*command, "--out", out, "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert f"--out {out!r} names no folder; give one (e.g. --out runs/cube), or --out . to write" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deformed.obj"]
    assert (tmp_path / "deformed.obj").read_text() == "the user's own\n"
