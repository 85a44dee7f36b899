"""The cost of one call of the batched env's step at the paper's sizes (1, 2, 10 envs):
``torch.compile`` (TorchDynamo + Inductor) against ``compile_static`` (Inductor without
Dynamo, what ``BatchedAero2Env(compile=True)`` uses), and a seed group's control step as
two calls (the stacked policy eagerly, then ``step``) against one
(``BatchedAero2Env.step_policy``: policy and physics in one compiled function).

Run: ``python bench/bench_step_call.py [--calls 2000] [--repeats 5]``. One process,
``torch.set_num_threads(1)``, compile time excluded (warm-up calls first); medians of
``--repeats`` interleaved repeats of ``--calls`` calls. Writes
``bench/results/step_call.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

OUT = Path(__file__).resolve().parent / "results"


def measure(n: int, calls: int, repeats: int) -> dict:
    """Microseconds per call of each case with ``n`` envs (medians of ``repeats``)."""
    from physafe.dynamics.model import compile_with_fallback
    from physafe.envs import BatchedAero2Env, make_task
    from physafe.ppo import ActorCritic
    from physafe.ppo.fused import FusedUpdate
    from physafe.training.group import GroupUpdate, StackedPolicy, group_actor

    task = make_task()
    env = BatchedAero2Env(n, task, seed=0, compile=True)
    obs = env.reset(seed=0)
    dynamo = compile_with_fallback(env._eager_step)
    a = torch.zeros(2, n)

    def step_args():
        return (env._state, env._t, env._ref, env._return, env._cost, a, env._pending, None,
                env._noise_std, env.scale, env._window_offsets)

    torch.manual_seed(0)
    policies = [ActorCritic(task.obs_dim, 2, (64, 64), "tanh", 0.0, False) for _ in range(n)]
    layout = FusedUpdate.layout(policies[0])
    w = torch.stack([torch.cat([p.detach().reshape(-1) for p in pol.parameters()])
                     for pol in policies])
    params = GroupUpdate.split(layout, w)
    policy = StackedPolicy(layout, params, None)
    actor = group_actor(layout, False)
    eps = torch.zeros(n, 2)

    def two_calls():
        with torch.no_grad():
            mean = policy.actor(policy.obs_norm(obs.unsqueeze(1)))[:, 0]
            env.step(mean + policy.log_std.exp()[:, 0] * eps)

    cases = {"torch.compile step": lambda: dynamo(*step_args()),
             "compile_static step": lambda: env._step(*step_args()),
             "policy eager + step": two_calls,
             "step_policy (one call)": lambda: env.step_policy(actor, obs, [eps, *params],
                                                               None)}
    for fn in cases.values():  # compile and warm up
        for _ in range(50):
            fn()
    times = {k: [] for k in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            times[name].append((time.perf_counter() - t0) / calls * 1e6)
    return {"envs": n, "us_per_call": {k: statistics.median(v) for k, v in times.items()},
            "repeats": times}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from physafe.io import atomic_write_text

    started, load0 = time.strftime("%Y-%m-%dT%H:%M:%S%z"), os.getloadavg()
    rows = []
    for n in (1, 2, 10):
        rows.append(measure(n, args.calls, args.repeats))
        print(n, {k: round(v, 1) for k, v in rows[-1]["us_per_call"].items()}, flush=True)
    load1 = os.getloadavg()
    res = {"command": "python bench/bench_step_call.py " + " ".join(sys.argv[1:]),
           "started": started, "load_start": load0, "load_end": load1, "rows": rows}
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT / "step_call.json", json.dumps(res, indent=2) + "\n")
    names = list(rows[0]["us_per_call"])
    lines = ["# One call of the batched env's step (bench/bench_step_call.py)", "",
             f"{started}; load average at start / end "
             f"{', '.join(f'{x:.1f}' for x in load0)} / "
             f"{', '.join(f'{x:.1f}' for x in load1)} (2 cores: compare rows of this run).",
             "", f"Command: `{res['command']}`", "",
             "Microseconds per call (medians), one thread, compile excluded:", "",
             "| envs | " + " | ".join(names) + " | torch.compile / compile_static | "
             "two calls / one |", "|---:|" + "---:|" * (len(names) + 2)]
    for r in rows:
        m = r["us_per_call"]
        lines.append(f"| {r['envs']} | " + " | ".join(f"{m[k]:.1f}" for k in names)
                     + f" | {m[names[0]] / m[names[1]]:.2f}x | {m[names[2]] / m[names[3]]:.2f}x |")
    atomic_write_text(OUT / "step_call.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
