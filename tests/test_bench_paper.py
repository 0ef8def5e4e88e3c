"""`meshup-nb bench paper`: its metric helpers on inputs with known answers, the held-out
classifier's cache, and a --quick smoke run of the JSON keys and the report's files."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image
from tiny_random import random_tiny_denoiser

from meshup_nb.bench import run_benchmark
from meshup_nb.bench.paper import (
    QUICK,
    ClassifierSettings,
    Planner,
    Runner,
    held_out_classifier,
    leakage,
    mean_displacement,
    model_fingerprint,
    r_at_1,
    rank_match_fraction,
    spearman,
    target_mass,
)


def test_r_at_1_counts_rows_whose_top_class_is_the_label():
    P = np.array([[0.9, 0.1, 0.0], [0.2, 0.5, 0.3], [0.6, 0.3, 0.1], [0.1, 0.1, 0.8]])
    assert r_at_1(P, np.array([0, 1, 1, 2])) == pytest.approx(0.75)
    assert r_at_1(P, np.array([1, 0, 2, 0])) == 0.0
    with pytest.raises(ValueError, match="labels"):
        r_at_1(P, np.array([0, 1]))


def test_rank_match_fraction():
    w = [0.2, 0.4, 0.6, 0.8]
    assert rank_match_fraction([0.1, 0.2, 0.5, 0.9], w) == 1.0
    assert rank_match_fraction([0.1, 0.5, 0.2, 0.9], w) == 0.5  # middle two swapped
    assert rank_match_fraction([0.9, 0.5, 0.2, 0.1], w) == 0.0  # reversed
    assert rank_match_fraction([0.3, 0.3, 0.3, 0.3], w) == 0.0  # all tied: no guess
    assert rank_match_fraction([0.1, 0.3, 0.3, 0.9], w) == 0.5  # a tie costs both tied results
    with pytest.raises(ValueError, match="repeat"):
        rank_match_fraction([0.1, 0.2], [0.5, 0.5])


def test_spearman_known_values():
    assert spearman([1, 2, 3, 4], [1, 4, 9, 16]) == pytest.approx(1.0)  # monotone, not linear
    assert spearman([1, 2, 3, 4], [5, 3, 2, 0]) == pytest.approx(-1.0)
    # d = (1, -1, 1, -1, 0): rho = 1 - 6 * 4 / (5 * 24) = 0.8
    assert spearman([1, 2, 3, 4, 5], [2, 1, 4, 3, 5]) == pytest.approx(0.8)
    assert spearman([0, 0.1, 0.5], [0.2, 0.2, 0.2]) is None  # constant displacement: undefined
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 5, 30), rng.integers(0, 5, 30)  # with ties: average ranks, as scipy
    from scipy.stats import spearmanr

    assert spearman(x, y) == pytest.approx(spearmanr(x, y).statistic)


def test_target_mass_is_the_mean_of_both_probabilities():
    assert target_mass([0.5, 0.2, 0.1], [0.3, 0.6, 0.1]) == pytest.approx((0.8 + 0.8 + 0.2) / 3)
    with pytest.raises(ValueError):
        target_mass([0.5], [0.2, 0.3])


def test_leakage_and_displacement():
    rng = np.random.default_rng(1)
    V0 = rng.normal(size=(40, 3))
    inside = np.zeros(40, dtype=bool)
    inside[:10] = True
    move = np.zeros_like(V0)
    move[inside] = [0.0, 1.0, 0.0]
    move[10:25] = [0.1, 0.0, 0.0]
    move[25:] = [-0.1, 0.0, 0.0]
    assert leakage(V0 + move, V0, inside) == pytest.approx(0.1)
    # a shift of the whole shape is no leakage
    assert leakage(V0 + move + [0.3, -0.2, 0.5], V0, inside) == pytest.approx(0.1)
    assert math.isnan(leakage(V0 + move, V0, np.ones(40, dtype=bool)))
    assert mean_displacement(V0 + move, V0) == pytest.approx((10 * 1.0 + 30 * 0.1) / 40)


def test_held_out_classifier_is_cached_by_its_settings(tmp_path):
    s = ClassifierSettings(meshes_per_word=1, views=2, steps=3, subdivisions=1)
    a, acc = held_out_classifier(s, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("classifier_*.pt"))) == 1 and 0.0 <= acc <= 1.0
    b, acc_b = held_out_classifier(s, cache_dir=tmp_path)
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        # the cached copy is another module: float32 to the last bits its kernels choose
        torch.testing.assert_close(a(x), b(x), rtol=1e-5, atol=1e-5)
    assert acc_b == acc
    held_out_classifier(ClassifierSettings(meshes_per_word=1, views=2, steps=3, subdivisions=1, seed=8), cache_dir=tmp_path)
    assert len(list(tmp_path.glob("classifier_*.pt"))) == 2  # another seed, another classifier


def test_finished_runs_are_cached_by_their_inputs_and_the_model(tmp_path, monkeypatch):
    """A rerun (after an interrupted kernel, or to redraw the report) reads each finished
    deformation back instead of running it; another model or other inputs run afresh."""
    monkeypatch.chdir(tmp_path)  # nothing may be written beside the cache: the working folder stays empty
    den = random_tiny_denoiser(0)
    folder = tmp_path / "cache" / model_fingerprint(den)
    first = Runner(den, QUICK, "cpu", progress=False, cache_dir=folder)
    top = np.flatnonzero(first.sources["icosphere"].vertices[:, 1] > 0.7)
    a = first("icosphere", ["cube"], [1.0])
    local = first("icosphere", ["cone", "cube"], [0.5, 0.5], control={0: top}, overrides=(("roi.proximity", 0.1),))
    assert first.cached_runs == 0 and len(list(folder.glob("run_*.npz"))) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache"]
    again = Runner(den, QUICK, "cpu", progress=False, cache_dir=folder)
    b = again("icosphere", ["cube"], [1.0])
    local_b = again("icosphere", ["cone", "cube"], [0.5, 0.5], control={0: top}, overrides=(("roi.proximity", 0.1),))
    assert again.cached_runs == 2 and b.seconds == a.seconds > 0
    np.testing.assert_array_equal(a.V, b.V)
    np.testing.assert_array_equal(a.V_unmasked, b.V_unmasked)
    assert local_b.localised and set(local_b.masks) == {0}
    np.testing.assert_array_equal(local.masks[0], local_b.masks[0])
    again("icosphere", ["cube"], [1.0], seed=1)
    again("icosphere", ["cone", "cube"], [0.5, 0.5], control={0: top})  # the same run without the override
    assert again.cached_runs == 2 and len(list(folder.glob("run_*.npz"))) == 4  # other inputs: new runs
    assert model_fingerprint(random_tiny_denoiser(1)) != model_fingerprint(den)


def test_the_pool_planner_reads_the_cache_but_never_writes_it(tmp_path):
    """Before the pool runs, the planner lists the runs not yet cached; its placeholders (the
    source itself) must not land in the cache, or the next run would read them back as results."""
    den = random_tiny_denoiser(0)
    folder = tmp_path / "cache"
    Runner(den, QUICK, "cpu", progress=False, cache_dir=folder)("icosphere", ["cube"], [1.0])
    planner = Planner(den, QUICK, "cpu", progress=False, cache_dir=folder)
    planner("icosphere", ["cube"], [1.0])
    placeholder = planner("icosphere", ["cone"], [1.0])
    assert planner.cached_runs == 1 and [p[1] for p in planner.planned] == [("cone",)]
    np.testing.assert_array_equal(placeholder.V, placeholder.V0)
    assert len(list(folder.glob("run_*.npz"))) == 1


def test_only_paper_takes_model_and_report():
    with pytest.raises(SystemExit, match="--report"):
        run_benchmark("solver", quick=True, report="somewhere")


@pytest.mark.slow
def test_paper_bench_quick_keys_and_report(tmp_path):
    env = {**os.environ, "MESHUP_NB_CACHE": str(tmp_path / "cache")}
    report = tmp_path / "report"
    def bench(*extra):
        out = subprocess.run([sys.executable, "-m", "meshup_nb.cli", "bench", "paper", "--quick", "--json", *extra],
                             capture_output=True, text=True, check=True, env=env)
        return json.loads(out.stdout.strip().splitlines()[-1])

    r = bench("--workers", "2", "--report", str(report))
    assert r["settings"]["workers"] == 2 and r["settings"]["counts"]["cached_runs"] == 0
    # one process reads back every run the pool cached, and scores them the same
    again = bench("--workers", "1")
    assert again["settings"]["counts"]["cached_runs"] == again["settings"]["counts"]["runs"] == r["settings"]["counts"]["runs"]
    for name in ("r_precision", "weight_guessing", "interpolation_baseline", "modified_cfg", "roi_ablation", "localisation"):
        assert again[name] == r[name], name
    assert again["settings"]["deformation_s"] == r["settings"]["deformation_s"]
    assert set(r) == {"r_precision", "weight_guessing", "interpolation_baseline", "modified_cfg", "roi_ablation",
                      "localisation", "settings", "seconds"}
    rp = r["r_precision"]
    assert set(rp["icosphere"]["per_word"]) == {"cube", "cone"} and set(rp["cube"]["per_word"]) == {"sphere"}
    assert 0.0 <= rp["overall"] <= 1.0 and rp["n"] == 3
    wg = r["weight_guessing"]
    assert set(wg["per_weight"]) == {"0.2/0.8", "0.4/0.6", "0.6/0.4", "0.8/0.2"} and 0.0 <= wg["overall"] <= 1.0
    ib = r["interpolation_baseline"]
    for method in ("bsd", "interpolation"):
        assert len(ib[method]["p_a"]) == len(ib[method]["p_b"]) == 3
    assert ib["scalar"] == "target_mass" and set(ib["target_mass"]) == {"bsd", "interpolation"}
    assert ib["definition"] and isinstance(ib["bsd_beats_interpolation"], bool)
    mc = r["modified_cfg"]
    assert mc["weights"] == [0.0, 0.5, 1.0]
    # the modified CFG gives exactly zero gradient at weight 0 (paper supplement): the mesh stays put
    assert mc["modified"]["displacement"][0] == 0.0 and mc["standard"]["displacement"][0] > 0.0
    for mode in ("standard", "modified"):
        assert len(mc[mode]["displacement"]) == 3 and "spearman" in mc[mode]
    for source in ("2d", "3d"):
        assert math.isfinite(r["roi_ablation"][source]["leakage"]) and 0 < r["roi_ablation"][source]["mask_fraction"] < 1
        assert r["roi_ablation"][source]["dihedral_deg"] > 0
    for kind in ("single", "two"):
        for prior in ("with_proximity", "without_proximity"):
            assert math.isfinite(r["localisation"][kind][prior]["leakage"])
    assert r["seconds"] > 0 and r["settings"]["quick"] is True and r["settings"]["model"] == "tiny"
    text = (report / "EVALUATION.md").read_text()
    assert "Smoke settings" in text
    for name in ("r_precision", "weight_guessing", "interpolation_baseline", "modified_cfg", "roi_ablation", "localisation"):
        png = report / f"paper_{name}.png"
        assert f"({png.name})" in text
        with Image.open(png) as img:
            assert img.format == "PNG" and img.width > 200


@pytest.mark.slow
def test_paper_bench_runs_an_if_folder_with_the_hub_defaults(tmp_path, monkeypatch):
    """`--model` with a diffusers IF folder (a tiny random one): the same experiments, with the hub
    model's own defaults (no bundled self-blending regulariser) in one process."""
    from diffusers import DDPMScheduler
    from guidance.guidance_components import make_if_unet, make_t5, make_tokenizer

    from meshup_nb.bench import paper

    root = tmp_path / "if"
    make_if_unet().save_pretrained(root / "unet")
    make_t5().save_pretrained(root / "text_encoder")
    make_tokenizer().save_pretrained(root / "tokenizer")
    DDPMScheduler(num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2").save_pretrained(root / "scheduler")
    (root / "model_index.json").write_text(json.dumps({"_class_name": "IFPipeline"}))
    monkeypatch.setattr(paper, "CACHE_DIR", tmp_path / "cache" / "paper_classifier")
    r = paper.run(quick=True, model=str(root), report=tmp_path / "report")
    s = r["settings"]
    assert s["model"] == str(root) and s["bundled"] is None and s["workers"] == 1
    assert r["modified_cfg"]["reg_weight"] is None and s["guidance_scale"] == 100.0  # IF's own default
    assert s["counts"]["runs"] == 21 and len(list((tmp_path / "cache" / "paper_runs").glob("*/run_*.npz"))) == 21
    assert r["modified_cfg"]["modified"]["displacement"][0] == 0.0
    assert "bundled weights" not in (tmp_path / "report" / "EVALUATION.md").read_text()


def test_localised_results_are_drawn_with_their_masks_coloured():
    from meshup_nb.bench.paper_report import GREY, MASK_COLOURS, mask_colours
    from meshup_nb.export import preview_strip
    from meshup_nb.mesh import icosphere

    assert mask_colours({}, 4) is None  # a global result stays plain grey
    colours = mask_colours({0: [True, False, False, False], 1: [False, False, True, False]}, 4)
    np.testing.assert_allclose(colours, [MASK_COLOURS[0], [GREY] * 3, MASK_COLOURS[1], [GREY] * 3])
    sphere = icosphere(2)
    top = sphere.vertices[:, 1] > 0.0
    grey = preview_strip(sphere.vertices, sphere.faces, n_views=1, resolution=48).astype(float)
    tinted = preview_strip(sphere.vertices, sphere.faces, n_views=1, resolution=48,
                           colors=mask_colours({0: top}, len(sphere.vertices))).astype(float)
    # the camera looks down 20 degrees: the top half fills the upper rows, the lowest rows see only the bottom
    upper, lowest = slice(5, 25), slice(37, 43)
    assert (tinted[upper, :, 0] - tinted[upper, :, 2]).max() > 100  # orange: much more red than blue
    assert (grey[lowest] < 250).any()  # the mesh is in those rows ...
    np.testing.assert_allclose(tinted[lowest], grey[lowest], atol=2)  # ... and stays grey there
    assert np.abs(grey[..., 0] - grey[..., 2]).max() <= 2


@pytest.mark.slow
def test_pool_workers_end_when_the_benchmark_is_killed(tmp_path):
    """A benchmark killed outright (SIGKILL: no clean-up runs) leaves no worker deforming on."""
    import signal
    import time

    import psutil

    script = (
        "import dataclasses, torch\n"
        "from meshup_nb.bench.paper import QUICK, deform_in_pool\n"
        "s = dataclasses.replace(QUICK, iterations=100000)\n"
        "deform_in_pool([('icosphere', ('cube',), (1.0,), 0, None, ())], 1, 'tiny', torch.device('cpu'),\n"
        f"                torch.float32, s, {str(tmp_path)!r}, progress=False)\n"
    )
    bench = subprocess.Popen([sys.executable, "-c", script], env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.time() + 120
        workers = []
        while time.time() < deadline and not workers:  # the worker that loads the model and deforms
            workers = [c for c in psutil.Process(bench.pid).children(recursive=True)
                       if "spawn_main" in " ".join(c.cmdline())]
            time.sleep(0.5)
        assert workers, "no pool worker started"
        time.sleep(3)  # well into its run
        os.kill(bench.pid, signal.SIGKILL)
        bench.wait()
        gone, alive = psutil.wait_procs(workers, timeout=20)
        assert not alive, f"workers still running after the benchmark was killed: {[p.pid for p in alive]}"
    finally:
        if bench.poll() is None:
            bench.kill()
