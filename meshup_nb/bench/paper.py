"""`meshup-nb bench paper`: the paper's evidence reproduced on one model (default: the bundled one).

Experiments (paper sections named; the result keys of ``run``):

r_precision
    Table 3's analogue: an icosphere and a second, non-spherical source (a shape-world cube) are
    deformed towards object words one at a time; each result is classified from several renders
    by a shape classifier that never guided or tuned anything (``held_out_classifier``), and R@1
    is the fraction whose most probable word is the prompt's.
weight_guessing
    Table 2's analogue: two targets blended at the paper's four weight pairs (0.2/0.8 ... 0.8/0.2);
    the four results are ranked by p(A) / (p(A) + p(B)), and a result counts as guessed right when
    its rank is its weight's rank (``rank_match_fraction``).
interpolation_baseline
    The shape interpolation baseline (supplement): BSD at w = 0.3 / 0.5 / 0.7 against vertex
    interpolation of the two single-target results (``BlendSpace.naive``), scored by ``target_mass``.
modified_cfg
    The modified-CFG ablation (supplement): self-blending sweeps with the standard and the
    modified CFG; mean displacement per weight and its Spearman correlation with the weight.
roi_ablation
    The 3D ROI ablation (supplement): two localised targets, cross-attention masked by the 3D map
    (``roi.mask_source="3d"``) or by each view's own 2D map ("2d"); leakage and mask fraction.
localisation
    Localised control: leakage of single- and two-target localised runs with and without the
    geodesic proximity prior.

Every run uses the model's default iterations and settings, except where an experiment names the
one it changes. ``run(report=DIR)`` also writes DIR/EVALUATION.md and its picture grids:
``meshup-nb bench paper --json --report docs/`` writes docs/EVALUATION.md (rerun it when the
bundled model changes; ``--quick`` reports are smoke runs and say so).

Counts (PaperSettings): the issue's minimums, 47 global and 5 localised deformations at the
model's default iterations (the bundled model: 300), icosphere of 1280 faces; the second source
covers 4 of its 7 other words. Measured here on the bundled model (tiny2), 2 cores: the 52 runs
took 3672 s of deformation in one process of two threads (median step 0.22 s for a global run,
0.30 s for a localised one), plus ~2.5 min once for the held-out classifier (cached). Two
one-thread processes (``workers``, the default here) ran four 100-step runs in 65-66 s against
79-81 s for one two-thread process, side by side in one session: about 1.2x, which puts the full
run at about 55 min (an estimate from these two measurements, not timed end to end). Every
finished run is cached (``Runner``): an interrupted run resumes, and rewriting the report
(``--report``) re-scores the cached results in seconds.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from meshup_nb.bench.concepts import MESH_REG_WEIGHT
from meshup_nb.config import replace_path
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.deform_config import resolve_config
from meshup_nb.fileio import atomic_path
from meshup_nb.keyframes import BlendSpace
from meshup_nb.mesh import Mesh, icosphere
from meshup_nb.metrics import mean_dihedral_angle
from meshup_nb.models.tiny import PACKAGE_DIR, TinyModelConfig
from meshup_nb.models.tiny.evaluate import ShapeClassifier, classify, train_classifier
from meshup_nb.models.tiny.shapes import OBJECT_WORDS, shape_mesh
from meshup_nb.models.tiny.train import render_shape_views
from meshup_nb.registry import (
    dtype_name,
    load_denoiser,
    registered_loaders,
    resolve_device,
    resolve_dtype,
    restore_loaders,
)

__all__ = ["PaperSettings", "ClassifierSettings", "held_out_classifier", "model_fingerprint", "auto_workers",
           "word_probabilities", "r_at_1", "rank_match_fraction", "spearman", "target_mass", "leakage",
           "mean_displacement", "Runner", "Planner", "deform_in_pool", "bench_model", "run"]

# the held-out classifier and every finished deformation (cached runs: Runner)
CACHE_DIR = Path(os.environ.get("MESHUP_NB_CACHE", Path.home() / ".cache" / "meshup_nb")) / "paper_classifier"

# The paper's numbers the report sets beside ours.
PAPER_R_PRECISION = {"CLIP B/14@336px": 0.8, "CLIP B/16": 0.8, "CLIP B/32": 0.9}  # Table 3, MeshUp
PAPER_R_PRECISION_TEXTDEFORMER = {"CLIP B/14@336px": 0.7, "CLIP B/16": 0.8, "CLIP B/32": 0.8}  # Table 3
# Table 2: share of 21 users who guessed the weights of a Siberian cat / hippo blend, by w_cat
PAPER_WEIGHT_GUESSING = {0.8: 0.857, 0.6: 0.667, 0.4: 0.857, 0.2: 0.905}


@dataclass(frozen=True)
class ClassifierSettings:
    """The held-out shape classifier: trained only here, on renders of the reference shapes."""

    meshes_per_word: int = 48  # 48 x 8 = 384 renders a word: 3072 in all, rendered in ~20 s here
    views: int = 8  # renders per mesh, from the shape world's camera distribution
    steps: int = 1500  # as bench tiny-model's classifier; accuracy 1.0 on fresh reference renders here
    # seeds no tuning classifier uses: bench tiny-model and tiny2.evaluate train with torch seed 0 on
    # renders of every caption (modifiers included) drawn with seeds 101 / 202
    seed: int = 7
    data_seed: int = 4242
    test_seed: int = 4343  # held-out renders for the accuracy the report states
    subdivisions: int = 3  # 1280 faces: as the deformed icospheres


@dataclass(frozen=True)
class PaperSettings:
    """Counts of the full run: the issue's minimums (run counts and step times: module docstring, ``settings``)."""

    iterations: int | None = None  # None: the model's default (issue)
    subdivisions: int = 3  # icosphere source, 1280 faces: the size bench deform's blends use
    words: tuple[str, ...] = OBJECT_WORDS  # Table 3: every object word from the icosphere
    second_source: str = "cube"  # a shape-world mesh that is not a sphere
    # from the cube: a round, an axial, a pointed and a spiky word (4 of its 7 others: fewer runs)
    second_words: tuple[str, ...] = ("sphere", "cylinder", "cone", "star")
    pairs: tuple[tuple[str, str], ...] = (("cube", "cone"), ("capsule", "cone"))  # bench deform's two blend pairs
    guess_weights: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)  # paper, Table 2 (w_A; w_B = 1 - w_A)
    seeds: tuple[int, ...] = (0, 1)  # issue: 2 seeds
    interp_pair: tuple[str, str] = ("cube", "cone")
    interp_weights: tuple[float, ...] = (0.3, 0.5, 0.7)  # issue
    self_blend_word: str = "cone"
    self_blend_weights: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15, 0.3, 0.5, 0.7, 1.0)  # issue (paper's figure: 0-100%)
    local_pair: tuple[str, str] = ("cone", "cube")  # top cap -> cone, bottom cap -> cube
    proximity_on: float = 0.15  # the bundled model's default geodesic prior (deform_config.denoiser_defaults)
    classifier_views: int = 12  # renders a result is classified from (probabilities averaged)
    classifier: ClassifierSettings = field(default_factory=ClassifierSettings)


