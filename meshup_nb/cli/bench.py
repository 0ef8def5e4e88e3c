"""``meshup-nb bench``: run a benchmark and print its figures."""
from __future__ import annotations

import argparse
import json

from meshup_nb.cli.options import CLIError, model_name


def cmd_bench(args: argparse.Namespace) -> int:
    from meshup_nb.bench import run_benchmark

    options = {}
    if args.only is not None:
        options["only"] = [part for part in args.only.split(",") if part]
    if args.model is not None:
        options["model"] = model_name(args.model)
    if args.report is not None:
        options["report"] = args.report
    if args.workers is not None:
        options["workers"] = args.workers
    try:
        result = run_benchmark(args.name, quick=args.quick, **options)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0
