"""``physafe reproduce``: the paper's experiment, end to end.

Configurations (YAML, built-in names or paths) x seeds are trained in a process pool
(one single-threaded run per core), evaluated deterministically on the fixed profile and on
random-step episodes with seeds disjoint from training, aggregated (mean +/- std over seeds)
into ``summary.csv`` and ``table.md``, drawn as figures and written up in ``report.md``.
Completed runs are skipped and interrupted ones resume, so rerunning the same command after
a kill continues where it stopped.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from physafe.experiments.config import (
    ConfigError,
    builtin_config_path,
    config_to_dict,
    load_config,
    to_task_kwargs,
)
from physafe.experiments.evaluation import EVAL_SEED_OFFSET, evaluate
from physafe.experiments.io import atomic_write_json
from physafe.experiments.metrics import METRIC_NAMES

PAPER_CONFIGS = ("naive", "balanced", "overpenalised")
PAPER_SEEDS = 10
EVAL_EPISODES = 10
# --quick: 2 seeds; configurations without the safety term (lam = 0) shortened to 400k
# steps, those with it keep their full budget: the penalty first destabilises the policy and
# PPO needs ~300-400k steps to recover, so a shortened run shows the wrong picture
QUICK = {"seeds": 2, "eval_episodes": 3, "overrides": ["total_steps=409600"]}
REFERENCES = ("profile", "steps")
REFERENCE_CONTROLLERS = ("mpc", "lqi")
SUMMARY_METRICS = (*METRIC_NAMES, "predicted_violation_rate")


def resolve_config_path(name: str) -> Path:
    """A built-in configuration name (``balanced``) or a YAML path."""
    path = Path(name)
    if path.suffix in (".yaml", ".yml"):
        if not path.exists():
            raise FileNotFoundError(f"configuration file {path} does not exist")
        return path
    return builtin_config_path(name)


def config_key(name: str) -> str:
    """Directory-safe key of a configuration (file stem)."""
    return Path(name).stem


def run_one(job: dict) -> dict:
    """Train (or resume) and evaluate one (configuration, seed); returns its result.

    Runs in a worker process. The result is written atomically to ``result.json``; its
    presence marks the run complete.
    """
    import torch

    from physafe.experiments.evaluate_run import predicted_violation_rate
    from physafe.experiments.policy import load_policy
    from physafe.experiments.train import train

    torch.set_num_threads(1)
    run_dir = Path(job["run_dir"])
    result_path = run_dir / "result.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    cfg = load_config(job["config_path"], [*job["overrides"], f"seed={job['seed']}"])
    t0 = time.perf_counter()
    train(cfg, run_dir, progress=False)
    train_seconds = time.perf_counter() - t0
    policy = load_policy(run_dir)
    task_kwargs = to_task_kwargs(cfg.task)
    result = {"config": job["config"], "name": cfg.name, "lam": cfg.safety.lam,
              "seed": job["seed"], "train_seconds": train_seconds}
    result.update(_evaluate_all(policy, task_kwargs, job["eval_episodes"],
                                lambda traj: predicted_violation_rate(policy, cfg, traj)))
    atomic_write_json(result_path, result)
    return result


def _evaluate_all(controller, task_kwargs: dict, episodes: int, predicted) -> dict:
    """Metrics on every evaluation reference, plus the profile trace for the figure.

    ``predicted(traj)`` gives the lookahead's predicted violation rate along ``traj``.
    """
    out = {}
    for reference in REFERENCES:
        metrics, traj = evaluate(controller, task_kwargs, reference=reference,
                                 episodes=episodes, seed=EVAL_SEED_OFFSET)
        metrics["predicted_violation_rate"] = predicted(traj)
        out[reference] = metrics
        if reference == "profile":
            out["profile_trace"] = {
                "time": traj.time.tolist(),
                "theta_deg": np.degrees(traj.theta[0]).round(4).tolist(),
                "target_deg": np.degrees(traj.target[0]).round(4).tolist(),
            }
    return out


def run_controller(job: dict) -> dict:
    """Evaluate one reference controller (MPC, LQI) on the same episodes as the policies."""
    import torch

    from physafe.controllers import make_controller
    from physafe.envs import make_task

    torch.set_num_threads(1)
    result_path = Path(job["run_dir"]) / "result.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    task_kwargs = job["task_kwargs"]
    controller = make_controller(job["controller"], make_task(**task_kwargs))
    result = {"config": job["controller"], "name": job["controller"].upper(),
              "lam": float("nan"), "seed": 0, "train_seconds": 0.0, "reference_controller": True}
    # no policy to look ahead with: the predicted violation rate is undefined
    result.update(_evaluate_all(controller, task_kwargs, job["eval_episodes"],
                                lambda traj: float("nan")))
    atomic_write_json(result_path, result)
    return result


def _run(job: dict) -> dict:
    return run_controller(job) if "controller" in job else run_one(job)


def plan_jobs(out: Path, configs, seeds: int, overrides, eval_episodes: int) -> list[dict]:
    jobs = []
    for name in configs:
        path = resolve_config_path(name)
        load_config(path, list(overrides))  # refuse a bad config before any work starts
        for seed in range(seeds):
            run_dir = out / "runs" / config_key(name) / f"seed_{seed}"
            _check_existing_run(run_dir, load_config(path, [*overrides, f"seed={seed}"]))
            jobs.append({"config": config_key(name), "config_path": str(path), "seed": seed,
                         "overrides": list(overrides), "eval_episodes": eval_episodes,
                         "run_dir": str(run_dir)})
    return jobs


def _check_existing_run(run_dir: Path, cfg) -> None:
    """Refuse to reuse (or resume) a run trained with another configuration.

    Without this, a completed run (``result.json``) would be skipped whatever the
    configuration asked for now, e.g. after a change of ``--set`` or ``--quick``.
    """
    path = run_dir / "config.yaml"
    if path.exists() and config_to_dict(load_config(path)) != config_to_dict(cfg):
        raise ConfigError(f"{run_dir} holds a run with a different configuration than the "
                          "one asked for now; rerun with the same configurations and --set "
                          "items, or choose another --out")


def reproduce(out: str | Path, *, configs=PAPER_CONFIGS, seeds: int | None = None,
              quick: bool = False, overrides=(), workers: int | None = None,
              controllers=REFERENCE_CONTROLLERS, progress: bool = True) -> dict:
    """Run the whole protocol into ``out``; returns the summary per configuration.

    ``controllers`` (default MPC and LQI) are evaluated on the same episodes and appear as
    reference rows in the tables and the trade-off figure.
    """
    from tqdm import tqdm

    from physafe.experiments.report import write_outputs

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = seeds if seeds is not None else (QUICK["seeds"] if quick else PAPER_SEEDS)
    if seeds < 1:
        raise ValueError(f"seeds = {seeds!r}: must be >= 1")
    user_overrides = list(overrides)
    overrides = [*(QUICK["overrides"] if quick else []), *overrides]
    episodes = QUICK["eval_episodes"] if quick else EVAL_EPISODES
    full_length = [config_key(c) for c in configs if quick and load_config(
        resolve_config_path(c), user_overrides).safety.lam > 0]
    jobs = [job for c in configs for job in plan_jobs(
        out, [c], seeds, user_overrides if config_key(c) in full_length else overrides,
        episodes)]
    task_kwargs = to_task_kwargs(load_config(jobs[0]["config_path"], overrides).task)
    controller_jobs = [{"controller": name, "task_kwargs": task_kwargs,
                        "eval_episodes": episodes, "run_dir": str(out / "controllers" / name)}
                       for name in controllers]
    jobs_all = jobs + controller_jobs
    unknown = sorted(set(controllers) - {"mpc", "lqi"})
    if unknown:
        raise ValueError(f"controllers {unknown}: allowed {REFERENCE_CONTROLLERS}")
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    t0 = time.perf_counter()
    results = []
    todo = [j for j in jobs_all if not (Path(j["run_dir"]) / "result.json").exists()]
    for job in jobs_all:
        if job not in todo:
            results.append(json.loads((Path(job["run_dir"]) / "result.json").read_text()))
    bar = tqdm(total=len(jobs_all), initial=len(jobs_all) - len(todo), unit="run",
               disable=not progress, desc="reproduce", dynamic_ncols=True)
    if todo:
        if workers == 1:
            for job in todo:
                results.append(_run(job))
                bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = [pool.submit(_run, job) for job in todo]
                for future in as_completed(futures):
                    results.append(future.result())
                    bar.update(1)
    bar.close()
    wall = time.perf_counter() - t0
    meta = {"configs": [config_key(c) for c in configs], "controllers": list(controllers),
            "seeds": seeds, "quick": quick, "quick_full_length": full_length,
            "overrides": overrides, "eval_episodes": episodes, "workers": workers,
            "wall_seconds_this_call": wall, "runs_trained_this_call": len(todo)}
    previous = out / "meta.json"
    if previous.exists() and not todo:
        meta["wall_seconds_this_call"] = json.loads(previous.read_text()).get(
            "wall_seconds_this_call", wall)
    atomic_write_json(previous, meta)
    key = {c: i for i, c in enumerate(meta["configs"] + meta["controllers"])}
    results.sort(key=lambda r: (key[r["config"]], r["seed"]))
    return write_outputs(out, results, meta, jobs)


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
                values = np.array([r[reference][metric] for r in runs], dtype=float)
                row[f"{metric}_mean"] = float(np.nanmean(values)) if np.isfinite(
                    values).any() else float("nan")
                row[f"{metric}_std"] = float(np.nanstd(values, ddof=1)) if len(values) > 1 \
                    else 0.0
            rows.append(row)
    return rows


__all__ = ["reproduce", "run_one", "run_controller", "summarise", "PAPER_CONFIGS"]
