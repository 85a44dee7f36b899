"""Benchmark of the reference controllers (issue 5): compute time per control step and metrics.

* time per control step of the MPC (CasADi + IPOPT), the LQI and an MLP policy (the
  default actor-critic, 10 -> 64 -> 64 -> 2 tanh, untrained: a trained one costs the same,
  wrapped in :class:`physafe.evaluation.policy.Policy` as ``load_policy`` returns it), all
  three timed the same way: the wall time of each ``act(obs, state, window)`` call (batch
  of 1, conversions included) over the evaluation-profile episode (760 calls), after the
  same warm-up (one untimed profile episode); median / 95th percentile / max, against the
  0.1 s control period; for the MPC also its IPOPT solve time alone;
* metrics of MPC and LQI on the evaluation profile and on 10 random-step episodes, through
  :func:`physafe.evaluation.rollout.evaluate` (the same path as a policy).

Run: ``python bench/bench_controllers.py [--out bench/results]``. Writes
``controllers.json`` and ``controllers.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from physafe.controllers import make_controller
from physafe.envs.task import make_task
from physafe.evaluation.metrics import METRIC_NAMES
from physafe.evaluation.policy import Policy
from physafe.evaluation.rollout import evaluate
from physafe.ppo import ActorCritic


class TimedController:
    """Wraps a controller and records the wall time of every ``act`` call."""

    def __init__(self, inner):
        self.inner = inner
        self.times: list[float] = []

    def reset(self, num_envs: int) -> None:
        self.inner.reset(num_envs)

    def act(self, obs, state, window):
        start = time.perf_counter()
        out = self.inner.act(obs, state, window)
        self.times.append(time.perf_counter() - start)
        return out


def summary(seconds, period: float) -> dict:
    s = np.asarray(seconds, dtype=np.float64)
    return {
        "n": int(s.size),
        "median_ms": float(np.median(s) * 1e3),
        "p95_ms": float(np.percentile(s, 95) * 1e3),
        "max_ms": float(s.max() * 1e3),
        "mean_ms": float(s.mean() * 1e3),
        "fraction_over_period": float(np.mean(s > period)),
        "p95_fraction_of_period": float(np.percentile(s, 95) / period),
    }


def mlp_policy(task) -> Policy:
    """The default actor-critic (untrained), as ``load_policy`` wraps a trained one."""
    torch.manual_seed(0)
    return Policy(ActorCritic(task.obs_dim, 2))


def timed_profile(controller, task) -> tuple[TimedController, dict, float]:
    """One untimed warm-up episode on the profile, then the timed one (same for all)."""
    evaluate(controller, task, reference="profile")
    timed = TimedController(controller)
    start = time.perf_counter()
    profile, _ = evaluate(timed, task, reference="profile")
    return timed, profile, time.perf_counter() - start


def rounded(metrics: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in metrics.items()}


def run(out_dir: Path) -> dict:
    task = make_task({})
    period = task.dt
    result: dict = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine(),
                    "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                    "cpu_count": os.cpu_count(), "load_average_at_start": os.getloadavg()},
        "control_period_s": period,
        "timing": {},
        "metrics": {},
    }
    try:
        import casadi

        result["machine"]["casadi"] = casadi.__version__
    except ImportError:  # pragma: no cover
        pass

    for name in ("mpc", "lqi"):
        controller = make_controller(name, task)
        timed, profile, profile_wall = timed_profile(controller, task)
        entry = {"act_per_step": summary(timed.times, period),
                 "profile_episode_wall_s": round(profile_wall, 2)}
        if name == "mpc":
            # the solves of the timed episode (the warm-up's come first)
            entry["solve_per_step"] = summary(controller.solve_times[-len(timed.times):],
                                              period)
            entry["soft_solves"] = controller.soft_solves
            entry["failed_solves"] = controller.failed_solves
            entry["options"] = {k: v for k, v in vars(controller.options).items()
                                if k != "model_params"}
        else:
            entry["options"] = {"q": list(controller.options.q),
                                "r": list(controller.options.r),
                                "feedforward": controller.options.feedforward,
                                "anti_windup": controller.options.anti_windup,
                                "integral_band_deg": controller.options.integral_band_deg,
                                "integral_limit": controller.options.integral_limit,
                                "closed_loop_pole_radius": float(
                                    np.abs(controller.closed_loop_poles()).max())}
        start = time.perf_counter()
        steps, _ = evaluate(controller, task, reference="steps", episodes=10)
        entry["steps_wall_s"] = round(time.perf_counter() - start, 2)
        if name == "mpc":
            entry["soft_solves_total"] = controller.soft_solves
            entry["failed_solves_total"] = controller.failed_solves
        result["timing"][name] = entry
        result["metrics"][name] = {"profile": rounded(profile), "steps": rounded(steps)}
        print(f"{name}: profile {rounded(profile)}\n{name}: steps {rounded(steps)}", flush=True)

    result["machine"]["load_average_at_end"] = os.getloadavg()
    timed, _, wall = timed_profile(mlp_policy(task), task)
    result["timing"]["mlp_policy"] = {"act_per_step": summary(timed.times, period),
                                      "profile_episode_wall_s": round(wall, 2),
                                      "architecture": "ActorCritic(10, 2): actor "
                                      "Linear(10,64)-Tanh-Linear(64,64)-Tanh-Linear(64,2), "
                                      "through Policy.act (deterministic)"}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "controllers.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / "controllers.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    t = r["timing"]
    mpc_s, mpc_a = t["mpc"]["solve_per_step"], t["mpc"]["act_per_step"]
    lqi_a, mlp = t["lqi"]["act_per_step"], t["mlp_policy"]["act_per_step"]

    def row(label, s):
        return (f"| {label} | {s['n']} | {s['median_ms']:.3f} | {s['p95_ms']:.3f} | "
                f"{s['max_ms']:.3f} | {100 * s['p95_fraction_of_period']:.2f} % | "
                f"{100 * s['fraction_over_period']:.2f} % |")

    lines = [
        "# Reference controllers: compute time and metrics",
        "",
        f"Machine: {r['machine']['platform']}, Python {r['machine']['python']}, "
        f"torch {r['machine']['torch']} ({r['machine']['torch_threads']} threads), "
        f"CasADi {r['machine'].get('casadi', '-')}; {r['machine']['cpu_count']} CPUs, load "
        f"average {r['machine']['load_average_at_start'][0]:.1f} at start, "
        f"{r['machine']['load_average_at_end'][0]:.1f} at end. CPU only; the machine is "
        "shared with other jobs, so the times (maxima above all) include contention.",
        "",
        f"## Time per control step (control period {1e3 * r['control_period_s']:.0f} ms)",
        "",
        "Each `act()` call of the MPC, the LQI and the MLP policy over the evaluation-profile "
        "episode (76 s, one environment, conversions included), after the same untimed "
        "warm-up episode; the IPOPT solve alone for the MPC.",
        "",
        "| what | calls | median ms | p95 ms | max ms | p95 / period | calls over period |",
        "|---|---|---|---|---|---|---|",
        row(f"MPC IPOPT solve (N = {t['mpc']['options']['horizon']})", mpc_s),
        row("MPC act (solve + conversions)", mpc_a),
        row("LQI act", lqi_a),
        row("MLP policy act", mlp),
        "",
        f"MPC soft-constraint fallbacks: {t['mpc']['soft_solves']} on the profile, "
        f"{t['mpc']['soft_solves_total']} in total with the random steps; failed solves: "
        f"{t['mpc']['failed_solves_total']}.",
        "",
        "## Metrics (nominal plant)",
        "",
        "Profile: the fixed 76 s evaluation profile (one episode). Steps: 10 random-step "
        "episodes of 30 s (evaluation seeds). Same `evaluate()` path as a policy.",
        "",
        "| controller | reference | " + " | ".join(METRIC_NAMES) + " |",
        "|---|---|" + "---|" * len(METRIC_NAMES),
    ]
    for name in ("mpc", "lqi"):
        for ref in ("profile", "steps"):
            m = r["metrics"][name][ref]
            lines.append(f"| {name} | {ref} | " + " | ".join(f"{m[k]:.4g}" for k in METRIC_NAMES)
                         + " |")
    lines += [
        "",
        "## Options",
        "",
        f"- MPC: `{json.dumps(t['mpc']['options'])}`",
        f"- LQI: `{json.dumps(t['lqi']['options'])}`",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    run(parser.parse_args().out)


if __name__ == "__main__":
    main()
