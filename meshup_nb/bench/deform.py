"""`meshup-nb bench deform`: MeshUp end to end on the bundled model (CPU)."""
from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from meshup_nb.bench.painted import painted
from meshup_nb.bench.shapes import distances, surface_points, unit_box_distances, unit_box_references, word_references
from meshup_nb.config import replace_path
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.mesh import icosphere
from meshup_nb.registry import load_denoiser
from meshup_nb.roi import ROIConfig

WORDS = ("cube", "cone", "capsule")
BLEND = ("cube", "cone")
# a second pair, both round about the vertical axis: the cube is the hard word from a sphere
# (its bottom is seen only edge-on, models/tiny2/MODEL_CARD.md)
BLEND_ROUND = ("capsule", "cone")
BLEND_WEIGHTS = (0.0, 0.3, 0.5, 0.7, 1.0)


def _outside_over_inside(d, inside: np.ndarray) -> float:
    """Mean displacement of the final solve outside the 3D mask over that inside."""
    final, src = d.result_vertices(source_units=False), d.mesh.vertices
    offset = (final[~inside] - src[~inside]).mean(0)  # the solve keeps the centroid, not each part
    disp = np.linalg.norm(final - src - offset, axis=1)
    return float(disp[~inside].mean() / max(disp[inside].mean(), 1e-12))


def falling(values) -> bool:
    return bool(all(b < a for a, b in zip(values, values[1:])))


def min_step(values) -> float:
    """The smallest fall between neighbouring values as a fraction of the whole fall (negative when
    some step rises; 0 when nothing falls)."""
    whole = values[0] - values[-1]
    if whole <= 0:
        return 0.0
    return float(min(a - b for a, b in zip(values, values[1:])) / whole)


def blend_ratios(den, source, pair, iterations: int | None, refs, box_refs) -> dict:
    """Deform ``source`` towards the two words of ``pair`` at w_A in BLEND_WEIGHTS (``iterations``
    None: the denoiser's default); d(A)/d(B) per weight (turn-aligned, and unit-box under
    "unit_box"), and whether it falls as w_A rises."""

    a, b = pair
    ratios, box_ratios = [], []
    for wa in BLEND_WEIGHTS:
        d = Deformer(source, [f"a {a}", f"a {b}"], [wa, 1.0 - wa], denoiser=den,
                     config=DeformConfig(iterations=iterations))
        d.run(progress=False)
        dist = distances(surface_points(d.result_vertices(), source.faces), refs)
        box = unit_box_distances(d.result_vertices(), source.faces, box_refs)
        ratios.append(dist[a] / dist[b])
        box_ratios.append(box[a] / box[b])
    return {"ratios": [round(r, 4) for r in ratios], "monotone": falling(ratios),
            "min_step": round(min_step(ratios), 4), "w_a": list(BLEND_WEIGHTS),
            "words": list(pair), "faces": source.n_faces, "iterations": d.config.iterations,
            "unit_box": {"ratios": [round(r, 4) for r in box_ratios], "monotone": falling(box_ratios)}}


SECTIONS = ("single", "blend", "local", "resume", "step_breakdown", "demo", "scaling", "painted")
BREAKDOWN_TARGETS = ("a cube", "a cone", "a capsule")
# icosphere levels 3..7: 1280, 5120, 20480, 81920 and 327680 faces
SCALING_LEVELS = (3, 4, 5, 6, 7)


def single_targets(den, quick: bool) -> dict:
    """Each word alone from a ~5k-face icosphere at the model's default iterations."""
    refs = word_references(WORDS)  # every turn about the vertical axis: see bench.shapes
    source = icosphere(2 if quick else 4)
    start = distances(surface_points(source.vertices, source.faces), refs)
    box_refs = unit_box_references(WORDS)
    box_start = unit_box_distances(source.vertices, source.faces, box_refs)
    rel, own, step_s, box_rel, box_own = [], 0, [], [], 0
    for w in WORDS:
        d = Deformer(source, [f"a {w}"], [1.0], denoiser=den, config=DeformConfig(iterations=4 if quick else None))
        d.run(progress=False)
        dist = distances(surface_points(d.result_vertices(), source.faces), refs)
        rel.append(dist[w] / start[w])
        own += int(min(dist, key=dist.get) == w)
        box = unit_box_distances(d.result_vertices(), source.faces, box_refs)
        box_rel.append(box[w] / box_start[w])
        box_own += int(min(box, key=box.get) == w)
        step_s.append(float(np.median([h["seconds"] for h in d.history])))
    return {"rel_chamfer": [round(r, 4) for r in rel], "own_closest": own, "n": len(WORDS),
            "words": list(WORDS), "step_s": round(float(np.median(step_s)), 4), "faces": source.n_faces,
            "iterations": d.config.iterations,
            "unit_box": {"rel_chamfer": [round(r, 4) for r in box_rel], "own_closest": box_own}}


