"""Workers of bench/bench_train.py, each run in a fresh process (``python
bench/_train_workers.py KIND JSON_ARGS``, prints one JSON line), and the progress helpers
the summaries share. Split from bench_train.py to keep each file under ~500 lines."""

from __future__ import annotations

import copy
import csv
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve()
REPO = BENCH.parent.parent
SAFETY_SUBSAMPLES = (256, 128)  # safety.batch_size values measured in part B


# --------------------------------------------------------------------------- helpers


def _median(xs):
    xs = [x for x in xs if x is not None]
    return float(statistics.median(xs)) if xs else None


def _read_progress(run_dir: Path) -> list[dict]:
    with open(run_dir / "progress.csv", newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _sustained(checkpoints: list[dict], threshold: float, confirm: int) -> dict | None:
    """The first checkpoint below ``threshold`` whose next ``confirm`` checkpoints are too."""
    need = confirm + 1
    for i in range(len(checkpoints) - need + 1):
        if all(c["rmse_deg"] < threshold for c in checkpoints[i:i + need]):
            return checkpoints[i]
    return None


def _done(checkpoints: list[dict], threshold: float, confirm: int) -> bool:
    """Stop training: the last ``confirm + 1`` evaluations are all below the threshold."""
    last = checkpoints[-(confirm + 1):]
    return len(last) == confirm + 1 and all(c["rmse_deg"] < threshold for c in last)


def steady_sps(checkpoints: list[dict]) -> float | None:
    """Steady training speed, the same for both libraries: the median over the training
    units after the first (a physafe update; an SB3 2,048-step ``.learn`` chunk, i.e. one of
    its rollouts + updates) of steps / wall seconds between consecutive evaluations
    (evaluation excluded). The first unit (construction, compile) is left out."""
    rates = [(b["global_step"] - a["global_step"]) / (b["train_clock_s"] - a["train_clock_s"])
             for a, b in zip(checkpoints, checkpoints[1:])
             if b["train_clock_s"] > a["train_clock_s"]]
    return _median(rates) if rates else None


def _setup_torch():
    """One torch thread; torch._dynamo imported before any clock starts (torch.optim pulls
    it in on the first optimiser, ~1.3 s, for either library; the direct worker also sets
    its recompile limit)."""
    import torch
    import torch._dynamo  # noqa: F401

    torch.set_num_threads(1)
    return torch


# --------------------------------------------------------------------------- workers
# Each worker runs in a fresh subprocess and prints one JSON line (the last line).


def worker_physafe(args: dict) -> dict:
    """Part A for physafe: one train() call, evaluated after every update until sustained."""
    torch = _setup_torch()
    from physafe.config import builtin_config_path, load_config, to_task_kwargs
    from physafe.envs.task import make_task
    from physafe.evaluation.policy import Policy
    from physafe.evaluation.rollout import evaluate
    from physafe.training import build_policy, train

    overrides = [f"seed={args['seed']}", f"compile={'true' if args['compile'] else 'false'}"]
    cfg = load_config(builtin_config_path(args["config"]), overrides)
    task_kwargs = to_task_kwargs(cfg.task)
    torch.manual_seed(cfg.seed)  # an untrained policy of the same architecture, for scale
    untrained = Policy(build_policy(cfg, make_task(**task_kwargs).obs_dim, 2))
    rmse0 = evaluate(untrained, task_kwargs, reference="profile")[0]["rmse_deg"]

    checkpoints: list[dict] = []
    excluded = [0.0]  # evaluation seconds inside the train() call
    budget_updates = max(1, args["budget_steps"] // cfg.batch_size)

    def callback(row, policy):
        t = time.perf_counter()
        metrics, _ = evaluate(Policy(policy), task_kwargs, reference="profile")
        policy.train()
        clock = t - t0 - excluded[0]
        checkpoints.append({"update": int(row["update"]),
                            "global_step": int(row["global_step"]),
                            "train_clock_s": clock, "rmse_deg": metrics["rmse_deg"]})
        excluded[0] += time.perf_counter() - t
        return _done(checkpoints, args["threshold"], args["confirm"]) \
            or int(row["update"]) >= budget_updates

    t0 = time.perf_counter()
    train(cfg, Path(args["run_dir"]), progress=False, callback=callback)
    clock = time.perf_counter() - t0 - excluded[0]
    reached = next((c for c in checkpoints if c["rmse_deg"] < args["threshold"]), None)
    sustained = _sustained(checkpoints, args["threshold"], args["confirm"])
    rows = _read_progress(Path(args["run_dir"]))
    per_update = [r["rollout_seconds"] + r["update_seconds"] for r in rows]
    steady = _median(per_update[1:]) if len(per_update) > 1 else per_update[0]
    first_excess = max(0.0, per_update[0] - steady)
    best = min(checkpoints, key=lambda c: c["rmse_deg"])

    def minus_compile(c):
        return None if c is None else c["train_clock_s"] - first_excess

    return {
        "config": args["config"], "seed": args["seed"], "compile": args["compile"],
        "warm_cache": args.get("warm_cache", False), "batch_size": cfg.batch_size,
        "untrained_rmse_deg": rmse0, "reached": reached is not None,
        "time_to_threshold_s": reached["train_clock_s"] if reached else None,
        "steps_to_threshold": reached["global_step"] if reached else None,
        "compile_free_time_s": minus_compile(reached),
        "sustained_time_s": sustained["train_clock_s"] if sustained else None,
        "sustained_steps": sustained["global_step"] if sustained else None,
        "sustained_compile_free_time_s": minus_compile(sustained),
        "best_rmse_deg": best["rmse_deg"], "train_clock_s": clock,
        "eval_seconds_excluded": excluded[0], "in_loop_seconds": float(sum(per_update)),
        "first_update_excess_s": first_excess, "steady_sps": steady_sps(checkpoints),
        "checkpoints": checkpoints,
    }


class SB3Controller:
    """A Controller around an SB3 model: deterministic ``predict`` on the observation."""

    def __init__(self, model):
        self.model = model

    def reset(self, num_envs: int) -> None:
        pass

    def act(self, obs, state, window):
        import torch

        action, _ = self.model.predict(obs.to(torch.float32).numpy(), deterministic=True)
        return torch.as_tensor(np.asarray(action), dtype=torch.float64)


def worker_sb3(args: dict) -> dict:
    """Part A for SB3: default PPO, chunked .learn until threshold / steps / minutes."""
    _setup_torch()
    import gymnasium as gym
    import stable_baselines3
    from stable_baselines3 import PPO

    import physafe  # noqa: F401 - registers the environment
    from physafe.config import TaskConfig, to_task_kwargs
    from physafe.evaluation.rollout import evaluate

    task_kwargs = to_task_kwargs(TaskConfig())  # the defaults gym.make uses
    t0 = time.perf_counter()
    env = gym.make("physafe/Aero2Tracking-v0")
    model = PPO("MlpPolicy", env, seed=args["seed"], device="cpu", verbose=0)
    clock = time.perf_counter() - t0
    hyper = {"n_steps": model.n_steps, "batch_size": model.batch_size,
             "learning_rate": model.learning_rate, "n_epochs": model.n_epochs,
             "gamma": model.gamma, "gae_lambda": model.gae_lambda,
             "net_arch": str(model.policy.net_arch)}
    rmse0 = evaluate(SB3Controller(model), task_kwargs, reference="profile")[0]["rmse_deg"]
    eval_seconds, checkpoints, reached = 0.0, [], None
    stop_reason = "steps budget"
    while model.num_timesteps < args["budget_steps"]:
        if clock >= args["budget_seconds"]:
            stop_reason = "time budget"
            break
        t1 = time.perf_counter()
        model.learn(args["chunk_steps"], reset_num_timesteps=False, progress_bar=False)
        clock += time.perf_counter() - t1
        t2 = time.perf_counter()
        metrics, _ = evaluate(SB3Controller(model), task_kwargs, reference="profile")
        eval_seconds += time.perf_counter() - t2
        checkpoints.append({"global_step": int(model.num_timesteps), "train_clock_s": clock,
                            "rmse_deg": metrics["rmse_deg"]})
        print(f"sb3 seed={args['seed']} step {model.num_timesteps} clock {clock:.1f}s rmse "
              f"{metrics['rmse_deg']:.2f}", file=sys.stderr, flush=True)
        if reached is None and metrics["rmse_deg"] < args["threshold"]:
            reached = checkpoints[-1]
        if _done(checkpoints, args["threshold"], args["confirm"]):
            stop_reason = "threshold (sustained)"
            break
    sustained = _sustained(checkpoints, args["threshold"], args["confirm"])
    best = min(checkpoints, key=lambda c: c["rmse_deg"])
    return {
        "seed": args["seed"], "sb3_version": stable_baselines3.__version__,
        "hyperparameters": hyper, "chunk_steps": args["chunk_steps"],
        "budget_steps": args["budget_steps"], "budget_seconds": args["budget_seconds"],
        "untrained_rmse_deg": rmse0, "reached": reached is not None,
        "stop_reason": stop_reason,
        "time_to_threshold_s": reached["train_clock_s"] if reached else None,
        "steps_to_threshold": reached["global_step"] if reached else None,
        "rmse_at_stop_deg": checkpoints[-1]["rmse_deg"] if checkpoints else None,
        "confirm_chunks": args["confirm"],
        "sustained_time_s": sustained["train_clock_s"] if sustained else None,
        "sustained_steps": sustained["global_step"] if sustained else None,
        "best_rmse_deg": best["rmse_deg"], "best_at_step": best["global_step"],
        "train_clock_s": clock, "steps_trained": int(model.num_timesteps),
        "sps": model.num_timesteps / clock, "steady_sps": steady_sps(checkpoints),
        "eval_seconds_excluded": eval_seconds,
        "checkpoints": checkpoints,
    }


def worker_progress(args: dict) -> dict:
    """Part B from real runs: ``updates`` updates; medians from progress.csv."""
    _setup_torch()
    from physafe.config import builtin_config_path, load_config
    from physafe.training import train

    cfg = load_config(builtin_config_path(args["config"]),
                      [f"compile={'true' if args['compile'] else 'false'}",
                       f"safety.lam={args['lam']}", "seed=0"])
    run_dir = Path(args["run_dir"])
    train(cfg, run_dir, progress=False, max_updates=args["updates"])
    rows = _read_progress(run_dir)[args["skip"]:]
    upd = [r["update_seconds"] for r in rows]
    roll = [r["rollout_seconds"] for r in rows]
    return {"config": args["config"], "lam": args["lam"], "compile": args["compile"],
            "updates": args["updates"], "skipped": args["skip"],
            "median_update_seconds": _median(upd), "median_rollout_seconds": _median(roll),
            "median_total_seconds": _median([a + b for a, b in zip(upd, roll)])}


def worker_direct(args: dict) -> dict:
    """Part B directly: ppo_update on one fixed batch, without / with the lookahead."""
    torch = _setup_torch()
    from physafe.config import builtin_config_path, load_config
    from physafe.ppo import RolloutBuffer, ppo_update
    from physafe.safety import SafetyLookahead
    from physafe.training.trainer import (
        _hyperparameters,
        build_env,
        build_policy,
        build_safety,
        collect_rollout,
    )

    # five lookahead variants x (state without / with grad) are more graphs than dynamo's
    # default limit of 8 per function; a training run needs three
    torch._dynamo.config.recompile_limit = 32
    cfg = load_config(builtin_config_path(args["config"]),
                      [f"compile={'true' if args['compile'] else 'false'}", "seed=0"])
    p = cfg.ppo
    torch.manual_seed(cfg.seed)
    env = build_env(cfg)
    policy = build_policy(cfg, env.obs_dim, 2)
    probe = build_safety(cfg, env)  # only for window_length, as train.py sizes the buffer
    buffer = RolloutBuffer(p.num_steps, p.num_envs, env.obs_dim, 2,
                           {"physical_state": (4,), "reference_window": (probe.window_length,)})
    obs = env.reset(seed=cfg.seed)
    start = torch.ones(p.num_envs)
    for _ in range(3):  # a few rollouts in, so normalisation statistics are not trivial
        obs, start = collect_rollout(env, policy, buffer, obs, start, p.gamma,
                                     probe.window_length)
        policy.obs_norm.update(buffer.obs)
    with torch.no_grad():
        last_value = policy.value(obs)
    adv, targets = buffer.compute_advantages(last_value, start, p.gamma, p.gae_lambda)
    batch = buffer.flatten(adv, targets)
    hp = _hyperparameters(cfg)
    h = cfg.safety.horizon

    def lookahead(lam, m=None):
        return SafetyLookahead(env.task, lam, h, seed=7919, compile=args["compile"],
                               batch_size=m)

    variants = {"none": None, "lam0": lookahead(0.0), "lam150": lookahead(150.0)}
    for m in SAFETY_SUBSAMPLES:
        variants[f"lam150_m{m}"] = lookahead(150.0, m)
    policy0 = copy.deepcopy(policy.state_dict())
    times: dict[str, list[float]] = {k: [] for k in variants}
    for rep in range(args["warmup"] + args["repeats"]):
        for name, aux in variants.items():
            policy.load_state_dict(policy0)
            optimizer = torch.optim.Adam(policy.parameters(), lr=p.learning_rate, eps=1e-5)
            shuffle = torch.Generator().manual_seed(104729)
            t0 = time.perf_counter()
            if aux is not None:
                aux.new_update()  # as train.py does: lam = 0 measures once per update
            ppo_update(policy, optimizer, batch, hp, shuffle, aux)
            if rep >= args["warmup"]:
                times[name].append(time.perf_counter() - t0)
    med = {k: _median(v) for k, v in times.items()}
    return {"config": args["config"], "compile": args["compile"],
            "batch_size": cfg.batch_size, "minibatch_size": cfg.minibatch_size,
            "minibatch_steps": hp.num_minibatches * hp.update_epochs, "horizon": h,
            "repeats": args["repeats"], "median_seconds": med,
            "overhead_pct": {k: 100.0 * (v / med["none"] - 1.0) for k, v in med.items()}}


WORKERS = {"physafe": worker_physafe, "sb3": worker_sb3, "progress": worker_progress,
           "direct": worker_direct}


if __name__ == "__main__":
    result = WORKERS[sys.argv[1]](json.loads(sys.argv[2]))
    sys.stdout.flush()
    print(json.dumps(result), flush=True)
