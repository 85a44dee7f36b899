"""Simulator throughput: single Gymnasium env, SB3 DummyVecEnv, batched torch env.

Run:  .venv/bin/python bench/bench_env.py [--reps 5] [--quick] [--no-compile] [--no-old]

Measures steps per second (env-steps for vectorised envs) of

(a) ``gym.make("physafe/Aero2Tracking-v0")`` stepped with fixed pre-sampled actions
    (resets included: one rep is whole episodes),
(b) SB3's ``DummyVecEnv`` over the same env (the peer most SB3 users would run),
(c) ``BatchedAero2Env`` at N = 1 ... 16384, float32, eager (plus 2 threads, and the
    'severe' plant with observation noise and actuation delay at N = 4096),
(d) the same with ``compile=True``: the whole step as one compiled graph ("fused"),
    compile time excluded (a warm-up runs first, its time reported), failure reported,
(e) the implementation before the fused step (commit :data:`OLD_COMMIT`), eager and with
    its integrator-only compile, at N = 4096,

the batched cases built once and timed ``--reps`` times interleaved (median reported),
wall clock and CPU time (``time.thread_time``) of the stepping thread, with
``torch.set_num_threads(1)`` unless stated. Writes bench/results/env.{json,md}.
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
from _git_source import module_at_commit  # bench/ is on sys.path when run as a script

import physafe
from physafe.envs import ENV_ID, BatchedAero2Env

RESULTS = Path(__file__).resolve().parent / "results"
REPO = RESULTS.parent.parent
TARGET_FUSED = 6_000_000.0  # env-steps/s at N = 4096, one core (issue 12)
STRETCH_FUSED = 10_000_000.0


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


OLD_COMMIT = "7608e6f"  # main before the fused step (issue 12 part 3): integrator-only compile


def old_env_class():
    """``BatchedAero2Env`` as it was at :data:`OLD_COMMIT` (the "before" of this benchmark;
    it runs against today's task functions and reference generator)."""
    return module_at_commit(OLD_COMMIT, "physafe/envs/batched.py", "old_batched").BatchedAero2Env


class BatchedCase:
    """One batched configuration: built and warmed up once, then timed rep by rep (the
    reps of all cases interleave, so a change of machine load hits them alike)."""

    def __init__(self, name: str, num_envs: int, steps: int, *, compile: bool = False,
                 threads: int = 1, cls=None, warmup: int = 20, **options):
        self.name, self.num_envs, self.steps, self.threads = name, num_envs, steps, threads
        self.compile = compile
        self.wall, self.cpu = [], []
        torch.set_num_threads(threads)
        try:
            self.env = (cls or BatchedAero2Env)(num_envs, dtype=torch.float32, seed=0,
                                                compile=compile, **options)
            self.env.reset(seed=0)
            gen = torch.Generator().manual_seed(0)
            self.actions = torch.rand(steps, num_envs, 2, generator=gen) * 2 - 1
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                for k in range(warmup):  # includes torch.compile's compilation
                    self.env.step(self.actions[k % steps])
            self.warmup_s = time.perf_counter() - t0
        finally:
            torch.set_num_threads(1)
        # A compile failure warns and runs eagerly: a failure of the case, not a figure.
        fallback = [str(w.message) for w in caught if "compile" in str(w.message).lower()]
        if compile and fallback:
            raise RuntimeError(f"fell back to eager: {fallback[0]}")

    def rep(self) -> None:
        torch.set_num_threads(self.threads)
        try:
            self.env.reset(seed=0)
            t0, c0 = time.perf_counter(), time.thread_time()
            for a in self.actions:  # one rep = one full episode, auto-reset included
                self.env.step(a)
            c1, t1 = time.thread_time(), time.perf_counter()
        finally:
            torch.set_num_threads(1)
        n = self.steps * self.num_envs
        self.wall.append(n / (t1 - t0))
        self.cpu.append(n / (c1 - c0))

    def result(self) -> dict:
        return {"name": self.name, "num_envs": self.num_envs, "threads": self.threads,
                "compile": self.compile, "steps_per_rep": self.steps,
                "warmup_s": self.warmup_s, "rates": self.wall, "median": _median(self.wall),
                "cpu_rates": self.cpu, "cpu_median": _median(self.cpu)}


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
        "nice": os.nice(0),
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
        f"{m['date']}; nice {m['nice']}. Load average (1, 5, 15 min) at start / end: "
        f"{', '.join(f'{v:.2f}' for v in m['loadavg_start'])} / "
        f"{', '.join(f'{v:.2f}' for v in m['loadavg_end'])} "
        "(this benchmark keeps one core busy, two in the 2-thread rows, so ~1 means nothing "
        "else ran; the CPU-time column is the rate per second of CPU this thread got, the "
        "wall column what a user waited).",
        "",
        f"Command: `{res['command']}`. Median of {res['reps']} repetitions (batched: "
        "interleaved, one rep = one 300-step episode incl. the auto-reset, float32, CPU); "
        "torch.set_num_threads(1) unless stated. Single env: whole episodes with reset() "
        f"included. `old` = BatchedAero2Env of commit {OLD_COMMIT} (compile=True compiled "
        "only the RK4), run against today's task functions and reference generator.",
        "",
        "| configuration | env-steps/s wall | min .. max | env-steps/s CPU time | "
        "compile warm-up |",
        "|---|---:|---:|---:|---:|",
    ]

    def row(name, r, extra=""):
        cpu = fmt(r["cpu_median"]) if "cpu_median" in r else ""
        lines.append(f"| {name} | {fmt(r['median'])} | {fmt(min(r['rates']))} .. "
                     f"{fmt(max(r['rates']))} | {cpu} | {extra} |")

    row("(a) gym.make env, single", res["gym_env"])
    row("(b) SB3 DummyVecEnv, 1 env", res["dummy_vec_env"])
    row(f"(b') SB3 DummyVecEnv, {res['dummy_vec_env_n']['num_envs']} envs",
        res["dummy_vec_env_n"])
    for r in res["batched"]:
        row(r["name"], r, f"{r['warmup_s']:.1f} s" if r["compile"] else "")
    for name, error in res.get("failed", {}).items():
        lines.append(f"| {name} | failed: {error} | | | |")
    lines += ["", "Ratios of medians (wall; CPU time in brackets):", ""]
    for key, (wall, cpu) in res["ratios"].items():
        lines.append(f"- {key}: {wall:.2f} ({cpu:.2f})")
    t = res["targets"]
    if "fused_4096_wall" in t:
        lines += ["", f"Target >= {fmt(TARGET_FUSED)} env-steps/s at N = 4096 on one core "
                  f"(stretch {fmt(STRETCH_FUSED)}): fused {fmt(t['fused_4096_wall'])} wall, "
                  f"{fmt(t['fused_4096_cpu'])} per CPU second: "
                  f"{'met' if t['fused_4096_cpu'] >= TARGET_FUSED else 'MISSED'} by CPU time, "
                  f"{'met' if t['fused_4096_wall'] >= TARGET_FUSED else 'MISSED'} by wall "
                  "clock."]
    lines.append("")
    path.write_text("\n".join(lines))


