"""The PPO update at the paper's settings (SB3's): eager ppo_update vs the fused compiled
step (physafe.ppo.fused), and SB3's PPO on the same env, in one benchmark run.

Settings: one Aero 2 env, 2,048 steps per rollout, 32 minibatches of 64, 10 epochs
(320 minibatch steps per update), constant lr, log-std 0: physafe's trainer with
``--set ppo.num_envs=1 ppo.num_steps=2048 ppo.num_minibatches=32 ppo.update_epochs=10
ppo.anneal_lr=false ppo.init_log_std=0.0`` and SB3's ``PPO("MlpPolicy")`` defaults.

* ``update``: one process per config (``naive``, ``balanced``): one fixed rollout batch
  (built as train.py builds it), then ``--repeats`` updates of the eager ``ppo_update``
  and of ``FusedUpdate(compile=True)`` interleaved (policy and optimiser reset before each;
  the first, compiling, call excluded); medians of process CPU time and wall time.
* ``sb3``: one process: ``PPO("MlpPolicy", Aero2TrackingEnv())``, ``learn(2048)`` warm-up,
  then ``learn(--sb3-steps)`` timed (rollouts + updates).
* ``rollout``: one process: one 2,048-step rollout of the one env as the trainer runs it,
  the tensor path (``collect_rollout``, the compiled ``BatchedAero2Env`` step, as with
  ``scalar_rollout: false``) and the float path (``collect_rollout_scalar``, the default),
  interleaved ``--repeats`` times after one warm-up each; medians. The rollout does not
  depend on lambda (naive and balanced roll out the same way), so it is timed once.
* ``physafe``: one process per (config, compile_update, scalar_rollout):
  ``train(..., max_updates=k)`` at the same settings; medians of ``update_seconds`` and
  ``rollout_seconds`` after the first.
* Extrapolated: minutes per 1M-step run (s per 2,048 steps x 1M / 2,048, training only:
  no evaluation, no process start, no compile warm-up), the 30-run protocol (naive,
  balanced, overpenalised x 10 seeds; overpenalised costs what balanced costs: the same
  graphs, another lambda) and ``reproduce --quick`` (2 seeds; naive at 409,600 steps, the
  others at 1M) on 2 workers: the sum over runs / 2.

Run: ``python bench/bench_update.py [--configs naive balanced] [--repeats 5]``. Writes
``bench/results/update.{json,md}``. On a shared machine the wall times are noisy: compare
rows of one run only (the CPU times are steadier than the wall times).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

BENCH = Path(__file__).resolve()
sys.path.insert(0, str(BENCH.parent))

from _subprocess import run_worker  # noqa: E402  (bench/'s shared worker runner)

PAPER = ["ppo.num_envs=1", "ppo.num_steps=2048", "ppo.num_minibatches=32",
         "ppo.update_epochs=10", "ppo.anneal_lr=false", "ppo.init_log_std=0.0"]


def worker_update(job: dict) -> dict:
    import torch

    torch.set_num_threads(1)
    from physafe.config import builtin_config_path, load_config
    from physafe.ppo import RolloutBuffer, ppo_update
    from physafe.ppo.fused import FusedUpdate
    from physafe.training.trainer import (
        _hyperparameters,
        build_env,
        build_policy,
        build_safety,
        collect_rollout,
    )

    cfg = load_config(builtin_config_path(job["config"]), PAPER + ["seed=0"])
    p = cfg.ppo
    torch.manual_seed(0)
    env = build_env(cfg)
    policy = build_policy(cfg, env.obs_dim, 2)
    safety = build_safety(cfg, env)
    buffer = RolloutBuffer(p.num_steps, p.num_envs, env.obs_dim, 2,
                           {"physical_state": (4,), "reference_window": (safety.window_length,)})
    obs, start = collect_rollout(env, policy, buffer, env.reset(seed=0), torch.ones(1),
                                 p.gamma, safety.window_length)
    with torch.no_grad():
        last = policy.value(obs)
    batch = buffer.flatten(*buffer.compute_advantages(last, start, p.gamma, p.gae_lambda))
    if safety.lam > 0:
        batch.update(safety.rollout_keys(batch))
    hp = _hyperparameters(cfg)
    fused = FusedUpdate(hp, safety, compile=True)
    state0 = copy.deepcopy(policy.state_dict())
    times: dict = {"eager": [], "fused": []}
    first = None
    for rep in range(job["repeats"] + 1):
        for kind in ("eager", "fused"):
            policy.load_state_dict(state0)
            opt = torch.optim.Adam(policy.parameters(), lr=p.learning_rate, eps=1e-5,
                                   foreach=True)
            gen = torch.Generator().manual_seed(1)
            safety.new_update()
            c, w = time.process_time(), time.perf_counter()
            if kind == "eager":
                ppo_update(policy, opt, batch, hp, gen, safety)
            else:
                fused(policy, opt, batch, gen)
            c, w = time.process_time() - c, time.perf_counter() - w
            if rep == 0 and kind == "fused":
                first = w
            elif rep > 0:
                times[kind].append((c, w))
    steps = hp.num_minibatches * hp.update_epochs
    out = {"config": job["config"], "minibatch_steps": steps, "first_fused_call_s": first}
    for kind, ts in times.items():
        out[kind] = {"cpu_s": statistics.median(t[0] for t in ts),
                     "wall_s": statistics.median(t[1] for t in ts)}
        out[kind]["ms_per_step_cpu"] = 1e3 * out[kind]["cpu_s"] / steps
        out[kind]["ms_per_step_wall"] = 1e3 * out[kind]["wall_s"] / steps
    out["speedup_cpu"] = out["eager"]["cpu_s"] / out["fused"]["cpu_s"]
    return out


def worker_rollout(job: dict) -> dict:
    import torch

    torch.set_num_threads(1)
    from physafe.config import builtin_config_path, load_config
    from physafe.ppo import RolloutBuffer
    from physafe.training.rollout import collect_rollout_scalar
    from physafe.training.trainer import (
        build_env,
        build_policy,
        build_safety,
        collect_rollout,
    )

    cfg = load_config(builtin_config_path(job["config"]), PAPER + ["seed=0"])
    p = cfg.ppo
    torch.manual_seed(0)
    env = build_env(cfg)  # compile: true (the paper configs'): the compiled env step
    policy = build_policy(cfg, env.obs_dim, 2)
    window = build_safety(cfg, env).window_length
    buffer = RolloutBuffer(p.num_steps, p.num_envs, env.obs_dim, 2,
                           {"physical_state": (4,), "reference_window": (window,)})
    kinds = {"tensor": collect_rollout, "scalar": collect_rollout_scalar}
    obs, start = env.reset(seed=0), torch.ones(1)
    times: dict = {k: [] for k in kinds}
    for rep in range(job["repeats"] + 1):
        for kind, fn in kinds.items():
            c, w = time.process_time(), time.perf_counter()
            obs, start = fn(env, policy, buffer, obs, start, p.gamma, window)
            c, w = time.process_time() - c, time.perf_counter() - w
            if rep > 0:  # the first: compiles the env step (tensor path)
                times[kind].append((c, w))
    out = {"config": job["config"], "steps": p.num_steps}
    for kind, ts in times.items():
        out[kind] = {"cpu_s": statistics.median(t[0] for t in ts),
                     "wall_s": statistics.median(t[1] for t in ts)}
        out[kind]["us_per_step_wall"] = 1e6 * out[kind]["wall_s"] / p.num_steps
    out["speedup_wall"] = out["tensor"]["wall_s"] / out["scalar"]["wall_s"]
    out["speedup_cpu"] = out["tensor"]["cpu_s"] / out["scalar"]["cpu_s"]
    return out


def worker_sb3(job: dict) -> dict:
    import torch

    torch.set_num_threads(1)
    from stable_baselines3 import PPO

    from physafe.envs import Aero2TrackingEnv

    model = PPO("MlpPolicy", Aero2TrackingEnv(), seed=0, device="cpu")
    model.learn(2048)
    c, w = time.process_time(), time.perf_counter()
    model.learn(job["steps"], reset_num_timesteps=False)
    c, w = time.process_time() - c, time.perf_counter() - w
    return {"steps": job["steps"], "cpu_s": c, "wall_s": w,
            "s_per_2048_cpu": c * 2048 / job["steps"], "s_per_2048_wall": w * 2048 / job["steps"]}


def worker_physafe(job: dict) -> dict:
    import csv

    import torch

    torch.set_num_threads(1)
    from physafe.config import builtin_config_path, load_config
    from physafe.training import train

    cfg = load_config(builtin_config_path(job["config"]),
                      PAPER + [f"compile_update={job['compile_update']}",
                               f"scalar_rollout={job['scalar_rollout']}"])
    out = Path(tempfile.mkdtemp(prefix="bench_update_"))
    c = time.process_time()
    train(cfg, out, progress=False, max_updates=job["updates"])
    c = time.process_time() - c
    with open(out / "progress.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))[1:]
    upd = statistics.median(float(r["update_seconds"]) for r in rows)
    roll = statistics.median(float(r["rollout_seconds"]) for r in rows)
    return {**job, "update_s": upd, "rollout_s": roll, "s_per_2048": upd + roll,
            "process_cpu_s": c, "min_per_1M": (upd + roll) * 1e6 / 2048 / 60}


WORKERS = {"update": worker_update, "rollout": worker_rollout, "sb3": worker_sb3,
           "physafe": worker_physafe}
# the training variants timed: (compile_update, scalar_rollout)
VARIANTS = {"eager": ("false", "false"), "fused": ("true", "false"),
            "fused+scalar": ("true", "true")}
QUICK_NAIVE_STEPS = 409_600  # reproduce --quick: lam = 0 configurations shortened


def run(kind: str, job: dict) -> dict:
    return run_worker(BENCH, kind, json.dumps(job))


def protocol(rows: list, sb3_s_per_2048: float) -> dict:
    """The 30-run protocol and --quick on 2 workers, per training variant (and SB3), from
    the measured seconds per 2,048 steps: sum over runs of steps / 2,048 x s, halved."""
    per_variant: dict = {}
    for r in rows:
        per_variant.setdefault(r["variant"], {})[r["config"]] = r["s_per_2048"]
    per_variant["SB3 PPO (plain env, no lookahead)"] = {
        c: sb3_s_per_2048 for c in ("naive", "balanced")}
    out = {}
    for name, s in per_variant.items():
        if not {"naive", "balanced"} <= set(s):
            continue
        naive, penalised = s["naive"] / 2048, s["balanced"] / 2048  # s per step
        full = 10 * 1e6 * (naive + 2 * penalised)
        quick = 2 * (QUICK_NAIVE_STEPS * naive + 2 * 1e6 * penalised)
        out[name] = {"protocol_h": full / 2 / 3600, "quick_min": quick / 2 / 60}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["naive", "balanced"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sb3-steps", type=int, default=10240)
    ap.add_argument("--train-updates", type=int, default=6)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS),
                    help="training variants timed (default all)")
    ap.add_argument("--out", default=str(BENCH.parent / "results"))
    args = ap.parse_args()
    started, load0 = time.strftime("%Y-%m-%dT%H:%M:%S%z"), os.getloadavg()
    res: dict = {"command": "python bench/bench_update.py " + " ".join(sys.argv[1:]),
                 "started": started, "load_start": load0, "update": [], "physafe": []}
    for config in args.configs:
        res["update"].append(run("update", {"config": config, "repeats": args.repeats}))
        print(json.dumps(res["update"][-1]), flush=True)
    res["rollout"] = run("rollout", {"config": args.configs[0], "repeats": args.repeats})
    print(json.dumps(res["rollout"]), flush=True)
    res["sb3"] = run("sb3", {"steps": args.sb3_steps})
    print(json.dumps(res["sb3"]), flush=True)
    for config in args.configs:
        for variant in args.variants:
            cu, sr = VARIANTS[variant]
            res["physafe"].append(run("physafe", {"config": config, "variant": variant,
                                                  "compile_update": cu, "scalar_rollout": sr,
                                                  "updates": args.train_updates}))
            print(json.dumps(res["physafe"][-1]), flush=True)
    res["load_end"] = os.getloadavg()
    sb3 = res["sb3"]["s_per_2048_wall"]
    for r in res["physafe"]:
        r["ratio_to_sb3"] = sb3 / r["s_per_2048"]  # > 1: physafe faster
    res["protocol"] = protocol(res["physafe"], sb3)
    from physafe.io import atomic_write_text

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "update.json", json.dumps(res, indent=2) + "\n")
    lines = ["# PPO update at the paper's settings (bench/bench_update.py)", "",
             f"{started}; load average at start / end "
             f"{', '.join(f'{x:.1f}' for x in load0)} / "
             f"{', '.join(f'{x:.1f}' for x in res['load_end'])} (2 cores, shared: "
             "compare rows of this run only).", "", f"Command: `{res['command']}`", "",
             "| config | eager ms/step (CPU) | fused ms/step (CPU) | speed-up |",
             "|---|---:|---:|---:|"]
    for r in res["update"]:
        lines.append(f"| {r['config']} | {r['eager']['ms_per_step_cpu']:.2f} | "
                     f"{r['fused']['ms_per_step_cpu']:.2f} | {r['speedup_cpu']:.2f}x |")
    lines += ["", "Whole training (rollout + update per 2,048 steps, wall, medians):", "",
              "| run | s / 2,048 steps | min / 1M steps | SB3 / physafe |",
              "|---|---:|---:|---:|",
              f"| SB3 PPO defaults | {sb3:.2f} | {sb3 * 1e6 / 2048 / 60:.1f} | 1.00x |"]
    for r in res["physafe"]:
        lines.append(f"| {r['config']}, {r['variant']} (compile_update {r['compile_update']}, "
                     f"scalar_rollout {r['scalar_rollout']}) | {r['s_per_2048']:.2f} | "
                     f"{r['min_per_1M']:.1f} | {r['ratio_to_sb3']:.2f}x |")
    ro = res["rollout"]
    lines += ["", "One 2,048-step rollout of the one env (wall, medians; the same for every "
              "lambda):", "", "| rollout | s | us / step | speed-up |", "|---|---:|---:|---:|",
              f"| tensor env (compiled step), scalar_rollout false | "
              f"{ro['tensor']['wall_s']:.3f} | {ro['tensor']['us_per_step_wall']:.0f} | 1.00x |",
              f"| Python-float env, scalar_rollout (default) | {ro['scalar']['wall_s']:.3f} | "
              f"{ro['scalar']['us_per_step_wall']:.0f} | {ro['speedup_wall']:.2f}x |"]
    lines += ["", "Extrapolated from the rows above (training only: no evaluation, process "
              "start or compile warm-up; overpenalised = balanced), on 2 workers:", "",
              "| variant | 30-run protocol, h | reproduce --quick, min |", "|---|---:|---:|"]
    for name, pr in res["protocol"].items():
        lines.append(f"| {name} | {pr['protocol_h']:.2f} | {pr['quick_min']:.0f} |")
    atomic_write_text(out / "update.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "_worker":
        print(json.dumps(WORKERS[sys.argv[2]](json.loads(sys.argv[3]))), flush=True)
    else:
        main()
