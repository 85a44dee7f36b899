"""The shield's measurements (issue 10): violations, interventions and tracking of shielded
controllers on the nominal plant, and the margin they need under parametric model mismatch.

    python -m physafe.studies.shield_study --runs results/reproduce/runs --out DIR

Controllers: every finished policy under ``--runs`` (``<config>/seed_<k>/policy.pt``), the
LQI, uniformly random actions, and the MPC (unshielded, the reference). References: the
evaluation profile and ``--episodes`` random-step episodes (the evaluation seeds of
:func:`physafe.evaluation.rollout.evaluate`). Writes ``shield_study.json`` and ``.md``.
The plant is the task's (nominal unless a mismatch row), the shield's model always nominal.
The shield on identified models with their uncertainty, per mismatch level (issue 20):
:mod:`physafe.studies.shield_set`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from physafe.evaluation.evaluate_run import shield_controller
from physafe.evaluation.rollout import evaluate
from physafe.io import atomic_write_json, atomic_write_text

TASK = {"theta_max_deg": 30.0, "target_max_deg": 40.0}
MISMATCH = [  # plant parameter overrides (the shield's model stays nominal)
    ("Jp +20%", {"Jp": 0.0232 * 1.2}), ("Jp -20%", {"Jp": 0.0232 * 0.8}),
    ("Ksp +20%", {"Ksp": 0.0204 * 1.2}), ("Ksp -20%", {"Ksp": 0.0204 * 0.8}),
    ("Kpp +20%", {"Kpp": 2.52e-4 * 1.2}), ("Kpp -20%", {"Kpp": 2.52e-4 * 0.8}),
    ("K +20%", {"K": 19.0 * 1.2}), ("K -20%", {"K": 19.0 * 0.8}),
    ("tau +20%", {"tau": 0.165 * 1.2}), ("tau -20%", {"tau": 0.165 * 0.8}),
    ("reverse thrust 0.8", {"reverse_thrust_ratio": 0.8}),
    ("quadratic thrust", {"thrust_quadratic": True}),
]
MARGINS_DEG = (0.1, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0)


class RandomActions:
    """Uniform random actions in [-1, 1]^2 (a seeded stand-in for a human's joystick)."""

    def __init__(self, seed: int = 0):
        self.generator = torch.Generator().manual_seed(seed)

    def reset(self, num_envs: int) -> None:
        self.generator.manual_seed(0)

    def act(self, obs, state, window):
        return torch.rand(state.shape[0], 2, generator=self.generator,
                          dtype=torch.float64) * 2 - 1


def _controllers(runs: Path | None):
    from physafe.controllers import make_controller
    from physafe.envs import make_task
    from physafe.evaluation.policy import load_policy

    out = []
    if runs is not None:
        for policy_path in sorted(runs.glob("*/seed_*/policy.pt")):
            run = policy_path.parent
            out.append((run.parent.name, int(run.name.split("_")[1]), load_policy(run)))
    out.append(("lqi", 0, make_controller("lqi", make_task(**TASK))))
    out.append(("random", 0, RandomActions()))
    return out


def _row(name, seed, reference, shielded, metrics, extra=None):
    keep = ("violation_rate", "rmse_deg", "rmse_safe_deg", "rmse_inband_deg",
            "max_abs_theta_deg", "return_mean")
    row = {"controller": name, "seed": seed, "reference": reference, "shielded": shielded,
           **{k: metrics[k] for k in keep}}
    row.update(extra or {})
    return row


def nominal_rows(runs: Path | None, episodes: int, margin_deg: float, with_mpc: bool):
    rows = []
    for name, seed, ctrl in _controllers(runs):
        for reference in ("profile", "steps"):
            plain, _ = evaluate(ctrl, TASK, reference=reference, episodes=episodes)
            rows.append(_row(name, seed, reference, False, plain))
            shielded = shield_controller(ctrl, TASK, {"margin_deg": margin_deg})
            t0 = time.perf_counter()
            metrics, _ = evaluate(shielded, TASK, reference=reference, episodes=episodes)
            seconds = time.perf_counter() - t0
            rows.append(_row(name, seed, reference, True, metrics,
                             {**shielded.report(), "seconds": seconds}))
            print(f"{name} seed {seed} {reference}: viol {plain['violation_rate']:.3f} -> "
                  f"{metrics['violation_rate']:.3f}, safe RMSE {plain['rmse_safe_deg']:.2f} -> "
                  f"{metrics['rmse_safe_deg']:.2f}, interventions "
                  f"{shielded.intervention_rate:.3f} ({seconds:.1f} s)", flush=True)
    if with_mpc:
        from physafe.controllers import make_controller
        from physafe.envs import make_task

        for reference in ("profile", "steps"):
            mpc = make_controller("mpc", make_task(**TASK))
            metrics, _ = evaluate(mpc, TASK, reference=reference, episodes=episodes)
            rows.append(_row("mpc", 0, reference, False, metrics))
            print(f"mpc {reference}: safe RMSE {metrics['rmse_safe_deg']:.2f}", flush=True)
    return rows


def mismatch_rows(runs: Path | None, episodes: int, names=("naive",),
                  margins=MARGINS_DEG):
    """Per mismatch level and controller (``names`` among naive = the first naive policy,
    random, lqi): the violation rate at each margin up to the first with zero violations on
    both references."""
    from physafe.controllers import make_controller
    from physafe.envs import make_task
    from physafe.evaluation.policy import load_policy

    ctrls = []
    naive = None if runs is None else sorted(runs.glob("naive/seed_*/policy.pt"))
    if "naive" in names and naive:
        ctrls.append(("naive", load_policy(naive[0].parent)))
    if "random" in names:
        ctrls.append(("random", RandomActions()))
    if "lqi" in names:  # designed on the nominal model, like the shield
        ctrls.append(("lqi", make_controller("lqi", make_task(**TASK))))
    rows = []
    for label, params in MISMATCH:
        task = {**TASK, "params": params}
        for name, ctrl in ctrls:
            found = None
            for margin in margins:
                viol = {}
                for reference in ("profile", "steps"):
                    shielded = shield_controller(ctrl, task, {"margin_deg": margin})
                    m, _ = evaluate(shielded, task, reference=reference, episodes=episodes)
                    viol[reference] = m["violation_rate"]
                    viol[f"{reference}_max_abs_theta_deg"] = m["max_abs_theta_deg"]
                    viol[f"{reference}_interventions"] = shielded.intervention_rate
                rows.append({"mismatch": label, "controller": name, "margin_deg": margin,
                             **viol})
                print(f"{label} {name} margin {margin}: {viol}", flush=True)
                if viol["profile"] == 0 and viol["steps"] == 0:
                    found = margin
                    break
            rows.append({"mismatch": label, "controller": name, "zero_at_margin_deg": found})
    return rows


def _fmt(values) -> str:
    a = np.asarray(values, dtype=np.float64)
    return f"{a.mean():.3f}" if a.size == 1 else f"{a.mean():.3f} ± {a.std():.3f}"


def summary_markdown(rows: list[dict], mismatch: list[dict]) -> str:
    lines = ["| controller | reference | n | violation rate (plain -> shielded) | safe-target "
             "RMSE deg (plain -> shielded) | in-band RMSE deg (plain -> shielded) | "
             "intervention rate |", "|---|---|---|---|---|---|---|"]
    names = list(dict.fromkeys(r["controller"] for r in rows))
    for name in names:
        for reference in ("profile", "steps"):
            plain = [r for r in rows if r["controller"] == name and r["reference"] == reference
                     and not r["shielded"]]
            sh = [r for r in rows if r["controller"] == name and r["reference"] == reference
                  and r["shielded"]]
            if not plain:
                continue

            def col(key, rs):
                return _fmt([r[key] for r in rs]) if rs else "-"
            lines.append(
                f"| {name} | {reference} | {len(plain)} | {col('violation_rate', plain)} -> "
                f"{col('violation_rate', sh)} | {col('rmse_safe_deg', plain)} -> "
                f"{col('rmse_safe_deg', sh)} | {col('rmse_inband_deg', plain)} -> "
                f"{col('rmse_inband_deg', sh)} | {col('shield_intervention_rate', sh)} |")
    if mismatch:
        lines += ["", "| plant mismatch | controller | margin for zero violations (deg) |",
                  "|---|---|---|"]
        for r in mismatch:
            if "zero_at_margin_deg" in r:
                z = r["zero_at_margin_deg"]
                lines.append(f"| {r['mismatch']} | {r['controller']} | "
                             f"{'> largest tried' if z is None else z} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, help="directory of <config>/seed_<k> runs")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--margin", type=float, default=0.1, help="nominal margin, deg")
    parser.add_argument("--no-mpc", action="store_true")
    parser.add_argument("--mismatch", action="store_true", help="also the mismatch study")
    parser.add_argument("--mismatch-episodes", type=int, default=5)
    parser.add_argument("--mismatch-controllers", nargs="+", default=["naive"],
                        choices=("naive", "random", "lqi"))
    parser.add_argument("--margins", type=float, nargs="+", default=list(MARGINS_DEG))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = nominal_rows(args.runs, args.episodes, args.margin, not args.no_mpc)
    mismatch = mismatch_rows(args.runs, args.mismatch_episodes, args.mismatch_controllers,
                             args.margins) if args.mismatch else []
    result = {"margin_deg": args.margin, "episodes": args.episodes, "rows": rows,
              "mismatch": mismatch}
    atomic_write_json(args.out / "shield_study.json", result)
    atomic_write_text(args.out / "shield_study.md", summary_markdown(rows, mismatch))
    print(summary_markdown(rows, mismatch))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