def batched_cases(args) -> list[tuple[str, dict]]:
    """(name, BatchedCase keyword arguments) of every batched configuration measured."""
    sizes = (1, 64, 1024, 4096) if args.quick else (1, 64, 1024, 4096, 16384)
    cases = [(f"(c) BatchedAero2Env N={n}, eager", {"num_envs": n}) for n in sizes]
    cases.append(("(c) N=4096, eager, 2 threads", {"num_envs": 4096, "threads": 2}))
    cases.append(("(c) N=4096, eager, plant 'severe' (noise, delay)",
                  {"num_envs": 4096, "mismatch": "severe"}))
    if args.no_compile:
        return cases
    cases += [(f"(d) BatchedAero2Env N={n}, fused (compile=True)",
               {"num_envs": n, "compile": True}) for n in sizes]
    cases.append(("(d) N=4096, fused, 2 threads", {"num_envs": 4096, "compile": True,
                                                   "threads": 2}))
    cases.append(("(d) N=4096, fused, plant 'severe' (noise, delay)",
                  {"num_envs": 4096, "compile": True, "mismatch": "severe"}))
    if not args.no_old:
        old = old_env_class()
        cases.append((f"(e) old ({OLD_COMMIT}) N=4096, eager", {"num_envs": 4096, "cls": old}))
        cases.append((f"(e) old ({OLD_COMMIT}) N=4096, compile=True (RK4 only)",
                      {"num_envs": 4096, "compile": True, "cls": old}))
    return cases


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="few steps, for a smoke run")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--no-old", action="store_true", help="skip the old implementation")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    episodes = 2 if args.quick else 10
    steps = 30 if args.quick else 300
    res = {"reps": args.reps, "machine": machine_info(),
           "command": " ".join(["python", "bench/bench_env.py", *(argv or sys.argv[1:])])}

    print("(a) gym env ...", flush=True)
    res["gym_env"] = bench_gym_env(args.reps, episodes)
    print(f"    {fmt(res['gym_env']['median'])} steps/s", flush=True)
    print("(b) DummyVecEnv ...", flush=True)
    res["dummy_vec_env"] = bench_dummy_vec_env(args.reps, episodes)
    res["dummy_vec_env_n"] = bench_dummy_vec_env(args.reps, max(1, episodes // 8), 8)
    print(f"    {fmt(res['dummy_vec_env']['median'])} steps/s (1 env), "
          f"{fmt(res['dummy_vec_env_n']['median'])} env-steps/s (8 envs)", flush=True)

    cases, res["failed"] = [], {}
    for name, kwargs in batched_cases(args):
        print(f"{name}: build + warm-up ...", flush=True)
        try:
            cases.append(BatchedCase(name, steps=steps, **kwargs))
        except Exception as exc:  # torch.compile needs a working C++ toolchain
            res["failed"][name] = f"{type(exc).__name__}: {exc}"[:300]
            print(f"    failed: {res['failed'][name]}\n{traceback.format_exc()[-1500:]}",
                  flush=True)
    for k in range(args.reps):
        print(f"rep {k + 1}/{args.reps} ...", flush=True)
        for case in cases:
            case.rep()
    res["batched"] = [case.result() for case in cases]
    for r in res["batched"]:
        print(f"    {r['name']}: {fmt(r['median'])} wall, {fmt(r['cpu_median'])} CPU",
              flush=True)

    by_name = {r["name"]: r for r in res["batched"]}

    def ratio(a: str, b: str | None) -> tuple[float, float] | None:
        if a not in by_name or (b is not None and b not in by_name):
            return None
        if b is None:  # against SB3's DummyVecEnv (wall clock only)
            dve = res["dummy_vec_env"]["median"]
            return by_name[a]["median"] / dve, by_name[a]["median"] / dve
        return (by_name[a]["median"] / by_name[b]["median"],
                by_name[a]["cpu_median"] / by_name[b]["cpu_median"])

    eager, fused = "(c) BatchedAero2Env N=4096, eager", \
        "(d) BatchedAero2Env N=4096, fused (compile=True)"
    old_e, old_c = (f"(e) old ({OLD_COMMIT}) N=4096, eager",
                    f"(e) old ({OLD_COMMIT}) N=4096, compile=True (RK4 only)")
    pairs = {
        "fused / eager at N=4096": (fused, eager),
        "fused / old compile=True at N=4096": (fused, old_c),
        "fused / old eager at N=4096": (fused, old_e),
        "eager / old eager at N=4096": (eager, old_e),
        "fused / SB3 DummyVecEnv(1) env-steps (wall)": (fused, None),
        "eager / SB3 DummyVecEnv(1) env-steps (wall)": (eager, None),
        "fused severe plant / eager severe plant at N=4096": (
            "(d) N=4096, fused, plant 'severe' (noise, delay)",
            "(c) N=4096, eager, plant 'severe' (noise, delay)"),
        "fused 2 threads / 1 thread at N=4096": ("(d) N=4096, fused, 2 threads", fused),
    }
    res["ratios"] = {k: v for k, (a, b) in pairs.items() if (v := ratio(a, b)) is not None}
    res["ratios"]["gym env / DummyVecEnv(1)"] = (
        res["gym_env"]["median"] / res["dummy_vec_env"]["median"],) * 2
    res["targets"] = {"fused_4096_env_steps_per_s": TARGET_FUSED}
    if fused in by_name:
        res["targets"].update(fused_4096_wall=by_name[fused]["median"],
                              fused_4096_cpu=by_name[fused]["cpu_median"])
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env.json").write_text(json.dumps(res, indent=2) + "\n")
    write_markdown(res, args.out / "env.md")
    print((args.out / "env.md").read_text())
    return res


if __name__ == "__main__":
    main()
