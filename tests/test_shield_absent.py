"""An effect identify finds absent (at its bound, no standard error) is certified over the
interval the fit places it in, not refused (issue 20: the nominal plant's own fit.json has a
dead zone at 0 with a NaN standard error)."""

from __future__ import annotations

import json
import math

import pytest

from physafe.dynamics import Aero2Params
from physafe.identification.fit import ABSENT, BOUND, FitResult
from physafe.identification.params_io import save_params_yaml
from physafe.identification.run import _summary
from physafe.shield.uncertainty import load_fit_uncertainty

MODEL = Aero2Params(Kpp=2.5e-4, K=19.1)  # dead zone 0, Coulomb 0, ratio 1: all absent
STDERR = {"Kpp": 1e-6, "K": 0.01, "v_deadzone": math.nan, "reverse_thrust_ratio": math.nan}


def _fit(tmp_path, rows=None):
    save_params_yaml(MODEL, tmp_path / "params.yaml", "test")
    result = FitResult(params=MODEL, start=Aero2Params(), fitted=tuple(STDERR),
                       estimate={k: getattr(MODEL, k) for k in STDERR}, stderr=dict(STDERR),
                       noise={}, condition_number=1.0, warnings=[], iterations=1, windows=1,
                       at_bound=["v_deadzone", "reverse_thrust_ratio"])
    summary = _summary(result, None)
    if rows is not None:
        summary["parameters"] = rows(summary["parameters"])
    (tmp_path / "fit.json").write_text(json.dumps(summary))
    return tmp_path / "fit.json"


def test_thresholds_are_the_fits_own_by_value():
    # identify's absence thresholds (1 mV, 1e-7 N m, ratio 0.999) and the intervals agree
    assert ABSENT == {"v_deadzone": (0.0, 1e-3), "Dc": (0.0, 1e-7),
                      "reverse_thrust_ratio": (0.999, 1.0)}
    assert BOUND["v_deadzone"](0.9e-3) and not BOUND["v_deadzone"](1.1e-3)
    assert BOUND["reverse_thrust_ratio"](0.9995) and not BOUND["reverse_thrust_ratio"](0.998)


def test_absent_effects_are_certified_over_their_interval(tmp_path):
    path = _fit(tmp_path)
    rows = {r["name"]: r for r in json.loads(path.read_text())["parameters"]}
    assert rows["v_deadzone"]["at_bound"] and rows["v_deadzone"]["absent_range"] == [0.0, 1e-3]
    assert "at_bound" not in rows["Kpp"]
    ranges, _ = load_fit_uncertainty(path, MODEL, 3.0)
    assert ranges["v_deadzone"] == (0.0, 1e-3)
    assert ranges["reverse_thrust_ratio"] == (0.999, 1.0)
    assert ranges["Kpp"] == pytest.approx((2.5e-4 - 3e-6, 2.5e-4 + 3e-6))


def test_a_fit_json_from_before_the_at_bound_field(tmp_path):
    def legacy(rows):
        for r in rows:
            r.pop("at_bound", None)
            r.pop("absent_range", None)
        return rows

    ranges, _ = load_fit_uncertainty(_fit(tmp_path, legacy), MODEL, 3.0)
    assert ranges["v_deadzone"] == (0.0, 1e-3)  # NaN stderr at the neutral value: absent


def test_nan_standard_error_of_a_fitted_parameter_is_refused(tmp_path):
    def nan_kpp(rows):
        for r in rows:
            if r["name"] == "Kpp":
                r["stderr"] = math.nan
        return rows

    with pytest.raises(ValueError, match=r"Kpp.stderr = nan: allowed range \(0.0, inf\]"):
        load_fit_uncertainty(_fit(tmp_path, nan_kpp), MODEL, 3.0)

    def kpp_absent(rows):
        for r in rows:
            if r["name"] == "Kpp":
                r["at_bound"] = True
        return rows

    with pytest.raises(ValueError, match="Kpp.at_bound: only"):
        load_fit_uncertainty(_fit(tmp_path, kpp_absent), MODEL, 3.0)

    def bad_range(rows):
        for r in rows:
            if r["name"] == "v_deadzone":
                r["absent_range"] = [0.01, 0.02]
        return rows

    with pytest.raises(ValueError, match="absent_range.*does not hold the model's value 0.0"):
        load_fit_uncertainty(_fit(tmp_path, bad_range), MODEL, 3.0)
