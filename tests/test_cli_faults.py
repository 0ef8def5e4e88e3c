"""The command under faults: Ctrl-C at a random point then --resume, concurrent runs into one
folder, changed arguments or sources on --resume, outputs named like the source, read-only and full
disks, and the bad arguments that used to raise tracebacks (exit 2, one line naming the fix)."""
import errno
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from meshup_nb.cli import main
from meshup_nb.deform_config import denoiser_defaults
from meshup_nb.fileio import LOCK_NAME, locked_folder
from meshup_nb.registry import load_denoiser

TINY = ["--set", "views=1", "--set", "raster_res=32", "--no-progress"]
ROOT = Path(__file__).resolve().parents[1]


def _cli(*args):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "meshup_nb.cli", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _vertices(obj: Path) -> np.ndarray:
    return np.array([[float(x) for x in line.split()[1:4]] for line in obj.read_text().splitlines()
                     if line.startswith("v ")])


@pytest.mark.slow
def test_sigint_at_a_random_point_then_resume_is_bit_identical(tmp_path):
    run = ["deform", "icosphere:1", "--concept", "a cube", "--iters", "30", "--set", "checkpoint_every=7", *TINY]
    full = _cli(*run, "--out", str(tmp_path / "full"))
    cut = _cli(*run, "--out", str(tmp_path / "cut"))
    assert cut.stdout.readline().startswith("Deformer(")  # the run loop is starting
    while not (tmp_path / "cut" / "checkpoint.pt").exists():  # step 7 is done: 23 steps to go
        assert cut.poll() is None, cut.communicate()
        time.sleep(0.02)
    time.sleep(random.Random(os.getpid()).uniform(0.0, 0.5))  # a random point, mid-step or not
    cut.send_signal(signal.SIGINT)
    out, err = cut.communicate(timeout=300)
    assert cut.returncode == 130, (out, err)
    assert "rerun the same command with --resume" in out and "Traceback" not in err
    resumed = _cli(*run, "--out", str(tmp_path / "cut"), "--resume")
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert full.wait(timeout=300) == 0
    a, b = _vertices(tmp_path / "full" / "deformed.obj"), _vertices(tmp_path / "cut" / "deformed.obj")
    assert np.array_equal(a, b) and np.abs(a).max() > 0


def test_a_folder_in_use_is_refused_naming_the_pid_and_a_stale_lock_is_taken_over(tmp_path, capsys):
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / "out").mkdir()
        (tmp_path / "out" / LOCK_NAME).write_text(f"{holder.pid}\n")
        code = main(["deform", "icosphere:1", "--concept", "a cube", "--iters", "1", *TINY, "--out",
                     str(tmp_path / "out"), "--resume"])
        assert code == 2
        assert f"in use by another meshup-nb run (pid {holder.pid})" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    with locked_folder(tmp_path / "out") as lock:  # the holder is dead: its lock is stale, taken over
        assert lock.read_text().strip() == str(os.getpid())
        other = subprocess.run([sys.executable, "-c", f"from meshup_nb.fileio import locked_folder\n"
                                f"with locked_folder({str(tmp_path / 'out')!r}): pass"], cwd=ROOT,
                               capture_output=True, text=True)
        assert other.returncode != 0
        assert f"in use by another meshup-nb run (pid {os.getpid()})" in other.stderr
    assert not (tmp_path / "out" / LOCK_NAME).exists()


def _deform(tmp_path, *extra, out="out"):
    return main(["deform", "icosphere:1", "--concept", "a cube", "--iters", "2", *TINY, "--out",
                 str(tmp_path / out), *extra])


def test_resume_with_other_arguments_says_what_differs(tmp_path, capsys):
    assert _deform(tmp_path, "--set", "checkpoint_every=1") == 0
    capsys.readouterr()
    code = main(["deform", "icosphere:1", "--concept", "a cone", "--iters", "5", *TINY, "--set", "lr=0.01",
                 "--set", "checkpoint_every=1", "--out", str(tmp_path / "out"), "--resume"])
    err = capsys.readouterr().err
    assert code == 2
    assert "concepts: ['a cone'] (checkpoint: ['a cube'])" in err
    default_lr = denoiser_defaults(load_denoiser("tiny"))["lr"]  # the first run's, as it left lr unset
    assert "iterations: 5 (checkpoint: 2)" in err and f"lr: 0.01 (checkpoint: {default_lr})" in err
    # the same arguments resume (a finished run: exported again, the checkpoint untouched)
    ckpt = tmp_path / "out" / "checkpoint.pt"
    before = ckpt.stat().st_mtime_ns
    assert _deform(tmp_path, "--set", "checkpoint_every=1", "--resume") == 0
    assert ckpt.stat().st_mtime_ns == before


