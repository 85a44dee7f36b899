"""Thrust law: whether the record is explained by linear (``F = Kpp w``) or quadratic
(``F = kf w|w|``) rotor thrust.

The two laws are different model structures, not values of one parameter: a fit of the
linear law to a quadratic-thrust plant has no right answer, and the least-squares fit then
goes wherever the misfit is smallest. On the ``severe`` plants that is a Coulomb friction
hundreds of times the plant's (it stands in for the missing thrust curvature) and a thrust
gain a fifth of the plant's secant gain: a model on which no backup controller can hold
the bar, so the shield refused it. Both laws are fitted (``kf`` takes ``Kpp``'s place in the
fit list, same number of parameters) and the one whose fit leaves the smaller pitch
residual wins (:func:`thrust_score`; ties go to the linear law). The pitch is the thrust's
channel: the rotor speeds do not depend on it.
"""

from __future__ import annotations

import warnings

from physafe.dynamics import Aero2Params
from physafe.identification.data import Experiment
from physafe.identification.fit import FitResult, IdentificationWarning, identify

THRUSTS = ("linear", "quadratic", "auto")


def thrust_fit(fit: tuple[str, ...], quadratic: bool) -> tuple[str, ...]:
    """``fit`` with the thrust gain of the law: ``kf`` in ``Kpp``'s place (quadratic) or
    ``Kpp`` in ``kf``'s (linear); the other names as they are."""
    old, new = ("Kpp", "kf") if quadratic else ("kf", "Kpp")
    return tuple(new if n == old else n for n in fit)


def thrust_score(result: FitResult) -> float:
    """The fit's pitch residual std, rad (the median-absolute-deviation estimate over its
    shooting windows): what the thrust law explains or leaves unexplained."""
    return float(result.noise["theta"])


def identify_thrust(experiments: list[Experiment], fit: tuple[str, ...], thrust: str = "auto",
                    start: Aero2Params | None = None, linear: FitResult | None = None,
                    **options) -> tuple[str, FitResult, list[dict]]:
    """Fit the law(s) ``thrust`` names; returns (chosen law, its fit, one row per law fitted:
    thrust, score (pitch residual std, rad), held-out pitch free-run RMSE deg).

    ``linear``: an existing fit of the linear law on the same data (e.g. the delay scan's),
    used instead of fitting it again. ``options`` go to :func:`identify`."""
    if thrust not in THRUSTS:
        raise ValueError(f"thrust = {thrust!r}: allowed {', '.join(THRUSTS)}")
    start = (start or Aero2Params()).replace(thrust_quadratic=False)
    laws = ("linear", "quadratic") if thrust == "auto" else (thrust,)
    fits, rows = {}, []
    for law in laws:
        if law == "linear" and linear is not None:
            res = linear
        else:
            quadratic = law == "quadratic"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", IdentificationWarning)
                res = identify(experiments, thrust_fit(fit, quadratic),
                               start=start.replace(thrust_quadratic=quadratic), **options)
        fits[law] = res
        rows.append({"thrust": law, "score": thrust_score(res),
                     "theta_rmse_deg": res.validation.get("identified", {})
                     .get("theta_rmse_deg", float("nan"))})
    best = min(rows, key=lambda r: r["score"])["thrust"]  # min keeps the first on a tie
    return best, fits[best], rows


__all__ = ["identify_thrust", "thrust_fit", "thrust_score", "THRUSTS"]
