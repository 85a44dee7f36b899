"""The thrust law of the identification (physafe.identification.thrust) and the common-mode
record (physafe.identification.excite): the torque algebra behind it by hand, the choice of
the law on plants of known law, and the reverse-thrust ratio recovered from the second
record."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from physafe.dynamics import Aero2Params, f
from physafe.envs.task import make_task
from physafe.identification.excite import record_excitation
from physafe.identification.fit import IdentificationWarning, identifiable_values, identify
from physafe.identification.run import PLANT_FIT
from physafe.identification.thrust import identify_thrust, thrust_fit

QUAD = Aero2Params(thrust_quadratic=True, kf=8e-7, reverse_thrust_ratio=0.7)


def _torque(w0, w1, p=QUAD):
    """F0 - F1 in N at rest (theta = q = 0): Jp q' / Dt of the model's own equations."""
    dq = f(np.array([0.0, 0.0, w0, w1]), np.zeros(2), p)[1]
    return float(dq) * p.Jp / p.Dt


def test_differential_torque_sees_only_kf_times_one_plus_r():
    # w0 = -w1 = 200 rad/s, both ways: kf (1 + r) 200^2, by hand 8e-7 * 1.7 * 4e4
    assert _torque(200.0, -200.0) == pytest.approx(8e-7 * 1.7 * 4e4, rel=1e-12)
    assert _torque(-200.0, 200.0) == pytest.approx(-8e-7 * 1.7 * 4e4, rel=1e-12)
    # the same torque from kf' = kf (1 + r) / 2 and r = 1: differential data cannot tell
    same = QUAD.replace(kf=8e-7 * 1.7 / 2, reverse_thrust_ratio=1.0)
    assert _torque(200.0, -200.0, same) == pytest.approx(_torque(200.0, -200.0), rel=1e-12)


def test_common_mode_torque_separates_r():
    # both forward, w_c = 200, w_d = 100: kf (300^2 - 100^2) = 4 kf w_c w_d = 8e4 kf
    assert _torque(300.0, 100.0) == pytest.approx(4 * 8e-7 * 200 * 100, rel=1e-12)
    # both reverse (w_c = -200): r kf (300^2 - 100^2) = 4 r kf |w_c| w_d
    assert _torque(-100.0, -300.0) == pytest.approx(4 * 0.7 * 8e-7 * 200 * 100, rel=1e-12)
    same = QUAD.replace(kf=8e-7 * 1.7 / 2, reverse_thrust_ratio=1.0)
    assert _torque(-100.0, -300.0, same) != pytest.approx(_torque(-100.0, -300.0), rel=0.1)


def test_thrust_fit_swaps_the_gain_by_name():
    assert thrust_fit(("Kpp", "Dp", "K"), quadratic=True) == ("kf", "Dp", "K")
    assert thrust_fit(("kf", "Dp"), quadratic=False) == ("Kpp", "Dp")
    assert thrust_fit(("Dp",), quadratic=True) == ("Dp",)
    with pytest.raises(ValueError, match="thrust = 'cubic'"):
        identify_thrust([], ("Kpp",), "cubic")


def _record(level, seed, seconds, common_volts=0.0, rec_seed=None):
    # a rig's sensors (encoder, 1 rad/s tachometer), the preset's larger noise and delay off
    task = make_task(mismatch=level, mismatch_seed=seed, obs_noise_std=(0, 0, 0, 0),
                     delay_steps=0)
    rec, _ = record_excitation(task, seconds, seed=seed if rec_seed is None else rec_seed,
                               common_volts=common_volts)
    return task, rec


@pytest.mark.parametrize("level, law", [("severe", "quadratic"), ("moderate", "linear")])
def test_auto_chooses_the_plants_law(level, law):
    # the pitch equation's parameters fitted, the rest at the plant's values (a fast fit)
    task, rec = _record(level, 4, 20.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        chosen, result, rows = identify_thrust([rec], ("Kpp", "Dp", "Ksp"), "auto",
                                               start=task.plant.params, max_iterations=8)
    assert chosen == law
    assert [r["thrust"] for r in rows] == ["linear", "quadratic"]
    assert result.params.thrust_quadratic == (law == "quadratic")
    # the wrong law leaves a pitch residual well above the right one's
    score = {r["thrust"]: r["score"] for r in rows}
    assert score[law] < 0.5 * score[{"linear": "quadratic", "quadratic": "linear"}[law]]


def test_common_mode_record_determines_the_reverse_ratio():
    task, first = _record("severe", 108, 40.0)
    _, second = _record("severe", 108, 30.0, common_volts=10.0, rec_seed=1108)
    truth = identifiable_values(task.plant.params)
    fit = thrust_fit(PLANT_FIT, quadratic=True)
    start = Aero2Params(thrust_quadratic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        both = identify([first, second], fit, start=start)
    r, se = both.estimate["reverse_thrust_ratio"], both.stderr["reverse_thrust_ratio"]
    assert math.isfinite(se) and abs(r - truth["reverse_thrust_ratio"]) < 3 * se + 0.01
    assert abs(both.estimate["kf"] - truth["kf"]) < 3 * both.stderr["kf"] + 0.01 * truth["kf"]
    # the common-mode bias alternates per setpoint: the record's mean common-mode voltage
    # has both signs, of about the bias' size
    common = second.voltage.mean(axis=1)
    assert common.max() > 5.0 and common.min() < -5.0


@pytest.mark.slow
def test_identify_on_a_severe_plant_chooses_quadratic_and_records_common_mode(tmp_path):
    import json

    from physafe.identification.data import read_experiments
    from physafe.identification.run import run_identify

    result = run_identify(tmp_path, plant="severe", mismatch_seed=3, seconds=30.0,
                          delays=(1,), figure=False, common_seconds=20.0)
    fit = json.loads((tmp_path / "fit.json").read_text())
    assert fit["thrust"] == "quadratic" and fit["common_mode_seconds"] == 20.0
    assert [r["thrust"] for r in fit["thrust_scan"]] == ["linear", "quadratic"]
    assert result.params.thrust_quadratic and result.delay_steps == 1
    assert "kf" in result.fitted and "Kpp" not in result.fitted
    records = read_experiments([tmp_path / "experiment.csv"])
    assert [e.samples for e in records] == [300, 200]
    assert json.loads((tmp_path / "plant.json").read_text())["experiment_peak_deg"] < 30.0
    assert "Thrust law: **quadratic**" in (tmp_path / "report.md").read_text()
