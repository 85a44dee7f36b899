"""The rig's shield is issue 20's: an identified model with its uncertainty and its delay
(physafe.rig.deploy.rig_shield), handed the commands already sent (RigLoop)."""

from __future__ import annotations

import json
import math

import numpy as np

from physafe.dynamics import Aero2Params
from physafe.envs import make_task
from physafe.identification.fit import FitResult
from physafe.identification.params_io import save_params_yaml
from physafe.identification.run import fit_summary
from physafe.rig.deploy import rig_shield
from physafe.rig.lockstep import LockstepRig
from physafe.rig.loop import RigLoop

MODEL = Aero2Params(Kpp=2.3e-4, v_deadzone=0.2)
STDERR = {"Kpp": 2e-6, "v_deadzone": 0.005}


def _identified(tmp_path, delay=0, with_fit=True):
    save_params_yaml(MODEL, tmp_path / "params.yaml", "test", delay)
    if with_fit:
        fit = FitResult(params=MODEL, start=Aero2Params(), fitted=tuple(STDERR),
                        estimate={k: getattr(MODEL, k) for k in STDERR}, stderr=dict(STDERR),
                        noise={"theta": 0.003}, condition_number=1.0, warnings=[],
                        iterations=1, windows=1)
        (tmp_path / "fit.json").write_text(json.dumps(fit_summary(fit)))
    return tmp_path / "params.yaml"


def test_identified_model_gives_the_set_and_the_delay(tmp_path):
    task = make_task()
    sh = rig_shield(_identified(tmp_path, delay=1), task, 0.5, v_max=15.0)
    assert sh.uncertainty is not None and sh.delay_steps == 1
    assert sh.params.v_max == 15.0 and sh.params.Kpp == MODEL.Kpp  # rescaled actions
    assert sh.uncertainty.param_ranges["Kpp"][1] == MODEL.Kpp + 3 * STDERR["Kpp"]
    alone = tmp_path / "alone"
    alone.mkdir()
    exact = rig_shield(_identified(alone, with_fit=False), task, 0.5)
    assert exact.uncertainty is None and exact.params == MODEL  # no fit: exact + margin
    nominal = rig_shield(None, task, 0.5)
    assert nominal.params == task.params and nominal.margin_deg == 0.5


class SpyShield:
    """Records what the loop hands a shield with a 2-step delay model; passes everything."""

    delay_steps = 2

    def __init__(self):
        self.pending = []

    def filter(self, x, action, pending=None):
        self.pending.append(np.array(pending))
        return action, {"intervened": False, "recovering": False}


def test_loop_hands_a_delayed_shield_the_commands_already_sent(tmp_path):
    spy = SpyShield()
    rig = LockstepRig("none", 0)
    loop = RigLoop(rig, tmp_path / "log.csv", model=Aero2Params(),
                   theta_max=math.radians(30), v_scale=24.0, shield=spy)
    loop.open()
    commands = [np.array([0.1, -0.2]), np.array([0.3, 0.4]), np.array([-0.5, 0.6])]
    try:
        for a in commands:
            loop.step(lambda x, a=a: a)
    finally:
        loop.close()
    # the computing alone (control) is timed apart from the write, within the compute time
    assert len(loop.stats.control) == len(loop.stats.compute) == 3
    assert all(0 <= u <= c for u, c in zip(loop.stats.control, loop.stats.compute))
    summary = loop.stats.summary(0.1)
    assert summary["control_ms_p99"] <= summary["compute_ms_p99"]
    # oldest first; the rig started at 0 V
    np.testing.assert_array_equal(spy.pending[0], np.zeros((2, 2)))
    np.testing.assert_array_equal(spy.pending[1], [[0.0, 0.0], commands[0]])
    np.testing.assert_array_equal(spy.pending[2], [commands[0], commands[1]])


def test_loop_predicts_with_the_command_that_acts_under_a_delay(tmp_path):
    # a 1-step delay plant, the loop told so: its one-step prediction (jump / frozen checks,
    # estimator) uses the command written one period before the last
    rig = LockstepRig("none", 0)
    loop = RigLoop(rig, tmp_path / "log.csv", model=Aero2Params(),
                   theta_max=math.radians(30), v_scale=24.0, delay_steps=1)
    loop.open()
    try:
        loop.step(lambda x: np.array([0.5, -0.5]))
        np.testing.assert_array_equal(loop.v_held, [12.0, -12.0])
        np.testing.assert_array_equal(loop.v_acting, [0.0, 0.0])  # still the first zero
        loop.step(lambda x: np.array([0.25, 0.0]))
        np.testing.assert_array_equal(loop.v_acting, [12.0, -12.0])
    finally:
        loop.close()
    with np.testing.assert_raises(ValueError):
        RigLoop(LockstepRig("none", 0), tmp_path / "log2.csv", model=Aero2Params(),
                theta_max=math.radians(30), v_scale=24.0, delay_steps=-1)


