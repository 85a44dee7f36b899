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

Any identified model (issue 20). The gain is designed on :func:`design_model`, a linear
symmetric-thrust copy of the model: the dead zone and Coulomb friction removed (at rest the
dead zone leaves the linearised input gain at zero and the smoothed friction sign a huge
damping; both are bounded effects, not the dynamics the gain must fight), quadratic thrust
replaced by its secant gain at half the full rotor speed, and the thrust gain averaged over
forward and (weaker) reverse thrust; per-rotor gains and time constants stay. Check (iii)
then runs on the model itself *with* its effects, and, given ``check_models`` and
``noise_radius``, on every one of those models and with the backup acting on a measurement
off by any corner of the noise box: the level is the largest (shrinking by 0.7) at which
``V(next) <= 0.999 level`` on every sample (invariance of C_T, not decrease: with a dead
zone or friction the bar need not converge to exactly 0).

Spinning operating point (issue 20, ``severe`` plants). With quadratic thrust
``F = kf w|w|`` a rotor at rest has no thrust gain (dF/dw = 2 kf |w| = 0), and a dead zone
swallows the small commands the linear law gives near 0: about the origin the backup has no
authority, and no level passes (iii) (shrinking the set makes it worse: the effects do not
shrink with it). Where the at-rest construction fails on such a model, K, P and C_T are
built about ``x_eq = (0, 0, w, w)``, both rotors spinning forward at one speed (no torque),
rotor 0's command half-way from ``a_lo = (dead zone + 0.5 V) / v_max`` to full voltage
(:func:`spinning_point`): the linearisation of the model itself (Coulomb friction removed,
as above) at that point, the law ``a_b(x) = clip(a_eq - K (x - x_eq), -1, 1)`` and
``C_T = {(x - x_eq)^T P (x - x_eq) <= c}``, level (i) keeping each command within
[a_lo, 1] (rotors forward, clear of the dead zone and of the weak reverse thrust), then
(ii) and (iii) as above. The bar is held at 0 by differential thrust on two spinning
rotors, as a multirotor hovers. A model that admits a set at rest keeps it (bit for bit).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from physafe.controllers.lqi import design_model
from physafe.dynamics import Aero2Params, rk4_components
from physafe.dynamics.model import SCALAR_OPS

BACKUP_Q = (10.0, 1.0, 1e-6, 1e-6)  # theta [1/rad^2], rate [s^2/rad^2], rotors [s^2/rad^2]
BACKUP_R = 0.1  # per normalised action
DECREASE_SAMPLES = 2000  # sampled points of the terminal-set check (iii)
SPIN_FRACTION = 0.5  # rotor 0's command at the spinning point: mid-way from a_lo to 1
SPIN_GUARD_VOLTS = 0.5  # V above the dead zone that the lowest command keeps


def backup_law(x, k, ops, k0=None):
    """``clip(-K x, -1, 1)`` (``k0``: ``clip(k0 - K x, -1, 1)``, the law about a spinning
    operating point, k0 = a_eq + K x_eq): the backup's two normalised actions for x =
    (theta, theta_dot, omega0, omega1) SI, components of any kind of number ``ops`` handles
    (floats, arrays, CasADi symbols); k: K as two 4-tuples of floats, k0: two floats or
    None. Written once: the scalar, vectorised and compiled certificates all evaluate these
    lines."""
    th, q, w0, w1 = x
    if k0 is None:
        return tuple(ops.clip(-(r[0] * th + r[1] * q + r[2] * w0 + r[3] * w1), -1.0, 1.0)
                     for r in k)
    return tuple(ops.clip(c - (r[0] * th + r[1] * q + r[2] * w0 + r[3] * w1), -1.0, 1.0)
                 for r, c in zip(k, k0))


def lyapunov(x, p, centre=None):
    """``V(x) = x^T P x`` (p: P as four 4-tuples of floats; ``centre``: V(x - centre), four
    floats or None), summed row by row in one fixed order (the same bits for floats, arrays
    and the compiled certificate)."""
    if centre is not None:
        x = tuple(x[i] - centre[i] for i in range(4))
    v = 0.0
    for i in range(4):
        row = p[i]
        v = v + x[i] * (row[0] * x[0] + row[1] * x[1] + row[2] * x[2] + row[3] * x[3])
    return v


