"""Keyframe folders reused the wrong way (another --grid, another source, a manifest from before
newer settings), Ctrl-C to the process group, a huge --grid, and KeyframeSet.open on a file."""
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from meshup_nb.cli import OWNER_MARK, main
from meshup_nb.deform import DeformConfig
from meshup_nb.keyframes import KeyframeSet, read_manifest, simplex_grid, simplex_grid_size
from meshup_nb.mesh import Mesh, icosphere

ROOT = Path(__file__).resolve().parents[1]
# what `--iters 1 --set views=1 --set raster_res=32` gives the CLI
CFG = DeformConfig(iterations=1, views=1, raster_res=32)
CLI = ["--concept", "a cube", "--concept", "a cone", "--iters", "1", "--set", "views=1", "--set", "raster_res=32",
       "--no-progress"]


@pytest.fixture(scope="module")
def grid2(tmp_path_factory):
    """A finished --grid 2 folder over icosphere(1), as `meshup-nb keyframes` leaves it."""
    folder = tmp_path_factory.mktemp("grid2") / "kf"
    source = folder.parent / "source.obj"
    icosphere(1).save(source)
    ks = KeyframeSet(Mesh.load(source), ["a cube", "a cone"], simplex_grid(2, 2), folder, config=CFG)
    with ThreadPoolExecutor(1) as pool:
        ks.run(pool, progress=False)
    (folder / OWNER_MARK).write_text("written by meshup-nb\n")
    return folder


@pytest.fixture
def kf(grid2, tmp_path):
    shutil.copy(grid2.parent / "source.obj", tmp_path / "source.obj")
    shutil.copytree(grid2, tmp_path / "kf")
    return tmp_path / "kf"


@pytest.mark.parametrize("grid", ["4", "1"])
def test_another_grid_is_refused_naming_the_folders_grid_and_the_manifest_is_kept(kf, grid, capsys):
    before = (kf / "manifest.json").read_bytes()
    assert main(["keyframes", str(kf.parent / "source.obj"), *CLI, "--grid", grid, "--out", str(kf)]) == 2
    err = capsys.readouterr().err
    assert "--grid 2" in err and f"--grid {grid}" in err and "Traceback" not in err
    assert (kf / "manifest.json").read_bytes() == before  # the finished keyframes stay recorded
    assert main(["keyframes", str(kf.parent / "source.obj"), *CLI, "--grid", "2", "--out", str(kf)]) == 0
    assert "3 keyframes, 0 to run" in capsys.readouterr().out


def test_another_grid_through_the_python_api_writes_nothing(kf):
    before = (kf / "manifest.json").read_bytes()
    ks = KeyframeSet(Mesh.load(kf.parent / "source.obj"), ["a cube", "a cone"], simplex_grid(2, 4), kf, config=CFG)
    with pytest.raises(ValueError, match=r"3 keyframes of grid 2 .*not the 5 of grid 4"):
        ks.run(ThreadPoolExecutor(1), progress=False)
    assert (kf / "manifest.json").read_bytes() == before
    read_manifest(kf / "manifest.json")


def test_another_source_with_the_same_vertex_count_is_refused(kf, capsys):
    before = (kf / "manifest.json").read_bytes()
    squashed = icosphere(1)
    Mesh.from_arrays(squashed.vertices * [1.0, 1.0, 0.5], squashed.faces).save(kf.parent / "source.obj")
    assert main(["keyframes", str(kf.parent / "source.obj"), *CLI, "--grid", "2", "--out", str(kf)]) == 2
    err = capsys.readouterr().err
    assert "another source mesh" in err and "source.obj" in err
    assert (kf / "manifest.json").read_bytes() == before
    with pytest.raises(ValueError, match="another source mesh"):
        KeyframeSet.open(kf, source=kf.parent / "source.obj").vertices()


def test_a_manifest_without_the_source_hash_is_read_and_gains_it(kf):
    manifest = json.loads((kf / "manifest.json").read_text())
    recorded = manifest.pop("source_sha256")
    (kf / "manifest.json").write_text(json.dumps(manifest))
    ks = KeyframeSet.open(kf)
    assert ks.pending() == []
    ks.run(ThreadPoolExecutor(1), progress=False)
    assert json.loads((kf / "manifest.json").read_text())["source_sha256"] == recorded


def test_a_manifest_from_before_the_newer_settings_resumes(kf):
    manifest = json.loads((kf / "manifest.json").read_text())
    config = manifest["config"]
    for section, key in [(config, "grad_accum"), (config, "reg_norm"), (config["guidance"], "timesteps"),
                         (config["roi"], "mask_source"), (config["roi"], "mask_edges")]:
        del section[key]
    (kf / "manifest.json").write_text(json.dumps(manifest))
    source = Mesh.load(kf.parent / "source.obj")
    assert KeyframeSet(source, ["a cube", "a cone"], simplex_grid(2, 2), kf, config=CFG).pending() == []
    # a run that does change one of them is still another run
    with pytest.raises(ValueError, match=r"config differs: grad_accum 2 \(folder: 1\)"):
        KeyframeSet(source, ["a cube", "a cone"], simplex_grid(2, 2), kf,
                    config=DeformConfig(iterations=1, views=1, raster_res=32, grad_accum=2)).pending()
    with pytest.raises(ValueError, match=r"config differs: iterations 3 \(folder: 1\)"):
        KeyframeSet(source, ["a cube", "a cone"], simplex_grid(2, 2), kf,
                    config=DeformConfig(iterations=3, views=1, raster_res=32)).pending()


