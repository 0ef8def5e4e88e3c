"""`meshup-nb` command-line errors: each bad input is named and nothing the user had is touched."""
import numpy as np
import pytest

from meshup_nb import cli
from meshup_nb.cli import CLIError


def _run(argv, capsys):
    code = cli.main(argv)
    return code, capsys.readouterr().err


def test_weights_must_match_concepts(tmp_path, capsys):
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--concept", "a cone", "--weights", "0.5",
                      "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "one weight per concept" in err


def test_unreadable_mesh(tmp_path, capsys):
    bad = tmp_path / "broken.obj"
    bad.write_text("this is not an obj\n")
    code, err = _run(["deform", str(bad), "--concept", "a cube", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "broken.obj" in err


def test_missing_mesh(tmp_path, capsys):
    code, err = _run(["deform", str(tmp_path / "nope.ply"), "--concept", "a cube", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "no such file" in err


def test_control_ids_out_of_range(tmp_path, capsys):
    ids = tmp_path / "ids.txt"
    ids.write_text("0 1 2 99999\n")
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--control", f"0:{ids}", "--out",
                      str(tmp_path / "o")], capsys)
    assert code == 2 and "99999" in err and "out of range" in err


def test_control_syntax_and_index(tmp_path, capsys):
    ids = tmp_path / "ids.txt"
    ids.write_text("0 1\n")
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--control", str(ids), "--out", str(tmp_path / "o")],
                     capsys)
    assert code == 2 and "CONCEPT_INDEX:FILE" in err
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--control", f"3:{ids}", "--out",
                      str(tmp_path / "o")], capsys)
    assert code == 2 and "out of range" in err


