"""The MPC's state estimator (EKF) and its constraint back-off on noisy sensors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from physafe.controllers.estimator import (
    NIS_LIMIT,
    KalmanEstimator,
    innovation_nis,
    kalman_predict,
    kalman_update,
)
from physafe.envs import BatchedAero2Env
from physafe.envs.task import make_task

try:
    import casadi  # noqa: F401
except ImportError:
    casadi = None
needs_casadi = pytest.mark.skipif(casadi is None, reason="the estimator's model needs casadi")
DEG = math.pi / 180.0


def test_kalman_update_by_hand():
    # diagonal case: K_i = P_i / (P_i + R_i), x = x- + K (y - x-), P = P R / (P + R)
    p_pred = np.diag([1.0, 4.0, 9.0, 16.0])
    r = np.diag([1.0, 1.0, 3.0, 16.0])
    x, p = kalman_update(np.zeros(4), p_pred, np.array([2.0, 5.0, 4.0, 2.0]), r)
    np.testing.assert_allclose(x, [1.0, 4.0, 3.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(p, np.diag([0.5, 0.8, 2.25, 8.0]), rtol=1e-12, atol=1e-15)
    # NIS = sum nu_i^2 / (P_i + R_i) = 4/2 + 25/5 + 16/12 + 4/32
    assert innovation_nis(np.zeros(4), p_pred, np.array([2.0, 5.0, 4.0, 2.0]), r) == \
        pytest.approx(2.0 + 5.0 + 16.0 / 12.0 + 0.125, rel=1e-12)


def test_kalman_update_matches_information_form():
    # independent identity for H = I: P+^-1 = P-^-1 + R^-1, x+ = P+ (P-^-1 x- + R^-1 y)
    rng = np.random.default_rng(3)
    m1, m2 = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    p_pred, r = m1 @ m1.T + 0.1 * np.eye(4), m2 @ m2.T + 0.1 * np.eye(4)
    x_pred, y = rng.normal(size=4), rng.normal(size=4)
    x, p = kalman_update(x_pred, p_pred, y, r)
    p_info = np.linalg.inv(np.linalg.inv(p_pred) + np.linalg.inv(r))
    np.testing.assert_allclose(p, p_info, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(x, p_info @ (np.linalg.solve(p_pred, x_pred)
                                            + np.linalg.solve(r, y)), rtol=1e-9, atol=1e-12)


def test_kalman_predict_by_hand():
    a = np.array([[1.0, 0.1], [0.0, 1.0]])
    x, p = kalman_predict(np.zeros(2), np.diag([1.0, 2.0]), a, np.array([3.0, 4.0]),
                          np.diag([0.5, 0.25]))
    np.testing.assert_allclose(x, [3.0, 4.0])
    # A P A^T = [[1 + 0.02, 0.2], [0.2, 2]] plus Q
    np.testing.assert_allclose(p, [[1.52, 0.2], [0.2, 2.25]], rtol=1e-12)


@needs_casadi
def test_ekf_filters_the_noisy_rate_of_a_plant():
    from physafe.controllers.mpc import discrete_step_function

    noise = (0.2 * DEG, 1.0 * DEG, 2.0, 2.0)
    task = make_task(obs_noise_std=noise)  # the nominal plant, noisy sensors
    env = BatchedAero2Env(1, task, dtype=torch.float64)
    env.reset(seed=0)
    est = KalmanEstimator(discrete_step_function(task.params, task.dt, task.substeps), noise,
                          (0.005 * DEG, 0.1 * DEG, 2.0, 2.0))
    est.reset(1)
    rng = np.random.default_rng(0)
    errors, raw, v = [], [], None
    for k in range(150):
        y = env.measured_state[0].numpy()
        x_hat = est.estimate(0, y, v)
        if k >= 20:  # after the filter's start-up
            errors.append(x_hat - env.physical_state[0].numpy())
            raw.append(y - env.physical_state[0].numpy())
        # a gentle swing (+-50 deg, clear of the end stop, where the model's dF/dx is 0)
        a = np.clip(0.1 * np.sin(0.1 * k) + 0.03 * rng.normal(size=2), -1, 1) * [1, -1]
        v = a * task.params.v_max
        env.step(torch.as_tensor(a[None]))
    err, raw = np.std(errors, axis=0), np.std(raw, axis=0)
    assert err[1] < 0.3 * raw[1]  # the pitch rate: the reason for the filter
    assert err[0] < 0.8 * raw[0]
    # the filter's own pitch std is the right size (Q above the true, zero model error)
    assert 0.3 * err[0] < est.theta_std(0) < 3.0 * err[0]
    assert est.consistent[0] and est.nis_mean[0] < NIS_LIMIT / 2  # the monitor stays quiet


@needs_casadi
def test_monitor_switches_the_filter_off_when_the_model_is_wrong():
    from physafe.controllers.mpc import discrete_step_function

    # the plant applies every command one step late; the filter's model does not know
    noise = (0.2 * DEG, 1.0 * DEG, 2.0, 2.0)
    task = make_task(obs_noise_std=noise, delay_steps=1)
    env = BatchedAero2Env(1, task, dtype=torch.float64)
    env.reset(seed=1)
    est = KalmanEstimator(discrete_step_function(task.params, task.dt, task.substeps), noise,
                          (0.005 * DEG, 0.1 * DEG, 2.0, 2.0))
    est.reset(1)
    v, tripped = None, None
    for k in range(60):
        y = env.measured_state[0].numpy()
        x_hat = est.estimate(0, y, v)
        if tripped is None and not est.consistent[0]:
            tripped = k
        a = np.array([0.3, 0.3]) * (1 if (k // 5) % 2 else -1)  # +-7 V square wave
        v = a * task.params.v_max
        env.step(torch.as_tensor(a[None]))
    assert tripped is not None and tripped < 20
    np.testing.assert_array_equal(x_hat, y)  # from then on: the raw measurement
    assert est.theta_std(0) == pytest.approx(noise[0])  # and the sensor's own std
    est.reset(1)
    assert est.consistent[0]  # a new episode trusts the model again


@needs_casadi
def test_mpc_backoff_computed_by_hand():
    from physafe.controllers import make_controller
    from physafe.evaluation.rollout import rollout

    # exact measurements, but the MPC told they carry 0.1 deg of pitch noise and that its
    # model may be off by a lot (process std 1e3): the filter then trusts the measurement,
    # its posterior covariance is R, and the limit is 30 - 0.05 - 3 x 0.1 = 29.65 deg
    sigma = 0.1 * DEG
    reference = np.concatenate([np.zeros(5), np.full(55, 40.0 * DEG)])
    task = {"reference": reference}
    mpc = make_controller("mpc", task, noise_std=(sigma, 0.5 * DEG, 1.0, 1.0),
                          process_std=(1e3,) * 4)
    traj = rollout(mpc, task)
    assert mpc.backoff(0) == pytest.approx(3.0 * sigma, rel=1e-6)
    theta = traj.theta[0] / DEG
    assert theta.max() == pytest.approx(29.65, abs=0.02)
    assert abs(theta[-10:] - 29.65).max() < 0.02  # it rides the tightened limit
    # without the estimator the same MPC rides 30 - 0.05 deg
    plain = rollout(make_controller("mpc", task), task)
    assert plain.theta[0].max() / DEG == pytest.approx(29.95, abs=0.02)


@needs_casadi
@pytest.mark.parametrize("options, message", [
    ({"noise_std": (0.0, 1.0, 1.0, 1.0)}, r"noise_std = .*4 finite values > 0"),
    ({"noise_std": (1.0, math.nan, 1.0, 1.0)}, r"noise_std = .*4 finite values > 0"),
    ({"noise_std": (1.0, 1.0, 1.0)}, r"noise_std = .*4 finite values"),
    ({"process_std": (-1.0, 1.0, 1.0, 1.0)}, r"process_std = .*4 finite values >= 0"),
    ({"backoff_sigmas": -1.0}, r"backoff_sigmas = -1.0: allowed range \[0.0, 10.0\]"),
])
def test_mpc_estimator_options_refused(options, message):
    from physafe.controllers import make_controller

    with pytest.raises(ValueError, match=message):
        make_controller("mpc", {}, **options)


def test_rest_noise_std_measures_the_plants_noise():
    from physafe.identification.excite import rest_noise_std

    noise = (0.2 * DEG, 1.0 * DEG, 2.0, 3.0)
    got = rest_noise_std({"obs_noise_std": noise}, seconds=20.0)
    np.testing.assert_allclose(got, noise, rtol=0.2)  # 200 samples: std of a std ~5 %
    assert rest_noise_std({}) == (0.0, 0.0, 0.0, 0.0)
