"""Shield study on mismatched plants (issue 20): the nominal shield with a hand margin against
the shield on the model identified on that plant, with its uncertainty.

    python -m physafe.studies.shield_set --out DIR [--levels mild moderate severe]
        [--plants 2] [--first-seed 100] [--policy RUN_DIR]

Per level and plant (``mismatch_seed`` = first-seed, first-seed + 1, ...; no test uses
seeds >= 100): ``physafe identify``'s 60 s experiment on the plant (``--delays 0,1`` at
``severe``, whose plants have a 1-step delay), the sensors' noise from 10 s at rest (as a
lab measures it, :func:`physafe.identification.excite.rest_noise_std`), then on the
evaluation profile, each controller shielded by (a) the nominal model + ``--margin`` deg and
(b) :meth:`SafetyFilter.from_identified` (3 standard errors, 3 noise std + the encoder
count, the identified delay): violation rate, peak |theta|, intervention rate, safe-target
RMSE; each controller unshielded; and the identified-model MPC (EKF, back-off) as the
RMSE reference.
Controllers: the LQI (designed on the nominal model), uniformly random actions, full thrust
towards the limit (adversarial) and, with ``--policy``, a trained policy. Whether the
plant's truth (identifiable values) lies inside the identified ranges is recorded.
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

from physafe.evaluation.rollout import evaluate
from physafe.io import atomic_write_json, atomic_write_text

TASK = {"theta_max_deg": 30.0, "target_max_deg": 40.0}
KEEP = ("violation_rate", "max_abs_theta_deg", "rmse_safe_deg")


class FullThrust:
    """Full differential thrust towards +theta_max at every step (adversarial)."""

    def reset(self, num_envs: int) -> None:
        pass

    def act(self, obs, state, window):
        return torch.tensor([[1.0, -1.0]] * state.shape[0], dtype=torch.float64)


def _controllers(policy: str | None):
    from physafe.controllers import make_controller
    from physafe.envs import make_task
    from physafe.studies.shield_study import RandomActions

    out = [("lqi", make_controller("lqi", make_task(**TASK))), ("random", RandomActions()),
           ("full thrust", FullThrust())]
    if policy:
        from physafe.evaluation.policy import load_policy

        out.insert(0, (f"policy {Path(policy).parent.name}", load_policy(policy)))
    return out


def truth_inside(fit_json: Path, se_factor: float = 3.0) -> dict:
    """Per fitted parameter: whether the plant's (identifiable) value lies within
    ``se_factor`` standard errors of the estimate (fit.json's ``true``)."""
    rows = json.loads(fit_json.read_text())["parameters"]
    return {r["name"]: bool(abs(r["true"] - r["estimate"]) <= se_factor * r["stderr"])
            for r in rows if "true" in r}


def unshielded_rows(level: str, seed: int, policy: str | None) -> list[dict]:
    """Each controller without a shield on the plant (what the shields change)."""
    plant = {**TASK, "mismatch": level, "mismatch_seed": seed}
    rows = []
    for cname, ctrl in _controllers(policy):
        m, _ = evaluate(ctrl, plant, reference="profile")
        rows.append({"level": level, "seed": seed, "controller": cname, "shield": "unshielded",
                     **{k: float(m[k]) for k in KEEP}})
    return rows


def plant_rows(level: str, seed: int, out: Path, margin_deg: float, policy: str | None):
    from physafe.controllers import make_controller
    from physafe.envs import make_task
    from physafe.identification.excite import rest_noise_std
    from physafe.identification.run import run_identify
    from physafe.shield import SafetyFilter, ShieldedController

    ident = out / "identified" / f"{level}_{seed}"
    delays = (0, 1) if level == "severe" else None
    t0 = time.perf_counter()
    fit = run_identify(ident, plant=level, mismatch_seed=seed, figure=False, delays=delays)
    plant = {**TASK, "mismatch": level, "mismatch_seed": seed}
    task = make_task(**plant)
    noise = rest_noise_std(task, 10.0, seed=seed)
    shields = {
        "nominal + margin": SafetyFilter(TASK["theta_max_deg"], margin_deg, dt=task.dt,
                                         substeps=task.substeps),
        "identified + uncertainty": SafetyFilter.from_identified(
            ident / "params.yaml", theta_max_deg=TASK["theta_max_deg"], noise_std=noise,
            dt=task.dt, substeps=task.substeps)}
    rows = unshielded_rows(level, seed, policy)
    for cname, ctrl in _controllers(policy):
        for sname, sh in shields.items():
            shielded = ShieldedController(ctrl, sh)
            m, _ = evaluate(shielded, plant, reference="profile")
            rows.append({"level": level, "seed": seed, "controller": cname, "shield": sname,
                         **{k: float(m[k]) for k in KEEP},
                         "intervention_rate": shielded.intervention_rate,
                         "recovery_rate": shielded.report()["shield_recovery_rate"]})
            print(f"{level} {seed} {cname} / {sname}: viol {m['violation_rate']:.3f}, peak "
                  f"{m['max_abs_theta_deg']:.2f}, safe RMSE {m['rmse_safe_deg']:.2f}, "
                  f"interventions {shielded.intervention_rate:.3f}", flush=True)
    mpc = make_controller("mpc", task, model_params=fit.params,
                          **({"noise_std": noise} if all(v > 0 for v in noise) else {}))
    m, _ = evaluate(mpc, plant, reference="profile")
    rows.append({"level": level, "seed": seed, "controller": "mpc (identified)",
                 "shield": "none", **{k: float(m[k]) for k in KEEP}})
    inside = truth_inside(ident / "fit.json")
    return {"level": level, "seed": seed, "rows": rows, "truth_inside": inside,
            "truth_inside_all": all(inside.values()), "delay_steps": fit.delay_steps,
            "sensor_noise_std": list(noise),
            "tube_theta_deg_max": max(shields["identified + uncertainty"].tube_theta_deg),
            "terminal_covers_noise": shields["identified + uncertainty"].terminal_covers_noise,
            "terminal_covers_set": shields["identified + uncertainty"].terminal_covers_set,
            "seconds": time.perf_counter() - t0}


def summary_markdown(plants: list[dict], margin_deg: float) -> str:
    lines = [f"Evaluation profile; (a) nominal model + {margin_deg} deg margin, (b) the model "
             "identified on the plant with 3 standard errors and 3 noise std. Mean (max) over "
             "plants.", "",
             "| level | controller | shield | plants | violation rate | peak deg | "
             "intervention rate | safe RMSE deg | RMSE / identified MPC |",
             "|---|---|---|---|---|---|---|---|---|"]
    levels = list(dict.fromkeys(p["level"] for p in plants))
    for level in levels:
        rows = [r for p in plants if p["level"] == level for r in p["rows"]]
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
    lines += ["", "| level | seed | truth inside 3 s.e. (all fitted parameters) | outside | "
              "delay | tube max deg |", "|---|---|---|---|---|---|"]
    for p in plants:
        outside = [k for k, v in p["truth_inside"].items() if not v]
        lines.append(f"| {p['level']} | {p['seed']} | {p['truth_inside_all']} | "
                     f"{', '.join(outside) or '-'} | {p['delay_steps']} | "
                     f"{p['tube_theta_deg_max']:.2f} |")
    return "\n".join(lines) + "\n"


def run_study(out: Path, levels, plants: int, first_seed: int, margin_deg: float,
              policy: str | None, from_cache: bool = False) -> dict:
    """The study; ``from_cache``: the table of every plant already in ``out/plants``."""
    done = []
    pairs = [(lv, sd) for lv in levels for sd in range(first_seed, first_seed + plants)]
    if from_cache:
        found = [f.stem.rsplit("_", 1) for f in sorted((out / "plants").glob("*.json"))]
        pairs = sorted(((lv, int(sd)) for lv, sd in found),
                       key=lambda p: (("mild", "moderate", "severe").index(p[0]), p[1]))
    for level, seed in pairs:
        cache = out / "plants" / f"{level}_{seed}.json"
        if cache.exists():
            cached = json.loads(cache.read_text())
            if not any(r["shield"] == "unshielded" for r in cached["rows"]):
                cached["rows"] = unshielded_rows(level, seed, policy) + cached["rows"]
                atomic_write_json(cache, cached)  # a study from before these rows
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
                        choices=("mild", "moderate", "severe"))
    parser.add_argument("--plants", type=int, default=2, help="plants per level")
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--margin", type=float, default=0.1, help="nominal shield margin, deg")
    parser.add_argument("--policy", help="a run directory whose policy is shielded too")
    parser.add_argument("--from-cache", action="store_true",
                        help="only tabulate the plants already measured in OUT/plants")
    args = parser.parse_args(argv)
    if args.plants < 1:
        parser.error(f"--plants {args.plants}: must be >= 1")
    torch.set_num_threads(1)
    result = run_study(args.out, args.levels, args.plants, args.first_seed, args.margin,
                       args.policy, args.from_cache)
    print(summary_markdown(result["plants"], args.margin))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