def test_resume_refuses_a_source_edited_since_the_interrupt(tmp_path, capsys):
    src = tmp_path / "src.obj"
    from meshup_nb.mesh import icosphere

    icosphere(1).save(src)
    args = ["deform", str(src), "--concept", "a cube", "--iters", "2", *TINY, "--out", str(tmp_path / "out")]
    assert main(args) == 0
    lines = src.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("v "))
    x, y, z = map(float, lines[i].split()[1:4])
    lines[i] = f"v {x + 0.05} {y} {z}"
    src.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert main([*args, "--resume"]) == 2
    assert "changed since checkpoint" in capsys.readouterr().err


def test_no_output_may_replace_a_source_inside_out(tmp_path, capsys):
    from meshup_nb.mesh import icosphere

    out = tmp_path / "out"
    src = out / "deformed_correspondence.ply"
    icosphere(1).save(src)
    before = src.read_bytes()
    code = main(["deform", str(src), "--concept", "a cube", "--iters", "1", *TINY, "--out", str(out), "--overwrite"])
    assert code == 2
    assert "would be written over the source" in capsys.readouterr().err
    assert src.read_bytes() == before


@pytest.mark.parametrize("args, message", [
    (["--iters", "0"], "--iters 0: must be >= 1"),
    (["--iters", "-1"], "--iters -1: must be >= 1"),
    (["--seed", str(2**70)], f"--seed {2**70}: must be >= 0"),
    (["--set", "guidance.guidance_scale=NaN"], "guidance.guidance_scale=nan: must be a finite number"),
    (["--set", "lr=Infinity"], "lr=inf: must be a finite number"),
    (["--set", "checkpoint_every=0"], "checkpoint_every=0: must be >= 1"),
    (["--set", "reg_weight=-1"], "reg_weight=-1.0: must be >= 0"),
    (["--set", "camera.elevation=[40,10]"], "low end above its high end"),
])
def test_bad_settings_fail_up_front_naming_the_setting(tmp_path, capsys, args, message):
    code = main(["deform", "icosphere:1", "--concept", "a cube", *args, "--out", str(tmp_path / "out")])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name, content, message", [
    ("ids.txt", "99999999999999999999\n", "too large to be vertex ids"),
    ("ids.json", "[1, 2", "ids.json is not valid JSON"),
    ("ids.json", "[[1, 2], [3]]", "ids.json must hold a flat list of integer ids"),
    ("ids.npy", "garbage", "ids.npy is not a readable .npy array"),
])
def test_bad_control_files_are_named(tmp_path, capsys, name, content, message):
    (tmp_path / name).write_text(content)
    code = main(["deform", "icosphere:1", "--concept", "a cube", "--control", f"0:{tmp_path / name}",
                 "--out", str(tmp_path / "out")])
    assert code == 2
    assert message in capsys.readouterr().err


def test_two_control_files_for_one_concept_are_refused(tmp_path, capsys):
    (tmp_path / "a.txt").write_text("1 2\n")
    code = main(["deform", "icosphere:1", "--concept", "a cube", "--control", f"0:{tmp_path / 'a.txt'}",
                 "--control", f"0:{tmp_path / 'a.txt'}", "--out", str(tmp_path / "out")])
    assert code == 2
    assert "concept 0 already has a --control file" in capsys.readouterr().err


def test_out_below_a_file_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert _deform(tmp_path, out="file/sub") == 2
    assert "is not a folder" in capsys.readouterr().err


def test_read_only_out_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    real = Path.mkdir

    def read_only(self, *a, **k):  # as a read-only parent folder answers (root ignores chmod)
        if "ro" in self.parts:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *a, **k)

    (tmp_path / "ro").mkdir()
    monkeypatch.setattr(Path, "mkdir", read_only)
    assert _deform(tmp_path, out="ro/out") == 2
    err = capsys.readouterr().err
    assert "Permission denied" in err and "ro/out" in err and "writable" in err


