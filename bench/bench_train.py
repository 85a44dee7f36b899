"""Benchmark of training: wall-clock to a fixed tracking quality, and the safety term's cost.

A. Time to threshold. The evaluation RMSE on the fixed evaluation profile
   (:func:`physafe.experiments.evaluation.evaluate`, ``reference="profile"``, deterministic
   policy) must drop below ``--threshold`` degrees (12: an untrained policy gets ~28 deg, a
   converged Naive policy ~9.3 deg). Checked after every chunk of training; evaluation time
   is excluded from the training clock.

   * physafe's PPO, the shipped ``naive`` config (lambda = 0, 1M steps, 64 envs x 64 steps
     = 4096 steps per update), ``checkpoint_every=1``, trained by repeated
     ``train(cfg, run_dir, max_updates=chunk)`` calls (each resumes the checkpoint), for
     ``compile=true`` (the config's) and ``compile=false``. The clock is everything the
     ``train`` calls take: environment/model construction, torch.compile (cold: every run
     is a fresh process with an empty Inductor cache), checkpoints, progress files. The
     "compile-free" figure subtracts the first update's excess over the steady per-update
     time.
   * Stable-Baselines3 PPO with its defaults (``PPO("MlpPolicy", gym.make(...), seed=s)``:
     n_steps 2048, batch 64, lr 3e-4, 10 epochs), ``.learn`` in chunks with
     ``reset_num_timesteps=False``, evaluated through the same ``evaluate`` call by a
     Controller wrapping ``model.predict(obs, deterministic=True)``. Stops at the threshold,
     at ``--sb3-steps`` or at ``--sb3-minutes`` of training clock, whichever comes first.

B. Update-time overhead of the safety term.
   * From ``progress.csv`` of real training runs (naive config, ``max_updates``
     updates each, first ``--skip`` updates dropped): median ``update_seconds`` and
     ``rollout_seconds`` at lambda = 150 vs lambda = 0, for compile true and false.
     (lambda = 0 runs the lookahead without a graph on one minibatch per update, to log
     predicted violations.)
   * Directly: :func:`physafe.ppo.ppo_update` on one fixed rollout batch (built as
     ``train.py`` builds it) with ``aux_actor_loss=None`` vs ``SafetyLookahead(lam=0)`` vs
     ``SafetyLookahead(lam=150)``, median over repeats (interleaved; policy and optimiser
     reset before each repeat).

Every measurement runs in its own subprocess (``torch.set_num_threads(1)``), one after
another, so nothing (compiled code, caches, threads) carries over between them.

Run: ``python bench/bench_train.py [--out bench/results]`` (about 15 minutes on 2 CPU
cores). ``--quick`` is a minutes-long smoke test with tiny budgets (it does not write into
``bench/results`` unless ``--out`` says so). Writes ``train.json`` and ``train.md``.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve()
REPO = BENCH.parent.parent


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


def _setup_torch():
    import torch

    torch.set_num_threads(1)
    return torch


# --------------------------------------------------------------------------- workers
# Each worker runs in a fresh subprocess and prints one JSON line (the last line).


def worker_physafe(args: dict) -> dict:
    """Part A for physafe: chunked training of the naive config until the threshold."""
    torch = _setup_torch()
    from physafe.experiments.config import builtin_config_path, load_config, to_task_kwargs
    from physafe.experiments.evaluation import evaluate
    from physafe.experiments.policy import Policy, load_policy
    from physafe.experiments.train import build_policy, train

    overrides = [f"seed={args['seed']}", "checkpoint_every=1",
                 f"compile={'true' if args['compile'] else 'false'}"]
    cfg = load_config(builtin_config_path("naive"), overrides)
    task_kwargs = to_task_kwargs(cfg.task)
    run_dir = Path(args["run_dir"])
    max_updates = min(cfg.num_updates, max(1, args["budget_steps"] // cfg.batch_size))

    torch.manual_seed(cfg.seed)  # an untrained policy of the same architecture, for scale
    from physafe.envs.task import make_task

    untrained = Policy(build_policy(cfg, make_task(**task_kwargs).obs_dim, 2))
    rmse0 = evaluate(untrained, task_kwargs, reference="profile")[0]["rmse_deg"]

    clock, eval_seconds, checkpoints, calls = 0.0, 0.0, [], []
    reached = None
    update = 0
    while update < max_updates:
        k = min(args["chunk"], max_updates - update)
        t0 = time.perf_counter()
        row = train(cfg, run_dir, progress=False, max_updates=k)
        dt = time.perf_counter() - t0
        clock += dt
        update = int(row["update"])
        t1 = time.perf_counter()
        metrics, _ = evaluate(load_policy(run_dir), task_kwargs, reference="profile")
        eval_seconds += time.perf_counter() - t1
        calls.append({"updates": k, "seconds": dt})
        checkpoints.append({"update": update, "global_step": int(row["global_step"]),
                            "train_clock_s": clock, "rmse_deg": metrics["rmse_deg"]})
        print(f"physafe compile={args['compile']} seed={args['seed']} update {update} "
              f"step {int(row['global_step'])} clock {clock:.1f}s rmse "
              f"{metrics['rmse_deg']:.2f}", file=sys.stderr, flush=True)
        if reached is None and metrics["rmse_deg"] < args["threshold"]:
            reached = checkpoints[-1]
        if _done(checkpoints, args["threshold"], args["confirm"]):
            break
    sustained = _sustained(checkpoints, args["threshold"], args["confirm"])

    rows = _read_progress(run_dir)
    per_update = [r["rollout_seconds"] + r["update_seconds"] for r in rows]
    steady = _median(per_update[1:]) if len(per_update) > 1 else per_update[0]
    first_excess = max(0.0, per_update[0] - steady)
    in_loop = float(sum(per_update))
    best = min(checkpoints, key=lambda c: c["rmse_deg"])
    return {
        "seed": args["seed"], "compile": args["compile"], "chunk_updates": args["chunk"],
        "batch_size": cfg.batch_size, "config_num_updates": cfg.num_updates,
        "budget_updates": max_updates, "untrained_rmse_deg": rmse0,
        "reached": reached is not None,
        "time_to_threshold_s": reached["train_clock_s"] if reached else None,
        "steps_to_threshold": reached["global_step"] if reached else None,
        "updates_to_threshold": reached["update"] if reached else None,
        "rmse_at_stop_deg": checkpoints[-1]["rmse_deg"],
        "best_rmse_deg": best["rmse_deg"], "best_at_step": best["global_step"],
        "train_clock_s": clock, "eval_seconds_excluded": eval_seconds,
        "in_loop_seconds": in_loop,  # sum of rollout_seconds + update_seconds
        "call_overhead_seconds": clock - in_loop,  # env/model build, resume, checkpoints
        "first_update_seconds": per_update[0], "steady_update_seconds": steady,
        "first_update_excess_s": first_excess,  # ~ compile time of the env and lookahead
        "compile_free_time_s": (reached["train_clock_s"] - first_excess) if reached else None,
        "confirm_chunks": args["confirm"],
        "sustained_time_s": sustained["train_clock_s"] if sustained else None,
        "sustained_compile_free_time_s": (sustained["train_clock_s"] - first_excess)
        if sustained else None,
        "sustained_steps": sustained["global_step"] if sustained else None,
        "steady_sps": cfg.batch_size / steady,
        "median_rollout_seconds": _median([r["rollout_seconds"] for r in rows[1:]]),
        "median_update_seconds": _median([r["update_seconds"] for r in rows[1:]]),
        "checkpoints": checkpoints, "calls": calls,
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
    from physafe.experiments.config import TaskConfig, to_task_kwargs
    from physafe.experiments.evaluation import evaluate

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
        "sps": model.num_timesteps / clock, "eval_seconds_excluded": eval_seconds,
        "checkpoints": checkpoints,
    }


def worker_progress(args: dict) -> dict:
    """Part B(1): a real training run of ``updates`` updates; medians from progress.csv."""
    _setup_torch()
    from physafe.experiments.config import builtin_config_path, load_config
    from physafe.experiments.train import train

    cfg = load_config(builtin_config_path("naive"),
                      [f"compile={'true' if args['compile'] else 'false'}",
                       f"safety.lam={args['lam']}", "seed=0"])
    run_dir = Path(args["run_dir"])
    t0 = time.perf_counter()
    train(cfg, run_dir, progress=False, max_updates=args["updates"])
    wall = time.perf_counter() - t0
    rows = _read_progress(run_dir)[args["skip"]:]
    upd = [r["update_seconds"] for r in rows]
    roll = [r["rollout_seconds"] for r in rows]
    return {"lam": args["lam"], "compile": args["compile"], "updates": args["updates"],
            "skipped": args["skip"], "n": len(rows), "wall_s": wall,
            "median_update_seconds": _median(upd), "median_rollout_seconds": _median(roll),
            "min_update_seconds": min(upd), "max_update_seconds": max(upd),
            "median_total_seconds": _median([a + b for a, b in zip(upd, roll)]),
            "update_seconds": upd, "rollout_seconds": roll}


def worker_direct(args: dict) -> dict:
    """Part B(2): ppo_update on one fixed batch, without / with the lookahead (lam 0, 150)."""
    torch = _setup_torch()
    from physafe.experiments.config import builtin_config_path, load_config
    from physafe.experiments.train import (
        _hyperparameters,
        build_env,
        build_policy,
        build_safety,
        collect_rollout,
    )
    from physafe.ppo import RolloutBuffer, ppo_update
    from physafe.safety import SafetyLookahead

    cfg = load_config(builtin_config_path("naive"),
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
    obs, start = collect_rollout(env, policy, buffer, obs, start, p.gamma,
                                 probe.window_length)  # the rollout of train.py
    with torch.no_grad():
        last_value = policy.value(obs)
    adv, targets = buffer.compute_advantages(last_value, start, p.gamma, p.gae_lambda)
    batch = buffer.flatten(adv, targets)
    hp = _hyperparameters(cfg)
    s = cfg.safety
    variants = {
        "no_safety_module": None,
        "lookahead_lam0": SafetyLookahead(env.task, 0.0, s.horizon, seed=7919,
                                          compile=args["compile"]),
        "lookahead_lam150": SafetyLookahead(env.task, 150.0, s.horizon, seed=7919,
                                            compile=args["compile"]),
    }
    policy0 = copy.deepcopy(policy.state_dict())
    times: dict[str, list[float]] = {k: [] for k in variants}
    first: dict[str, float] = {}
    for rep in range(args["warmup"] + args["repeats"]):
        for name, aux in variants.items():
            policy.load_state_dict(policy0)
            optimizer = torch.optim.Adam(policy.parameters(), lr=p.learning_rate, eps=1e-5)
            shuffle = torch.Generator().manual_seed(104729)
            t0 = time.perf_counter()
            ppo_update(policy, optimizer, batch, hp, shuffle, aux)
            dt = time.perf_counter() - t0
            if rep == 0:
                first[name] = dt
            if rep >= args["warmup"]:
                times[name].append(dt)
    med = {k: _median(v) for k, v in times.items()}
    base = med["no_safety_module"]
    return {"compile": args["compile"], "batch_size": cfg.batch_size,
            "minibatch_size": cfg.minibatch_size, "epochs": p.update_epochs,
            "horizon": s.horizon, "warmup": args["warmup"], "repeats": args["repeats"],
            "median_seconds": med, "first_call_seconds": first,
            "min_seconds": {k: min(v) for k, v in times.items()},
            "overhead_vs_no_module_pct": {k: 100.0 * (v / base - 1.0) for k, v in med.items()},
            "times": times}


WORKERS = {"physafe": worker_physafe, "sb3": worker_sb3, "progress": worker_progress,
           "direct": worker_direct}


def run_worker(kind: str, args: dict, work: Path, cache: Path | None = None) -> dict:
    """Run one worker in a fresh process with torch.compile caches in ``cache``.

    Without ``cache`` the process gets its own empty cache (a cold compile), removed after;
    a given ``cache`` folder is kept (a later worker with the same folder compiles warm).
    """
    keep = cache is not None
    cache = Path(tempfile.mkdtemp(prefix=f"inductor_{kind}_", dir=work)) if cache is None \
        else cache
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(cache / "inductor"),
               TRITON_CACHE_DIR=str(cache / "triton"), OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    busy0, children0 = _busy_cpu_seconds(), _children_cpu_seconds()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(BENCH), "_worker", kind, json.dumps(args)],
                          cwd=REPO, env=env, stdout=subprocess.PIPE, text=True,
                          check=False)
    if not keep:
        shutil.rmtree(cache, ignore_errors=True)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {kind} {args} failed with exit code {proc.returncode}")
    wall = time.perf_counter() - t0
    busy, own = _busy_cpu_seconds() - busy0, _children_cpu_seconds() - children0
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = wall
    # contention: CPU the rest of the machine used meanwhile, in cores (0 = quiet machine)
    out["worker_cpu_cores"] = own / wall
    out["other_cpu_cores"] = max(0.0, (busy - own) / wall)
    return out


# --------------------------------------------------------------------------- orchestration


def _busy_cpu_seconds() -> float:
    """Machine-wide non-idle CPU seconds so far (all cores), from /proc/stat."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except OSError:  # pragma: no cover - not Linux
        return float("nan")
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    busy = sum(fields[:8]) - idle  # user nice system idle iowait irq softirq steal
    return busy / os.sysconf("SC_CLK_TCK")


