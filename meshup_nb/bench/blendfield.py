"""`meshup-nb bench blendfield`: a blend field J(w) trained by BSD in one run, against independent BSD
runs, keyframe grids and vertex interpolation, on the bundled model (issue: "The blend space for real").

Sets: the pairs (cube, cone) and (capsule, cone) and the three words (cube, cone, capsule), from an
icosphere of 1280 faces (``subdivisions`` 3), every independent run at the model's default iterations.

Relative Chamfer of a mesh V to a reference mesh R (``rel_chamfer``): as bench deform's, the
turn-aligned Chamfer distance between surface samples of V and R (every turn of R about the vertical
axis, RMS-normalised points: bench.shapes) over that of the source to R, so 0 is R itself and 1 is
no closer than the sphere. Figures (each with its ``target`` and ``met``):

noise_floor
    rel_chamfer between two independent BSD runs at the same w, seeds 0 and 1 (the seed-1 run is
    the reference), at w_A in {0.3, 0.5, 0.7} for each pair and at four held-out points of the three-word set.
fidelity
    rel_chamfer of the field's mesh at those w to the same seed-1 run; target: at most 1.5 x
    noise_floor at every held-out w (the field's weights are drawn at random: none is a training point).
corners
    at w = e_j, the field's rel_chamfer to the word's reference shape (bench deform's single-word
    figure); target: at most 1.1 x that of an independent single-word run.
cost_ratio
    UNet image evaluations (rows through the UNet, counted by a hook on its forward) of the field
    up to the first evaluation along its run where fidelity meets its target, over those of one
    single-word run at the model's default iterations; targets 2 (two concepts) and 3 (three).
    Beside it in the same units: density-4 keyframes (5 and 15 full runs) and keyframes
    warm-started from their nearest finished neighbour with ``warm_fraction`` of the iterations
    (corners cold), with the fidelity of their interpolation at the held-out w. The field's run is
    planned for ``budget`` single-run units and evaluated ``evaluations`` times along it; its view
    curriculum (late_camera_from, a fraction of the iterations) follows the planned length.
    A keyframe at a corner e_j is word j's single-word run, in both keyframe baselines: BSD at
    e_j is word j's SDS, and the single-word run costs 2 branches where a run of every concept
    at e_j costs n + 2, so the baselines are charged their cheapest corners.
weight_guessing, target_mass, monotone, min_step
    bench paper's held-out classifier on the field's samples: the rank match of p(A)/(p(A)+p(B))
    at the paper's weights 0.2...0.8 (target 0.9); target_mass of the in-betweens at 0.3/0.5/0.7
    against vertex interpolation of the two independent single-word runs (target: at least as
    high, the paper's claim; independent BSD runs' beside it); bench deform's d(A)/d(B) ratios at
    w_A in {0, 0.3, 0.5, 0.7, 1}, whether they fall and their smallest fall (reported).
even_steps
    ShapePath along each pair's edge: largest over smallest root-Chamfer shape change of 10 equal
    slider steps in even mode (target 2) and with the raw weights (reported).
slider_to_mesh_s
    BlendField.vertices (the basis sum of the control sets' solved meshes, which is the solve of
    J(w)) at 20480 faces (icosphere 5), median of
    ``slider_repeats`` weights; target 0.01 s.
file_mb
    the size of each trained field's file (BlendField.save).

Independent runs go through bench paper's run cache (``paper.Runner``, shared with bench paper:
its single-word and cube/cone runs are reused) and, with ``workers`` > 1, its process pool of one
thread per process; fields and warm-started keyframes run in this process and are cached beside
them, keyed by the same model-and-code fingerprint, so a rerun re-scores in seconds.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from meshup_nb.bench.deform import BLEND_WEIGHTS, falling, min_step
from meshup_nb.bench.paper import (
    CACHE_DIR,
    PaperSettings,
    Planner,
    Runner,
    bench_model,
    deform_in_pool,
    held_out_classifier,
    model_fingerprint,
    rank_match_fraction,
    target_mass,
    word_probabilities,
)
from meshup_nb.bench.paper import QUICK as PAPER_QUICK
from meshup_nb.bench.shapes import TURNS, surface_points
from meshup_nb.blendfield import BernsteinField, BlendField, FieldConfig, ShapePath
from meshup_nb.config import replace_path
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.deform_config import resolve_config
from meshup_nb.fileio import atomic_path
from meshup_nb.keyframes import BlendSpace, simplex_grid
from meshup_nb.mesh import icosphere
from meshup_nb.metrics import yaw_aligned_chamfer, yaw_aligned_references
from meshup_nb.models.tiny.shapes import OBJECT_WORDS, shape_mesh
from meshup_nb.registry import dtype_name

# the targets
FIDELITY_TARGET = 1.5  # x noise_floor, at every held-out w
CORNER_TARGET = 1.1  # x an independent single-word run's rel_chamfer
COST_TARGET = {2: 2.0, 3: 3.0}  # single-word runs' UNet images, by concept count
WEIGHT_GUESSING_TARGET = 0.9
EVEN_TARGET = 2.0
SLIDER_TARGET_S = 0.01


@dataclass(frozen=True)
class FieldBenchSettings:
    """Counts of the full run (module docstring); QUICK runs the same code at smoke sizes."""

    iterations: int | None = None  # independent runs: the model's default (issue)
    subdivisions: int = 3  # icosphere(3), 1280 faces (issue)
    pairs: tuple[tuple[str, str], ...] = (("cube", "cone"), ("capsule", "cone"))  # issue: bench deform's pairs
    triple: tuple[str, ...] = ("cube", "cone", "capsule")  # one three-word set: bench deform's words
    held_out_a: tuple[float, ...] = (0.3, 0.5, 0.7)  # w_A (issue)
    # the centroid and a point nearer the first corner: two BSD run pairs (each three-word run
    # costs 5 branches, a single word's 2.5 times)
    triple_held_out: tuple[tuple[float, ...], ...] = ((1 / 3, 1 / 3, 1 / 3), (0.5, 0.25, 0.25))
    seeds: tuple[int, int] = (0, 1)  # noise floor: two independent runs; the second is the reference
    degree: int = 3  # FieldConfig's starting value for a field
    # single-word runs' UNet images the field trains for: twice the two-concept cost target (cost_ratio
    # reads the first of the ``evaluations`` along the run that meets fidelity)
    budget: float = 4.0
    evaluations: int = 8  # fidelity checks along the field's run (the cost_ratio's resolution: budget / 8)
    keyframe_density: int = 4  # issue: density-4 keyframes (5 and 15 runs)
    warm_fraction: float = 0.25  # warm-started keyframes: this share of the iterations
    guess_weights: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)  # bench paper's (Table 2)
    even_steps: int = 10  # issue
    slider_subdivisions: int = 5  # icosphere(5): 20480 faces (issue: 20k)
    slider_repeats: int = 50
    turns: int = TURNS  # rel_chamfer's turns of a reference about the vertical axis (bench.shapes)
    overrides: tuple = ()  # (dotted config path, value) of every run here: none, the model's defaults
    paper: PaperSettings = field(default_factory=PaperSettings)  # classifier and run-cache settings


QUICK = FieldBenchSettings(iterations=2, subdivisions=1, held_out_a=(0.5,), triple_held_out=((1 / 3, 1 / 3, 1 / 3),),
                           budget=2.0, evaluations=2, keyframe_density=2, warm_fraction=0.5, slider_subdivisions=2,
                           slider_repeats=3, turns=4, overrides=(("views", 1), ("render.raster_res", 32)),
                           paper=dataclasses.replace(PAPER_QUICK, subdivisions=1))


def _config(s: FieldBenchSettings, **settings) -> DeformConfig:
    """DeformConfig of ``settings`` with the settings' ``overrides``, as every run here uses."""
    config = DeformConfig(**settings)
    for path, value in s.overrides:
        config = replace_path(config, path, value)
    return config


