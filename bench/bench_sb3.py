"""What the physics-informed penalty costs an SB3 user: PhysafePPO against plain SB3 PPO.

Three learners on the same single Aero 2 env (SB3's DummyVecEnv, SB3's default PPO
hyperparameters: n_steps 2048, batch 64, 10 epochs), in the same benchmark run:

* ``sb3``: plain ``stable_baselines3.PPO`` (the peer);
* ``physafe lam 0``: :class:`physafe.sb3.PhysafePPO` with lam = 0 (no gradient hook; the
  side buffer plus the lookahead measuring one minibatch per update, for logging);
* ``physafe lam 150``: the paper's balanced lambda, H = 3, screen on, the RK4 compiled
  (``compile=True``, as the shipped ``balanced`` config).

Each measurement is a fresh subprocess (one torch thread): build the model, ``learn`` one
2,048-step warm-up rollout (torch.compile's first graphs land here), then time
``learn(--steps)`` continuing from it. Repeats are interleaved (sb3, lam 0, lam 150, sb3,
...); the table gives medians and ratios to plain SB3 of the medians.

Run: ``python bench/bench_sb3.py [--repeats 3] [--steps 20480] [--out bench/results]``
(about 4 minutes on a quiet core). Writes ``sb3.json`` and ``sb3.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve()
VARIANTS = ("sb3", "physafe lam 0", "physafe lam 150")


def worker(job: dict) -> dict:
    import torch

    torch.set_num_threads(1)
    from stable_baselines3 import PPO

    from physafe.envs import Aero2TrackingEnv
    from physafe.sb3 import PhysafePPO

    env = Aero2TrackingEnv()
    if job["variant"] == "sb3":
        model = PPO("MlpPolicy", env, seed=job["seed"])
    else:
        lam = 0.0 if job["variant"] == "physafe lam 0" else 150.0
        model = PhysafePPO("MlpPolicy", env, lam=lam, compile=lam > 0, seed=job["seed"])
    t0 = time.perf_counter()
    model.learn(2048)
    warm = time.perf_counter() - t0
    t1 = time.perf_counter()
    model.learn(job["steps"], reset_num_timesteps=False)
    seconds = time.perf_counter() - t1
    return {**job, "warmup_s": warm, "seconds": seconds, "sps": job["steps"] / seconds}


def _machine() -> str:
    import stable_baselines3
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}, nproc {os.cpu_count()}, torch {torch.__version__} (1 thread), "
            f"SB3 {stable_baselines3.__version__}, Python {platform.python_version()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=20480, help="timed steps per repeat")
    parser.add_argument("--out", default=str(BENCH.parent / "results"))
    args = parser.parse_args()
    if args.repeats < 1 or args.steps < 1:
        raise SystemExit("--repeats and --steps must be >= 1")
    load_start = os.getloadavg()
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    runs = []
    for repeat in range(args.repeats):
        for variant in VARIANTS:
            job = {"variant": variant, "repeat": repeat, "seed": repeat, "steps": args.steps}
            proc = subprocess.run([sys.executable, str(BENCH), "_worker", json.dumps(job)],
                                  capture_output=True, text=True, check=True)
            runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            print(json.dumps(runs[-1]), flush=True)
    medians = {v: statistics.median(r["seconds"] for r in runs if r["variant"] == v)
               for v in VARIANTS}
    warmups = {v: statistics.median(r["warmup_s"] for r in runs if r["variant"] == v)
               for v in VARIANTS}
    result = {"machine": _machine(), "started": started, "load_start": load_start,
              "load_end": os.getloadavg(), "repeats": args.repeats, "steps": args.steps,
              "runs": runs, "median_seconds": medians, "median_warmup_seconds": warmups,
              "ratio_to_sb3": {v: medians[v] / medians["sb3"] for v in VARIANTS}}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from physafe.io import atomic_write_text

    atomic_write_text(out / "sb3.json", json.dumps(result, indent=2) + "\n")
    lines = [
        "# physafe in SB3 vs plain SB3 (bench/bench_sb3.py)", "",
        f"Machine: {result['machine']}; {started}. Load average at start / end: "
        f"{', '.join(f'{x:.2f}' for x in load_start)} / "
        f"{', '.join(f'{x:.2f}' for x in result['load_end'])} (2 cores shared: other "
        "processes ran meanwhile, so compare the rows of this run only).", "",
        f"Command: `python bench/bench_sb3.py --repeats {args.repeats} --steps {args.steps}`",
        "", "Single Aero 2 env, SB3 PPO defaults; timed: `learn` of "
        f"{args.steps:,} steps after a 2,048-step warm-up (fresh process per measurement, "
        f"medians of {args.repeats} interleaved repeats).", "",
        "| learner | median s | steps/s | ratio to SB3 | 1M steps, min | warm-up s |",
        "|---|---:|---:|---:|---:|---:|"]
    for v in VARIANTS:
        sec = medians[v]
        lines.append(f"| {v} | {sec:.1f} | {args.steps / sec:,.0f} | "
                     f"{result['ratio_to_sb3'][v]:.2f}x | {sec * 1e6 / args.steps / 60:.1f} | "
                     f"{warmups[v]:.1f} |")
    lines += ["", "Per repeat (seconds): " + "; ".join(
        f"{v}: " + ", ".join(f"{r['seconds']:.1f}" for r in runs if r["variant"] == v)
        for v in VARIANTS), ""]
    atomic_write_text(out / "sb3.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "_worker":
        print(json.dumps(worker(json.loads(sys.argv[2]))))
    else:
        main()
