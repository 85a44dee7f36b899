"""The runtime safety filter: certify the proposed action on the model, or correct it.

Longer than ~500 lines on purpose: the scalar and the vectorised certification of one
filter live side by side because they must take the same decisions in the same order
(tests/test_shield_uncertainty.py compares them); splitting them would invite drift.

``u_safe = SafetyFilter(...).filter(x, u_proposed)``, for any controller (a policy, the LQI,
the MPC, raw joystick actions). From the measured state x it simulates, on the model and
with the one integrator (:func:`physafe.dynamics.rk4_components`), the proposed action for
one control step followed by the backup controller a_b of :mod:`physafe.shield.backup`::

    certified(x, u)  <=>  x_1 = F(x, u) and x_{k+1} = F(x_k, a_b(x_k)) satisfy
                          |theta_k| <= theta_limit = theta_max - margin  for k = 1..j,
                          and x_j lies in the terminal set C_T, for some j <= 1 + horizon.

If the proposal is certified it is returned unchanged (the same object, bit for bit).
Otherwise it searches the candidates ``u_alpha = u + alpha (a_b(x) - u)``, alpha = 1/n, ..., 1
(the last is exactly a_b(x)), by bisection (certification is close to monotone in alpha) for
the smallest certified alpha: the certified action on the segment closest to the proposal,
to 1/n. If the backup action itself is not certified (x lies outside the certified set,
e.g. a start beyond the limit or after a model error) the backup action is returned and
reported as recovering.

Why the certified set is invariant (on the model). Let S be the set of states x with
|theta| <= theta_limit whose backup trajectory stays within theta_limit and enters C_T within
``horizon`` steps. (a) C_T is invariant under a_b and inside the limit (backup module), so
C_T is in S. (b) If x is in S and not in C_T, the backup trajectory of F(x, a_b(x)) is the tail
of x's, which enters C_T one step sooner: F(x, a_b(x)) is in S. So the backup alone never
leaves S, hence never the limit. (c) The filter applies u only if F(x, u) is in S (that is
what certified(x, u) checks), and for x in S the candidate alpha = 1, a_b(x), is always
certified by (b). By induction every state of the shielded closed loop started in S stays
in S: |theta| <= theta_max - margin at every control step, whatever is proposed. The horizon
only changes how large S is (how late the shield may brake), never the guarantee; the
constraint is checked at the 10 Hz samples, where the task's cost and metrics are defined.

Certifying a set (issue 20). Given a :class:`~physafe.shield.uncertainty.ShieldUncertainty`
(a box of half-widths around the measured state: noise and encoder quantisation; and an
interval per uncertain model parameter: the identified standard errors, or user ranges),
the rollout above runs on the *centre* (measured state, centre model) and each step's
constraint is tightened by a tube: ``|theta_s| <= theta_limit - r_s``, and the terminal
test becomes ``||x_s||_P + rho_s <= sqrt(c)`` (the whole box around x_s inside C_T). The
radii r_s, rho_s (:func:`~physafe.shield.uncertainty.tube`) are computed once, at
construction: from representative starts (the fastest approaches the shield admits, full
thrust towards either limit, and random states and commands) every axis point of the box
is simulated with the model's own RK4 under the same commands and the backup, and the
per-axis deviations from the centre are summed (the worst case over the box for a response
affine in the uncertainties) and maximised over starts. C_T is checked invariant (sampled)
for the centre model with the backup acting on measurements off by every corner of the
state box, and for the box's axis points and random corners of the parameter box.

What this guarantees, and what it assumes. If (1) the plant is the model's equations with
parameters in the box, (2) the true state lies in the box around the measured one, (3) the
deviation of any such plant and state from the centre trajectory is within the tube (exact
for a response affine in the uncertainties over the box; the second-order remainder and the
representativeness of the starts are assumptions, not proven: the hand margin is the
reserve for them), then every action the filter passes keeps the true state, under the
backup from then on, within theta_max - margin and brings it into C_T. Each step
re-certifies from the new measurement; a measurement from which nothing certifies (the
noise or an effect outside the set) is answered with the backup action and reported as
recovering. The constraint is checked at the 10 Hz samples.

Delay. With a k-step actuation delay (``delay_steps``, from params.yaml) the command sent
now acts k steps later: the rollout first applies the k commands already sent (``pending``,
oldest first), then the proposal, then the backup, whose action is computed at the state
predicted through the pending commands; the tube covers the prediction.

Choosing ``margin``: on the model itself (the nominal plant) any margin >= 0 gives zero
violations; the default 0.1 deg covers float32 environments. Under model error the plant
departs from the prediction within one step and the certificate is renewed from the
measured state at every step, so the margin has to cover the largest deviation that builds
up over one braking manoeuvre (~1 s): measure it on the mismatched plant (the closing note
of issue 10 lists margins per mismatch level) and add the pitch quantisation (0.125 deg).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from physafe.dynamics import CONTROL_DT, SUBSTEPS, Aero2Params, as_params, rk4_components
from physafe.dynamics.model import NUMPY_OPS, SCALAR_OPS
from physafe.shield.backup import BackupController, backup_law, lyapunov
from physafe.shield.uncertainty import (
    RowParams,
    ShieldUncertainty,
    check_delay,
    load_shield_model,
    perturbations,
    tube,
)

DEFAULT_MARGIN_DEG = 0.1
DEFAULT_HORIZON = 30  # backup steps after the proposal (3 s); most rollouts end far sooner
DEFAULT_CANDIDATES = 8
MAX_HORIZON = 1000
TUBE_STEPS = 60  # backup steps the tube covers (a robust certificate must end within them)
TUBE_RANDOM_STARTS = 64
TUBE_CHECK_CORNERS = 8  # random corners of the parameter box in the terminal-set check
BATCH_NUMPY_MIN = 4  # rows from which filter_batch searches all rows at once (C or NumPy)
_MIN_HORIZON_CACHE: dict = {}


def resolve_model(model) -> Aero2Params:
    """The shield's model: None (nominal), Aero2Params, a dict of overrides, or a YAML path.

    The YAML file holds Aero2Params fields (``{Jp: 0.024, Ksp: 0.019}``), at its top level or
    under a ``params`` key, and optionally ``delay_steps``
    (:func:`~physafe.shield.uncertainty.load_shield_model`; as ``physafe identify`` writes).
    """
    if isinstance(model, (str, Path)):
        return load_shield_model(model)[0]
    return as_params(model)


def _check_real(name: str, value, lo: float, hi: float, hi_open: bool = False) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) \
        and not isinstance(value, bool) and math.isfinite(value) \
        and lo <= value and (value < hi if hi_open else value <= hi)
    if not ok:
        raise ValueError(f"{name} = {value!r}: allowed range [{lo}, {hi}{')' if hi_open else ']'}")
    return float(value)


class SafetyFilter:
    """Certify-or-correct filter on the model (module docstring for the method and proof).

    theta_max_deg: the limit, deg; margin_deg: certified bound is theta_max - margin, in
    [0, theta_max); horizon: backup steps simulated after the proposal, >= the minimum that
    lets the backup stop the bar (:meth:`minimum_horizon`); candidates: n of the line search;
    model: the shield's model (:func:`resolve_model`); dt, substeps: the control period and
    RK4 micro-steps (the environment's).
    uncertainty: a :class:`~physafe.shield.uncertainty.ShieldUncertainty` (state box and
    parameter ranges) the certificate covers, None: the model and the measurement are exact
    (the original filter, bit for bit); delay_steps: actuation delay in control steps (None:
    the model file's, else 0); with a delay, ``filter`` / ``certify`` need ``pending``.
    See :meth:`from_identified` for ``physafe identify``'s output.
    kernel: the certificate's backend (:mod:`physafe.shield.kernel`): None, the best
    available (compiled C, else Python floats; :attr:`kernel_backend` says which), or
    ``"c"`` / ``"casadi"`` (CasADi's VM) / ``"python"`` to insist on one.
    """

    def __init__(self, theta_max_deg: float = 30.0, margin_deg: float = DEFAULT_MARGIN_DEG,
                 horizon: int | None = None, candidates: int = DEFAULT_CANDIDATES,
                 model=None, dt: float = CONTROL_DT, substeps: int = SUBSTEPS, *,
                 uncertainty: ShieldUncertainty | None = None, delay_steps: int | None = None,
                 kernel: str | None = None):
        from physafe.shield.kernel import BACKENDS

        if kernel is not None and kernel not in BACKENDS:
            raise ValueError(f"kernel = {kernel!r}: allowed None (the best available) or "
                             f"one of {BACKENDS}")
        file_delay = 0
        if isinstance(model, (str, Path)):
            self.params, file_delay = load_shield_model(model)
        else:
            self.params = resolve_model(model)
        self.delay_steps = file_delay if delay_steps is None else \
            check_delay(delay_steps, "delay_steps")
        if uncertainty is not None and not isinstance(uncertainty, ShieldUncertainty):
            raise TypeError(f"uncertainty must be a ShieldUncertainty, got "
                            f"{type(uncertainty).__name__}")
        if uncertainty is not None:
            uncertainty.check_centre(self.params)
            if uncertainty.empty:
                uncertainty = None
        self.uncertainty = uncertainty
        # the state estimator the certificate assumes (from_identified(estimator=...)):
        # None, the state handed to filter() is the measurement itself
        self.estimate = None
        # the compiled certificate: the centre one (constant bounds) once the backup exists,
        # the runtime one (the tube's bounds) once the tube does; floats until then
        self._c = self._vm = self._c_centre = None
        self._kernel_request = kernel
        stop_deg = math.degrees(self.params.theta_stop)
        theta_max_deg = _check_real("theta_max_deg", theta_max_deg, 0.0, stop_deg)
        if theta_max_deg == 0.0:
            raise ValueError(f"theta_max_deg = 0.0: allowed range (0, {stop_deg}]")
        self.margin_deg = _check_real("margin_deg", margin_deg, 0.0, theta_max_deg,
                                      hi_open=True)
        self.theta_max = math.radians(theta_max_deg)
        self.theta_limit = math.radians(theta_max_deg - self.margin_deg)
        if not isinstance(candidates, (int, np.integer)) or isinstance(candidates, bool) \
                or candidates < 1:
            raise ValueError(f"candidates = {candidates!r}: must be an integer >= 1")
        self.candidates = int(candidates)
        self.dt = _check_real("dt", dt, 0.0, math.inf)
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps = {substeps!r}: must be an integer >= 1")
        self.substeps = substeps
        check_models, noise = (), None
        if uncertainty is not None:
            check_models = _check_models(self.params, uncertainty)
            noise = uncertainty.state_radius
        self.terminal_covers_noise = noise is not None
        self.terminal_covers_set = uncertainty is not None
        try:
            self.backup = BackupController(self.params, self.theta_limit, dt, substeps,
                                           check_models=check_models, noise_radius=noise)
        except RuntimeError:
            if noise is None:
                raise
            # a noise box too large for C_T's invariance with the backup acting on the noisy
            # measurement (e.g. 'severe' sensors): C_T is then checked for the model set
            # only, and that part of the guarantee is lost; said here and in the report
            import warnings

            warnings.warn("shield: the terminal set is not invariant with the backup acting "
                          f"on measurements off by the state box {noise}; it is checked for "
                          "the parameter set only (terminal_covers_noise = False)",
                          RuntimeWarning, stacklevel=2)
            self.terminal_covers_noise = False
            try:
                self.backup = BackupController(self.params, self.theta_limit, dt, substeps,
                                               check_models=check_models)
            except RuntimeError:  # not even for the parameter box: the centre model only
                warnings.warn("shield: the terminal set is not invariant for every model of "
                              "the parameter box either; it is checked for the centre model "
                              "only (terminal_covers_set = False)", RuntimeWarning,
                              stacklevel=2)
                self.terminal_covers_set = False
                self.backup = BackupController(self.params, self.theta_limit, dt, substeps)
        self._build_kernel(centre=True)
        # per-step bounds of the centre rollout, index s = 1, 2, ... after the measurement
        self.robust = uncertainty is not None or self.delay_steps > 0
        self._max_steps = MAX_HORIZON + 1 + self.delay_steps
        self._lim = [self.theta_limit] * (self._max_steps + 1)
        self._lev = [self.backup.level] * (self._max_steps + 1)
        self.tube_theta_deg = None
        if uncertainty is not None:
            self._build_tube()
        self._build_kernel()
        self.min_horizon = self.minimum_horizon()
        if horizon is None:
            horizon = max(DEFAULT_HORIZON, self.min_horizon) if self.robust \
                else DEFAULT_HORIZON
        cap = TUBE_STEPS if uncertainty is not None else MAX_HORIZON
        if not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) \
                or not self.min_horizon <= horizon <= cap:
            raise ValueError(
                f"horizon = {horizon!r}: too short for the backup to stop the bar and settle "
                f"(it needs {self.min_horizon} steps from the fastest approach it admits); "
                f"allowed range [{self.min_horizon}, {cap}] control steps")
        self.horizon = int(horizon)
        self._c_centre = None  # construction is over

    def _build_kernel(self, centre: bool = False) -> None:
        """The compiled certificate (:mod:`physafe.shield.kernel`): of the runtime rollouts
        (the tube's bounds), or, ``centre``, of construction's centre rollouts (constant
        bounds). The trace and the library are shared (the bounds are arguments)."""
        from physafe.shield.kernel import Kernel

        if centre:
            n = MAX_HORIZON + self.delay_steps + 3
            k = Kernel(self.params, self.backup, self.dt, self.substeps, self.delay_steps,
                       [self.theta_limit] * n, [self.backup.level] * n, self._kernel_request)
            self._c_centre = k if k.backend == "c" else None
            return
        self._kernel = Kernel(self.params, self.backup, self.dt, self.substeps,
                              self.delay_steps, self._lim, self._lev, self._kernel_request)
        self._c = self._kernel if self._kernel.backend == "c" else None
        self._vm = self._kernel if self._kernel.backend == "casadi" else None

    @property
    def kernel_backend(self) -> str:
        """Which certificate runs the rollouts: ``"c"`` (compiled), ``"python"`` (floats: no
        C compiler worked, or no CasADi) or ``"casadi"`` (CasADi's virtual machine, only when
        asked for); :attr:`kernel_reason` says why a slower one runs. Same decisions."""
        return self._kernel.backend

    @property
    def kernel_reason(self) -> str:
        return self._kernel.reason

    def with_kernel(self, kernel: str | None) -> SafetyFilter:
        """The same filter (model, backup, tube, horizon: shared, read-only) on another
        certificate backend (``"c"``, ``"casadi"``, ``"python"``, None: the best); for
        comparisons without rebuilding the tube."""
        other = object.__new__(type(self))
        other.__dict__.update(self.__getstate__())
        other._kernel_request, other._c_centre = kernel, None
        other._build_kernel()
        return other

    def __getstate__(self):  # a ctypes library does not pickle: rebuilt (cached) on load
        state = self.__dict__.copy()
        for name in ("_kernel", "_c", "_vm", "_c_centre"):
            state.pop(name, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._c_centre = None
        self._build_kernel()

    @classmethod
    def from_identified(cls, params_yaml, fit_json=None, *, theta_max_deg: float = 30.0,
                        margin_deg: float = DEFAULT_MARGIN_DEG, se_factor: float = 3.0,
                        noise_std=None, noise_factor: float = 3.0,
                        quantisation_deg: float = 0.125, ranges: dict | None = None,
                        horizon: int | None = None, candidates: int = DEFAULT_CANDIDATES,
                        dt: float = CONTROL_DT, substeps: int = SUBSTEPS,
                        delay_steps: int | None = None, kernel: str | None = None,
                        overrides: dict | None = None,
                        estimator: str | None = None) -> SafetyFilter:
        """The shield for an identified model (``physafe identify``'s params.yaml, its
        delay), certifying the set its ``fit.json`` gives: every fitted parameter within
        ``se_factor`` standard errors (``ranges`` {name: (lo, hi)} override or add), the
        true state within ``noise_factor`` noise std (``noise_std`` (4,) SI, else fit.json's
        estimate; an unmeasured pitch rate as the difference of two pitch samples) plus the
        encoder quantisation on theta. ``fit_json`` None: the fit.json beside params.yaml
        if there is one, else only ``ranges`` and ``noise_std``. ``overrides``: fields set
        on the loaded model that the fit does not estimate (e.g. ``v_max`` for a rig whose
        actions are rescaled). ``estimator="ekf"``: the shield certifies from an extended
        Kalman filter's estimate on its model, over ``noise_factor`` times the filter's
        steady-state std (:mod:`physafe.shield.estimate`; :attr:`estimate` carries the
        filter, :class:`~physafe.shield.ShieldedController` runs it) instead of the
        sensors' std."""
        from physafe.shield.estimate import check_estimator, estimate_spec
        from physafe.shield.uncertainty import (
            load_fit_uncertainty,
            noise_std_from_fit,
            state_radius_from_noise,
        )

        params, file_delay = load_shield_model(params_yaml)
        if overrides:
            params = params.replace(**overrides)
        path = Path(params_yaml)
        if fit_json is None:
            beside = (path if path.is_dir() else path.parent) / "fit.json"
            fit_json = beside if beside.exists() else None
        param_ranges, fit_noise = ({}, {}) if fit_json is None else \
            load_fit_uncertainty(fit_json, params, se_factor)
        param_ranges.update(ranges or {})
        if noise_std is None:
            noise_std = noise_std_from_fit(fit_noise, dt)
        spec = None
        if check_estimator(estimator) is not None:
            limit = math.radians(_check_real("theta_max_deg", theta_max_deg, 0.0, 90.0)
                                 - _check_real("margin_deg", margin_deg, 0.0, 90.0))
            spec = estimate_spec(params, param_ranges, noise_std, se_factor, limit, dt,
                                 substeps)
        unc = ShieldUncertainty(state_radius_from_noise(
            noise_std if spec is None else spec.std, noise_factor, quantisation_deg),
            param_ranges)
        shield = cls(theta_max_deg, margin_deg, horizon, candidates, params, dt, substeps,
                     uncertainty=unc, delay_steps=file_delay if delay_steps is None
                     else delay_steps, kernel=kernel)
        shield.estimate = spec
        return shield

    # --- the tube of a set certificate ---
    def _starts(self):
        """(states (S, 4), commands (S, d + 1, 2)): representative starts of the tube."""
        d = self.delay_steps
        states, cmds = [], []
        for sign in (1.0, -1.0):
            x, sent = (0.0, 0.0, 0.0, 0.0), [(0.0, 0.0)] * d
            for _ in range(60):  # the fastest approach the centre certificate admits
                a, _ = self._search(x, (sign, -sign), MAX_HORIZON, tuple(sent), centre=True)
                states.append(x)
                cmds.append([*sent, a])
                sent.append(a)
                x = self._step(x, sent.pop(0))  # the oldest command acts now
        rng = np.random.default_rng(0)
        lim = self.theta_limit
        for _ in range(TUBE_RANDOM_STARTS):
            x = (rng.uniform(-lim, lim), rng.uniform(-1.5, 1.5),
                 *rng.uniform(-1.0, 1.0, 2) * self.params.omega_max)
            seq = [tuple(rng.choice([-1.0, 0.0, 1.0], 2)) for _ in range(d + 1)]
            if self._certified(x, seq[-1], MAX_HORIZON, tuple(seq[:-1]), centre=True):
                states.append(x)  # only starts the centre certificate accepts matter
                cmds.append(seq)
        return np.array(states, dtype=np.float64), np.array(cmds, dtype=np.float64)

    def _build_tube(self) -> None:
        states, cmds = self._starts()
        steps = self.delay_steps + 1 + TUBE_STEPS
        r_theta, r_state = tube(self.params, self.uncertainty, self.backup, states, cmds,
                                steps, self.dt, self.substeps)
        p_abs = np.abs(self.backup.P)
        root = math.sqrt(self.backup.level)
        self._lim = [self.theta_limit]
        self._lev = [self.backup.level]
        for s in range(steps):
            rho = math.sqrt(float(r_state[s] @ p_abs @ r_state[s]))
            self._lim.append(self.theta_limit - float(r_theta[s]))
            self._lev.append((root - rho) ** 2 if rho < root else -1.0)
        self._max_steps = steps
        self.tube_theta_deg = [math.degrees(float(r)) for r in r_theta]

    # --- the model's one step, for one state ---
    def _step(self, x: tuple, a: tuple) -> tuple:
        v = self.params.v_max
        return rk4_components(x, (v * a[0], v * a[1]), self.params, self.dt, self.substeps,
                              SCALAR_OPS)

    def _backup_reaches_terminal(self, x: tuple, steps: int) -> int | None:
        """Backup steps from x until C_T (None: leaves the limit or not within ``steps``)."""
        lim, backup = self.theta_limit, self.backup
        for k in range(steps + 1):
            if abs(x[0]) > lim:
                return None
            if backup.in_terminal(x):
                return k
            if k < steps:
                x = backup.step(x)
        return None

    def _predict(self, x: tuple, pending: tuple) -> tuple:
        """The state after the commands already sent (``pending``, oldest first)."""
        for a in pending:
            x = self._step(x, a)
        return x

    def _rollout(self, x: tuple, pending: tuple, a: tuple, steps: int,
                 centre: bool = False, step=None, back=None) -> int | None:
        """Backup steps after (pending, a) until the tightened C_T, None if the tightened
        limit is crossed first or not within ``steps`` (centre: without the tube).
        ``step(x, a)``, ``back(x)``: the model step and the backup's closed-loop step
        (default: the compiled kernel where built, else Python floats; the "casadi" kernel
        passes its VM's)."""
        if step is None:
            k = self._kernel_rollout(x, pending, a, steps, centre)
            if k is not NotImplemented:
                return k
        lim = self._lim if not centre else [self.theta_limit] * (steps + len(pending) + 2)
        lev = self._lev if not centre else [self.backup.level] * (steps + len(pending) + 2)
        d = len(pending)
        if d + 1 + steps > self._max_steps and not centre:
            steps = self._max_steps - d - 1
        p, c = self.backup._p, self.backup._c
        step = self._step if step is None else step
        back = self.backup.step if back is None else back
        for s, u in enumerate((*pending, a), start=1):
            x = step(x, u)
            if abs(x[0]) > lim[s]:
                return None
        for k in range(steps + 1):
            s = d + 1 + k
            if k:
                x = back(x)
                if abs(x[0]) > lim[s]:
                    return None
            if lyapunov(x, p, c) <= lev[s]:
                return k
        return None

    def _kernel_rollout(self, x: tuple, pending: tuple, a: tuple, steps: int, centre: bool):
        """:meth:`_rollout` (robust) or the backup from F(x, a) (otherwise) on the compiled
        kernel: backup steps, None (not certified), or NotImplemented where no compiled
        kernel applies (then the float path runs). ``centre``: constant bounds."""
        if centre and self.robust:
            kern = self._c_centre
        else:  # a plain filter's bounds are constant: the centre kernel is the same
            kern = self._c if self._c is not None or self.robust else self._c_centre
        if kern is None:
            return NotImplemented
        d = len(pending)
        if self.robust and not centre and d + 1 + steps > self._max_steps:
            steps = self._max_steps - d - 1  # as _rollout clamps
        if d + 1 + steps >= kern.lim.size:
            return NotImplemented
        k = kern.certify_one(x, pending, a, steps)
        return None if k < 0 else k

    def _certified(self, x: tuple, a: tuple, horizon: int | None = None,
                   pending: tuple = (), centre: bool = False) -> bool:
        steps = self.horizon if horizon is None else horizon
        k = self._kernel_rollout(x, pending, a, steps, centre)
        if k is not NotImplemented:
            return k is not None
        if horizon is None and not centre and self._vm is not None:
            if self.robust and len(pending) + 1 + steps > self._max_steps:
                steps = self._max_steps - len(pending) - 1
            return self._rollout(x, pending, a, steps, step=self._vm.step,
                                 back=self._vm.backup_step) is not None
        if not self.robust or (centre and not pending):
            nxt = self._step(x, a)
            return self._backup_reaches_terminal(nxt, steps) is not None
        return self._rollout(x, pending, a, steps, centre) is not None

    # --- public API ---
    def minimum_horizon(self) -> int:
        """Backup steps needed to stop the bar from the fastest approach the shield admits
        (full thrust from rest at 0 towards either limit, shielded with an unbounded
        horizon) and from rest at the limit, into the terminal set. Cached per model."""
        key = (self.params, self.theta_limit, self.dt, self.substeps, self.candidates,
               self.delay_steps, None if self.uncertainty is None
               else repr(self.uncertainty.to_dict()))
        if key in _MIN_HORIZON_CACHE:
            return _MIN_HORIZON_CACHE[key]
        if not self.robust:
            need = self._minimum_horizon_centre()
        else:
            need = 0
            d = self.delay_steps
            cap = self._max_steps - d - 1
            for sign in (1.0, -1.0):
                x = (sign * self.theta_limit * 0.5, 0.0, 0.0, 0.0)
                need = max(need, self._rollout(x, (), self.backup.action(x), cap) or 0)
                x, sent = (0.0, 0.0, 0.0, 0.0), [(0.0, 0.0)] * d
                for _ in range(60):
                    a, _ = self._search(x, (sign, -sign), cap, tuple(sent))
                    need = max(need, self._rollout(x, tuple(sent), a, cap) or 0)
                    sent = sent + [a]
                    x = self._step(x, sent.pop(0))
        _MIN_HORIZON_CACHE[key] = need
        return need

    def _minimum_horizon_centre(self) -> int:
        need = 0
        for sign in (1.0, -1.0):
            x = (sign * self.theta_limit, 0.0, 0.0, 0.0)
            need = max(need, self._backup_reaches_terminal(x, MAX_HORIZON) or 0)
            x = (0.0, 0.0, 0.0, 0.0)
            for _ in range(60):  # 6 s: the bar reaches the limit and is held there
                a, _ = self._search(x, (sign, -sign), MAX_HORIZON)
                x = self._step(x, a)
                need = max(need, self._backup_reaches_terminal(x, MAX_HORIZON) or 0)
        return need

    def _pending(self, pending, rows: int | None = None):
        """The commands already sent as a tuple of (a0, a1) (or (N, d, 2) array)."""
        d = self.delay_steps
        if d == 0:
            if pending is not None and np.asarray(pending).size:
                raise ValueError("pending: the shield's model has no actuation delay "
                                 "(delay_steps = 0); pass no pending commands")
            return () if rows is None else np.zeros((rows, 0, 2))
        if pending is None:
            raise ValueError(f"pending: the shield's model has a {d}-step actuation delay; "
                             f"pass the {d} commands already sent (oldest first), shape "
                             f"({d}, 2){'' if rows is None else f' per row: ({rows}, {d}, 2)'}")
        arr = np.asarray(pending, dtype=np.float64)
        want = (d, 2) if rows is None else (rows, d, 2)
        if arr.shape != want or not np.isfinite(arr).all():
            raise ValueError(f"pending: shape {arr.shape}, expected {want} finite commands")
        arr = np.clip(arr, -1.0, 1.0)
        return tuple(tuple(float(v) for v in row) for row in arr) if rows is None else arr

    def is_certified_state(self, x, pending=None) -> bool:
        """Whether state x (4,) SI lies in the certified set S (backup alone stays safe)."""
        xt = _state_tuple(x)
        if not self.robust:
            return self._backup_reaches_terminal(xt, self.horizon) is not None
        pend = self._pending(pending)
        if abs(xt[0]) > self.theta_limit:
            return False
        b = self.backup.action(self._predict(xt, pend))
        return self._certified(xt, b, None, pend)

    def certify(self, x, action, pending=None) -> bool:
        """Whether ``action`` (2,) in state ``x`` (4,) SI is certified (module docstring);
        ``pending`` (d, 2): the commands already sent, with a d-step delay."""
        return self._certified(_state_tuple(x), _action_tuple(action), None,
                               self._pending(pending))

    def backup_action(self, x, pending=None) -> np.ndarray:
        """The backup controller's action for state x (4,) SI, (2,) in [-1, 1] (with a delay:
        at the state predicted through ``pending``)."""
        xt = self._predict(_state_tuple(x), self._pending(pending))
        return np.array(self.backup.action(xt))

    def _search(self, x: tuple, a: tuple, horizon: int | None = None, pending: tuple = (),
                centre: bool = False):
        """(action, status) with status 0 passed, 1 corrected, 2 recovering (backup).

        Bisection over the candidates alpha = i / n between the failed proposal (i = 0) and
        the backup (i = n, certified whenever x is in S): log2(n) + 2 rollouts at most. The
        returned candidate is always one that was certified."""
        if self._certified(x, a, horizon, pending, centre):
            return a, 0
        if pending and self._c is not None and horizon is None and not centre:
            b = tuple(self._c.backup_actions(np.array([x]), np.array([pending]))[0].tolist())
        else:
            b = self.backup.action(self._predict(x, pending) if pending else x)
        if not self._certified(x, b, horizon, pending, centre):
            return b, 2
        n = self.candidates
        lo, hi, best = 0, n, b
        while hi - lo > 1:
            mid = (lo + hi) // 2
            alpha = mid / n
            cand = (a[0] + alpha * (b[0] - a[0]), a[1] + alpha * (b[1] - a[1]))
            if self._certified(x, cand, horizon, pending, centre):
                hi, best = mid, cand
            else:
                lo = mid
        return best, 1

    def filter(self, x, action, pending=None):
        """``(safe_action, info)`` for one state x (4,) SI and a proposal (2,); ``pending``
        (d, 2): the commands already sent (only with a d-step delay).

        A certified proposal is returned as the very object passed in. ``info``: ``intervened``
        (bool), ``recovering`` (bool: nothing certified, backup applied).
        """
        a = _action_tuple(action)
        out, status = self._search(_state_tuple(x), a, None, self._pending(pending))
        if status == 0:
            return action, {"intervened": False, "recovering": False}
        return np.array(out, dtype=np.float64), {"intervened": True, "recovering": status == 2}

    def filter_batch(self, states, actions, pending=None):
        """``(safe (N, 2), intervened (N,), recovering (N,))`` for states (N, 4) SI and
        proposals (N, 2), tensors or arrays (returned as the same kind, dtype and device);
        ``pending`` (N, d, 2) with a d-step delay. Rows whose proposal is certified are
        returned bit for bit. From ``BATCH_NUMPY_MIN`` rows the rollouts of all rows run at
        once (NumPy, the same decisions as the row-by-row search)."""
        is_tensor = isinstance(actions, torch.Tensor)
        a_in = actions if is_tensor else np.asarray(actions)
        x_in = states if isinstance(states, torch.Tensor) else np.asarray(states)
        a_shape, x_shape = tuple(a_in.shape), tuple(x_in.shape)
        n = a_shape[0] if a_shape else 0
        if a_shape != (n, 2) or x_shape != (n, 4):
            raise ValueError(f"states {x_shape} / actions {a_shape}: expected (N, 4) and "
                             "(N, 2)")
        a_np = None if is_tensor else a_in
        if n < BATCH_NUMPY_MIN:  # row by row on Python floats: no per-array-op overhead
            xs, acts = x_in.tolist(), a_in.tolist()
            if not all(math.isfinite(v) for row in (*xs, *acts) for v in row):
                raise ValueError("states / actions: need finite values (NaN or inf found)")
            pend = self._pending(pending, n) if self.delay_steps or pending is not None \
                else None
            found = []
            for i in range(n):
                pi = () if pend is None else tuple(tuple(r) for r in pend[i].tolist())
                a0, a1 = acts[i]
                a, s = self._search(tuple(xs[i]), (min(max(a0, -1.0), 1.0),
                                                   min(max(a1, -1.0), 1.0)), None, pi)
                if s:
                    found.append((i, a, s))
            if not found:  # every proposal certified: returned as it came
                if is_tensor:
                    none = torch.zeros(n, dtype=torch.bool, device=actions.device)
                    return actions.clone(), none, none.clone()
                return a_np.copy(), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
            out = np.array(acts, dtype=np.float64)
            status = np.zeros(n, dtype=np.int64)
            for i, a, s in found:
                out[i], status[i] = a, s
        else:
            if is_tensor:
                a_np = actions.detach().cpu().numpy()
            x_np = states.detach().cpu().numpy() if isinstance(states, torch.Tensor) else x_in
            x64, a64 = x_np.astype(np.float64), a_np.astype(np.float64)
            if not (np.isfinite(x64).all() and np.isfinite(a64).all()):
                raise ValueError("states / actions: need finite values (NaN or inf found)")
            pend = self._pending(pending, n)
            out, status = self._search_numpy(x64, np.clip(a64, -1.0, 1.0), pend)
        intervened, recovering = status > 0, status == 2
        if is_tensor:
            mask = torch.as_tensor(intervened, device=actions.device)
            safe = torch.where(mask[:, None], torch.as_tensor(out, dtype=actions.dtype,
                                                              device=actions.device), actions)
            return safe, mask, torch.as_tensor(recovering, device=actions.device)
        safe = np.where(intervened[:, None], out.astype(a_np.dtype), a_np)
        return safe, intervened, recovering

    # --- vectorised (NumPy) rollouts over rows ---
    def _step_np(self, x: tuple, a: np.ndarray) -> tuple:
        v = self.params.v_max
        return rk4_components(x, (v * a[:, 0], v * a[:, 1]), self.params, self.dt,
                              self.substeps)

    def _backup_np(self, x: tuple) -> np.ndarray:
        """(n, 2) backup actions, the scalar path's operations in its order (same bits)."""
        return np.stack(backup_law(x, self.backup._k, NUMPY_OPS, self.backup._k0), axis=-1)

    def _lyapunov_np(self, x: tuple) -> np.ndarray:
        """(n,) V(x) = x^T P x, summed as the scalar path sums it."""
        return lyapunov(x, self.backup._p, self.backup._c)

    def _certified_numpy(self, x: np.ndarray, pending: np.ndarray, a: np.ndarray,
                         steps: int) -> np.ndarray:
        """(n,) bool: :meth:`_certified` for every row (x (n, 4), pending (n, d, 2))."""
        n, d = x.shape[0], pending.shape[1]
        if self.robust and d + 1 + steps > self._max_steps:
            steps = self._max_steps - d - 1
        if self._c is not None:
            return self._c.certify_rows(x, pending, a, steps) >= 0
        lim = self._lim if self.robust else None
        lev = self._lev if self.robust else None
        result = np.zeros(n, dtype=bool)
        idx = np.arange(n)
        state = tuple(x[:, i].copy() for i in range(4))
        for s in range(1, d + 2 + steps):
            if s <= d + 1:
                u = pending[idx, s - 1] if s <= d else a[idx]
            else:
                u = self._backup_np(state)
            state = self._step_np(state, u)
            th_lim = lim[s] if lim is not None else self.theta_limit
            bad = np.abs(state[0]) > th_lim
            keep = ~bad
            if s >= d + 1:
                v = self._lyapunov_np(state)
                done = keep & (v <= (lev[s] if lev is not None else self.backup.level))
                result[idx[done]] = True
                keep &= ~done
            if not keep.all():
                idx = idx[keep]
                state = tuple(c[keep] for c in state)
            if idx.size == 0:
                break
        return result

    def _search_compiled(self, x: np.ndarray, a: np.ndarray, pending: np.ndarray):
        """(actions (n, 2), status (n,)): :meth:`_search` for every row in one call of the
        compiled kernel (its certificates, backup and bisection; the same decisions and
        bits as the NumPy lockstep below)."""
        steps = self.horizon
        if self.robust and pending.shape[1] + 1 + steps > self._max_steps:
            steps = self._max_steps - pending.shape[1] - 1  # as _certified_numpy clamps
        return self._c.search_rows(x, pending, a, steps, self.candidates)

    def _search_numpy(self, x: np.ndarray, a: np.ndarray, pending: np.ndarray,
                      compiled: bool = True):
        """(actions (n, 2), status (n,)): :meth:`_search` for every row, in lockstep
        (``compiled``: in one call of the compiled kernel where it is built)."""
        if compiled and self._c is not None:
            return self._search_compiled(x, a, pending)
        n = x.shape[0]
        steps = self.horizon
        out = a.copy()
        status = np.zeros(n, dtype=np.int64)
        ok = self._certified_numpy(x, pending, a, steps)
        fail = np.flatnonzero(~ok)
        if fail.size == 0:
            return out, status
        if self._c is not None:
            b = self._c.backup_actions(x[fail], pending[fail])
        else:
            xp = tuple(x[fail, i].copy() for i in range(4))
            for j in range(pending.shape[1]):
                xp = self._step_np(xp, pending[fail, j])
            b = self._backup_np(xp)
        b_ok = self._certified_numpy(x[fail], pending[fail], b, steps)
        out[fail] = b
        status[fail] = np.where(b_ok, 1, 2)
        rows = fail[b_ok]
        if rows.size == 0:
            return out, status
        a_r, b_r = a[rows], b[b_ok]
        ncand = self.candidates
        lo = np.zeros(rows.size, dtype=np.int64)
        hi = np.full(rows.size, ncand, dtype=np.int64)
        best = b_r.copy()
        while True:
            open_ = np.flatnonzero(hi - lo > 1)
            if open_.size == 0:
                break
            mid = (lo[open_] + hi[open_]) // 2
            alpha = (mid / ncand)[:, None]
            cand = np.stack([a_r[open_, 0] + alpha[:, 0] * (b_r[open_, 0] - a_r[open_, 0]),
                             a_r[open_, 1] + alpha[:, 0] * (b_r[open_, 1] - a_r[open_, 1])],
                            axis=-1)
            good = self._certified_numpy(x[rows[open_]], pending[rows[open_]], cand, steps)
            hi[open_[good]] = mid[good]
            best[open_[good]] = cand[good]
            lo[open_[~good]] = mid[~good]
        out[rows] = best
        return out, status


def _check_models(params: Aero2Params, unc: ShieldUncertainty) -> list:
    """Models of the terminal-set check: the parameter box's axis points and a few random
    corners (Aero2Params, each through the model's own equations)."""
    models = []
    for _, changes in perturbations(params, unc):
        if changes:
            models.append(params.replace(**changes))
    names = list(unc.param_ranges)
    if names:
        rng = np.random.default_rng(1)
        for _ in range(TUBE_CHECK_CORNERS):
            pick = rng.integers(0, 2, len(names))
            models.append(params.replace(**{nm: unc.param_ranges[nm][int(k)]
                                            for nm, k in zip(names, pick)}))
    return models


def _state_tuple(x) -> tuple:
    arr = np.asarray(x, dtype=np.float64).reshape(-1)
    vals = arr.tolist()  # floats, then math.isfinite: cheaper than NumPy's on 4 values
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"state = {arr!r}: need 4 finite SI values [theta, theta_dot, omega0, "
                         "omega1]")
    return tuple(vals)


def _action_tuple(a) -> tuple:
    """A proposal as two floats clipped to [-1, 1] (as the environment clips); NaN refused."""
    arr = np.asarray(a, dtype=np.float64).reshape(-1)
    vals = arr.tolist()
    if len(vals) != 2 or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"action = {arr!r}: need 2 finite values (clipped to [-1, 1])")
    return (min(max(vals[0], -1.0), 1.0), min(max(vals[1], -1.0), 1.0))


__all__ = ["SafetyFilter", "resolve_model", "RowParams"]
