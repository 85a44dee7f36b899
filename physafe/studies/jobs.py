"""The job functions the runner executes: train-and-evaluate one run, evaluate a controller.

Each is a plain top-level function of a job dict (see :mod:`physafe.studies.runner`),
returns the result dict the runner writes to ``run_dir/result.json``.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np

from physafe.config import builtin_config_path, load_config, to_task_kwargs
from physafe.evaluation.rollout import EVAL_SEED_OFFSET, evaluate
from physafe.io import append_csv_row, atomic_write_json
from physafe.reporting.summary import EVAL_CURVE, EVAL_CURVE_COLUMNS, REFERENCES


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


def profile_callback(cfg, run_dir: Path, every: int):
    """A ``train`` callback that evaluates the policy on the profile every ``every`` updates
    (and after the last one) and appends the metrics to ``run_dir/eval_curve.csv``."""
    from physafe.evaluation.policy import Policy

    task_kwargs = to_task_kwargs(cfg.task)
    path = run_dir / EVAL_CURVE

    def callback(row: dict, policy) -> None:
        update = int(row["update"])
        if update % every and update != cfg.num_updates:
            return
        # physafe's trainer hands its ActorCritic, the SB3 trainer a Policy (evaluated at once)
        controller = policy if isinstance(policy, Policy) else Policy(copy.deepcopy(policy))
        metrics, _ = evaluate(controller, task_kwargs, reference="profile")
        curve = {"update": update, "global_step": int(row["global_step"])}
        curve.update({k: metrics[k] for k in EVAL_CURVE_COLUMNS[2:]})
        append_csv_row(path, curve)

    return callback


def run_one(job: dict) -> dict:
    """Train (or resume) and evaluate one (configuration, seed); returns its result.

    Job keys: ``run_dir``, ``config`` (label), ``config_path``, ``overrides`` (``--set``
    items), ``seed``, ``eval_episodes`` and optionally ``eval_every`` (updates between
    profile evaluations during training, for the safety-over-training curves) and ``grid``
    (the swept values, recorded in the result). The result is also written atomically to
    ``result.json``; its presence marks the run complete.
    """
    from physafe.training import train

    run_dir = Path(job["run_dir"])
    result_path = run_dir / "result.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    cfg = load_config(job["config_path"], [*job["overrides"], f"seed={job['seed']}"])
    every = job.get("eval_every")
    callback = profile_callback(cfg, run_dir, int(every)) if every else None
    t0 = time.perf_counter()
    train(cfg, run_dir, progress=False, callback=callback)
    return evaluate_trained(job, cfg, time.perf_counter() - t0)


def evaluate_trained(job: dict, cfg, train_seconds: float) -> dict:
    """The result of a trained run (``job["run_dir"]`` holds its policy): its metrics on
    every reference, written atomically to ``result.json``."""
    from physafe.evaluation.evaluate_run import predicted_violation_rate
    from physafe.evaluation.gym_eval import evaluate_gym, is_gym_run
    from physafe.evaluation.policy import load_policy

    run_dir = Path(job["run_dir"])
    policy = load_policy(run_dir)
    task_kwargs = to_task_kwargs(cfg.task)
    result = {"config": job["config"], "name": cfg.name, "lam": cfg.safety.lam,
              "seed": job["seed"], "train_seconds": train_seconds}
    if job.get("grid"):
        result["grid"] = dict(job["grid"])
    if job.get("seed_group"):
        result["seed_group"] = list(job["seed_group"])
    if is_gym_run(cfg):  # another Gymnasium env: its return, not the Aero 2's metrics
        result["gym"] = evaluate_gym(policy, cfg.env, job["eval_episodes"])
    else:
        result.update(_evaluate_all(policy, task_kwargs, job["eval_episodes"],
                                    lambda traj: predicted_violation_rate(policy, cfg, traj)))
    atomic_write_json(run_dir / "result.json", result)
    return result


def run_group(job: dict) -> dict:
    """Train (or resume) a seed group (:mod:`physafe.training.group`) and evaluate each of
    its runs; returns ``{"members": [each run's result]}``.

    Job keys: ``members`` (run_one jobs of one configuration and ``--set`` items, differing
    in seed and run_dir; or of configurations that differ only in lambda, a mixed group)
    and ``run_dir`` (the group's directory: its checkpoint and this result). A member
    whose ``result.json`` exists is not evaluated again.
    """
    from physafe.training.group import train_group

    members = job["members"]
    cfgs = [load_config(m["config_path"], [*m["overrides"], f"seed={m['seed']}"])
            for m in members]
    labels = [m["config"] for m in members]
    seeds = [m["seed"] for m in members]
    mixed = len(set(labels)) > 1
    run_dirs = [Path(m["run_dir"]) for m in members]
    callbacks = [profile_callback(c, d, int(m["eval_every"])) if m.get("eval_every") else None
                 for c, d, m in zip(cfgs, run_dirs, members)]
    t0 = time.perf_counter()
    train_group(cfgs if mixed else cfgs[0], seeds, run_dirs, job["run_dir"], progress=False,
                callbacks=callbacks, labels=labels if mixed else None)
    train_seconds = (time.perf_counter() - t0) / len(members)  # the group's time, per run
    group = [f"{label}:{seed}" for label, seed in zip(labels, seeds)] if mixed else seeds
    results = []
    for member, cfg in zip(members, cfgs):
        path = Path(member["run_dir"]) / "result.json"
        if path.exists():
            results.append(json.loads(path.read_text()))
            continue
        results.append(evaluate_trained({**member, "seed_group": group}, cfg, train_seconds))
    return {"members": results}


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
    from physafe.controllers import make_controller
    from physafe.envs import make_task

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


def run_job(job: dict) -> dict:
    """The runner's function for reproductions and sweeps: a controller, a seed group or a
    training run."""
    if "controller" in job:
        return run_controller(job)
    return run_group(job) if "members" in job else run_one(job)


__all__ = ["run_one", "run_controller", "run_group", "run_job", "evaluate_trained",
           "resolve_config_path", "config_key", "profile_callback"]
