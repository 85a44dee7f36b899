"""Closing the loop: fine-tune a trained policy on a mismatched plant, with the identified
model or the nominal one in the safety lookahead (same plant, same budget, same seeds).

For one plant (``level``, ``plant_seed``) the study identifies the plant once (``physafe
identify --plant``'s experiment and fit) and, for every trained run given, continues its
training (``init_from``) on that plant for ``steps`` environment steps at ``learning_rate``
(annealed to 0), twice: ``safety.model_params`` = the identified ``params.yaml``, and the
nominal model. Each fine-tuned policy, and the run's own policy before fine-tuning (on the
nominal plant and on the mismatched one), is evaluated on the profile. Every job
(:func:`finetune_job`, a plain function of a dict) writes its own run directory; the jobs go
to the one runner (:func:`physafe.studies.runner.run_jobs`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from physafe.io import atomic_write_json, atomic_write_text

VARIANTS = ("identified", "nominal")


def _profile_metrics(policy, cfg, task_kwargs) -> dict:
    from physafe.evaluation.evaluate_run import predicted_violation_rate
    from physafe.evaluation.rollout import evaluate

    metrics, traj = evaluate(policy, task_kwargs, reference="profile")
    metrics["predicted_violation_rate"] = predicted_violation_rate(policy, cfg, traj)
    return {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}


def finetune_job(job: dict) -> dict:
    """One fine-tuning run (or, with ``variant == "before"``, the untouched policy).

    ``job``: ``init_from`` (run dir), ``variant`` (identified, nominal or before), ``level``,
    ``plant_seed``, ``model_params`` (params.yaml for identified), ``steps``,
    ``learning_rate``, ``out`` (this run's directory).
    """
    import torch

    from physafe.config import load_config, to_task_kwargs
    from physafe.evaluation.policy import load_policy
    from physafe.training import train

    torch.set_num_threads(1)
    out = Path(job["out"])
    done = out / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    source = Path(job["init_from"])
    plant = {"mismatch": job["level"], "mismatch_seed": int(job["plant_seed"])}
    base = load_config(source / "config.yaml")
    result = {"variant": job["variant"], "init_from": str(source), "seed": base.seed,
              **plant}
    if job["variant"] == "before":
        policy = load_policy(source)
        task = to_task_kwargs(base.task)
        result["nominal_plant"] = _profile_metrics(policy, base, task)
        result["mismatched_plant"] = _profile_metrics(policy, base, {**task, **plant})
    else:
        overrides = [*job.get("overrides", []), f"init_from={source}",
                     f"total_steps={int(job['steps'])}",
                     f"ppo.learning_rate={float(job['learning_rate'])}",
                     f"task.mismatch={plant['mismatch']}",
                     f"task.mismatch_seed={plant['mismatch_seed']}"]
        if job["variant"] == "identified":
            overrides.append(f"safety.model_params={job['model_params']}")
        cfg = load_config(source / "config.yaml", overrides)
        train(cfg, out / "run", progress=False)
        policy = load_policy(out / "run")
        result["mismatched_plant"] = _profile_metrics(
            policy, cfg, {**to_task_kwargs(cfg.task)})
    atomic_write_json(done, result)
    return result


def finetune_study(out: str | Path, runs: list[str], *, level: str = "moderate",
                   plant_seed: int = 0, steps: int = 300_000, learning_rate: float = 1e-4,
                   overrides=(), workers: int | None = None, address: str | None = None,
                   identify_seconds: float = 60.0, progress: bool = True) -> dict:
    """Identify the plant, then every run x (before, identified, nominal) on the runner
    (``workers`` local CPUs or the Ray cluster at ``address``); summarise.

    ``physafe finetune`` (CLI) calls this. ``identify_seconds``: the identification
    experiment's length. A rerun skips the finished jobs (their ``result.json``)."""
    from physafe.envs.plant import MISMATCH_LEVELS

    if level not in MISMATCH_LEVELS[1:]:
        raise ValueError(f"level = {level!r}: allowed {MISMATCH_LEVELS[1:]}")
    for name, value in (("steps", steps), ("plant_seed", plant_seed)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0 \
                or (name == "steps" and value < 1):
            raise ValueError(f"{name} = {value!r}: must be an integer >= "
                             f"{1 if name == 'steps' else 0}")
    if not (isinstance(learning_rate, (int, float)) and 0 < learning_rate < 1):
        raise ValueError(f"learning_rate = {learning_rate!r}: allowed range (0, 1)")
    if not runs:
        raise ValueError("runs: need at least one trained run directory")
    from physafe.identification.run import run_identify
    from physafe.studies.runner import run_jobs

    out = Path(out)
    ident = out / "identified"
    if not (ident / "params.yaml").exists():
        run_identify(ident, plant=level, mismatch_seed=plant_seed, seconds=identify_seconds,
                     figure=False)
    jobs = []
    for r in runs:
        for v in ("before", *VARIANTS):
            job_dir = str(out / f"{Path(r).parent.name}_{Path(r).name}" / v)
            jobs.append({"init_from": r, "variant": v, "level": level,
                         "plant_seed": plant_seed,
                         "model_params": str((ident / "params.yaml").resolve()),
                         "steps": steps, "learning_rate": learning_rate,
                         "overrides": list(overrides), "out": job_dir, "run_dir": job_dir})
    results = run_jobs(jobs, finetune_job, address=address, workers=workers,
                       progress=progress, desc="finetune")
    summary = summarise(results)
    atomic_write_json(out / "summary.json", {"rows": summary, "level": level,
                                             "plant_seed": plant_seed, "steps": steps,
                                             "learning_rate": learning_rate})
    atomic_write_text(out / "table.md", markdown_table(summary, level, steps))
    return {"rows": summary}


def summarise(results: list[dict]) -> list[dict]:
    """Mean/std over seeds per row kind: before (nominal plant / mismatched), fine-tuned."""
    kinds = {"before, nominal plant": [], "before, mismatched plant": [],
             "fine-tuned, identified model": [], "fine-tuned, nominal model": []}
    for r in results:
        if r["variant"] == "before":
            kinds["before, nominal plant"].append(r["nominal_plant"])
            kinds["before, mismatched plant"].append(r["mismatched_plant"])
        else:
            kinds[f"fine-tuned, {r['variant']} model"].append(r["mismatched_plant"])
    rows = []
    for kind, items in kinds.items():
        row = {"row": kind, "n": len(items)}
        for m in ("violation_rate", "predicted_violation_rate", "rmse_safe_deg",
                  "violation_integral_deg_s"):
            vals = np.array([i[m] for i in items])
            if vals.size:
                row[f"{m}_mean"], row[f"{m}_std"] = float(vals.mean()), float(vals.std())
        rows.append(row)
    return rows


def markdown_table(rows: list[dict], level: str, steps: int) -> str:
    lines = [f"Fine-tuning on one `{level}` plant, {steps} steps per run (mean ± std over "
             "seeds; evaluation profile).", "",
             "| policy | seeds | violation rate | predicted | RMSE vs clipped [deg] | "
             "violation integral [deg s] |", "|---|---|---|---|---|---|"]
    for r in rows:
        if not r["n"]:
            continue

        def f(m, d=3, r=r):
            return f"{r[f'{m}_mean']:.{d}f} ± {r[f'{m}_std']:.{d}f}"
        lines.append(f"| {r['row']} | {r['n']} | {f('violation_rate')} | "
                     f"{f('predicted_violation_rate')} | {f('rmse_safe_deg', 2)} | "
                     f"{f('violation_integral_deg_s', 1)} |")
    return "\n".join(lines) + "\n"


__all__ = ["finetune_job", "finetune_study", "summarise"]
