"""The shield's backup controller and its terminal set, both derived from the model.

Backup law (a time-invariant state feedback, so the invariance argument of
:mod:`physafe.shield.filter` holds)::

    a_b(x) = clip(-K x, -1, 1)        x = [theta, theta_dot, omega0, omega1] (SI), a in [-1, 1]^2

``K`` (2, 4) is the discrete LQR gain of the model's RK4 step linearised at rest
(:func:`physafe.controllers.lqi.discrete_linearisation`, the simulator's own integrator, no
retyped equation). The weights ``q = (10, 1, 1e-6, 1e-6)`` on (theta, theta_dot, omega0,
omega1) and ``r = 0.1`` per normalised action make the gain high (K_theta ~ 3.8 /rad,
K_rate ~ 3.4 s/rad): at 0.3 rad/s the command already saturates, so the backup brakes with
full reverse voltage and then returns the bar to 0 without overshoot. The rotor-speed
columns of K anticipate the 0.165 s rotor lag (a spinning rotor keeps pushing after its
voltage reverses).

Terminal set ``C_T = {x : x^T P x <= c}`` with P the Riccati solution, so that
``V(x) = x^T P x`` is a Lyapunov function of the linear closed loop ``A_cl = A - B K``:
``V(A_cl x) = V(x) - x^T (Q + K^T R K) x <= (1 - lam) V(x)``. ``c`` is the largest level
whose ellipsoid lies (i) inside the unsaturated region ``|k_i x| <= 1`` of both rows, so
the clip is inactive and the law is exactly linear there, and (ii) inside
``|theta| <= theta_limit``; then it is shrunk until (iii) the *nonlinear* model step
decreases V on samples of the ellipsoid's surface and interior: inside C_T the only
nonlinearity is gravity's ``sin(theta) - theta = O(theta^3)`` (the end stop at 70 deg is far
away; thrust is linear in the model), a remainder that shrinks faster than the linear
decrease towards the origin, so a level where the sampled decrease holds with slack is
invariant. (iii) is a numerical check, not a proof; the tests repeat it with Hypothesis.
The model must have linear symmetric thrust (``thrust_quadratic = False``,
``reverse_thrust_ratio = 1``): those are plant effects the margin absorbs.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from physafe.dynamics import Aero2Params, rk4_components
from physafe.dynamics.model import SCALAR_OPS

BACKUP_Q = (10.0, 1.0, 1e-6, 1e-6)  # theta [1/rad^2], rate [s^2/rad^2], rotors [s^2/rad^2]
BACKUP_R = 0.1  # per normalised action
DECREASE_SAMPLES = 2000  # sampled points of the terminal-set check (iii)


class BackupController:
    """``a_b(x) = clip(-K x, -1, 1)`` and its invariant terminal set (module docstring).

    params: the model; theta_limit: rad, the bound the terminal set must respect.
    """

    def __init__(self, params: Aero2Params, theta_limit: float, dt: float, substeps: int,
                 q=BACKUP_Q, r: float = BACKUP_R):
        from physafe.controllers.lqi import discrete_linearisation

        if params.thrust_quadratic or params.reverse_thrust_ratio != 1.0:
            raise ValueError(
                "shield model: thrust_quadratic must be False and reverse_thrust_ratio 1.0 "
                f"(got {params.thrust_quadratic!r}, {params.reverse_thrust_ratio!r}); the "
                "backup's terminal set needs linear thrust; cover those plant effects with "
                "the margin")
        self.params, self.dt, self.substeps = params, dt, substeps
        a_mat, b_mat = discrete_linearisation(params, dt, substeps)
        b_mat = b_mat * params.v_max  # the input is the normalised action a = V / v_max
        q_mat, r_mat = np.diag(np.asarray(q, dtype=np.float64)), r * np.eye(2)
        p_mat = scipy.linalg.solve_discrete_are(a_mat, b_mat, q_mat, r_mat)
        self.K = np.linalg.solve(r_mat + b_mat.T @ p_mat @ b_mat, b_mat.T @ p_mat @ a_mat)
        self.P = p_mat
        p_inv = np.linalg.inv(p_mat)
        levels = [1.0 / float(k @ p_inv @ k) for k in self.K]  # (i) unsaturated
        levels.append(theta_limit ** 2 / float(p_inv[0, 0]))  # (ii) inside the limit
        self.level = min(levels)
        self._shrink_until_decreasing()
        self._k = tuple(tuple(float(v) for v in row) for row in self.K)
        self._p = tuple(tuple(float(v) for v in row) for row in self.P)

    def _shrink_until_decreasing(self) -> None:
        """(iii): halve the level until V decreases on sampled surface and interior points."""
        rng = np.random.default_rng(0)
        directions = rng.normal(size=(DECREASE_SAMPLES, 4))
        radii = np.concatenate([np.ones(DECREASE_SAMPLES // 2),
                                rng.uniform(0.05, 1.0, DECREASE_SAMPLES - DECREASE_SAMPLES // 2)])
        chol = np.linalg.cholesky(np.linalg.inv(self.P))
        for _ in range(20):
            unit = directions / np.sqrt(np.einsum("ni,ij,nj->n", directions @ chol.T,
                                                  self.P, directions @ chol.T))[:, None]
            x = (unit @ chol.T) * (radii * math.sqrt(self.level))[:, None]
            nxt = self.step_numpy(x)
            v0 = np.einsum("ni,ij,nj->n", x, self.P, x)
            v1 = np.einsum("ni,ij,nj->n", nxt, self.P, nxt)
            if np.all(v1 <= 0.999 * v0):
                return
            self.level *= 0.5
        raise RuntimeError("shield: no invariant terminal set found for this model")

    def step_numpy(self, x: np.ndarray) -> np.ndarray:
        """One closed-loop model step under the backup, x: (n, 4) -> (n, 4)."""
        a = np.clip(-x @ self.K.T, -1.0, 1.0)
        v = self.params.v_max * a
        out = rk4_components(tuple(x.T), (v[:, 0], v[:, 1]), self.params, self.dt,
                             self.substeps)
        return np.stack(out, axis=-1)

    def action(self, x: tuple) -> tuple[float, float]:
        """Backup action for one state (4 floats), two floats in [-1, 1]."""
        th, q, w0, w1 = x
        out = []
        for k in self._k:
            a = -(k[0] * th + k[1] * q + k[2] * w0 + k[3] * w1)
            out.append(-1.0 if a < -1.0 else (1.0 if a > 1.0 else a))
        return out[0], out[1]

    def in_terminal(self, x: tuple) -> bool:
        """Whether one state (4 floats) lies in the invariant terminal set C_T."""
        p = self._p
        v = 0.0
        for i in range(4):
            row = p[i]
            v += x[i] * (row[0] * x[0] + row[1] * x[1] + row[2] * x[2] + row[3] * x[3])
        return v <= self.level

    def step(self, x: tuple) -> tuple:
        """One closed-loop model step under the backup, for one state (4 floats)."""
        a0, a1 = self.action(x)
        v = self.params.v_max
        return rk4_components(x, (v * a0, v * a1), self.params, self.dt, self.substeps,
                              SCALAR_OPS)