def _top_cap(mesh) -> np.ndarray:
    return np.flatnonzero(mesh.vertices[:, 1] > 0.7)


def _localised_run(den, mesh, control: np.ndarray, iterations: int, proximity: float | None) -> dict:
    """One localised single-target run: leakage (outside / inside displacement of the final solve),
    the 3D mask's share of the vertices and its IoU with the control region."""
    d = Deformer(mesh, [f"a {WORDS[0]}"], [1.0], control={0: control}, denoiser=den,
                 config=DeformConfig(iterations=iterations, roi=ROIConfig(proximity=proximity)))
    d.run(progress=False)
    inside = d.roi.vertex_mask(0).numpy()
    region = np.zeros(mesh.n_vertices, dtype=bool)
    region[control] = True
    out = {"leakage": _outside_over_inside(d, inside), "mask_vertices": int(inside.sum()),
           "mask_fraction": float(inside.mean()), "iou": float((inside & region).sum() / max((inside | region).sum(), 1)),
           "control_in_mask": float(inside[control].mean())}
    d.config = replace_path(d.config, "roi.masked_solve_outside", "identity")  # the paper's J = I, for comparison
    out["identity_leakage"] = _outside_over_inside(d, inside)
    return out


def localised(den, quick: bool) -> dict:
    """A single target with the top cap (~15% of the vertices) as its control vertices, with the
    model's default ROI and with the paper's pure-attention ROI (roi.proximity=0, no geodesic prior)."""
    small = icosphere(2 if quick else 3)
    top = _top_cap(small)
    iterations = 4 if quick else 150
    default = _localised_run(den, small, top, iterations, None)
    attention = _localised_run(den, small, top, iterations, 0.0)
    return {"local": round(default["leakage"], 4), "local_mask_vertices": default["mask_vertices"],
            "local_control_vertices": len(top), "local_vertices": small.n_vertices,
            "local_control_in_mask": round(default["control_in_mask"], 4),
            "local_identity_outside": round(default["identity_leakage"], 4),
            "local_mask_fraction": round(default["mask_fraction"], 4), "local_iou": round(default["iou"], 4),
            "local_attention_only": round(attention["leakage"], 4),
            "local_attention_only_mask_fraction": round(attention["mask_fraction"], 4),
            "local_attention_only_iou": round(attention["iou"], 4),
            "local_attention_only_control_in_mask": round(attention["control_in_mask"], 4)}


