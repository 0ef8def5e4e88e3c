"""Benchmarks behind `meshup-nb bench NAME --json`.

Each benchmark module defines ``run(quick: bool) -> dict``; the dict is printed as one JSON line.
``paper`` and ``blendfield`` also take ``model``, ``report`` and ``workers`` (`--model`, `--report DIR`,
`--workers N`); ``deform`` takes ``only``, ``model`` and ``report`` (the painted section's page).
Benchmarks measure; tests assert behaviour (no timing thresholds in tests).
"""
from __future__ import annotations

import importlib

# name on the command line -> module under meshup_nb.bench
BENCHMARKS = {
    "solver": "solver",
    "render": "render",
    "sds": "sds",
    "tiny-model": "tiny_model",
    "deform": "deform",
    "concepts": "concepts",
    "keyframes": "keyframes",
    "ui": "ui",
    "fullsize": "fullsize",
    "gpu": "gpu",
    "paper": "paper",
    "blendfield": "blendfield",
}
# benchmarks that take more than --quick
OPTIONS = {"paper": ("model", "report", "workers"), "blendfield": ("model", "report", "workers"),
           "deform": ("only", "model", "report"),
           "tiny-model": ("model",)}


def run_benchmark(name: str, quick: bool = False, **options) -> dict:
    """The figures of benchmark ``name``; ``options`` are those OPTIONS lists for it (--only: sections)."""
    if name not in BENCHMARKS:
        raise SystemExit(f"unknown benchmark {name!r}; choose one of: {', '.join(BENCHMARKS)}")
    extra = sorted(set(options) - set(OPTIONS.get(name, ())))
    if extra:
        takes = "; ".join(f"{bench}: {', '.join('--' + o for o in opts)}" for bench, opts in OPTIONS.items())
        raise SystemExit(f"benchmark {name!r} takes no {', '.join('--' + e for e in extra)} (options by benchmark: "
                         f"{takes})")
    try:
        module = importlib.import_module(f"meshup_nb.bench.{BENCHMARKS[name]}")
    except ModuleNotFoundError as exc:
        if exc.name == f"meshup_nb.bench.{BENCHMARKS[name]}":
            raise SystemExit(f"benchmark {name!r} is not implemented yet") from exc
        raise
    return module.run(quick=quick, **options)
