"""`meshup-nb bench NAME --quick --json` prints the keys the issues name, with finite values.

Quick runs only (a few steps): this checks the contract and that every part of a benchmark runs,
not the figures, which belong to the full benchmarks.
"""
import json
import math
import subprocess
import sys

import numpy as np
import pytest


def _bench(name: str, *extra: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "meshup_nb.cli", "bench", name, "--quick", "--json", *extra],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _finite_list(values, n):
    return isinstance(values, list) and len(values) == n and all(math.isfinite(v) for v in values)


def test_concepts_bench_keys():
    r = _bench("concepts")
    assert math.isfinite(r["image.rel_chamfer"]) and r["image.inversion_s"] > 0
    assert _finite_list(r["mesh.rel_chamfer"], 3) and isinstance(r["mesh.monotone"], bool)
    assert r["mesh.lora_s"] > 0 and len(r["mesh.rel_chamfer_per_seed"]) == 3


def test_deform_bench_keys(tmp_path):
    r = _bench("deform", "--report", str(tmp_path))
    page = (tmp_path / "PAINTED.md").read_text()  # the painted section's page and its picture
    assert "Smoke settings" in page and "(painted_weights.png)" in page and (tmp_path / "painted_weights.png").is_file()
    single, blend = r["single"], r["blend"]
    assert _finite_list(single["rel_chamfer"], 3) and 0 <= single["own_closest"] <= single["n"] == 3
    assert single["step_s"] > 0 and _finite_list(single["unit_box"]["rel_chamfer"], 3)
    assert _finite_list(blend["ratios"], 5) and isinstance(blend["monotone"], bool)
    assert _finite_list(blend["unit_box"]["ratios"], 5) and _finite_list(r["blend_round"]["ratios"], 5)
    assert math.isfinite(r["local"]) and r["resume"] == pytest.approx(0.0, abs=1e-5)
    for kind in ("plain", "localised"):
        for n in ("1", "2", "3"):
            row = r["step_breakdown"][kind][n]
            assert set(row) == {"solve", "render", "roi", "unet", "backward", "other", "total"}
            assert sum(v for k, v in row.items() if k != "total") == pytest.approx(row["total"], abs=1e-3)
    assert math.isfinite(r["blend"]["min_step"]) and math.isfinite(r["local_attention_only"])
    assert 0 <= r["local_attention_only_mask_fraction"] <= 1 and 0 <= r["local_attention_only_iou"] <= 1
    assert 0 <= r["local_iou"] <= 1
    ratios = r["extra_target_ratio"]
    assert ratios["2/1"] > 0 and ratios["3/2"] > 0 and ratios["localised"]["2/1"] > 0
    assert r["demo_s"] > 0
    rows = r["scaling"]["rows"]
    assert [row["faces"] for row in rows] == sorted(row["faces"] for row in rows) and len(rows) == 2
    assert all(row["step_s"] > 0 and row["setup_s"] > 0 and row["peak_rss_mb"] > 0 for row in rows)
    _check_painted(r["painted"])


def _check_painted(p):
    for name in ("ramp", "two_region"):
        share = p["band_share"][name]
        assert _finite_list(share["band_weight"], 5) and _finite_list(share["band_share"], 5)
        assert all(0 <= s <= 1 for s in share["band_share"]) and share["band_weight"][0] < share["band_weight"][-1]
        assert share["spearman"] is None or -1 <= share["spearman"] <= 1
        assert share["top_minus_bottom"] == pytest.approx(share["band_share"][-1] - share["band_share"][0], abs=2e-4)
        assert set(share["met"]) == {"spearman", "top_minus_bottom"} and all(isinstance(v, bool) for v in share["met"].values())
    assert p["band_share"]["two_region"]["band_weight"][0] == 0 and p["band_share"]["two_region"]["band_weight"][-1] == 1
    ratio = p["step_ratio"]
    assert ratio["maps_step_s"] > 0 and ratio["scalar_step_s"] > 0 and isinstance(ratio["met"], bool)
    assert ratio["ratio"] == pytest.approx(ratio["maps_step_s"] / ratio["scalar_step_s"], rel=1e-2)
    assert p["words"] == ["cube", "cone"] and p["iterations"] == 2 and p["cached_runs"] == 0  # --quick: no cache


def test_bench_sections_run_alone_and_unknown_ones_are_named():
    r = _bench("deform", "--only", "resume")
    assert set(r) == {"model", "resume"} and r["model"] == "tiny"
    assert _bench("deform", "--only", "resume", "--model", "tiny-v1")["model"] == "tiny-v1"
    bad = subprocess.run([sys.executable, "-m", "meshup_nb.cli", "bench", "deform", "--only", "nope", "--quick"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "no section nope" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "meshup_nb.cli", "bench", "deform", "--only", "resume", "--quick",
                          "--report", "x"], capture_output=True, text=True)
    assert bad.returncode != 0 and "add painted to --only" in bad.stderr