def spinning_point(params: Aero2Params, fraction: float = SPIN_FRACTION
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """(x_eq (4,) SI, a_eq (2,) normalised, a_lo): the bar at 0 with both rotors spinning
    forward at one speed (no torque), rotor 0's command ``fraction`` of the way from a_lo to
    full voltage. a_lo = (dead zone + SPIN_GUARD_VOLTS) / v_max: above it a rotor's voltage
    clears the dead zone, so it spins forward (no reverse thrust) with thrust gain
    2 kf w (quadratic) or Kpp (linear) > 0, where at rest a quadratic rotor has none."""
    v_max, dz = params.v_max, params.v_deadzone
    a_lo = (dz + SPIN_GUARD_VOLTS) / v_max
    a0 = a_lo + fraction * (1.0 - a_lo)
    w = params.K * (a0 * v_max - dz)
    a1 = (dz + w / (params.K * params.K1_scale)) / v_max  # rotor 1 at the same speed
    return np.array([0.0, 0.0, w, w]), np.array([a0, a1]), a_lo


class BackupController:
    """``a_b(x) = clip(-K x, -1, 1)`` and its invariant terminal set (module docstring).

    params: the model; theta_limit: rad, the bound the terminal set must respect.
    """

    def __init__(self, params: Aero2Params, theta_limit: float, dt: float, substeps: int,
                 q=BACKUP_Q, r: float = BACKUP_R, check_models=(), noise_radius=None,
                 spin: bool | None = None):
        self.params, self.dt, self.substeps = params, dt, substeps
        self.theta_limit, self.q, self.r = theta_limit, q, r
        self.check_models = (params, *check_models)
        self.noise_radius = None if noise_radius is None else np.asarray(noise_radius,
                                                                         dtype=np.float64)
        # at rest first (every model that admits a set there keeps it); else, on a model
        # with a dead zone or quadratic thrust (no thrust gain at rest), about the spinning
        # point (module docstring)
        can_spin = params.v_deadzone > 0.0 or params.thrust_quadratic
        tries = (False,) if spin is False else (True,) if spin else \
            ((False, True) if can_spin else (False,))
        for i, spinning in enumerate(tries):
            self._design(spinning)
            try:
                self._shrink_until_invariant()
                break
            except RuntimeError:
                if i == len(tries) - 1:
                    raise
        self._k = tuple(tuple(float(v) for v in row) for row in self.K)
        self._p = tuple(tuple(float(v) for v in row) for row in self.P)
        self._k0 = None if not self.spinning else tuple(float(v) for v in self.k0)
        self._c = None if not self.spinning else tuple(float(v) for v in self.x_eq)

    def _design(self, spinning: bool) -> None:
        """K, P and the starting level (i), (ii), at rest or about the spinning point."""
        from physafe.controllers.lqi import discrete_linearisation

        params, theta_limit = self.params, self.theta_limit
        self.spinning = spinning
        if spinning:
            # the model itself, less the Coulomb friction (its smoothed sign is a huge
            # damping at q = 0); about the point both rotors spin forward, it is smooth
            self.design = params.replace(Dc=0.0)
            self.x_eq, self.a_eq, a_lo = spinning_point(params)
            a_mat, b_mat = discrete_linearisation(self.design, self.dt, self.substeps,
                                                  self.x_eq, self.a_eq * params.v_max)
            room = np.minimum(1.0 - self.a_eq, self.a_eq - a_lo)  # to full / to a_lo
        else:
            self.design = design_model(params)
            self.x_eq, self.a_eq = np.zeros(4), np.zeros(2)
            a_mat, b_mat = discrete_linearisation(self.design, self.dt, self.substeps)
            room = np.ones(2)
        b_mat = b_mat * params.v_max  # the input is the normalised action a = V / v_max
        q_mat, r_mat = np.diag(np.asarray(self.q, dtype=np.float64)), self.r * np.eye(2)
        p_mat = scipy.linalg.solve_discrete_are(a_mat, b_mat, q_mat, r_mat)
        self.K = np.linalg.solve(r_mat + b_mat.T @ p_mat @ b_mat, b_mat.T @ p_mat @ a_mat)
        self.P = p_mat
        self.k0 = self.a_eq + self.K @ self.x_eq
        p_inv = np.linalg.inv(p_mat)
        # (i) unsaturated (and, spinning, above a_lo)
        levels = [float(h) ** 2 / float(k @ p_inv @ k) for k, h in zip(self.K, room)]
        levels.append(theta_limit ** 2 / float(p_inv[0, 0]))  # (ii) inside the limit
        self.level = min(levels)

    def _samples(self) -> np.ndarray:
        """(n, 4) unit-level points: half on the ellipsoid's surface, half inside."""
        rng = np.random.default_rng(0)
        directions = rng.normal(size=(DECREASE_SAMPLES, 4))
        radii = np.concatenate([np.ones(DECREASE_SAMPLES // 2),
                                rng.uniform(0.05, 1.0, DECREASE_SAMPLES - DECREASE_SAMPLES // 2)])
        chol = np.linalg.cholesky(np.linalg.inv(self.P))
        y = directions @ chol.T
        unit = y / np.sqrt(np.einsum("ni,ij,nj->n", y, self.P, y))[:, None]
        return unit * radii[:, None]

    def _shrink_until_invariant(self) -> None:
        """(iii): shrink the level until V(next) <= 0.999 level on every sample, for every
        check model and measurement-noise corner (module docstring)."""
        unit = self._samples()
        offsets = [np.zeros(4)]
        if self.noise_radius is not None and self.noise_radius.any():
            corners = np.array(np.meshgrid(*[(-1.0, 1.0)] * 4, indexing="ij")).reshape(4, -1).T
            offsets += list(corners * self.noise_radius)
        # a model without effects, checked alone and without noise: the decrease of V
        # (the original criterion, levels halved), so the nominal shield is unchanged
        plain = len(self.check_models) == 1 and len(offsets) == 1 and \
            self.params.v_deadzone == 0.0 and self.params.Dc == 0.0 and \
            not self.params.thrust_quadratic and self.params.reverse_thrust_ratio == 1.0
        plain = plain and not self.spinning
        first = None
        for _ in range(40):
            y = unit * math.sqrt(self.level)  # about the centre of C_T
            x = y + self.x_eq
            v0 = np.einsum("ni,ij,nj->n", y, self.P, y)
            ok = True
            for model in self.check_models:
                for off in offsets:
                    nxt = self.step_numpy(x, model, off) - self.x_eq
                    v1 = np.einsum("ni,ij,nj->n", nxt, self.P, nxt)
                    if not np.all(v1 <= 0.999 * (v0 if plain else self.level)):
                        ok = False
                        break
                if not ok:
                    break
            if ok:
                return
            first = self.level if first is None else first
            self.level *= 0.5 if plain else 0.7
        raise RuntimeError(
            "shield: no invariant terminal set found for this model and uncertainty (the "
            "backup cannot hold the bar near 0 against the effects and the noise; the "
            f"largest level tried was {first:.3g}); give a smaller uncertainty")

    def step_numpy(self, x: np.ndarray, params=None, offset=None) -> np.ndarray:
        """One closed-loop step under the backup, x: (n, 4) -> (n, 4), on ``params`` (default
        the model), the backup acting on ``x + offset`` (a measurement error, (4,))."""
        p = self.params if params is None else params
        a = np.clip(self.k0 - (x if offset is None else x + offset) @ self.K.T, -1.0, 1.0)
        v = p.v_max * a
        out = rk4_components(tuple(x.T), (v[:, 0], v[:, 1]), p, self.dt, self.substeps)
        return np.stack(out, axis=-1)

    def action(self, x: tuple) -> tuple[float, float]:
        """Backup action for one state (4 floats), two floats in [-1, 1]."""
        return backup_law(x, self._k, SCALAR_OPS, self._k0)

    def in_terminal(self, x: tuple) -> bool:
        """Whether one state (4 floats) lies in the invariant terminal set C_T."""
        return lyapunov(x, self._p, self._c) <= self.level

    def step(self, x: tuple) -> tuple:
        """One closed-loop model step under the backup, for one state (4 floats)."""
        a0, a1 = self.action(x)
        v = self.params.v_max
        return rk4_components(x, (v * a0, v * a1), self.params, self.dt, self.substeps,
                              SCALAR_OPS)