def _r(x, n: int = 4):
    """x rounded for the JSON; None for a missing or non-finite figure (JSON has no NaN)."""
    return None if x is None or not math.isfinite(x) else round(float(x), n)


class UNetImages:
    """Rows through the UNet's forward while active (a forward pre-hook: every branch, view and
    guidance call counts, whatever batches the guidance forms)."""

    def __init__(self, unet: torch.nn.Module):
        self.unet, self.count, self._handle = unet, 0, None

    def _hook(self, module, args):
        self.count += int(args[0].shape[0])

    def __enter__(self) -> UNetImages:
        self._handle = self.unet.register_forward_pre_hook(self._hook)
        return self

    def __exit__(self, *exc) -> None:
        self._handle.remove()


# --------------------------------------------------------------------------------- distances
class _Chamfer:
    """rel_chamfer against references (a mesh of the run's faces, or a word's reference shape),
    each reference's turned samples and the source's distance to it computed once."""

    def __init__(self, V0: np.ndarray, faces: np.ndarray, turns: int):
        self.V0, self.faces, self.turns, self._refs, self._start = V0, faces, turns, {}, {}

    def _references(self, key, R: np.ndarray | None):
        if key not in self._refs:
            points = surface_points(*shape_mesh(key), seed=1) if R is None else surface_points(R, self.faces, seed=1)
            self._refs[key] = yaw_aligned_references(points, angles=self.turns)
            self._start[key] = yaw_aligned_chamfer(surface_points(self.V0, self.faces), self._refs[key])
        return self._refs[key], self._start[key]

    def distance(self, V: np.ndarray, key, R: np.ndarray | None = None) -> float:
        """Turn-aligned Chamfer of V to reference ``key`` (the mesh R of the run's faces; None: the
        word ``key``'s reference shape)."""
        return float(yaw_aligned_chamfer(surface_points(V, self.faces), self._references(key, R)[0]))

    def rel(self, V: np.ndarray, key, R: np.ndarray | None = None) -> float:
        """rel_chamfer of V to reference ``key``: ``distance`` over the source's (bench deform's
        single-word figure for a word)."""
        return self.distance(V, key, R) / max(self._references(key, R)[1], 1e-12)


