"""Actuation delay: which integer number of control steps k best explains the record.

A plant with an actuation delay of k steps applies at t the command logged at t - k. The
fit has no continuous delay parameter (the RK4 is a function of the current command);
instead the record is re-aligned for each candidate k (states from sample k on, the
commands up to T - k: the commands before the record started are unknown), the model is
fitted to each alignment, and the k whose fitted model predicts the *held-out* part best
wins. The score is the rotor speeds' free-run RMSE on the held-out part: the delay sits
between command and rotor, and the rotors forget their start in ~tau (0.2 s). The pitch's
free-run error is reported but not scored: it is dominated by the unknown initial pitch rate
of the lightly damped pendulum (5.5 deg RMSE with exact parameters on a noise-free 25 s
record).
"""

from __future__ import annotations

import warnings

from physafe.identification.data import Experiment
from physafe.identification.fit import FitResult, IdentificationWarning, identify

MAX_DELAY = 10  # control steps (the environments' delay_steps range)


def shifted(e: Experiment, k: int) -> Experiment:
    """``e`` re-aligned for a delay of ``k`` steps: state t + k driven by command t."""
    if k == 0:
        return e
    if k >= e.samples - 1:
        raise ValueError(f"delay {k} steps: the record {e.name!r} has only {e.samples} "
                         "samples")
    td = None if e.theta_dot is None else e.theta_dot[k:]
    return Experiment(e.name, e.dt, e.theta[k:], e.omega[k:], e.voltage[:e.samples - k], td)


def validation_score(result: FitResult) -> float:
    """Held-out free-run RMSE of the rotor speeds, rad/s (the delay's channel, see module)."""
    return float(result.validation["identified"]["omega_rmse_rad_s"])


def identify_with_delay(experiments: list[Experiment], fit: tuple[str, ...],
                        delays=(0, 1, 2), **options) -> tuple[int, FitResult, list[dict]]:
    """Fit every candidate delay; returns (best k, its fit, one row per k: delay, score,
    pitch and rotor-speed validation RMSE). ``options`` go to :func:`identify`."""
    delays = tuple(delays)
    if not delays or len(set(delays)) != len(delays) or not all(
            isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= MAX_DELAY
            for k in delays):
        raise ValueError(f"delays = {delays!r}: distinct integers in [0, {MAX_DELAY}]")
    if options.get("holdout", 0.2) <= 0:
        raise ValueError("delays: the choice needs a held-out part (holdout > 0)")
    rows, fits = [], {}
    for k in delays:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IdentificationWarning)
            res = identify([shifted(e, k) for e in experiments], fit, **options)
        fits[k] = res
        v = res.validation["identified"]
        rows.append({"delay_steps": k, "score": validation_score(res),
                     "theta_rmse_deg": v["theta_rmse_deg"],
                     "omega_rmse_rad_s": v["omega_rmse_rad_s"]})
    best = min(rows, key=lambda r: r["score"])["delay_steps"]
    return best, fits[best], rows


__all__ = ["identify_with_delay", "shifted", "validation_score", "MAX_DELAY"]
