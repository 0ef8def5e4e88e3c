"""`meshup-nb` command-line errors: each bad input is named and nothing the user had is touched."""
import numpy as np
import pytest

from meshup_nb import cli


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
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--control", str(ids), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "CONCEPT_INDEX:FILE" in err
    code, err = _run(["deform", "icosphere:1", "--concept", "a cube", "--control", f"3:{ids}", "--out", str(tmp_path / "o")], capsys)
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
    (tmp_path / "a.txt").write_text("1, 2\n3")
    np.save(tmp_path / "b.npy", np.array([4, 5]))
    (tmp_path / "c.json").write_text("[6, 7]")
    assert cli._read_ids(str(tmp_path / "a.txt")).tolist() == [1, 2, 3]
    assert cli._read_ids(str(tmp_path / "b.npy")).tolist() == [4, 5]
    assert cli._read_ids(str(tmp_path / "c.json")).tolist() == [6, 7]
    (tmp_path / "d.txt").write_text("x")
    with pytest.raises(cli.CLIError):
        cli._read_ids(str(tmp_path / "d.txt"))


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


def test_set_overrides_deform_config_and_names_bad_keys():
    import argparse

    args = argparse.Namespace(iters=7, seed=3, set=["guidance_scale=20", "t_range=[0.2, 0.9]", "roi.threshold=0.7",
                                                     "masked_solve_outside=identity"])  # the old flat names
    config = cli._config_from_args(args)
    assert (config.iterations, config.seed, config.guidance.guidance_scale) == (7, 3, 20)
    assert (config.guidance.t_min, config.guidance.t_max) == (0.2, 0.9) and config.roi.threshold == 0.7
    assert config.roi.masked_solve_outside == "identity"
    for bad, message in [("guidance=20", "guidance=20: expected a GuidanceConfig object"), ("views", "PATH=VALUE"),
                         ("views=0", "views must be >= 1"), ("roi.threshold=2", "threshold"),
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
        ("lr=fast", "lr='fast': expected float, got str"),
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
