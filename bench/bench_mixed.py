"""Mixed seed groups (the paper's three configurations in one group) against one
configuration per group, per update, in one benchmark run.

Each row trains one group for ``--updates`` updates in its own process (one torch thread)
and reports, from the progress rows, the median group seconds per update after the first
(rollout and minibatch steps separately: the rows hold the group's time divided by its
members). Two rows run at a time, one per core, as the protocol's two workers do:

* ``balanced x10`` and ``naive x5``: the groups of the plan with ``--separate-configs``
  (a lookahead group of 10, a naive half);
* ``mixed x15, config-major``: 5 naive, then 5 balanced and 5 over-penalised, as the
  planner lists a new group (the penalised members contiguous: sliced in the graph);
* ``mixed x15, seed-major``: naive 0, balanced 0, over-penalised 0, naive 1, ... (the
  penalised members gathered by index in the graph).

Per worker the protocol is then about 489 updates of (balanced x10 + naive x5) against
489 updates of one mixed group of 15, plus compiles and evaluations (not measured here).

Run: ``python bench/bench_mixed.py [--updates 5]``. Writes ``bench/results/mixed.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

BENCH = Path(__file__).resolve()
sys.path.insert(0, str(BENCH.parent))

from _subprocess import run_worker  # noqa: E402  (bench/'s shared worker runner)

UPDATES_PER_1M = 489


def worker(job: dict) -> dict:
    import csv

    import torch

    torch.set_num_threads(1)
    from physafe.config import builtin_config_path, load_config
    from physafe.training.group import train_group

    names, n = job["configs"], job["seeds"]
    cfgs = {c: load_config(builtin_config_path(c)) for c in names}
    if job["order"] == "config":
        members = [(c, s) for c in names for s in range(n)]
    else:
        members = [(c, s) for s in range(n) for c in names]
    labels, seeds = [c for c, _ in members], [s for _, s in members]
    out = Path(tempfile.mkdtemp(prefix="bench_mixed_"))
    dirs = [out / f"{c}_seed_{s}" for c, s in members]
    mixed = len(names) > 1
    train_group([cfgs[c] for c in labels] if mixed else cfgs[names[0]], seeds, dirs,
                out / "group", progress=False, max_updates=job["updates"],
                labels=labels if mixed else None)
    with open(dirs[0] / "progress.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))[1:]
    k = len(dirs)
    roll = statistics.median(k * float(r["rollout_seconds"]) for r in rows)
    upd = statistics.median(k * float(r["update_seconds"]) for r in rows)
    return {**job, "members": k, "rollout_s": roll, "update_s": upd, "total_s": roll + upd}


def run(job: dict) -> dict:
    return run_worker(BENCH, json.dumps(job))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--out", default=str(BENCH.parent / "results"))
    args = ap.parse_args()
    started, load0 = time.strftime("%Y-%m-%dT%H:%M:%S%z"), os.getloadavg()
    paper = ["naive", "balanced", "overpenalised"]
    pairs = [
        ({"name": "balanced x10", "configs": ["balanced"], "seeds": 10, "order": "config"},
         {"name": "naive x5", "configs": ["naive"], "seeds": 5, "order": "config"}),
        ({"name": "mixed x15, config-major", "configs": paper, "seeds": 5, "order": "config"},
         {"name": "mixed x15, seed-major", "configs": paper, "seeds": 5, "order": "seed"}),
    ]
    res = {"command": "python bench/bench_mixed.py " + " ".join(sys.argv[1:]),
           "started": started, "load_start": load0, "rows": []}
    with ThreadPoolExecutor(2) as pool:  # two processes at a time, one per core
        for pair in pairs:
            for row in pool.map(run, [{**j, "updates": args.updates} for j in pair]):
                res["rows"].append(row)
                print(json.dumps(row), flush=True)
    res["load_end"] = os.getloadavg()
    by = {r["name"]: r for r in res["rows"]}
    separate = by["balanced x10"]["total_s"] + by["naive x5"]["total_s"]
    from physafe.io import atomic_write_text

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "mixed.json", json.dumps(res, indent=2) + "\n")
    lines = ["# Mixed seed groups against one configuration per group (bench/bench_mixed.py)",
             "", f"{started}; load average at start / end "
             f"{', '.join(f'{x:.1f}' for x in load0)} / "
             f"{', '.join(f'{x:.1f}' for x in res['load_end'])} (2 cores, two groups at a "
             "time: compare rows of this run only).", "", f"Command: `{res['command']}`", "",
             "Group seconds per update (2,048 steps of every member), medians after the "
             "first update:", "",
             "| group | members | rollout s | minibatch steps s | total s | "
             "min per 489 updates |", "|---|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {r['name']} | {r['members']} | {r['rollout_s']:.2f} | "
                     f"{r['update_s']:.2f} | {r['total_s']:.2f} | "
                     f"{r['total_s'] * UPDATES_PER_1M / 60:.1f} |")
    lines += ["", "One worker's share of the protocol (training only): balanced x10 then "
              f"naive x5: {separate * UPDATES_PER_1M / 60:.1f} min; one mixed group of 15: "
              f"{by['mixed x15, config-major']['total_s'] * UPDATES_PER_1M / 60:.1f} min "
              f"(config-major), {by['mixed x15, seed-major']['total_s'] * UPDATES_PER_1M / 60:.1f}"
              " min (seed-major)."]
    atomic_write_text(out / "mixed.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "_worker":
        print(json.dumps(worker(json.loads(sys.argv[2]))), flush=True)
    else:
        main()
