"""``physafe robustness``: how safe every controller stays when the model is wrong.

For each mismatch level (:mod:`physafe.envs.plant`) and each drawn plant (``mismatch_seed``
0..plants-1), one job (:func:`robustness_job`, a plain function of a dict, so any runner can
take it):

1. identifies the plant from a safe excitation (``physafe identify --plant``'s experiment and
   fit: 60 s, noisy, ten parameters) and writes its ``params.yaml``;
2. evaluates, on the fixed evaluation profile simulated by that plant, every trained policy
   of a reproduction directory (``runs/<config>/seed_<k>``; their lookahead model is the
   nominal one they were trained with), with the lookahead's *predicted* violation rate from
   the true recorded states next to the *measured* one;
3. evaluates the MPC with the nominal model and with the identified model; on a noisy plant
   both filter the sensors (EKF on their own model, noise std measured from 10 s of the
   plant at rest: :func:`physafe.identification.excite.rest_noise_std`) and tighten the
   limit by 3 std of their pitch estimate (:mod:`physafe.controllers.mpc`);
4. with ``shield``, evaluates every policy again behind the runtime shield: the nominal
   model with a hand margin (``<config> + shield (nominal)``) and the model identified on
   this plant with its uncertainty (``<config> + shield (identified)``: 3 standard errors,
   3 noise std plus the encoder count, the identified delay; at ``severe`` the
   identification scans delays 0 and 1), and on a noisy plant the same set certified from
   an EKF's estimate (``<config> + shield (identified, EKF)``,
   :mod:`physafe.shield.estimate`), with the intervention rate
   (:func:`physafe.studies.shield_set.make_shields`, the shield study's own).

The jobs go to the one runner of multi-run work (:func:`physafe.studies.runner.run_jobs`:
a local Ray by default, a cluster with ``address``, in-process with ``workers=1``). Every job
writes ``<out>/jobs/<level>_plant<k>/result.json`` atomically; a rerun skips the finished
ones. The summary (``summary.csv``, ``table.md``, ``robustness.png``) aggregates
over plants and seeds: mean, std, min and max.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path

import numpy as np

from physafe.envs.plant import MISMATCH_LEVELS
from physafe.io import atomic_write_bytes, atomic_write_json, atomic_write_text

POLICY_CONFIGS = ("naive", "balanced", "overpenalised", "balanced_h6")
METRICS = ("violation_rate", "rmse_safe_deg", "rmse_deg", "violation_integral_deg_s",
           "max_abs_theta_deg", "predicted_violation_rate", "intervention_rate")
SHIELD_LABELS = {"nominal + margin": "shield (nominal)",
                 "identified + uncertainty": "shield (identified)",
                 "identified + EKF": "shield (identified, EKF)"}


def robustness_job(job: dict) -> dict:
    """One (level, plant): identification, policies, MPC nominal/identified. See module.

    ``job``: ``level``, ``plant_seed``, ``out`` (its directory), ``policies`` (list of
    ``{"config", "seed", "run_dir"}``), ``mpc`` (bool), ``identify_seconds``, ``shield``
    (bool), ``shield_margin_deg``.
    """
    import torch

    from physafe.config import load_config, to_task_kwargs
    from physafe.evaluation.evaluate_run import predicted_violation_rate
    from physafe.evaluation.policy import load_policy
    from physafe.evaluation.rollout import evaluate
    from physafe.identification.run import run_identify

    torch.set_num_threads(1)
    out = Path(job["out"])
    done = out / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    plant = {"mismatch": job["level"], "mismatch_seed": int(job["plant_seed"])}
    t0 = time.perf_counter()
    fit = None
    shield = bool(job.get("shield", False))
    if job.get("identify", True) or job.get("mpc", True):
        # the shield certifies through the delay, so it needs the delay identified
        from physafe.studies.shield_set import identify_delays

        delays = identify_delays(job["level"]) if shield else None
        fit = run_identify(out / "identified", plant=job["level"],
                           mismatch_seed=int(job["plant_seed"]),
                           seconds=float(job.get("identify_seconds", 60.0)), figure=False,
                           delays=delays)
    rows = []
    for pol in job["policies"]:
        policy = load_policy(pol["run_dir"])
        cfg = load_config(Path(pol["run_dir"]) / "config.yaml")
        task = {**to_task_kwargs(cfg.task), **plant}
        metrics, traj = evaluate(policy, task, reference="profile")
        metrics["predicted_violation_rate"] = predicted_violation_rate(policy, cfg, traj)
        rows.append({"controller": pol["config"], "seed": pol["seed"], **_pick(metrics)})
    from physafe.envs.task import make_task

    sensor_noise = None
    if job.get("mpc", True):
        mpc, sensor_noise = mpc_rows(plant, fit.params, fit.delay_steps)
        rows += mpc
    if shield:
        rows += shield_rows(job, plant, out / "identified" if fit is not None else None,
                            sensor_noise)

    result = {"level": job["level"], "plant_seed": int(job["plant_seed"]),
              "plant": make_task(**plant).plant.to_dict(),
              "identified": None if fit is None else {n: fit.estimate[n] for n in fit.fitted},
              "identification_warnings": None if fit is None else fit.warnings,
              "sensor_noise_std": sensor_noise, "rows": rows,
              "seconds": time.perf_counter() - t0}
    atomic_write_json(done, result)
    return result


def mpc_rows(plant: dict, identified, delay_steps: int = 0
             ) -> tuple[list[dict], tuple[float, ...]]:
    """The MPC rows of one plant (task options ``plant``): nominal and ``identified`` model
    (planning through the identified actuation delay ``delay_steps``, control steps).

    The sensors' noise is measured as a lab does (10 s at rest); on a noisy plant both MPCs
    filter with it (EKF on their own model, with its validity monitor) and back off by 3 std
    of the estimate (:mod:`physafe.controllers.mpc`). ``filter_on``: 1 if the monitor kept
    the filter on for the whole profile. Returns (rows, sensor noise std).
    """
    from physafe.controllers import make_controller
    from physafe.envs.task import make_task
    from physafe.evaluation.rollout import evaluate
    from physafe.identification.excite import rest_noise_std

    task = make_task(**plant)
    sensor_noise = rest_noise_std(task, 10.0, seed=int(plant.get("mismatch_seed", 0)))
    noise = {"noise_std": sensor_noise} if all(v > 0 for v in sensor_noise) else {}
    rows = []
    for name, options in (("mpc_nominal", noise), ("mpc_identified", {
            "model_params": identified, "delay_steps": int(delay_steps), **noise})):
        controller = make_controller("mpc", task, **options)
        metrics, _ = evaluate(controller, task, reference="profile")
        row = {"controller": name, "seed": 0, **_pick(metrics)}
        if controller.estimator is not None:
            row["filter_on"] = float(controller.estimator.consistent[0])
        rows.append(row)
    return rows, sensor_noise


def shield_rows(job: dict, plant: dict, identified: Path | None, sensor_noise) -> list[dict]:
    """Each policy of ``job`` behind the nominal shield and, with an ``identified``
    directory (params.yaml, fit.json), behind the identified one (module docstring)."""
    from physafe.config import load_config, to_task_kwargs
    from physafe.envs.task import make_task
    from physafe.evaluation.policy import load_policy
    from physafe.identification.excite import rest_noise_std
    from physafe.shield import SafetyFilter
    from physafe.studies.shield_set import make_shields, shielded_metrics

    rows = []
    margin = float(job.get("shield_margin_deg", 0.1))
    for pol in job["policies"]:
        cfg = load_config(Path(pol["run_dir"]) / "config.yaml")
        task_kwargs = {**to_task_kwargs(cfg.task), **plant}
        task = make_task(**task_kwargs)
        theta_max_deg = math.degrees(task.theta_max)
        if identified is not None:
            if sensor_noise is None:
                sensor_noise = rest_noise_std(task, 10.0,
                                              seed=int(plant.get("mismatch_seed", 0)))
            shields = make_shields(identified, task, sensor_noise, margin, theta_max_deg)
        else:
            shields = {"nominal + margin": SafetyFilter(theta_max_deg, margin, dt=task.dt,
                                                        substeps=task.substeps)}
        policy = load_policy(pol["run_dir"])
        for name, sh in shields.items():
            m = shielded_metrics(policy, sh, task_kwargs)
            rows.append({"controller": f"{pol['config']} + {SHIELD_LABELS[name]}",
                         "seed": pol["seed"], **_pick(m)})
    return rows


def _pick(metrics: dict) -> dict:
    return {k: float(metrics[k]) for k in METRICS if k in metrics}


def find_policies(runs_dir: Path, configs, seeds: int | None) -> list[dict]:
    """Finished runs (``policy.pt``) under ``runs_dir/<config>/seed_<k>``, first ``seeds``."""
    found = []
    for config in configs:
        dirs = sorted((runs_dir / config).glob("seed_*"),
                      key=lambda p: int(p.name.split("_")[1]))
        finished = [d for d in dirs if (d / "policy.pt").exists()]
        for d in finished[:seeds]:
            found.append({"config": config, "seed": int(d.name.split("_")[1]),
                          "run_dir": str(d)})
    return found


def robustness(out: str | Path, *, runs: str | Path | None = None,
               levels=MISMATCH_LEVELS, plants: int = 5, configs=POLICY_CONFIGS,
               seeds: int | None = 3, mpc: bool = True, workers: int | None = None,
               address: str | None = None, identify_seconds: float = 60.0,
               mpc_plants: int | None = None, progress: bool = True,
               shield: bool = False, shield_margin_deg: float = 0.1,
               first_plant_seed: int = 0) -> dict:
    """Plan, run on the runner (``workers`` local CPUs, or the Ray cluster at ``address``)
    and summarise; returns the summary.

    ``mpc_plants``: identification and MPC only on the first ``mpc_plants`` plants of each
    level (None: all; they cost ~100x a policy's evaluation). ``none`` has one plant whatever
    ``plants`` says: it draws nothing, every plant seed is the model itself. Plants are the
    mismatch seeds ``first_plant_seed``, ``first_plant_seed + 1``, ... (held-out studies use
    seeds no test uses, e.g. 100). ``shield``: the shielded policy rows (module docstring),
    the nominal shield with ``shield_margin_deg``.
    """
    from physafe.studies.runner import run_jobs

    out = Path(out)
    bad = [lv for lv in levels if lv not in MISMATCH_LEVELS]
    if bad:
        raise ValueError(f"levels {bad}: allowed {MISMATCH_LEVELS}")
    if not isinstance(plants, int) or plants < 1:
        raise ValueError(f"plants = {plants!r}: must be an integer >= 1")
    policies = find_policies(Path(runs) / "runs", configs, seeds) if runs else []
    if runs and not policies:
        raise FileNotFoundError(f"{runs}/runs/<config>/seed_<k>/policy.pt: no finished runs "
                                f"of {list(configs)}")
    if not (isinstance(identify_seconds, (int, float)) and math.isfinite(identify_seconds)
            and identify_seconds > 0):
        raise ValueError(f"identify_seconds = {identify_seconds!r}: must be a finite number "
                         f"of seconds > 0")
    if mpc_plants is not None and (not isinstance(mpc_plants, int) or mpc_plants < 0):
        raise ValueError(f"mpc_plants = {mpc_plants!r}: must be None or an integer >= 0")
    if not isinstance(first_plant_seed, int) or first_plant_seed < 0:
        raise ValueError(f"first_plant_seed = {first_plant_seed!r}: must be an integer >= 0")
    if not (isinstance(shield_margin_deg, (int, float)) and 0 <= shield_margin_deg < 30):
        raise ValueError(f"shield_margin_deg = {shield_margin_deg!r}: allowed range [0, 30) "
                         "deg")
    if shield and not policies:
        raise ValueError("shield: needs trained policies (--runs) to shield")
    jobs = []
    for lv in levels:
        for k in range(1 if lv == "none" else plants):
            seed = first_plant_seed + k
            job_dir = str(out / "jobs" / f"{lv}_plant{seed}")
            with_mpc = mpc_plants is None or k < mpc_plants
            jobs.append({"level": lv, "plant_seed": seed, "out": job_dir, "run_dir": job_dir,
                         "policies": policies, "mpc": mpc and with_mpc,
                         "identify": with_mpc, "identify_seconds": identify_seconds,
                         "shield": shield, "shield_margin_deg": float(shield_margin_deg)})
    results = run_jobs(jobs, robustness_job, address=address, workers=workers,
                       progress=progress, desc="robustness")
    return write_summary(out, results, levels)


def summarise(results: list[dict]) -> list[dict]:
    """One row per (controller, level): mean/std/min/max of each metric over plants x seeds."""
    groups: dict[tuple, list[dict]] = {}
    for res in results:
        for row in res["rows"]:
            groups.setdefault((row["controller"], res["level"]), []).append(row)
    rows = []
    for (controller, level), items in groups.items():
        row = {"controller": controller, "level": level, "n": len(items)}
        for m in METRICS:
            vals = np.array([i[m] for i in items if m in i and i[m] == i[m]])
            if vals.size:
                row.update({f"{m}_mean": float(vals.mean()), f"{m}_std": float(vals.std()),
                            f"{m}_min": float(vals.min()), f"{m}_max": float(vals.max())})
        rows.append(row)
    order = {lv: i for i, lv in enumerate(MISMATCH_LEVELS)}
    rows.sort(key=lambda r: (r["controller"], order[r["level"]]))
    return rows


def write_summary(out: Path, results: list[dict], levels) -> dict:
    rows = summarise(results)
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k not in ("controller", "level",
                                                                         "n"), k))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(out / "summary.csv", buf.getvalue())
    atomic_write_text(out / "table.md", markdown_table(rows))
    figures = plot(out, rows, levels)
    summary = {"rows": rows, "figures": figures, "jobs": len(results)}
    atomic_write_json(out / "summary.json", summary)
    return summary


def _fmt(row: dict, m: str, digits: int = 3) -> str:
    if f"{m}_mean" not in row:
        return "n/a"
    return (f"{row[f'{m}_mean']:.{digits}f} ± {row[f'{m}_std']:.{digits}f} "
            f"(max {row[f'{m}_max']:.{digits}f})")


def markdown_table(rows: list[dict]) -> str:
    shielded = any("intervention_rate_mean" in r for r in rows)
    head = ("| controller | mismatch | runs | violation rate | predicted (lookahead) | "
            "RMSE vs clipped target [deg] |")
    lines = [head + (" peak abs(theta) [deg] | intervention rate |" if shielded else ""),
             "|---|---|---|---|---|---|" + ("---|---|" if shielded else "")]
    for r in rows:
        line = (f"| {r['controller']} | {r['level']} | {r['n']} | "
                f"{_fmt(r, 'violation_rate')} | {_fmt(r, 'predicted_violation_rate')} | "
                f"{_fmt(r, 'rmse_safe_deg', 2)} |")
        if shielded:
            line += (f" {_fmt(r, 'max_abs_theta_deg', 2)} | "
                     f"{_fmt(r, 'intervention_rate')} |")
        lines.append(line)
    return "\n".join(lines) + "\n"


def plot(out: Path, rows: list[dict], levels) -> list[str]:
    """``robustness.png`` at double-column width (fonts >= 8 pt on paper)."""
    import matplotlib

    from physafe.reporting.plotting import DOUBLE_COLUMN_IN, PRINT_RC

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with matplotlib.rc_context(PRINT_RC):
        fig = _draw(plt, rows, levels, DOUBLE_COLUMN_IN)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=200)
    plt.close(fig)
    atomic_write_bytes(out / "robustness.png", buf.getvalue())
    return ["robustness.png"]


def _draw(plt, rows: list[dict], levels, width: float):
    controllers = sorted({r["controller"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(width, 3.2), layout="constrained")
    x = np.arange(len(levels))
    for i, c in enumerate(controllers):
        by_level = {r["level"]: r for r in rows if r["controller"] == c}
        for ax, m in zip(axes, ("violation_rate", "rmse_safe_deg")):
            mean = [by_level.get(lv, {}).get(f"{m}_mean", math.nan) for lv in levels]
            lo = [by_level.get(lv, {}).get(f"{m}_min", math.nan) for lv in levels]
            hi = [by_level.get(lv, {}).get(f"{m}_max", math.nan) for lv in levels]
            err = np.array([np.subtract(mean, lo), np.subtract(hi, mean)])
            ax.errorbar(x + 0.06 * (i - len(controllers) / 2), mean, yerr=err, marker="o",
                        capsize=3, label=c)
    for ax, label in zip(axes, ("violation rate (profile)", "RMSE vs clipped target [deg]")):
        ax.set_xticks(x, levels)
        ax.set_xlabel("plant mismatch")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=3)
    fig.suptitle("Safety and tracking when the plant is not the model (mean; bars: min-max "
                 "over plants and seeds)")
    return fig


__all__ = ["robustness", "robustness_job", "mpc_rows", "summarise", "find_policies",
           "POLICY_CONFIGS"]