def _children_cpu_seconds() -> float:
    t = os.times()
    return t.children_user + t.children_system


def machine_info() -> dict:
    import torch

    info = {"python": sys.version.split()[0], "platform": platform.platform(),
            "processor": _cpu_name(), "nproc": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": 1, "load_average_at_start": list(os.getloadavg()),
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    try:
        import gymnasium
        import stable_baselines3

        info["gymnasium"], info["sb3"] = gymnasium.__version__, stable_baselines3.__version__
    except ImportError:  # pragma: no cover
        pass
    others = subprocess.run(["pgrep", "-af", "physafe reproduce"], capture_output=True,
                            text=True, check=False).stdout.strip()
    info["physafe_reproduce_running_at_start"] = bool(others)
    return info


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:  # pragma: no cover
        pass
    return platform.processor() or platform.machine()


def _ratio(sb3: dict, ph: dict, sb3_key: str, ph_key: str, sb3_all: bool) -> dict | None:
    """SB3 / physafe of two medians; a lower bound (SB3's whole clock) if SB3 fell short."""
    num, den = sb3[sb3_key if sb3_all else "median_train_clock_s"], ph[ph_key]
    if num is None or den is None:
        return None
    value = num / den
    return {"ratio": value, "lower_bound": not sb3_all,
            # a lower bound below 10x neither shows nor refutes the target
            "target_10x_met": True if value >= 10.0 else (False if sb3_all else None)}


def summarise_a(physafe_runs: list[dict], sb3_runs: list[dict], threshold: float) -> dict:
    out: dict = {"threshold_deg": threshold, "physafe": {}, "sb3": {}}
    variants = [("compile_true", True, False), ("compile_false", False, False),
                ("compile_true_warm_cache", True, True)]
    for key, compile_, warm in variants:
        runs = [r for r in physafe_runs
                if r["compile"] is compile_ and r.get("warm_cache", False) is warm]
        if not runs:
            continue
        out["physafe"][key] = {
            "seeds": [r["seed"] for r in runs], "reached": [r["reached"] for r in runs],
            "all_reached": all(r["reached"] for r in runs),
            "all_sustained": all(r["sustained_time_s"] is not None for r in runs),
            "median_time_to_threshold_s": _median([r["time_to_threshold_s"] for r in runs]),
            "median_compile_free_time_s": _median([r["compile_free_time_s"] for r in runs]),
            "median_steps_to_threshold": _median([r["steps_to_threshold"] for r in runs]),
            "median_sustained_time_s": _median([r["sustained_time_s"] for r in runs]),
            "median_sustained_compile_free_time_s": _median(
                [r["sustained_compile_free_time_s"] for r in runs]),
            "median_sustained_steps": _median([r["sustained_steps"] for r in runs]),
            "median_first_update_excess_s": _median([r["first_update_excess_s"]
                                                     for r in runs]),
            "median_steady_sps": _median([r["steady_sps"] for r in runs]),
            "median_best_rmse_deg": _median([r["best_rmse_deg"] for r in runs]),
            "median_other_cpu_cores": _median([r.get("other_cpu_cores") for r in runs]),
        }
    sb = {
        "seeds": [r["seed"] for r in sb3_runs], "reached": [r["reached"] for r in sb3_runs],
        "all_reached": bool(sb3_runs) and all(r["reached"] for r in sb3_runs),
        "all_sustained": bool(sb3_runs) and all(r["sustained_time_s"] is not None
                                                for r in sb3_runs),
        "median_time_to_threshold_s": _median([r["time_to_threshold_s"] for r in sb3_runs]),
        "median_steps_to_threshold": _median([r["steps_to_threshold"] for r in sb3_runs]),
        "median_sustained_time_s": _median([r["sustained_time_s"] for r in sb3_runs]),
        "median_sustained_steps": _median([r["sustained_steps"] for r in sb3_runs]),
        "median_train_clock_s": _median([r["train_clock_s"] for r in sb3_runs]),
        "median_steps_trained": _median([r["steps_trained"] for r in sb3_runs]),
        "median_best_rmse_deg": _median([r["best_rmse_deg"] for r in sb3_runs]),
        "median_sps": _median([r["sps"] for r in sb3_runs]),
        "median_other_cpu_cores": _median([r.get("other_cpu_cores") for r in sb3_runs]),
    }
    out["sb3"] = sb
    ratios = {}
    for key, ph in out["physafe"].items():
        first, sust = sb["all_reached"], sb["all_sustained"]
        steps_first = (sb["median_steps_to_threshold"] if first else sb["median_steps_trained"])
        steps_sust = (sb["median_sustained_steps"] if sust else sb["median_steps_trained"])
        ratios[key] = {
            "first_crossing_time": _ratio(sb, ph, "median_time_to_threshold_s",
                                          "median_time_to_threshold_s", first),
            "first_crossing_time_compile_free": _ratio(
                sb, ph, "median_time_to_threshold_s", "median_compile_free_time_s", first),
            "first_crossing_steps": (steps_first / ph["median_steps_to_threshold"]
                                     if ph["median_steps_to_threshold"] else None),
            "sustained_time": _ratio(sb, ph, "median_sustained_time_s",
                                     "median_sustained_time_s", sust),
            "sustained_time_compile_free": _ratio(
                sb, ph, "median_sustained_time_s", "median_sustained_compile_free_time_s",
                sust),
            "sustained_steps": (steps_sust / ph["median_sustained_steps"]
                                if ph["median_sustained_steps"] else None),
        }
    out["ratios"] = ratios
    return out


def summarise_b(progress_runs: list[dict], direct_runs: list[dict]) -> dict:
    out: dict = {"progress_csv": {}, "direct_ppo_update": {}}
    for compile_ in (True, False):
        key = f"compile_{str(compile_).lower()}"
        by_lam = {r["lam"]: r for r in progress_runs if r["compile"] is compile_}
        if 0.0 in by_lam and 150.0 in by_lam:
            a, b = by_lam[0.0], by_lam[150.0]
            pct = 100.0 * (b["median_update_seconds"] / a["median_update_seconds"] - 1.0)
            out["progress_csv"][key] = {
                "lam0_median_update_s": a["median_update_seconds"],
                "lam150_median_update_s": b["median_update_seconds"],
                "lam0_median_rollout_s": a["median_rollout_seconds"],
                "lam150_median_rollout_s": b["median_rollout_seconds"],
                "update_overhead_pct": pct,
                "total_overhead_pct": 100.0 * (b["median_total_seconds"]
                                               / a["median_total_seconds"] - 1.0),
                "target_30pct_met": pct <= 30.0,
                "lam0_other_cpu_cores": a.get("other_cpu_cores"),
                "lam150_other_cpu_cores": b.get("other_cpu_cores"),
            }
    for r in direct_runs:
        key = f"compile_{str(r['compile']).lower()}"
        med = r["median_seconds"]
        out["direct_ppo_update"][key] = {
            "median_seconds": med,
            "overhead_vs_no_module_pct": r["overhead_vs_no_module_pct"],
            "lam150_vs_lam0_pct": 100.0 * (med["lookahead_lam150"]
                                           / med["lookahead_lam0"] - 1.0),
            "target_30pct_met_vs_no_module": r["overhead_vs_no_module_pct"][
                "lookahead_lam150"] <= 30.0,
            "target_30pct_met_vs_lam0": med["lookahead_lam150"] / med["lookahead_lam0"]
            <= 1.3,
            "other_cpu_cores": r.get("other_cpu_cores"),
        }
    return out


def _fmt(x, spec=".1f", none="-"):
    return none if x is None else format(x, spec)


TARGET_TEXT = {True: "met", False: "NOT met", None: "not shown (lower bound < 10x)"}
VARIANT_LABELS = {"compile_true": "physafe compile=true (cold compile)",
                  "compile_false": "physafe compile=false",
                  "compile_true_warm_cache": "physafe compile=true, warm compile cache"}


def _ratio_text(x: dict | None) -> str:
    if x is None:
        return "-"
    return f"{'> ' if x['lower_bound'] else ''}{x['ratio']:.2f}x"


def _cores(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def markdown(r: dict) -> str:
    m, a, b, p = r["machine"], r["summary_a"], r["summary_b"], r["parameters"]
    thr, confirm = a["threshold_deg"], p["confirm_chunks"]
    lines = [
        "# Training benchmark (bench/bench_train.py)",
        "",
        f"Machine: {m['processor']}, nproc {m['nproc']}, torch {m['torch']} "
        f"(torch.set_num_threads(1)), gymnasium {m.get('gymnasium', '-')}, SB3 "
        f"{m.get('sb3', '-')}, Python {m['python']}; {m['date']}. Load average at start / end: "
        f"{', '.join(f'{x:.2f}' for x in m['load_average_at_start'])} / "
        f"{', '.join(f'{x:.2f}' for x in m['load_average_at_end'])}"
        + (" (`physafe reproduce` was running at start)"
           if m["physafe_reproduce_running_at_start"] else "") + ".",
        "",
        "Every measurement ran in its own fresh process, one after another; CPU only. "
        "\"other cores\" is the CPU the rest of the machine used meanwhile (from /proc/stat, "
        "in cores of 2; 0 = quiet): above ~0.3 the timing shared the machine. Part A's runs "
        "each compile cold (an empty torch.compile/Inductor cache), except the row marked "
        "\"warm cache\": the first seed again, on the on-disk cache its first run filled "
        "(what a second run on the same machine gets). Part B's compiled runs share one cache "
        "(their first updates are skipped anyway).",
        "",
        f"Command: `{r['command'].strip()}`",
        "",
        f"## A. Wall-clock to evaluation RMSE < {thr:g} deg on the profile",
        "",
        "Deterministic evaluation (`evaluate(controller, task, reference=\"profile\")`) after "
        f"every chunk ({p['physafe_chunk_updates']} updates = "
        f"{p['physafe_chunk_updates'] * 4096:,} steps for physafe, "
        f"{p['sb3_chunk_steps']:,} steps for SB3); evaluation time excluded. physafe: the "
        "`naive` config (lambda = 0, 1M-step schedule, 64 envs x 64 steps = 4096 steps per "
        "update, 4 epochs x 4 minibatches), `checkpoint_every=1`, chunked "
        "`train(..., max_updates=k)` calls; its clock includes everything those calls do "
        "(torch.compile, env build, resume, checkpoints). \"Compile-free\" subtracts the "
        "first update's excess over the steady per-update time. SB3: "
        "`PPO(\"MlpPolicy\", gym.make(\"physafe/Aero2Tracking-v0\"), seed=s)` defaults "
        "(n_steps 2048, batch 64, lr 3e-4, 10 epochs), `.learn(chunk, "
        f"reset_num_timesteps=False)`, budget {p['sb3_budget_steps']:,} steps or "
        f"{p['sb3_budget_seconds'] / 60:g} min. \"First\": the first evaluation below "
        f"{thr:g} deg. \"Sustained\": the first one followed by {confirm} more below it in a "
        "row (training continued to check). The times are those of the evaluation that "
        "first passed, so each is late by up to one chunk: for SB3 a chunk is "
        f"{p['sb3_chunk_steps']:,} steps (~{p['sb3_chunk_steps'] / a['sb3']['median_sps']:.0f} "
        "s of training), for physafe under a second; this favours physafe in the ratios.",
        "",
        "| run | seed | first: time s | compile-free s | steps | sustained: time s | "
        "compile-free s | steps | best RMSE deg | untrained RMSE deg | first-update excess s "
        "| steady steps/s | other cores |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for x in r["physafe_runs"]:
        label = VARIANT_LABELS["compile_true_warm_cache" if x.get("warm_cache") else
                               f"compile_{str(x['compile']).lower()}"]
        lines.append(
            f"| {label} | {x['seed']} | {_fmt(x['time_to_threshold_s'])} | "
            f"{_fmt(x['compile_free_time_s'])} | {_fmt(x['steps_to_threshold'], ',.0f')} | "
            f"{_fmt(x['sustained_time_s'])} | {_fmt(x['sustained_compile_free_time_s'])} | "
            f"{_fmt(x['sustained_steps'], ',.0f')} | {x['best_rmse_deg']:.2f} | "
            f"{x['untrained_rmse_deg']:.2f} | {x['first_update_excess_s']:.1f} | "
            f"{x['steady_sps']:,.0f} | {_cores(x.get('other_cpu_cores'))} |")
    for x in r["sb3_runs"]:
        short = f"> {x['train_clock_s']:.1f}"
        lines.append(
            f"| SB3 PPO defaults | {x['seed']} | "
            f"{_fmt(x['time_to_threshold_s'], none=short)} | - | "
            f"{_fmt(x['steps_to_threshold'], ',.0f', none='> ' + format(x['steps_trained'], ','))}"
            f" | {_fmt(x['sustained_time_s'], none=short)} | - | "
            f"{_fmt(x['sustained_steps'], ',.0f', none='> ' + format(x['steps_trained'], ','))}"
            f" | {x['best_rmse_deg']:.2f} | {x['untrained_rmse_deg']:.2f} | - | "
            f"{x['sps']:,.0f} | {_cores(x.get('other_cpu_cores'))} |")
    sb = a["sb3"]
    lines += ["", "Medians (over seeds):", "",
              "| run | seeds | first: time s | compile-free s | steps | sustained: time s | "
              "compile-free s | steps |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for key, ph in a["physafe"].items():
        lines.append(
            f"| {VARIANT_LABELS[key]} | {len(ph['seeds'])} | "
            f"{_fmt(ph['median_time_to_threshold_s'])} | "
            f"{_fmt(ph['median_compile_free_time_s'])} | "
            f"{_fmt(ph['median_steps_to_threshold'], ',.0f')} | "
            f"{_fmt(ph['median_sustained_time_s'])} | "
            f"{_fmt(ph['median_sustained_compile_free_time_s'])} | "
            f"{_fmt(ph['median_sustained_steps'], ',.0f')} |")
    lines.append(
        f"| SB3 PPO defaults | {len(sb['seeds'])} | "
        f"{_fmt(sb['median_time_to_threshold_s'])} | - | "
        f"{_fmt(sb['median_steps_to_threshold'], ',.0f')} | "
        f"{_fmt(sb['median_sustained_time_s'])} | - | "
        f"{_fmt(sb['median_sustained_steps'], ',.0f')} |")
    lines += ["", "Ratios SB3 / physafe of the medians (> 1: physafe faster; target >= 10x on "
              "time):", "",
              "| physafe variant | first: time | first: vs compile-free | first: steps | "
              "sustained: time | sustained: vs compile-free | sustained: steps | 10x target "
              "(first / sustained time) |",
              "|---|---:|---:|---:|---:|---:|---:|---|"]
    for key, ra in a["ratios"].items():
        st = (f"{ra['first_crossing_steps']:.2f}x" if ra["first_crossing_steps"] else "-")
        ss = (f"{ra['sustained_steps']:.2f}x" if ra["sustained_steps"] else "-")
        t1 = TARGET_TEXT[ra["first_crossing_time"]["target_10x_met"]] \
            if ra["first_crossing_time"] else "-"
        t2 = TARGET_TEXT[ra["sustained_time"]["target_10x_met"]] \
            if ra["sustained_time"] else "-"
        lines.append(
            f"| {VARIANT_LABELS[key]} | {_ratio_text(ra['first_crossing_time'])} | "
            f"{_ratio_text(ra['first_crossing_time_compile_free'])} | {st} | "
            f"{_ratio_text(ra['sustained_time'])} | "
            f"{_ratio_text(ra['sustained_time_compile_free'])} | {ss} | {t1} / {t2} |")
    lines += ["", f"SB3 trains at {sb['median_sps']:,.0f} steps/s (median, training clock "
              f"only); {len(sb['seeds'])} seed(s) {sb['seeds']}.", ""]
    lines += ["## B. Update-time overhead of the safety term (lambda = 150 vs 0)", "",
              f"From `progress.csv` of real runs (naive config, seed 0, {p['b_updates']} "
              f"updates, first {p['b_skip']} skipped; medians). lambda = 0 runs the "
              "lookahead (no graph) on one minibatch per update, to log predicted "
              "violations.", "",
              "| compile | update s, lam 0 | update s, lam 150 | update overhead | "
              "rollout s, lam 0 | rollout s, lam 150 | rollout+update overhead | <= +30 % | "
              "other cores (lam 0 / 150) |",
              "|---|---:|---:|---:|---:|---:|---:|---|---|"]
    for key, x in b["progress_csv"].items():
        lines.append(
            f"| {key.split('_')[1]} | {x['lam0_median_update_s']:.3f} | "
            f"{x['lam150_median_update_s']:.3f} | {x['update_overhead_pct']:+.1f} % | "
            f"{x['lam0_median_rollout_s']:.3f} | {x['lam150_median_rollout_s']:.3f} | "
            f"{x['total_overhead_pct']:+.1f} % | "
            f"{'met' if x['target_30pct_met'] else 'NOT met'} | "
            f"{_cores(x.get('lam0_other_cpu_cores'))} / "
            f"{_cores(x.get('lam150_other_cpu_cores'))} |")
    lines += ["", "Direct: `ppo_update` on one fixed 4096-sample rollout batch (4 epochs x 4 "
              f"minibatches of 1024, H = 3), median of {p['direct_repeats']} interleaved "
              f"repeats after {p['direct_warmup']} warm-up; seconds per update.", "",
              "| compile | no safety module | lookahead lam 0 | lookahead lam 150 | "
              "lam 150 vs none | lam 150 vs lam 0 | lam 0 vs none | other cores |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for key, x in b["direct_ppo_update"].items():
        med, ov = x["median_seconds"], x["overhead_vs_no_module_pct"]
        lines.append(
            f"| {key.split('_')[1]} | {med['no_safety_module']:.4f} | "
            f"{med['lookahead_lam0']:.4f} | {med['lookahead_lam150']:.4f} | "
            f"{ov['lookahead_lam150']:+.1f} % | {x['lam150_vs_lam0_pct']:+.1f} % | "
            f"{ov['lookahead_lam0']:+.1f} % | {_cores(x.get('other_cpu_cores'))} |")
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="results folder (default bench/results; "
                    "with --quick a temporary folder)")
    ap.add_argument("--threshold", type=float, default=12.0, help="RMSE threshold, deg")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="physafe seeds")
    ap.add_argument("--compile-variants", default="true,false",
                    help="physafe compile settings for part A (comma list)")
    ap.add_argument("--nocompile-seeds", type=int, nargs="+", default=None,
                    help="seeds for compile=false in part A (default: --seeds)")
    ap.add_argument("--chunk", type=int, default=5, help="physafe updates per train() call")
    ap.add_argument("--budget-steps", type=int, default=1_000_000,
                    help="physafe step budget (the naive config's whole 1M-step run)")
    ap.add_argument("--confirm", type=int, default=3,
                    help="after the first crossing, train until this many further "
                    "evaluations in a row are below the threshold too (the 'sustained' time)")
    ap.add_argument("--sb3-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--sb3-chunk", type=int, default=2048,
                    help="SB3 steps per .learn call (2048 = one SB3 rollout)")
    ap.add_argument("--sb3-steps", type=int, default=1_000_000)
    ap.add_argument("--sb3-minutes", type=float, default=12.0)
    ap.add_argument("--b-updates", type=int, default=40)
    ap.add_argument("--b-skip", type=int, default=2)
    ap.add_argument("--direct-repeats", type=int, default=20)
    ap.add_argument("--direct-warmup", type=int, default=3)
    ap.add_argument("--no-warm-rerun", dest="warm_rerun", action="store_false",
                    help="skip part A's rerun of the first compile=true seed on a warm cache")
    ap.add_argument("--parts", default="A,B")
    ap.add_argument("--quick", action="store_true", help="tiny budgets (smoke test)")
    ap.add_argument("--render", metavar="JSON", default=None,
                    help="only rewrite train.md (next to JSON) from an existing train.json")
    args = ap.parse_args(argv)
    if args.render:
        path = Path(args.render)
        result = json.loads(path.read_text())
        (path.parent / "train.md").write_text(markdown(result))
        return result
    if args.quick:
        args.seeds, args.sb3_seeds = args.seeds[:1], args.sb3_seeds[:1]
        args.budget_steps, args.chunk = 4 * 4096, 2
        args.sb3_steps, args.sb3_chunk, args.sb3_minutes = 4096, 2048, 1.0
        args.b_updates, args.b_skip, args.direct_repeats, args.direct_warmup = 5, 2, 2, 1
    out_dir = Path(args.out) if args.out else (
        Path(tempfile.mkdtemp(prefix="bench_train_quick_")) if args.quick
        else REPO / "bench" / "results")
    parts = {x.strip().upper() for x in args.parts.split(",")}
    compile_variants = [v.strip().lower() == "true" for v in args.compile_variants.split(",")
                        if v.strip()]

    machine = machine_info()
    print(f"load average at start {machine['load_average_at_start']}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="bench_train_"))
    physafe_runs, sb3_runs, progress_runs, direct_runs = [], [], [], []
    t_start = time.perf_counter()
    try:
        if "A" in parts:
            for compile_ in compile_variants:
                seeds = args.seeds if compile_ or args.nocompile_seeds is None \
                    else args.nocompile_seeds
                # every seed compiles cold (its own empty cache); with compile, the first
                # seed then runs once more on the cache its first run filled (warm)
                plan = [(seed, False) for seed in seeds]
                if compile_ and args.warm_rerun:
                    plan.append((seeds[0], True))
                first_cache = work / "inductor_physafe_first"
                for i, (seed, warm) in enumerate(plan):
                    run_dir = work / f"physafe_c{int(compile_)}_s{seed}_w{int(warm)}"
                    cache = first_cache if compile_ and (warm or i == 0) else None
                    res = run_worker("physafe", {
                        "seed": seed, "compile": compile_, "run_dir": str(run_dir),
                        "chunk": args.chunk, "budget_steps": args.budget_steps,
                        "threshold": args.threshold, "confirm": args.confirm}, work, cache)
                    res["warm_cache"] = warm
                    shutil.rmtree(run_dir, ignore_errors=True)
                    physafe_runs.append(res)
                    print(f"physafe compile={compile_} seed={seed} warm={warm}: reached="
                          f"{res['reached']} time={res['time_to_threshold_s']} "
                          f"steps={res['steps_to_threshold']}", flush=True)
                shutil.rmtree(first_cache, ignore_errors=True)
            for seed in args.sb3_seeds:
                res = run_worker("sb3", {
                    "seed": seed, "chunk_steps": args.sb3_chunk,
                    "budget_steps": args.sb3_steps, "budget_seconds": 60 * args.sb3_minutes,
                    "threshold": args.threshold, "confirm": args.confirm}, work)
                sb3_runs.append(res)
                print(f"sb3 seed={seed}: reached={res['reached']} time="
                      f"{res['time_to_threshold_s']} clock={res['train_clock_s']:.1f} "
                      f"best={res['best_rmse_deg']:.2f}", flush=True)
        if "B" in parts:
            # one compile cache shared by part B's compiled runs: compile time is not what
            # part B measures (the first updates are skipped), so pay it cold only once
            b_cache = work / "inductor_partB"
            for compile_ in (True, False):
                for lam in (0.0, 150.0):
                    run_dir = work / f"progress_c{int(compile_)}_l{int(lam)}"
                    res = run_worker("progress", {
                        "compile": compile_, "lam": lam, "run_dir": str(run_dir),
                        "updates": args.b_updates, "skip": args.b_skip}, work,
                        b_cache if compile_ else None)
                    shutil.rmtree(run_dir, ignore_errors=True)
                    progress_runs.append(res)
                    print(f"progress compile={compile_} lam={lam}: update "
                          f"{res['median_update_seconds']:.3f}s rollout "
                          f"{res['median_rollout_seconds']:.3f}s", flush=True)
                res = run_worker("direct", {"compile": compile_,
                                            "repeats": args.direct_repeats,
                                            "warmup": args.direct_warmup}, work,
                                 b_cache if compile_ else None)
                direct_runs.append(res)
                print(f"direct compile={compile_}: {res['median_seconds']}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    machine["load_average_at_end"] = list(os.getloadavg())
    result = {
        "machine": machine,
        "command": "python bench/bench_train.py " + " ".join(sys.argv[1:] if argv is None
                                                             else argv),
        "total_wall_s": time.perf_counter() - t_start,
        "parameters": {"threshold_deg": args.threshold, "physafe_seeds": args.seeds,
                       "physafe_compile_variants": compile_variants,
                       "physafe_nocompile_seeds": args.nocompile_seeds or args.seeds,
                       "physafe_chunk_updates": args.chunk,
                       "physafe_budget_steps": args.budget_steps,
                       "sb3_seeds": args.sb3_seeds, "sb3_chunk_steps": args.sb3_chunk,
                       "sb3_budget_steps": args.sb3_steps,
                       "sb3_budget_seconds": 60 * args.sb3_minutes,
                       "b_updates": args.b_updates, "b_skip": args.b_skip,
                       "direct_repeats": args.direct_repeats,
                       "direct_warmup": args.direct_warmup, "confirm_chunks": args.confirm,
                       "warm_rerun": args.warm_rerun, "quick": args.quick},
        "summary_a": summarise_a(physafe_runs, sb3_runs, args.threshold) if "A" in parts
        else None,
        "summary_b": summarise_b(progress_runs, direct_runs) if "B" in parts else None,
        "physafe_runs": physafe_runs, "sb3_runs": sb3_runs,
        "progress_runs": progress_runs, "direct_runs": direct_runs,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "train.json").write_text(json.dumps(result, indent=2) + "\n")
    if "A" in parts and "B" in parts:
        (out_dir / "train.md").write_text(markdown(result))
    print(f"wrote {out_dir / 'train.json'}", flush=True)
    return result


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "_worker":
        result = WORKERS[sys.argv[2]](json.loads(sys.argv[3]))
        sys.stdout.flush()
        print(json.dumps(result), flush=True)
    else:
        main()
