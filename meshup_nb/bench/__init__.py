"""Benchmarks behind `meshup-nb bench NAME --json`.

Each benchmark module defines ``run(quick: bool) -> dict``; the dict is printed as one JSON line.
Benchmarks measure; tests assert behaviour (no timing thresholds in tests).
"""
from __future__ import annotations

import importlib
import inspect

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
}


def run_benchmark(name: str, quick: bool = False, only: list[str] | None = None) -> dict:
    """The figures of benchmark ``name``; ``only`` names sections, for benchmarks that have them."""
    if name not in BENCHMARKS:
        raise SystemExit(f"unknown benchmark {name!r}; choose one of: {', '.join(BENCHMARKS)}")
    try:
        module = importlib.import_module(f"meshup_nb.bench.{BENCHMARKS[name]}")
    except ModuleNotFoundError as exc:
        if exc.name == f"meshup_nb.bench.{BENCHMARKS[name]}":
            raise SystemExit(f"benchmark {name!r} is not implemented yet") from exc
        raise
    if only:
        if "only" not in inspect.signature(module.run).parameters:
            raise SystemExit(f"benchmark {name!r} has no sections; run it without --only")
        return module.run(quick=quick, only=only)
    return module.run(quick=quick)