def test_a_full_disk_at_export_is_one_line_and_leaves_no_temporary_file(tmp_path, capsys, monkeypatch):
    from meshup_nb import fileio

    real = Path.write_text

    def full(self, *a, **k):
        if ".tmp" in self.name and self.name.startswith(".metrics"):
            real(self, "{", encoding="utf-8")
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(fileio.Path, "write_text", full)
    assert _deform(tmp_path) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and "disk has space" in err
    names = [p.name for p in (tmp_path / "out").iterdir()]
    assert "metrics.json" not in names and not [n for n in names if ".tmp" in n]


def _square_images(folder: Path) -> Path:
    from PIL import Image

    folder.mkdir()
    for i in range(2):
        img = np.full((40, 40, 3), 255, np.uint8)
        img[10 - i:30 + i, 10 - i:30 + i] = 70
        Image.fromarray(img).save(folder / f"{i}.png")
    return folder


@pytest.mark.slow
def test_image_and_mesh_concepts_from_the_command_line_are_cached_and_resumed(tmp_path, capsys):
    from meshup_nb.mesh import icosphere

    images = _square_images(tmp_path / "imgs")
    icosphere(1).save(tmp_path / "blob.obj")
    args = ["deform", "icosphere:1", "--image-concept", f"square={images}", "--mesh-concept",
            f"blob={tmp_path / 'blob.obj'}", "--concept", "a cube", "--weights", "0.4", "0.3", "0.3",
            "--learn-steps", "1", "--iters", "2", "--set", "checkpoint_every=1", *TINY, "--out", str(tmp_path / "out")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "concept square: learning it" in out and "concept blob: learning it" in out
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    square, blob = config["concepts"][0], config["concepts"][1]
    assert square["kind"] == "image" and re.fullmatch(r"concepts/square-[0-9a-f]{16}\.safetensors", square["artifact"]["path"])
    assert blob["kind"] == "mesh" and len(blob["artifact"]["sha256"]) == 64
    # --resume takes the artifacts the checkpoint names (fingerprint-checked), learning nothing again
    assert main([*args, "--resume"]) == 0
    assert "learning" not in capsys.readouterr().out
    # a new run over the same inputs reuses the cache
    assert main([*args, "--overwrite"]) == 0
    out = capsys.readouterr().out
    assert "concept square: reusing" in out and "concept blob: reusing" in out
    # a checkpointed artifact that changed stops the resume
    (tmp_path / "out" / square["artifact"]["path"]).write_bytes(b"edited")
    assert main([*args, "--resume"]) == 2
    assert "changed since it was recorded" in capsys.readouterr().err


@pytest.mark.slow
def test_source_lora_is_fitted_once_and_reused_on_resume(tmp_path, capsys):
    (tmp_path / "ids.txt").write_text("0 1 2 3\n")
    args = ["deform", "icosphere:1", "--concept", "a cube", "--concept", "a cone", "--control",
            f"0:{tmp_path / 'ids.txt'}", "--source-lora", "fit", "--learn-steps", "1", "--iters", "2", *TINY,
            "--set", "roi.warmup=0", "--out", str(tmp_path / "out")]
    assert main(args) == 0
    assert "concept source_lora: learning it" in capsys.readouterr().out
    assert len(list((tmp_path / "out" / "concepts").glob("source_lora-*.safetensors"))) == 1
    assert main([*args, "--resume"]) == 0
    assert "concept source_lora: reusing" in capsys.readouterr().out


@pytest.mark.slow
def test_keyframes_take_an_image_concept_learned_once_and_recorded_by_file(tmp_path, capsys):
    images = _square_images(tmp_path / "imgs")
    args = ["keyframes", "icosphere:1", "--image-concept", f"square={images}", "--concept", "a cube", "--grid", "1",
            "--learn-steps", "1", "--iters", "1", "--threads", "1", "--dtype", "float32", *TINY,
            "--out", str(tmp_path / "kf")]
    assert main(args) == 0
    assert "concept square: learning it" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "kf" / "manifest.json").read_text())
    square = manifest["concepts"][0]
    assert square["kind"] == "image" and re.fullmatch(r"concepts/square-[0-9a-f]{16}\.safetensors", square["artifact"]["path"])
    assert [k["status"] for k in manifest["keyframes"]] == ["done", "done"]
    # rerunning the finished grid reuses the learned concept and runs nothing
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "concept square: reusing" in out and "0 to run" in out
