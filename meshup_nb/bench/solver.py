"""`meshup-nb bench solver`: cached-factor Poisson solve vs scipy spsolve from scratch.

Per mesh: ``setup_s`` (operators + factorisation, the PoissonSolver constructor), ``factor_s`` (the
factorisation alone), ``fwd_bwd_s`` (one forward solve + one backward through torch autograd, float32
Jacobians, 3 right-hand sides, factor reused), ``naive_fwd_bwd_s`` (the same pipeline with each of the
two solves done by ``scipy.sparse.linalg.spsolve`` from scratch), ``speedup`` = naive / cached,
``peak_mb`` (resident-memory high-water growth while building the solver and running fwd+bwd; the
method is named in ``peak_mb_method``) and ``max_abs_diff`` between the two pipelines' vertices.
Times are medians after a warm-up.
"""
from __future__ import annotations

import copy
import functools
import json
import resource
import statistics
import subprocess
import sys
import time

import scipy.sparse.linalg as spla
import torch
import trimesh

from meshup_nb.mesh import Mesh
from meshup_nb.solver import PoissonSolver, factorise, pick_backend

# (label, builder): tori give exact face counts 2*a*b, icospheres 20*4**k
_FULL = [
    ("torus 100x50", lambda: trimesh.creation.torus(1.0, 0.4, major_sections=100, minor_sections=50)),
    ("icosphere 5", lambda: trimesh.creation.icosphere(5)),
    ("torus 200x100", lambda: trimesh.creation.torus(1.0, 0.4, major_sections=200, minor_sections=100)),
    ("icosphere 6", lambda: trimesh.creation.icosphere(6)),
]
_QUICK = [("torus 50x20", lambda: trimesh.creation.torus(1.0, 0.4, major_sections=50, minor_sections=20))]


def run(quick: bool = False) -> dict:
    """``meshes``: PoissonSolver's default backend ("auto"); ``by_backend``: every installed one."""
    repeats = 5 if quick else 15
    default = pick_backend("auto")
    # one fresh process per backend: otherwise the second reuses pages the first freed and its
    # resident-memory growth (peak_mb) reads near zero
    by_backend = {}
    for backend in _installed_backends():
        command = [sys.executable, "-m", __name__, backend, str(repeats)] + (["--quick"] if quick else [])
        out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
        by_backend[backend] = json.loads(out.strip().splitlines()[-1])
    return {
        "meshes": by_backend[default],
        "backend": default,
        "by_backend": by_backend,
        "dtype": "float32",
        "repeats": repeats,
    }


def _measure_backend(backend: str, repeats: int, quick: bool) -> list:
    _measure("warm-up", lambda: trimesh.creation.icosphere(1), 1, backend)  # first-call set-up stays out of peak_mb
    return [_measure(label, build, repeats, backend) for label, build in (_QUICK if quick else _FULL)]


def _installed_backends() -> list:
    return ["splu"] if pick_backend("auto") == "splu" else ["splu", "cholmod"]


def _unit_box(tm):
    mesh, _ = Mesh.from_arrays(tm.vertices, tm.faces).normalized()
    return mesh.vertices, mesh.faces


def _measure(label: str, build, repeats: int, backend: str) -> dict:
    vertices, faces = _unit_box(build())
    generator = torch.Generator().manual_seed(0)

    memory = _PeakMemory()
    t0 = time.perf_counter()
    solver = PoissonSolver(vertices, faces, backend=backend)
    setup_s = time.perf_counter() - t0
    J = solver.identity_jacobians(torch.float32) + 0.05 * torch.randn(solver.n_faces, 3, 3, generator=generator)
    J.requires_grad_(True)
    weights = torch.randn(solver.n_vertices, 3, generator=generator)
    _fwd_bwd(solver, J, weights)
    peak_mb = memory.peak_mb()

    factor_s = _median(lambda: factorise(solver._L_free, solver.backend), 3)
    fwd_bwd_s = _median(lambda: _fwd_bwd(solver, J, weights), repeats)

    naive = copy.copy(solver)
    naive._solve_free = functools.partial(spla.spsolve, solver._L_free)
    naive_fwd_bwd_s = _median(lambda: _fwd_bwd(naive, J, weights), max(3, repeats // 5))

    V_cached, g_cached = _fwd_bwd(solver, J, weights)
    V_naive, g_naive = _fwd_bwd(naive, J, weights)
    if not (torch.isfinite(V_cached).all() and torch.isfinite(g_cached).all()):
        raise RuntimeError(f"bench solver: non-finite result on {label}")
    return {
        "mesh": label,
        "faces": solver.n_faces,
        "vertices": solver.n_vertices,
        "setup_s": setup_s,
        "factor_s": factor_s,
        "fwd_bwd_s": fwd_bwd_s,
        "naive_fwd_bwd_s": naive_fwd_bwd_s,
        "speedup": naive_fwd_bwd_s / fwd_bwd_s,
        "peak_mb": peak_mb,
        "peak_mb_method": memory.method,
        "max_abs_diff": float(max((V_cached - V_naive).abs().max(), (g_cached - g_naive).abs().max())),
        "backend": solver.backend,
    }


def _fwd_bwd(solver: PoissonSolver, J: torch.Tensor, weights: torch.Tensor):
    J.grad = None
    V = solver.solve(J)
    V.backward(weights)  # dL/dV = weights: nothing but the solver's own backward runs
    return V.detach(), J.grad


def _median(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


class _PeakMemory:
    """Resident-set high-water growth from construction on.

    Linux: reset the kernel's high-water mark (VmHWM) to the current RSS, read it back later: exact,
    and counts SuperLU's C allocations that tracemalloc cannot see. Elsewhere: growth of
    ru_maxrss, which misses peaks lower than an earlier one in the process.
    """

    def __init__(self):
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self.method = "VmHWM growth (Linux, high-water mark reset at solver construction)"
            self._start = _status_kb("VmRSS")
        except OSError:
            self.method = "ru_maxrss growth (lower bound)"
            self._start = _maxrss_kb()

    def peak_mb(self) -> float:
        if self.method.startswith("VmHWM"):
            return (_status_kb("VmHWM") - self._start) / 1024.0
        return (_maxrss_kb() - self._start) / 1024.0


def _maxrss_kb() -> float:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if sys.platform == "darwin" else rss  # macOS reports bytes


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise OSError(f"{key} not in /proc/self/status")


if __name__ == "__main__":  # the per-backend worker run() starts
    print(json.dumps(_measure_backend(sys.argv[1], int(sys.argv[2]), "--quick" in sys.argv)))
