"""What an output directory holds, summarised: every run in it, whichever call made it.

An output directory of ``physafe reproduce`` or ``physafe sweep`` holds
``runs/<setting>/seed_<k>/`` (training runs) and ``controllers/<name>/`` (reference
controllers), each finished one with its ``result.json``. :func:`collect_results` reads
them all, so the table, the figures and the report always describe the whole directory.
Nothing here imports the runners (reproduce, sweep); they import this.

Training-time numbers (per run, from ``progress.csv`` and, where the run was evaluated
during training, ``eval_curve.csv``):

* ``train_cost``: the summed cost over the whole run, i.e. the number of environment steps
  spent beyond the limit while learning;
* ``time_to_safe_s`` / ``steps_to_safe``: training wall-clock (rollout + update seconds,
  evaluation excluded) and environment steps until the first evaluation whose profile
  violation rate <= :data:`SAFE_VIOLATION_RATE` and safe-target RMSE <=
  :data:`SAFE_RMSE_FACTOR` x the MPC's (NaN if never, or without an MPC result);
* ``safe_at_end``: whether the last evaluation still meets that criterion.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from physafe.evaluation.metrics import METRIC_NAMES
from physafe.io import read_csv_rows

REFERENCES = ("profile", "steps")
SUMMARY_METRICS = (*METRIC_NAMES, "predicted_violation_rate")
PAPER_CONFIGS = ("naive", "balanced", "overpenalised")
SAFE_VIOLATION_RATE = 0.05
SAFE_RMSE_FACTOR = 1.2
EVAL_CURVE = "eval_curve.csv"
EVAL_CURVE_COLUMNS = ("update", "global_step", "violation_rate", "rmse_safe_deg", "rmse_deg",
                      "violation_integral_deg_s")
TRAINING_COLUMNS = ("train_cost", "time_to_safe_s", "steps_to_safe", "safe_at_end")


def _order(config: str) -> tuple:
    """Paper configurations first (in the paper's order), then the others by name, numbers
    in names by value (``lam=30`` before ``lam=300``, ``2048`` before ``16384``)."""
    if config in PAPER_CONFIGS:
        return (0, PAPER_CONFIGS.index(config), ())
    parts = re.split(r"(\d+(?:\.\d+)?)", config)
    return (1, 0, tuple((0, float(p), "") if i % 2 else (1, 0.0, p)
                        for i, p in enumerate(parts)))


def collect_results(out: str | Path) -> list[dict]:
    """Every finished run's result in ``out`` (configurations ordered, seeds ascending, the
    reference controllers last), each with its ``run_dir`` added."""
    out = Path(out)
    runs = []
    for path in out.glob("runs/*/seed_*/result.json"):
        result = json.loads(path.read_text())
        result["run_dir"] = str(path.parent)
        runs.append(result)
    runs.sort(key=lambda r: (_order(r["config"]), r["seed"]))
    controllers = []
    for path in sorted(out.glob("controllers/*/result.json")):
        result = json.loads(path.read_text())
        result["run_dir"] = str(path.parent)
        controllers.append(result)
    order = {"mpc": 0, "lqi": 1}
    controllers.sort(key=lambda r: (order.get(r["config"], 2), r["config"]))
    return runs + controllers


def summarise(results: list[dict]) -> list[dict]:
    """Mean, std (ddof=1 where n > 1) and n over seeds, per configuration and reference."""
    rows = []
    configs = list(dict.fromkeys(r["config"] for r in results))
    for config in configs:
        runs = [r for r in results if r["config"] == config]
        for reference in REFERENCES:
            row = {"config": config, "name": runs[0]["name"], "lam": runs[0]["lam"],
                   "reference": reference, "n_seeds": len(runs),
                   "reference_controller": bool(runs[0].get("reference_controller", False))}
            for metric in SUMMARY_METRICS:
                # .get: runs evaluated before a metric existed have NaN for it
                values = np.array([r[reference].get(metric, float("nan")) for r in runs],
                                  dtype=float)
                row[f"{metric}_mean"] = float(np.nanmean(values)) if np.isfinite(
                    values).any() else float("nan")
                row[f"{metric}_std"] = float(np.nanstd(values, ddof=1)) if len(values) > 1 \
                    else 0.0
            rows.append(row)
    return rows


def safe_rmse_limit(results: list[dict]) -> float:
    """SAFE_RMSE_FACTOR x the MPC's safe-target RMSE on the profile (NaN without MPC)."""
    mpc = [r for r in results if r.get("reference_controller") and r["config"] == "mpc"]
    return SAFE_RMSE_FACTOR * mpc[0]["profile"]["rmse_safe_deg"] if mpc else float("nan")


