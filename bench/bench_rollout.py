"""Benchmark of one PPO rollout (64 envs x 64 steps): today's collect_rollout vs the old one.

``old`` is ``reference_rollout`` of tests/test_rollout.py: the rollout as train.py wrote it
before :class:`physafe.ppo.sampler.RolloutSampler` (``policy.distribution`` ->
``torch.distributions.Normal``, ``.sample()``, ``.log_prob(a).sum(-1)``, ``policy.value``,
one buffer write per field and step). ``new`` is :func:`physafe.training.collect_rollout`.
Both run in the same process on the same environment and policy, one torch thread,
interleaved (old, new, old, new, ...) after warm-up rollouts; the clock is CPU time of this
thread (``time.thread_time``) per whole rollout, so other load on the machine matters less.
Per case it also checks once that both fill the buffer bit for bit alike from the same
environment state and RNG state (``identical``).

Run: ``python bench/bench_rollout.py [--repeats 15] [--out bench/results]`` (about a minute).
Writes ``rollout.json`` and ``rollout.md``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the old rollout lives with its test

from test_rollout import buffer_fields, reference_rollout  # noqa: E402

from physafe.config import builtin_config_path, load_config  # noqa: E402
from physafe.ppo import RolloutBuffer  # noqa: E402
from physafe.training import (  # noqa: E402
    build_env,
    build_policy,
    build_safety,
    collect_rollout,
)

CASES = {  # name: (config, overrides)
    "balanced (compile on, as shipped)": ("balanced", []),
    "balanced, compile off": ("balanced", ["compile=false"]),
    "ppo_lagrangian (cost critic, compile on)": ("ppo_lagrangian", []),
}


def bench_case(config: str, overrides: list[str], repeats: int, warmup: int) -> dict:
    cfg = load_config(builtin_config_path(config), ["seed=0", *overrides])
    p = cfg.ppo
    torch.manual_seed(0)
    env = build_env(cfg)
    policy = build_policy(cfg, env.obs_dim, 2)
    window = build_safety(cfg, env).window_length
    extras = {"physical_state": (4,), "reference_window": (window,)}
    buffer = RolloutBuffer(p.num_steps, p.num_envs, env.obs_dim, 2, extras,
                           cost_critic=cfg.lagrangian.enabled)
    obs, start = env.reset(seed=0), torch.ones(p.num_envs)
    impls = {"old": reference_rollout, "new": collect_rollout}

    # identity: the same env state and RNG state into each, the whole buffer compared
    snap, rng = env.state_dict(), torch.get_rng_state()
    filled = {}
    for name, fn in impls.items():
        env.load_state_dict(snap)
        torch.set_rng_state(rng)
        out = fn(env, policy, buffer, obs, start, p.gamma, window, [], [])
        filled[name] = ({k: v.clone() for k, v in buffer_fields(buffer).items()}, out)
    (a, oa), (b, ob) = filled["old"], filled["new"]
    identical = all(torch.equal(a[k], b[k]) for k in a) and all(map(torch.equal, oa, ob))

    times: dict[str, list[float]] = {k: [] for k in impls}
    for rep in range(warmup + repeats):
        for name, fn in impls.items():
            t0 = time.thread_time()
            obs, start = fn(env, policy, buffer, obs, start, p.gamma, window, [], [])
            if rep >= warmup:
                times[name].append(time.thread_time() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    steps = p.num_steps
    return {"config": config, "overrides": overrides, "num_envs": p.num_envs,
            "num_steps": steps, "identical": identical, "seconds": times,
            "median_ms": {k: 1e3 * v for k, v in med.items()},
            "median_us_per_step": {k: 1e6 * v / steps for k, v in med.items()},
            "ratio_old_over_new": med["old"] / med["new"]}


def write_markdown(res: dict, path: Path) -> None:
    m = res["machine"]
    lines = [
        "# PPO rollout (bench/bench_rollout.py)", "",
        f"Machine: {m['cpu']}, nproc {m['nproc']}, torch {m['torch']}, Python {m['python']}, "
        f"one torch thread, nice {m['nice']}; {m['date']}. Load average at start / end: "
        f"{m['loadavg_start']} / {m['loadavg_end']} (shared machine; the clock is this "
        "thread's CPU time).", "",
        f"Command: `{res['command']}`. Median of {res['repeats']} interleaved rollouts per "
        f"implementation after {res['warmup']} warm-up rollouts each. `old`: the rollout "
        "before RolloutSampler (tests/test_rollout.py `reference_rollout`); `new`: "
        "`collect_rollout`. `identical`: both filled every buffer field bit for bit alike "
        "from the same state.", "",
        "| case | envs x steps | old ms/rollout | new ms/rollout | old us/step | new us/step "
        "| old / new | identical |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for name, r in res["cases"].items():
        ms, us = r["median_ms"], r["median_us_per_step"]
        lines.append(f"| {name} | {r['num_envs']} x {r['num_steps']} | {ms['old']:.2f} | "
                     f"{ms['new']:.2f} | {us['old']:.0f} | {us['new']:.0f} | "
                     f"{r['ratio_old_over_new']:.2f} | {r['identical']} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out", default=str(REPO / "bench" / "results"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    machine = {"date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
               "cpu": next((ln.split(":", 1)[1].strip() for ln in
                            Path("/proc/cpuinfo").read_text().splitlines()
                            if ln.startswith("model name")), platform.processor()),
               "nproc": os.cpu_count(), "python": sys.version.split()[0],
               "torch": torch.__version__, "nice": os.nice(0),
               "loadavg_start": [round(x, 2) for x in os.getloadavg()]}
    cases = {}
    for name, (config, overrides) in CASES.items():
        cases[name] = bench_case(config, overrides, args.repeats, args.warmup)
        r = cases[name]
        print(f"{name}: old {r['median_ms']['old']:.2f} ms, new {r['median_ms']['new']:.2f} ms, "
              f"ratio {r['ratio_old_over_new']:.2f}, identical {r['identical']}", flush=True)
    machine["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    res = {"machine": machine, "repeats": args.repeats, "warmup": args.warmup,
           "command": "python bench/bench_rollout.py"
                      + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:])),
           "cases": cases}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "rollout.json").write_text(json.dumps(res, indent=2) + "\n")
    write_markdown(res, out / "rollout.md")
    print(f"wrote {out / 'rollout.json'} and rollout.md")
    return res


if __name__ == "__main__":
    main()