QUICK = PaperSettings(iterations=2, subdivisions=2, words=("cube", "cone"), second_words=("sphere",),
                      pairs=(("cube", "cone"),), seeds=(0,), self_blend_weights=(0.0, 0.5, 1.0), classifier_views=4,
                      classifier=ClassifierSettings(meshes_per_word=2, views=4, steps=20, subdivisions=2))


# ------------------------------------------------------------------------------------ metrics
def r_at_1(probabilities: np.ndarray, labels: np.ndarray) -> float:
    """Fraction of rows whose most probable class is the label. probabilities : (R,C); labels : (R,) int."""
    P, y = np.asarray(probabilities), np.asarray(labels)
    if P.ndim != 2 or y.shape != (P.shape[0],):
        raise ValueError(f"need probabilities (R,C) and labels (R,), got {P.shape} and {y.shape}")
    return float((P.argmax(1) == y).mean())


def _ranks(values) -> np.ndarray:
    """(n,) average ranks from 1 (ties share the mean of their ranks)."""
    v = np.asarray(values, dtype=np.float64)
    order = np.argsort(v, kind="stable")
    ranks = np.empty(len(v))
    ranks[order] = np.arange(1, len(v) + 1)
    for x in np.unique(v):
        tie = v == x
        ranks[tie] = ranks[tie].mean()
    return ranks


def rank_match_fraction(scores, weights) -> float:
    """Fraction of results whose rank by ``scores`` is their rank by ``weights`` (Table 2's
    "guessed right", with the classifier as the guesser). Tied scores share a rank, which never
    matches a distinct weight's rank: a tie is no guess."""
    s, w = np.asarray(scores, dtype=np.float64), np.asarray(weights, dtype=np.float64)
    if s.shape != w.shape or s.ndim != 1:
        raise ValueError(f"need scores and weights of the same (n,) shape, got {s.shape} and {w.shape}")
    if len(np.unique(w)) != len(w):
        raise ValueError(f"weights {w.tolist()} repeat a value: their ranks are not defined")
    return float((_ranks(s) == _ranks(w)).mean())


