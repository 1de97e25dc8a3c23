"""The `dronekt` command: one subcommand per phase, plus datasets, visualisation and benchmarks."""

from __future__ import annotations

import argparse
import sys


def _bench(args: argparse.Namespace) -> None:
    from pipeline import bench

    if args.what == "env":
        bench.print_table(bench.bench_env(args.config, args.steps), args.json)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dronekt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bench", help="print speed figures")
    b.add_argument("what", choices=["env"])
    b.add_argument("--config", default="default", help="env config preset")
    b.add_argument("--steps", type=int, default=2000)
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, FileNotFoundError) as err:  # bad input: one clear line, no traceback
        print(f"dronekt {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