def test_band_share_recovers_the_per_vertex_mix_of_the_two_single_word_runs():
    from meshup_nb.bench.painted import band_share, height_bands, mixing_shares, ramp_map

    rng = np.random.default_rng(0)
    V = rng.normal(size=(400, 3))
    d_a, d_b = rng.normal(size=(400, 3)), rng.normal(size=(400, 3))
    w = ramp_map(V)[:, 0]
    np.testing.assert_allclose(mixing_shares(w[:, None] * d_a + (1 - w[:, None]) * d_b, d_a, d_b), w, atol=1e-12)
    beyond = mixing_shares(2.0 * d_a - d_b, d_a, d_b)  # alpha = 2 and alpha = -1 clip to [0, 1]
    np.testing.assert_array_equal(beyond, 1.0)
    np.testing.assert_array_equal(mixing_shares(-d_a + 2.0 * d_b, d_a, d_b), 0.0)
    assert np.isnan(mixing_shares(d_a, d_a, d_a)).all()  # no difference to explain: undefined
    r = band_share(w[:, None] * d_a + (1 - w[:, None]) * d_b, d_a, d_b, w, height_bands(V))
    assert r["spearman"] == pytest.approx(1.0) and r["met"] == {"spearman": True, "top_minus_bottom": True}
    np.testing.assert_allclose(r["band_share"], r["band_weight"], atol=1e-4)
    zero = np.zeros_like(d_b)
    flat = band_share(0.5 * d_a, d_a, zero, w, height_bands(V))  # every vertex exactly half and half
    assert flat["spearman"] is None and flat["top_minus_bottom"] == pytest.approx(0.0, abs=1e-4)
    assert flat["met"] == {"spearman": False, "top_minus_bottom": False}


def test_blend_min_step_is_the_smallest_fall_over_the_whole_fall():
    from meshup_nb.bench.deform import min_step

    assert min_step([2.0, 1.5, 1.0, 0.5, 0.0]) == pytest.approx(0.25)
    assert min_step([2.0, 1.9, 0.1, 0.05, 0.0]) == pytest.approx(0.025)
    assert min_step([1.0, 1.2, 0.0]) == pytest.approx(-0.2)  # a rise shows as a negative step
    assert min_step([1.0, 1.0]) == 0.0


def test_blendfield_bench_keys(tmp_path):
    r = _bench("blendfield", "--report", str(tmp_path))
    page = (tmp_path / "BLENDFIELD.md").read_text()
    assert "Smoke settings" in page and "## Which to use" in page
    for name in ("cube_cone", "capsule_cone", "cube_cone_capsule"):  # one picture grid per set, linked
        assert (tmp_path / f"blendfield_{name}.png").stat().st_size > 0 and f"(blendfield_{name}.png)" in page
    for key in ("fidelity", "corners", "weight_guessing", "target_mass", "even_steps", "slider_to_mesh_s"):
        assert isinstance(r[key]["met"], bool), key
    assert r["fidelity"]["target"] == 1.5 and r["corners"]["target"] == 1.1 and r["slider_to_mesh_s"]["target"] == 0.01
    assert set(r["sets"]) == {"cube/cone", "capsule/cone", "cube/cone/capsule"} == set(r["file_mb"])
    for name, row in r["sets"].items():
        n = len(row["held_out_w"])
        assert _finite_list(row["noise_floor"]["rel_chamfer"], n) and _finite_list(row["fidelity"]["ratio_to_noise"], n)
        cost = row["cost_ratio"]
        assert cost["target"] == (3.0 if name.count("/") == 2 else 2.0) and cost["keyframe_runs"] in (5, 15)
        assert cost["keyframes"] > cost["warm_keyframes"] > 0 and cost["single_run_unet_images"] > 0
        images = [t["unet_images"] for t in row["fidelity"]["trace"]]
        assert images == sorted(images) and images[0] > 0  # counted through the UNet, cumulative
        assert set(row["corners"]["per_word"]) == set(row["words"]) and r["file_mb"][name] > 0
    for pair in ("cube/cone", "capsule/cone"):
        assert isinstance(r["monotone"][pair], bool) and math.isfinite(r["min_step"][pair])
        assert math.isfinite(r["even_steps"][pair]["even"]) and r["even_steps"][pair]["raw"] > 0
        assert r["target_mass"][pair]["field"] > 0 and r["target_mass"][pair]["interpolation"] > 0
    assert 0 <= r["weight_guessing"]["value"] <= 1 and r["slider_to_mesh_s"]["seconds"] > 0


def test_sds_bench_keys():
    r = _bench("sds")
    roof = r["roofline"]

    def positive(x):
        return isinstance(x, (int, float)) and math.isfinite(x) and x > 0

    low = {"ratio_bf16": "bfloat16", "ratio_fp16": "float16"}
    measured = ["float32"] + [low[k] for k in low if k in roof]
    assert len(measured) <= 2 and roof["threads"] >= 1 and "bfloat16" in roof["cpu"]
    assert roof["unet"]["images"] == 16 and roof["gemm"]["n"] == 512 and roof["encoder"]["views"] == 8
    for dtype in measured:
        unet = roof["unet"][dtype]
        assert positive(unet["gflop"]) and positive(unet["s"]) and positive(unet["gflops"]) and positive(roof["gemm"][dtype])
        assert unet["gflops"] == pytest.approx(unet["gflop"] / unet["s"], rel=2e-3)
    assert roof["unet"]["float32"]["gflop"] == pytest.approx(roof["unet"][measured[-1]]["gflop"])  # same call
    enc, step = roof["encoder"], roof["step"]
    assert positive(enc["gflop"]) and positive(enc["s"]) and enc["gflops"] == pytest.approx(enc["gflop"] / enc["s"], rel=2e-3)
    # the step runs (at least) the counted UNet call and the encoder's forward and backward
    assert step["gflop"] >= 0.99 * (roof["unet"]["float32"]["gflop"] + enc["gflop"]) and positive(step["s"])
    assert roof["ratio"] == pytest.approx(roof["unet"]["float32"]["gflops"] / roof["gemm"]["float32"], rel=1e-3)
    for key, dtype in low.items():
        if key in roof:
            assert roof[key] == pytest.approx(roof["unet"][dtype]["gflops"] / roof["gemm"][dtype], rel=1e-3)
    assert roof["step_ratio"] == pytest.approx(step["gflop"] / roof["gemm"]["float32"] / step["s"], rel=2e-3)