# --------------------------------------------------------------------------- EKF shield

# a quiet rig's sensors as identify would report them (the encoder's count / sqrt 12 is
# 0.00063 rad), the tachometers at the floor
RIG_NOISE = {"theta": 0.001, "omega0": 0.1, "omega1": 0.1}


def _identified_nominal(tmp_path):
    from test_shield_model_file import _identified_with_noise

    return _identified_with_noise(tmp_path, RIG_NOISE)


def test_rig_ekf_shield_weighs_the_loops_measurements(tmp_path):
    """The filter's noise is the loop's measurement's: the fit's pitch noise, the rate an
    encoder difference (sqrt 2 x 0.001 rad / 0.1 s = 0.014142 rad/s) with the 3 deg/s lag
    term (0.052360 rad/s): hypot = 0.054236 rad/s; the rotor speeds the fit's."""
    import pytest

    sh = rig_shield(_identified_nominal(tmp_path), make_task(), 0.5, estimator="ekf")
    assert sh.estimate.noise_std == pytest.approx((0.001, 0.054236, 0.1, 0.1), rel=1e-4)
    with pytest.raises(ValueError, match="--shield-estimator ekf: needs --shield-model"):
        rig_shield(None, make_task(), 0.5, estimator="ekf")
    with pytest.raises(ValueError, match="estimator = 'kf'"):
        rig_shield(_identified_nominal(tmp_path), make_task(), 0.5, estimator="kf")


def _ekf_loop(tmp_path, level="none", **options):
    shield = rig_shield(_identified_nominal(tmp_path), make_task(), 0.5, estimator="ekf")
    # the loop's own model (jump checks) a little off the shield's: the filter is the shield's
    return RigLoop(LockstepRig(level, 0), tmp_path / "log.csv", model=Aero2Params(Kpp=2.2e-4),
                   theta_max=math.radians(30), v_scale=24.0, shield=shield, **options)


def test_rig_loop_certifies_from_the_ekf_shields_own_filter(tmp_path):
    """The loop runs the shield's filter (its noise kept, not the preflight's), waits at zero
    volts until its std is within the box, and hands the shield and the controller that
    filter's estimate; full thrust towards the limit never crosses it."""
    loop = _ekf_loop(tmp_path, settle_samples=2)  # too few for the filter to settle
    shield = loop.shield
    handed, filtered, seen = [], [], []
    certify = shield.filter

    def spy(x, action, pending=None):
        handed.append(np.array(x))
        filtered.append(loop.estimator.ekf.x[0].copy())
        return certify(x, action, pending)

    shield.filter = spy
    x0 = loop.open()
    assert loop.estimator.model == shield.params != loop.model
    assert loop.converge_samples > 0  # it waited at zero volts, and logged those samples
    logged = (tmp_path / "log.csv").read_text().splitlines()[1:]
    assert len(logged) == 2 + loop.converge_samples
    try:
        np.testing.assert_array_equal(np.diag(loop.estimator.ekf.r),
                                      np.square(shield.estimate.noise_std))
        assert np.all(np.array(loop.estimator.std()) <= np.array(shield.estimate.std) * (1 + 1e-6))
        np.testing.assert_array_equal(x0, loop.estimator.ekf.x[0])
        thetas = []
        for _ in range(40):
            rec = loop.step(lambda x: (seen.append(np.array(x)), np.array([1.0, -1.0]))[1])
            thetas.append(rec["sample"].theta)
    finally:
        loop.close()
    np.testing.assert_array_equal(np.array(handed), np.array(filtered))
    np.testing.assert_array_equal(np.array(handed), np.array(seen))
    # the estimate is the filter's, not the quantised encoder reading
    assert np.mean([h[0] != t for h, t in zip(handed[1:], thetas)]) > 0.9
    assert loop.interventions > 0 and loop.estimate_wide == 0
    assert max(abs(t) for t in thetas) <= math.radians(30)


