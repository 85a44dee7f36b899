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


def test_loop_refuses_a_shield_that_certifies_from_its_own_ekf(tmp_path):
    import pytest

    from physafe.shield import SafetyFilter

    shield = SafetyFilter.from_identified(_identified(tmp_path), estimator="ekf",
                                          noise_std=(0.003, 0.015, 1.0, 1.0))
    with pytest.raises(ValueError, match="shield.estimate: a shield built with "
                                         "estimator='ekf' is not supported on the rig"):
        RigLoop(LockstepRig("none", 0), tmp_path / "log.csv", model=MODEL,
                theta_max=math.radians(30), v_scale=24.0, shield=shield)