def test_unknown_word_for_bundled_model(tmp_path, capsys):
    code, err = _run(["deform", "icosphere:1", "--concept", "a giraffe", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "giraffe" in err and "vocabulary" in err


def test_foreign_output_folder_is_refused_and_untouched(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--out", str(out)], capsys)
    assert code == 2 and "--overwrite" in err
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]
    assert (out / "thesis.tex").read_text() == "precious"


def test_source_file_is_never_overwritten(tmp_path, capsys):
    from meshup_nb.mesh import icosphere

    src = tmp_path / "deformed.obj"
    icosphere(1).save(src)
    before = src.read_bytes()
    code = cli.main(["deform", str(src), "--concept", "a cube", "--iters", "1", "--out", str(tmp_path), "--overwrite",
                     "--no-progress"])
    captured = capsys.readouterr()
    assert code == 2 and "written over the source" in captured.err
    assert src.read_bytes() == before


def test_read_ids_formats(tmp_path):
    from meshup_nb.mesh import icosphere

    mesh = icosphere(1)
    (tmp_path / "a.txt").write_text("1, 2\n3")
    np.save(tmp_path / "b.npy", np.array([4, 5]))
    (tmp_path / "c.json").write_text("[6, 7]")
    assert cli._read_ids(str(tmp_path / "a.txt"), mesh, "file").tolist() == [1, 2, 3]
    assert cli._read_ids(str(tmp_path / "b.npy"), mesh, "file").tolist() == [4, 5]
    assert cli._read_ids(str(tmp_path / "c.json"), mesh, "file").tolist() == [6, 7]
    (tmp_path / "d.txt").write_text("x")
    with pytest.raises(cli.CLIError):
        cli._read_ids(str(tmp_path / "d.txt"), mesh, "file")


def test_demo_quick_runs_and_reports_where_everything_went(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    for run in ("single", "blend"):
        assert (out / run / "deformed_before_after.png").is_file()
        assert (out / run / "metrics.json").is_file() and (out / run / "deformed.obj").is_file()
        assert str(out / run) in printed
    # a second run replaces the demo's own output, never a foreign folder
    assert cli.main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 0


def test_demo_runs_the_model_it_is_given_and_names_a_bad_one(tmp_path, capsys):
    assert cli.main(["demo", "--quick", "--model", "tiny-v1", "--out", str(tmp_path / "v1"), "--no-progress"]) == 0
    assert "on model tiny-v1" in capsys.readouterr().out
    missing = tmp_path / "no_such_model"
    assert cli.main(["demo", "--quick", "--model", str(missing), "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert str(missing) in capsys.readouterr().err
    assert not (tmp_path / "x" / "single").exists()


def test_set_overrides_deform_config_and_names_bad_keys():
    import argparse

    args = argparse.Namespace(iters=7, seed=3, set=["guidance_scale=20", "t_range=[0.2, 0.9]", "roi.threshold=0.7",
                                                     "masked_solve_outside=identity"])  # the old flat names
    config = cli._config_from_args(args)
    assert (config.iterations, config.seed, config.guidance.guidance_scale) == (7, 3, 20)
    assert (config.guidance.t_min, config.guidance.t_max) == (0.2, 0.9) and config.roi.threshold == 0.7
    assert config.roi.masked_solve_outside == "identity"
    for bad, message in [("guidance=20", "guidance=20: expected a GuidanceConfig object"), ("views", "PATH=VALUE"),
                         ("views=0", "views=0: must be >= 1"), ("roi.threshold=2", "threshold"),
                         ("nope=1", "'nope' is not a setting of DeformConfig")]:
        with pytest.raises(cli.CLIError, match=message):
            cli._config_from_args(argparse.Namespace(iters=None, seed=0, set=[bad]))


def test_set_walks_nested_paths_with_type_checks():
    import argparse

    def config(*items):
        return cli._config_from_args(argparse.Namespace(iters=None, seed=0, set=list(items)))

    c = config("guidance.max_batch=4", 'guidance.capture_layers=["down_blocks.*"]', "guidance.blend_text_embedding=false",
               "guidance.t_max_final=0.5", "guidance.anneal_end=100", "guidance.weighting=uniform",
               "guidance.capture_branch=1", "camera.elevation=[10, 40]", "roi.reduction=sum", "late_camera_from=0.5")
    g = c.guidance
    assert (g.max_batch, g.capture_layers, g.blend_text_embedding) == (4, ("down_blocks.*",), False)
    assert (g.t_max_final, g.anneal_end, g.weighting, g.capture_branch) == (0.5, 100, "uniform", 1)
    assert c.camera.elevation == (10.0, 40.0) and c.camera.fov == (30.0, 90.0)  # the rest: class defaults
    assert c.roi.reduction == "sum" and c.late_camera_from == 0.5
    assert config('guidance={"t_min": 0.9, "t_max": 0.95}').guidance.cfg == "auto"  # an object keeps the rest
    for bad, message in [
        ("guidance.cfg=classic", "guidance.cfg='classic': allowed values are 'auto' | 'standard' | 'modified'"),
        ("roi.reduction=median", "roi.reduction='median': allowed values are 'sum' | 'mean'"),
        ("guidance.max_batch=2.5", r"guidance.max_batch=2.5: expected int or None"),
        ("guidance.max_batch=true", r"guidance.max_batch=True: expected int or None"),
        ("lr=fast", "lr='fast': expected float or None"),
        ("camera.elevation=[1]", r"camera.elevation=\[1\]: expected 2 values"),
        ("guidance.capture_branch=middle", "expected 'plain' | 'blend' or int"),
        ("guidance.nope=1", "'nope' is not a setting of GuidanceConfig; choose from anneal_end"),
        ("views.deeper=1", "views takes int, it has no fields to set"),
    ]:
        with pytest.raises(cli.CLIError, match=message):
            config(bad)


def test_set_reaches_the_run(tmp_path, capsys):
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--set", "views=nope", "--out", str(tmp_path / "o")],
                     capsys)
    assert code == 2 and "views" in err
    assert not (tmp_path / "o").exists()


@pytest.fixture
def seamed_cube_file(tmp_path, seamed_cube):
    from meshup_nb.mesh import Mesh

    V, F, uv, tex = seamed_cube
    path = Mesh.from_arrays(V, F, uv=uv, texture=tex).save(tmp_path / "cube.obj")
    mesh = Mesh.load(path)
    assert len(mesh.index_map) == 24 and mesh.n_vertices == 8  # each corner has three file ids
    return path, mesh


def test_control_files_default_to_the_mesh_files_own_numbering(tmp_path, seamed_cube_file):
    from meshup_nb.cli import _parse_control

    path, mesh = seamed_cube_file
    ids = tmp_path / "from_blender.txt"
    ids.write_text("23\n5\n")
    expected = np.unique(mesh.index_map[[23, 5]])
    np.testing.assert_array_equal(_parse_control([f"0:{ids}"], 1, mesh)[0], expected)
    # the same numbers read as welded ids are other vertices, and 23 is out of range for 8 of them
    with pytest.raises(CLIError, match="out of range"):
        _parse_control([f"0:{ids}"], 1, mesh, "geometry")
    ids.write_text("5 7\n")
    np.testing.assert_array_equal(_parse_control([f"0:{ids}"], 1, mesh, "geometry")[0], [5, 7])


def test_a_file_that_states_its_numbering_is_read_in_it(tmp_path, seamed_cube_file):
    from meshup_nb.cli import _parse_control
    from meshup_nb.concepts import read_control_file, write_vertex_ids

    _, mesh = seamed_cube_file
    for suffix in (".txt", ".json", ".npy"):
        welded = write_vertex_ids(tmp_path / f"picked{suffix}", [6, 7], numbering="geometry")
        ids, numbering = read_control_file(welded)
        assert ids.tolist() == [6, 7] and numbering == "geometry"
        np.testing.assert_array_equal(_parse_control([f"0:{welded}"], 1, mesh)[0], [6, 7])  # default "file" ignored
        own = write_vertex_ids(tmp_path / f"own{suffix}", [0, 23], numbering="file")
        np.testing.assert_array_equal(_parse_control([f"0:{own}"], 1, mesh, "geometry")[0],
                                      np.unique(mesh.index_map[[0, 23]]))


def test_the_pickers_saved_file_drives_the_cli_on_a_seamed_mesh(tmp_path, seamed_cube_file):
    from meshup_nb.cli import _parse_control
    from meshup_nb.widgets import ControlPicker, RecordingViewer

    _, mesh = seamed_cube_file
    picker = ControlPicker(RecordingViewer(), mesh.vertices, mesh.faces, ["a cube"], file_index_map=mesh.index_map)
    picker.add(0, [1, 6])
    saved = picker.save(tmp_path / "picked.txt")
    assert "numbering: geometry" in saved.read_text()
    np.testing.assert_array_equal(_parse_control([f"0:{saved}"], 1, mesh)[0], [1, 6])
    # and the picker maps a file-numbered selection (e.g. from Blender) to its welded ids
    from meshup_nb.concepts import write_vertex_ids

    picker.load(write_vertex_ids(tmp_path / "blender.json", [23], numbering="file"))
    assert picker.ids(0).tolist() == [int(mesh.index_map[23])]


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_dtype_reaches_the_model_and_is_recorded(tmp_path, dtype):
    import json

    out = tmp_path / dtype
    assert cli.main(["deform", "icosphere:1", "--concept", "a cube", "--iters", "2", "--dtype", dtype, "--device", "cpu",
                     "--out", str(out), "--no-progress"]) == 0
    recorded = json.loads((out / "config.json").read_text())
    assert recorded["dtype"] == dtype and recorded["device"] == "cpu"


def test_auto_dtype_and_device_and_named_errors(monkeypatch, tmp_path, capsys):
    import torch

    from meshup_nb import registry

    monkeypatch.setattr(registry, "native_bfloat16", lambda: False)
    assert registry.resolve_dtype("auto", "cpu") == torch.float32
    monkeypatch.setattr(registry, "native_bfloat16", lambda: True)
    assert registry.resolve_dtype("auto", "cpu") == torch.bfloat16
    assert registry.resolve_dtype("auto", "cuda") == torch.float16
    assert registry.resolve_dtype(torch.float64) == torch.float64
    with pytest.raises(ValueError, match="'float8' is not one of auto"):
        registry.resolve_dtype("float8")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert registry.resolve_device("auto") == torch.device("cpu")
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--device", "gpu0", "--out", str(tmp_path / "o")],
                     capsys)
    assert code == 2 and "device 'gpu0'" in err and "cuda:N" in err
