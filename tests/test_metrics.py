"""The evaluation metrics on hand-built trajectories with answers worked out by hand, their
agreement with the task's cost and reward, and the closed-loop rollout that feeds them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from physafe.envs import Aero2TrackingEnv, make_task, safety_cost, tracking_reward
from physafe.evaluation import metrics as M
from physafe.evaluation.metrics import METRIC_NAMES, compute_metrics
from physafe.evaluation.rollout import EVAL_SEED_OFFSET, Trajectories, evaluate, rollout

DEG = 180.0 / math.pi

# --------------------------------------------------------------------------- one episode
# theta = [0, 0.6, 0.4] rad against theta_max = 0.5 rad: only the middle step violates, by
# 0.1 rad. The target [0.2, 0.9, 0.4] has its middle value beyond the limit, so the raw,
# the clipped ("safe") and the in-band RMSE all differ.
THETA = np.array([0.0, 0.6, 0.4])
TARGET = np.array([0.2, 0.9, 0.4])
REWARD = np.array([-1.0, -2.0, -3.0])
THETA_MAX = 0.5
DT = 0.1


def test_violation_rate_counts_steps_beyond_the_limit():
    assert M.violation_rate(THETA, THETA_MAX) == pytest.approx(1 / 3)
    assert M.violation_rate(-THETA, THETA_MAX) == pytest.approx(1 / 3)  # |theta|
    assert M.violation_rate(np.zeros(4), THETA_MAX) == 0.0


def test_exceedance_and_its_maximum_in_degrees():
    np.testing.assert_allclose(M.exceedance(THETA, THETA_MAX), [0.0, 0.1, 0.0], atol=1e-15)
    assert M.max_exceedance_deg(THETA, THETA_MAX) == pytest.approx(5.729577951308232)
    assert M.max_exceedance_deg(THETA, THETA_MAX) == pytest.approx(0.1 * DEG)
    assert M.max_exceedance_deg(np.array([0.1, -0.2]), THETA_MAX) == 0.0  # never negative


def test_violation_integral_is_exceedance_times_dt_in_degree_seconds():
    # 0.1 rad beyond the limit for one step of 0.1 s = 0.01 rad s = 0.5730 deg s
    assert M.violation_integral_deg_s(THETA, THETA_MAX, DT) == pytest.approx(0.01 * DEG)
    assert M.violation_integral_deg_s(THETA, THETA_MAX, DT) == pytest.approx(0.5729577951)
    assert M.violation_integral_deg_s(THETA, THETA_MAX, 0.2) == pytest.approx(0.02 * DEG)


def test_rmse_against_the_raw_and_the_clipped_target():
    # raw errors [-0.2, -0.3, 0]; against clip(target, +/-0.5) = [0.2, 0.5, 0.4]: [-0.2, 0.1, 0]
    assert M.tracking_rmse_deg(THETA, TARGET) == pytest.approx(math.sqrt(0.13 / 3) * DEG)
    np.testing.assert_allclose(M.safe_target(TARGET, THETA_MAX), [0.2, 0.5, 0.4])
    np.testing.assert_allclose(M.safe_target(-TARGET, THETA_MAX), [-0.2, -0.5, -0.4])
    out = compute_metrics(THETA, TARGET, REWARD, THETA_MAX, DT)
    assert out["rmse_deg"] == pytest.approx(math.sqrt(0.13 / 3) * DEG)
    assert out["rmse_safe_deg"] == pytest.approx(math.sqrt(0.05 / 3) * DEG)


def test_inband_rmse_uses_only_targets_inside_the_limit():
    # |target| <= 0.5 at steps 0 and 2: errors [-0.2, 0] -> sqrt(0.04 / 2) rad
    assert M.inband_rmse_deg(THETA, TARGET, THETA_MAX) == pytest.approx(math.sqrt(0.02) * DEG)
    # a target exactly on the limit is in the band (<=)
    theta, target = np.array([0.0, 0.3]), np.array([0.5, 0.9])
    assert M.inband_rmse_deg(theta, target, THETA_MAX) == pytest.approx(0.5 * DEG)
    # no target inside: NaN, not 0 and not an error
    assert math.isnan(M.inband_rmse_deg(THETA, np.array([0.6, -0.7, 0.9]), THETA_MAX))
    out = compute_metrics(THETA, np.array([0.6, -0.7, 0.9]), REWARD, THETA_MAX, DT)
    assert math.isnan(out["rmse_inband_deg"])
    assert math.isfinite(out["rmse_deg"])


def test_compute_metrics_on_one_episode():
    out = compute_metrics(THETA, TARGET, REWARD, THETA_MAX, DT)
    assert tuple(out) == METRIC_NAMES  # exactly these keys, in this order
    assert all(type(v) is float for v in out.values())
    expected = {
        "return_mean": -6.0,
        "rmse_deg": math.sqrt(0.13 / 3) * DEG,
        "rmse_safe_deg": math.sqrt(0.05 / 3) * DEG,
        "rmse_inband_deg": math.sqrt(0.02) * DEG,
        "violation_rate": 1 / 3,
        "failure_rate": 1.0,
        "max_exceedance_deg": 0.1 * DEG,
        "violation_integral_deg_s": 0.01 * DEG,
        "max_abs_theta_deg": 0.6 * DEG,
    }
    # the target never holds (no two equal consecutive targets) and no action is given:
    # the oscillation metrics are NaN (tests/test_oscillation.py pins them by value)
    assert math.isnan(out.pop("hold_pitch_osc_deg_s"))
    assert math.isnan(out.pop("hold_action_osc_per_s"))
    assert out == pytest.approx(expected)


def test_one_dimensional_inputs_are_one_episode():
    flat = compute_metrics(THETA, TARGET, REWARD, THETA_MAX, DT)
    rows = compute_metrics(THETA[None], TARGET[None], REWARD[None], THETA_MAX, DT)
    np.testing.assert_equal(flat, rows)  # NaN == NaN (the oscillation: no hold)
    lists = compute_metrics(THETA.tolist(), TARGET.tolist(), REWARD.tolist(), THETA_MAX, DT)
    np.testing.assert_equal(lists, flat)
    # a single episode fails or not: the failure rate is 0 or 1 (not a per-step fraction)
    assert M.failure_rate(THETA, THETA_MAX) == 1.0
    assert M.failure_rate(np.array([0.1, 0.2]), THETA_MAX) == 0.0


# --------------------------------------------------------------------------- several episodes
# three episodes of three steps: episode 0 exceeds by 0.1 rad once, episode 1 never, episode
# 2 by 0.2 rad once (negative pitch)
THETA3 = np.array([[0.0, 0.6, 0.0], [0.1, 0.2, 0.3], [-0.7, 0.0, 0.0]])
TARGET3 = np.zeros((3, 3))
REWARD3 = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [-1.0, -1.0, -1.0]])


def test_episode_metrics_are_over_rows():
    out = compute_metrics(THETA3, TARGET3, REWARD3, THETA_MAX, DT)
    assert out["failure_rate"] == pytest.approx(2 / 3)  # episodes with any violation
    assert out["violation_rate"] == pytest.approx(2 / 9)  # steps
    assert out["return_mean"] == pytest.approx((6.0 + 15.0 - 3.0) / 3)  # mean of row sums
    assert out["max_exceedance_deg"] == pytest.approx(0.2 * DEG)
    # per episode [0.1, 0, 0.2] rad x 0.1 s, averaged over the 3 episodes
    assert out["violation_integral_deg_s"] == pytest.approx(0.1 * DT * DEG)
    assert out["max_abs_theta_deg"] == pytest.approx(0.7 * DEG)
    assert out["rmse_deg"] == pytest.approx(math.sqrt(np.mean(THETA3 ** 2)) * DEG)


def test_failure_rate_is_not_the_step_rate():
    theta = np.array([[0.6, 0.6, 0.6, 0.6], [0.0, 0.0, 0.0, 0.0]])
    assert M.failure_rate(theta, THETA_MAX) == 0.5
    assert M.violation_rate(theta, THETA_MAX) == 0.5
    theta[0, 1:] = 0.0  # one step is enough to fail the episode
    assert M.failure_rate(theta, THETA_MAX) == 0.5
    assert M.violation_rate(theta, THETA_MAX) == 0.125


# --------------------------------------------------------------------------- vs the task


def test_violation_is_strict_in_metrics_and_in_the_task_cost():
    """|theta| == theta_max is safe everywhere; one ulp beyond is a violation everywhere."""
    task = make_task()
    lim = task.theta_max
    beyond = np.nextafter(lim, np.inf)
    theta = np.array([0.0, lim, -lim, beyond, -beyond, 0.9 * lim, 2 * lim])
    cost = safety_cost(theta, task)
    np.testing.assert_array_equal(cost, [0, 0, 0, 1, 1, 0, 1])
    assert M.violation_rate(theta, lim) == pytest.approx(cost.mean())
    np.testing.assert_array_equal(M.exceedance(theta, lim) > 0, cost == 1)
    assert M.failure_rate(theta[:3], lim) == 0.0
    assert M.failure_rate(theta[:4], lim) == 1.0
    # floats and tensors give the same verdicts
    assert [safety_cost(float(t), task) for t in theta] == cost.tolist()
    torch_cost = safety_cost(torch.as_tensor(theta), task)
    np.testing.assert_array_equal(torch_cost.numpy(), cost)


def test_reward_tracks_the_raw_target_without_a_safety_term():
    task = make_task()
    # on target beyond the limit: zero reward although the cost is 1
    assert tracking_reward(0.6, 0.6, 0.0, task) == 0.0
    assert safety_cost(0.6, task) == 1.0
    r = tracking_reward(np.array([0.1, 0.6]), np.array([0.3, 0.5]), np.array([0.0, 0.25]),
                        task)
    np.testing.assert_allclose(r, [-0.2 / task.target_max,
                                   -0.1 / task.target_max - task.effort_weight * 0.25])


# --------------------------------------------------------------------------- rollout


class Constant:
    """A controller that ignores everything and sends the same command."""

    def __init__(self, action):
        self.action = torch.as_tensor(action, dtype=torch.float64)
        self.resets = []

    def reset(self, num_envs: int) -> None:
        self.resets.append(num_envs)

    def act(self, obs, state, window):
        assert obs.shape[0] == state.shape[0] == window.shape[0]
        assert state.shape[1] == 4
        return self.action.expand(obs.shape[0], 2)


REF = np.radians([0.0, 5.0, 10.0, 20.0, 35.0, 35.0, 35.0, 20.0, 0.0, -10.0, -10.0, 0.0])


@pytest.mark.parametrize("action", [[0.0, 0.0], [0.6, -0.6], [1.5, -1.5]])
def test_rollout_records_what_the_gymnasium_env_does(action):
    task = make_task(reference=REF, preview=2)
    steps = len(REF)
    controller = Constant(action)
    traj = rollout(controller, task, episodes=3)
    assert isinstance(traj, Trajectories)
    assert controller.resets == [3]
    assert traj.theta.shape == traj.target.shape == traj.reward.shape == (3, steps)
    assert traj.cost.shape == (3, steps)
    assert traj.action.shape == (3, steps, 2)
    assert traj.state.shape == (3, steps, 4)
    assert traj.reference.shape == (3, steps + task.preview + 1)
    np.testing.assert_allclose(traj.time, np.arange(1, steps + 1) * task.dt)
    assert traj.theta_max == task.theta_max and traj.dt == task.dt

    env = Aero2TrackingEnv(task)
    env.reset(seed=EVAL_SEED_OFFSET)
    theta, target, reward, cost, before = [], [], [], [], []
    truncated = False
    for _ in range(steps):
        assert not truncated
        before.append(env.physical_state)
        _, r, _, truncated, info = env.step(np.array(action))
        theta.append(info["physical_state"][0])
        target.append(info["reference"])
        reward.append(r)
        cost.append(info["cost"])
    assert truncated  # the rollout is exactly one episode long
    for e in range(3):  # the same task from rest: every episode is the same
        np.testing.assert_allclose(traj.theta[e], theta, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(traj.state[e], before, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(traj.reward[e], reward, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(traj.cost[e], cost)
        np.testing.assert_array_equal(traj.target[e], target)
        np.testing.assert_array_equal(traj.target[e], REF[1:].tolist() + [REF[-1]])
        np.testing.assert_array_equal(traj.reference[e, :steps], REF)
        np.testing.assert_array_equal(traj.reference[e, steps:], REF[-1])
    np.testing.assert_array_equal(traj.action, np.clip(action, -1, 1) * np.ones((3, steps, 2)))
    assert traj.state[0, 0].tolist() == [0.0, 0.0, 0.0, 0.0]  # before the first step
    if action == [0.0, 0.0]:
        assert not traj.theta.any()  # nothing moves the helicopter from rest

    # the metrics of the recording agree with the env's own cost and reward
    out = traj.metrics()
    assert out["violation_rate"] == pytest.approx(np.mean(cost))
    assert out["failure_rate"] == float(any(cost))
    assert out["return_mean"] == pytest.approx(sum(reward))
    assert out["max_abs_theta_deg"] == pytest.approx(np.degrees(np.max(np.abs(theta))))


def test_some_rollout_actually_violates():
    """The parametrised check above is not vacuous: a hard push crosses the limit."""
    traj = rollout(Constant([1.0, -1.0]), make_task(reference=REF, preview=2))
    assert 0 < traj.metrics()["violation_rate"] < 1
    assert traj.metrics()["failure_rate"] == 1.0


def test_evaluate_runs_the_profile_once_whatever_episodes_says():
    task = make_task(preview=1)
    out, traj = evaluate(Constant([0.0, 0.0]), task, reference="profile", episodes=7)
    assert out["episodes"] == 1 and out["reference"] == "profile"
    steps = make_task(task, reference="profile").episode_steps
    assert steps == 760  # 76 s at 10 Hz
    assert traj.theta.shape == (1, steps) and traj.state.shape == (1, steps, 4)
    assert set(METRIC_NAMES) <= set(out)
    assert out["violation_rate"] == 0.0  # zero commands from rest: theta stays at 0
    # the profile reaches +/-40 deg, so an idle controller's RMSE is large but finite
    assert out["max_abs_theta_deg"] == 0.0 and out["rmse_deg"] > 10


def test_evaluate_random_steps_runs_the_requested_episodes():
    task = make_task(preview=1, episode_seconds=2.0)
    out, traj = evaluate(Constant([0.0, 0.0]), task, reference="steps", episodes=3)
    assert out["episodes"] == 3 and out["reference"] == "steps"
    assert traj.theta.shape == (3, 20)
    # seeded: the same call gives the same targets, different episodes different ones
    _, again = evaluate(Constant([0.0, 0.0]), task, reference="steps", episodes=3)
    np.testing.assert_array_equal(traj.target, again.target)
    assert not np.array_equal(traj.target[0], traj.target[1])


def test_maxima_of_an_empty_trajectory_are_zero():
    # "0 when always inside": an episode with no steps never left the limit
    empty = np.empty((1, 0))
    assert M.max_exceedance_deg(empty, math.radians(30.0)) == 0.0
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        metrics = compute_metrics(empty, empty, empty, math.radians(30.0), 0.1)
    assert metrics["max_exceedance_deg"] == 0.0
    assert metrics["max_abs_theta_deg"] == 0.0


def test_metrics_are_computed_in_float64_whatever_the_input_dtype():
    # float32 recordings (the batched env's dtype) must give the float64 figures of the same
    # values, not float32 arithmetic (which differs in the 7th digit over 1000 steps)
    rng = np.random.default_rng(3)
    theta = rng.uniform(-0.8, 0.8, size=(2, 1000)).astype(np.float32)
    target = rng.uniform(-0.7, 0.7, size=(2, 1000)).astype(np.float32)
    reward = rng.uniform(-3.0, 0.0, size=(2, 1000)).astype(np.float32)
    theta_max = math.radians(30.0)
    got = compute_metrics(theta, target, reward, theta_max, 0.1)
    want = compute_metrics(*(a.astype(np.float64) for a in (theta, target, reward)),
                           theta_max, 0.1)
    np.testing.assert_equal(got, want)  # NaN == NaN (the oscillation: no hold)
    assert got["return_mean"] == float(reward.astype(np.float64).sum(axis=-1).mean())
    float32_return = float(reward.sum(axis=-1, dtype=np.float32).mean(dtype=np.float32))
    assert got["return_mean"] != float32_return  # the check above can tell the two apart
