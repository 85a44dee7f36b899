"""Benchmark: shielded seed-group training against unshielded, same config, one process
(issue 20's cost goal: a shielded run at most 1.3x an unshielded one).

A seed group (:mod:`physafe.training.group`) trains S seeds of one configuration at the
paper's settings (preset sb3: one env per seed, 2,048 steps per update). Per variant a fresh
group trains ``--updates`` updates; its progress rows give each update's rollout and update
seconds (the group's, divided equally among its runs); the first update (compilation) is
left out. Variants, in this order every round:

* ``unshielded``: the policy runs inside the env's compiled step (the peer);
* ``shielded``: ``shield.enabled``; the proposals pass ``SafetyFilter.filter_batch``, whose
  search (certificates, backup, bisection) is one call of the compiled kernel;
* ``shielded, lockstep``: the same filter with the search as the NumPy lockstep over the
  compiled certificates (one kernel call per certificate round: the path before the search
  moved into C), for the gain of that change;
* with ``--identified DIR --plant LEVEL:SEED``: the same three on that mismatched plant,
  the shield's model ``DIR/params.yaml`` with its uncertainty, and ``shielded (EKF)``.

Per round the ratio of the variant's median seconds per update to the same round's
unshielded median; the table gives the median over rounds, and the shield's own share
(``filter_batch``'s thread CPU time per update). Run::

    python bench/bench_shield_group.py [--configs naive balanced] [--seeds 10] \\
        [--updates 6] [--rounds 2] [--identified DIR --plant moderate:100] [--out bench/results]

Writes ``shield_group.json`` and ``shield_group.md``. The machine's load at start and end
is recorded: the seconds are load-bound, the ratios less so.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _shield_timing import timed_filter_batch  # bench/ is on sys.path when run as a script

from physafe.config import builtin_config_path, load_config
from physafe.io import atomic_write_json, atomic_write_text, read_csv_rows
from physafe.shield import SafetyFilter
from physafe.training.group import train_group


def _lockstep(self, x, a, pending):  # the search as before: NumPy rounds of kernel calls
    return SafetyFilter._search_numpy(self, x, a, pending, compiled=False)


def _train(config: str, items: list[str], seeds: int, updates: int, lockstep: bool) -> dict:
    """One fresh group: per update (after the first) its seconds per run, and the shield's
    thread CPU seconds per update and run."""
    cfg = load_config(builtin_config_path(config), items)
    compiled = SafetyFilter._search_compiled
    if lockstep:
        SafetyFilter._search_compiled = _lockstep
    try:
        with tempfile.TemporaryDirectory() as d, timed_filter_batch() as spent:
            dirs = [Path(d) / f"seed_{s}" for s in range(seeds)]
            t0 = time.perf_counter()
            train_group(cfg, list(range(seeds)), dirs, Path(d) / "group", progress=False,
                        max_updates=updates)
            wall = time.perf_counter() - t0
            rows = read_csv_rows(dirs[0] / "progress.csv")
    finally:
        SafetyFilter._search_compiled = compiled
    per_update = [r["rollout_seconds"] + r["update_seconds"] for r in rows[1:]]
    return {"seconds_per_update": per_update,
            "rollout_seconds": [r["rollout_seconds"] for r in rows[1:]],
            "update_seconds": [r["update_seconds"] for r in rows[1:]],
            "intervention_rate": [r["shield_intervention_rate"] for r in rows[1:]],
            "filter_cpu_s_per_update": spent[0] / len(rows) / seeds,
            "wall_s": wall}


def _variants(identified: str | None, plant: str | None) -> list[tuple[str, list, bool]]:
    out = [("nominal, unshielded", [], False),
           ("nominal, shielded", ["shield.enabled=true"], False),
           ("nominal, shielded, lockstep", ["shield.enabled=true"], True)]
    if identified:
        level, seed = plant.split(":")
        items = [f"task.mismatch={level}", f"task.mismatch_seed={seed}"]
        model = f"shield.model_file={Path(identified) / 'params.yaml'}"
        out += [(f"{plant}, unshielded", items, False),
                (f"{plant}, shielded", [*items, "shield.enabled=true", model], False),
                (f"{plant}, shielded, lockstep", [*items, "shield.enabled=true", model], True),
                (f"{plant}, shielded (EKF)",
                 [*items, "shield.enabled=true", model, "shield.estimator=ekf"], False)]
    return out


def run(configs, seeds, updates, rounds, identified, plant) -> dict:
    result = {"date": time.strftime("%Y-%m-%d"), "platform": platform.platform(),
              "python": sys.version.split()[0], "cpus": os.cpu_count(),
              "load_at_start": os.getloadavg(), "seeds": seeds, "updates": updates,
              "rounds": rounds, "configs": {}}
    for config in configs:
        variants = _variants(identified, plant)
        res = {name: [] for name, _, _ in variants}
        for r in range(rounds):
            for name, items, lockstep in variants:
                one = _train(config, items, seeds, updates, lockstep)
                res[name].append(one)
                print(config, r, name, f"{np.median(one['seconds_per_update']):.4f} s/update",
                      flush=True)
        table = {}
        for name, _, _ in variants:
            base = name.split(",")[0] + ", unshielded"
            ratios = [np.median(v["seconds_per_update"]) / np.median(b["seconds_per_update"])
                      for v, b in zip(res[name], res[base])]
            table[name] = {
                "seconds_per_update": float(np.median([np.median(v["seconds_per_update"])
                                                       for v in res[name]])),
                "rollout_seconds": float(np.median([np.median(v["rollout_seconds"])
                                                    for v in res[name]])),
                "update_seconds": float(np.median([np.median(v["update_seconds"])
                                                   for v in res[name]])),
                "filter_cpu_s_per_update": float(np.median([v["filter_cpu_s_per_update"]
                                                            for v in res[name]])),
                "intervention_rate": float(np.nanmean([v["intervention_rate"]
                                                       for v in res[name]])),
                "ratio": float(np.median(ratios)), "ratios": [float(x) for x in ratios]}
        result["configs"][config] = {"table": table, "raw": res}
    result["load_at_end"] = os.getloadavg()
    return result


def _rate(value: float) -> str:
    return "-" if value != value else f"{value:.3f}"  # NaN: an unshielded run


def markdown(result: dict) -> str:
    lines = ["# Shielded seed-group training against unshielded (bench/bench_shield_group.py)",
             "",
             f"{result['date']}, {result['platform']}, Python {result['python']}, "
             f"{result['cpus']} CPUs, load {result['load_at_start'][0]:.1f} at start and "
             f"{result['load_at_end'][0]:.1f} at end. A group of {result['seeds']} seeds per "
             f"variant, {result['updates']} updates each (the first, compilation, left out), "
             f"{result['rounds']} rounds in turn; seconds per run and update (the group's, "
             "divided by its seeds); ratio: median over rounds of the variant's median "
             "update against the same round's unshielded one. These are a run's first "
             "updates: its intervention rate (the shield's changed actions, mean over the "
             "timed updates) is lower than over a whole run, and an intervention costs "
             "several certificates.", ""]
    for config, block in result["configs"].items():
        lines += [f"## {config}", "",
                  "| plant, variant | s per run and update | rollout s | update s | "
                  "shield CPU s | intervention rate | ratio to unshielded |",
                  "|---|---|---|---|---|---|---|"]
        for name, row in block["table"].items():
            lines.append(f"| {name} | {row['seconds_per_update']:.4f} | "
                         f"{row['rollout_seconds']:.4f} | {row['update_seconds']:.4f} | "
                         f"{row['filter_cpu_s_per_update']:.4f} | "
                         f"{_rate(row['intervention_rate'])} | {row['ratio']:.2f}x |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", nargs="+", default=["naive", "balanced"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--updates", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--identified", help="physafe identify's output directory")
    ap.add_argument("--plant", help="LEVEL:SEED of the identified plant, e.g. moderate:100")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    if args.identified and not args.plant:
        ap.error("--identified needs --plant LEVEL:SEED (the plant it was identified on)")
    for name, value, lo in (("--seeds", args.seeds, 1), ("--updates", args.updates, 2),
                            ("--rounds", args.rounds, 1)):
        if value < lo:
            ap.error(f"{name} = {value}: must be >= {lo}")
    result = run(args.configs, args.seeds, args.updates, args.rounds, args.identified,
                 args.plant)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "shield_group.json", result)
    atomic_write_text(args.out / "shield_group.md", markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
