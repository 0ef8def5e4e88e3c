"""`meshup-nb bench keyframes`: blend-space interpolation time and Dask-vs-serial keyframe grids."""
from __future__ import annotations

import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from meshup_nb.deform import DeformConfig
from meshup_nb.keyframes import BlendSpace, KeyframeSet, simplex_grid
from meshup_nb.mesh import icosphere


def _interp_seconds(n_vertices: int = 30_000, repeats: int = 200) -> float:

    rng = np.random.default_rng(0)
    weights = simplex_grid(3, 1)
    weights = np.vstack([weights, [1 / 3, 1 / 3, 1 / 3]])  # 4 keyframes
    space = BlendSpace(weights, rng.normal(size=(4, n_vertices, 3)).astype(np.float32))
    out = np.empty((n_vertices, 3), np.float32)
    queries = rng.dirichlet(np.ones(3), size=repeats)
    for q in queries[:10]:
        space.interpolate(q, out=out)
    times = []
    for q in queries:
        t0 = time.perf_counter()
        space.interpolate(q, out=out)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _grid_seconds(executor_factory, folder: Path, iterations: int) -> float:

    weights = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.25, 0.75]])
    ks = KeyframeSet(icosphere(3), ["a cube", "a cone"], weights, folder,
                     config=DeformConfig(iterations=iterations, views=4))
    with executor_factory() as executor:
        t0 = time.perf_counter()
        ks.run(executor, threads=1, progress=False)
        return time.perf_counter() - t0


def run(quick: bool = False) -> dict:
    from dask.distributed import Client, LocalCluster

    iterations = 4 if quick else 30
    interp = _interp_seconds()
    with tempfile.TemporaryDirectory() as tmp:
        serial = _grid_seconds(lambda: ThreadPoolExecutor(1), Path(tmp) / "serial", iterations)
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
            dask = _grid_seconds(lambda: Client(cluster), Path(tmp) / "dask", iterations)
    return dict(interp_s=interp, interp_vertices=30_000, interp_keyframes=4, serial_s=round(serial, 2),
                dask_s=round(dask, 2), dask_ratio=round(dask / serial, 3), keyframes=4, iterations=iterations,
                dask_workers=2)
