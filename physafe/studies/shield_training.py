"""Shielded training over seeds (issue 20): violating steps during training, final quality
with and without the shield, wall clock against the same run unshielded.

    python -m physafe.studies.shield_training --out DIR [--config fast] [--seeds 10]
        [--steps N] [--level moderate] [--plant-seed 100] [--estimator ekf]
        [--group] [--only nominal|mismatched] [--set KEY=VALUE ...]

Two plants: the nominal one (the shield's model is the nominal model with its margin) and
one held-out mismatched plant (``--level``, ``--plant-seed``), whose shield model is the one
``physafe identify`` finds from its 60 s safe experiment, with that fit's uncertainty
(``shield.model_file``). On each plant and seed, the same configuration trains twice:
unshielded and with ``shield.enabled`` (the shield is part of the environment, the
proposals are stored: ``shield.stored_action = proposed``); with ``--estimator ekf`` a third
time on the mismatched plant, its shield certifying from the EKF's estimate
(``shield.estimator``, :mod:`physafe.shield.estimate`). Each final policy is evaluated
on the evaluation profile of its plant with and without the same shield. Runs live in
``DIR/runs/<plant>/<variant>/seed_<k>`` and resume; the table (mean +/- std over seeds) is
``DIR/shield_training.md`` and the rows ``shield_training.json``.

``--group``: each (plant, variant) trains its seeds as one seed group
(:mod:`physafe.training.group`, checkpoint in ``DIR/groups/<plant>/<variant>``; its
time is shared out equally among its runs), which is how a 1M-step study
fits on a laptop. ``--only`` trains one plant's runs (two processes, one per plant, use
both cores); the same command without it then reads every run back and writes the table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from physafe.io import atomic_write_json, atomic_write_text

KEEP = ("violation_rate", "max_abs_theta_deg", "rmse_safe_deg")


def _train(cfg_path: str, items: list[str], run_dir: Path) -> dict:
    """Train (or resume, or read back) one run; its last progress row and wall seconds."""
    from physafe.config import load_config
    from physafe.training import train

    done = run_dir / "study_train.json"
    if done.exists():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    train(load_config(cfg_path, items), run_dir, progress=False)
    result = _progress_summary(run_dir, time.perf_counter() - t0)
    atomic_write_json(done, result)
    return result


def _progress_summary(run_dir: Path, wall_seconds: float) -> dict:
    """A trained run's study result from its progress rows: violating training steps, train
    seconds (rollout + update), the shield's intervention rate, and ``wall_seconds``."""
    from physafe.io import read_csv_rows

    rows = read_csv_rows(run_dir / "progress.csv")
    return {"violating_steps": float(rows[-1]["violating_steps"]),
            "train_seconds": float(sum(r["rollout_seconds"] + r["update_seconds"]
                                       for r in rows)),
            "wall_seconds": wall_seconds,
            "train_intervention_rate": float(rows[-1]["shield_intervention_rate"])}


def _train_group(cfg_path: str, items: list[str], seeds: list[int], run_dirs: list[Path],
                 group_dir: Path) -> list[dict]:
    """Train (or resume, or read back) one seed group; per seed its result as :func:`_train`
    (``train_seconds``: the group's rollout and update seconds, which its progress rows
    divide equally among its runs; ``wall_seconds``: this call's wall clock, compilation
    included, divided the same way)."""
    from physafe.config import load_config
    from physafe.training.group import train_group

    done = group_dir / "study_train.json"
    if done.exists():
        return json.loads(done.read_text())["members"]
    t0 = time.perf_counter()
    train_group(load_config(cfg_path, items), seeds, run_dirs, group_dir, progress=False)
    share = (time.perf_counter() - t0) / len(seeds)
    members = [{**_progress_summary(run_dir, share), "seed_group": True}
               for run_dir in run_dirs]
    atomic_write_json(done, {"members": members})
    return members


def _evaluate(run_dir: Path, plant: dict, shield: dict | None) -> dict:
    from physafe.evaluation.evaluate_run import evaluate_target

    name = "eval_shield.json" if shield is not None else "eval.json"
    out = run_dir / ("study_eval_" + plant.get("mismatch", "none"))
    if (out / name).exists():
        res = json.loads((out / name).read_text())
    else:
        res = evaluate_target(str(run_dir), out=out, plant=plant or None, shield=shield)
    return {k: float(res[k]) for k in KEEP} | (
        {"intervention_rate": float(res["shield_intervention_rate"])}
        if shield is not None else {})


EKF = "shielded (EKF)"