# ---------------------------------------------------------------------------------- the sets
def _sets(s: FieldBenchSettings) -> list[tuple[str, tuple[str, ...], list[tuple[float, ...]]]]:
    """(name, words, held-out weights) of each set; weights rounded as bench paper keys its runs."""
    out = [(f"{a}/{b}", (a, b), [(round(wa, 6), round(1 - wa, 6)) for wa in s.held_out_a]) for a, b in s.pairs]
    out.append(("/".join(s.triple), s.triple, [tuple(round(x, 6) for x in w) for w in s.triple_held_out]))
    return out


def _exact(w) -> list[float]:
    """w rescaled to sum to 1 (the field's simplex; the runs' rounded keys sum to 1 within 1e-6)."""
    w = np.asarray(w, dtype=np.float64)
    return (w / w.sum()).tolist()


def _corners(n: int) -> list[tuple[float, ...]]:
    return [tuple(float(x) for x in row) for row in np.eye(n)]


def _independent(runs: Runner, s: FieldBenchSettings) -> dict:
    """Every independent BSD run the figures need, by (words, weights, seed): the noise pairs and
    the single-word runs (also the keyframes' corners, module docstring)."""
    out = {}
    for _, words, held in _sets(s):
        for w in held:
            for seed in s.seeds:
                out[(words, w, seed)] = runs("icosphere", words, w, seed=seed, overrides=s.overrides)
        for word in words:
            out[((word,), (1.0,), 0)] = runs("icosphere", [word], [1.0], overrides=s.overrides)
    return out