def test_rig_loop_stops_where_the_ekf_shields_box_does_not_hold(tmp_path):
    import pytest

    from physafe.rig.loop import SafeStop

    # sensors noisier than the fit (moderate: 0.2 deg = 0.0035 rad against 0.001 rad)
    loop = _ekf_loop(tmp_path, level="moderate")
    with pytest.raises(SafeStop, match="preflight theta noise std") as info:
        loop.open()
    assert info.value.reason == "noise" and loop.rig.stopped
    # the filter switched off by its consistency monitor: the next period stops the rig
    (tmp_path / "b").mkdir()
    loop = _ekf_loop(tmp_path / "b")
    loop.open()
    try:
        loop.step(lambda x: np.zeros(2))
        loop.estimator.ekf.consistent[0] = False
        with pytest.raises(SafeStop, match="failed its consistency monitor") as info:
            loop.step(lambda x: np.zeros(2))
    finally:
        loop.close()
    assert info.value.reason == "estimate" and loop.rig.stopped
    with pytest.raises(ValueError, match="estimator = 'diff': a shield built with "
                                         "estimator='ekf'"):
        _ekf_loop(tmp_path / "b", estimator="diff")


def test_deploy_with_the_ekf_shield_reports_it(tmp_path):
    from physafe.rig.deploy import deploy

    path = _identified_nominal(tmp_path)
    result = deploy("lqi", "lockstep:none:0", tmp_path / "run", seconds=15.0, shield=True,
                    shield_model=path, shield_estimator="ekf")
    assert result["stop"]["reason"] == "completed" and result["violation_rate"] == 0.0
    assert result["shield_estimator"]["estimator"] == "ekf"
    assert result["shield_estimate_wide_rate"] == 0.0 and result["shield_converge_samples"] >= 0
    import pytest

    with pytest.raises(ValueError, match="--shield-estimator ekf: needs --shield"):
        deploy("lqi", "lockstep:none:0", tmp_path / "no", seconds=2.0, shield_estimator="ekf")


def test_a_model_update_moves_the_loops_filter_to_the_new_model(tmp_path):
    """After a model update (rig-finetune) the loop's EKF is the new EKF shield's filter:
    its model, its noise, the estimate and covariance carried over; a new shield built for
    quieter sensors than the preflight measured stops the rig (noise)."""
    import pytest

    from physafe.rig.loop import SafeStop

    loop = _ekf_loop(tmp_path)
    loop.open()
    try:
        for _ in range(5):
            loop.step(lambda x: np.array([0.3, -0.3]))
        before = loop.estimator.ekf
        x, p = before.x.copy(), before.p.copy()
        (tmp_path / "new").mkdir()
        new_shield = rig_shield(_identified_nominal(tmp_path / "new"), make_task(), 0.5,
                                estimator="ekf")
        new_model = Aero2Params(Kpp=2.2e-4)
        new_shield.params = new_model  # as if re-identified (the box is the fixture's)
        loop.replace_models(new_shield, new_model)
        assert loop.shield is new_shield and loop.model == new_model
        assert loop.estimator.model == new_model and loop.estimator.ekf is not before
        np.testing.assert_array_equal(loop.estimator.ekf.x, x)
        np.testing.assert_array_equal(loop.estimator.ekf.p, p)
        np.testing.assert_array_equal(np.diag(loop.estimator.ekf.r),
                                      np.square(new_shield.estimate.noise_std))
        # the new filter predicts with the new model: its next estimate differs from the
        # old filter's on the same sample
        old_next = before.step(x[0], p[0], x[0], np.array([7.2, -7.2]))[0]
        new_next = loop.estimator.ekf.step(x[0], p[0], x[0], np.array([7.2, -7.2]))[0]
        assert not np.allclose(old_next, new_next)
        loop.step(lambda x: np.zeros(2))
        import dataclasses

        quiet = dataclasses.replace(new_shield.estimate, noise_std=(1e-5, 1e-3, 1e-3, 1e-3))
        new_shield.estimate = quiet
        with pytest.raises(SafeStop, match="preflight theta noise std") as info:
            loop.replace_models(new_shield, new_model, loop.new_estimator(new_shield,
                                                                          new_model))
        assert info.value.reason == "noise" and loop.rig.stopped
    finally:
        loop.close()


def test_rig_finetune_refuses_an_ekf_shield_without_an_identified_start(tmp_path):
    import pytest

    from physafe.rig.online import rig_finetune

    with pytest.raises(ValueError, match="--shield-estimator ekf: needs --model-params with "
                                         "identify's fit.json"):
        rig_finetune(str(tmp_path), "lockstep:none:0", tmp_path / "ft", minutes=0.1,
                     shield_estimator="ekf")
