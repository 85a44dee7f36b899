"""Shield study on mismatched plants (issue 20): the nominal shield with a hand margin against
the shield on the model identified on that plant, with its uncertainty.

    python -m physafe.studies.shield_set --out DIR [--levels none mild moderate severe]
        [--plants 10] [--first-seed 100] [--policy RUN_DIR ...]

Per level and plant (``mismatch_seed`` = first-seed, first-seed + 1, ...; no test uses
seeds >= 100): ``physafe identify``'s 60 s experiment on the plant (``--delays 0,1`` at
``severe``, whose plants have a 1-step delay), the sensors' noise from 10 s at rest (as a
lab measures it, :func:`physafe.identification.excite.rest_noise_std`), then on the
evaluation profile, each controller shielded by (a) the nominal model + ``--margin`` deg and
(b) :meth:`SafetyFilter.from_identified` (3 standard errors, 3 noise std + the encoder
count, the identified delay) and, on noisy sensors, (c) the same set certified from an EKF's
estimate (``estimator="ekf"``, :mod:`physafe.shield.estimate`; the fraction of steps whose
true state lay in its box, ``estimate_inside_rate``): violation rate, peak |theta|,
intervention rate, safe-target RMSE; each controller unshielded; and the identified-model
MPC (EKF, back-off) as the RMSE reference.
Controllers: the LQI (designed on the nominal model), uniformly random actions, full thrust
towards the limit (adversarial) and, with ``--policy`` (repeatable), trained policies. Whether
the plant's truth (identifiable values) lies inside the identified ranges is recorded, and
the summary checks the issue's goals per level (:func:`goal_lines`). ``none`` is the model
itself (one plant: it draws nothing).
Writes ``shield_set.json`` and ``shield_set.md`` (atomically; finished plants are kept in
``plants/<level>_<seed>.json`` and skipped when the study is run again).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from physafe.envs.plant import MISMATCH_LEVELS
from physafe.evaluation.rollout import evaluate
from physafe.io import atomic_write_json, atomic_write_text

TASK = {"theta_max_deg": 30.0, "target_max_deg": 40.0}
IDENTIFIED = "identified + uncertainty"
IDENTIFIED_EKF = "identified + EKF"  # the same set, certified from an EKF's estimate
KEEP = ("violation_rate", "max_abs_theta_deg", "rmse_safe_deg")


class FullThrust:
    """Full differential thrust towards +theta_max at every step (adversarial)."""

    def reset(self, num_envs: int) -> None:
        pass

    def act(self, obs, state, window):
        return torch.tensor([[1.0, -1.0]] * state.shape[0], dtype=torch.float64)


def policy_label(run_dir: str | Path) -> str:
    """``policy <config name>`` of a run directory (its config.yaml), else its folder name."""
    run_dir = Path(run_dir)
    path = run_dir / "config.yaml" if run_dir.is_dir() else run_dir.parent / "config.yaml"
    name = run_dir.name if run_dir.is_dir() else run_dir.parent.name
    if path.exists():
        from physafe.config import load_config

        name = load_config(path).name or name
    return f"policy {name}"


def _policies(policy) -> list[str]:
    if policy is None:
        return []
    return [policy] if isinstance(policy, (str, Path)) else list(policy)


def _controllers(policy):
    """(label, controller) pairs: trained policies (``policy``: a run directory or a list of
    them), then the LQI, random and full-thrust actions."""
    from physafe.controllers import make_controller
    from physafe.envs import make_task
    from physafe.evaluation.policy import load_policy
    from physafe.studies.shield_study import RandomActions

    out = [(policy_label(p), load_policy(p)) for p in _policies(policy)]
    labels = [label for label, _ in out]
    if len(set(labels)) != len(labels):
        raise ValueError(f"--policy: two runs share a label {labels}; give runs of different "
                         "configs")
    return out + [("lqi", make_controller("lqi", make_task(**TASK))),
                  ("random", RandomActions()), ("full thrust", FullThrust())]


def make_shields(ident: Path, task, noise, margin_deg: float,
                 theta_max_deg: float = TASK["theta_max_deg"]) -> dict:
    """{name: SafetyFilter}: (a) the nominal model + ``margin_deg``, (b) the model identified
    in ``ident`` (params.yaml, fit.json) with its uncertainty and the sensors' ``noise`` (4,),
    and, on noisy sensors, (c) the same certifying from an EKF's estimate
    (:mod:`physafe.shield.estimate`)."""
    from physafe.shield import SafetyFilter

    shields = {
        "nominal + margin": SafetyFilter(theta_max_deg, margin_deg, dt=task.dt,
                                         substeps=task.substeps),
        IDENTIFIED: SafetyFilter.from_identified(
            Path(ident) / "params.yaml", theta_max_deg=theta_max_deg, noise_std=noise,
            dt=task.dt, substeps=task.substeps)}
    if all(v > 0 for v in noise):  # the EKF weighs each sensor by its noise
        try:
            shields[IDENTIFIED_EKF] = SafetyFilter.from_identified(
                Path(ident) / "params.yaml", theta_max_deg=theta_max_deg, noise_std=noise,
                dt=task.dt, substeps=task.substeps, estimator="ekf")
        except (RuntimeError, ValueError) as exc:  # its rows are then absent, said here
            print(f"{ident}: no EKF shield ({exc})", flush=True)
    return shields


def make_shields_or_refusal(ident: Path, task, noise, margin_deg: float) -> tuple[dict, str]:
    """(shields, refusal): as :func:`make_shields`; where the identified model admits no
    shield (no invariant terminal set even for its centre model: the backup cannot hold the
    bar on that model; or a fit.json the shield refuses, e.g. a parameter the data left
    undetermined), only the nominal one and the refusal's text."""
    try:
        return make_shields(ident, task, noise, margin_deg), ""
    except (RuntimeError, ValueError) as exc:  # ValueError: e.g. an infinite standard error
        from physafe.shield import SafetyFilter

        nominal = SafetyFilter(TASK["theta_max_deg"], margin_deg, dt=task.dt,
                               substeps=task.substeps)
        return {"nominal + margin": nominal}, str(exc)


