"""Benchmark of the runtime safety shield (issues 10, 20, 21): cost per shielded step.

One process; every part compares the compiled certificate (``kernel``: the model's RK4 traced
through CasADi into C, :mod:`physafe.shield.kernel`) against the float path (``python``:
the same filter with ``kernel="python"``, the rollouts on Python floats) in the same run:

* per step, one environment (batch 1, the evaluation profile, 760 steps), in front of
  adversarial proposals (full thrust towards the limit; bang-bang at the bar's resonance,
  switching every half period) and uniformly random actions, on the nominal model and on an
  identified model with its uncertainty set (``--identified DIR``: physafe identify's output;
  its plant, noisy, is simulated). Timed: ``filter_batch`` as the evaluation calls it (one
  row, tensors in and out), and ``filter`` (the rig's call) replayed on the same states and
  proposals;
* batched (training): ``filter_batch`` over 128 rows of states and proposals from a
  random-action rollout, nominal and identified;
* certifying from the EKF's estimate (``--identified``; :mod:`physafe.shield.estimate`)
  against from the raw measurement, per step on the identified model's noisy plant, the
  EKF's own update timed beside the certificate; and the EKF's update over 1, 16 and 128
  rows (training's vector envs; ``--only ekf-rows``), all rows in one compiled call against
  the per-row loop it replaced and against the environment's own step;
* shielded training against unshielded, same config, after a warm-up run in the same
  process: the fast config (128 envs) and the paper's ``naive`` config (preset sb3, one env,
  2,048 steps per update), shielded with the kernel and with the float path.

Run: ``python bench/bench_shield.py --identified DIR [--out bench/results]``. Writes
``shield.json`` and ``shield.md``. Thread CPU time in ms (median, p99, max); ratios of
medians. The machine's load at start and end is recorded: on a shared machine the tails
(p99, max) are the noisiest figures.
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
from _shield_timing import timed_filter_batch  # bench/ is on sys.path when run as a script

from physafe.envs.task import make_task
from physafe.evaluation.rollout import evaluate
from physafe.shield import SafetyFilter, ShieldedController
from physafe.studies.shield_study import RandomActions


class TimedFilter:
    """A filter whose ``filter_batch`` calls are timed (thread CPU time and wall) and whose
    inputs are kept (to replay them through ``filter``)."""

    def __init__(self, inner):
        self.inner, self.wall, self.cpu, self.changed, self.calls = inner, [], [], 0, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def filter_batch(self, states, actions, pending=None):
        start, cpu = time.perf_counter(), time.thread_time()
        out = self.inner.filter_batch(states, actions, pending)
        self.cpu.append(time.thread_time() - cpu)
        self.wall.append(time.perf_counter() - start)
        self.changed += int(out[1].sum())
        self.calls.append((np.asarray(states, dtype=np.float64).copy(),
                           np.asarray(actions, dtype=np.float64).copy(),
                           None if pending is None else np.array(pending)))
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


def replay_filter(sh, calls) -> dict:
    """``filter`` (one state, the rig's call) timed on the recorded single-row inputs."""
    times = []
    for x, a, p in calls:
        t = time.thread_time()
        sh.filter(x[0], a[0], None if p is None else p[0])
        times.append(time.thread_time() - t)
    return stats(times)


def per_step(models: dict, tasks: dict) -> dict:
    out = {}
    for mname, pair in models.items():
        task = tasks[mname]
        for cname, ctrl in (("full thrust", FullThrust()),
                            ("bang-bang at resonance", BangBang(task.params, task.dt)),
                            ("random", RandomActions())):
            for bname, sh in pair.items():
                timed = TimedFilter(sh)
                m, _ = evaluate(ShieldedController(ctrl, timed), task, reference="profile")
                row = {"backend": sh.kernel_backend, "cpu": stats(timed.cpu),
                       "wall": stats(timed.wall), "filter_cpu": replay_filter(sh, timed.calls),
                       "intervention_rate": timed.changed / len(timed.cpu),
                       "violation_rate": m["violation_rate"],
                       "max_abs_theta_deg": m["max_abs_theta_deg"]}
                out[f"{mname} | {cname} | {bname}"] = row
                print(mname, cname, bname, json.dumps(row["cpu"]), flush=True)
    return out


def ekf_per_step(identified: Path) -> dict:
    """Per step, one environment, on the identified model's plant: the set certificate from
    the raw measurement against the same set certified from the EKF's estimate
    (``estimator="ekf"``), same run; for the EKF also its own update (``StateEstimator.
    update``) and the step's total (update + ``filter_batch``). Sensors: the plant's
    (``plant.json``), the noise the shields assume: the plant's own std."""
    info = json.loads((identified / "plant.json").read_text())
    task = make_task({"mismatch": info["mismatch"], "mismatch_seed": info["mismatch_seed"]})
    noise = tuple(task.plant.obs_noise_std)
    t0 = time.perf_counter()
    shields = {"identified + uncertainty": SafetyFilter.from_identified(
        identified / "params.yaml", noise_std=noise)}
    raw_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    shields["identified + EKF"] = SafetyFilter.from_identified(
        identified / "params.yaml", noise_std=noise, estimator="ekf")
    out = {"plant": f"{info['mismatch']} {info['mismatch_seed']}", "noise_std": list(noise),
           "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "load_at_start": os.getloadavg(),
           "build_s": {"identified + uncertainty": raw_build,
                       "identified + EKF": time.perf_counter() - t0}, "rows": {}}
    for cname, ctrl in (("full thrust", FullThrust()),
                        ("bang-bang at resonance", BangBang(task.params, task.dt)),
                        ("random", RandomActions())):
        for sname, sh in shields.items():
            timed = TimedFilter(sh)
            shielded = ShieldedController(ctrl, timed)
            est_cpu = []
            if shielded.estimator is not None:
                update = shielded.estimator.update

                def timed_update(measured, update=update, est_cpu=est_cpu):
                    t = time.thread_time()
                    result = update(measured)
                    est_cpu.append(time.thread_time() - t)
                    return result

                shielded.estimator.update = timed_update
            m, _ = evaluate(shielded, task, reference="profile")
            total = np.asarray(timed.cpu) + (np.asarray(est_cpu) if est_cpu else 0.0)
            out["rows"][f"{sname} | {cname}"] = {
                "filter_cpu": stats(timed.cpu), "estimator_cpu": stats(est_cpu)
                if est_cpu else None, "total_cpu": stats(total),
                "intervention_rate": timed.changed / len(timed.cpu),
                "violation_rate": m["violation_rate"],
                "max_abs_theta_deg": m["max_abs_theta_deg"],
                "rmse_safe_deg": m["rmse_safe_deg"],
                "terminal_covers_noise": sh.terminal_covers_noise}
            print(sname, cname, json.dumps(stats(total)), flush=True)
    out["load_at_end"] = os.getloadavg()
    return out


def ekf_rows(identified: Path, sizes=(1, 16, 128), steps: int = 200) -> dict:
    """The EKF's update over N rows (training's vector envs): ``StateEstimator.update`` (every
    row in one compiled call) against the per-row loop it replaced (``KalmanEstimator.
    estimate`` row by row, the same numbers; checked here) and against the peer every
    training step pays anyway, ``BatchedAero2Env.step`` of the same N rows, same states."""
    from physafe.envs import BatchedAero2Env
    from physafe.shield.estimate import estimator_for

    info = json.loads((identified / "plant.json").read_text())
    task = make_task({"mismatch": info["mismatch"], "mismatch_seed": info["mismatch_seed"]})
    shield = SafetyFilter.from_identified(identified / "params.yaml",
                                          noise_std=tuple(task.plant.obs_noise_std),
                                          estimator="ekf")
    noise = np.asarray(task.plant.obs_noise_std)
    out = {"plant": f"{info['mismatch']} {info['mismatch_seed']}", "steps": steps,
           "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "load_at_start": os.getloadavg(),
           "rows": {}}
    for n in sizes:
        env = BatchedAero2Env(n, task, dtype=torch.float64)
        env.reset(seed=0)
        est = estimator_for(shield)
        est.reset(n)
        per_row = estimator_for(shield)
        per_row.reset(n)
        kalman = per_row.kalman
        gen = torch.Generator().manual_seed(0)
        times = {"batched": [], "per row": [], "env step": []}
        same = True
        y_true = env.physical_state.numpy()
        for k in range(steps):
            # as training steps: measure, estimate, send the command, step the env; the
            # commands near hover (a third of the range) keep the bar off its end stops
            y = y_true + np.random.default_rng(k).normal(size=(n, 4)) * noise
            v = shield.params.v_max * est._history[:, 0]  # what acted over the last step
            # the same arguments for both (the update's bookkeeping, identical in both, is
            # left out of both times)
            # alternate which goes first: the first after the env step finds colder caches
            for name in (("batched", "per row") if k % 2 == 0 else ("per row", "batched")):
                t = time.thread_time()
                if name == "batched":
                    got = est._estimate_rows(y, v)
                else:
                    want = np.stack([kalman.estimate(i, y[i], v[i]) for i in range(n)])
                times[name].append(time.thread_time() - t)
            same = same and np.array_equal(got, want)
            a = (torch.rand(n, 2, generator=gen, dtype=torch.float64) * 2 - 1) / 3
            for e in (est, per_row):
                e.sent(a.numpy())
            t = time.thread_time()
            _, _, terminated, truncated, _ = env.step(a)
            times["env step"].append(time.thread_time() - t)
            y_true = env.physical_state.numpy()
            for e in (est, per_row):  # a row whose episode ended starts afresh
                e.reset_rows((terminated | truncated).numpy())
        row = {name: stats(t) for name, t in times.items()}
        row["same numbers"] = bool(same)
        row["rows filtering at the end"] = int(est.kalman.consistent.sum())
        row["backend"] = est.backend
        row["ratio per row / batched"] = row["per row"]["median_ms"] / row["batched"]["median_ms"]
        row["ratio batched / env step"] = row["batched"]["median_ms"] / \
            row["env step"]["median_ms"]
        out["rows"][str(n)] = row
        print("ekf rows", n, json.dumps({k: (v["median_ms"] if isinstance(v, dict) else v)
                                         for k, v in row.items()}), flush=True)
    out["load_at_end"] = os.getloadavg()
    return out


def batched(models: dict, rows: int = 128) -> dict:
    from physafe.envs import BatchedAero2Env

    env = BatchedAero2Env(rows, make_task({}), dtype=torch.float64)
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    for _ in range(30):  # spread the states over the task
        env.step(torch.rand(rows, 2, generator=gen, dtype=torch.float64) * 2 - 1)
    x = env.physical_state.numpy()
    a = torch.rand(rows, 2, generator=gen, dtype=torch.float64).numpy() * 2 - 1
    res = {}
    for mname, pair in models.items():
        decisions = {}
        for bname, sh in pair.items():
            pend = np.zeros((rows, sh.delay_steps, 2)) if sh.delay_steps else None
            times = []
            for _ in range(5 if bname == "python" else 50):
                t = time.thread_time()
                safe, changed, _ = sh.filter_batch(x, a, pend)
                times.append(time.thread_time() - t)
            decisions[bname] = (safe.tolist(), changed.tolist())
            res[f"{mname} | {bname}"] = {**stats(times), "intervened_rows": int(changed.sum())}
            print(mname, bname, json.dumps(res[f"{mname} | {bname}"]), flush=True)
        res[f"{mname} | same decisions"] = decisions["python"] == decisions["kernel"]
        res[f"{mname} | ratio python / kernel"] = res[f"{mname} | python"]["median_ms"] / \
            res[f"{mname} | kernel"]["median_ms"]
    return res


def _train_once(config: str, steps: int, shielded: bool, backend: str | None) -> dict:
    import tempfile

    from physafe.config import builtin_config_path, load_config
    from physafe.training import train

    cfg = load_config(builtin_config_path(config),
                      [f"total_steps={steps}", f"shield.enabled={str(shielded).lower()}"])
    old = os.environ.get("PHYSAFE_SHIELD_KERNEL")
    if backend:
        os.environ["PHYSAFE_SHIELD_KERNEL"] = backend
    try:  # spent: the shield's own CPU time inside the run
        with tempfile.TemporaryDirectory() as d, timed_filter_batch() as spent:
            t, c = time.perf_counter(), time.process_time()
            row = train(cfg, Path(d) / "run", progress=False)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
    finally:
        if backend:
            if old is None:
                os.environ.pop("PHYSAFE_SHIELD_KERNEL")
            else:
                os.environ["PHYSAFE_SHIELD_KERNEL"] = old
    return {"wall_s": wall, "cpu_s": cpu, "filter_cpu_s": spent[0],
            "violating_steps": row.get("violating_steps")}


RUNS = (("unshielded", False, None), ("shielded, kernel", True, None),
        ("shielded, python", True, "python"))


def training(config: str, steps: int, warmup_steps: int, repeats: int) -> dict:
    """Each run ``repeats`` times, interleaved (unshielded, kernel, python, unshielded, ...)
    after a warm-up run; per repeat the ratio to that repeat's unshielded run, then the
    median over repeats (a load burst on the shared machine hits one repeat, not all)."""
    _train_once(config, warmup_steps, True, None)  # imports, compiles, first-call costs
    res = {name: {"wall_s": [], "cpu_s": [], "filter_cpu_s": [], "steps": steps}
           for name, _, _ in RUNS}
    for _ in range(repeats):
        for name, shielded, backend in RUNS:
            one = _train_once(config, steps, shielded, backend)
            for key in ("wall_s", "cpu_s", "filter_cpu_s"):
                res[name][key].append(one[key])
            res[name]["violating_steps"] = one["violating_steps"]
            print(config, name, json.dumps(one), flush=True)
    base = res["unshielded"]
    for name in ("shielded, kernel", "shielded, python"):
        for kind in ("cpu", "wall"):
            ratios = [x / y for x, y in zip(res[name][f"{kind}_s"], base[f"{kind}_s"])]
            res[f"ratio_{kind} {name}"] = float(np.median(ratios))
            res[f"ratios_{kind} {name}"] = ratios
        # the load-robust figure: the shield's own CPU time (filter_batch, timed inside the
        # shielded run) over the same repeat's unshielded run
        own = [1.0 + f / u for f, u in zip(res[name]["filter_cpu_s"], base["cpu_s"])]
        res[f"ratio_own {name}"] = float(np.median(own))
        res[f"ratios_own {name}"] = own
    return res


def run(out_dir: Path, identified: str | None, train_configs: list, only: str | None,
        repeats: int = 3) -> dict:
    torch.set_num_threads(1)
    path = out_dir / "shield.json"
    result = json.loads(path.read_text()) if only and path.exists() else {}
    result.setdefault("machine", {})
    if only not in ("ekf", "ekf-rows"):  # the EKF parts record their own date and load
        result["machine"].update({"python": sys.version.split()[0],
                                  "platform": platform.platform(),
                                  "cpu_count": os.cpu_count(),
                                  "load_at_start": os.getloadavg()})
        result["date"] = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    if only in (None, "filters"):
        t0 = time.perf_counter()
        nominal = SafetyFilter(30.0)  # the first in this process: traces (and compiles, cold)
        result["nominal_build_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        SafetyFilter(30.0, kernel="python")
        result["nominal_build_python_s"] = time.perf_counter() - t0
        models = {"nominal": {"python": nominal.with_kernel("python"), "kernel": nominal}}
        tasks = {"nominal": make_task({})}
        if identified:
            plant = json.loads((Path(identified) / "plant.json").read_text())
            t0 = time.perf_counter()
            robust = SafetyFilter.from_identified(Path(identified) / "params.yaml")
            result["identified_build_s"] = time.perf_counter() - t0
            result["identified"] = Path(identified).name
            result["identified_horizon"] = robust.horizon
            result["identified_delay_steps"] = robust.delay_steps
            models["identified + uncertainty"] = {"python": robust.with_kernel("python"),
                                                  "kernel": robust}
            tasks["identified + uncertainty"] = make_task(
                {"mismatch": plant["mismatch"], "mismatch_seed": plant["mismatch_seed"]})
        result["kernel_backend"] = nominal.kernel_backend
        result["kernel_library"] = nominal._kernel.library and nominal._kernel.library.name
        result["per_step"] = per_step(models, tasks)
        result["batched_128"] = batched(models)
    if only in (None, "ekf") and identified:
        result["ekf_per_step"] = ekf_per_step(Path(identified))
    if only in (None, "ekf", "ekf-rows") and identified:
        result["ekf_rows"] = ekf_rows(Path(identified))
    if only in (None, "training"):
        result["training"] = {}
        for config, steps, warm in train_configs:
            result["training"][config] = training(config, steps, warm, repeats)
    if only not in ("ekf", "ekf-rows"):
        result["machine"]["load_at_end"] = os.getloadavg()
    out_dir.mkdir(parents=True, exist_ok=True)
    from physafe.io import atomic_write_json, atomic_write_text

    atomic_write_json(path, result)
    atomic_write_text(out_dir / "shield.md", markdown(result))
    return result


def markdown(r: dict) -> str:
    m = r["machine"]
    lines = ["# Runtime safety shield: cost", "",
             f"{m['platform']}, Python {m['python']}, {m['cpu_count']} CPUs shared with other "
             f"jobs (load {m['load_at_start'][0]:.1f} at start, {m['load_at_end'][0]:.1f} at "
             "end): times are thread CPU time (the work itself), wall clock in shield.json; "
             "the tails (p99, max) are the noisiest figures on a shared machine. "
             f"'kernel' = the compiled certificate (backend {r.get('kernel_backend')!r}), "
             "'python' = the same filter on Python floats, in the same run.", ""]
    if "per_step" in r:
        lines += ["## Per step, one environment (evaluation profile, 760 steps)", "",
                  "`filter_batch` as the evaluation calls it (one row, tensors, between "
                  "environment steps: the realistic figure); `filter`: the rig's call, "
                  "replayed back to back on the same inputs (warm caches: a lower bound; "
                  "between environment steps it measured ~40 us more).", "",
                  "| model | proposals | certificate | filter_batch median / p99 / max ms | "
                  "filter median / p99 / max ms | interventions | violations | peak deg |",
                  "|---|---|---|---|---|---|---|---|"]
        for k, v in r["per_step"].items():
            model, c, b = k.split(" | ")
            s, f = v["cpu"], v["filter_cpu"]
            lines.append(f"| {model} | {c} | {b} | {s['median_ms']:.3f} / {s['p99_ms']:.3f} / "
                         f"{s['max_ms']:.3f} | {f['median_ms']:.3f} / {f['p99_ms']:.3f} / "
                         f"{f['max_ms']:.3f} | {v['intervention_rate']:.3f} | "
                         f"{v['violation_rate']:.3f} | {v['max_abs_theta_deg']:.2f} |")
        lines += ["", "python / kernel, median per step (filter_batch):", ""]
        for k, v in r["per_step"].items():
            model, c, b = k.split(" | ")
            if b == "kernel":
                py = r["per_step"][f"{model} | {c} | python"]["cpu"]["median_ms"]
                lines.append(f"- {model}, {c}: {py / v['cpu']['median_ms']:.1f}x")
        worst = max(v["cpu"]["p99_ms"] for k, v in r["per_step"].items()
                    if k.endswith("| kernel"))
        lines.append(f"\nWorst p99 of the kernel over these cases: {worst:.3f} ms (goal <= 1 ms).")
    if "ekf_per_step" in r:
        e = r["ekf_per_step"]
        lines += ["", f"## Per step: certifying from the EKF's estimate (plant {e['plant']})",
                  "", f"Measured {e['date']} (load {e['load_at_start'][0]:.1f} at start, "
                  f"{e['load_at_end'][0]:.1f} at end), apart from the rest of this file. "
                  "The identified model with its uncertainty, on its plant's noisy "
                  "sensors: from the raw measurement (3 sensor std) against from the EKF's "
                  "estimate (3 of its error std, `estimator=\"ekf\"`), kernel certificate, "
                  "same run. 'total' = the EKF's update + `filter_batch`.", "",
                  "| shield | proposals | filter_batch median / p99 ms | EKF update median / "
                  "p99 ms | total median / p99 / max ms | interventions | violations | peak "
                  "deg | safe RMSE deg |", "|---|---|---|---|---|---|---|---|---|"]
        for k, v in e["rows"].items():
            sname, c = k.split(" | ")
            f, t, u = v["filter_cpu"], v["total_cpu"], v["estimator_cpu"]
            us = "-" if u is None else f"{u['median_ms']:.3f} / {u['p99_ms']:.3f}"
            lines.append(f"| {sname} | {c} | {f['median_ms']:.3f} / {f['p99_ms']:.3f} | {us} "
                         f"| {t['median_ms']:.3f} / {t['p99_ms']:.3f} / {t['max_ms']:.3f} | "
                         f"{v['intervention_rate']:.3f} | {v['violation_rate']:.3f} | "
                         f"{v['max_abs_theta_deg']:.2f} | {v['rmse_safe_deg']:.2f} |")
        worst = max(v["total_cpu"]["p99_ms"] for k, v in e["rows"].items()
                    if k.startswith("identified + EKF"))
        lines.append(f"\nWorst p99 of the EKF shield's step (update + certificate): "
                     f"{worst:.3f} ms (goal <= 1 ms). Building: "
                     + ", ".join(f"{k} {v:.1f} s" for k, v in e["build_s"].items()) + ".")
    if "ekf_rows" in r:
        e = r["ekf_rows"]
        lines += ["", f"## Batched: the EKF's update over N rows (plant {e['plant']})", "",
                  f"Measured {e['date']} (load {e['load_at_start'][0]:.1f} at start, "
                  f"{e['load_at_end'][0]:.1f} at end; `--only ekf-rows`), {e['steps']} steps "
                  "of random commands. `StateEstimator`'s filter step (all rows in one "
                  "compiled call; one row: that row's own call) against the per-row loop "
                  "it replaced (`KalmanEstimator.estimate` row by row), on the same arguments (the "
                  "update's bookkeeping, the same in both, is in neither time), and against "
                  "`BatchedAero2Env.step` of the same rows, the peer every training step "
                  "pays; rows restarted where their episode ends, as in training; the two "
                  "filters take turns going first. Thread CPU ms.", "",
                  "| rows | filter step, batched median / p99 | per-row loop median / p99 | env "
                  "step median | per row / batched | batched / env step | same numbers | "
                  "rows filtering at the end |",
                  "|---:|---|---|---:|---:|---:|---|---:|"]
        for n, v in e["rows"].items():
            b, p, env = v["batched"], v["per row"], v["env step"]
            lines.append(f"| {n} | {b['median_ms']:.3f} / {b['p99_ms']:.3f} | "
                         f"{p['median_ms']:.3f} / {p['p99_ms']:.3f} | {env['median_ms']:.3f} "
                         f"| {v['ratio per row / batched']:.1f}x | "
                         f"{v['ratio batched / env step']:.2f}x | {v['same numbers']} | "
                         f"{v['rows filtering at the end']} |")
        slower = [n for n, v in e["rows"].items() if v["ratio per row / batched"] < 1]
        if slower:  # the compiled call's fixed cost, above the loop's at few rows
            lines += ["", f"The per-row loop is faster at {', '.join(slower)} row(s): the "
                      "compiled call's fixed cost."]
    if "batched_128" in r:
        bt = r["batched_128"]
        lines += ["", "## Batched: filter_batch over 128 rows", "",
                  "| model | certificate | median ms | p99 ms | intervened rows |",
                  "|---|---|---|---|---|"]
        models = sorted({k.split(" | ")[0] for k in bt}, key=lambda s: s != "nominal")
        for model in models:
            for b in ("python", "kernel"):
                v = bt[f"{model} | {b}"]
                lines.append(f"| {model} | {b} | {v['median_ms']:.2f} | {v['p99_ms']:.2f} | "
                             f"{v['intervened_rows']} |")
        for model in models:
            lines.append(f"\n{model}: python / kernel {bt[f'{model} | ratio python / kernel']:.1f}"
                         f"x, same decisions: {bt[f'{model} | same decisions']}")
    if r.get("training"):
        lines += ["", "## Training, nominal shield", "",
                  "After a warm-up run in the same process; each run repeated, interleaved "
                  "with the others; CPU and wall s are medians, ratios the median of the "
                  "per-repeat ratios (each repeat's own unshielded run), with their range.", "",
                  "The last column is the load-robust figure: 1 + the shield's own CPU time "
                  "(`filter_batch`, timed inside the shielded run) / the unshielded run's CPU "
                  "time; whole-run ratios also carry the other jobs' load.", "",
                  "| config | run | steps | repeats | CPU s | wall s | violating steps | "
                  "CPU ratio (range) | wall ratio (range) | 1 + shield CPU / unshielded CPU |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for config, t in r["training"].items():
            for k in ("unshielded", "shielded, kernel", "shielded, python"):
                v = t[k]
                if k == "unshielded":
                    ratio = wratio = own = "1"
                else:
                    rc, rw = t[f"ratios_cpu {k}"], t[f"ratios_wall {k}"]
                    ro = t.get(f"ratios_own {k}", [float("nan")])
                    ratio = f"{t[f'ratio_cpu {k}']:.2f}x ({min(rc):.2f}-{max(rc):.2f})"
                    wratio = f"{t[f'ratio_wall {k}']:.2f}x ({min(rw):.2f}-{max(rw):.2f})"
                    own = f"{np.median(ro):.2f}x ({min(ro):.2f}-{max(ro):.2f})"
                lines.append(f"| {config} | {k} | {v['steps']} | {len(v['cpu_s'])} | "
                             f"{np.median(v['cpu_s']):.2f} | {np.median(v['wall_s']):.2f} | "
                             f"{v['violating_steps']} | {ratio} | {wratio} | {own} |")
        lines.append("\nGoal: shielded / unshielded <= 1.3x, same config.")
    if "nominal_build_s" in r:
        lines.append(f"\nBuilding the nominal filter: {r['nominal_build_s']:.2f} s wall with the "
                     f"kernel (first in the process: trace, and compile if not cached), "
                     f"{r['nominal_build_python_s']:.2f} s on the float path; later builds of "
                     "the same model in a process reuse the trace and the library.")
    if r.get("identified"):
        lines.append(f"\nIdentified model {r['identified']!r}: horizon "
                     f"{r['identified_horizon']} steps, delay {r['identified_delay_steps']}; "
                     f"building its set-certificate filter took {r['identified_build_s']:.1f} s "
                     "wall (once).")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--identified", help="physafe identify --plant ... output directory")
    parser.add_argument("--fast-steps", type=int, default=8192,
                        help="training steps of the fast config (128 envs x 16 per update)")
    parser.add_argument("--naive-steps", type=int, default=6144,
                        help="training steps of the paper's naive config (2,048 per update)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="repeats of each training run (interleaved; median ratio)")
    parser.add_argument("--only", choices=("filters", "ekf", "ekf-rows", "training"),
                        help="rerun one part into an existing shield.json")
    args = parser.parse_args()
    configs = [("fast", args.fast_steps, 2048), ("naive", args.naive_steps, 2048)]
    run(args.out, args.identified, [c for c in configs if c[1] > 0], args.only,
        args.repeats)


if __name__ == "__main__":
    main()
