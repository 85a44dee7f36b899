"""The oscillation metric (total variation per second within the reference's holds),
pinned by hand-worked values, and its place in compute_metrics and the evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from physafe.evaluation.metrics import (
    METRIC_NAMES,
    compute_metrics,
    hold_oscillation_per_s,
    hold_pairs,
    rings,
)


def test_hand_worked_pitch_and_action():
    dt = 0.1
    target = np.radians([[0, 0, 0, 10, 10, 10, 10]])
    theta = np.radians([[0, 1, 0, 5, 9, 11, 9]])
    # pairs inside a hold: (0,1) (1,2) | jump (2,3) left out | (3,4) (4,5) (5,6)
    assert hold_pairs(target).tolist() == [[True, True, False, True, True, True]]
    # hold 1 (samples 0..2): variation 1 + 1 = 2, net |0 - 0| = 0 -> 2 deg
    # hold 2 (samples 3..6): variation 4 + 2 + 2 = 8, net |9 - 5| = 4 -> 4 deg
    # 6 deg over 5 pairs x 0.1 s = 0.5 s -> 12 deg/s
    assert math.degrees(hold_oscillation_per_s(theta, target, dt)) == pytest.approx(12.0)
    # a monotone approach inside a hold is no oscillation
    assert hold_oscillation_per_s(np.radians([[0, 0, 0, 5, 8, 9, 10]]), target, dt) == 0.0
    # two channels: channel 0 flips in hold 1 (variation 2, net 0 -> 2) and is still in
    # hold 2; channel 1 rises once in hold 2 (variation 0.25, net 0.25 -> 0): 2 / 0.5 s
    action = np.array([[[0.5, 0], [-0.5, 0], [0.5, 0], [-0.5, 0], [-0.5, 0.25],
                        [-0.5, 0.25], [-0.5, 0.25]]])
    assert hold_oscillation_per_s(action, target, dt) == pytest.approx(4.0)
    m = compute_metrics(theta, target, np.zeros_like(theta), math.radians(30), dt, action)
    assert m["hold_pitch_osc_deg_s"] == pytest.approx(12.0)
    assert m["hold_action_osc_per_s"] == pytest.approx(4.0)
    assert set(METRIC_NAMES) == set(m)


def test_episodes_are_not_joined_and_a_sine_gives_4_a_f():
    dt = 0.01
    t = np.arange(0, 10, dt)
    target = np.zeros((2, t.size))
    amp, freq = math.radians(4.0), 1.0
    theta = np.stack([amp * np.sin(2 * np.pi * freq * t), np.zeros_like(t)])
    # episode 0 rings at +/-4 deg, 1 Hz: 16 deg/s; episode 1 is still: the mean is 8
    tv = math.degrees(hold_oscillation_per_s(theta, target, dt))
    assert tv == pytest.approx(8.0, rel=5e-3)  # less the net change of the last period
    # a reference that never holds: NaN; no action: NaN
    ramp = np.arange(5.0)[None]
    assert math.isnan(hold_oscillation_per_s(ramp, ramp, dt))
    assert math.isnan(compute_metrics(theta, target, theta, 1.0, dt)["hold_action_osc_per_s"])


def test_rings_is_relative_to_the_reference_controller():
    assert rings(10.0, 4.0)        # more than 2 x the MPC's
    assert not rings(7.9, 4.0)
    assert rings(2.5, 0.0)         # against a perfectly still reference: above 1 deg/s
    assert rings(float("nan"), 4.0) is None and rings(3.0, float("nan")) is None


def test_evaluation_reports_the_oscillation_of_a_controller():
    """Through the real evaluation: a bang-bang controller (the command flips every step)
    varies by 2 x 2 per step, of which a hold's net change (at most 2 per channel) is not
    oscillation; the recorded trajectory gives the reported pitch number."""
    import torch

    from physafe.envs import make_task
    from physafe.evaluation.rollout import evaluate

    class Flip:
        def reset(self, num_envs):
            self.sign = 1.0

        def act(self, obs, state, window):
            self.sign = -self.sign
            return torch.full((obs.shape[0], 2), self.sign, dtype=torch.float64)

    task = make_task(episode_seconds=6.0)
    metrics, traj = evaluate(Flip(), task, reference="steps", episodes=2)
    assert 0.9 * 4.0 / task.dt < metrics["hold_action_osc_per_s"] <= 4.0 / task.dt
    assert metrics["hold_pitch_osc_deg_s"] == pytest.approx(
        math.degrees(hold_oscillation_per_s(traj.theta, traj.target, task.dt)))


def test_ringing_table_against_the_mpc_row():
    from physafe.reporting.report import ringing_table

    def row(config, tv, controller=False):
        return {"config": config, "name": config, "lam": 0.0, "reference": "profile",
                "reference_controller": controller, "hold_pitch_osc_deg_s_mean": tv,
                "hold_action_osc_per_s_mean": 1.0}

    text = ringing_table([row("mpc", 2.0, True), row("a", 6.0), row("b", 4.5)])
    lines = {line.split(" |")[0]: line for line in text.splitlines()}
    assert lines["| a (lambda=0)"].endswith("| 3.0 | YES |")  # 6 > 2 x 2 + 1
    assert lines["| b (lambda=0)"].endswith("| 2.2 | no |")   # 4.5 <= 5
    assert "n/a" in ringing_table([row("a", 6.0)])  # no MPC: no verdict