def interrupted_and_resumed(den, quick: bool) -> float:
    """Max vertex difference between a run interrupted at the half and resumed, and an uninterrupted one."""
    small = icosphere(2 if quick else 3)
    top = _top_cap(small)
    n = 4 if quick else 40
    config = DeformConfig(iterations=n, roi=ROIConfig(warmup=0.25))
    with tempfile.TemporaryDirectory() as tmp:
        ck = Path(tmp) / "ck.pt"
        full = Deformer(small, ["a cone", "a cube"], [0.6, 0.4], control={0: top}, denoiser=den, config=config)
        full.run(progress=False)
        half = Deformer(small, ["a cone", "a cube"], [0.6, 0.4], control={0: top}, denoiser=den, config=config,
                        checkpoint=ck)
        half.run(n // 2, progress=False)
        resumed = Deformer.resume(ck, source=small, denoiser=den)
        resumed.run(progress=False)
        return float(np.abs(resumed.vertices - full.vertices).max())


def _mean_phases(records: list[dict]) -> dict[str, float]:
    """Mean seconds per phase over Deformer.history records."""
    return {k: round(float(np.mean([r["phases"][k] for r in records])), 4) for k in records[0]["phases"]}


def step_breakdown(den, quick: bool) -> dict:
    """Seconds per step by phase (Deformer.history's ``phases``) for 1, 2 and 3 targets at equal
    weights, plain and with the top cap as the first concept's control vertices, on a 1280-face
    icosphere at the model's default views; and the step-time ratios of 2 targets over 1 and 3 over 2.
    One target at weight 1 is plain SDS (two UNet branches); N targets blend with N + 2."""
    source = icosphere(2 if quick else 3)
    warm, measured = (1, 1) if quick else (2, 8)
    out = {}
    for kind in ("plain", "localised"):
        rows = {}
        for n in (1, 2, 3):
            control = {0: _top_cap(source)} if kind == "localised" else None
            d = Deformer(source, list(BREAKDOWN_TARGETS[:n]), [1.0 / n] * n, control=control, denoiser=den,
                         config=DeformConfig(iterations=100, roi=ROIConfig(warmup=0.0)))
            for _ in range(warm):
                d.step()
            records = [d.step() for _ in range(measured)]
            row = dict(_mean_phases(records), total=round(float(np.mean([r["seconds"] for r in records])), 4))
            rows[str(n)] = row
        out[kind] = rows
    ratios = {kind: {"2/1": round(rows["2"]["total"] / rows["1"]["total"], 3),
                     "3/2": round(rows["3"]["total"] / rows["2"]["total"], 3)} for kind, rows in out.items()}
    return {"step_breakdown": dict(out, faces=source.n_faces, views=d.config.views, steps=measured),
            "extra_target_ratio": dict(ratios["plain"], localised=ratios["localised"])}


def demo_seconds(quick: bool, model: str | None = None) -> float:
    """Wall seconds of ``meshup-nb demo`` (both runs, model loading included) in a fresh process, on
    ``model`` (None: the demo's default, the bundled model)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "meshup_nb.cli", "demo", "--out", tmp, "--no-progress"] + (["--quick"] if quick else [])
        cmd += ["--model", model] if model else []
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        return round(time.perf_counter() - t0, 1)


def _scaling_child(level: int, steps: int) -> dict:
    """One size of ``scaling``, in its own process so its peak RSS is its own."""
    den = load_denoiser("tiny")
    source = icosphere(level)
    t0 = time.perf_counter()
    d = Deformer(source, ["a cube"], [1.0], denoiser=den, config=DeformConfig(iterations=100))
    setup = time.perf_counter() - t0
    first = d.step()["seconds"]  # lazily built state (pixel maps, caches) lands here
    records = [d.step() for _ in range(steps)]
    phases = _mean_phases(records)
    return {"faces": source.n_faces, "vertices": source.n_vertices, "setup_s": round(setup, 3),
            "first_step_s": round(first, 3), "step_s": round(float(np.mean([r["seconds"] for r in records])), 4),
            "phases": phases, "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def scaling(quick: bool) -> dict:
    """s/step, set-up seconds and peak RSS of a single target with 8 views from ~1k to ~300k faces,
    each size in a fresh process."""
    levels, steps = ((1, 2), 1) if quick else (SCALING_LEVELS, 4)
    rows = []
    for level in levels:
        code = ("import json; from meshup_nb.bench.deform import _scaling_child; "
                f"print(json.dumps(_scaling_child({level}, {steps})))")
        done = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    return {"rows": rows, "steps": steps}


def run(quick: bool = False, only: Sequence[str] | None = None, model: str | None = None, report=None) -> dict:
    """Every section, or those named in ``only`` (see SECTIONS), on ``model`` (None: the default
    bundled model "tiny"; "tiny-v1", or a folder of exported second-generation weights). ``demo_s``
    times the command as a user runs it (``meshup-nb demo --model``). ``report``: a folder for the
    painted section's page (bench.painted)."""
    chosen = list(SECTIONS) if not only else list(only)
    unknown = sorted(set(chosen) - set(SECTIONS))
    if unknown:
        raise ValueError(f"bench deform has no section {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    den = load_denoiser(model or "tiny")
    out = {"model": den.name}
    if "single" in chosen:
        out["single"] = single_targets(den, quick)
    if "blend" in chosen:
        # two-concept blends at the model's default iterations, as a user's blend gets: d(A)/d(B)
        # should fall as w_A rises (at 150 the pure cube is not there yet)
        small = icosphere(2 if quick else 3)
        refs, box_refs = word_references(WORDS), unit_box_references(WORDS)
        iters = 4 if quick else None
        out["blend"] = blend_ratios(den, small, BLEND, iters, refs, box_refs)
        out["blend_round"] = blend_ratios(den, small, BLEND_ROUND, iters, refs, box_refs)
    if "local" in chosen:
        out.update(localised(den, quick))
    if "resume" in chosen:
        out["resume"] = interrupted_and_resumed(den, quick)
    if "step_breakdown" in chosen:
        out.update(step_breakdown(den, quick))
    if "demo" in chosen:
        out["demo_s"] = demo_seconds(quick, model)
    if "scaling" in chosen:
        out["scaling"] = scaling(quick)
    if "painted" in chosen:
        out["painted"] = painted(den, quick, report=report)
    elif report is not None:
        raise ValueError("bench deform --report writes the painted section's page: add painted to --only")
    return out