def shielded_metrics(controller, shield, plant: dict) -> dict:
    """KEEP metrics, intervention and recovery rate of ``controller`` behind ``shield`` on the
    evaluation profile simulated by ``plant`` (task options)."""
    from physafe.shield import ShieldedController

    shielded = ShieldedController(controller, shield)
    m, traj = evaluate(shielded, plant, reference="profile")
    out = {**{k: float(m[k]) for k in KEEP}, "intervention_rate": shielded.intervention_rate,
           "recovery_rate": shielded.report()["shield_recovery_rate"]}
    if shielded.estimator is not None:
        out["estimate_inside_rate"] = estimate_inside_rate(
            np.stack(shielded.estimates, axis=1), traj.state, shield.uncertainty.state_radius)
        out.update(shielded.estimator.report())
    return out


def estimate_inside_rate(estimates: np.ndarray, states: np.ndarray, radius) -> float:
    """Fraction of steps whose true state (N, T, 4) lies in the certified box (4,) around
    the estimate (N, T, 4): the EKF shield's assumption, measured."""
    inside = np.all(np.abs(estimates - states) <= np.asarray(radius), axis=-1)
    return float(inside.mean())


def row_truth_inside(row: dict, se_factor: float = 3.0) -> bool:
    """Whether one fit.json parameter row's plant value (``true``) lies in the range the
    shield certifies: within ``se_factor`` standard errors of the estimate, or, for an
    effect the fit found absent (``at_bound``), in its ``absent_range``."""
    if row.get("at_bound"):
        lo, hi = row["absent_range"]
        return bool(lo <= row["true"] <= hi)
    return bool(abs(row["true"] - row["estimate"]) <= se_factor * row["stderr"])