# ------------------------------------------------------------------------------------- costs
class _StepImages:
    """UNet images of one step of a plain run, by (words, weights): every step of a run without
    localisation costs the same (views x branches x grad_accum), so one measured step gives them."""

    def __init__(self, den, source, device, s: FieldBenchSettings):
        self.den, self.source, self.device, self.settings, self._cache = den, source, device, s, {}

    def __call__(self, words, weights) -> int:
        key = (tuple(words), tuple(float(w) for w in weights))
        if key not in self._cache:
            d = Deformer(self.source, [f"a {w}" for w in words], list(weights), denoiser=self.den,
                         config=_config(self.settings, iterations=1), device=self.device)
            with UNetImages(self.den.unet) as counter:
                d.step()
            self._cache[key] = counter.count
        return self._cache[key]


# ------------------------------------------------------------------------------ cached runs
def _cache_key(*parts) -> str:
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:20]


def _train_field(den, source, words, held, references, chamfer: _Chamfer, steps: int, s: FieldBenchSettings,
                 device, cache_dir: Path | None) -> BlendField:
    """The field over ``words`` after ``steps`` steps, its meta holding the trace of fidelity (to
    ``references``, seed-1 runs at ``held``) and UNet images at each of ``s.evaluations`` points."""
    key = _cache_key(words, held, steps, s.degree, s.evaluations, s.subdivisions, s.iterations, s.seeds, s.overrides,
                     s.turns)
    path = None if cache_dir is None else cache_dir / f"field_{key}.safetensors"
    if path is not None and path.is_file():
        return BlendField.load(path, source)
    config = _config(s, iterations=steps, field=FieldConfig(degree=s.degree))
    d = Deformer(source, [f"a {w}" for w in words], denoiser=den, config=config, device=device)
    bounds = sorted({max(1, round(steps * (k + 1) / s.evaluations)) for k in range(s.evaluations)})
    trace = []
    t0 = time.perf_counter()
    with UNetImages(den.unet) as counter:
        for bound in bounds:
            d.run(bound - d.step_count, progress=False)
            bf = d.blend_field()
            fid = [chamfer.rel(bf.vertices(_exact(w), source_units=False), (words, w), references[w]) for w in held]
            trace.append({"step": d.step_count, "unet_images": counter.count, "fidelity": [round(f, 5) for f in fid]})
    bf = d.blend_field()
    bf.meta.update(trace=trace, train_s=round(time.perf_counter() - t0, 1), unet_images=trace[-1]["unet_images"])
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        bf.save(path)
        return BlendField.load(path, source)
    return bf


def _warm_keyframes(den, source, words, cold: dict, iterations: int, steps: int, s: FieldBenchSettings, device,
                    cache_dir: Path | None, step_images: _StepImages) -> tuple[np.ndarray, np.ndarray, int]:
    """(weights (K,n), vertices (K,N,3), UNet images) of a density grid whose corners are ``cold``
    ({corner: vertices} of full runs of ``iterations`` steps) and whose other keyframes each start
    from the nearest finished one (its vertices' Jacobians) for ``steps`` steps, nearest-first."""
    grid = simplex_grid(len(words), s.keyframe_density)
    done = dict(cold)
    images = sum(step_images([word], [1.0]) * iterations for word in words)
    pending = [tuple(float(x) for x in w) for w in grid if tuple(float(x) for x in w) not in done]
    while pending:
        # the pending keyframe nearest to a finished one, and that neighbour
        w, near = min(((p, q) for p in pending for q in done),
                      key=lambda pq: (np.linalg.norm(np.subtract(pq[0], pq[1])), pq))
        pending.remove(w)
        key = _cache_key(words, w, near, steps, s.subdivisions, s.iterations, s.overrides)
        path = None if cache_dir is None else cache_dir / f"warm_{key}.npy"
        if path is not None and path.is_file():
            done[w] = np.load(path)
        else:
            d = Deformer(source, [f"a {x}" for x in words], list(w), denoiser=den, config=_config(s, iterations=steps),
                         device=device)
            with torch.no_grad():
                d.J.copy_(d.solver.jacobians_from_vertices(torch.as_tensor(done[near], dtype=d.J.dtype)))
            d.invalidate_vertices()
            d.run(progress=False)
            done[w] = d.result_vertices(source_units=False)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                with atomic_path(path) as tmp:
                    with open(tmp, "wb") as f:
                        np.save(f, done[w])
        images += step_images(words, w) * steps
    W = np.array([tuple(float(x) for x in w) for w in grid])
    return W, np.stack([done[tuple(w)] for w in W.tolist()]), images


