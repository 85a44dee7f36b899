"""LQI: discrete LQR with integral action, linearised from the simulator's own integrator.

Linearisation (no equation is retyped): the discrete A (4x4) and B (4x2) are the Jacobians
of :func:`physafe.dynamics.rk4_step` (the simulator's RK4 step, with the task's ``dt`` and
``substeps``) with respect to x and u at theta = 0, x = 0, u = 0, by
``torch.autograd.functional.jacobian`` in float64. They are exactly the simulator's
discrete-time model to first order (no separate discretisation). The model linearised (and
the feedforward's, below) is :func:`design_model` of the given one: the same model when it
has no dead zone, friction, quadratic or asymmetric thrust (an identified model may have
them: at rest their input gain is zero, no LQI gain exists and the equilibrium solve is
singular); the integrator trims what the linear copy leaves out.

Augmented model with the integral of the tracking error, z_{k+1} = z_k + dt (theta_k - r)::

    [x; z]_{k+1} = [[A, 0], [dt e1^T, 1]] [x; z]_k + [[B], [0]] u_k

and u_k = u_ff(r) - K_x (x_k - x_ss(r)) - K_z z_k with K from the discrete algebraic
Riccati equation (``scipy.linalg.solve_discrete_are``). Both inputs are handled: R is a
positive definite 2x2 matrix; the pitch depends only on omega0 - omega1, so the optimal gain
comes out differential (u0 = -u1) and the common mode, which only spins both rotors, is
left at zero by R.

Default weights (SI units: rad, rad/s, rad/s, rad/s, rad s; volts for R)::

    Q = diag(q_theta=40, q_rate=10, q_omega=1e-5, q_omega=1e-5, q_integral=40)
    R = diag(1e-3, 1e-3)                    (about 1 / (32 V)^2 per rotor)

Chosen by a small scan on the nominal plant: a 20 deg step rises in about 1 s with under
1 deg of overshoot and settles to 0.03 deg within 5 s (closed-loop poles |z| <= 0.90);
a lower q_rate (2) gives 6 deg of overshoot, a higher one (20+) a sluggish approach; the
common-mode rotor speed is barely weighted (q_omega), it does not move the pitch.

Feedforward (``feedforward=True``, default): the equilibrium (x_ss, u_ss) holding each
pitch r with zero rate and differential voltages u_ss = (v, -v) is solved *from the model*
(f(x_ss, u_ss) = 0 with :func:`physafe.dynamics.f`) on a grid of pitches over the end-stop
range at construction and interpolated at run time. It supplies the gravity-compensating
voltage (Ksp sin r, nonlinear) so the integrator only trims model errors and the 40 deg
transients are not driven by integrator windup. With ``feedforward=False`` the integrator
alone carries the gravity load (x_ss = [r, 0, 0, 0], u_ss = 0).

Setpoint: the feedforward/state reference uses the next target r_{t+1} (the one the reward
compares the next pitch with; r_t when the task has no preview); the integrator
integrates the present error theta_t - r_t.

Anti-windup (``anti_windup=True``, default), conditional integration: the integrator is not
updated in a step where (a) the computed command saturates (|V_i| > v_max for either rotor)
and the update would push the command further past that bound, or (b) the tracking error
exceeds ``integral_band_deg`` (default 5 deg; ``math.inf`` disables it), i.e. during large
transients where the feedforward and the state feedback do the work and an integrator would
only wind up (without (b) a 20 deg step overshoots by 5 deg and creeps back over ~5 s).
The integrator is clipped to +/- ``integral_limit`` (rad s) in every case.

LQI knows nothing about the pitch constraint: it tracks a 40 deg target to 40 deg.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import scipy.linalg
import torch

from physafe.controllers._checks import (
    check_bool,
    check_float,
    check_int,
    check_weight_matrix,
    controller_inputs,
)
from physafe.dynamics import Aero2Params, as_params, f, rk4_step
from physafe.envs.task import Aero2Task, make_task

DEFAULT_Q = (40.0, 10.0, 1e-5, 1e-5, 40.0)  # theta, theta_dot, omega0, omega1, integral
DEFAULT_R = (1e-3, 1e-3)  # V0, V1 (1/V^2)


@dataclass(frozen=True)
class LQIOptions:
    """Options of :class:`LQIController` (module docstring)."""

    q: tuple | np.ndarray = DEFAULT_Q  # (5,) diagonal or (5, 5), PSD
    r: tuple | np.ndarray = DEFAULT_R  # (2,) diagonal or (2, 2), PD
    feedforward: bool = True
    anti_windup: bool = True
    integral_limit: float = 1.0  # rad s
    integral_band_deg: float = 5.0  # integrate only while |theta - r| is below this
    model_params: Aero2Params | dict | None = None  # None: the task's parameters

    def validate(self) -> tuple[np.ndarray, np.ndarray]:
        q = check_weight_matrix("q", self.q, 5, definite=False)
        r = check_weight_matrix("r", self.r, 2, definite=True)
        check_bool("feedforward", self.feedforward)
        check_bool("anti_windup", self.anti_windup)
        check_float("integral_limit", self.integral_limit, 0.0, lo_open=True)
        if self.integral_band_deg != math.inf:
            check_float("integral_band_deg", self.integral_band_deg, 0.0, lo_open=True)
        if self.model_params is not None and not isinstance(self.model_params,
                                                            (Aero2Params, dict)):
            raise ValueError(f"model_params = {self.model_params!r}: must be None, a dict of "
                             "Aero2Params overrides or an Aero2Params")
        return q, r


def design_model(params: Aero2Params) -> Aero2Params:
    """The linear, symmetric-thrust copy of a model that linear gains (the LQI's, the
    shield's backup) are designed on: dead zone and Coulomb friction removed, quadratic
    thrust by its secant gain at half the full rotor speed, the thrust gain averaged over
    forward and reverse thrust. At rest the dead zone and quadratic thrust leave the
    linearised input gain at zero (no gain exists), and the smoothed friction sign gives a
    huge damping. A model without these effects is returned unchanged."""
    gain = params.kf * 0.5 * params.omega_max if params.thrust_quadratic else params.Kpp
    gain *= 0.5 * (1.0 + params.reverse_thrust_ratio)
    return params.replace(thrust_quadratic=False, Kpp=gain, reverse_thrust_ratio=1.0,
                          v_deadzone=0.0, Dc=0.0)


def discrete_linearisation(params: Aero2Params | None = None, dt: float = 0.1,
                           substeps: int = 5, x0=None, u0=None) -> tuple[np.ndarray, ...]:
    """(A (4, 4), B (4, 2)): Jacobians of the simulator's RK4 step at (x0, u0) (default 0)."""
    p = as_params(params)
    x = torch.zeros(4, dtype=torch.float64) if x0 is None else \
        torch.as_tensor(x0, dtype=torch.float64)
    u = torch.zeros(2, dtype=torch.float64) if u0 is None else \
        torch.as_tensor(u0, dtype=torch.float64)
    jac_x, jac_u = torch.autograd.functional.jacobian(
        lambda xx, uu: rk4_step(xx, uu, p, dt, substeps), (x, u))
    return jac_x.numpy(), jac_u.numpy()


def equilibrium_table(params: Aero2Params, thetas: np.ndarray) -> tuple[np.ndarray, ...]:
    """Equilibria holding each pitch in ``thetas`` with differential voltages (v, -v).

    Solves f([theta, 0, w0, w1], [v, -v]) = 0 for (w0, w1, v) with the model's own f.
    Returns (w0, w1, v), each shaped like ``thetas``.
    """
    w0s, w1s, vs = [], [], []
    guess = np.zeros(3)
    scale = torch.tensor([params.omega_max, params.omega_max, params.v_max],
                         dtype=torch.float64)
    out_scale = torch.tensor([1.0, params.omega_max, params.omega_max], dtype=torch.float64)
    for theta in thetas:
        def residual_t(z, theta=float(theta)):
            w0, w1, v = z * scale
            x = torch.stack([torch.tensor(theta, dtype=torch.float64), 0.0 * v, w0, w1])
            return f(x, torch.stack([v, -v]), params)[1:] / out_scale

        z = torch.as_tensor(guess, dtype=torch.float64)
        for _ in range(50):  # Newton with the exact Jacobian (one step for linear thrust)
            res = residual_t(z)
            if float(res.abs().max()) < 1e-12:
                break
            jac = torch.autograd.functional.jacobian(residual_t, z)
            z = z - torch.linalg.solve(jac, res)
        if not bool(torch.isfinite(z).all()) or float(residual_t(z).abs().max()) > 1e-9:
            raise ValueError(f"no equilibrium found for theta = {theta:.3f} rad within the "
                             "voltage limits")
        guess = z.numpy()
        sol = guess
        w0, w1, v = sol * scale.numpy()
        w0s.append(w0)
        w1s.append(w1)
        vs.append(v)
    return np.array(w0s), np.array(w1s), np.array(vs)


def option_names() -> tuple[str, ...]:
    return tuple(fl.name for fl in fields(LQIOptions))


class LQIController:
    """Batched LQI controller (module docstring); ``act`` returns V / v_max in [-1, 1].

    Attributes: ``A``, ``B`` (discrete linearisation), ``A_aug``, ``B_aug`` (with the
    integrator), ``K`` (2 x 5 gain), ``closed_loop_poles()``.
    """

    def __init__(self, task: Aero2Task | dict | None = None, **options):
        self.task = make_task(task)
        unknown = sorted(set(options) - set(option_names()))
        if unknown:
            raise ValueError(f"unknown LQI option(s) {unknown}; allowed: "
                             f"{sorted(option_names())}")
        self.options = LQIOptions(**options)
        self.Q, self.R = self.options.validate()
        opts = self.options
        self.model_params = as_params(opts.model_params) if opts.model_params is not None \
            else self.task.params
        p, dt = self.model_params, self.task.dt
        self.dt, self.v_max = dt, p.v_max
        # designed on the model's linear copy: an identified model's dead zone or quadratic
        # thrust has no input gain at rest (no LQI gain, a singular equilibrium solve)
        design = design_model(p)
        self.A, self.B = discrete_linearisation(design, dt, self.task.substeps)
        self.A_aug = np.zeros((5, 5))
        self.A_aug[:4, :4] = self.A
        self.A_aug[4, 0] = dt
        self.A_aug[4, 4] = 1.0
        self.B_aug = np.vstack([self.B, np.zeros((1, 2))])
        try:
            P = scipy.linalg.solve_discrete_are(self.A_aug, self.B_aug, self.Q, self.R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"no stabilising LQI gain for q = {opts.q!r}, r = {opts.r!r}: "
                             f"{exc}") from exc
        BtP = self.B_aug.T @ P
        self.K = np.linalg.solve(self.R + BtP @ self.B_aug, BtP @ self.A_aug)
        radius = float(np.abs(self.closed_loop_poles()).max())
        if not radius < 1.0 - 1e-9:
            raise ValueError(
                f"q = {opts.q!r}, r = {opts.r!r}: the LQI gain does not stabilise the "
                f"augmented model (largest |pole| = {radius:.6f}, allowed range [0, 1)); "
                "the integral weight q[4] and the pitch weight q[0] must be > 0")
        self._grid = np.linspace(-p.theta_stop, p.theta_stop, 141)  # 1 deg at 70 deg
        if opts.feedforward:
            self._w0_ss, self._w1_ss, self._v_ss = equilibrium_table(design, self._grid)
        self.reset(1)

    def closed_loop_poles(self) -> np.ndarray:
        """Eigenvalues of A_aug - B_aug K (inside the unit circle when stabilising)."""
        return np.linalg.eigvals(self.A_aug - self.B_aug @ self.K)

    def steady_state(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x_ss (n, 4), u_ss (n, 2) volts) for setpoints r (n,) rad."""
        r = np.asarray(r, dtype=np.float64)
        x_ss = np.zeros((r.size, 4))
        x_ss[:, 0] = r
        u_ss = np.zeros((r.size, 2))
        if self.options.feedforward:
            rc = np.clip(r, self._grid[0], self._grid[-1])
            x_ss[:, 2] = np.interp(rc, self._grid, self._w0_ss)
            x_ss[:, 3] = np.interp(rc, self._grid, self._w1_ss)
            v = np.interp(rc, self._grid, self._v_ss)
            u_ss[:, 0], u_ss[:, 1] = v, -v
        return x_ss, u_ss

    # --- Controller protocol ---
    def reset(self, num_envs: int) -> None:
        self.num_envs = check_int("num_envs", num_envs, 1)
        self.z = np.zeros(num_envs)

    def act(self, obs: torch.Tensor, state: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        x, w = controller_inputs(state, window, self.num_envs)
        setpoint = w[:, min(1, w.shape[1] - 1)]
        x_ss, u_ss = self.steady_state(setpoint)
        kx, kz = self.K[:, :4], self.K[:, 4]
        u = u_ss - (x - x_ss) @ kx.T - self.z[:, None] * kz[None, :]
        u_sat = np.clip(u, -self.v_max, self.v_max)
        dz = self.dt * (x[:, 0] - w[:, 0])
        if self.options.anti_windup:
            # excess > 0 where a rotor is saturated; the update deepens the saturation when
            # it moves the command (through -K_z dz) further past the bound it is beyond
            excess = u - u_sat
            deepen = ((-dz[:, None] * kz[None, :]) * excess > 0).any(axis=1)
            far = np.abs(x[:, 0] - w[:, 0]) > math.radians(self.options.integral_band_deg)
            dz = np.where(deepen | far, 0.0, dz)
        lim = self.options.integral_limit
        self.z = np.clip(self.z + dz, -lim, lim)
        return torch.as_tensor(u_sat / self.v_max, dtype=torch.float64)


__all__ = ["LQIController", "LQIOptions", "discrete_linearisation", "equilibrium_table",
           "DEFAULT_Q", "DEFAULT_R"]