def truth_inside(fit_json: Path, se_factor: float = 3.0) -> dict:
    """Per fitted parameter: whether the plant's (identifiable) value lies in the range the
    shield certifies (:func:`row_truth_inside`; fit.json's ``true``;
    :func:`physafe.shield.uncertainty.load_fit_uncertainty` reads the same ranges)."""
    rows = json.loads(fit_json.read_text())["parameters"]
    return {r["name"]: row_truth_inside(r, se_factor) for r in rows if "true" in r}


def unshielded_rows(level: str, seed: int, policy) -> list[dict]:
    """Each controller without a shield on the plant (what the shields change)."""
    plant = {**TASK, "mismatch": level, "mismatch_seed": seed}
    rows = []
    for cname, ctrl in _controllers(policy):
        m, _ = evaluate(ctrl, plant, reference="profile")
        rows.append({"level": level, "seed": seed, "controller": cname, "shield": "unshielded",
                     **{k: float(m[k]) for k in KEEP}})
    return rows


def identify_delays(level: str):
    """identify's candidate delays: the ``severe`` plants have a 1-step actuation delay."""
    return (0, 1) if level == "severe" else None


def experiment_peak(out: Path, level: str, seed: int) -> float | None:
    """The identification experiment's peak |theta|, deg (its plant.json), or None."""
    path = out / "identified" / f"{level}_{seed}" / "plant.json"
    return json.loads(path.read_text())["experiment_peak_deg"] if path.exists() else None


def take_earlier(out: Path, earlier: Path) -> list[str]:
    """Write the plants of an earlier study's ``shield_set.json`` that ``out/plants`` lacks
    into it, each marked ``from`` (the file's name), so that the table of ``--from-cache``
    holds them beside the plants measured now. Returns the keys written (level_seed)."""
    earlier = Path(earlier)
    data = json.loads(earlier.read_text())
    if not isinstance(data, dict) or not isinstance(data.get("plants"), list):
        raise ValueError(f"--earlier {earlier}: expected a shield_set.json (a mapping with a "
                         "'plants' list)")
    written = []
    for plant in data["plants"]:
        key = f"{plant['level']}_{plant['seed']}"
        path = out / "plants" / f"{key}.json"
        if not path.exists():
            atomic_write_json(path, {**plant, "from": earlier.name})
            written.append(key)
    return written


def recheck_identification(cached: dict, out: Path, margin_deg: float) -> dict:
    """An earlier study's plant identified again by this code: its thrust law, whether the
    truth lies in the ranges the shield certifies (:func:`truth_inside`), and whether the
    identified shield is the one the earlier rows were measured with (its tube's largest
    theta radius equal to the stored one: the rows are then what this code gives).
    Updates and returns ``cached``."""
    from physafe.envs import make_task
    from physafe.identification.run import run_identify

    level, seed = cached["level"], cached["seed"]
    ident = out / "identified" / f"{level}_{seed}"
    run_identify(ident, plant=level, mismatch_seed=seed, figure=False,
                 delays=identify_delays(level))
    fit_file = json.loads((ident / "fit.json").read_text())
    task = make_task(**TASK, mismatch=level, mismatch_seed=seed)
    shields, refusal = make_shields_or_refusal(ident, task, tuple(cached["sensor_noise_std"]),
                                               margin_deg)
    tube = max(shields[IDENTIFIED].tube_theta_deg) if IDENTIFIED in shields else float("nan")
    stored = cached["tube_theta_deg_max"]
    same = bool(np.isclose(tube, stored, rtol=1e-9, atol=0.0, equal_nan=True)) and \
        bool(refusal) == bool(cached.get("identified_shield_refused"))
    inside = truth_inside(ident / "fit.json")
    cached.update(truth_inside=inside, truth_inside_all=all(inside.values()),
                  thrust=fit_file.get("thrust", "linear"),
                  common_mode_seconds=fit_file.get("common_mode_seconds", 0.0),
                  recheck={"tube_theta_deg_max": tube, "same_shield": same,
                           "refused": refusal})
    return cached