# ------------------------------------------------------------------------------------- figures
def _slider_seconds(s: FieldBenchSettings) -> dict:
    """Median seconds of BlendField.vertices on a degree-``s.degree`` two-concept field at
    ``s.slider_subdivisions`` (control sets perturbed, so the solve has work to do)."""
    mesh = icosphere(s.slider_subdivisions)
    f = BernsteinField(2, s.degree, mesh.n_faces)
    with torch.no_grad():
        f.control.add_(0.05 * torch.randn(f.control.shape, generator=torch.Generator().manual_seed(0)))
    bf = BlendField(f, mesh, names=["a", "b"])
    rng = np.random.default_rng(0)
    weights = rng.dirichlet(np.ones(2), size=s.slider_repeats + 3)
    for w in weights[:3]:
        bf.vertices(w)
    times = []
    for w in weights[3:]:
        t0 = time.perf_counter()
        bf.vertices(w)
        times.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as tmp:
        bf.meta.update(concepts=["a", "b"], geometry_hash="", model="", model_fingerprint="")
        size = bf.save(Path(tmp) / "f.safetensors").stat().st_size
    median = float(np.median(times))
    return {"seconds": round(median, 5), "faces": mesh.n_faces, "repeats": len(times), "target": SLIDER_TARGET_S,
            "met": bool(median <= SLIDER_TARGET_S), "file_mb_at_these_faces": round(size / 1e6, 3)}


def _blend_quality(bf: BlendField, words, indep: dict, probs, chamfer: _Chamfer, s: FieldBenchSettings) -> dict:
    """bench paper's classifier and bench deform's ratios on a pair's field (see the module docstring)."""
    a, b = words
    ia, ib = OBJECT_WORDS.index(a), OBJECT_WORDS.index(b)

    def at(wa):
        return bf.vertices([wa, 1.0 - wa], source_units=False)

    scores = []
    for wa in s.guess_weights:
        p = probs(at(wa))
        scores.append(p[ia] / max(p[ia] + p[ib], 1e-12))
    single_a, single_b = indep[((a,), (1.0,), 0)], indep[((b,), (1.0,), 0)]
    space = BlendSpace(np.eye(2), np.stack([single_a.V, single_b.V]), source=chamfer.V0)
    mass = {}
    for name, mesh_at in (("field", at), ("interpolation", lambda wa: space.naive([wa, 1 - wa]).astype(np.float64)),
                          ("bsd", lambda wa: indep[(words, (round(wa, 6), round(1 - wa, 6)), 0)].V)):
        P = [probs(mesh_at(wa)) for wa in s.held_out_a]
        mass[name] = _r(target_mass([p[ia] for p in P], [p[ib] for p in P]))
    ratios = []
    for wa in BLEND_WEIGHTS:
        V = at(wa)
        ratios.append(chamfer.distance(V, a) / chamfer.distance(V, b))
    return {"weight_guessing": {"value": _r(rank_match_fraction(scores, s.guess_weights)),
                                "scores": [_r(x) for x in scores], "w_a": list(s.guess_weights),
                                "target": WEIGHT_GUESSING_TARGET},
            "target_mass": {**mass, "w_a": list(s.held_out_a), "target": "field >= interpolation",
                            "met": bool(mass["field"] >= mass["interpolation"])},
            "ratios": {"values": [_r(x) for x in ratios], "w_a": list(BLEND_WEIGHTS), "monotone": falling(ratios),
                       "min_step": _r(min_step(ratios))}}


