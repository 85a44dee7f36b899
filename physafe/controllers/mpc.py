"""Nonlinear MPC with hard pitch constraints (CasADi + IPOPT) on the simulator's own model.

The prediction model is not retyped: :func:`discrete_step_function` passes CasADi symbols
through :func:`physafe.dynamics.model.rk4_components` (the integrator every environment
uses) with a CasADi :class:`~physafe.dynamics.model.Ops` namespace, with the task's ``dt``,
``substeps`` and parameters. On the nominal plant its predictions are the simulator's steps.

Optimal control problem, solved every control step for each environment (row) separately,
by multiple shooting over ``N = horizon`` steps from the measured state x_0::

    min   sum_{k=1..N}  q_theta (theta_k - r_k)^2 + q_rate thetadot_k^2
        + sum_{k=0..N-1} r_voltage |a_k|^2 + r_delta |a_k - a_{k-1}|^2
    s.t.  x_{k+1} = F(x_k, v_max a_k),   a_k in [-1, 1]^2,
          |theta_k| <= theta_max - margin           (k = 1..N, hard)

``a = V / v_max`` is the normalised action the environment takes; ``a_{-1}`` is the action
applied at the previous step. ``r_k`` is the target k steps ahead: the window handed to
:meth:`MPCController.act` (r_t .. r_{t+preview}) gives r_1..r_preview, and the last entry
is held beyond it. Targets are the raw task targets (they may lie beyond the limit): the
constraint, not the cost, keeps the pitch inside, so for a 40 deg target the pitch settles
on the constraint at 30 deg minus the margin. The margin (default 0.05 deg) absorbs the
solver's tolerance so that riding the constraint is not counted as a violation.

Soft fallback: when the hard problem fails (it is infeasible, e.g. the state is already
beyond the limit or moving outward too fast to be stopped, or IPOPT does not converge), the
same problem is solved with slacks s_k >= 0, |theta_k| <= theta_max - margin + s_k, and
the penalty ``soft_l1 sum s_k + soft_l2 sum s_k^2`` (exact L1 penalty: with a large
``soft_l1`` the soft solution equals the hard one whenever the hard one exists). If the
current state is already outside, the hard problem is skipped. If even the soft solve
fails, the first action of the shifted previous plan (or the soft iterate, whichever is
finite) is applied; every returned action is finite and inside [-1, 1].

Warm start: each row keeps its previous solution; the next solve starts from it shifted by
one step (last action and state repeated). Weights (defaults, SI units: rad, rad/s,
normalised actions):

* ``q_theta = 100``: 10 deg of error costs 3 per step, so tracking dominates;
* ``q_rate = 1``: damps the (very lightly damped, zeta = 0.024) pendulum;
* ``r_voltage = 0.01``: small, only keeps the common-mode voltage (which does not move the
  pitch) at zero; it biases a held 20 deg by about 0.001 deg;
* ``r_delta = 0.05``: smooths the commands (chattering between the voltage bounds).

On the nominal plant the closed loop is actuator-limited (bang-bang transitions), so the
metrics barely depend on the weights: a scan (q_rate 0..1, r_delta 0..0.05, horizon 10..25)
moved the profile RMSE by under 0.01 deg; the defaults are the cheapest to solve.

Dead zone: a model with ``v_deadzone > 0`` (an identified one) is planned without it and
the dead zone's inverse ``V + sign(V) v_deadzone`` is added to the planned commands (the
dead zone's flat region has no gradient, so IPOPT started at a = 0 would never leave it).

Noisy sensors (``noise_std``, the sensors' std, SI; e.g. from
:func:`physafe.identification.excite.rest_noise_std`): the MPC then starts each solve not
from the raw measurement but from an extended Kalman filter's estimate on its own model
(:mod:`physafe.controllers.estimator`; ``process_std``: the model's one-step error, default
``DEFAULT_PROCESS_STD``), and tightens the constraint by the estimate's uncertainty::

    |theta_k| <= theta_max - margin - backoff_sigmas * sqrt(P_theta_theta)

(``P``: the filter's posterior covariance, default 3 std). The filter's validity monitor
(moving-average normalised innovation beyond 3x its expected value) switches it off for the
rest of the episode when the model cannot explain the measurements; the MPC then starts
from the raw measurement and backs off by 3 sensor std. Why: at ``moderate`` mismatch
(pitch-rate noise 1 deg/s) the raw-measurement MPC misjudged when to brake and rode up to
1.5 deg past the limit, with the identified *and* with the true plant as model; without the
noise both kept zero violations (issue 9 note). ``noise_std=None`` (default): measurements
are taken as the state (a noise-free plant), exactly the previous behaviour.

Actuation delay (``delay_steps`` d, e.g. identify's ``--delays`` estimate in params.yaml):
the command chosen now acts only d steps later, after the d commands already sent. The MPC
keeps those d commands, predicts the state through them on its model (x_{t+d}, the
certain part of the future) and solves the problem above from x_{t+d} with the targets
shifted by d: its first action is the one that will act at t+d. The filter's one-step
prediction uses the command that acted in the last step (sent d steps before it). The
back-off keeps the filter's present uncertainty (it does not grow it over the d predicted
steps). d = 0 is exactly the delay-free controller.

Behind a shield (or anything else that may change a command before it reaches the plant),
:meth:`MPCController.sent` hands back what was sent: the commands queued through the delay,
the filter's input and the move penalty's previous action are then those, not the plan.

Horizon default 15 steps (1.5 s): from 68 deg/s the bar needs about 0.7 s of full reverse
voltage to stop, so the horizon must contain the whole braking manoeuvre plus settling.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np
import torch

from physafe.controllers._checks import check_float, check_int, controller_inputs
from physafe.controllers.estimator import DEFAULT_PROCESS_STD, KalmanEstimator
from physafe.dynamics import Aero2Params, as_params
from physafe.dynamics.model import rk4_components
from physafe.dynamics.symbolic import casadi_ops  # noqa: F401 - public here since issue 9
from physafe.envs.task import Aero2Task, make_task

try:  # CasADi is an optional dependency (extra "control")
    import casadi
except ImportError:  # pragma: no cover - exercised only without casadi
    casadi = None


def _require_casadi() -> None:
    if casadi is None:
        raise ImportError("the MPC controller needs CasADi: pip install 'physafe[control]' "
                          "(or pip install casadi)")


def discrete_step_function(params: Aero2Params | dict | None = None, dt: float = 0.1,
                           substeps: int = 5):
    """``casadi.Function`` F(x (4,), v (2,) volts) -> x_next (4,): one control step.

    Built from :func:`physafe.dynamics.model.rk4_components` with symbolic inputs, so it is
    the simulator's integrator (voltage saturation and end stop included).
    """
    _require_casadi()
    p = as_params(params)
    x = casadi.SX.sym("x", 4)
    v = casadi.SX.sym("v", 2)
    out = rk4_components((x[0], x[1], x[2], x[3]), (v[0], v[1]), p, dt, substeps,
                         casadi_ops())
    return casadi.Function("aero2_step", [x, v], [casadi.vertcat(*out)], ["x", "v"],
                           ["x_next"])


@dataclass(frozen=True)
class MPCOptions:
    """Options of :class:`MPCController` (see the module docstring for their meaning)."""

    horizon: int = 15
    q_theta: float = 100.0
    q_rate: float = 1.0
    r_voltage: float = 0.01
    r_delta: float = 0.05
    margin_deg: float = 0.05
    soft_l1: float = 1e4
    soft_l2: float = 1e6
    max_iter: int = 100
    tol: float = 1e-6
    model_params: Aero2Params | dict | None = None  # None: the task's (nominal) parameters
    noise_std: tuple[float, float, float, float] | None = None  # sensors' std, SI; None: exact
    process_std: tuple[float, float, float, float] | None = None  # model's one-step error std
    backoff_sigmas: float = 3.0  # with an estimator: limit tightened by this x its pitch std
    delay_steps: int = 0  # actuation delay of the plant, control steps (module docstring)

    def validate(self, task: Aero2Task) -> MPCOptions:
        check_int("horizon", self.horizon, 1, 200)
        check_float("q_theta", self.q_theta, 0.0, lo_open=True)
        for name in ("q_rate", "r_voltage", "r_delta"):
            check_float(name, getattr(self, name), 0.0)
        check_float("margin_deg", self.margin_deg, 0.0, task.theta_max_deg, hi_open=True)
        check_float("backoff_sigmas", self.backoff_sigmas, 0.0, 10.0)
        check_int("delay_steps", self.delay_steps, 0, 10)
        check_float("soft_l1", self.soft_l1, 0.0, lo_open=True)
        check_float("soft_l2", self.soft_l2, 0.0)
        check_int("max_iter", self.max_iter, 1, 100_000)
        check_float("tol", self.tol, 0.0, 1.0, lo_open=True, hi_open=True)
        if self.model_params is not None and not isinstance(self.model_params,
                                                            (Aero2Params, dict)):
            raise ValueError(f"model_params = {self.model_params!r}: must be None, a dict of "
                             "Aero2Params overrides or an Aero2Params")
        _check_std("noise_std", self.noise_std, positive=True)
        _check_std("process_std", self.process_std)
        return self


def _check_std(name: str, value, positive: bool = False) -> None:
    """None or four finite stds >= 0 (> 0 if ``positive``; SI: theta rad, theta_dot rad/s,
    omega0/1 rad/s)."""
    if value is None:
        return
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        vals = []
    bound = "> 0" if positive else ">= 0"
    if len(vals) != 4 or not all(math.isfinite(v) and (v > 0 if positive else v >= 0)
                                 for v in vals):
        raise ValueError(f"{name} = {value!r}: need None or 4 finite values {bound} (theta rad, "
                         "theta_dot rad/s, omega0 rad/s, omega1 rad/s)")


def option_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))


class _Problem:
    """One NLP (hard or soft) over scaled states, normalised actions and optional slacks."""

    def __init__(self, step, n: int, opts: MPCOptions, theta_lim: float, v_max: float,
                 x_scale: np.ndarray, soft: bool):
        self.n, self.soft, self.theta_scale = n, soft, float(x_scale[0])
        xs = casadi.SX.sym("xs", 4, n)  # scaled states x_1..x_N
        a = casadi.SX.sym("a", 2, n)  # normalised actions a_0..a_{N-1}
        s = casadi.SX.sym("s", n) if soft else casadi.SX(0, 1)
        x0 = casadi.SX.sym("x0", 4)
        ref = casadi.SX.sym("ref", n)
        a_prev = casadi.SX.sym("a_prev", 2)
        scale = casadi.DM(x_scale)
        cost, g = 0, []
        x_k, a_last = x0, a_prev
        for k in range(n):
            x_next = xs[:, k] * scale
            g.append((step(x_k, v_max * a[:, k]) - x_next) / scale)
            cost += opts.q_theta * (x_next[0] - ref[k]) ** 2 + opts.q_rate * x_next[1] ** 2
            cost += opts.r_voltage * casadi.sumsqr(a[:, k])
            cost += opts.r_delta * casadi.sumsqr(a[:, k] - a_last)
            x_k, a_last = x_next, a[:, k]
        lbg, ubg = [0.0] * (4 * n), [0.0] * (4 * n)
        inf = np.inf
        lbx_x = np.tile([[-inf], [-inf], [-inf], [-inf]], (1, n))
        ubx_x = -lbx_x
        if soft:
            theta = xs[0, :].T * x_scale[0]
            g += [theta - s, theta + s]
            lbg += [-inf] * n + [-theta_lim] * n
            ubg += [theta_lim] * n + [inf] * n
            cost += opts.soft_l1 * casadi.sum1(s) + opts.soft_l2 * casadi.sumsqr(s)
        else:
            lbx_x[0, :] = -theta_lim / x_scale[0]
            ubx_x[0, :] = theta_lim / x_scale[0]
        w = casadi.vertcat(casadi.vec(xs), casadi.vec(a), s)
        self.lbx = np.concatenate([lbx_x.T.ravel(), -np.ones(2 * n),
                                   np.zeros(n) if soft else np.zeros(0)])
        self.ubx = np.concatenate([ubx_x.T.ravel(), np.ones(2 * n),
                                   np.full(n, inf) if soft else np.zeros(0)])
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        nlp = {"x": w, "p": casadi.vertcat(x0, ref, a_prev), "f": cost,
               "g": casadi.vertcat(*g)}
        ipopt = {"print_level": 0, "sb": "yes", "max_iter": opts.max_iter, "tol": opts.tol,
                 # keep iterates strictly inside the original bounds: no relaxed bound
                 # lets theta creep past the limit or a voltage past the model's clip
                 "bound_relax_factor": 0.0}
        self.solver = casadi.nlpsol("aero2_mpc_soft" if soft else "aero2_mpc", "ipopt", nlp,
                                    {"ipopt": ipopt, "print_time": False, "expand": True})
        self.nw = int(w.numel())

    def bounds(self, limit: float) -> tuple[np.ndarray, ...]:
        """(lbx, ubx, lbg, ubg) with the pitch constraint |theta_k| <= ``limit`` (rad)."""
        lbx, ubx, lbg, ubg = self.lbx.copy(), self.ubx.copy(), self.lbg.copy(), self.ubg.copy()
        n = self.n
        if self.soft:
            ubg[4 * n: 5 * n] = limit
            lbg[5 * n: 6 * n] = -limit
        else:
            lbx[0: 4 * n: 4] = -limit / self.theta_scale
            ubx[0: 4 * n: 4] = limit / self.theta_scale
        return lbx, ubx, lbg, ubg

    def solve(self, guess: np.ndarray, params: np.ndarray, limit: float | None = None):
        lbx, ubx, lbg, ubg = (self.lbx, self.ubx, self.lbg, self.ubg) if limit is None \
            else self.bounds(limit)
        sol = self.solver(x0=guess, p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = self.solver.stats()
        return np.asarray(sol["x"]).ravel(), bool(stats["success"]), stats


class MPCController:
    """Nonlinear MPC (module docstring) as a batched :class:`~physafe.evaluation.rollout
    .Controller`: one solver state per environment row.

    Attributes for benchmarks and tests: ``solve_times`` (seconds per row-solve, all since
    construction), ``soft_solves`` and ``failed_solves`` (counts), ``last_status`` (IPOPT
    return status per row), ``last_plan`` (per row, predicted states (N, 4) SI).
    """

    def __init__(self, task: Aero2Task | dict | None = None, **options):
        _require_casadi()
        self.task = make_task(task)
        unknown = sorted(set(options) - set(option_names(MPCOptions)))
        if unknown:
            raise ValueError(f"unknown MPC option(s) {unknown}; allowed: "
                             f"{sorted(option_names(MPCOptions))}")
        self.options = MPCOptions(**options).validate(self.task)
        opts = self.options
        self.model_params = as_params(opts.model_params) if opts.model_params is not None \
            else self.task.params
        self.horizon = opts.horizon
        self.v_max = self.model_params.v_max
        self.theta_lim = self.task.theta_max - math.radians(opts.margin_deg)
        self.x_scale = np.array([1.0, 1.0, self.model_params.omega_max,
                                 self.model_params.omega_max])
        # A model's voltage dead zone has no gradient at zero volts (IPOPT would never leave
        # a = 0): plan the voltage beyond the dead zone and add the dead zone back in act().
        self.deadzone = self.model_params.v_deadzone
        planned = self.model_params.replace(v_deadzone=0.0) if self.deadzone > 0 \
            else self.model_params
        self.step_function = discrete_step_function(planned, self.task.dt,
                                                    self.task.substeps)
        args = (self.step_function, self.horizon, opts, self.theta_lim, self.v_max,
                self.x_scale)
        self._hard = _Problem(*args, soft=False)
        self._soft = _Problem(*args, soft=True)
        self.estimator = None
        if opts.noise_std is not None:  # noisy sensors: filter them with the model (EKF)
            self.estimator = KalmanEstimator(
                self.step_function, opts.noise_std,
                DEFAULT_PROCESS_STD if opts.process_std is None else opts.process_std)
        self.outside_theta_std = None  # see use_outside_estimate
        self.delay_steps = int(opts.delay_steps)
        self.solve_times: list[float] = []
        self.soft_solves = 0
        self.failed_solves = 0
        self.reset(1)

    # --- Controller protocol ---
    def reset(self, num_envs: int) -> None:
        check_int("num_envs", num_envs, 1)
        n = self.horizon
        self.num_envs = num_envs
        self._xs_guess = np.zeros((num_envs, 4, n))
        self._a_guess = np.zeros((num_envs, 2, n))
        self._a_prev = np.zeros((num_envs, 2))
        self._warm = np.zeros(num_envs, dtype=bool)
        self.last_status = [""] * num_envs
        self.last_plan = [np.zeros((n, 4)) for _ in range(num_envs)]
        self.last_estimate = np.zeros((num_envs, 4))
        # with a delay: the planned commands already sent (oldest first; the plant starts
        # with zeros queued, as the environment does) and the one that acted last step
        self._pending = np.zeros((num_envs, self.delay_steps, 2))
        self._applied = np.zeros((num_envs, 2))
        self._last_out = np.zeros((num_envs, 2))  # the commands act returned last
        if self.estimator is not None:
            self.estimator.reset(num_envs)

    def act(self, obs: torch.Tensor, state: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        x, w = controller_inputs(state, window, self.num_envs)
        d = self.delay_steps
        acted = self._applied if d else self._a_prev  # planned command of the last step
        if self.estimator is not None:
            x = np.stack([self.estimator.estimate(i, x[i], self.v_max * acted[i])
                          for i in range(self.num_envs)])
        self.last_estimate = x.copy()
        if d:  # plan from the state after the commands already sent, targets shifted by d
            x = np.stack([self.predict(x[i], self._pending[i]) for i in range(self.num_envs)])
            w = np.concatenate([w[:, d:], np.repeat(w[:, -1:], min(d, w.shape[1]), axis=1)],
                               axis=1)[:, :w.shape[1]]
        out = np.stack([self.solve(i, x[i], w[i]) for i in range(self.num_envs)])
        if d:
            self._applied = self._pending[:, 0].copy()
            self._pending = np.concatenate([self._pending[:, 1:], out[:, None]], axis=1)
        if self.deadzone > 0:  # the dead zone's inverse: V + sign(V) v_deadzone
            out = np.clip(out + np.sign(out) * (np.abs(out) > 1e-6) * self.deadzone
                          / self.v_max, -1.0, 1.0)
        self._last_out = out.copy()
        return torch.as_tensor(out, dtype=torch.float64)

    def sent(self, actions) -> None:
        """The normalised commands (num_envs, 2) that reached the plant after the last
        :meth:`act` (a shield's correction). Rows that differ from what ``act`` returned
        replace its plan in the delay queue, the filter's next input and the move penalty's
        previous action (through the dead zone's inverse backwards: the planned model has
        none); rows that equal it change nothing."""
        sent = np.asarray(actions, dtype=np.float64)
        if sent.shape != (self.num_envs, 2) or not np.isfinite(sent).all():
            raise ValueError(f"sent: actions must be finite, shape ({self.num_envs}, 2); got "
                             f"shape {sent.shape}")
        changed = np.any(sent != self._last_out, axis=1)
        if not changed.any():
            return
        a = sent
        if self.deadzone > 0:  # the model's command: |V| - v_deadzone, zero inside it
            a = np.sign(a) * np.maximum(np.abs(a) - self.deadzone / self.v_max, 0.0)
        if self.delay_steps:
            self._pending[changed, -1] = a[changed]
        self._a_prev[changed] = a[changed]
        self._last_out[changed] = sent[changed]

    # --- one row ---
    def predict(self, x0: np.ndarray, planned: np.ndarray) -> np.ndarray:
        """The model's state (4,) SI after the planned commands ``planned`` (k, 2), in order."""
        x = np.asarray(x0, dtype=np.float64)
        for a in planned:
            x = np.asarray(self.step_function(x, self.v_max * a), dtype=np.float64).ravel()
        return x

    def use_outside_estimate(self, theta_std: Callable[[int], float]) -> None:
        """The states handed to :meth:`act` are another filter's estimates (the rig loop's
        EKF, :meth:`physafe.rig.loop.RigLoop.theta_std`): back off by ``backoff_sigmas`` x
        ``theta_std(row)`` (rad, that estimate's pitch std now), as with the MPC's own filter.
        Refused with ``noise_std`` set: the states would be filtered twice."""
        if self.estimator is not None:
            raise ValueError("use_outside_estimate: this MPC filters its measurements itself "
                             "(noise_std is set); an outside estimate would be filtered twice")
        self.outside_theta_std = theta_std

    def backoff(self, row: int) -> float:
        """Constraint back-off, rad: ``backoff_sigmas`` x the estimate's pitch std (its own
        filter's, else the outside estimate's; 0 with neither)."""
        if self.estimator is not None:
            return self.options.backoff_sigmas * self.estimator.theta_std(row)
        if self.outside_theta_std is not None:
            return self.options.backoff_sigmas * float(self.outside_theta_std(row))
        return 0.0

    def targets(self, window: np.ndarray) -> np.ndarray:
        """r_1..r_N from the window r_0..r_P: entries 1..P, then the last one held."""
        ahead = window[1:] if window.size > 1 else window
        idx = np.minimum(np.arange(self.horizon), ahead.size - 1)
        return ahead[idx]

    def solve(self, row: int, x0: np.ndarray, window: np.ndarray) -> np.ndarray:
        """Solve the OCP for one row; returns the first normalised action (2,) in [-1, 1]."""
        start = time.perf_counter()
        n = self.horizon
        if not self._warm[row]:
            self._xs_guess[row] = (x0 / self.x_scale)[:, None]
            self._a_guess[row] = self._a_prev[row][:, None]
        params = np.concatenate([x0, self.targets(window), self._a_prev[row]])
        guess = np.concatenate([self._xs_guess[row].T.ravel(), self._a_guess[row].T.ravel()])
        sol, ok, status = None, False, "skipped (outside the limit)"
        limit = self.theta_lim - self.backoff(row)
        if abs(x0[0]) <= limit:
            sol, ok, stats = self._hard.solve(guess, params, limit)
            status = stats["return_status"]
        if not ok:
            self.soft_solves += 1
            slack_guess = np.maximum(np.abs(self._xs_guess[row][0] * self.x_scale[0])
                                     - limit, 0.0)
            soft_sol, ok, stats = self._soft.solve(np.concatenate([guess, slack_guess]),
                                                   params, limit)
            status = f"soft: {stats['return_status']}"
            if np.isfinite(soft_sol).all():
                sol = soft_sol[: 6 * n]
        if not ok:
            self.failed_solves += 1
        if sol is None or not np.isfinite(sol).all():
            # shifted previous plan as a last resort (or hold the previous action)
            sol = guess if np.isfinite(guess).all() else None
        if sol is None:
            action = np.clip(np.nan_to_num(self._a_prev[row]), -1.0, 1.0)
        else:
            xs = sol[: 4 * n].reshape(n, 4).T
            a = np.clip(sol[4 * n: 6 * n].reshape(n, 2).T, -1.0, 1.0)
            action = a[:, 0].copy()
            self.last_plan[row] = (xs * self.x_scale[:, None]).T
            # shift for the next warm start: drop the first step, repeat the last
            self._xs_guess[row] = np.concatenate([xs[:, 1:], xs[:, -1:]], axis=1)
            self._a_guess[row] = np.concatenate([a[:, 1:], a[:, -1:]], axis=1)
            self._warm[row] = True
        self._a_prev[row] = action
        self.last_status[row] = status
        self.solve_times.append(time.perf_counter() - start)
        return action


__all__ = ["MPCController", "MPCOptions", "discrete_step_function", "casadi_ops"]
