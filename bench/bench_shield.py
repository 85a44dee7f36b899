"""Benchmark of the runtime safety shield (issue 10): time per shielded step against the MPC.

One run, one process, one environment (batch 1), the evaluation profile (760 steps):

* the shield's filter time per step (``SafetyFilter.filter_batch`` on one row: the proposal
  rollout, plus the line search when it intervenes) in front of the LQI, uniformly random
  actions, full thrust towards the limit (the worst case: it intervenes at most steps) and,
  with ``--policy RUN_DIR``, a trained policy; split into passed and intervened steps;
* the MPC's IPOPT solve time per step over the same profile, in the same run.

Run: ``python bench/bench_shield.py [--policy results/reproduce/runs/naive/seed_0]
[--out bench/results]``. Writes ``shield.json`` and ``shield.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_controllers import summary  # noqa: E402

from physafe.controllers import make_controller  # noqa: E402
from physafe.envs.task import make_task  # noqa: E402
from physafe.evaluation.rollout import evaluate  # noqa: E402
from physafe.shield import SafetyFilter, ShieldedController  # noqa: E402
from physafe.studies.shield_study import RandomActions  # noqa: E402


class TimedFilter:
    """A SafetyFilter whose ``filter_batch`` calls are timed, split by outcome."""

    def __init__(self, inner: SafetyFilter):
        self.inner = inner
        self.passed: list[float] = []
        self.intervened: list[float] = []
        self.cpu: list[float] = []  # thread CPU time: the work itself, without preemption

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def filter_batch(self, states, actions):
        start, cpu = time.perf_counter(), time.thread_time()
        out = self.inner.filter_batch(states, actions)
        seconds = time.perf_counter() - start
        self.cpu.append(time.thread_time() - cpu)
        (self.intervened if bool(out[1].any()) else self.passed).append(seconds)
        return out


class CPUTimed:
    """A controller whose ``act`` calls are timed in thread CPU time."""

    def __init__(self, inner):
        self.inner, self.cpu = inner, []

    def reset(self, num_envs: int) -> None:
        self.inner.reset(num_envs)

    def act(self, obs, state, window):
        start = time.thread_time()
        out = self.inner.act(obs, state, window)
        self.cpu.append(time.thread_time() - start)
        return out


class FullThrust:
    """Always full differential thrust towards +theta_max (the adversarial proposal)."""

    def reset(self, num_envs: int) -> None:
        pass

    def act(self, obs, state, window):
        return torch.tensor([[1.0, -1.0]] * state.shape[0], dtype=torch.float64)


def run(out_dir: Path, policy_dir: str | None) -> dict:
    torch.set_num_threads(1)
    task = make_task({})
    period = task.dt
    result = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
              "machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                          "torch": torch.__version__, "cpu_count": os.cpu_count(),
                          "load_average_at_start": os.getloadavg()},
              "control_period_s": period, "shield": {}}
    shield = SafetyFilter(task.theta_max_deg)
    result["shield_options"] = {"margin_deg": shield.margin_deg, "horizon": shield.horizon,
                                "candidates": shield.candidates,
                                "min_horizon": shield.min_horizon}
    guarded = [("lqi", make_controller("lqi", task)), ("random", RandomActions()),
               ("full thrust", FullThrust())]
    if policy_dir:
        from physafe import load_policy

        guarded.insert(0, (f"policy {Path(policy_dir).parent.name}", load_policy(policy_dir)))
    every, every_cpu = [], []
    for name, controller in guarded:
        timed = TimedFilter(shield)
        metrics, _ = evaluate(ShieldedController(controller, timed), task, reference="profile")
        steps = timed.passed + timed.intervened
        every += steps
        every_cpu += timed.cpu
        result["shield"][name] = {
            "all": summary(steps, period), "passed": summary(timed.passed, period),
            "intervened": summary(timed.intervened, period) if timed.intervened else None,
            "intervention_rate": len(timed.intervened) / len(steps),
            "violation_rate": metrics["violation_rate"]}
        print(name, json.dumps(result["shield"][name]["all"]), flush=True)
    mpc = make_controller("mpc", task)
    cpu_mpc = CPUTimed(mpc)
    evaluate(cpu_mpc, task, reference="profile")
    result["mpc_solve"] = summary(mpc.solve_times, period)
    result["mpc_act_cpu"] = summary(cpu_mpc.cpu, period)
    result["shield_all"] = summary(every, period)
    result["shield_all_cpu"] = summary(every_cpu, period)
    result["median_ratio_mpc_over_shield"] = result["mpc_solve"]["median_ms"] / \
        result["shield_all"]["median_ms"]
    result["machine"]["load_average_at_end"] = os.getloadavg()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "shield.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / "shield.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    def row(label, s):
        if s is None:
            return f"| {label} | 0 | - | - | - |"
        return (f"| {label} | {s['n']} | {s['median_ms']:.3f} | {s['p95_ms']:.3f} | "
                f"{s['max_ms']:.3f} |")

    o = r["shield_options"]
    lines = ["# Runtime safety shield: time per step", "",
             f"Machine: {r['machine']['platform']}, Python {r['machine']['python']}, torch "
             f"{r['machine']['torch']}; {r['machine']['cpu_count']} CPUs shared with other "
             f"jobs (load {r['machine']['load_average_at_start'][0]:.1f} at start, "
             f"{r['machine']['load_average_at_end'][0]:.1f} at end). One process, one "
             "environment, the evaluation profile (760 steps); the shield on the nominal "
             f"model, margin {o['margin_deg']} deg, horizon {o['horizon']} "
             f"(minimum {o['min_horizon']}), {o['candidates']} candidates.", "",
             "| what | steps | median ms | p95 ms | max ms |", "|---|---|---|---|---|",
             row("MPC IPOPT solve (same run)", r["mpc_solve"]),
             row("MPC act, thread CPU time", r["mpc_act_cpu"]),
             row("shield, every step of every controller below", r["shield_all"]),
             row("the same, thread CPU time (no waiting for the CPU)", r["shield_all_cpu"])]
    for name, s in r["shield"].items():
        lines += [row(f"shield before {name}: all (intervention rate "
                      f"{s['intervention_rate']:.3f}, violations {s['violation_rate']:.3f})",
                      s["all"]),
                  row(f"shield before {name}: passed steps", s["passed"]),
                  row(f"shield before {name}: intervened steps", s["intervened"])]
    cpu_ratio = r["mpc_act_cpu"]["median_ms"] / r["shield_all_cpu"]["median_ms"]
    lines += ["", f"MPC median / shield median: {r['median_ratio_mpc_over_shield']:.1f}x wall "
              f"clock, {cpu_ratio:.1f}x in thread CPU time. Wall-clock times include waiting "
              "for a CPU on the shared machine; the thread CPU time is the work itself.", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--policy", help="a run directory whose policy the shield guards")
    args = parser.parse_args()
    run(args.out, args.policy)


if __name__ == "__main__":
    main()