def _set_figures(words, held, bf: BlendField, indep, chamfer: _Chamfer, single_images: int,
                 keyframe_cost: float, warm, file_mb: float, s: FieldBenchSettings) -> dict:
    """Every per-set figure of a trained field (see the module docstring)."""
    refs = {w: indep[(words, w, s.seeds[1])].V for w in held}
    noise = [chamfer.rel(indep[(words, w, s.seeds[0])].V, (words, w), refs[w]) for w in held]
    fid = [chamfer.rel(bf.vertices(_exact(w), source_units=False), (words, w), refs[w]) for w in held]
    ratio = [f / max(n, 1e-12) for f, n in zip(fid, noise)]
    reached = next((row for row in bf.meta["trace"]
                    if all(f <= FIDELITY_TARGET * n for f, n in zip(row["fidelity"], noise))), None)
    cost_target = COST_TARGET[len(words)]
    cost = None if reached is None else reached["unet_images"] / single_images
    corners = {}
    for j, word in enumerate(words):
        e = [0.0] * len(words)
        e[j] = 1.0
        field_rel = chamfer.rel(bf.vertices(e, source_units=False), word)
        single_rel = chamfer.rel(indep[((word,), (1.0,), 0)].V, word)
        corners[word] = {"field": _r(field_rel), "single_run": _r(single_rel), "ratio": _r(field_rel / single_rel),
                         "met": bool(field_rel <= CORNER_TARGET * single_rel)}
    W, Vk, warm_images = warm
    space = BlendSpace(W, Vk, source=chamfer.V0)
    warm_fid = [chamfer.rel(space.interpolate(_exact(w)).astype(np.float64), (words, w), refs[w]) for w in held]
    out = {
        "words": list(words), "held_out_w": [list(w) for w in held],
        "noise_floor": {"rel_chamfer": [_r(x) for x in noise], "seeds": list(s.seeds)},
        "fidelity": {"rel_chamfer": [_r(x) for x in fid], "ratio_to_noise": [_r(x) for x in ratio],
                     "target": FIDELITY_TARGET, "met": bool(all(x <= FIDELITY_TARGET for x in ratio)),
                     "trace": bf.meta["trace"]},
        "corners": {"per_word": corners, "target": CORNER_TARGET, "met": all(c["met"] for c in corners.values())},
        "cost_ratio": {"field": _r(cost, 3), "target": cost_target, "met": bool(cost is not None and cost <= cost_target),
                       "field_budget": _r(bf.meta["unet_images"] / single_images, 3),
                       "field_steps": bf.meta["trace"][-1]["step"],
                       "reached_at_step": None if reached is None else reached["step"],
                       "keyframes": _r(keyframe_cost, 3), "keyframe_runs": len(simplex_grid(len(words), 4)),
                       "warm_keyframes": _r(warm_images / single_images, 3),
                       "warm_keyframes_fidelity": [_r(x) for x in warm_fid],
                       "warm_keyframes_ratio_to_noise": [_r(f / max(n, 1e-12)) for f, n in zip(warm_fid, noise)],
                       "single_run_unet_images": single_images},
        "file_mb": file_mb,
        "train_s": bf.meta.get("train_s"),
    }
    return out


@dataclass(frozen=True)
class _Picture:
    """One cell of a picture grid (paper_report.picture_grid): vertices (N,3), faces (F,3), no masks."""

    V: np.ndarray
    faces: np.ndarray
    masks: dict = field(default_factory=dict)


