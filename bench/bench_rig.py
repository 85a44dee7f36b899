"""Loop timing on a SimulatedRig at real time: the deploy loop vs a bare sleep-paced loop.

Both in the same run, one after the other, each for ``--seconds`` of wall time:

* ``deploy``: ``physafe deploy TARGET --shield`` on ``sim:LEVEL:SEED`` (speed-up 1, the rig
  process keeps the clock): read, EKF, policy (or controller), shield, write, log;
* ``sleep``: the peer, a loop that sleeps to the next 0.1 s tick (``time.sleep``) and does
  nothing else: the pacing a loop gets from the OS alone.

Reported per loop: period jitter (|period - 100 ms|) p50/p99/max, compute per period
(read return -> write done; the peer has none) p50/p99/max, deadline misses; and the ratio
of the p99 jitters. Writes bench/results/rig.{json,md}.

    python bench/bench_rig.py --target RUN_DIR_OR_lqi --seconds 60 [--peer-seconds 60]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from physafe.dynamics import Aero2Params


def sleep_loop(seconds: float, period: float = 0.1) -> dict:
    n = round(seconds / period)
    start = time.perf_counter()
    stamps = []
    for k in range(1, n + 1):
        delay = start + k * period - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        stamps.append(time.perf_counter())
    p = np.diff(stamps) * 1e3
    j = np.abs(p - period * 1e3)
    return {"periods": int(p.size), "period_jitter_ms_p50": float(np.median(j)),
            "period_jitter_ms_p99": float(np.percentile(j, 99)),
            "period_jitter_ms_max": float(j.max()), "compute_ms_p99": 0.0,
            "deadline_misses": 0}


# The shared machine stalls processes for up to ~0.65 s under load: the simulated amplifier's
# watchdog gets 20 periods here (2 on an idle machine / the default) so that a stall does
# not end a study; every stall still shows in the timing columns.
RIG = {"max_voltage": 24.0, "watchdog_periods": 20}
FAULT_KINDS = ("nan", "spike", "stale", "dropout", "freeze", "disconnect")


def fault_study(out: Path, seed: int = 903, speedup: float = 2.0) -> list[dict]:
    """Each injected fault at t = 5 s on sim:moderate:SEED: stop reason, stop delay in
    periods, the log readable by identify."""
    from physafe.identification.data import read_csv
    from physafe.rig.deploy import deploy

    rows = []
    for kind in FAULT_KINDS:
        d = out / f"fault_{kind}"
        res = deploy("lqi", f"sim:moderate:{seed}:{speedup:g}", d, reference="steps",
                     seconds=10, rig_options={**RIG, "faults": f"{kind}@5"},
                     max_missed=None, max_lag_periods=None)  # stalls: not this table's
        try:
            exps = read_csv(d / "log.csv")
            last_t = float(len(exps[0].theta) - 1) * exps[0].dt
            intact = f"yes ({exps[0].samples} samples)"
        except ValueError as exc:
            last_t, intact = float("nan"), f"NO: {exc}"
        # the run starts after 10 preflight samples (1 s of rig time): the fault at rig
        # time 5 s is step ~40; the stop is the period that read the faulty sample
        rows.append({"fault": kind, "stop": res["stop"]["reason"],
                     "steps_done": res["steps"], "last_logged_t": last_t, "log": intact,
                     "detail": res["stop"]["detail"][:90]})
    return rows


def deploy_study(out: Path, runs: dict, levels=("moderate", "severe"), seed=901,
                 speedup: float = 2.0) -> list[dict]:
    """Per plant: a 60 s LQI deployment log (shield, nominal model) -> identify -> each
    policy on the profile with the shield on the identified model (and, for comparison,
    the nominal one) and the identified-model MPC."""
    from physafe.cli import main as cli
    from physafe.rig.deploy import deploy

    rows = []
    for level in levels:
        spec = f"sim:{level}:{seed}:{speedup:g}" if speedup else f"lockstep:{level}:{seed}"
        rig_options = RIG if speedup else {}
        base = out / f"{level}"
        deploy("lqi", spec, base / "ident_log", reference="steps", seconds=60, shield=True,
               rig_options=rig_options, max_missed=None)
        t0 = time.perf_counter()
        # a lab does not know its rig's delay: scan 0 and 1 control steps (severe has one)
        cli(["identify", "--data", str(base / "ident_log" / "log.csv"), "--delays", "0,1",
             "--out", str(base / "id")])
        ident_s = time.perf_counter() - t0
        params = str(base / "id" / "params.yaml")
        for name, run in [*runs.items(), ("mpc", "mpc")]:
            for model in ("identified",):
                if name == "mpc" and model == "nominal":
                    continue
                # every target behind the same shield: the identified model + uncertainty
                kw = {"shield_model": params if model == "identified" else None,
                      **({"model_params": params} if name == "mpc" else {})}
                res = deploy(run, spec, base / f"{name}_{model}", reference="profile",
                             shield=True, rig_options=rig_options,
                             max_missed=None, **kw)
                rows.append({"plant": f"{level}:{seed}", "target": name,
                             "shield_model": model, "identify_s": ident_s,
                             **{k: res.get(k) for k in (
                                 "rmse_safe_deg", "violation_rate", "max_exceedance_deg",
                                 "max_abs_theta_deg", "shield_intervention_rate")},
                             "stop": res["stop"]["reason"],
                             "compute_ms_p99": res["loop"]["compute_ms_p99"]})
    return rows


def finetune_study(out: Path, run: str, level: str = "moderate", seed: int = 901,
                   minutes: float = 10.0, speedup: float = 2.0, every: int = 2,
                   model_params: str | None = None,
                   shield_estimator: str | None = None) -> list[dict]:
    """rig-finetune ``run`` on sim:LEVEL:SEED, then every ``every``-th snapshot evaluated
    offline on the same plant (profile, shield on the run's latest identified model, from
    its EKF with ``shield_estimator``) against the MPC on the final identified model; the
    model's error against the true plant."""
    import csv

    from physafe.controllers import make_controller
    from physafe.envs.task import make_task
    from physafe.evaluation.evaluate_run import evaluate_target
    from physafe.evaluation.rollout import evaluate
    from physafe.identification.excite import rest_noise_std
    from physafe.identification.fit import identifiable_values
    from physafe.identification.params_io import load_delay_steps, load_params_yaml
    from physafe.rig.online import rig_finetune

    ft = out / "finetune"
    spec = f"sim:{level}:{seed}:{speedup:g}" if speedup else f"lockstep:{level}:{seed}"
    timing = ft / "study_wall.json"
    if timing.exists() and (ft / "summary.json").exists():  # evaluate a finished run again
        summ = json.loads((ft / "summary.json").read_text())
        wall = json.loads(timing.read_text())["wall_s"]
    else:
        t0 = time.perf_counter()
        summ = rig_finetune(run, spec, ft, minutes=minutes,
                            rig_options=RIG if speedup else {}, episode_seconds=20.0,
                            reidentify_every=2, model_params=model_params,
                            shield_estimator=shield_estimator)
        wall = time.perf_counter() - t0
        timing.write_text(json.dumps({"wall_s": wall}))
    plant = {"mismatch": level, "mismatch_seed": seed}
    updates = sorted((ft / "models").glob("update_*/params.yaml"))
    final_model = str(updates[-1]) if updates else model_params
    # the reference: the MPC on the final identified model with its EKF and back-off (the
    # sensors' noise measured as a lab does: 10 s at rest), through the identified delay
    task = make_task(**plant)
    noise = rest_noise_std(task, 10.0, seed=seed)
    options = {"noise_std": noise} if all(v > 0 for v in noise) else {}
    if final_model is not None:
        options.update(model_params=load_params_yaml(final_model),
                       delay_steps=load_delay_steps(final_model))
    mpc, _ = evaluate(make_controller("mpc", task, **options), plant, reference="profile")
    progress = list(csv.DictReader((ft / "progress.csv").open()))
    rows = []
    truth = make_task(**plant).plant.params
    mrows = list(csv.DictReader((ft / "models.csv").open())) if updates else []
    for prog in progress:
        ep = int(prog["episode"])
        if ep % every and ep != len(progress):
            continue
        snap = ft / "snapshots" / f"ep_{ep:04d}"
        shield_model = model_params  # the shield the run had then: the model with its fit
        done = [m for m in mrows if int(m["episode"]) <= ep]
        if done:
            shield_model = str(ft / "models" / f"update_{int(done[-1]['update']):04d}"
                               / "params.yaml")
        shield = {} if shield_model is None else {"model": shield_model}
        if shield_estimator is not None:
            shield["estimator"] = shield_estimator
        res = evaluate_target(str(snap), out=out / f"eval_{ep:04d}", plant=plant,
                              shield=shield)
        row = {"episode": ep, "rig_minutes": float(prog["rig_seconds"]) / 60,
               "rmse_safe_deg": res["rmse_safe_deg"],
               "ratio_to_mpc": res["rmse_safe_deg"] / mpc["rmse_safe_deg"],
               "violation_rate_eval": res["violation_rate"],
               "episode_violation_rate": float(prog["violation_rate"]),
               "update_s": float(prog["update_seconds"])}
        if done:
            m = done[-1]
            true = identifiable_values(truth, Aero2Params().Jp, Aero2Params().Dt)
            errs = {n: 100 * (float(m[n]) / true[n] - 1) for n in ("Kpp", "Dp", "Ksp", "K",
                                                                     "tau") if n in m}
            row["model_err_max_pct"] = max(abs(v) for v in errs.values())
            row["identify_s"] = float(m["identify_seconds"])
            row["model_update_s"] = float(m["model_update_seconds"])
        rows.append(row)
    rows.append({"episode": "mpc (final identified model, EKF)", "rig_minutes": float("nan"),
                 "rmse_safe_deg": mpc["rmse_safe_deg"], "ratio_to_mpc": 1.0,
                 "violation_rate_eval": mpc["violation_rate"],
                 "episode_violation_rate": float("nan"), "update_s": float("nan")})
    for r in rows:
        for k in ("model_err_max_pct", "identify_s", "model_update_s"):
            r.setdefault(k, float("nan"))
    rows[0]["wall_s"] = wall
    rows[0]["violating_samples_whole_run"] = summ["violating_samples"]
    rows[0]["stop"] = summ["stop"]
    for r in rows[1:]:
        r.update(wall_s=float("nan"), violating_samples_whole_run="", stop="")
    return rows