def spearman(x, y) -> float | None:
    """Spearman's rank correlation (Pearson's of average ranks); None where either side is constant."""
    rx, ry = _ranks(x), _ranks(y)
    if len(rx) != len(ry) or len(rx) < 2:
        raise ValueError(f"need two sequences of the same length >= 2, got {len(rx)} and {len(ry)}")
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = float(np.sqrt((rx * rx).sum() * (ry * ry).sum()))
    return None if denom == 0 else float((rx * ry).sum() / denom)


def target_mass(p_a, p_b) -> float:
    """Mean over the blend weights of p(A) + p(B): how much of the classifier's belief the two
    targets hold in the in-between results. The paper's claim (supplement, "Shape Interpolation
    Baseline": interpolation lets no new features emerge, BSD does) predicts BSD's blends read as
    the targets more than vertex averages of the two single-target results, which drift towards
    shapes that are neither."""
    a, b = np.asarray(p_a, dtype=np.float64), np.asarray(p_b, dtype=np.float64)
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"need p_a and p_b of the same non-empty shape, got {a.shape} and {b.shape}")
    return float((a + b).mean())


def leakage(final: np.ndarray, source: np.ndarray, inside: np.ndarray) -> float:
    """Mean displacement outside the mask over that inside. final, source : (N,3); inside : (N,) bool.

    The outside's mean offset is removed first: the Poisson solve pins the centroid, not each part,
    so a shape that grows on one side shifts as a whole without deforming there."""
    inside = np.asarray(inside, dtype=bool)
    if inside.all() or not inside.any():
        return float("nan")  # no outside or no inside: leakage is undefined
    offset = (final[~inside] - source[~inside]).mean(0)
    disp = np.linalg.norm(final - source - offset, axis=1)
    return float(disp[~inside].mean() / max(disp[inside].mean(), 1e-12))


def mean_displacement(final: np.ndarray, source: np.ndarray) -> float:
    """Mean vertex displacement |V - V0| (in the Deformer's normalised space: longest side 1)."""
    return float(np.linalg.norm(np.asarray(final) - np.asarray(source), axis=1).mean())


# --------------------------------------------------------------------------------- classifier
def _renders_of(V: np.ndarray, F: np.ndarray, n: int, generator: torch.Generator) -> torch.Tensor:
    return render_shape_views(V, F, n, TinyModelConfig(), generator)