def test_a_huge_grid_is_refused_at_once_naming_the_count(tmp_path, capsys):
    assert main(["keyframes", "icosphere:1", *CLI, "--grid", "100000", "--out", str(tmp_path / "kf")]) == 2
    err = capsys.readouterr().err
    assert "--grid 100000 means 100001 keyframes" in err and "--grid 999 or less" in err
    assert not (tmp_path / "kf").exists()
    assert main(["keyframes", "icosphere:1", *CLI, "--concept", "a ball", "--grid", "100", "--out",
                 str(tmp_path / "kf")]) == 2
    err = capsys.readouterr().err
    assert "--grid 100 means 5151 keyframes" in err and "for 3 concepts" in err and "--grid 43 or less" in err


def test_simplex_grid_enumerates_compositions_directly():
    for n, d, full in itertools.product((1, 2, 3, 4), (1, 2, 3, 5), (True, False)):
        brute = sorted((np.array(c) / d for c in itertools.product(range(d + 1), repeat=n)
                        if sum(c) == d or (not full and sum(c) <= d)), key=lambda p: tuple(-p))
        grid = simplex_grid(n, d, full=full)
        np.testing.assert_array_equal(grid, np.array(brute))
        assert len(grid) == simplex_grid_size(n, d, full=full)
    line = simplex_grid(2, 100000)  # (grid+1)^n = 10^10 tuples if filtered
    assert line.shape == (100001, 2)
    np.testing.assert_allclose(line[:, 0], np.arange(100000, -1, -1) / 100000, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match=r"simplex_grid\(5, 1000\) has 42084793751 points"):
        simplex_grid(5, 1000)


def test_open_on_a_file_names_the_problem(kf, tmp_path):
    with pytest.raises(ValueError, match="is a file, not a keyframe folder"):
        KeyframeSet.open(kf / "keyframe_000.npy")
    assert KeyframeSet.open(kf / "manifest.json").folder == kf  # the manifest itself names its folder
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no manifest.json"):
        KeyframeSet.open(tmp_path / "empty")


def _alive_in_session(sid: int) -> list[int]:
    """Processes of session ``sid`` that have not exited (zombies waiting for init are gone)."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, _, _, session = stat.read_text().rsplit(")", 1)[1].split()[:4]
        except (OSError, ValueError):
            continue
        if int(session) == sid and state != "Z":
            alive.append(int(stat.parent.name))
    return alive


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads the process table from /proc")
@pytest.mark.parametrize("presses", [1, 2])  # a second Ctrl-C ends the workers at once
def test_ctrl_c_to_the_process_group_exits_130_leaves_no_process_and_resumes(tmp_path, presses):
    out = tmp_path / "kf"
    sets = ["--set", "views=2", "--set", "raster_res=32", "--set", "checkpoint_every=1"]
    # --grid 1 on one worker: one keyframe runs while the other waits in the pool's queue
    run = ["keyframes", "icosphere:1", "--concept", "a cube", "--concept", "a cone", "--grid", "1", "--iters", "6",
           *sets, "--threads", "1", "--no-progress", "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "meshup_nb.cli", *run], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    while not (out / "keyframe_000.ckpt.pt").is_file():  # the first keyframe has taken a step
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    for _ in range(presses):
        os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C in a terminal: the command and its workers
        time.sleep(0.2)
    stdout, stderr = proc.communicate(timeout=300)
    if proc.returncode == 0:
        pytest.fail("the grid finished before the interrupt; raise --iters")  # pragma: no cover
    assert proc.returncode == 130, stderr
    assert "interrupted;" in stdout and "Traceback" not in stderr, stderr
    deadline = time.monotonic() + 60
    while _alive_in_session(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _alive_in_session(proc.pid) == []
    # the manifest reads; every keyframe file in the folder is one it records (none started after the Ctrl-C)
    manifest = read_manifest(out / "manifest.json")
    done = {k["file"] for k in manifest["keyframes"] if k["status"] == "done"}
    assert {p.name for p in out.glob("keyframe_*.npy")} == done
    assert len(done) < 2
    ks = KeyframeSet(icosphere(1), ["a cube", "a cone"], simplex_grid(2, 1), out,
                     config=DeformConfig(iterations=6, views=2, raster_res=32, checkpoint_every=1))
    assert len(ks.pending()) == 2 - len(done)
    with ThreadPoolExecutor(1) as pool:
        ks.run(pool, progress=False)  # resumes the interrupted keyframe from its checkpoint
    assert ks.pending() == [] and not list(out.glob("*.ckpt.pt"))
