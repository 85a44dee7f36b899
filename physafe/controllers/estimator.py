"""Extended Kalman filter on the controller's own model: a state estimate from noisy sensors.

Why: on a noisy plant the MPC started from the raw measurement misjudges, from a pitch-rate
reading that is off by a few deg/s, when to brake before the limit (issue 9: at ``moderate``
mismatch the pitch-rate noise alone, 1 deg/s, caused all of the identified-model MPC's
violations; the model error caused none). The filter predicts each step with the model
(:func:`physafe.controllers.mpc.discrete_step_function`, the simulator's RK4) and the command
it applied, and corrects with the measurement::

    predict   x- = F(x, v),          P- = A P A^T + Q,   A = dF/dx at (x, v)
    update    K = P- (P- + R)^-1,    x = x- + K (y - x-),   P = (I - K) P- (I - K)^T + K R K^T

Every state is measured (y = x + noise, H = I). ``R = diag(noise_std^2)``: the sensors'
noise (the identification estimates it). ``Q = diag(process_std^2)``: how far one step of
the *model* may be off the plant (model error and unmodelled effects), per control step.
The first measurement initialises x = y, P = R. The covariance update is Joseph's form (stays
symmetric positive definite). All arrays SI: [theta rad, theta_dot rad/s, omega0, omega1
rad/s].

Model validity monitor: a filter is only as good as its model. Each step's normalised
innovation squared ``NIS = (y - x-)^T (P- + R)^-1 (y - x-)`` has mean 4 (the state's size)
while the model and the noise levels are right. Its moving average over ~``NIS_MEMORY``
steps (exponential, weight 1 / NIS_MEMORY) beyond ``NIS_LIMIT`` = 3 x 4 means the model
cannot explain the measurements (at ``severe`` mismatch: an actuation delay and quadratic
thrust that the identified model lacks; the filter then drove the MPC into the end stop):
the row's filter is switched off until the next reset and the raw measurement is returned,
with the sensors' own pitch std as its uncertainty. The average of 10 consistent steps
stays below 12 with overwhelming probability (its std is about 0.65).
"""

from __future__ import annotations

import math

import numpy as np

NOISE_NAMES = ("theta", "theta_dot", "omega0", "omega1")

# Default one-step model error std (SI per 0.1 s control step) when none is given: about 1 %
# of the largest change of each state in one step of the nominal plant at full voltage
# (pitch ~0.5 deg, pitch rate ~10 deg/s, rotor speed ~200 rad/s), i.e. a model identified to
# about 1 % (the identification's typical accuracy on the simulated plants of
# `physafe identify --plant LEVEL`).
DEFAULT_PROCESS_STD = (math.radians(0.005), math.radians(0.1), 2.0, 2.0)
NIS_MEMORY = 10.0  # steps of the innovations' moving average
NIS_LIMIT = 12.0  # 3 x its expected value (4): the model does not explain the data


def innovation_nis(x_pred: np.ndarray, p_pred: np.ndarray, y: np.ndarray,
                   r: np.ndarray) -> float:
    """Normalised innovation squared (y - x-)^T (P- + R)^-1 (y - x-) for H = I."""
    nu = y - x_pred
    return float(nu @ np.linalg.solve(p_pred + r, nu))


def kalman_update(x_pred: np.ndarray, p_pred: np.ndarray, y: np.ndarray,
                  r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Measurement update for y = x + noise (H = I), noise covariance ``r`` (n, n).

    Returns the corrected state (n,) and covariance (n, n) (Joseph form).
    """
    s = p_pred + r
    gain = np.linalg.solve(s.T, p_pred.T).T  # K = P- S^-1 (S symmetric)
    x = x_pred + gain @ (y - x_pred)
    i_k = np.eye(len(x)) - gain
    p = i_k @ p_pred @ i_k.T + gain @ r @ gain.T
    return x, 0.5 * (p + p.T)


def kalman_predict(x: np.ndarray, p: np.ndarray, a: np.ndarray, x_next: np.ndarray,
                   q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time update: the model's step ``x_next`` = F(x, v) and its Jacobian ``a`` = dF/dx."""
    return x_next, a @ p @ a.T + q


class KalmanEstimator:
    """Batched EKF (module docstring) over ``num_envs`` independent rows.

    ``step``: casadi Function (x (4,), v (2,) volts) -> x_next (4,); ``noise_std``,
    ``process_std``: (4,) SI stds (R, Q diagonals).
    """

    def __init__(self, step, noise_std, process_std):
        import casadi

        self.r = np.diag(np.square(np.asarray(noise_std, dtype=float)))
        self.q = np.diag(np.square(np.asarray(process_std, dtype=float)))
        x = casadi.SX.sym("x", 4)
        v = casadi.SX.sym("v", 2)
        nxt = step(x, v)
        self._f = casadi.Function("ekf_step", [x, v], [nxt, casadi.jacobian(nxt, x)])
        self.reset(1)

    def reset(self, num_envs: int) -> None:
        self.x = np.zeros((num_envs, 4))
        self.p = np.zeros((num_envs, 4, 4))
        self.started = np.zeros(num_envs, dtype=bool)
        self.nis_mean = np.full(num_envs, 4.0)  # moving average of the NIS (module)
        self.consistent = np.ones(num_envs, dtype=bool)  # False: filter off (raw y)

    def estimate(self, row: int, y: np.ndarray, v_applied: np.ndarray | None) -> np.ndarray:
        """Fold in measurement ``y`` (4,) after command ``v_applied`` (2,) volts (the one sent
        since the previous call; None or the first call: initialise from ``y``)."""
        if not self.consistent[row]:  # the model failed the monitor: raw measurement
            self.x[row], self.p[row] = y.copy(), self.r.copy()
            return self.x[row].copy()
        if not self.started[row] or v_applied is None:
            self.x[row], self.p[row] = y.copy(), self.r.copy()
            self.started[row] = True
            return self.x[row].copy()
        x_new, p_new, nis = self.step(self.x[row], self.p[row], y, v_applied)
        self.nis_mean[row] += (nis - self.nis_mean[row]) / NIS_MEMORY
        if not self.nis_mean[row] <= NIS_LIMIT:  # (NaN fails too)
            self.consistent[row] = False
            self.x[row], self.p[row] = y.copy(), self.r.copy()
            return self.x[row].copy()
        self.x[row], self.p[row] = x_new, p_new
        return self.x[row].copy()

    def step(self, x: np.ndarray, p: np.ndarray, y: np.ndarray,
             v_applied: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """One predict + update from (x (4,), P (4, 4)) with measurement y and command
        ``v_applied`` volts: (x, P, NIS of the innovation). (The shield's compiled filter,
        :mod:`physafe.shield.estimate`, overrides this with the same equations in C.)"""
        nxt, jac = self._f(x, v_applied)
        x_pred, p_pred = kalman_predict(x, p, np.asarray(jac), np.asarray(nxt).ravel(), self.q)
        nis = innovation_nis(x_pred, p_pred, y, self.r)
        x_new, p_new = kalman_update(x_pred, p_pred, y, self.r)
        return x_new, p_new, nis

    def theta_std(self, row: int) -> float:
        """Std of the pitch estimate, rad (the posterior's; the sensor's with the filter
        off)."""
        return float(math.sqrt(max(self.p[row][0, 0], 0.0)))


__all__ = ["KalmanEstimator", "kalman_update", "kalman_predict", "innovation_nis",
           "DEFAULT_PROCESS_STD", "NIS_LIMIT", "NIS_MEMORY", "NOISE_NAMES"]
