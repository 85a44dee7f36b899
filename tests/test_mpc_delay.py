"""The MPC that plans through an actuation delay (issue 20 part 3): the state it plans from,
its queue of sent commands, and the closed loop on a delayed plant."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from physafe.controllers import make_controller
from physafe.dynamics import rk4_step
from physafe.envs import make_task
from physafe.evaluation.rollout import evaluate


def test_plans_from_the_state_after_the_commands_already_sent(monkeypatch):
    task = make_task(delay_steps=2)
    mpc = make_controller("mpc", task, delay_steps=2)
    mpc.reset(1)
    seen = []

    def fake_solve(row, x0, window):  # what the optimiser is handed, and a known answer
        seen.append((x0.copy(), window.copy()))
        return np.array([0.5, -0.25]) if len(seen) == 1 else np.array([0.1, 0.2])

    monkeypatch.setattr(mpc, "solve", fake_solve)
    x = np.array([0.1, 0.3, 50.0, -20.0])
    window = np.arange(6, dtype=np.float64)[None] * 0.01  # r_0..r_5
    state = torch.as_tensor(x[None])
    out = mpc.act(None, state, torch.as_tensor(window))
    # nothing sent yet: two zero commands queued, so the plan starts two steps ahead
    expect = rk4_step(rk4_step(x, np.zeros(2), task.params), np.zeros(2), task.params)
    np.testing.assert_allclose(seen[0][0], expect, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(seen[0][1], [0.02, 0.03, 0.04, 0.05, 0.05, 0.05])
    np.testing.assert_array_equal(out.numpy(), [[0.5, -0.25]])
    np.testing.assert_array_equal(mpc._pending[0], [[0.0, 0.0], [0.5, -0.25]])
    mpc.act(None, state, torch.as_tensor(window))
    v = task.params.v_max
    expect = rk4_step(rk4_step(x, np.zeros(2), task.params), np.array([0.5, -0.25]) * v,
                      task.params)
    np.testing.assert_allclose(seen[1][0], expect, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(mpc._pending[0], [[0.5, -0.25], [0.1, 0.2]])
    np.testing.assert_array_equal(mpc._applied[0], [0.0, 0.0])  # the oldest zero acted


def test_delay_option_checked():
    with pytest.raises(ValueError, match="delay_steps"):
        make_controller("mpc", make_task(), delay_steps=-1)
    with pytest.raises(ValueError, match="delay_steps"):
        make_controller("mpc", make_task(), delay_steps=1.5)


@pytest.mark.slow  # two MPC runs of the 76 s profile (~20-40 s)
def test_on_a_delayed_plant_only_the_delay_aware_mpc_stays_inside():
    plant = {"delay_steps": 1}
    unaware, _ = evaluate(make_controller("mpc", make_task(**plant)), plant)
    aware, _ = evaluate(make_controller("mpc", make_task(**plant), delay_steps=1), plant)
    # measured: 0.154 of the profile beyond the limit, peak 41 deg, without the delay model
    assert unaware["violation_rate"] > 0.05 and unaware["max_abs_theta_deg"] > 35.0
    assert aware["violation_rate"] == 0.0 and aware["max_abs_theta_deg"] <= 30.0
    assert aware["rmse_safe_deg"] < 0.6 * unaware["rmse_safe_deg"]


def test_plans_through_the_commands_a_shield_sent_not_its_own(monkeypatch):
    """A shield replaced the MPC's command: the next plan starts from the state after the
    command that was sent; a command equal to its own changes nothing."""
    task = make_task(delay_steps=1)
    mpc = make_controller("mpc", task, delay_steps=1)
    mpc.reset(1)
    seen = []

    def fake_solve(row, x0, window):
        seen.append(x0.copy())
        return np.array([0.5, -0.25])

    monkeypatch.setattr(mpc, "solve", fake_solve)
    x = np.array([0.1, 0.3, 50.0, -20.0])
    state, window = torch.as_tensor(x[None]), torch.zeros(1, 6, dtype=torch.float64)
    out = mpc.act(None, state, window)
    mpc.sent(out.numpy())  # what it asked for: no change
    np.testing.assert_array_equal(mpc._pending[0], [[0.5, -0.25]])
    mpc.sent(np.array([[0.2, 0.0]]))  # the shield braked
    np.testing.assert_array_equal(mpc._pending[0], [[0.2, 0.0]])
    mpc.act(None, state, window)
    v = task.params.v_max
    np.testing.assert_allclose(seen[1], rk4_step(x, np.array([0.2, 0.0]) * v, task.params),
                               rtol=1e-12, atol=1e-12)
    assert not np.allclose(seen[1], rk4_step(x, np.array([0.5, -0.25]) * v, task.params))
    with pytest.raises(ValueError, match=r"shape \(1, 2\)"):
        mpc.sent(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        mpc.sent(np.array([[np.nan, 0.0]]))


def test_sent_command_goes_back_through_the_dead_zone_inverse(monkeypatch):
    """With a 0.5 V dead zone (v_max 24 V) the MPC adds 0.5/24 to its planned commands; a
    sent 0.3 is the model's 0.3 - 0.5/24, and a sent -0.01 lies inside the dead zone: 0."""
    from physafe.dynamics import Aero2Params

    task = make_task()
    mpc = make_controller("mpc", task, model_params=Aero2Params(v_deadzone=0.5))
    mpc.reset(1)
    monkeypatch.setattr(mpc, "solve", lambda row, x0, window: np.array([0.4, -0.2]))
    out = mpc.act(None, torch.zeros(1, 4, dtype=torch.float64),
                  torch.zeros(1, 6, dtype=torch.float64))
    np.testing.assert_allclose(out.numpy(), [[0.4 + 0.5 / 24, -0.2 - 0.5 / 24]], rtol=1e-12)
    mpc._a_prev[:] = [0.4, -0.2]  # what the faked solve would have kept
    mpc.sent(out.numpy())
    np.testing.assert_array_equal(mpc._a_prev[0], [0.4, -0.2])
    mpc.sent(np.array([[0.3, -0.01]]))
    np.testing.assert_allclose(mpc._a_prev[0], [0.3 - 0.5 / 24, 0.0], rtol=1e-12, atol=0)
    # full thrust is clipped to 1 after the inverse: sent as asked, the plan's 1 stays
    monkeypatch.setattr(mpc, "solve", lambda row, x0, window: np.array([1.0, 0.0]))
    out = mpc.act(None, torch.zeros(1, 4, dtype=torch.float64),
                  torch.zeros(1, 6, dtype=torch.float64))
    np.testing.assert_array_equal(out.numpy(), [[1.0, 0.0]])
    mpc._a_prev[:] = [1.0, 0.0]
    mpc.sent(out.numpy())
    np.testing.assert_array_equal(mpc._a_prev[0], [1.0, 0.0])


def test_shielded_controller_hands_the_mpc_what_it_sent():
    from physafe.shield import ShieldedController

    class Brake:  # a stand-in filter: always zero volts, one step of delay
        delay_steps = 1
        margin_deg = horizon = 0

        def filter_batch(self, x, proposed, pending):
            zero = torch.zeros_like(proposed)
            return zero, torch.ones(len(proposed), dtype=torch.bool), \
                torch.zeros(len(proposed), dtype=torch.bool)

    task = make_task(delay_steps=1)
    wrapped = ShieldedController(make_controller("mpc", task, delay_steps=1), Brake())
    wrapped.reset(1)
    x = torch.as_tensor([[0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    window = torch.full((1, 6), 0.3, dtype=torch.float64)  # a target above: it thrusts
    wrapped.act(None, x, window)
    np.testing.assert_array_equal(wrapped.controller._pending[0], [[0.0, 0.0]])
    alone = make_controller("mpc", task, delay_steps=1)  # what it asked for: thrust
    alone.reset(1)
    asked = alone.act(None, x, window).numpy()
    assert np.abs(asked).max() > 0.1
    np.testing.assert_array_equal(alone._pending[0], asked)
