"""`meshup-nb bench NAME --quick --json` prints the keys the issues name, with finite values.

Quick runs only (a few steps): this checks the contract and that every part of a benchmark runs,
not the figures, which belong to the full benchmarks.
"""
import json
import math
import subprocess
import sys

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


def test_deform_bench_keys():
    r = _bench("deform")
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


def test_bench_sections_run_alone_and_unknown_ones_are_named():
    r = _bench("deform", "--only", "resume")
    assert set(r) == {"model", "resume"} and r["model"] == "tiny"
    assert _bench("deform", "--only", "resume", "--model", "tiny-v1")["model"] == "tiny-v1"
    bad = subprocess.run([sys.executable, "-m", "meshup_nb.cli", "bench", "deform", "--only", "nope", "--quick"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "no section nope" in bad.stderr


def test_blend_min_step_is_the_smallest_fall_over_the_whole_fall():
    from meshup_nb.bench.deform import _min_step

    assert _min_step([2.0, 1.5, 1.0, 0.5, 0.0]) == pytest.approx(0.25)
    assert _min_step([2.0, 1.9, 0.1, 0.05, 0.0]) == pytest.approx(0.025)
    assert _min_step([1.0, 1.2, 0.0]) == pytest.approx(-0.2)  # a rise shows as a negative step
    assert _min_step([1.0, 1.0]) == 0.0
