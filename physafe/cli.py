"""physafe command line: train, evaluate, reproduce, demo. Thin: parses and delegates."""

from __future__ import annotations

import argparse
import sys


def _demo(args: argparse.Namespace) -> int:
    from physafe.experiments.demo import run_demo

    print(f"wrote {run_demo(args.out)}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from physafe.experiments.config import builtin_config_path, load_config
    from physafe.experiments.train import TrainingDiverged, train

    path = args.config
    if path is not None and not path.endswith((".yaml", ".yml")):
        path = builtin_config_path(path)
    overrides = list(args.set or [])
    if args.env is not None:
        overrides.append(f"env={args.env}")
    cfg = load_config(path, overrides)
    try:
        row = train(cfg, args.out, progress=not args.no_progress)
    except TrainingDiverged as err:
        print(f"physafe train: {err}", file=sys.stderr)
        return 3
    print(f"finished {args.out}: update {row.get('update')}, "
          f"return {row.get('episode_return_mean', float('nan')):.2f}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from physafe.experiments.evaluate_run import evaluate_target, format_table

    shield = None
    if args.shield:
        shield = {k: v for k, v in (("margin_deg", args.shield_margin),
                                    ("horizon", args.shield_horizon),
                                    ("model", args.shield_model)) if v is not None}
    result = evaluate_target(args.target, reference=args.reference, episodes=args.episodes,
                             out=args.out, shield=shield)
    print(f"{args.target} on {result['reference']} ({result['episodes']} episodes)")
    print(format_table(result))
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from physafe.experiments.reproduce import PAPER_CONFIGS, reproduce

    summary = reproduce(args.out, configs=args.configs or PAPER_CONFIGS, seeds=args.seeds,
                        quick=args.quick, overrides=args.set or [], workers=args.workers,
                        controllers=tuple(c for c in args.controllers if c != "none"),
                        progress=not args.no_progress)
    print(f"wrote {args.out}/report.md, summary.csv, table.md, "
          f"{', '.join(summary['figures'])}")
    for claim in summary["claims"]:
        print(f"  [{'holds' if claim['holds'] else 'DOES NOT HOLD'}] {claim['claim']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="physafe", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="simulate the open-loop plant and plot its response")
    demo.add_argument("--out", default="results/demo")
    demo.set_defaults(func=_demo)

    tr = sub.add_parser("train", help="train one run (resumes if DIR holds a checkpoint)")
    tr.add_argument("--config", help="YAML file, or a built-in name: naive, balanced, "
                                     "overpenalised, balanced_h6, fast")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config key (repeatable), e.g. --set safety.lam=150")
    tr.add_argument("--env", help="train on a Gymnasium id instead of the Aero 2")
    tr.add_argument("--out", required=True, help="run directory")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)

    ev = sub.add_parser("evaluate", help="evaluate a run directory or a controller (mpc, lqi)")
    ev.add_argument("target", help="run directory, or a controller name")
    ev.add_argument("--episodes", type=int, default=10, help="random-step episodes")
    ev.add_argument("--reference", default="profile", choices=("steps", "scurve", "profile"))
    ev.add_argument("--out", help="directory for eval.json (default: the run directory)")
    ev.add_argument("--shield", action="store_true",
                    help="act through the runtime safety shield (writes eval_shield.json)")
    ev.add_argument("--shield-margin", type=float, metavar="DEG",
                    help="shield margin below the limit, deg (default 0.1)")
    ev.add_argument("--shield-horizon", type=int, metavar="STEPS",
                    help="backup steps the shield simulates (default 30)")
    ev.add_argument("--shield-model", metavar="YAML",
                    help="the shield's model: a YAML file of Aero2Params fields (default "
                         "nominal)")
    ev.set_defaults(func=_evaluate)

    rep = sub.add_parser("reproduce", help="the paper's experiment: configs x seeds, figures, "
                                           "table, report (resumes where it stopped)")
    rep.add_argument("--out", default="results/reproduce")
    rep.add_argument("--seeds", type=int, help="seeds per configuration (default 10; quick 2)")
    rep.add_argument("--configs", nargs="+", default=None,
                     help="built-in names or YAML files (default: naive balanced "
                          "overpenalised)")
    rep.add_argument("--quick", action="store_true", help="a minutes-long first look")
    rep.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override a config key in every run (repeatable)")
    rep.add_argument("--workers", type=int, help="processes (default: one per core)")
    rep.add_argument("--controllers", nargs="*", default=["mpc", "lqi"],
                     help="reference controllers evaluated beside the policies (default: mpc "
                          "lqi; `--controllers none` or an empty list skips them)")
    rep.add_argument("--no-progress", action="store_true")
    rep.set_defaults(func=_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"physafe {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
