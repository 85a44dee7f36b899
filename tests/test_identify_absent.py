"""The interval of an effect identify finds absent: what the data still allow, in the
effect's own units (physafe.identification.fit._absent_ranges), pinned on a linear case
worked by hand, and carried into fit.json and the shield's set."""

from __future__ import annotations

import json
import math

import pytest
import torch

from physafe.dynamics import Aero2Params
from physafe.identification.fit import (
    ABSENT,
    ABSENT_SE_FACTOR,
    FitResult,
    _absent_ranges,
    _marginal_covariance,
)
from physafe.identification.params_io import save_params_yaml
from physafe.identification.run import _summary
from physafe.shield.uncertainty import load_fit_uncertainty

T = torch.float64
A_KEPT = torch.tensor([1.0, 0.0, 1.0], dtype=T)  # d(model)/dK at K = 1
A_ABSENT = torch.tensor([0.0, 1.0, 1.0], dtype=T)  # d(model)/d(effect), linear units


def _covariance(absent: str, scale: float = 1.0, prior_k: float = 1.0):
    """residual = y - K A_KEPT - e A_ABSENT (scaled), K kept (log units: dr/dz = -K A_KEPT),
    e the absent effect at its bound; no initial-state columns."""
    fit = ("K", absent)
    bound = 1.0 if absent == "reverse_thrust_ratio" else 0.0

    def residual_of(values, xv):
        return (-scale * (values["K"] * A_KEPT + (values[absent] - bound) * A_ABSENT)
                ).reshape(1, 3, 1)

    J = torch.stack([-scale * A_KEPT, torch.zeros(3, dtype=T)], dim=1)  # absent col unused
    prior = torch.tensor([prior_k, 0.0], dtype=T)
    return _marginal_covariance([0], [absent], {"K": 1.0, absent: bound}, prior, J,
                                torch.ones(3, dtype=T), 1.0, 2, residual_of,
                                torch.zeros(1, 4, dtype=T), fit)


def _linear_case(absent: str, **kw):
    return _absent_ranges([absent], [_covariance(absent, **kw)[1, 1]])


def test_the_marginal_covariance_by_hand():
    # information [[|a1|^2 + prior^2, a1.a2], [a1.a2, |a2|^2]] = [[3, 1], [1, 2]], whose
    # inverse is [[2, -1], [-1, 3]] / 5: K's variance 0.4 (1/3 with the effect held at its
    # bound: the marginal error is the larger)
    cov = _covariance("v_deadzone")
    expected = torch.tensor([[2.0, -1.0], [-1.0, 3.0]], dtype=T) / 5.0
    torch.testing.assert_close(cov, expected)


def test_the_interval_by_hand():
    # the effect's entry of the inverse above: 3 / 5 = 0.6, so the reach is 3 sqrt(0.6)
    reach = 3.0 * math.sqrt(0.6)
    assert ABSENT_SE_FACTOR == 3.0
    assert _linear_case("v_deadzone")["v_deadzone"] == pytest.approx((0.0, reach))
    assert _linear_case("Dc")["Dc"] == pytest.approx((0.0, reach))
    # columns x 3: [[9*2 + 1, 9], [9, 9*2]] = [[19, 9], [9, 18]], entry 19 / (19*18 - 81)
    lo, hi = _linear_case("reverse_thrust_ratio", scale=3.0)["reverse_thrust_ratio"]
    assert (lo, hi) == pytest.approx((1.0 - 3.0 * math.sqrt(19.0 / 261.0), 1.0))
    # without the kept parameter's prior: [[2, 1], [1, 2]], entry 2 / 3
    assert _linear_case("v_deadzone", prior_k=0.0)["v_deadzone"] == pytest.approx(
        (0.0, 3.0 * math.sqrt(2.0 / 3.0)))


def test_well_determined_data_keep_the_detection_interval_and_ratio_stays_in_0_1():
    # huge information: the reach is below ABSENT's own interval, which stays
    assert _linear_case("v_deadzone", scale=1e6)["v_deadzone"] == ABSENT["v_deadzone"]
    assert _linear_case("reverse_thrust_ratio", scale=1e6)["reverse_thrust_ratio"] == \
        ABSENT["reverse_thrust_ratio"]
    # almost no information: a ratio's interval ends at 0, not below
    assert _linear_case("reverse_thrust_ratio", scale=1e-3)["reverse_thrust_ratio"] == \
        (0.0, 1.0)


def test_fit_json_and_the_shield_carry_the_data_interval(tmp_path):
    model = Aero2Params(Kpp=2.5e-4)
    stderr = {"Kpp": 1e-6, "reverse_thrust_ratio": math.nan}
    result = FitResult(params=model, start=Aero2Params(), fitted=tuple(stderr),
                       estimate={k: getattr(model, k) for k in stderr}, stderr=stderr,
                       noise={}, condition_number=1.0, warnings=[], iterations=1, windows=1,
                       at_bound=["reverse_thrust_ratio"],
                       absent_range={"reverse_thrust_ratio": (0.94, 1.0)})
    save_params_yaml(model, tmp_path / "params.yaml", "test")
    (tmp_path / "fit.json").write_text(json.dumps(_summary(result, None)))
    rows = {r["name"]: r for r in json.loads((tmp_path / "fit.json").read_text())["parameters"]}
    assert rows["reverse_thrust_ratio"]["absent_range"] == [0.94, 1.0]
    ranges, _ = load_fit_uncertainty(tmp_path / "fit.json", model)
    assert ranges["reverse_thrust_ratio"] == (0.94, 1.0)


def test_identify_reports_the_absent_ratio_interval_and_marginal_errors():
    # the nominal plant has no reverse-thrust loss: the ratio is found absent. Its interval
    # is the data's (wider than the detection interval on 20 s of noisy data), and Kpp's
    # error, marginal over the ratio, exceeds the error of a fit that holds the ratio at 1
    import warnings

    from physafe.envs.task import make_task
    from physafe.identification.excite import record_excitation
    from physafe.identification.fit import identify

    record, _ = record_excitation(make_task(), 20.0, seed=7, noise=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        free = identify([record], ("Kpp", "Ksp", "reverse_thrust_ratio"))
        held = identify([record], ("Kpp", "Ksp"))
    assert free.at_bound == ["reverse_thrust_ratio"]
    lo, hi = free.absent_range["reverse_thrust_ratio"]
    assert hi == 1.0 and 0.0 < lo < ABSENT["reverse_thrust_ratio"][0]
    assert free.estimate["Kpp"] == pytest.approx(held.estimate["Kpp"], rel=1e-3)
    assert free.stderr["Kpp"] > 1.05 * held.stderr["Kpp"]