def _reference_renders(settings: ClassifierSettings, seed: int, meshes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Renders of every object word's reference shape with random proportions and turns."""
    rng, g = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    images, labels = [], []
    for k, word in enumerate(OBJECT_WORDS):
        for _ in range(meshes):
            V, Fc = shape_mesh(word, subdivisions=settings.subdivisions, jitter=rng.uniform(0.85, 1.15, size=3))
            a = rng.uniform(0, 2 * np.pi)
            rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            images.append(_renders_of(V @ rot.T, Fc, settings.views, g))
            labels += [k] * settings.views
    return torch.cat(images).clamp(0, 1), torch.tensor(labels)


def held_out_classifier(settings: ClassifierSettings = ClassifierSettings(), cache_dir: Path | None = CACHE_DIR,
                        progress: bool = False) -> tuple[ShapeClassifier, float]:
    """(classifier, accuracy on fresh renders): trained on renders of the bare reference shapes with
    its own seeds (ClassifierSettings), cached under ``cache_dir`` by a fingerprint of the shape
    world, the classifier's code and the settings (None: no cache)."""
    key = hashlib.sha256((PACKAGE_DIR / "shapes.py").read_bytes() + (PACKAGE_DIR / "evaluate.py").read_bytes()
                         + json.dumps(dataclasses.asdict(settings), sort_keys=True).encode()).hexdigest()[:16]
    path = None if cache_dir is None else Path(cache_dir) / f"classifier_{key}.pt"
    if path is not None and path.is_file():
        saved = torch.load(path, weights_only=True)
        model = ShapeClassifier()
        model.load_state_dict(saved["state"])
        return model.eval(), float(saved["accuracy"])
    x, y = _reference_renders(settings, settings.data_seed, settings.meshes_per_word)
    model = train_classifier(x, y, steps=settings.steps, seed=settings.seed, progress=progress)
    tx, ty = _reference_renders(settings, settings.test_seed, max(1, settings.meshes_per_word // 4))
    accuracy = float((classify(model, tx) == ty).float().mean())
    if path is not None:
        with atomic_path(path) as tmp:
            torch.save({"state": model.state_dict(), "accuracy": accuracy}, tmp)
    return model, accuracy


@torch.no_grad()
def word_probabilities(model: ShapeClassifier, V: np.ndarray, F: np.ndarray, views: int, seed: int = 99) -> np.ndarray:
    """(len(OBJECT_WORDS),) class probabilities of a mesh, averaged over ``views`` renders from the
    shape world's camera distribution (the same cameras for every mesh: fixed seed)."""
    images = _renders_of(np.asarray(V, dtype=np.float32), F, views, torch.Generator().manual_seed(seed))
    return torch.softmax(model(images.clamp(0, 1)), dim=1).mean(0).numpy().astype(np.float64)


# ------------------------------------------------------------------------------------ runs
@dataclass
class _Result:
    V: np.ndarray  # (N,3) final vertices, normalised space
    V0: np.ndarray  # (N,3) the normalised source
    faces: np.ndarray
    step_s: float  # median seconds a step
    seconds: float  # the whole run's wall time (when it ran, for a cached result)
    localised: bool
    masks: dict  # localised concept -> (N,) bool 3D mask
    V_unmasked: np.ndarray  # (N,3) without the final masked solve (= V where none applies)


# package code that only reads, scores or shows results: editing it keeps the cached runs
RESULT_READERS = ("bench/*.py", "widgets/*.py", "metrics.py", "export.py", "keyframes/*.py", "cli/*.py")


def model_fingerprint(denoiser) -> str:
    """A short hash of what a deformation's result depends on besides its inputs: the model (name,
    dtype, device type and the weights of its UNet, text encoder and autoencoder: all of a small module's, the
    first and last eight tensors of a large one's, which every fine-tune changes) and the package's
    code a deformation runs (all of it but ``RESULT_READERS``)."""
    h = hashlib.sha256(f"{denoiser.name}|{denoiser.dtype}|{denoiser.device.type}".encode())
    for module in (denoiser.unet, denoiser.text_encoder, denoiser.vae):
        params = list(module.parameters()) if isinstance(module, torch.nn.Module) else []
        if sum(p.numel() for p in params) > 50_000_000:
            params = params[:8] + params[-8:]
        for t in params:
            h.update(t.detach().float().cpu().numpy().tobytes())
    package = Path(__file__).resolve().parents[1]
    for path in sorted(package.rglob("*.py")):
        if not any(path.relative_to(package).match(pattern) for pattern in RESULT_READERS):
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


class Runner:
    """Deformations by (source, prompts, weights, seed, control, config overrides), each run once.

    With ``cache_dir``, each result is also stored there as it finishes (one .npz per run, keyed by
    its inputs; the folder should be per ``model_fingerprint``), and found there on the next run:
    an interrupted benchmark resumes where it stopped, and a report rerun costs no deformation."""

    stores_results = True  # whether a finished run is written to cache_dir

    def __init__(self, denoiser, settings: PaperSettings, device, progress: bool, cache_dir: Path | None = None):
        self.den, self.settings, self.device, self.progress = denoiser, settings, device, progress
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.sources = {"icosphere": icosphere(settings.subdivisions)}
        V, F = shape_mesh(settings.second_source, subdivisions=settings.subdivisions)
        self.sources[settings.second_source] = Mesh.from_arrays(V, F, name=settings.second_source)
        self.results: dict = {}
        self.cached_runs = 0  # results read from cache_dir

    def _cache_path(self, key: tuple) -> Path | None:
        if self.cache_dir is None:
            return None
        s = self.settings
        text = repr((key, s.iterations, s.subdivisions, s.second_source))
        return self.cache_dir / f"run_{hashlib.sha256(text.encode()).hexdigest()[:20]}.npz"

    @staticmethod
    def _save(result: _Result, path: Path) -> None:
        arrays = {"V": result.V, "V0": result.V0, "faces": result.faces, "V_unmasked": result.V_unmasked,
                  "step_s": np.float64(result.step_s), "seconds": np.float64(result.seconds),
                  "localised": np.bool_(result.localised)}
        arrays.update({f"mask_{ci}": m for ci, m in result.masks.items()})
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)

    @staticmethod
    def _load(path: Path) -> _Result:
        with np.load(path) as z:
            masks = {int(k[5:]): z[k] for k in z.files if k.startswith("mask_")}
            return _Result(V=z["V"], V0=z["V0"], faces=z["faces"], step_s=float(z["step_s"]),
                           seconds=float(z["seconds"]), localised=bool(z["localised"]), masks=masks, V_unmasked=z["V_unmasked"])

    def __call__(self, source: str, words, weights, seed: int = 0, control: dict | None = None,
                 overrides: tuple = ()) -> _Result:
        ctrl = None if control is None else {k: tuple(int(i) for i in v) for k, v in control.items()}
        key = (source, tuple(words), tuple(float(w) for w in weights), seed,
               None if ctrl is None else tuple(sorted(ctrl.items())), overrides)
        if key in self.results:
            return self.results[key]
        cached = self._cache_path(key)
        if cached is not None and cached.is_file():
            self.results[key] = self._load(cached)
            self.cached_runs += 1
            return self.results[key]
        result = self._deform(source, words, weights, seed, ctrl, overrides)
        self.results[key] = result
        if cached is not None and self.stores_results:
            self._save(result, cached)
        return result

    def _deform(self, source: str, words, weights, seed: int, ctrl: dict | None, overrides: tuple) -> _Result:
        config = DeformConfig(iterations=self.settings.iterations, seed=seed)
        for field_path, value in overrides:
            config = replace_path(config, field_path, value)
        d = Deformer(self.sources[source], [f"a {w}" for w in words], list(weights), control=ctrl,
                     denoiser=self.den, config=config, device=self.device)
        t0 = time.perf_counter()
        d.run(progress=self.progress)
        seconds = time.perf_counter() - t0
        masks = {ci: d.roi.vertex_mask(ci).cpu().numpy() for ci in d.localized}
        return _Result(V=d.result_vertices(source_units=False), V0=d.mesh.vertices.copy(), faces=d.mesh.faces,
                       step_s=float(np.median([h["seconds"] for h in d.history])), seconds=seconds,
                       localised=bool(d.localized), masks=masks, V_unmasked=d.solve(final=False).double().cpu().numpy())


class Planner(Runner):
    """Runs the experiments' bookkeeping without deforming: records each run not yet in the cache
    (``planned``: the arguments of ``Runner.__call__``) and answers it with the source itself.
    It reads the cache but never writes it: a placeholder is no result."""

    stores_results = False

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.planned: list[tuple] = []

    def _deform(self, source, words, weights, seed, ctrl, overrides) -> _Result:
        self.planned.append((source, tuple(words), tuple(weights), seed, ctrl, overrides))
        V0 = self.sources[source].vertices.astype(np.float64)
        return _Result(V=V0, V0=V0, faces=self.sources[source].faces, step_s=0.0, seconds=0.0,
                       localised=ctrl is not None, masks={ci: np.zeros(len(V0), dtype=bool) for ci in (ctrl or {})},
                       V_unmasked=V0)


_WORKER: dict = {}  # in each pool process: its Runner


def _exit_with(parent: int, poll_s: float = 1.0) -> None:
    """End this process once ``parent`` is gone (the parent pid changes when it dies): a pool
    worker outliving a killed benchmark would go on deforming, unseen, for the rest of its queue."""
    while os.getppid() == parent:
        time.sleep(poll_s)
    os._exit(1)


def _worker_start(model: str, device, dtype, settings: PaperSettings, cache_dir: Path, threads: int,
                  loaders: dict | None = None, parent: int | None = None) -> None:
    # the parent's pid comes from the parent itself: one killed while this worker was still importing
    # would otherwise leave os.getppid() == 1 here, and the watch would wait for init to end
    threading.Thread(target=_exit_with, args=(os.getppid() if parent is None else parent,), daemon=True).start()
    torch.set_num_threads(threads)
    restore_loaders(loaders or {})  # a spawned worker starts with the built-in model names only
    _WORKER["runs"] = Runner(load_denoiser(model, device=device, dtype=dtype), settings, device, progress=False,
                              cache_dir=cache_dir)


def _worker_deform(args: tuple) -> float:
    source, words, weights, seed, ctrl, overrides = args
    return _WORKER["runs"](source, words, weights, seed=seed, control=ctrl, overrides=overrides).seconds


def deform_in_pool(planned: list[tuple], workers: int, model: str, device, dtype, settings: PaperSettings,
                    cache_dir: Path, progress: bool) -> None:
    """Every planned run, ``workers`` processes of one torch thread each; each result lands in
    ``cache_dir`` as it finishes, so an interrupted pool loses only the runs in flight."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm.auto import tqdm

    # the costliest first (localised, then by the number of targets), so no worker is left alone at the end
    order = sorted(planned, key=lambda a: (a[4] is not None, len(a[1])), reverse=True)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_start,
                             initargs=(model, device, dtype, settings, cache_dir, 1, registered_loaders(), os.getpid())) as pool:
        futures = [pool.submit(_worker_deform, args) for args in order]
        try:
            for future in tqdm(as_completed(futures), total=len(futures), desc="bench paper runs", disable=not progress):
                future.result()
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def auto_workers(denoiser, device) -> int:
    """Processes for ``run(workers=None)``: one per CPU core (up to 8) for a bundled model on the
    CPU, where one-thread processes side by side outrun one process's threads on these small
    convolutions (2 cores: 1.2x, module docstring); one otherwise (a GPU, or a model too large to
    hold twice)."""
    if torch.device(device).type != "cpu" or denoiser.bundled is None:
        return 1
    return max(1, min(os.cpu_count() or 1, 8))


def _r(x, n=4):
    return None if x is None or (isinstance(x, float) and not np.isfinite(x)) else round(float(x), n)


def _caps(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Control vertices of the top and the bottom cap of the unit icosphere (|y| > 0.7, as bench deform)."""
    return np.flatnonzero(vertices[:, 1] > 0.7), np.flatnonzero(vertices[:, 1] < -0.7)


# ------------------------------------------------------------------------------ experiments
def _r_precision(runs: Runner, probs, s: PaperSettings, figures: dict) -> dict:
    out, all_p, all_y = {}, [], []
    rows = []
    for source, words in (("icosphere", s.words), (s.second_source, s.second_words)):
        per_word, own, P = {}, {}, []
        cells = []
        for w in words:
            p = probs(runs(source, [w], [1.0]))
            P.append(p)
            per_word[w] = int(OBJECT_WORDS[int(p.argmax())] == w)
            own[w] = _r(p[OBJECT_WORDS.index(w)])
            cells.append((f"{w}: {OBJECT_WORDS[int(p.argmax())]}", runs(source, [w], [1.0])))
        y = np.array([OBJECT_WORDS.index(w) for w in words])
        out[source] = {"per_word": per_word, "p_own": own, "r_at_1": _r(r_at_1(np.array(P), y)),
                       "predicted": {w: OBJECT_WORDS[int(p.argmax())] for w, p in zip(words, P)}}
        all_p += P
        all_y += list(y)
        rows.append((f"from {source}", cells))
    out["overall"] = _r(r_at_1(np.array(all_p), np.array(all_y)))
    out["vocabulary"] = list(OBJECT_WORDS)
    out["n"] = len(all_y)
    figures["r_precision"] = rows
    return out


def _weight_guessing(runs: Runner, probs, s: PaperSettings, figures: dict) -> dict:
    per_pair, per_weight, scores, rows = {}, {w: [] for w in s.guess_weights}, {}, []
    for a, b in s.pairs:
        name, fracs, pair_scores = f"{a}/{b}", [], []
        ia, ib = OBJECT_WORDS.index(a), OBJECT_WORDS.index(b)
        for seed in s.seeds:
            sc, cells = [], []
            for wa in s.guess_weights:
                res = runs("icosphere", [a, b], [wa, round(1 - wa, 6)], seed=seed)
                p = probs(res)
                sc.append(p[ia] / max(p[ia] + p[ib], 1e-12))
                cells.append((f"{a} {wa:.1f}: s={sc[-1]:.2f}", res))
            ranks_ok = _ranks(sc) == _ranks(s.guess_weights)
            for wa, ok in zip(s.guess_weights, ranks_ok):
                per_weight[wa].append(float(ok))
            fracs.append(rank_match_fraction(sc, s.guess_weights))
            pair_scores.append([_r(v) for v in sc])
            rows.append((f"{name} seed {seed}", cells))
        per_pair[name] = _r(float(np.mean(fracs)))
        scores[name] = pair_scores
    overall = float(np.mean([v for vs in per_weight.values() for v in vs]))
    figures["weight_guessing"] = rows
    return {"pairs": [list(p) for p in s.pairs], "weights": [[w, round(1 - w, 6)] for w in s.guess_weights],
            "seeds": list(s.seeds), "per_pair": per_pair,
            "per_weight": {f"{w:.1f}/{1 - w:.1f}": _r(float(np.mean(v))) for w, v in per_weight.items()},
            "overall": _r(overall), "scores": scores,
            "score": "p(A) / (p(A) + p(B)), classifier probabilities averaged over the renders"}


def _interpolation(runs: Runner, probs, s: PaperSettings, figures: dict) -> dict:
    a, b = s.interp_pair
    ia, ib = OBJECT_WORDS.index(a), OBJECT_WORDS.index(b)
    ra, rb = runs("icosphere", [a], [1.0]), runs("icosphere", [b], [1.0])
    space = BlendSpace(np.eye(2), np.stack([ra.V, rb.V]), source=ra.V0)
    bsd, naive = {"p_a": [], "p_b": []}, {"p_a": [], "p_b": []}
    row_bsd, row_naive = [(f"{a} 1.0", ra)], [(f"{a} 1.0", ra)]
    for wa in sorted(s.interp_weights, reverse=True):
        res = runs("icosphere", [a, b], [wa, round(1 - wa, 6)])
        V = space.naive([wa, 1 - wa]).astype(np.float64)
        interp = dataclasses.replace(res, V=V)
        for store, r in ((bsd, res), (naive, interp)):
            p = probs(r)
            store["p_a"].append(_r(p[ia]))
            store["p_b"].append(_r(p[ib]))
        row_bsd.append((f"{a} {wa:.1f}", res))
        row_naive.append((f"{a} {wa:.1f}", interp))
    row_bsd.append((f"{b} 1.0", rb))
    row_naive.append((f"{b} 1.0", rb))
    order = sorted(s.interp_weights, reverse=True)
    mass = {"bsd": _r(target_mass(bsd["p_a"], bsd["p_b"])), "interpolation": _r(target_mass(naive["p_a"], naive["p_b"]))}
    figures["interpolation_baseline"] = [("vertex interpolation", row_naive), ("BSD", row_bsd)]
    return {"pair": [a, b], "w_a": order, "bsd": bsd, "interpolation": naive, "target_mass": mass,
            "scalar": "target_mass",
            "definition": "mean over w_a of p(A) + p(B) (held-out classifier); higher: the blends read as the targets",
            "bsd_beats_interpolation": bool(mass["bsd"] > mass["interpolation"])}


def _modified_cfg(runs: Runner, probs, s: PaperSettings, reg_weight, figures: dict) -> dict:
    out = {"word": s.self_blend_word, "weights": list(s.self_blend_weights), "reg_weight": reg_weight}
    iw = OBJECT_WORDS.index(s.self_blend_word)
    rows = []
    for mode in ("standard", "modified"):
        overrides = (("guidance.cfg", mode),) + ((("reg_weight", reg_weight),) if reg_weight is not None else ())
        disp, pw, cells = [], [], []
        for w in s.self_blend_weights:
            res = runs("icosphere", [s.self_blend_word], [w], overrides=overrides)
            disp.append(mean_displacement(res.V, res.V0))
            pw.append(_r(probs(res)[iw]))
            cells.append((f"{w:.0%}", res))
        out[mode] = {"displacement": [_r(v, 5) for v in disp], "spearman": _r(spearman(s.self_blend_weights, disp)),
                     "p_word": pw}
        rows.append((f"{mode} CFG", cells))
    figures["modified_cfg"] = rows
    return out


def _local_metrics(res: _Result) -> dict:
    inside = np.zeros(len(res.V), dtype=bool)
    for m in res.masks.values():
        inside |= m
    return {"leakage": _r(leakage(res.V, res.V0, inside)), "mask_fraction": _r(float(inside.mean())),
            "leakage_before_masked_solve": _r(leakage(res.V_unmasked, res.V0, inside))}


def _localisation(runs: Runner, s: PaperSettings, default_proximity: float, figures: dict) -> tuple[dict, dict]:
    top, bottom = _caps(runs.sources["icosphere"].vertices)
    a, b = s.local_pair
    loc, rows = {"proximity": s.proximity_on, "single": {}, "two": {}, "prompts": [a, b],
                 "control": {"single": f"{a} at the top cap ({len(top)} vertices)",
                             "two": f"{a} at the top cap, {b} at the bottom cap ({len(bottom)}), 0.5 / 0.5"}}, []
    for name, prox in (("with_proximity", s.proximity_on), ("without_proximity", 0.0)):
        ov = (("roi.proximity", prox),)
        single = runs("icosphere", [a], [1.0], control={0: top}, overrides=ov)
        two = runs("icosphere", [a, b], [0.5, 0.5], control={0: top, 1: bottom}, overrides=ov)
        loc["single"][name] = {**_local_metrics(single), "control_in_mask": _r(float(single.masks[0][top].mean()))}
        loc["two"][name] = _local_metrics(two)
        for kind, res in (("single", single), ("two", two)):
            m = loc[kind][name]
            rows.append((f"{kind}, {name.replace('_', ' ')}", [(f"leakage {m['leakage']}, mask {m['mask_fraction']}", res)]))
    figures["localisation"] = rows
    V0 = runs.sources["icosphere"].vertices
    roi = {"prompts": [a, b], "weights": [0.5, 0.5], "proximity": default_proximity,
           "source_dihedral_deg": _r(mean_dihedral_angle(V0, runs.sources["icosphere"].faces), 3)}
    rows = []
    for source in ("2d", "3d"):  # the paper's figure: 2D maps on top, the 3D map below
        # the model's own prior: on the bundled model the 3D run is localisation's two-target run
        ov = (("roi.proximity", default_proximity),) + ((("roi.mask_source", "2d"),) if source == "2d" else ())
        res = runs("icosphere", [a, b], [0.5, 0.5], control={0: top, 1: bottom}, overrides=ov)
        m = _local_metrics(res)
        # the paper's case for the 3D map is consistency: per-view 2D masks give sharp artifacts
        roi[source] = {"leakage": m["leakage"], "mask_fraction": m["mask_fraction"],
                       "dihedral_deg": _r(mean_dihedral_angle(res.V, res.faces), 3)}
        rows.append((f"{source.upper()} ROI masks", [(f"leakage {m['leakage']}, mask {m['mask_fraction']}", res)]))
    figures["roi_ablation"] = rows
    return roi, loc


# -------------------------------------------------------------------------------------- run
def _experiments(runs: Runner, probs, s: PaperSettings, reg_weight, default_proximity: float) -> tuple[dict, dict]:
    """(results by experiment, picture rows by experiment)."""
    figures: dict = {}
    out = {"r_precision": _r_precision(runs, probs, s, figures),
           "weight_guessing": _weight_guessing(runs, probs, s, figures),
           "interpolation_baseline": _interpolation(runs, probs, s, figures),
           "modified_cfg": _modified_cfg(runs, probs, s, reg_weight, figures)}
    out["roi_ablation"], out["localisation"] = _localisation(runs, s, default_proximity, figures)
    return out, figures


def bench_model(model: str, workers: int | None, default_workers: int | None = None):
    """(denoiser, device, dtype, workers) for a benchmark: the model loaded as the command line
    loads it (float16 on a GPU, bfloat16 on CPUs that compute it natively), and the pool size
    (None: ``default_workers``, else ``auto_workers``)."""
    device = resolve_device("auto")
    dtype = resolve_dtype("auto", device)
    den = load_denoiser(model, device=device, dtype=dtype)
    if workers is None:
        workers = auto_workers(den, device) if default_workers is None else default_workers
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return den, device, dtype, int(workers)


def run(quick: bool = False, model: str | None = None, report: str | os.PathLike | None = None,
        workers: int | None = None) -> dict:
    """All experiments on ``model`` (None: the bundled model, "tiny"); ``report``: write
    EVALUATION.md and the picture grids into that folder; ``workers``: processes that run the
    deformations (None: ``auto_workers``)."""
    t0 = time.perf_counter()
    s = QUICK if quick else PaperSettings()
    model = model or "tiny"
    den, device, dtype, workers = bench_model(model, workers)
    cache_dir = CACHE_DIR.parent / "paper_runs" / model_fingerprint(den)
    defaults = resolve_config(DeformConfig(iterations=s.iterations), den)
    # self-blending moves the mesh by weight only where the regulariser binds (bench concepts):
    # the bundled models get the value measured there; IF/SD keep their own default (the paper's)
    reg_weight = MESH_REG_WEIGHT if den.bundled is not None else None
    proximity = float(defaults.roi.proximity)
    pooled = 0
    if workers > 1:
        planner = Planner(den, s, device, progress=False, cache_dir=cache_dir)
        _experiments(planner, lambda res: np.full(len(OBJECT_WORDS), 1.0 / len(OBJECT_WORDS)), s, reg_weight, proximity)
        pooled = len(planner.planned)
        if planner.planned:
            deform_in_pool(planner.planned, min(workers, pooled), model, device, dtype, s, cache_dir, progress=not quick)
    clf, clf_accuracy = held_out_classifier(s.classifier, progress=not quick)
    runs = Runner(den, s, device, progress=not quick, cache_dir=cache_dir)

    def probs(res: _Result) -> np.ndarray:
        return word_probabilities(clf, res.V, res.faces, s.classifier_views)

    out, figures = _experiments(runs, probs, s, reg_weight, proximity)
    step_global = [r.step_s for r in runs.results.values() if not r.localised]
    step_local = [r.step_s for r in runs.results.values() if r.localised]
    out["settings"] = {
        "model": den.name, "bundled": den.bundled, "device": str(device), "dtype": dtype_name(dtype), "quick": quick,
        "iterations": defaults.iterations,
        "views": defaults.views, "grad_accum": defaults.grad_accum, "guidance_scale": defaults.guidance.guidance_scale,
        "source_faces": runs.sources["icosphere"].n_faces, "second_source": s.second_source,
        "classifier": {**dataclasses.asdict(s.classifier), "accuracy": _r(clf_accuracy),
                       "renders_per_result": s.classifier_views},
        "workers": workers,
        # cached_runs: read back from an earlier call's cache (this call's pool runs are not counted)
        "counts": {"runs": len(runs.results), "cached_runs": runs.cached_runs - pooled, "global_runs": len(step_global),
                   "localised_runs": len(step_local),
                   "words": list(s.words), "second_words": list(s.second_words), "pairs": [list(p) for p in s.pairs],
                   "seeds": list(s.seeds)},
        "step_s": {"global": _r(float(np.median(step_global))), "localised": _r(float(np.median(step_local)))},
        # what the deformations cost when they ran (seconds below is this call's, cache reads included)
        "deformation_s": round(sum(r.seconds for r in runs.results.values()), 1),
    }
    out["seconds"] = round(time.perf_counter() - t0, 1)
    if report is not None:
        from meshup_nb.bench.paper_report import write_report  # here: it imports this module's constants

        write_report(out, figures, Path(report))
    return out
