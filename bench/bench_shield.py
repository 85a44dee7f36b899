"""Benchmark of the runtime safety shield (issues 10, 20): cost per shielded step.

One process. Three parts, each comparing against a peer in the same run:

* per step, one environment (batch 1, the evaluation profile, 760 steps): the filter's time
  per step in front of adversarial proposals (full thrust towards the limit; bang-bang at
  the bar's resonance, switching every half period) and uniformly random actions, for the
  filter as it was before issue 20 (``--before`` commit, loaded through ``_git_source``) and
  today's, on the nominal model, and today's set certificate on an identified model
  (``--identified DIR``: physafe identify's output; its plant, noisy, is simulated);
* batched (training): ``filter_batch`` over 128 rows (the fast config's envs) of states and
  proposals from a random-action rollout: the row-by-row search (before) against the
  vectorised one, same rows;
* a short shielded training run against the same run unshielded (``--train-steps``).

Run: ``python bench/bench_shield.py --identified DIR [--out bench/results]``. Writes
``shield.json`` and ``shield.md``. Medians and p99 in ms; ratios of medians.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _git_source import module_at_commit  # noqa: E402

from physafe.envs.task import make_task  # noqa: E402
from physafe.evaluation.rollout import evaluate  # noqa: E402
from physafe.shield import SafetyFilter, ShieldedController  # noqa: E402
from physafe.studies.shield_study import RandomActions  # noqa: E402

BEFORE = "68d5d22"  # the last commit before issue 20's shield


class TimedFilter:
    """A filter whose ``filter_batch`` calls are timed (thread CPU time and wall)."""

    def __init__(self, inner):
        self.inner, self.wall, self.cpu, self.changed = inner, [], [], 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def filter_batch(self, states, actions, pending=None):
        start, cpu = time.perf_counter(), time.thread_time()
        out = self.inner.filter_batch(states, actions) if pending is None \
            else self.inner.filter_batch(states, actions, pending)
        self.wall.append(time.perf_counter() - start)
        self.cpu.append(time.thread_time() - cpu)
        self.changed += int(out[1].sum())
        return out


class FullThrust:
    def reset(self, num_envs):
        pass

    def act(self, obs, state, window):
        return torch.tensor([[1.0, -1.0]] * state.shape[0], dtype=torch.float64)


class BangBang:
    """Full thrust, sign switched every half period of the bar's small-angle resonance."""

    def __init__(self, params, dt):
        self.half = max(1, round(math.pi / params.natural_frequency / dt))
        self.t = 0

    def reset(self, num_envs):
        self.t = 0

    def act(self, obs, state, window):
        s = 1.0 if (self.t // self.half) % 2 == 0 else -1.0
        self.t += 1
        return torch.tensor([[s, -s]] * state.shape[0], dtype=torch.float64)


def stats(seconds) -> dict:
    s = np.asarray(seconds) * 1e3
    return {"n": int(s.size), "median_ms": float(np.median(s)),
            "p99_ms": float(np.percentile(s, 99)), "max_ms": float(s.max())}


def per_step(filters: dict, tasks: dict) -> dict:
    out = {}
    for fname, sh in filters.items():
        task = tasks[fname]
        for cname, ctrl in (("full thrust", FullThrust()),
                            ("bang-bang at resonance", BangBang(task.params, task.dt)),
                            ("random", RandomActions())):
            timed = TimedFilter(sh)
            m, _ = evaluate(ShieldedController(ctrl, timed), task, reference="profile")
            out[f"{fname} | {cname}"] = {
                "cpu": stats(timed.cpu), "wall": stats(timed.wall),
                "intervention_rate": timed.changed / len(timed.cpu),
                "violation_rate": m["violation_rate"],
                "max_abs_theta_deg": m["max_abs_theta_deg"]}
            print(fname, cname, json.dumps(out[f"{fname} | {cname}"]["cpu"]), flush=True)
    return out


def batched(old, new, rows: int = 128, repeats: int = 5) -> dict:
    from physafe.envs import BatchedAero2Env

    env = BatchedAero2Env(rows, make_task({}), dtype=torch.float64)
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    for _ in range(30):  # spread the states over the task
        env.step(torch.rand(rows, 2, generator=gen, dtype=torch.float64) * 2 - 1)
    x = env.physical_state.numpy()
    a = torch.rand(rows, 2, generator=gen, dtype=torch.float64).numpy() * 2 - 1
    res = {}
    for name, sh in (("row by row (before)", old), ("vectorised (today)", new)):
        times = []
        for _ in range(repeats):
            t = time.thread_time()
            safe, changed, _ = sh.filter_batch(x, a)
            times.append(time.thread_time() - t)
        res[name] = {**stats(times), "intervened_rows": int(changed.sum())}
        print(name, json.dumps(res[name]), flush=True)
    res["ratio_before_over_today"] = res["row by row (before)"]["median_ms"] / \
        res["vectorised (today)"]["median_ms"]
    return res


def training(steps: int) -> dict:
    import tempfile

    from physafe.config import builtin_config_path, load_config
    from physafe.training import train

    res = {}
    for shielded in (None, False, True):  # None: a warm-up run (imports, first-call costs)
        cfg = load_config(builtin_config_path("fast"),
                          [f"total_steps={steps if shielded is not None else 2048}",
                           f"shield.enabled={str(bool(shielded)).lower()}"])
        with tempfile.TemporaryDirectory() as d:
            t, c = time.perf_counter(), time.process_time()
            row = train(cfg, Path(d) / "run", progress=False)
            if shielded is None:
                continue
            res["shielded" if shielded else "unshielded"] = {
                "wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c,
                "violating_steps": row.get("violating_steps")}
    res["ratio_cpu"] = res["shielded"]["cpu_s"] / res["unshielded"]["cpu_s"]
    print(json.dumps(res), flush=True)
    return res


def run(out_dir: Path, identified: str | None, train_steps: int,
        only_training: bool = False) -> dict:
    torch.set_num_threads(1)
    if only_training:  # rerun the training part into an existing shield.json
        result = json.loads((out_dir / "shield.json").read_text())
        result["training"] = training(train_steps)
        result["training_date"] = time.strftime("%Y-%m-%d %H:%M:%S %Z")
        (out_dir / "shield.json").write_text(json.dumps(result, indent=2) + "\n")
        (out_dir / "shield.md").write_text(markdown(result))
        return result
    old_mod = module_at_commit(BEFORE, "physafe/shield/filter.py", "filter_before")
    nominal_task = make_task({})
    filters = {"before (nominal)": old_mod.SafetyFilter(30.0),
               "today (nominal)": SafetyFilter(30.0)}
    tasks = {"before (nominal)": nominal_task, "today (nominal)": nominal_task}
    if identified:
        plant = json.loads((Path(identified) / "plant.json").read_text())
        t0 = time.perf_counter()
        filters["today (identified + uncertainty)"] = SafetyFilter.from_identified(
            Path(identified) / "params.yaml")
        build_s = time.perf_counter() - t0
        tasks["today (identified + uncertainty)"] = make_task(
            {"mismatch": plant["mismatch"], "mismatch_seed": plant["mismatch_seed"]})
    result = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
              "machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                          "cpu_count": os.cpu_count(), "load_at_start": os.getloadavg()},
              "before_commit": BEFORE, "identified": identified and Path(identified).name,
              "identified_build_s": build_s if identified else None}
    result["per_step"] = per_step(filters, tasks)
    result["batched_128"] = batched(filters["before (nominal)"], filters["today (nominal)"])
    result["training"] = training(train_steps) if train_steps else None
    result["machine"]["load_at_end"] = os.getloadavg()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "shield.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / "shield.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    m = r["machine"]
    lines = ["# Runtime safety shield: cost", "",
             f"{m['platform']}, Python {m['python']}, {m['cpu_count']} CPUs shared with other "
             f"jobs (load {m['load_at_start'][0]:.1f} at start, {m['load_at_end'][0]:.1f} at "
             "end): times are thread CPU time (the work itself); wall clock in shield.json. "
             f"'before' = the filter at commit {r['before_commit']}.", "",
             "## Per step, one environment (evaluation profile, 760 steps)", "",
             "| filter | proposals | median ms | p99 ms | max ms | interventions | "
             "violations | peak deg |", "|---|---|---|---|---|---|---|---|"]
    for k, v in r["per_step"].items():
        f, c = k.split(" | ")
        s = v["cpu"]
        lines.append(f"| {f} | {c} | {s['median_ms']:.3f} | {s['p99_ms']:.3f} | "
                     f"{s['max_ms']:.3f} | {v['intervention_rate']:.3f} | "
                     f"{v['violation_rate']:.3f} | {v['max_abs_theta_deg']:.2f} |")
    for c in ("full thrust", "bang-bang at resonance", "random"):
        b = r["per_step"].get(f"before (nominal) | {c}")
        t = r["per_step"].get(f"today (nominal) | {c}")
        if b and t:
            lines.append(f"\nbefore / today median, {c}: "
                         f"{b['cpu']['median_ms'] / t['cpu']['median_ms']:.2f}x")
    bt = r["batched_128"]
    lines += ["", "## Batched: filter_batch over 128 rows (nominal model)", "",
              "| search | median ms | p99 ms | intervened rows |", "|---|---|---|---|"]
    for k in ("row by row (before)", "vectorised (today)"):
        lines.append(f"| {k} | {bt[k]['median_ms']:.1f} | {bt[k]['p99_ms']:.1f} | "
                     f"{bt[k]['intervened_rows']} |")
    lines.append(f"\nratio before / today: {bt['ratio_before_over_today']:.2f}x")
    if r["training"]:
        t = r["training"]
        lines += ["", "## Training (fast config, nominal shield)", "",
                  "| run | CPU s | wall s | violating steps |", "|---|---|---|---|"]
        for k in ("unshielded", "shielded"):
            lines.append(f"| {k} | {t[k]['cpu_s']:.1f} | {t[k]['wall_s']:.1f} | "
                         f"{t[k]['violating_steps']} |")
        lines.append(f"\nshielded / unshielded CPU: {t['ratio_cpu']:.2f}x (goal <= 1.3x); "
                     "both after a warm-up run in the same process")
    if r["identified"]:
        lines.append(f"\nBuilding the identified set-certificate filter: "
                     f"{r['identified_build_s']:.1f} s wall (once).")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--identified", help="physafe identify --plant ... output directory")
    parser.add_argument("--train-steps", type=int, default=8192)
    parser.add_argument("--only-training", action="store_true",
                        help="rerun only the training comparison into an existing shield.json")
    args = parser.parse_args()
    run(args.out, args.identified, args.train_steps, args.only_training)


if __name__ == "__main__":
    main()