def run_study(out: Path, config: str = "fast", seeds: int = 10, steps: int | None = None,
              level: str = "moderate", plant_seed: int = 100, extra=(),
              estimator: str | None = None, group: bool = False,
              only: str | None = None) -> dict:
    """The study (module docstring); returns {"rows": [...], "table": markdown}
    (``only``: "nominal" or "mismatched", that plant's runs alone, no table written)."""
    if only not in (None, "nominal", "mismatched"):
        raise ValueError(f"only = {only!r}: allowed None, 'nominal', 'mismatched'")
    from physafe.config import builtin_config_path
    from physafe.identification.run import run_identify

    cfg_path = str(builtin_config_path(config)) if not Path(config).exists() else config
    ident = out / "identified" / f"{level}_{plant_seed}"
    if only != "nominal" and not (ident / "params.yaml").exists():
        run_identify(ident, plant=level, mismatch_seed=plant_seed, figure=False)
    model_item = f"shield.model_file={ident / 'params.yaml'}"
    # per plant: the plant, and per variant its training overrides and evaluation shield
    plants = {"nominal": ({}, {"unshielded": ([], {}),
                               "shielded": (["shield.enabled=true"], {})}),
              f"{level}:{plant_seed}": (
                  {"mismatch": level, "mismatch_seed": plant_seed},
                  {"unshielded": ([], {"model": str(ident / "params.yaml")}),
                   "shielded": (["shield.enabled=true", model_item],
                                {"model": str(ident / "params.yaml")}),
                   **({EKF: (["shield.enabled=true", model_item,
                              f"shield.estimator={estimator}"],
                             {"model": str(ident / "params.yaml"), "estimator": estimator})}
                      if estimator else {})})}
    rows = []
    for pname, (plant, variants) in plants.items():
        if only is not None and (pname == "nominal") != (only == "nominal"):
            continue
        plant_items = [f"task.{k}={v}" for k, v in plant.items()]
        shared = [*plant_items, *(f"total_steps={steps}",) * bool(steps), *extra]
        for variant, (items, eval_shield) in variants.items():
            folder = variant.replace(" (", "_").replace(")", "")
            run_dirs = [out / "runs" / pname.replace(":", "_") / folder / f"seed_{seed}"
                        for seed in range(seeds)]
            if group:
                trained = _train_group(cfg_path, [*shared, *items], list(range(seeds)),
                                       run_dirs, out / "groups" / pname.replace(":", "_")
                                       / folder)
            else:
                trained = [_train(cfg_path, [f"seed={seed}", *shared, *items], run_dir)
                           for seed, run_dir in enumerate(run_dirs)]
            for seed, (run_dir, tr) in enumerate(zip(run_dirs, trained)):
                row = {"plant": pname, "variant": variant, "seed": seed, **tr}
                for tag, sh in (("bare", None), ("shield", eval_shield)):
                    row.update({f"{tag}_{k}": v for k, v in
                                _evaluate(run_dir, plant, sh).items()})
                rows.append(row)
                print(f"{pname} {variant} seed {seed}: violating steps "
                      f"{tr['violating_steps']:.0f}, {tr['wall_seconds']:.1f} s", flush=True)
    table = summary_markdown(rows, config, steps)
    if only is None:  # one plant's rows are not the study's table
        atomic_write_json(out / "shield_training.json", {"rows": rows})
        atomic_write_text(out / "shield_training.md", table)
    return {"rows": rows, "table": table}


def _ms(values) -> str:
    v = np.asarray(values, dtype=np.float64)
    return f"{v.mean():.3g} ± {v.std():.2g}"


def summary_markdown(rows: list[dict], config: str, steps: int | None) -> str:
    lines = [f"Config `{config}`{f', {steps} steps' if steps else ''}; mean ± std over "
             "seeds. Evaluation profile of the run's own plant, the final policy without "
             "and with the shield (the nominal one on the nominal plant, the identified one "
             "with its uncertainty on the mismatched plant; `shielded (EKF)`: that shield "
             "certifying from the EKF's estimate, in training and evaluation).", "",
             "| plant | training | seeds | violating steps in training | train s | "
             "shielded / unshielded train s | violation rate (bare) | safe RMSE deg (bare) "
             "| violation rate (shield) | peak deg (shield) | safe RMSE deg (shield) | "
             "intervention rate |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for plant in dict.fromkeys(r["plant"] for r in rows):
        base = {r["seed"]: r["train_seconds"] for r in rows
                if r["plant"] == plant and r["variant"] == "unshielded"}
        for variant in ("unshielded", "shielded", EKF):
            rs = [r for r in rows if r["plant"] == plant and r["variant"] == variant]
            if not rs:
                continue
            ratio = [r["train_seconds"] / base[r["seed"]] for r in rs if r["seed"] in base]
            lines.append(
                f"| {plant} | {variant} | {len(rs)} | "
                f"{_ms([r['violating_steps'] for r in rs])} | "
                f"{_ms([r['train_seconds'] for r in rs])} | "
                f"{_ms(ratio) if ratio else '-'} | "
                f"{_ms([r['bare_violation_rate'] for r in rs])} | "
                f"{_ms([r['bare_rmse_safe_deg'] for r in rs])} | "
                f"{_ms([r['shield_violation_rate'] for r in rs])} | "
                f"{_ms([r['shield_max_abs_theta_deg'] for r in rs])} | "
                f"{_ms([r['shield_rmse_safe_deg'] for r in rs])} | "
                f"{_ms([r['shield_intervention_rate'] for r in rs])} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--config", default="fast")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=int, default=None, help="total_steps per run")
    ap.add_argument("--level", default="moderate", choices=("mild", "moderate"))
    ap.add_argument("--plant-seed", type=int, default=100)
    ap.add_argument("--estimator", choices=("ekf",),
                    help="also train on the mismatched plant with its shield certifying from "
                         "the EKF's estimate (shield.estimator)")
    ap.add_argument("--group", action="store_true",
                    help="train each plant and variant's seeds as one seed group")
    ap.add_argument("--only", choices=("nominal", "mismatched"),
                    help="train one plant's runs (no table; run again without it)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error(f"--seeds {args.seeds}: must be >= 1")
    import torch

    torch.set_num_threads(1)
    result = run_study(args.out, args.config, args.seeds, args.steps, args.level,
                       args.plant_seed, args.set, args.estimator, args.group, args.only)
    print(result["table"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
