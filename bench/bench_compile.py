"""What a seed group's cold compile costs, and what the way its step is compiled buys per
update: without Dynamo, with Dynamo, without Inductor's C++ wrapper.

The group's minibatch step is traced once and handed to Inductor without TorchDynamo
(``GroupUpdate(compiler="static")``, physafe's default: no guards evaluated per call) or
through ``torch.compile`` (``"dynamo"``), each with ``cpp_wrapper`` (Inductor generates the
graph's calling code as C++, compiled once, instead of Python: fewer microseconds per call,
more seconds of compile). This benchmark trains the same mixed group (naive, balanced and
over-penalised, ``--seeds`` seeds each, configuration by configuration as the planner
lists them) for
``--updates`` updates in a fresh process per variant, each with its own empty Inductor
cache (a fresh clone's first run), and reports from the progress rows:

* the first update's wall seconds (rollout + update: both compiles, the env's step with
  the policy and the minibatch step, and one update's work);
* the median seconds per later update (2,048 steps of every member);
* what that makes of a group's 1M-step training (489 updates): compile + 488 later updates.

Variants, one after the other in the same benchmark run (compare rows of one run only:
the machines are noisy): static with ``cpp_wrapper`` (physafe's default), Dynamo with
``cpp_wrapper``, static without it. The final parameters of the two compilers are compared
bit for bit (the same graph, the same kernels).

Then each variant runs again ``--warm-rounds`` times on its own warm cache, the variants
interleaved: the per-update figure to compare (the cold rows run minutes apart, and the
machine's speed drifts between them).

Run: ``python bench/bench_compile.py [--seeds 1] [--updates 6] [--warm-rounds 2]``.
Writes ``bench/results/compile.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import math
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
    GroupUpdate.COMPILER = job["compiler"]
    # a checkpoint after every update: the final parameters are read from it
    cfgs = {n: load_config(builtin_config_path(n), ["checkpoint_every=1"]) for n in CONFIGS}
    labels = [n for n in CONFIGS for _ in range(job["seeds"])]
    seeds = [s for _ in CONFIGS for s in range(job["seeds"])]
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
    import hashlib

    final = torch.load(out / "group" / "checkpoint.pt", weights_only=False)["w"]
    digest = hashlib.sha256(final.numpy().tobytes()).hexdigest()[:16]
    return {**job, "members": members, "first_update_s": per_update[0],
            "later_update_s": statistics.median(per_update[1:]), "process_wall_s": wall,
            "parameters_sha256": digest}


def run(job: dict, cache: str | None = None) -> dict:
    """One variant in a fresh process: with an empty Inductor cache (a fresh clone's), or
    with ``cache`` (the variant's own, warm: the per-update time without the compile)."""
    cache = cache or tempfile.mkdtemp(prefix="bench_compile_cache_")
    return {**run_worker(BENCH, json.dumps(job), env={"TORCHINDUCTOR_CACHE_DIR": cache}),
            "cache": cache}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1, help="seeds of each configuration")
    ap.add_argument("--updates", type=int, default=6)
    ap.add_argument("--warm-rounds", type=int, default=2,
                    help="then each variant again on its own warm cache, the variants "
                         "interleaved, this many rounds (the machine's speed drifts "
                         "between the cold rows)")
    ap.add_argument("--out", default=str(BENCH.parent / "results"))
    args = ap.parse_args()
    started, load0 = time.strftime("%Y-%m-%dT%H:%M:%S%z"), os.getloadavg()
    res = {"command": "python bench/bench_compile.py " + " ".join(sys.argv[1:]),
           "started": started, "load_start": load0, "rows": []}
    for compiler, wrapper in (("static", True), ("dynamo", True), ("static", False)):
        row = run({"compiler": compiler, "cpp_wrapper": wrapper, "seeds": args.seeds,
                   "updates": args.updates})
        row["group_1M_min"] = (row["first_update_s"]
                               + (UPDATES_PER_1M - 1) * row["later_update_s"]) / 60
        res["rows"].append(row)
        print(json.dumps(row), flush=True)
    for _ in range(args.warm_rounds):
        for row in res["rows"]:
            job = {k: row[k] for k in ("compiler", "cpp_wrapper", "seeds", "updates")}
            warm = run(job, row["cache"])
            row.setdefault("warm_later_update_s", []).append(warm["later_update_s"])
            print(json.dumps(warm), flush=True)
    for row in res["rows"]:
        row["warm_median_s"] = statistics.median(row.get("warm_later_update_s") or [math.nan])
        row.pop("cache")  # a temporary directory of this machine: not for the results file
    res["load_end"] = os.getloadavg()
    from physafe.io import atomic_write_text

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "compile.json", json.dumps(res, indent=2) + "\n")
    static, dynamo, off = res["rows"]
    lines = ["# A seed group's cold compile: without Dynamo, with it, without Inductor's C++ "
             "wrapper (bench/bench_compile.py)",
             "", f"{started}; load average at start / end "
             f"{', '.join(f'{x:.1f}' for x in load0)} / "
             f"{', '.join(f'{x:.1f}' for x in res['load_end'])} (2 cores: compare rows of "
             "this run only).", "", f"Command: `{res['command']}`", "",
             f"A mixed group of {static['members']} runs ({args.seeds} seed(s) each of naive, "
             "balanced, over-penalised), each variant in a fresh process with an empty "
             "Inductor cache:", "",
             "| compiler | cpp_wrapper | first update s (compiles) | later update s (median) "
             f"| warm later update s (median of {args.warm_rounds} interleaved) "
             "| 1M-step group, min | parameters (sha256) |",
             "|---|---|---:|---:|---:|---:|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['compiler']} | {'on' if r['cpp_wrapper'] else 'off'} | "
                     f"{r['first_update_s']:.1f} | {r['later_update_s']:.3f} | "
                     f"{r['warm_median_s']:.3f} | "
                     f"{r['group_1M_min']:.1f} | `{r['parameters_sha256']}` |")
    same = static["parameters_sha256"] == dynamo["parameters_sha256"]
    lines += ["", "Against static with the C++ wrapper: Dynamo first update "
              f"{dynamo['first_update_s'] / static['first_update_s']:.2f}x, later updates "
              f"{dynamo['later_update_s'] / static['later_update_s']:.2f}x; without the "
              f"wrapper {off['first_update_s'] / static['first_update_s']:.2f}x and "
              f"{off['later_update_s'] / static['later_update_s']:.2f}x. Warm and "
              "interleaved (the figure for the per-update cost: the cold rows run minutes "
              "apart on a machine whose speed drifts): Dynamo "
              f"{dynamo['warm_median_s'] / static['warm_median_s']:.2f}x, without the "
              f"wrapper {off['warm_median_s'] / static['warm_median_s']:.2f}x. Static and "
              f"Dynamo final parameters: {'bit-identical' if same else 'DIFFERENT'}."]
    atomic_write_text(out / "compile.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "_worker":
        print(json.dumps(worker(json.loads(sys.argv[2]))), flush=True)
    else:
        main()
