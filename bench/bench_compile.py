"""What a seed group's cold compile costs, and what Inductor's C++ wrapper buys per update.

The group's minibatch step is compiled with ``cpp_wrapper`` (Inductor generates the graph's
calling code as C++, compiled once, instead of Python): fewer microseconds per call, more
seconds of compile. This benchmark trains the same mixed group (naive, balanced and
over-penalised, ``--seeds`` seeds each, seed-major as the planner orders them) for
``--updates`` updates in a fresh process per variant, each with its own empty Inductor
cache (a fresh clone's first run), and reports from the progress rows:

* the first update's wall seconds (rollout + update: both compiles, the env's step with
  the policy and the minibatch step, and one update's work);
* the median seconds per later update (2,048 steps of every member);
* what that makes of a group's 1M-step training (489 updates): compile + 488 later updates.

Variants: ``cpp_wrapper`` on (physafe's default) and off, one after the other in the same
benchmark run (compare rows of one run only: the machines are noisy).

Run: ``python bench/bench_compile.py [--seeds 1] [--updates 6]``.
Writes ``bench/results/compile.{json,md}``.
"""

from __future__ import annotations

import argparse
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

CONFIGS = ("naive", "balanced", "overpenalised")
UPDATES_PER_1M = 489  # ceil(1M / 2,048)


def worker(job: dict) -> dict:
    import csv

    import torch

    torch.set_num_threads(1)
    from physafe.config import builtin_config_path, load_config
    from physafe.training.group import GroupUpdate, train_group

    GroupUpdate.OPTIONS = {"cpp_wrapper": job["cpp_wrapper"]}
    cfgs = {n: load_config(builtin_config_path(n)) for n in CONFIGS}
    labels = [n for _ in range(job["seeds"]) for n in CONFIGS]
    seeds = [s for s in range(job["seeds"]) for _ in CONFIGS]
    out = Path(tempfile.mkdtemp(prefix="bench_compile_"))
    dirs = [out / f"{n}_seed_{s}" for n, s in zip(labels, seeds)]
    t0 = time.perf_counter()
    train_group([cfgs[n] for n in labels], seeds, dirs, out / "group", progress=False,
                max_updates=job["updates"], labels=labels)
    wall = time.perf_counter() - t0
    with open(dirs[0] / "progress.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    members = len(dirs)  # the rows hold the group's seconds divided by its members
    per_update = [members * (float(r["rollout_seconds"]) + float(r["update_seconds"]))
                  for r in rows]
    return {**job, "members": members, "first_update_s": per_update[0],
            "later_update_s": statistics.median(per_update[1:]), "process_wall_s": wall}


def run(job: dict) -> dict:
    cache = tempfile.mkdtemp(prefix="bench_compile_cache_")  # a fresh clone's empty cache
    return run_worker(BENCH, json.dumps(job), env={"TORCHINDUCTOR_CACHE_DIR": cache})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1, help="seeds of each configuration")
    ap.add_argument("--updates", type=int, default=6)
    ap.add_argument("--out", default=str(BENCH.parent / "results"))
    args = ap.parse_args()
    started, load0 = time.strftime("%Y-%m-%dT%H:%M:%S%z"), os.getloadavg()
    res = {"command": "python bench/bench_compile.py " + " ".join(sys.argv[1:]),
           "started": started, "load_start": load0, "rows": []}
    for wrapper in (True, False):
        row = run({"cpp_wrapper": wrapper, "seeds": args.seeds, "updates": args.updates})
        row["group_1M_min"] = (row["first_update_s"]
                               + (UPDATES_PER_1M - 1) * row["later_update_s"]) / 60
        res["rows"].append(row)
        print(json.dumps(row), flush=True)
    res["load_end"] = os.getloadavg()
    from physafe.io import atomic_write_text

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "compile.json", json.dumps(res, indent=2) + "\n")
    on, off = res["rows"]
    lines = ["# A seed group's cold compile and Inductor's C++ wrapper (bench/bench_compile.py)",
             "", f"{started}; load average at start / end "
             f"{', '.join(f'{x:.1f}' for x in load0)} / "
             f"{', '.join(f'{x:.1f}' for x in res['load_end'])} (2 cores: compare rows of "
             "this run only).", "", f"Command: `{res['command']}`", "",
             f"A mixed group of {on['members']} runs ({args.seeds} seed(s) each of naive, "
             "balanced, over-penalised), each variant in a fresh process with an empty "
             "Inductor cache:", "",
             "| cpp_wrapper | first update s (compiles) | later update s (median) | "
             "1M-step group, min |", "|---|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {'on' if r['cpp_wrapper'] else 'off'} | {r['first_update_s']:.1f} | "
                     f"{r['later_update_s']:.3f} | {r['group_1M_min']:.1f} |")
    lines += ["", f"Off / on: first update {off['first_update_s'] / on['first_update_s']:.2f}x, "
              f"later updates {off['later_update_s'] / on['later_update_s']:.2f}x."]
    atomic_write_text(out / "compile.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "_worker":
        print(json.dumps(worker(json.loads(sys.argv[2]))), flush=True)
    else:
        main()
