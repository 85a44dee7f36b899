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
