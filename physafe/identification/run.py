"""``physafe identify``: data (CSV files, or an experiment on a simulated plant) -> DIR.

DIR receives ``params.yaml`` (the identified model, every Aero2Params field), ``report.md``
(estimates, standard errors, nominal and, for a simulated plant, true values; what stayed
fixed and why; validation; warnings), ``fit.json`` (the same numbers), ``validation.png``
(held-out record: measured vs simulated by the identified and the nominal model) and, for
``--plant``, ``experiment.csv`` and ``plant.json``.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np

from physafe.dynamics import Aero2Params
from physafe.identification.data import read_experiments, write_csv
from physafe.identification.delay import identify_with_delay, shifted
from physafe.identification.fit import (
    ABSENT,
    DEFAULT_FIT,
    FIXED_NOT_IDENTIFIABLE,
    FitResult,
    IdentificationWarning,
    free_run,
    identifiable_values,
    identify,
)
from physafe.identification.params_io import save_params_yaml
from physafe.io import atomic_write_json, atomic_write_text

PLANT_FIT = DEFAULT_FIT + ("v_deadzone", "Dc", "reverse_thrust_ratio")
# the second, common-mode experiment on a plant found to have quadratic thrust: with
# F = kf w|w| a differential command's torque is kf (1 + r) w^2 whichever way it turns the
# bar, so the first record determines only kf (1 + r); with both rotors biased the same way
# the torque is 4 kf w_c w_d for a forward bias and 4 r kf |w_c| w_d for a reverse one, and
# r separates from kf (severe plant 108: r 0.82 +/- 0.02, truth 0.79, instead of "absent")
COMMON_SECONDS = 30.0
COMMON_VOLTS = 10.0  # V, the bias on both rotors, its sign alternating per setpoint
COMMON_SEED_OFFSET = 1000  # the second record's seed: the excitation seed + this


def run_identify(out: str | Path, data=None, *, plant: str | None = None,
                 mismatch_seed: int = 0, fit: tuple[str, ...] | None = None,
                 seconds: float = 60.0, noise: bool = True, window_seconds: float = 3.0,
                 figure: bool = True, delays: tuple[int, ...] | None = None,
                 thrust: str | None = None,
                 common_seconds: float = COMMON_SECONDS,
                 excitation_seed: int | None = None) -> FitResult:
    """Identify from ``data`` (CSV paths) or from an experiment on the preset ``plant``.

    ``delays``: candidate actuation delays (control steps); the one whose fit predicts the
    held-out data best is chosen (:mod:`physafe.identification.delay`) and reported
    (``result.delay_steps``, fit.json ``delay_steps`` and ``delay_scan``). None: no delay.
    ``thrust``: the thrust law, ``linear``, ``quadratic`` or ``auto`` (both fitted, the one
    leaving the smaller pitch residual kept: :mod:`physafe.identification.thrust`; fit.json
    ``thrust`` and ``thrust_scan``). None: ``auto`` for ``plant`` (the ``severe`` presets'
    thrust is quadratic), ``linear`` for ``data`` (as before the choice existed).
    ``common_seconds``: with ``plant``, when the quadratic law wins, the length of a second
    experiment with a common-mode bias (:data:`COMMON_VOLTS`) after which the quadratic law
    is fitted to both records, starting from (and its weak prior centred on) the first
    record's quadratic fit (0: none). A linear-law plant gets no second record.
    ``excitation_seed``: with ``plant``, the seed of the experiment's excitation and sensor
    noise (default ``mismatch_seed``): another experiment on the same plant.
    """
    from physafe.identification.thrust import THRUSTS, identify_thrust, thrust_fit

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    truth = None
    if (data is None) == (plant is None):
        raise ValueError("give either --data FILE.csv [...] or --plant LEVEL")
    thrust = thrust or ("auto" if plant is not None else "linear")
    if thrust not in THRUSTS:
        raise ValueError(f"--thrust {thrust!r}: allowed {', '.join(THRUSTS)}")
    if plant is not None:
        from physafe.envs.task import make_task
        from physafe.identification.excite import record_excitation
        from physafe.io import atomic_write_json as write_json

        task = make_task(mismatch=plant, mismatch_seed=mismatch_seed)
        supervisor = {}
        if excitation_seed is None:
            excitation_seed = mismatch_seed
        elif isinstance(excitation_seed, bool) or not isinstance(excitation_seed, int) \
                or excitation_seed < 0:
            raise ValueError(f"excitation_seed = {excitation_seed!r}: allowed a non-negative "
                             "integer")
        record, true_states = record_excitation(task, seconds, seed=excitation_seed,
                                                noise=noise, supervisor=supervisor)
        peak = math.degrees(float(np.abs(true_states[:, 0]).max()))
        # the samples at which the experiment's supervisor backed the LQI off, per record
        backoffs = {record.name: supervisor["backoff_steps"]}
        write_csv(out / "experiment.csv", [record])
        write_json(out / "plant.json", {**task.plant.to_dict(), "experiment_peak_deg": peak,
                                        "experiment_backoffs": backoffs})
        experiments = read_experiments([out / "experiment.csv"])
        truth = task.plant.params
        fit = fit or PLANT_FIT
    else:
        experiments = read_experiments([Path(p) for p in data])
        fit = fit or DEFAULT_FIT
    scan, thrust_rows, law, common = None, None, "linear", 0.0
    fit = thrust_fit(tuple(fit), quadratic=False)  # the delay is scanned on the linear law
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)  # they go into the report
        result = None
        if delays is not None:
            best, result, scan = identify_with_delay(experiments, fit, tuple(delays),
                                                     window_seconds=window_seconds)
            experiments = [shifted(e, best) for e in experiments]
        elif thrust != "quadratic":
            result = identify(experiments, fit, window_seconds=window_seconds)
        if thrust != "linear":
            # the delay's score (the rotor speeds) does not depend on the thrust law, which
            # acts on the pitch only: the law is chosen at the chosen delay
            law, result, thrust_rows = identify_thrust(
                experiments, fit, thrust, linear=result, window_seconds=window_seconds)
        result.delay_steps = 0 if scan is None else best
        if plant is not None and law == "quadratic" and common_seconds > 0:
            second, second_true = record_excitation(
                task, common_seconds, seed=excitation_seed + COMMON_SEED_OFFSET, noise=noise,
                common_volts=COMMON_VOLTS, name="common_mode", supervisor=supervisor,
                start_backoffs=len(backoffs[record.name]))  # the gain the first ended at
            peak = max(peak, math.degrees(float(np.abs(second_true[:, 0]).max())))
            backoffs[second.name] = supervisor["backoff_steps"]
            write_csv(out / "experiment.csv", [record, second])
            write_json(out / "plant.json", {**task.plant.to_dict(),
                                            "experiment_peak_deg": peak,
                                            "experiment_backoffs": backoffs})
            delay = result.delay_steps
            experiments = read_experiments([out / "experiment.csv"])
            if delay:
                experiments = [shifted(e, delay) for e in experiments]
            # started from the first record's quadratic fit: from the nominal start the
            # ratio could run to 0 with kf doubled (severe plant 104: a singular covariance)
            _, result, _ = identify_thrust(experiments, fit, "quadratic", start=result.params,
                                           window_seconds=window_seconds)
            result.delay_steps = delay
            common = common_seconds
    for note in result.warnings:
        warnings.warn(note, IdentificationWarning, stacklevel=2)
    header = (f"physafe identify: {', '.join(result.fitted)} fitted to "
              f"{sum(e.samples for e in experiments)} samples; Jp, Dt fixed (not "
              "identifiable, see report.md)")
    save_params_yaml(result.params, out / "params.yaml", header, result.delay_steps)
    summary = _summary(result, truth)
    if scan is not None:
        summary["delay_steps"], summary["delay_scan"] = result.delay_steps, scan
    summary["thrust"] = law
    summary["common_mode_seconds"] = common
    if thrust_rows is not None:
        summary["thrust_scan"] = thrust_rows
    atomic_write_json(out / "fit.json", summary)
    atomic_write_text(out / "report.md", _report(result, summary, truth, experiments))
    if figure:
        _figure(result, experiments, out / "validation.png")
    return result


def fit_summary(result: FitResult, truth: Aero2Params | None = None) -> dict:
    """fit.json's content for ``result`` (estimates, standard errors, absent effects, noise;
    with ``truth``, the true identifiable values): what the shield's loader reads."""
    return _summary(result, truth)