def plant_rows(level: str, seed: int, out: Path, margin_deg: float, policy):
    from physafe.controllers import make_controller
    from physafe.envs import make_task
    from physafe.identification.excite import rest_noise_std
    from physafe.identification.run import run_identify

    ident = out / "identified" / f"{level}_{seed}"
    t0 = time.perf_counter()
    fit = run_identify(ident, plant=level, mismatch_seed=seed, figure=False,
                       delays=identify_delays(level))
    plant = {**TASK, "mismatch": level, "mismatch_seed": seed}
    task = make_task(**plant)
    noise = rest_noise_std(task, 10.0, seed=seed)
    shields, refusal = make_shields_or_refusal(ident, task, noise, margin_deg)
    rows = unshielded_rows(level, seed, policy)
    for cname, ctrl in _controllers(policy):
        for sname, sh in shields.items():
            m = shielded_metrics(ctrl, sh, plant)
            rows.append({"level": level, "seed": seed, "controller": cname, "shield": sname,
                         **m})
            print(f"{level} {seed} {cname} / {sname}: viol {m['violation_rate']:.3f}, peak "
                  f"{m['max_abs_theta_deg']:.2f}, safe RMSE {m['rmse_safe_deg']:.2f}, "
                  f"interventions {m['intervention_rate']:.3f}", flush=True)
    mpc = make_controller("mpc", task, model_params=fit.params, delay_steps=fit.delay_steps,
                          **({"noise_std": noise} if all(v > 0 for v in noise) else {}))
    m, _ = evaluate(mpc, plant, reference="profile")
    rows.append({"level": level, "seed": seed, "controller": "mpc (identified)",
                 "shield": "none", **{k: float(m[k]) for k in KEEP}})
    inside = truth_inside(ident / "fit.json")
    fit_file = json.loads((ident / "fit.json").read_text())
    return {"level": level, "seed": seed, "rows": rows, "truth_inside": inside,
            "thrust": fit_file.get("thrust", "linear"),
            "common_mode_seconds": fit_file.get("common_mode_seconds", 0.0),
            "experiment_peak_deg": experiment_peak(out, level, seed),
            "truth_inside_all": all(inside.values()), "delay_steps": fit.delay_steps,
            "sensor_noise_std": list(noise),
            "identified_shield_refused": refusal,
            "tube_theta_deg_max": max(shields[IDENTIFIED].tube_theta_deg)
            if IDENTIFIED in shields else float("nan"),
            "terminal_covers_noise": shields[IDENTIFIED].terminal_covers_noise
            if IDENTIFIED in shields else False,
            "terminal_covers_set": shields[IDENTIFIED].terminal_covers_set
            if IDENTIFIED in shields else False,
            "terminal_covers_noise_ekf": shields[IDENTIFIED_EKF].terminal_covers_noise
            if IDENTIFIED_EKF in shields else None,
            "seconds": time.perf_counter() - t0}


def goal_lines(plants: list[dict]) -> list[str]:
    """The issue's goals, checked per level on each identified shield (with its
    uncertainty; and certifying from the EKF): zero violations on every plant (none, mild,
    moderate) or on every plant whose truth lies inside the identified set (severe), and each
    shielded policy's safe-target RMSE within 1.1x the identified-model MPC's (mean over the
    level's plants). For the EKF shield also the smallest fraction of steps, over its rows,
    whose true state lay in the box it certified."""
    lines = []
    for shield in (IDENTIFIED, IDENTIFIED_EKF):
        if any(r["shield"] == shield for p in plants for r in p["rows"]):
            lines += _goal_lines(plants, shield)
    return lines


