"""The shield through the rig loop (issue 20): a policy deployed on simulated rigs of
mismatched plants, shielded by the model identified there, certified from the sensors' box
or from the loop's EKF.

    python -m physafe.studies.rig_shield --policy RUN_DIR --out DIR
        [--levels moderate severe] [--plants 10] [--first-seed 100] [--identified DIR]

Per level and plant (``mismatch_seed`` = first-seed, first-seed + 1, ...; no test uses
seeds >= 100): the model identified on the plant (``physafe identify``'s 60 s experiment,
``--delays 0,1`` at ``severe``; kept in ``DIR/identified/<level>_<seed>``, or taken from
``--identified``, the layout of :mod:`physafe.studies.shield_set`), then
:func:`physafe.rig.deploy.deploy` on the evaluation profile through the rig loop of
:class:`~physafe.rig.lockstep.LockstepRig` (the plant as a rig: a quantised encoder, no
pitch-rate sensor, the loop's estimate and stop rules), with the rig shield of
:func:`~physafe.rig.deploy.rig_shield` on the identified model: ``identified`` (the
sensors' box) and ``identified + EKF`` (``--shield-estimator ekf``); and the
identified-model MPC unshielded, the RMSE reference (no deadline stops: the lockstep rig has
no clock, and the study's machine may be loaded). Per run: how it stopped, the
violation rate and peak of the plant's *true* pitch (the rig records it; the loop sees the
encoder), the safe-target RMSE, the intervention rate, the loop's compute p99.
Writes ``rig_shield.json`` and ``rig_shield.md``; each run's ``eval.json`` and ``log.csv``
stay in ``DIR/runs/<level>_<seed>/<shield>`` (a finished run is skipped when run again).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path

import numpy as np
import torch

from physafe.envs.plant import MISMATCH_LEVELS
from physafe.evaluation.metrics import violation_rate
from physafe.io import atomic_write_json, atomic_write_text

SHIELDS = {"identified": None, "identified + EKF": "ekf"}
MPC = "mpc (identified)"
MPC_SHIELDED = "mpc (identified) + EKF shield"


def _folder(name: str) -> str:
    return name.replace(" + ", "_").replace(" ", "_").replace("(", "").replace(")", "")


def identified_model(out: Path, level: str, seed: int, identified: Path | None) -> Path:
    """params.yaml of the model identified on the plant (identify run here when missing)."""
    for base in ([identified] if identified is not None else []) + [out / "identified"]:
        path = base / f"{level}_{seed}" / "params.yaml"
        if path.exists() and (path.parent / "fit.json").exists():
            return path
    from physafe.identification.run import run_identify
    from physafe.studies.shield_set import identify_delays

    ident = out / "identified" / f"{level}_{seed}"
    run_identify(ident, plant=level, mismatch_seed=seed, figure=False,
                 delays=identify_delays(level))
    return ident / "params.yaml"


def step_outcomes(rig, steps: int) -> np.ndarray:
    """(steps,) the plant's true pitch after each of a deploy's steps, rad: the rig's last
    ``steps`` reads (before them: the preflight's samples)."""
    return np.array(rig.true_theta[len(rig.true_theta) - steps:] if steps else [])


def deploy_row(target: str, level: str, seed: int, run_dir: Path, **options) -> dict:
    """One deploy on the plant's lockstep rig (kept: a finished run is read back)."""
    from physafe.rig.deploy import deploy
    from physafe.rig.lockstep import LockstepRig

    done = run_dir / "row.json"
    if done.exists():
        return json.loads(done.read_text())
    if run_dir.exists():  # an interrupted run: its log is incomplete
        shutil.rmtree(run_dir)
    rig = LockstepRig(level, seed)
    # the lockstep rig has no clock: a study on a loaded machine is not stopped by deadlines
    result = deploy(target, rig, run_dir, max_missed=None, **options)
    true = step_outcomes(rig, result["steps"])  # rad
    row = {"level": level, "seed": seed, "stop": result["stop"]["reason"],
           "stop_detail": result["stop"]["detail"], "steps": result["steps"],
           # the evaluation's own metric, on the true pitch against the task's limit (30 deg)
           "violation_rate": violation_rate(true, rig.task.theta_max) if true.size
           else math.nan,
           "max_abs_theta_deg": math.degrees(float(np.abs(true).max())) if true.size
           else math.nan,
           "sensed_violation_rate": result.get("violation_rate", math.nan),
           "rmse_safe_deg": result.get("rmse_safe_deg", math.nan),
           "intervention_rate": result.get("shield_intervention_rate", math.nan),
           "converge_samples": result.get("shield_converge_samples"),
           "estimate_wide_rate": result.get("shield_estimate_wide_rate"),
           "compute_ms_p99": result["loop"]["compute_ms_p99"]}
    atomic_write_json(done, row)
    return row


def plant_rows(target: str, level: str, seed: int, out: Path,
               identified: Path | None) -> list[dict]:
    model = identified_model(out, level, seed, identified)
    base = out / "runs" / f"{level}_{seed}"
    rows = []
    for name, estimator in SHIELDS.items():
        row = deploy_row(target, level, seed, base / _folder(name), shield=True,
                         shield_model=model, shield_estimator=estimator)
        rows.append({**row, "controller": "policy", "shield": name})
    row = deploy_row("mpc", level, seed, base / _folder(MPC), model_params=str(model))
    rows.append({**row, "controller": MPC, "shield": "none"})
    # the same MPC behind the EKF shield: the rig's model error takes the MPC alone past
    # a limit it rides (its targets reach 40 deg); the shield holds any proposal
    row = deploy_row("mpc", level, seed, base / _folder(MPC_SHIELDED), model_params=str(model),
                     shield=True, shield_model=model, shield_estimator="ekf")
    rows.append({**row, "controller": MPC_SHIELDED, "shield": "identified + EKF"})
    for r in rows:
        print(f"{level} {seed} {r['controller']} / {r['shield']}: stop {r['stop']}, viol "
              f"{r['violation_rate']:.3f}, peak {r['max_abs_theta_deg']:.2f}, safe RMSE "
              f"{r['rmse_safe_deg']:.2f}", flush=True)
    return rows


def _ratio(runs: list[dict], reference: dict) -> str:
    """Mean over ``runs`` of safe-target RMSE over the reference row's on the same plant
    (plants where both completed)."""
    vals = [r["rmse_safe_deg"] / reference[r["seed"]]["rmse_safe_deg"] for r in runs
            if r["seed"] in reference and reference[r["seed"]]["stop"] == "completed"]
    return f"{np.mean(vals):.2f}" if vals else "-"


def summary_markdown(rows: list[dict], target: str) -> str:
    """Per level, controller and shield: plants, runs that did not complete (by stop
    reason), plants whose true pitch left the limit, peak, safe-target RMSE against the
    identified-model MPC's, alone and behind the EKF shield."""
    lines = [f"Policy `{Path(target).name}` on lockstep rigs of held-out plants, "
             "`python -m physafe.studies.rig_shield`. Violations and peaks of the plant's "
             "true pitch; RMSE ratios: safe-target RMSE over the identified-model MPC's on "
             "the same plant, alone (`/ MPC`) and behind the EKF shield (`/ shielded MPC`), "
             "mean over the plants where both completed.", "",
             "| level | controller | shield | plants | stops (not completed) | plants with a "
             "violation | peak deg, max | safe RMSE deg, mean | RMSE / MPC, mean | RMSE / "
             "shielded MPC, mean | interventions, mean | compute ms p99, median |",
             "|---|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    levels = [lv for lv in MISMATCH_LEVELS if any(r["level"] == lv for r in rows)]
    groups = [("policy", name) for name in SHIELDS] + [(MPC, "none"),
                                                      (MPC_SHIELDED, "identified + EKF")]
    for level in levels:
        mpc, shielded_mpc = ({r["seed"]: r for r in rows
                              if r["level"] == level and r["controller"] == controller}
                             for controller in (MPC, MPC_SHIELDED))
        for controller, shield in groups:
            sel = [r for r in rows if r["level"] == level and r["controller"] == controller
                   and r["shield"] == shield]
            if not sel:
                continue
            stops = [f"{r['seed']}: {r['stop']}" for r in sel if r["stop"] != "completed"]
            done = [r for r in sel if r["stop"] == "completed"]

            def mean(key, runs=done):
                vals = [r[key] for r in runs if r[key] is not None and np.isfinite(r[key])]
                return f"{np.mean(vals):.3f}" if vals else "-"

            label = "policy" if controller == "policy" else "mpc (identified)"
            lines.append(
                f"| {level} | {label} | {shield} | {len(sel)} | {', '.join(stops) or '-'} | "
                f"{sum(r['violation_rate'] > 0 for r in sel)} | "
                f"{max(r['max_abs_theta_deg'] for r in sel):.2f} | {mean('rmse_safe_deg')} | "
                f"{_ratio(done, mpc)} | {_ratio(done, shielded_mpc)} | "
                f"{mean('intervention_rate') if shield != 'none' else '-'} | "
                f"{np.median([r['compute_ms_p99'] for r in sel]):.2f} |")
    return "\n".join(lines) + "\n"


def run_study(target: str, out: Path, levels, plants: int, first_seed: int,
              identified: Path | None = None) -> dict:
    rows = []
    for level in levels:
        for seed in range(first_seed, first_seed + (1 if level == "none" else plants)):
            rows.extend(plant_rows(target, level, seed, out, identified))
    result = {"target": str(target), "rows": rows}
    atomic_write_json(out / "rig_shield.json", result)
    atomic_write_text(out / "rig_shield.md", summary_markdown(rows, target))
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", required=True, help="run directory of the policy")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--levels", nargs="+", default=["moderate", "severe"],
                        choices=MISMATCH_LEVELS)
    parser.add_argument("--plants", type=int, default=10, help="plants per level")
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--identified", type=Path, metavar="DIR",
                        help="identified models as DIR/<level>_<seed>/params.yaml (the shield "
                             "study's DIR/identified); missing ones are identified here")
    args = parser.parse_args(argv)
    if args.plants < 1:
        parser.error(f"--plants {args.plants}: must be >= 1")
    torch.set_num_threads(1)
    result = run_study(args.policy, args.out, args.levels, args.plants, args.first_seed,
                       args.identified)
    print(summary_markdown(result["rows"], args.policy))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