def _picture_rows(words, held, bf: BlendField, indep, warm, chamfer: _Chamfer, faces) -> list:
    """Rows of a set's picture grid at the corners and the held-out w: the field, independent runs
    (the corners' are the single-word runs), the warm keyframes interpolated and, for a pair, vertex
    interpolation of the single-word runs."""
    corners = _corners(len(words))
    points = ([corners[0], *sorted(held, reverse=True), corners[1]] if len(words) == 2 else [*corners, *held])
    singles = [indep[((word,), (1.0,), 0)].V for word in words]
    W, Vk, _ = warm
    keyframes = BlendSpace(W, Vk, source=chamfer.V0)
    naive = BlendSpace(np.eye(len(words)), np.stack(singles), source=chamfer.V0)

    def independent(w):
        return singles[corners.index(w)] if w in corners else indep[(words, w, 0)].V

    def caption(w):
        return "w=" + "/".join(f"{x:g}" for x in np.round(w, 2))

    rows = [("blend field", [(caption(w), _Picture(bf.vertices(_exact(w), source_units=False), faces)) for w in points]),
            ("independent BSD", [(caption(w), _Picture(independent(w), faces)) for w in points]),
            ("warm keyframes", [(caption(w), _Picture(keyframes.interpolate(_exact(w)), faces)) for w in points])]
    if len(words) == 2:
        rows.append(("vertex interpolation", [(caption(w), _Picture(naive.naive(_exact(w)), faces)) for w in points]))
    return rows


