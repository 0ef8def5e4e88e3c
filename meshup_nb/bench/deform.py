"""`meshup-nb bench deform`: MeshUp end to end on the bundled model (CPU)."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from meshup_nb.bench.shapes import distances, surface_points, unit_box_distances, unit_box_references, word_references
from meshup_nb.config import replace_path
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.mesh import icosphere
from meshup_nb.registry import load_denoiser
from meshup_nb.roi import ROIConfig

WORDS = ("cube", "cone", "capsule")
BLEND = ("cube", "cone")
# a second pair, both round about the vertical axis: the cube is the hard word from a sphere
# (it needs the full default run with its views from above, MODEL_CARD.md)
BLEND_ROUND = ("capsule", "cone")
BLEND_WEIGHTS = (0.0, 0.3, 0.5, 0.7, 1.0)


def _outside_over_inside(d, inside: np.ndarray) -> float:
    """Mean displacement of the final solve outside the 3D mask over that inside."""
    final, src = d.result_vertices(source_units=False), d.mesh.vertices
    offset = (final[~inside] - src[~inside]).mean(0)  # the solve keeps the centroid, not each part
    disp = np.linalg.norm(final - src - offset, axis=1)
    return float(disp[~inside].mean() / max(disp[inside].mean(), 1e-12))


def _falling(values) -> bool:
    return bool(all(b < a for a, b in zip(values, values[1:])))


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
    return {"ratios": [round(r, 4) for r in ratios], "monotone": _falling(ratios), "w_a": list(BLEND_WEIGHTS),
            "words": list(pair), "faces": source.n_faces, "iterations": d.config.iterations,
            "unit_box": {"ratios": [round(r, 4) for r in box_ratios], "monotone": _falling(box_ratios)}}


def run(quick: bool = False) -> dict:

    den = load_denoiser("tiny")
    refs = word_references(WORDS)  # every turn about the vertical axis: see bench.shapes
    iters = 4 if quick else None  # None: the bundled model's default iterations
    # None: the bundled model's default, as a user's blend gets; at 150 the pure cube (w_A = 1) is
    # not there yet (ratios 0.2189 at w_A 0.7, 0.2697 at 1)
    blend_iters = 4 if quick else None
    local_iters = 4 if quick else 150

    # single targets on a ~5k-face icosphere
    source = icosphere(2 if quick else 4)
    start = distances(surface_points(source.vertices, source.faces), refs)
    box_refs = unit_box_references(WORDS)
    box_start = unit_box_distances(source.vertices, source.faces, box_refs)
    rel, own, step_s, box_rel, box_own = [], 0, [], [], 0
    for w in WORDS:
        d = Deformer(source, [f"a {w}"], [1.0], denoiser=den, config=DeformConfig(iterations=iters))
        d.run(progress=False)
        dist = distances(surface_points(d.result_vertices(), source.faces), refs)
        rel.append(dist[w] / start[w])
        own += int(min(dist, key=dist.get) == w)
        box = unit_box_distances(d.result_vertices(), source.faces, box_refs)
        box_rel.append(box[w] / box_start[w])
        box_own += int(min(box, key=box.get) == w)
        step_s.append(float(np.median([h["seconds"] for h in d.history])))
        single_iterations = d.config.iterations

    # two-concept blends: d(A)/d(B) should fall as w_A rises
    small = icosphere(2 if quick else 3)
    blend = blend_ratios(den, small, BLEND, blend_iters, refs, box_refs)
    blend_round = blend_ratios(den, small, BLEND_ROUND, blend_iters, refs, box_refs)

    # localised single target: control vertices on the top cap
    top = np.flatnonzero(small.vertices[:, 1] > 0.7)
    d = Deformer(small, [f"a {WORDS[0]}"], [1.0], control={0: top}, denoiser=den,
                 config=DeformConfig(iterations=local_iters))
    d.run(progress=False)
    inside = d.roi.vertex_mask(0).numpy()
    local = _outside_over_inside(d, inside)
    d.config = replace_path(d.config, "roi.masked_solve_outside", "identity")  # the paper's J = I, for comparison
    local_identity = _outside_over_inside(d, inside)

    # interrupted at the half and resumed == uninterrupted
    n = 4 if quick else 40
    with tempfile.TemporaryDirectory() as tmp:
        ck = Path(tmp) / "ck.pt"
        full = Deformer(small, ["a cone", "a cube"], [0.6, 0.4], control={0: top}, denoiser=den,
                        config=DeformConfig(iterations=n, roi=ROIConfig(warmup=0.25)))
        full.run(progress=False)
        half = Deformer(small, ["a cone", "a cube"], [0.6, 0.4], control={0: top}, denoiser=den,
                        config=DeformConfig(iterations=n, roi=ROIConfig(warmup=0.25)), checkpoint=ck)
        half.run(n // 2, progress=False)
        resumed = Deformer.resume(ck, source=small, denoiser=den)
        resumed.run(progress=False)
        resume = float(np.abs(resumed.vertices - full.vertices).max())

    return {
        "single": {"rel_chamfer": [round(r, 4) for r in rel], "own_closest": own, "n": len(WORDS),
                   "words": list(WORDS), "step_s": round(float(np.median(step_s)), 4), "faces": source.n_faces,
                   "iterations": single_iterations,
                   "unit_box": {"rel_chamfer": [round(r, 4) for r in box_rel], "own_closest": box_own}},
        "blend": blend,
        "blend_round": blend_round,
        "local": round(local, 4),
        "local_mask_vertices": int(inside.sum()),
        "local_control_vertices": len(top),
        "local_vertices": small.n_vertices,
        "local_control_in_mask": round(float(inside[top].mean()), 4),
        "local_identity_outside": round(local_identity, 4),
        "resume": resume,
    }
