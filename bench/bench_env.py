"""Simulator throughput: single Gymnasium env, SB3 DummyVecEnv, batched torch env.

Run:  .venv/bin/python bench/bench_env.py [--reps 5] [--quick]

Measures steps per second (env-steps for vectorised envs) of

(a) ``gym.make("physafe/Aero2Tracking-v0")`` stepped with fixed pre-sampled actions
    (resets included: one rep is whole episodes),
(b) SB3's ``DummyVecEnv`` over the same env (the peer most SB3 users would run),
(c) ``BatchedAero2Env`` at N = 1, 64, 1024, 4096, float32, eager,
(d) N = 4096 with ``compile=True`` (torch.compile of the integrator), compile time
    excluded (a warm-up runs first), failure caught and reported,

each ``--reps`` times (median reported) with ``torch.set_num_threads(1)``, plus a
2-thread figure for N = 4096. Writes bench/results/env.json and bench/results/env.md.
Not collected by pytest (the file name does not start with ``test_``).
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
import traceback
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import physafe
from physafe.envs import ENV_ID, BatchedAero2Env

RESULTS = Path(__file__).resolve().parent / "results"
TARGET_SINGLE = 10_000.0  # steps/s, single env
TARGET_BATCHED = 1_000_000.0  # env-steps/s, batched at N = 4096


def _median(values):
    return float(statistics.median(values))


def bench_gym_env(reps: int, episodes: int) -> dict:
    env = gym.make(ENV_ID)
    steps_per_ep = env.unwrapped.task.episode_steps
    n = steps_per_ep * episodes
    actions = np.random.default_rng(0).uniform(-1, 1, (n, 2)).astype(np.float32)
    env.reset(seed=0)
    for a in actions[:200]:  # warm-up
        env.step(a)
    rates = []
    for _ in range(reps):
        env.reset(seed=0)
        t0 = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
        rates.append(n / (time.perf_counter() - t0))
    env.close()
    return {"steps_per_rep": n, "rates": rates, "median": _median(rates)}


def bench_dummy_vec_env(reps: int, episodes: int, num_envs: int = 1) -> dict:
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: gym.make(ENV_ID) for _ in range(num_envs)])
    steps_per_ep = venv.envs[0].unwrapped.task.episode_steps
    n = steps_per_ep * episodes
    actions = np.random.default_rng(0).uniform(-1, 1, (n, num_envs, 2)).astype(np.float32)
    venv.seed(0)
    venv.reset()
    for a in actions[:200]:
        venv.step(a)
    rates = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for a in actions:
            venv.step(a)  # DummyVecEnv auto-resets
        rates.append(n * num_envs / (time.perf_counter() - t0))
    venv.close()
    return {"num_envs": num_envs, "steps_per_rep": n, "rates": rates, "median": _median(rates)}


def bench_batched(num_envs: int, reps: int, steps: int, *, compile: bool = False,
                  threads: int = 1, warmup: int = 20) -> dict:
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        env = BatchedAero2Env(num_envs, dtype=torch.float32, seed=0, compile=compile)
        env.reset(seed=0)
        gen = torch.Generator().manual_seed(0)
        actions = torch.rand(steps, num_envs, 2, generator=gen) * 2 - 1
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for k in range(warmup):  # includes torch.compile's compilation when compile=True
                env.step(actions[k % steps])
        warmup_s = time.perf_counter() - t0
        # The integrator may catch a compile failure, warn and run eagerly: that is a
        # failure of (d), not an eager number to report as compiled.
        fallback = [str(w.message) for w in caught if "compile" in str(w.message).lower()]
        if compile and fallback:
            raise RuntimeError(f"fell back to eager: {fallback[0]}")
        rates = []
        for _ in range(reps):
            env.reset(seed=0)
            t0 = time.perf_counter()
            for a in actions:  # one rep = one full episode, auto-reset included
                env.step(a)
            rates.append(steps * num_envs / (time.perf_counter() - t0))
    finally:
        torch.set_num_threads(previous)
    return {"num_envs": num_envs, "threads": threads, "compile": compile,
            "steps_per_rep": steps, "warmup_s": warmup_s, "rates": rates,
            "median": _median(rates)}


def machine_info() -> dict:
    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import stable_baselines3

    return {
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "nproc": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu": model,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "physafe": physafe.__version__,
        "platform": platform.platform(),
        "loadavg_start": list(os.getloadavg()),
    }


def fmt(x: float) -> str:
    return f"{x:,.0f}"


def write_markdown(res: dict, path: Path) -> None:
    m = res["machine"]
    lines = [
        "# Simulator throughput (bench/bench_env.py)",
        "",
        f"Machine: {m['cpu']}, nproc {m['nproc']}, torch {m['torch']}, gymnasium "
        f"{m['gymnasium']}, SB3 {m['stable_baselines3']}, Python {m['python']}; "
        f"{m['date']}. Load average at start / end: "
        f"{', '.join(f'{v:.2f}' for v in m['loadavg_start'])} / "
        f"{', '.join(f'{v:.2f}' for v in m['loadavg_end'])} "
        "(shared machine: other processes were running).",
        "",
        f"Median of {res['reps']} repetitions; torch.set_num_threads(1) unless stated. "
        "Batched: float32, CPU, one rep = one 300-step episode incl. the auto-reset. "
        "Single env: whole episodes with reset() included.",
        "",
        "| configuration | steps/s (env-steps/s) | min .. max | target |",
        "|---|---:|---:|---|",
    ]

    def row(name, r, target=""):
        lines.append(f"| {name} | {fmt(r['median'])} | {fmt(min(r['rates']))} .. "
                     f"{fmt(max(r['rates']))} | {target} |")

    single_ok = "met" if res["gym_env"]["median"] >= TARGET_SINGLE else "MISSED"
    row("(a) gym.make env, single", res["gym_env"], f">= 10,000: {single_ok}")
    row("(b) SB3 DummyVecEnv, 1 env", res["dummy_vec_env"])
    row(f"(b') SB3 DummyVecEnv, {res['dummy_vec_env_n']['num_envs']} envs",
        res["dummy_vec_env_n"])
    for r in res["batched"]:
        target = ""
        if r["num_envs"] == 4096:
            ok = "met" if r["median"] >= TARGET_BATCHED else "MISSED"
            target = f">= 1,000,000: {ok}"
        row(f"(c) BatchedAero2Env N={r['num_envs']}, eager", r, target)
    row("(c) BatchedAero2Env N=4096, eager, 2 threads", res["batched_2threads"])
    comp = res["compiled"]
    if comp.get("ok"):
        ok = "met" if comp["median"] >= TARGET_BATCHED else "MISSED"
        row(f"(d) BatchedAero2Env N=4096, compile=True (warm-up {comp['warmup_s']:.1f} s "
            "excluded)", comp, f">= 1,000,000: {ok}")
        if res.get("compiled_2threads", {}).get("ok"):
            row("(d) BatchedAero2Env N=4096, compile=True, 2 threads",
                res["compiled_2threads"])
    else:
        lines.append(f"| (d) compile=True | failed: {comp['error']} | | |")
    r = res["ratios"]
    lines += [
        "",
        "Ratios (medians):",
        "",
        f"- gym env / DummyVecEnv(1): {r['gym_env_over_dummy_vec_env']:.2f}",
        f"- batched N=4096 eager / DummyVecEnv env-steps: "
        f"{r['batched4096_over_dummy_vec_env']:.0f}x",
    ]
    if "batched4096_compiled_over_dummy_vec_env" in r:
        lines.append(f"- batched N=4096 compiled / DummyVecEnv env-steps: "
                     f"{r['batched4096_compiled_over_dummy_vec_env']:.0f}x")
        lines.append(f"- compiled / eager at N=4096: {r['compiled_over_eager_4096']:.2f}")
    lines.append(f"- 2 threads / 1 thread at N=4096 eager: {r['threads2_over_threads1_4096']:.2f}")
    lines.append("")
    path.write_text("\n".join(lines))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="few steps, for a smoke run")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    episodes = 2 if args.quick else 10
    steps = 30 if args.quick else 300
    res = {"reps": args.reps, "machine": machine_info()}

    print("(a) gym env ...", flush=True)
    res["gym_env"] = bench_gym_env(args.reps, episodes)
    print(f"    {fmt(res['gym_env']['median'])} steps/s", flush=True)
    print("(b) DummyVecEnv ...", flush=True)
    res["dummy_vec_env"] = bench_dummy_vec_env(args.reps, episodes)
    res["dummy_vec_env_n"] = bench_dummy_vec_env(args.reps, max(1, episodes // 8), 8)
    print(f"    {fmt(res['dummy_vec_env']['median'])} steps/s (1 env), "
          f"{fmt(res['dummy_vec_env_n']['median'])} env-steps/s (8 envs)", flush=True)
    res["batched"] = []
    for n in (1, 64, 1024, 4096):
        print(f"(c) batched N={n} ...", flush=True)
        r = bench_batched(n, args.reps, steps)
        res["batched"].append(r)
        print(f"    {fmt(r['median'])} env-steps/s", flush=True)
    print("(c) batched N=4096, 2 threads ...", flush=True)
    res["batched_2threads"] = bench_batched(4096, args.reps, steps, threads=2)
    print(f"    {fmt(res['batched_2threads']['median'])} env-steps/s", flush=True)

    res["compiled"] = {"ok": False, "error": "skipped (--no-compile)"}
    if not args.no_compile:
        for key, threads in (("compiled", 1), ("compiled_2threads", 2)):
            print(f"(d) batched N=4096 compile=True, {threads} thread(s) ...", flush=True)
            try:
                r = bench_batched(4096, args.reps, steps, compile=True, threads=threads)
                res[key] = {"ok": True, **r}
                print(f"    {fmt(r['median'])} env-steps/s (warm-up {r['warmup_s']:.1f} s)",
                      flush=True)
            except Exception as exc:  # torch.compile needs a working C++ toolchain
                res[key] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"[:500],
                            "traceback": traceback.format_exc()[-2000:]}
                print(f"    failed: {res[key]['error']}", flush=True)
                break

    dve = res["dummy_vec_env"]["median"]
    b4096 = next(r for r in res["batched"] if r["num_envs"] == 4096)["median"]
    res["ratios"] = {
        "gym_env_over_dummy_vec_env": res["gym_env"]["median"] / dve,
        "batched4096_over_dummy_vec_env": b4096 / dve,
        "threads2_over_threads1_4096": res["batched_2threads"]["median"] / b4096,
    }
    if res["compiled"].get("ok"):
        res["ratios"]["batched4096_compiled_over_dummy_vec_env"] = res["compiled"]["median"] / dve
        res["ratios"]["compiled_over_eager_4096"] = res["compiled"]["median"] / b4096
    res["targets"] = {
        "single_env_steps_per_s": TARGET_SINGLE,
        "single_env_met": res["gym_env"]["median"] >= TARGET_SINGLE,
        "batched_4096_env_steps_per_s": TARGET_BATCHED,
        "batched_4096_eager_met": b4096 >= TARGET_BATCHED,
        "batched_4096_compiled_met": bool(res["compiled"].get("ok"))
        and res["compiled"]["median"] >= TARGET_BATCHED,
    }
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env.json").write_text(json.dumps(res, indent=2) + "\n")
    write_markdown(res, args.out / "env.md")
    print((args.out / "env.md").read_text())
    return res


if __name__ == "__main__":
    main()