def _summary(result: FitResult, truth: Aero2Params | None) -> dict:
    true = identifiable_values(truth, result.start.Jp, result.start.Dt) if truth else None
    rows = []
    for name in result.fitted:
        row = {"name": name, "estimate": result.estimate[name], "stderr": result.stderr[name],
               "start": getattr(result.start, name)}
        if name in result.at_bound:  # absent: no standard error, the interval it lies in
            row["at_bound"] = True
            row["absent_range"] = list(result.absent_range.get(name, ABSENT[name]))
        if true is not None:
            row["true"] = true[name]
            row["error_percent"] = (100.0 * (result.estimate[name] / true[name] - 1.0)
                                    if true[name] else None)
        rows.append(row)
    return {"parameters": rows, "fixed": list(FIXED_NOT_IDENTIFIABLE),
            "noise": result.noise, "condition_number": result.condition_number,
            "warnings": result.warnings, "iterations": result.iterations,
            "windows": result.windows, "validation": result.validation,
            "params": dataclasses.asdict(result.params)}


def _report(result: FitResult, summary: dict, truth, experiments) -> str:
    has_true = truth is not None
    head = "| parameter | estimate | std. error | nominal |" + \
        (" true (at fixed Jp, Dt) | error |" if has_true else "")
    lines = ["# System identification report", "",
             f"Data: {len(experiments)} experiment(s), "
             f"{sum(e.samples for e in experiments)} samples at {experiments[0].dt:g} s; "
             f"{result.windows} shooting windows; {result.iterations} Levenberg-Marquardt "
             "iterations (Huber loss).", "", head,
             "|---|---|---|---|" + ("---|---|" if has_true else "")]
    for row in summary["parameters"]:
        se = "at bound (effect absent)" if row["name"] in result.at_bound \
            else f"{row['stderr']:.3g}"
        line = f"| {row['name']} | {row['estimate']:.6g} | {se} | {row['start']:.6g} |"
        if has_true:
            err = row["error_percent"]
            line += f" {row['true']:.6g} | {'n/a' if err is None else f'{err:+.2f} %'} |"
        lines.append(line)
    v = result.validation
    lines += ["", "Fixed, not identifiable from pitch, rotor speeds and voltages: **Jp** and "
              "**Dt**. The pitch equation determines only Dt Kpp / Jp, Dp / Jp and Ksp / Jp "
              "(and Dc / Jp): Kpp, Dp, Ksp (Dc) are estimated at the nominal Jp = "
              f"{result.start.Jp:g} kg m^2 and Dt = {result.start.Dt:g} m, so the model "
              "predicts the plant's motion exactly, but their absolute values are only right "
              "if Jp and Dt are. Also fixed (not excited): v_max, theta_stop"
              + "".join(f", {n} (not in the fit list, kept at {getattr(result.start, n):g})"
                        for n in ("v_deadzone", "Dc", "reverse_thrust_ratio")
                        if n not in result.fitted) + ".", "",
              "Noise levels estimated from the residuals: "
              + ", ".join(f"{k} {val:.3g}" for k, val in result.noise.items())
              + " (rad, rad/s).", "",
              f"Condition number of the parameters' information (correlation form): "
              f"{result.condition_number:.3g}.", ""]
    if v:
        lines += [f"Free-run validation on the held-out last 20 % ({v['seconds']:.1f} s), "
                  "simulated open-loop from its first sample with the recorded voltages:", "",
                  "| model | pitch RMSE [deg] | rotor speed RMSE [rad/s] |", "|---|---|---|",
                  f"| identified | {v['identified']['theta_rmse_deg']:.3f} | "
                  f"{v['identified']['omega_rmse_rad_s']:.3f} |",
                  f"| nominal | {v['start']['theta_rmse_deg']:.3f} | "
                  f"{v['start']['omega_rmse_rad_s']:.3f} |", "",
                  "![validation](validation.png)", ""]
    if "delay_scan" in summary:
        lines += [f"Actuation delay: **{summary['delay_steps']} control step(s)**, the "
                  "candidate whose fit predicts the held-out part best (score: the rotor "
                  "speeds' free-run RMSE, rad/s). The estimates above are "
                  "those of that fit.", "", "| delay [steps] | rotor speed RMSE [rad/s] | "
                  "pitch RMSE [deg] |", "|---|---|---|"]
        lines += [f"| {r['delay_steps']} | {r['omega_rmse_rad_s']:.3g} | "
                  f"{r['theta_rmse_deg']:.3f} |" for r in summary["delay_scan"]] + [""]
    if "thrust_scan" in summary:
        lines += [f"Thrust law: **{summary['thrust']}**, the law whose fit leaves the smaller "
                  "pitch residual (score: its std, rad; the rotor speeds do not depend on "
                  "the law)" + (f"; then a second, {summary['common_mode_seconds']:g} s "
                               "record with both rotors biased (the reverse-thrust ratio is "
                               "seen only in common mode), and the estimates above are the "
                               "quadratic law's on both records"
                               if summary.get("common_mode_seconds") else "") + ".", "",
                  "| thrust | pitch residual std [deg] | held-out pitch "
                  "RMSE [deg] |", "|---|---|---|"]
        lines += [f"| {r['thrust']} | {math.degrees(r['score']):.3f} | "
                  f"{r['theta_rmse_deg']:.3f} |" for r in summary["thrust_scan"]] + [""]
    lines += ["## Warnings", ""] + ([f"- {w}" for w in result.warnings] or ["none"]) + [""]
    return "\n".join(lines)


def _figure(result: FitResult, experiments, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = experiments[-1]
    n = e.samples - int(round(0.2 * e.samples))
    held = e.slice(n, e.samples) if e.samples - n >= 2 else e
    t = np.arange(held.samples) * held.dt
    ident, nominal = free_run(result.params, held), free_run(result.start, held)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(t, np.degrees(held.theta), "k.", ms=3, label="measured")
    axes[0].plot(t, np.degrees(ident[:, 0]), label="identified model")
    axes[0].plot(t, np.degrees(nominal[:, 0]), "--", label="nominal model")
    axes[0].set_ylabel("pitch [deg]")
    axes[0].legend(fontsize=8)
    for i, ax in enumerate(axes[1:]):
        ax.plot(t, held.omega[:, i], "k.", ms=3)
        ax.plot(t, ident[:, 2 + i])
        ax.plot(t, nominal[:, 2 + i], "--")
        ax.set_ylabel(f"omega{i} [rad/s]")
    axes[-1].set_xlabel("time in the held-out record [s]")
    fig.suptitle("Free-run simulation vs measurement (held-out data)")
    fig.tight_layout()
    import io

    from physafe.io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


__all__ = ["run_identify", "PLANT_FIT"]
