"""Seed groups (physafe.training.group) at the paper's settings, against one run alone and
against SB3's PPO, in one benchmark run.

Per config (``naive``, ``balanced``; overpenalised costs what balanced costs: the same
graphs, another lambda), each in its own process, one after the other:

* ``alone``: ``physafe train`` as the reproduction ran it before seed groups (the fused
  compiled step and the float rollout, ``bench_update.worker_physafe``), ``--updates``
  updates; the median seconds per 2,048 steps after the first update.
* ``group``: ``train_group`` with ``--seeds`` seeds for ``--updates`` updates; the median
  group seconds per update after the first, divided by the seeds: the cost per run.
* ``sb3``: SB3's ``PPO("MlpPolicy")`` defaults on the plain env (no lookahead),
  ``learn(--sb3-steps)`` after a 2,048-step warm-up (``bench_update.worker_sb3``).

Extrapolated: minutes per 1M-step run and the 30-run protocol (10 seeds x naive,
balanced, overpenalised) on 2 workers, training only (no evaluation, no process start, no
compile warm-up). With one group per configuration the protocol is 3 jobs on 2 workers:
its length is that of the longer worker, (naive + overpenalised group) vs the balanced
group. With one configuration per group (``--separate-configs``) ``group_jobs`` plans it
for 2 workers as one lookahead group of 10 and one naive group of 5 on each (measured
too). By default the three configurations, which differ only in lambda, share their groups:
two mixed groups of 15 (5 seeds of each), one per worker (``mixed``, measured: the group's
seconds per update, the lookahead unrolled for its 10 penalised members).

Run: ``python bench/bench_group.py [--seeds 10] [--updates 4] [--sb3-steps 4096]``.
Writes ``bench/results/group.{json,md}``.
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
from bench_update import run as run_worker_of  # noqa: E402  (the same worker runner)


def worker_group(job: dict) -> dict:
    import csv

    import torch

    torch.set_num_threads(1)
    from physafe.config import builtin_config_path, load_config
    from physafe.training.group import train_group

    names = job.get("mix") or [job["config"]]
    cfgs = {n: load_config(builtin_config_path(n)) for n in names}
    seeds = [s for s in range(job["seeds"]) for _ in names]  # seed-major, as planned
    labels = [n for _ in range(job["seeds"]) for n in names]
    out = Path(tempfile.mkdtemp(prefix="bench_group_"))
    dirs = [out / f"{n}_seed_{s}" for n, s in zip(labels, seeds)]
    c = time.process_time()
    train_group([cfgs[n] for n in labels] if len(names) > 1 else cfgs[names[0]],
                seeds if len(names) > 1 else list(range(job["seeds"])), dirs, out / "group",
                progress=False, max_updates=job["updates"],
                labels=labels if len(names) > 1 else None)
    c = time.process_time() - c
    with open(dirs[0] / "progress.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))[1:]
    # progress rows carry the group's seconds divided by the seeds: the cost per run
    upd = statistics.median(float(r["update_seconds"]) for r in rows)
    roll = statistics.median(float(r["rollout_seconds"]) for r in rows)
    return {**job, "members": len(dirs), "update_s": upd, "rollout_s": roll,
            "s_per_2048": upd + roll, "process_cpu_s": c,
            "min_per_1M": (upd + roll) * 1e6 / 2048 / 60}


def run(kind: str, job: dict) -> dict:
    if kind == "group":
        return run_worker(BENCH, json.dumps(job))
    return run_worker_of(kind, job)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["naive", "balanced"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--updates", type=int, default=4)
    ap.add_argument("--sb3-steps", type=int, default=4096)
    ap.add_argument("--out", default=str(BENCH.parent / "results"))
    args = ap.parse_args()
    started, load0 = time.strftime("%Y-%m-%dT%H:%M:%S%z"), os.getloadavg()
    res: dict = {"command": "python bench/bench_group.py " + " ".join(sys.argv[1:]),
                 "started": started, "load_start": load0, "rows": []}
    res["sb3"] = run("sb3", {"steps": args.sb3_steps})
    print(json.dumps(res["sb3"]), flush=True)
    for config in args.configs:
        alone = run("physafe", {"config": config, "variant": "alone", "compile_update": "true",
                                "scalar_rollout": "true", "updates": args.updates})
        print(json.dumps(alone), flush=True)
        group = run("group", {"config": config, "seeds": args.seeds, "updates": args.updates})
        print(json.dumps(group), flush=True)
        res["rows"].append({"config": config, "alone": alone, "group": group})
    if "naive" in args.configs and args.seeds >= 2:  # the planner's naive halves
        res["naive_half"] = run("group", {"config": "naive", "seeds": args.seeds // 2,
                                          "updates": args.updates})
        print(json.dumps(res["naive_half"]), flush=True)
    if {"naive", "balanced"} <= set(args.configs) and args.seeds >= 2:  # the default plan
        res["mixed"] = run("group", {"mix": ["naive", "balanced", "overpenalised"],
                                     "seeds": args.seeds // 2, "updates": args.updates})
        print(json.dumps(res["mixed"]), flush=True)
    res["load_end"] = os.getloadavg()
    sb3 = res["sb3"]["s_per_2048_wall"]
    per = {r["config"]: r for r in res["rows"]}
    protocol = {}
    if {"naive", "balanced"} <= set(per):
        for kind in ("alone", "group"):
            naive = per["naive"][kind]["s_per_2048"] * 1e6 / 2048 / 60  # min per run
            pen = per["balanced"][kind]["s_per_2048"] * 1e6 / 2048 / 60
            if kind == "alone":  # 30 single runs spread over 2 workers
                protocol[kind] = 10 * (naive + 2 * pen) / 2
            else:  # 3 groups of 10 on 2 workers: the longer worker
                protocol[kind] = max(10 * (naive + pen), 10 * pen)
        if "naive_half" in res:  # the plan on 2 workers: a lookahead group of 10 and a
            half = res["naive_half"]  # naive group of 5 on each
            protocol["planned"] = (10 * per["balanced"]["group"]["min_per_1M"]
                                   + half["seeds"] * half["min_per_1M"])
        if "mixed" in res:  # two mixed groups, one per worker: one group's whole time
            protocol["mixed"] = res["mixed"]["members"] * res["mixed"]["min_per_1M"]
        protocol["sb3"] = 30 * sb3 * 1e6 / 2048 / 60 / 2
    res["protocol_min"] = protocol
    from physafe.io import atomic_write_text

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "group.json", json.dumps(res, indent=2) + "\n")
    lines = ["# Seed groups at the paper's settings (bench/bench_group.py)", "",
             f"{started}; load average at start / end "
             f"{', '.join(f'{x:.1f}' for x in load0)} / "
             f"{', '.join(f'{x:.1f}' for x in res['load_end'])} (2 cores: compare rows of "
             "this run only).", "", f"Command: `{res['command']}`", "",
             f"Wall seconds per 2,048 steps of one run (medians; a group's time divided by its "
             f"{args.seeds} seeds), minutes per 1M-step run, and the ratios:", "",
             "| config | alone s | group s | alone / group | min per 1M, group | "
             "SB3 / group |", "|---|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        a, g = r["alone"]["s_per_2048"], r["group"]["s_per_2048"]
        lines.append(f"| {r['config']} | {a:.3f} | {g:.3f} | {a / g:.2f}x | "
                     f"{r['group']['min_per_1M']:.2f} | {sb3 / g:.1f}x |")
    lines += ["", f"SB3 PPO defaults (plain env, no lookahead): {sb3:.2f} s per 2,048 steps, "
              f"{sb3 * 1e6 / 2048 / 60:.1f} min per 1M-step run.", ""]
    if protocol:
        lines += ["The 30-run protocol, training only, on 2 workers (extrapolated from the "
                  "rows above):", "", "| how | min |", "|---|---:|",
                  f"| each run alone | {protocol['alone']:.0f} |",
                  f"| seed groups of {args.seeds}, one per configuration (3 jobs) | "
                  f"{protocol['group']:.0f} |"]
        if "planned" in protocol:
            half = res["naive_half"]
            lines.append(f"| as planned for 2 workers (`group_jobs`: balanced {args.seeds} "
                         f"\\| over-penalised {args.seeds}, then naive {half['seeds']} \\| "
                         f"naive {half['seeds']}; naive {half['seeds']} at "
                         f"{half['s_per_2048']:.3f} s per 2,048 steps of a run) | "
                         f"{protocol['planned']:.0f} |")
        if "mixed" in protocol:
            mixed = res["mixed"]
            lines.append(f"| as planned by default (two mixed groups of {mixed['members']}: "
                         f"{mixed['seeds']} seeds of each configuration, one group per worker; "
                         f"{mixed['s_per_2048'] * mixed['members']:.2f} s per update of a "
                         f"group) | {protocol['mixed']:.0f} |")
        lines.append(f"| SB3 | {protocol['sb3']:.0f} |")
    atomic_write_text(out / "group.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "_worker":
        print(json.dumps(worker_group(json.loads(sys.argv[2]))), flush=True)
    else:
        main()