def eval_curve(run_dir: str | Path) -> list[dict]:
    """The run's evaluations during training, one per update (a rerun's row wins)."""
    path = Path(run_dir) / EVAL_CURVE
    if not path.exists():
        return []
    rows = {int(float(r["update"])): r for r in read_csv_rows(path)}
    return [{k: float(v) for k, v in rows[u].items()} for u in sorted(rows)]


def is_safe(row: dict, rmse_limit: float) -> bool:
    """The time-to-safe criterion on one evaluation row."""
    return row["violation_rate"] <= SAFE_VIOLATION_RATE and row["rmse_safe_deg"] <= rmse_limit


def training_stats(result: dict, rmse_limit: float) -> dict:
    """:data:`TRAINING_COLUMNS` of one training run (see the module docstring)."""
    progress = read_csv_rows(Path(result["run_dir"]) / "progress.csv")
    cfg_path = Path(result["run_dir"]) / "config.yaml"
    from physafe.config import load_config

    batch = load_config(cfg_path).batch_size
    seconds = np.cumsum([float(r["rollout_seconds"]) + float(r["update_seconds"])
                         for r in progress])
    by_update = {int(float(r["update"])): s for r, s in zip(progress, seconds)}
    out = {"train_cost": float(sum(float(r["cost_rate"]) * batch for r in progress)),
           "time_to_safe_s": math.nan, "steps_to_safe": math.nan, "safe_at_end": math.nan}
    curve = eval_curve(result["run_dir"])
    if curve and math.isfinite(rmse_limit):
        out["safe_at_end"] = float(is_safe(curve[-1], rmse_limit))
        for row in curve:
            if is_safe(row, rmse_limit):
                out["time_to_safe_s"] = float(by_update.get(int(row["update"]), math.nan))
                out["steps_to_safe"] = row["global_step"]
                break
    return out


def summarise_training(results: list[dict]) -> list[dict]:
    """Per configuration: n, mean/std of the summed training cost, and how many seeds reach
    the safe criterion, with the median time and steps of those that do."""
    limit = safe_rmse_limit(results)
    rows = []
    runs_all = [r for r in results if not r.get("reference_controller")]
    for config in dict.fromkeys(r["config"] for r in runs_all):
        stats = [training_stats(r, limit) for r in runs_all if r["config"] == config]
        cost = np.array([s["train_cost"] for s in stats])
        reached = [s for s in stats if math.isfinite(s["time_to_safe_s"])]
        evaluated = [s for s in stats if math.isfinite(s["safe_at_end"])]
        rows.append({
            "config": config, "n_seeds": len(stats),
            "train_cost_mean": float(cost.mean()),
            "train_cost_std": float(cost.std(ddof=1)) if len(cost) > 1 else 0.0,
            "n_evaluated": len(evaluated), "n_reached_safe": len(reached),
            "time_to_safe_s_median": float(np.median([s["time_to_safe_s"] for s in reached]))
            if reached else math.nan,
            "steps_to_safe_median": float(np.median([s["steps_to_safe"] for s in reached]))
            if reached else math.nan,
            "n_safe_at_end": int(sum(s["safe_at_end"] for s in evaluated)),
            "safe_rmse_limit_deg": limit,
        })
    return rows


def settings_by_config(results: list[dict]) -> dict[str, str]:
    """The PPO settings (:func:`physafe.config.settings.settings_label`) of each
    trained configuration, from its first run's resolved config."""
    from physafe.config import load_config
    from physafe.config.settings import settings_label

    out: dict[str, str] = {}
    for r in results:
        if not r.get("reference_controller") and r["config"] not in out:
            path = Path(r["run_dir"]) / "config.yaml"
            out[r["config"]] = settings_label(load_config(path)) if path.exists() else "?"
    return out


def settings_line(results: list[dict]) -> str:
    """"Settings: ..." naming which configurations each PPO setting trained."""
    groups: dict[str, list[str]] = {}
    for config, label in settings_by_config(results).items():
        groups.setdefault(label, []).append(config)
    if not groups:
        return "Settings: reference controllers only (no training)."
    return "Settings: " + "; ".join(f"{', '.join(c)}: {label}"
                                    for label, c in groups.items()) + "."


__all__ = ["settings_by_config", "settings_line", "collect_results", "summarise",
           "summarise_training", "training_stats",
           "eval_curve", "is_safe", "safe_rmse_limit", "REFERENCES", "SUMMARY_METRICS",
           "PAPER_CONFIGS", "SAFE_VIOLATION_RATE", "SAFE_RMSE_FACTOR"]