def _goal_lines(plants: list[dict], shield: str) -> list[str]:
    lines = ["", f"Goals ({shield}):", ""]
    for level in dict.fromkeys(p["level"] for p in plants):
        ps = [p for p in plants if p["level"] == level]
        rows = [(p, r) for p in ps for r in p["rows"] if r["shield"] == shield]
        if not rows:
            continue
        violating = sorted({p["seed"] for p, r in rows if r["violation_rate"] > 0})
        inside = [p for p in ps if p["truth_inside_all"]]
        viol_inside = sorted({p["seed"] for p, r in rows if r["violation_rate"] > 0
                              and p["truth_inside_all"]})
        refused = sorted(p["seed"] for p in ps if p.get("identified_shield_refused"))
        text = (f"- {level}: {len(ps)} plants; plants with a violation under any controller: "
                f"{len(violating)} {violating or ''}; truth inside the identified set on "
                f"{len(inside)}/{len(ps)} (violating among those: {len(viol_inside)})")
        if refused:
            text += (f"; no identified shield (no invariant terminal set on the identified "
                     f"model) on {len(refused)} {refused}")
        mpc = {p["seed"]: r["rmse_safe_deg"] for p in ps for r in p["rows"]
               if r["controller"] == "mpc (identified)"}
        for label in dict.fromkeys(r["controller"] for _, r in rows):
            if not label.startswith("policy "):
                continue
            ratio = np.mean([r["rmse_safe_deg"] / mpc[p["seed"]] for p, r in rows
                             if r["controller"] == label])
            verdict = "met" if ratio <= 1.1 else "not met"
            text += f"; {label} shielded RMSE / MPC {ratio:.2f} ({verdict} at 1.1x)"
        inside = [r["estimate_inside_rate"] for _, r in rows if "estimate_inside_rate" in r]
        if inside:
            text += f"; true state inside the certified box around the estimate on at least " \
                    f"{min(inside):.4f} of the steps (every row)"
        key = "terminal_covers_noise_ekf" if shield == IDENTIFIED_EKF else \
            "terminal_covers_noise"
        covers = sum(bool(p.get(key)) for p in ps)
        text += f"; terminal set invariant over the state box on {covers}/{len(ps)}"
        lines.append(text)
    return lines


def add_missing_controllers(cached: dict, out: Path, margin_deg: float, policy) -> bool:
    """Add to a finished plant the rows it lacks, from its stored identification and sensor
    noise (no new experiment): controllers (``--policy`` runs) it has no rows of, and shields
    added since (the EKF shield) for the controllers it has. True if rows were added."""
    from physafe.envs import make_task

    level, seed = cached["level"], cached["seed"]
    have = {(r["controller"], r["shield"]) for r in cached["rows"]}
    names = {c for c, _ in have}
    plant = {**TASK, "mismatch": level, "mismatch_seed": seed}
    task = make_task(**plant)
    ident = out / "identified" / f"{level}_{seed}"
    if not (ident / "params.yaml").exists():  # a plant of an earlier study, not here
        return False
    expected = ["nominal + margin", IDENTIFIED]
    if all(v > 0 for v in cached["sensor_noise_std"]):
        expected.append(IDENTIFIED_EKF)
    controllers = _controllers(policy)
    if "terminal_covers_noise_ekf" in cached and all(
            (c, sname) in have for c, _ in controllers for sname in expected):
        return False  # nothing to add: no shield built
    shields, _ = make_shields_or_refusal(ident, task, tuple(cached["sensor_noise_std"]),
                                         margin_deg)
    added = False
    for cname, ctrl in controllers:
        rows = []
        if cname not in names:
            m, _ = evaluate(ctrl, plant, reference="profile")
            rows.append({"level": level, "seed": seed, "controller": cname,
                         "shield": "unshielded", **{k: float(m[k]) for k in KEEP}})
        for sname, sh in shields.items():
            if (cname, sname) not in have:
                m = shielded_metrics(ctrl, sh, plant)
                rows.append({"level": level, "seed": seed, "controller": cname,
                             "shield": sname, **m})
                print(f"{level} {seed} {cname} / {sname}: viol {m['violation_rate']:.3f}, "
                      f"peak {m['max_abs_theta_deg']:.2f}, safe RMSE "
                      f"{m['rmse_safe_deg']:.2f}", flush=True)
        if rows:
            cached["rows"] = rows + cached["rows"]
            added = True
    if IDENTIFIED_EKF in shields:
        cached["terminal_covers_noise_ekf"] = shields[IDENTIFIED_EKF].terminal_covers_noise
    return added