def _portable(arg: str) -> str:
    """A command-line argument without this machine's directories: an absolute path
    (alone or after ``NAME=``) becomes ``DIR/<its last part>``."""
    head, sep, tail = arg.rpartition("=")
    value = tail if sep else arg
    if os.path.isabs(value):
        value = f"DIR/{Path(value).name}"
    return f"{head}{sep}{value}"


def study_markdown(name: str, rows: list[dict], command: str, load: float) -> str:
    """The table of a --what study, headed by the command that made it."""
    keys = list(rows[0])
    md = [f"# {name} (bench/bench_rig.py)", "", f"Command: `{command}`. Load average at the "
          f"end: {load:.2f} (2 cores). A `lockstep:` rig (speed-up 0) steps the plant per "
          "command, so its numbers do not depend on the machine's load; `sim:` rigs run "
          "against a clock.", "",
          "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    md += ["| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k])
                             for k in keys) + " |" for r in rows]
    return "\n".join(md) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--what", default="timing",
                    choices=("timing", "faults", "deploy", "finetune"))
    ap.add_argument("--minutes", type=float, default=10.0, help="--what finetune: rig time")
    ap.add_argument("--model-params", help="--what finetune: the starting model")
    ap.add_argument("--levels", nargs="+", default=["moderate", "severe"],
                    help="--what deploy: the levels; --what finetune: the first is the plant's")
    ap.add_argument("--plant-seed", type=int, default=901, help="--what finetune: the plant")
    ap.add_argument("--shield-estimator", choices=("ekf",),
                    help="--what finetune: the shield certifies from the loop's EKF")
    ap.add_argument("--name", default=None,
                    help="results file name (default rig_<what>): OUT/NAME.md and .json")
    ap.add_argument("--speedup", type=float, default=2.0,
                    help="SimulatedRig speed-up; 0: the lockstep rig (no clock)")
    ap.add_argument("--runs", nargs="*", default=[], metavar="NAME=DIR",
                    help="policies for --what deploy")
    ap.add_argument("--work", default=None, help="directory for the study's runs")
    ap.add_argument("--target", default="lqi")
    ap.add_argument("--rig", default="sim:moderate:101")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--shield-model", default=None,
                    help="timing: the shield's model (an identified params.yaml; default "
                         "nominal)")
    ap.add_argument("--peer-seconds", type=float, default=None,
                    help="length of the sleep-loop peer, s (default: --seconds)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args()
    import torch

    from physafe.io import atomic_write_json, atomic_write_text
    from physafe.rig.deploy import deploy

    torch.set_num_threads(1)
    if args.what != "timing":
        work = Path(args.work or tempfile.mkdtemp())
        if args.what == "faults":
            rows = fault_study(work)
        elif args.what == "finetune":
            rows = finetune_study(work, args.target, args.levels[0], args.plant_seed,
                                  minutes=args.minutes, model_params=args.model_params,
                                  speedup=args.speedup,
                                  shield_estimator=args.shield_estimator)
        else:
            rows = deploy_study(work, dict(r.split("=", 1) for r in args.runs),
                                levels=tuple(args.levels), speedup=args.speedup)
        name = args.name or f"rig_{args.what}"
        command = "python bench/bench_rig.py " + " ".join(_portable(a) for a in sys.argv[1:])
        atomic_write_json(Path(args.out) / f"{name}.json", {
            "rows": rows, "command": command, "load_average_at_end": os.getloadavg()})
        md = study_markdown(name, rows, command, os.getloadavg()[0])
        atomic_write_text(Path(args.out) / f"{name}.md", md)
        print(md)
        return
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = deploy(args.target, args.rig, Path(tmp) / "d", reference="steps",
                     seconds=args.seconds, shield=True, shield_model=args.shield_model,
                     model_params=args.model_params if args.target in ("mpc", "lqi")
                     else None, rig_options={**RIG},
                     max_missed=None, max_lag_periods=None)  # measure stalls, go on
        wall = time.perf_counter() - t0
    peer = sleep_loop(args.peer_seconds or args.seconds)
    loop = res["loop"]
    loop["jitter_p50_ms"] = loop.get("period_jitter_ms_p50")
    out = {"target": "run directory" if Path(args.target).exists() else args.target,
           "rig": args.rig, "seconds": args.seconds, "wall_seconds": wall,
           "deploy": loop, "sleep": peer, "stop": res["stop"]["reason"],
           "jitter_p99_ratio_deploy_over_sleep":
               loop["period_jitter_ms_p99"] / max(peer["period_jitter_ms_p99"], 1e-9),
           "machine": platform.processor() or platform.machine(),
           "load_average_at_end": os.getloadavg()}
    path = Path(args.out)
    atomic_write_json(path / "rig.json", out)
    d, s = loop, peer
    md = ["# Rig loop timing (SimulatedRig, real time, 10 Hz)", "",
          f"{args.seconds:g} s of the deploy loop, {peer['periods'] * 0.1:g} s of the sleep "
          f"loop, {args.rig}, target {out['target']}, shield on "
          f"({'identified model' if args.shield_model else 'nominal model'}), stop: "
          f"{out['stop']}. "
          f"Load average at the end: {out['load_average_at_end'][0]:.2f} (2 cores).", "",
          "| loop | periods | jitter p99 [ms] | jitter max [ms] | compute p50 [ms] | "
          "compute p99 [ms] | of which control p50 / p99 [ms] | deadline misses |",
          "|---|---|---|---|---|---|---|---|",
          f"| deploy | {d['periods']} | {d['period_jitter_ms_p99']:.3f} | "
          f"{d['period_jitter_ms_max']:.3f} | {d['compute_ms_p50']:.3f} | "
          f"{d['compute_ms_p99']:.3f} | {d['control_ms_p50']:.3f} / "
          f"{d['control_ms_p99']:.3f} | {d['deadline_misses']} |",
          f"| sleep (peer) | {s['periods']} | {s['period_jitter_ms_p99']:.3f} | "
          f"{s['period_jitter_ms_max']:.3f} | - | - | - | - |", "",
          f"jitter p99 ratio deploy / sleep: {out['jitter_p99_ratio_deploy_over_sleep']:.2f}",
          ""]
    atomic_write_text(path / "rig.md", "\n".join(md))
    print("\n".join(md))
    print(json.dumps(out["deploy"], indent=1))


if __name__ == "__main__":
    main()
