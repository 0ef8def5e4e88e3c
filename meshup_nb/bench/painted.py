"""`meshup-nb bench deform --only painted`: painted weight maps on the bundled model.

From icosphere(3), (cube, cone) painted as a smooth ramp (w_cube 1 at the top to 0 at the
bottom, w_cone = 1 - w_cube) and as two regions (top half cube, bottom half cone), beside
single-word cube and cone runs from the same source and seed, all at the model's default
iterations.

- ``band_share``: in each of 5 height bands, how much of the painted run's per-vertex displacement
  the cube run's explains against the cone run's: per vertex the least-squares alpha of
  d_painted ~ alpha d_cube + (1 - alpha) d_cone, clipped to [0, 1], averaged over the band. Targets:
  Spearman(band weight, band share) >= 0.9 and top-band minus bottom-band share >= 0.5.
- ``step_ratio``: seconds per step with the ramp's maps over scalar weights (0.5, 0.5), the two
  runs stepped in turn in one process (medians). Target <= 1.1.

The four deformations of a full run are cached by their inputs under the model's fingerprint
(``bench.paper.model_fingerprint``), as ``bench paper``'s are: a rerun reads them back.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.deform_config import resolve_config
from meshup_nb.fileio import atomic_path
from meshup_nb.mesh import icosphere

__all__ = ["PAIR", "BANDS", "TARGETS", "ramp_map", "two_region_map", "height_bands", "mixing_shares", "band_share",
           "painted", "map_colours", "write_report"]

PAIR = ("cube", "cone")
BANDS = 5
TARGETS = {"spearman": 0.9, "top_minus_bottom": 0.5, "step_ratio": 1.1}


def _heights(vertices: np.ndarray) -> np.ndarray:
    """(N,) height in [0, 1] over the mesh (+y is up: the cameras' convention)."""
    y = np.asarray(vertices, dtype=np.float64)[:, 1]
    return (y - y.min()) / max(y.max() - y.min(), 1e-12)


def ramp_map(vertices: np.ndarray) -> np.ndarray:
    """(N, 2) (w_cube, w_cone): w_cube from 1 at the top to 0 at the bottom, w_cone its complement."""
    h = _heights(vertices)
    return np.stack([h, 1.0 - h], axis=1)


def two_region_map(vertices: np.ndarray) -> np.ndarray:
    """(N, 2) (w_cube, w_cone): the top half all cube, the bottom half all cone."""
    top = (_heights(vertices) > 0.5).astype(np.float64)
    return np.stack([top, 1.0 - top], axis=1)


def height_bands(vertices: np.ndarray, bands: int = BANDS) -> np.ndarray:
    """(N,) band 0 (bottom) .. bands-1 (top) of equal height."""
    return np.minimum((_heights(vertices) * bands).astype(np.int64), bands - 1)


def mixing_shares(d_mix: np.ndarray, d_a: np.ndarray, d_b: np.ndarray) -> np.ndarray:
    """(N,) per vertex the alpha in [0, 1] minimising ||d_mix - (alpha d_a + (1 - alpha) d_b)||^2
    (the unconstrained optimum, clipped); NaN where d_a and d_b are the same and alpha is undefined."""
    diff = d_a - d_b
    norm = (diff * diff).sum(axis=1)
    defined = norm > 1e-18 * max(float(norm.max(initial=0.0)), 1e-30)
    alpha = np.full(len(norm), np.nan)
    alpha[defined] = ((d_mix - d_b) * diff).sum(axis=1)[defined] / norm[defined]
    return np.clip(alpha, 0.0, 1.0)


def band_share(d_mix: np.ndarray, d_a: np.ndarray, d_b: np.ndarray, w_a: np.ndarray, bands: np.ndarray) -> dict:
    """Per height band the mean weight of A and the mean share of A (``mixing_shares``); their
    Spearman correlation and top-band minus bottom-band share, each with whether it meets its target."""
    from meshup_nb.bench.paper import spearman

    alpha = mixing_shares(d_mix, d_a, d_b)
    n = int(bands.max()) + 1
    weight = [float(w_a[bands == k].mean()) for k in range(n)]
    share = [float(np.nanmean(alpha[bands == k])) if np.isfinite(alpha[bands == k]).any() else float("nan")
             for k in range(n)]
    rho = spearman(weight, share) if np.isfinite(share).all() else None
    gap = share[-1] - share[0]
    return {"band_weight": [round(w, 4) for w in weight], "band_share": [round(s, 4) for s in share],
            "spearman": None if rho is None else round(rho, 4), "top_minus_bottom": round(gap, 4),
            "undefined_vertices": int(np.isnan(alpha).sum()),
            "met": {"spearman": rho is not None and rho >= TARGETS["spearman"],
                    "top_minus_bottom": bool(gap >= TARGETS["top_minus_bottom"])}}


class _Runs:
    """Final and source vertices (normalised space) of each deformation, by its inputs; cached on disk
    under ``cache_dir`` (None: not at all)."""

    def __init__(self, den, source, config: DeformConfig, cache_dir):
        self.den, self.source, self.config, self.cache_dir = den, source, config, cache_dir
        self.cached = 0

    def __call__(self, words: tuple[str, ...], weights=None, maps: np.ndarray | None = None) -> tuple:
        key = repr((self.source.n_vertices, self.source.n_faces, words, weights,
                    None if maps is None else hashlib.sha256(maps.astype(np.float32).tobytes()).hexdigest(),
                    self.config.to_dict()))
        name = f"run_{hashlib.sha256(key.encode()).hexdigest()[:20]}.npz"
        path = None if self.cache_dir is None else self.cache_dir / name
        if path is not None and path.is_file():
            self.cached += 1
            with np.load(path) as z:
                return z["V"], z["V0"]
        d = Deformer(self.source, [f"a {w}" for w in words], weights, weight_maps=maps, denoiser=self.den,
                     config=self.config)
        d.run(progress=False)
        V, V0 = d.result_vertices(source_units=False), d.mesh.vertices.copy()
        if path is not None:
            with atomic_path(path) as tmp, open(tmp, "wb") as f:
                np.savez(f, V=V, V0=V0)
        return V, V0


def _step_ratio(den, source, maps: np.ndarray, config: DeformConfig, warm: int, steps: int) -> dict:
    """Median seconds per step with ``maps`` and with their pair at scalar weights (0.5, 0.5),
    stepped in turn so that both see the same machine load."""
    words = [f"a {w}" for w in PAIR]
    scalar = Deformer(source, words, [0.5, 0.5], denoiser=den, config=config)
    painted = Deformer(source, words, weight_maps=maps, denoiser=den, config=config)
    seconds: dict[str, list[float]] = {"scalar": [], "maps": []}
    for k in range(warm + steps):
        for name, d in (("scalar", scalar), ("maps", painted)):
            record = d.step()
            if k >= warm:
                seconds[name].append(record["seconds"])
    s, m = float(np.median(seconds["scalar"])), float(np.median(seconds["maps"]))
    ratio = m / s
    return {"ratio": round(ratio, 4), "maps_step_s": round(m, 4), "scalar_step_s": round(s, 4), "steps": steps,
            "met": bool(ratio <= TARGETS["step_ratio"])}


def painted(den, quick: bool, report=None) -> dict:
    """The painted-weights figures (module docstring) on ``den``; ``quick``: icosphere(1), 2 views,
    2 iterations and no cache, a smoke run of every part; ``report``: a folder for PAINTED.md and
    its picture (``write_report``)."""
    source = icosphere(1 if quick else 3)
    config = DeformConfig(iterations=2, views=2) if quick else DeformConfig()
    cache_dir = None
    if not quick:
        from meshup_nb.bench.paper import CACHE_DIR, model_fingerprint

        cache_dir = CACHE_DIR.parent / "paint_runs" / model_fingerprint(den)
    runs = _Runs(den, source, config, cache_dir)
    t0 = time.perf_counter()
    V_cube, V0 = runs(PAIR[:1], [1.0])
    V_cone, _ = runs(PAIR[1:], [1.0])
    d_cube, d_cone = V_cube - V0, V_cone - V0
    bands = height_bands(V0)
    shares, results = {}, {}
    for name, maps in (("ramp", ramp_map(V0)), ("two_region", two_region_map(V0))):
        V, _ = runs(PAIR, maps=maps)
        shares[name] = band_share(V - V0, d_cube, d_cone, maps[:, 0], bands)
        results[name] = (V, maps)
    runs_s = time.perf_counter() - t0
    ratio = _step_ratio(den, source, ramp_map(V0), DeformConfig(iterations=100, views=2) if quick
                        else DeformConfig(iterations=100), *((1, 2) if quick else (2, 10)))
    iterations = resolve_config(config, den).iterations
    out = {"band_share": shares, "step_ratio": ratio, "words": list(PAIR), "bands": BANDS,
           "vertices": source.n_vertices, "faces": source.n_faces, "iterations": iterations, "seed": config.seed,
           "targets": dict(TARGETS), "cached_runs": runs.cached, "runs_s": round(runs_s, 1), "quick": quick}
    if report is not None:
        write_report(out, {"cube": V_cube, "cone": V_cone}, results, V0, source.faces, Path(report))
    return out


PAGE, PICTURE = "PAINTED.md", "painted_weights.png"


@dataclass(frozen=True)
class _Picture:
    """A cell of paper_report.picture_grid: vertices (N,3), faces (F,3) and albedo (N,3)."""

    V: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    masks: dict = field(default_factory=dict)


def map_colours(w_cube: np.ndarray) -> np.ndarray:
    """(N,3) albedo of a map: the cube's weight from blue (0, all cone) to orange (1, all cube)."""
    from meshup_nb.bench.paper_report import MASK_COLOURS

    t = np.asarray(w_cube, dtype=np.float64)[:, None]
    return t * np.asarray(MASK_COLOURS[0]) + (1.0 - t) * np.asarray(MASK_COLOURS[1])


def write_report(result: dict, singles: dict, painted_runs: dict, V0: np.ndarray, faces: np.ndarray,
                 folder: Path) -> Path:
    """folder/PAINTED.md and its picture: per map its colours on the source, the painted result in
    the map's colours and plain, beside the single-word runs; the band shares from ``result``."""
    from meshup_nb.bench.paper_report import picture_grid
    from meshup_nb.fileio import atomic_path, atomic_write_text

    folder.mkdir(parents=True, exist_ok=True)
    rows = [("single words", [("a cube", _Picture(singles["cube"], faces)), ("a cone", _Picture(singles["cone"], faces))])]
    for name, (V, maps) in painted_runs.items():
        colours = map_colours(maps[:, 0])
        rows.append((name.replace("_", " "), [("map on the source", _Picture(V0, faces, colours)),
                                              ("result, map colours", _Picture(V, faces, colours)),
                                              ("result", _Picture(V, faces))]))
    with atomic_path(folder / PICTURE) as tmp:
        picture_grid(rows).save(tmp, format="PNG")
    table = ["| map | band weight (bottom to top) | band share of the cube | Spearman | top - bottom |",
             "|---|---|---|---|---|"]
    for name, b in result["band_share"].items():
        table.append(f"| {name.replace('_', ' ')} | {', '.join(f'{x:g}' for x in b['band_weight'])} | "
                     f"{', '.join(f'{x:g}' for x in b['band_share'])} | {b['spearman']} | {b['top_minus_bottom']} |")
    r = result["step_ratio"]
    lines = ["# Painted blend weights", "",
             "Beyond the paper. MeshUp weighs each concept with one number for the whole mesh and localises with "
             "binary regions grown from control vertices. Here each concept has a weight map on the surface, "
             "rasterised into every view and pooled to each attention layer's grid, and BSD's rule applies pixel "
             "by pixel: phi_blend[p] <- sum_j w_j(p) phi_j[p] + (1 - sum_j w_j(p)) phi_blend[p].", "",
             f"Generated by `meshup-nb bench deform --only painted --json --report {folder}` "
             f"({result['cached_runs']} of the four runs read back from the cache). An icosphere of "
             f"{result['faces']} faces, (a cube, a cone), {result['iterations']} iterations, seed {result['seed']}. "
             "The ramp map gives the cube weight 1 at the top falling to 0 at the bottom, the cone the rest; the "
             "two-region map gives the top half to the cube and the bottom half to the cone. Band share: in each "
             f"of {result['bands']} height bands, the mean per-vertex least-squares share of the painted run's "
             "displacement that the cube run's explains against the cone run's (clipped to [0, 1]).", ""]
    if result["quick"]:
        lines += ["**Smoke settings (`--quick`): a few steps a run. These numbers say nothing about the method.**", ""]
    lines += table + ["",
                      f"Targets: Spearman >= {TARGETS['spearman']}, top - bottom >= {TARGETS['top_minus_bottom']}. "
                      f"Per-step time with maps over scalar weights (0.5, 0.5), stepped in turn in one process: "
                      f"{r['ratio']} ({r['maps_step_s']} s against {r['scalar_step_s']} s; target <= "
                      f"{TARGETS['step_ratio']}).", "",
                      "Rows: the single-word runs; then per map the map on the source (orange: cube, blue: cone), the "
                      "painted result in the map's colours, and plain. Two views a mesh, front and back.", "",
                      f"![painted weights]({PICTURE})", ""]
    atomic_write_text(folder / PAGE, "\n".join(lines))
    return folder / PAGE
