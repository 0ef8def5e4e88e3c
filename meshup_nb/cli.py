"""The `meshup-nb` command: demo, deform, keyframes, bench."""
from __future__ import annotations

import argparse
import json
import sys


def _cmd_bench(args: argparse.Namespace) -> int:
    from meshup_nb.bench import run_benchmark

    result = run_benchmark(args.name, quick=args.quick)
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="meshup-nb", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="run a benchmark and print its figures")
    bench.add_argument("name", help="solver | render | sds | tiny-model | deform | concepts | keyframes | ui")
    bench.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    bench.add_argument("--quick", action="store_true", help="smaller sizes, for smoke tests")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
