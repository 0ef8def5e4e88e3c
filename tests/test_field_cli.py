"""`meshup-nb keyframes --field`: one blend field run on the bundled model, exported with its samples,
resumable after a Ctrl-C to the same field, and every option that makes no sense refused in one line
before anything is written."""
import json
import signal

import numpy as np
import pytest
import torch

from meshup_nb.cli import main
from meshup_nb.deform import Deformer
from meshup_nb.mesh import icosphere

SMALL = ["--set", "views=2", "--set", "raster_res=32", "--set", "checkpoint_every=1", "--no-progress"]
RUN = ["keyframes", "icosphere:1", "--concept", "a cube", "--concept", "a cone", "--field", "--iters", "3", *SMALL]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("field") / "run"
    assert main([*RUN, "--out", str(out)]) == 0
    return out


def test_a_field_run_writes_the_field_its_samples_and_its_records(finished):
    for name in ("blend_field.safetensors", "blend_field.glb", "blend_field_path.gif", "metrics.json", "config.json",
                 "checkpoint.pt"):
        assert (finished / name).is_file(), name
    field = Deformer.load_field(finished / "blend_field.safetensors", icosphere(1), concepts=["a cube", "a cone"])
    assert field.n_concepts == 2 and field.field.degree == 3 and field.names == ["cube", "cone"]
    metrics = json.loads((finished / "metrics.json").read_text())
    assert metrics["steps"] == 3 and metrics["field"]["degree"] == 3
    assert metrics["field"]["morph_targets"] == 5 and metrics["field"]["grid"] == 4  # --field's default grid
    config = json.loads((finished / "config.json").read_text())
    assert config["config"]["field"]["degree"] == 3 and config["config"]["iterations"] == 3
    import imageio.v2 as imageio
    import pygltflib

    glb = pygltflib.GLTF2().load(str(finished / "blend_field.glb"))
    assert glb.meshes[0].extras["targetNames"] == ["cube 1.00", "cube 0.75 + cone 0.25", "cube 0.50 + cone 0.50",
                                                   "cube 0.25 + cone 0.75", "cone 1.00"]
    frames = imageio.mimread(finished / "blend_field_path.gif")
    assert len(frames) > 2 and not np.array_equal(frames[0], frames[len(frames) // 2])  # it moves along the path


def test_degree_and_grid_reach_the_run(tmp_path, capsys):
    out = tmp_path / "d1"
    args = ["keyframes", "icosphere:1", "--concept", "a cube", "--concept", "a cone", "--field", "--iters", "1", *SMALL,
            "--degree", "1", "--grid", "2", "--weights", "0.25", "0.75"]
    assert main([*args, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"field: {out / 'blend_field.safetensors'}" in printed
    field = Deformer.load_field(out / "blend_field.safetensors", icosphere(1))
    assert field.field.degree == 1 and field.field.n_controls == 2
    assert field.weights.tolist() == [0.25, 0.75]  # the default weights travel with the field
    assert json.loads((out / "metrics.json").read_text())["field"]["morph_targets"] == 3


def test_an_interrupted_field_run_resumes_to_the_uninterrupted_field(tmp_path, capsys, monkeypatch, finished):
    out = tmp_path / "cut"
    step = Deformer.step

    def interrupted_after_two(self):
        record = step(self)
        if self.step_count == 2:
            signal.raise_signal(signal.SIGINT)  # Ctrl-C: the run stops at this step boundary and checkpoints
        return record

    monkeypatch.setattr(Deformer, "step", interrupted_after_two)
    with pytest.warns(RuntimeWarning, match="interrupted at step 2"):
        assert main([*RUN, "--out", str(out)]) == 130
    assert "rerun the same command with --resume" in capsys.readouterr().out
    assert not (out / "blend_field.safetensors").exists()
    monkeypatch.setattr(Deformer, "step", step)

    assert main([*RUN, "--out", str(out)]) == 2  # an earlier run's folder needs --resume (or --overwrite)
    assert "--resume" in _one_error_line(capsys)
    assert main([*RUN, "--out", str(out), "--resume"]) == 0
    assert json.loads((out / "metrics.json").read_text())["steps"] == 3
    resumed = Deformer.load_field(out / "blend_field.safetensors", icosphere(1))
    whole = Deformer.load_field(finished / "blend_field.safetensors", icosphere(1))
    assert torch.equal(resumed.field.control, whole.field.control)  # one process: bit-identical


def test_resuming_with_another_degree_is_refused(tmp_path, capsys, finished):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(finished, out)
    before = (out / "blend_field.safetensors").read_bytes()
    assert main([*RUN, "--degree", "2", "--out", str(out), "--resume"]) == 2
    line = _one_error_line(capsys)
    assert "field.degree: 2 (checkpoint: 3)" in line and "Repeat the original arguments" in line
    assert (out / "blend_field.safetensors").read_bytes() == before


@pytest.mark.parametrize("extra, message", [
    (["--weights", "0.5", "0.4"], "sum to 0.9, not 1"),
    (["--weights", "1.2", "-0.2"], "< 0; every weight must be >= 0"),
    (["--weights", "1.0"], "got 1 --weights [1.0] for 2 concept(s)"),
    (["--scheduler", "tcp://localhost:8786"], "--scheduler tcp://localhost:8786 spreads keyframes"),
    (["--degree", "0"], "--degree 0: a blend field's degree in w must be >= 1"),
    (["--degree", "2", "--set", "field.degree=3"], "--degree 2 and --set field.degree=3 disagree"),
    (["--set", "field.degree=0"], "--field trains a field of degree >= 1"),
    (["--set", "field.nope=1"], "field.nope"),
    (["--grid", "0"], "--grid must be >= 1"),
])
def test_bad_field_options_are_one_line_and_write_nothing(tmp_path, capsys, extra, message):
    assert main([*RUN, *extra, "--out", str(tmp_path / "o")]) == 2
    assert message in _one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_field_options_without_field_and_a_single_concept_are_refused(tmp_path, capsys):
    grid = ["keyframes", "icosphere:1", "--concept", "a cube", "--concept", "a cone", "--iters", "1", "--no-progress"]
    for extra, message in ((["--degree", "2"], "--degree belong to --field runs"),
                           (["--weights", "0.5", "0.5"], "--weights belong to --field runs")):
        assert main([*grid, *extra, "--out", str(tmp_path / "o")]) == 2
        assert message in _one_error_line(capsys)
    assert main(["keyframes", "icosphere:1", "--concept", "a cube", "--field", "--out", str(tmp_path / "o")]) == 2
    assert "at least two concepts" in _one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_a_field_takes_an_image_concept_through_the_same_inputs(tmp_path, capsys):
    from PIL import Image

    images = tmp_path / "imgs"
    images.mkdir()
    for i in range(2):
        img = np.full((40, 40, 3), 255, np.uint8)
        img[10 - i:30 + i, 10 - i:30 + i] = 70
        Image.fromarray(img).save(images / f"{i}.png")
    out = tmp_path / "img"
    args = ["keyframes", "icosphere:1", "--image-concept", f"square={images}", "--concept", "a cube", "--field",
            "--iters", "2", "--learn-steps", "1", "--set", "views=2", "--set", "raster_res=32", "--no-progress",
            "--out", str(out)]
    assert main(args) == 0
    assert "concept square: learning it" in capsys.readouterr().out
    field = Deformer.load_field(out / "blend_field.safetensors", icosphere(1))
    assert field.names == ["square", "cube"]
    concepts = json.loads((out / "config.json").read_text())["concepts"]
    assert concepts[0]["kind"] == "image" and concepts[0]["artifact"]["path"].startswith("concepts/square-")
    # finished: the resume rebuilds the concept from the file the checkpoint records, runs nothing, exports again
    assert main([*args, "--resume"]) == 0
    assert "step 2/2" in capsys.readouterr().out
    again = Deformer.load_field(out / "blend_field.safetensors", icosphere(1))
    assert torch.equal(again.field.control, field.field.control)
    assert len(list((out / "concepts").glob("square-*.safetensors"))) == 1