def run(quick: bool = False, model: str | None = None, workers: int | None = None,
        report: str | Path | None = None) -> dict:
    """Every figure (module docstring) on ``model`` (None: the bundled model); ``workers``: processes
    for the independent runs (None: one for --quick, else bench paper's ``auto_workers``); ``report``:
    write DIR/BLENDFIELD.md and its picture grids (``blendfield_report``)."""
    t0 = time.perf_counter()
    s = QUICK if quick else FieldBenchSettings()
    model = model or "tiny"
    den, device, dtype, workers = bench_model(model, workers, 1 if quick else None)
    fingerprint = model_fingerprint(den)
    runs_dir = CACHE_DIR.parent / "paper_runs" / fingerprint  # bench paper's: its runs are shared
    own_dir = CACHE_DIR.parent / "blendfield_runs" / fingerprint
    paper = dataclasses.replace(s.paper, iterations=s.iterations, subdivisions=s.subdivisions)
    if workers > 1:
        planner = Planner(den, paper, device, progress=False, cache_dir=runs_dir)
        _independent(planner, s)
        if planner.planned:
            deform_in_pool(planner.planned, min(workers, len(planner.planned)), model, device, dtype, paper, runs_dir,
                            progress=not quick)
    runs = Runner(den, paper, device, progress=not quick, cache_dir=runs_dir)
    indep = _independent(runs, s)
    source = runs.sources["icosphere"]
    first = next(iter(indep.values()))
    V0, faces = first.V0.astype(np.float64), first.faces  # the runs' normalised source (what V is measured in)
    iterations = resolve_config(_config(s, iterations=s.iterations), den).iterations
    step_images = _StepImages(den, source, device, s)
    single_images = step_images([s.pairs[0][0]], [1.0]) * iterations
    clf, clf_accuracy = held_out_classifier(paper.classifier)

    def probs(V):
        return word_probabilities(clf, V, faces, paper.classifier_views)

    chamfer = _Chamfer(V0, faces, s.turns)
    out: dict = {"sets": {}}
    figures = {}
    for name, words, held in _sets(s):
        refs = {w: indep[(words, w, s.seeds[1])].V for w in held}
        field_step = step_images(words, [1.0 / len(words)] * len(words))
        steps = max(1, math.ceil(s.budget * single_images / field_step))
        bf = _train_field(den, source, words, held, refs, chamfer, steps, s, device, own_dir)
        grid = [tuple(float(x) for x in w) for w in simplex_grid(len(words), 4)]
        corners = _corners(len(words))
        keyframe_cost = (sum(step_images(words, w) * iterations for w in grid if w not in corners)
                         + len(words) * single_images) / single_images
        cold = {w: indep[((word,), (1.0,), 0)].V for w, word in zip(corners, words)}
        warm_steps = max(1, round(s.warm_fraction * iterations))
        warm = _warm_keyframes(den, source, words, cold, iterations, warm_steps, s, device, own_dir, step_images)
        with tempfile.TemporaryDirectory() as tmp:
            file_mb = round(bf.save(Path(tmp) / "field.safetensors").stat().st_size / 1e6, 4)
        row = _set_figures(words, held, bf, indep, chamfer, single_images, keyframe_cost, warm, file_mb, s)
        if len(words) == 2:
            quality = _blend_quality(bf, words, indep, probs, chamfer, s)
            path = ShapePath(lambda w, bf=bf: bf.vertices(w, source_units=False), np.eye(2), full=True)
            even = path.step_ratios(s.even_steps)
            quality["even_steps"] = {"even": _r(even["even"]), "raw": _r(even["raw"]), "steps": s.even_steps,
                                     "target": EVEN_TARGET, "met": bool(even["even"] <= EVEN_TARGET)}
            row.update(quality)
        out["sets"][name] = row
        if report is not None:
            figures[name] = _picture_rows(words, held, bf, indep, warm, chamfer, faces)
    pairs = [out["sets"][f"{a}/{b}"] for a, b in s.pairs]
    rows = list(out["sets"].values())
    noise_all = [x for r in rows for x in r["noise_floor"]["rel_chamfer"]]
    out["noise_floor"] = {"max": _r(max(noise_all)), "mean": _r(float(np.mean(noise_all)))}
    out["fidelity"] = {"worst_ratio_to_noise": _r(max(x for r in rows for x in r["fidelity"]["ratio_to_noise"])),
                       "target": FIDELITY_TARGET, "met": all(r["fidelity"]["met"] for r in rows)}
    out["corners"] = {"worst_ratio": _r(max(c["ratio"] for r in rows for c in r["corners"]["per_word"].values())),
                      "target": CORNER_TARGET, "met": all(r["corners"]["met"] for r in rows)}
    out["cost_ratio"] = {name: {k: r["cost_ratio"][k] for k in ("field", "target", "met", "keyframes", "warm_keyframes")}
                         for name, r in out["sets"].items()}
    out["cost_ratio"]["met"] = all(r["cost_ratio"]["met"] for r in rows)
    guesses = [p["weight_guessing"]["value"] for p in pairs]
    out["weight_guessing"] = {"value": _r(float(np.mean(guesses))), "per_pair": guesses,
                              "target": WEIGHT_GUESSING_TARGET, "met": bool(np.mean(guesses) >= WEIGHT_GUESSING_TARGET)}
    out["target_mass"] = {f"{a}/{b}": p["target_mass"] for (a, b), p in zip(s.pairs, pairs)}
    out["target_mass"]["met"] = all(p["target_mass"]["met"] for p in pairs)
    out["monotone"] = {f"{a}/{b}": p["ratios"]["monotone"] for (a, b), p in zip(s.pairs, pairs)}
    out["min_step"] = {f"{a}/{b}": p["ratios"]["min_step"] for (a, b), p in zip(s.pairs, pairs)}
    out["even_steps"] = {f"{a}/{b}": p["even_steps"] for (a, b), p in zip(s.pairs, pairs)}
    out["even_steps"]["met"] = all(p["even_steps"]["met"] for p in pairs)
    slider = _slider_seconds(s)
    out["slider_to_mesh_s"] = slider
    out["file_mb"] = {name: r["file_mb"] for name, r in out["sets"].items()}
    out["settings"] = {"model": den.name, "device": str(device), "dtype": dtype_name(dtype), "quick": quick,
                       "iterations": iterations, "faces": source.n_faces, "degree": s.degree, "budget": s.budget,
                       "evaluations": s.evaluations, "keyframe_density": s.keyframe_density,
                       "warm_fraction": s.warm_fraction, "workers": workers,
                       "classifier_accuracy": _r(clf_accuracy), "cached_runs": runs.cached_runs}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    if report is not None:
        from meshup_nb.bench.blendfield_report import write_report

        write_report(out, figures, Path(report))
    return out
