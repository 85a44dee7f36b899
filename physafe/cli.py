"""Command-line interface: thin; parses arguments and calls :mod:`physafe.experiments`."""

from __future__ import annotations

import argparse
import sys


def _demo(args: argparse.Namespace) -> int:
    from physafe.experiments.demo import run_demo

    print(f"wrote {run_demo(args.out)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="physafe", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="simulate the open-loop plant and plot its response")
    demo.add_argument("--out", default="results/demo")
    demo.set_defaults(func=_demo)
    reproduce = sub.add_parser("reproduce", help="the main job (for now: the plant demo)")
    reproduce.add_argument("--out", default="results/reproduce")
    reproduce.set_defaults(func=_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