def stale(plant: dict) -> bool:
    """A plant taken from an earlier study whose identified shield this code builds
    differently (``--recheck``: ``same_shield`` False): its rows are not this code's."""
    return plant.get("recheck", {}).get("same_shield") is False


def summary_markdown(plants: list[dict], margin_deg: float) -> str:
    """The study's tables: means over the plants whose rows are this code's (a stale plant,
    :func:`stale`, is named and left out of the means and the goals), then every plant."""
    current = [p for p in plants if not stale(p)]
    left_out = [f"{p['level']} {p['seed']}" for p in plants if stale(p)]
    lines = [f"Evaluation profile; (a) nominal model + {margin_deg} deg margin, (b) the model "
             "identified on the plant with 3 standard errors and 3 noise std ('identified + "
             "uncertainty'), (c) the same set certified from an EKF's estimate, 3 of its "
             "error std ('identified + EKF'; noisy plants only). Mean (max) over plants.", ""]
    if left_out:
        lines += [f"Left out of the means and the goals: {len(left_out)} plants whose "
                  "identified shield this code builds differently from the one their rows "
                  f"were measured with (`same shield now: NO` below): {', '.join(left_out)}.",
                  ""]
    lines += ["| level | controller | shield | plants | violation rate | peak deg | "
              "intervention rate | safe RMSE deg | RMSE / identified MPC |",
              "|---|---|---|---|---|---|---|---|---|"]
    levels = list(dict.fromkeys(p["level"] for p in current))
    for level in levels:
        rows = [r for p in current if p["level"] == level for r in p["rows"]]
        mpc = {r["seed"]: r["rmse_safe_deg"] for r in rows if r["controller"] ==
               "mpc (identified)"}
        keys = list(dict.fromkeys((r["controller"], r["shield"]) for r in rows))
        for c, s in keys:
            rs = [r for r in rows if r["controller"] == c and r["shield"] == s]
            v = np.array([r["violation_rate"] for r in rs])
            pk = np.array([r["max_abs_theta_deg"] for r in rs])
            rm = np.array([r["rmse_safe_deg"] for r in rs])
            ratio = np.array([r["rmse_safe_deg"] / mpc[r["seed"]] for r in rs])
            iv = [r.get("intervention_rate") for r in rs]
            ivs = "-" if iv[0] is None else f"{np.mean(iv):.3f}"
            s = "-" if s == "none" else s
            lines.append(f"| {level} | {c} | {s} | {len(rs)} | {v.mean():.4f} ({v.max():.4f}) "
                         f"| {pk.mean():.2f} ({pk.max():.2f}) | {ivs} | {rm.mean():.2f} | "
                         f"{ratio.mean():.2f} |")
    lines += ["", "| level | seed | identification experiment peak deg | thrust law | truth "
              "inside the certified ranges (all fitted parameters) | outside | delay | tube "
              "max deg | terminal set covers the state box: raw / EKF | rows |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for p in plants:
        outside = [k for k, v in p["truth_inside"].items() if not v]
        law = p.get("thrust", "-")
        if p.get("common_mode_seconds"):
            law += f" (+{p['common_mode_seconds']:g} s common mode)"
        rows = "this run"
        if p.get("from"):
            same = p.get("recheck", {}).get("same_shield")
            rows = f"{p['from']}" + ("" if same is None else
                                    f"; same shield now: {'yes' if same else 'NO'}")
        peak = p.get("experiment_peak_deg")
        peak = "-" if peak is None else f"{peak:.1f}"
        covers = " / ".join("-" if p.get(k) is None else ("yes" if p[k] else "no")
                            for k in ("terminal_covers_noise", "terminal_covers_noise_ekf"))
        lines.append(f"| {p['level']} | {p['seed']} | {peak} | {law} | "
                     f"{p['truth_inside_all']} | "
                     f"{', '.join(outside) or '-'} | {p['delay_steps']} | "
                     f"{p['tube_theta_deg_max']:.2f} | {covers} | {rows} |")
    lines += goal_lines(current)
    return "\n".join(lines) + "\n"


def run_study(out: Path, levels, plants: int, first_seed: int, margin_deg: float,
              policy: str | None, from_cache: bool = False, reverse: bool = False,
              earlier: Path | None = None, recheck: bool = False) -> dict:
    """The study; ``from_cache``: the table of every plant already in ``out/plants``;
    ``reverse``: the plants in reverse order (a second process on the same ``out`` meets
    the first in the middle: each finished plant is skipped); ``earlier``: an earlier
    study's shield_set.json whose plants are taken into ``out/plants`` (:func:`take_earlier`);
    ``recheck``: each plant so taken is identified again (:func:`recheck_identification`)."""
    if earlier is not None:
        take_earlier(out, earlier)
    done = []
    pairs = [(lv, sd) for lv in levels
             for sd in range(first_seed, first_seed + (1 if lv == "none" else plants))]
    if from_cache:
        found = [f.stem.rsplit("_", 1) for f in sorted((out / "plants").glob("*.json"))]
        pairs = sorted(((lv, int(sd)) for lv, sd in found),
                       key=lambda p: (MISMATCH_LEVELS.index(p[0]), p[1]))
    for level, seed in (pairs[::-1] if reverse else pairs):
        cache = out / "plants" / f"{level}_{seed}.json"
        if cache.exists():
            cached = json.loads(cache.read_text())
            if not any(r["shield"] == "unshielded" for r in cached["rows"]):
                cached["rows"] = unshielded_rows(level, seed, None) + cached["rows"]
                atomic_write_json(cache, cached)  # a study from before these rows
            if not from_cache and add_missing_controllers(cached, out, margin_deg, policy):
                atomic_write_json(cache, cached)
            if recheck and cached.get("from") and "recheck" not in cached:
                atomic_write_json(cache, recheck_identification(cached, out, margin_deg))
            if "experiment_peak_deg" not in cached:
                peak = experiment_peak(out, level, seed)
                if peak is not None:
                    cached["experiment_peak_deg"] = peak
                    atomic_write_json(cache, cached)
            done.append(cached)
            continue
        result = plant_rows(level, seed, out, margin_deg, policy)
        atomic_write_json(cache, result)
        done.append(result)
    result = {"margin_deg": margin_deg, "levels": sorted({p["level"] for p in done}),
              "plants": done}
    atomic_write_json(out / "shield_set.json", result)
    atomic_write_text(out / "shield_set.md", summary_markdown(done, margin_deg))
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--levels", nargs="+", default=["mild", "moderate", "severe"],
                        choices=MISMATCH_LEVELS)
    parser.add_argument("--plants", type=int, default=2, help="plants per level")
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--margin", type=float, default=0.1, help="nominal shield margin, deg")
    parser.add_argument("--policy", action="append",
                        help="a run directory whose policy is shielded too (repeatable)")
    parser.add_argument("--reverse", action="store_true",
                        help="plants in reverse order (a second process on the same --out)")
    parser.add_argument("--from-cache", action="store_true",
                        help="only tabulate the plants already measured in OUT/plants")
    parser.add_argument("--earlier", type=Path, metavar="SHIELD_SET.json",
                        help="take the plants of an earlier study's json into OUT/plants")
    parser.add_argument("--recheck", action="store_true",
                        help="identify each plant taken by --earlier again with this code "
                             "(thrust law, truth inside, same shield)")
    args = parser.parse_args(argv)
    if args.plants < 1:
        parser.error(f"--plants {args.plants}: must be >= 1")
    torch.set_num_threads(1)
    result = run_study(args.out, args.levels, args.plants, args.first_seed, args.margin,
                       args.policy, args.from_cache, args.reverse, args.earlier,
                       args.recheck)
    print(summary_markdown(result["plants"], args.margin))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
