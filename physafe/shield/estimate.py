"""The shield's state estimate: the MPC's EKF on the shield's own model, and the box it gives.

Why. The certificate covers a box around the state it is handed. Around a raw measurement
that box is 3 sensor std wide; at ``severe`` sensors (0.5 deg, 2 deg/s, 5 rad/s) no terminal
set about the origin is invariant with the backup acting on measurements that far off, and
the certificate drops the noise (``terminal_covers_noise = False``). The model predicts each
step from the command it knows was sent; folding the measurements into that prediction (the
extended Kalman filter of :mod:`physafe.controllers.estimator`) leaves an error a fraction of
the sensors' (nominal model, severe sensors: 0.37x pitch, 0.15x rate, 0.42x rotor speed).

How (``SafetyFilter.from_identified(..., estimator="ekf")``):

* process noise Q: how far one step of the model may be off the plant. Per state, the
  largest one-step deviation over the parameter box (:func:`model_step_error`: every axis
  end of the box, from ``STEP_ERROR_SAMPLES`` states and commands across the operating
  range, the parameters' deviations combined as independent errors) divided by the box's
  ``se_factor`` (one standard error's worth), never below the EKF's default
  (:data:`~physafe.controllers.estimator.DEFAULT_PROCESS_STD`);
* the estimate's std: the steady state of the filter's covariance recursion
  (:func:`riccati_steady_state`) at the model's linearisations at those states, the
  largest per state over them, with a 5 % reserve (:func:`steady_state_std`);
* the certified box: ``noise_factor`` times that std plus the encoder count on the pitch
  (:func:`~physafe.shield.uncertainty.state_radius_from_noise`), in place of the
  sensors' std.

At run time :class:`StateEstimator` runs the EKF on the measurements and the commands the
plant acted on (with a k-step delay, the one sent k + 1 steps ago), and the shield
certifies from its estimate. Its predict + update is
:meth:`KalmanEstimator.step <physafe.controllers.estimator.KalmanEstimator.step>`'s equations
traced through CasADi and compiled to C with the shield kernel's compiler and cache
(:func:`compiled_ekf_step`; equal to the NumPy equations to 1e-10, tested; ~3x cheaper per
step); without a C compiler the NumPy equations run (``StateEstimator.backend``). It
counts the steps where the filter's own std exceeds the std the box was built for
(:attr:`StateEstimator.wide_steps`: mostly the first ~2 s after a reset, while the
covariance converges from the sensors') and the steps it falls back to the raw measurement
(the consistency monitor tripped: the model does not explain the data).

What it assumes, beyond the certificate's own assumptions: the estimate's error stays within
``noise_factor`` of its steady-state std. That holds for a Gaussian error with that
covariance; a parameter error is not white noise, it biases the prediction for as long as
it lasts, so whether the box holds the true state is measured, not proven
(``estimate_inside_rate`` in the shield study).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from physafe.controllers.estimator import NIS_LIMIT, NIS_MEMORY
from physafe.dynamics import Aero2Params, rk4_components

ESTIMATORS = ("ekf",)
STEP_ERROR_SAMPLES = 256
RICCATI_ITERATIONS = 400
# the steady-state std is the largest over sampled linearisations; the filter, linearised
# where it runs, meets others (measured: up to 1.0001x on the moderate sensors): a reserve
STD_RESERVE = 1.05


@dataclass(frozen=True)
class EstimateSpec:
    """The EKF a shield certifies from: sensor ``noise_std``, ``process_std`` and the
    steady-state estimate ``std`` its box was built from, each (4,) SI."""

    noise_std: tuple[float, float, float, float]
    process_std: tuple[float, float, float, float]
    std: tuple[float, float, float, float]

    def to_dict(self) -> dict:
        return {"estimator": "ekf", "noise_std": list(self.noise_std),
                "process_std": list(self.process_std), "std": list(self.std)}

    def wide(self, std) -> bool:
        """Whether a filter's std (4 floats, SI) exceeds the one the box was built for on
        any state (beyond float rounding): the box then does not cover 3 of its std. In
        Python floats: NumPy reductions on 4 values measured ~0.3 ms a call between
        environment steps."""
        return any(s > m * (1.0 + 1e-6) for s, m in zip(std, self.std))


def check_estimator(value) -> str | None:
    """None (the raw measurement) or one of :data:`ESTIMATORS`."""
    if value is not None and value not in ESTIMATORS:
        raise ValueError(f"estimator = {value!r}: allowed None (the raw measurement) or one "
                         f"of {ESTIMATORS}")
    return value


def operating_samples(params: Aero2Params, theta_limit: float, samples: int = STEP_ERROR_SAMPLES,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(states (S, 4), normalised commands (S, 2)) spread over the operating range: pitch
    within the limit, rate within +/-1.5 rad/s, rotor speeds and commands within their
    ranges (commands at -1, 0 or 1 half the time: saturation is common)."""
    rng = np.random.default_rng(seed)
    states = np.column_stack([rng.uniform(-theta_limit, theta_limit, samples),
                              rng.uniform(-1.5, 1.5, samples),
                              rng.uniform(-1.0, 1.0, (samples, 2)) * params.omega_max])
    cmds = rng.uniform(-1.0, 1.0, (samples, 2))
    corner = rng.random(samples) < 0.5
    cmds[corner] = rng.choice([-1.0, 0.0, 1.0], (int(corner.sum()), 2))
    return states, cmds


def model_step_error(params: Aero2Params, param_ranges: dict, states: np.ndarray,
                     cmds: np.ndarray, dt: float, substeps: int) -> np.ndarray:
    """(4,) SI: one step's deviation from the centre model over the parameter box, per state
    component: per parameter the larger deviation of its two ends, combined over the
    parameters as independent errors (root sum of squares), the largest over the samples
    ``states`` (S, 4) under ``cmds`` (S, 2)."""
    from physafe.shield.uncertainty import RowParams

    names = [n for n, (lo, hi) in param_ranges.items()
             if (lo, hi) != (getattr(params, n),) * 2]
    if not names:
        return np.zeros(4)
    s = states.shape[0]
    ends = [{}] + [{n: e} for n in names for e in param_ranges[n]]  # centre, lo, hi, ...
    values = {n: np.repeat([ch.get(n, getattr(params, n)) for ch in ends], s)
              for n in names}
    x = np.tile(np.asarray(states, dtype=np.float64), (len(ends), 1))
    a = np.tile(np.asarray(cmds, dtype=np.float64), (len(ends), 1)) * params.v_max
    nxt = np.stack(rk4_components(tuple(x.T), (a[:, 0], a[:, 1]),
                                  RowParams(params, values), dt, substeps), axis=-1)
    nxt = nxt.reshape(len(ends), s, 4)
    dev = np.abs(nxt[1:] - nxt[:1]).reshape(len(names), 2, s, 4).max(axis=1)  # (A, S, 4)
    return np.sqrt(np.square(dev).sum(axis=0)).max(axis=0)


def linearisations(params: Aero2Params, states: np.ndarray, cmds: np.ndarray, dt: float,
                   substeps: int) -> np.ndarray:
    """(S, 4, 4): dF/dx of the model's control step at each (state, command), by central
    differences (steps scaled to each component)."""
    v = params.v_max
    volts = (v * cmds[:, 0], v * cmds[:, 1])
    scale = np.array([1e-5, 1e-5, 1e-3, 1e-3])
    out = np.empty((states.shape[0], 4, 4))
    for j in range(4):
        hi, lo = states.copy(), states.copy()
        hi[:, j] += scale[j]
        lo[:, j] -= scale[j]
        f_hi = np.stack(rk4_components(tuple(hi.T), volts, params, dt, substeps), axis=-1)
        f_lo = np.stack(rk4_components(tuple(lo.T), volts, params, dt, substeps), axis=-1)
        out[:, :, j] = (f_hi - f_lo) / (2.0 * scale[j])
    return out


def riccati_steady_state(a: np.ndarray, q_std, r_std,
                         iterations: int = RICCATI_ITERATIONS) -> np.ndarray:
    """Posterior covariance (..., n, n) the EKF settles to for x+ = A x + w, y = x + e
    (Q = diag(q_std^2), R = diag(r_std^2)), iterated from P = R:
    ``P- = A P A^T + Q``, ``P = P- - P- (P- + R)^-1 P-``. ``a``: (n, n) or (..., n, n)."""
    a = np.asarray(a, dtype=np.float64)
    q = np.diag(np.square(np.asarray(q_std, dtype=np.float64)))
    r = np.diag(np.square(np.asarray(r_std, dtype=np.float64)))
    p = np.broadcast_to(r, a.shape).copy()
    for _ in range(iterations):
        pm = a @ p @ np.swapaxes(a, -1, -2) + q
        gain = np.swapaxes(np.linalg.solve(pm + r, np.swapaxes(pm, -1, -2)), -1, -2)
        p = pm - gain @ pm
        p = 0.5 * (p + np.swapaxes(p, -1, -2))
    return p


def steady_state_std(params: Aero2Params, noise_std, process_std, states: np.ndarray,
                     cmds: np.ndarray, dt: float, substeps: int) -> np.ndarray:
    """(4,) SI: per state, the largest steady-state estimate std over the linearisations
    at ``states`` / ``cmds``, times ``STD_RESERVE``."""
    p = riccati_steady_state(linearisations(params, states, cmds, dt, substeps),
                             process_std, noise_std)
    return STD_RESERVE * np.sqrt(np.max(np.diagonal(p, axis1=-2, axis2=-1), axis=0))


def estimate_spec(params: Aero2Params, param_ranges: dict, noise_std, se_factor: float,
                  theta_limit: float, dt: float, substeps: int) -> EstimateSpec:
    """The EKF for a shield on ``params`` with ``param_ranges`` (the box, ``se_factor``
    standard errors wide) and sensors of ``noise_std`` (4,) SI (module docstring)."""
    from physafe.controllers.estimator import DEFAULT_PROCESS_STD

    noise = np.asarray(noise_std, dtype=np.float64)
    if noise.shape != (4,) or not np.all(np.isfinite(noise)) or np.any(noise <= 0):
        raise ValueError(f"estimator: noise_std = {noise_std!r}: need 4 finite values > 0 "
                         "(the EKF weighs each sensor by its noise)")
    if not (math.isfinite(se_factor) and se_factor > 0):
        raise ValueError(f"estimator: se_factor = {se_factor!r}: allowed range (0, inf)")
    states, cmds = operating_samples(params, theta_limit)
    step_err = model_step_error(params, param_ranges, states, cmds, dt, substeps)
    process = np.maximum(step_err / se_factor, np.asarray(DEFAULT_PROCESS_STD))
    std = steady_state_std(params, noise, process, states, cmds, dt, substeps)
    return EstimateSpec(tuple(float(s) for s in noise), tuple(float(s) for s in process),
                        tuple(float(s) for s in std))


EKF_DRIVER = r"""
#define PE_W %(sz_w)d
#define PE_IW %(sz_iw)d
CASADI_SYMBOL_EXPORT void physafe_ekf_call(const double* x, const double* p, const double* y,
    const double* v, const double* q, const double* r, double* xo, double* po, double* nis) {
  const casadi_real* arg[6]; casadi_real* res[3];
  casadi_int iw[PE_IW + 1]; casadi_real w[PE_W + 1];
  arg[0] = x; arg[1] = p; arg[2] = y; arg[3] = v; arg[4] = q; arg[5] = r;
  res[0] = xo; res[1] = po; res[2] = nis;
  casadi_f0(arg, res, iw, w, 0);
}
CASADI_SYMBOL_EXPORT void physafe_ekf_rows(long long n, const unsigned char* active,
    const double* x, const double* p, const double* y, const double* v, const double* q,
    const double* r, double* xo, double* po, double* nis) {
  long long i;
  for (i = 0; i < n; ++i) {
    if (active[i]) physafe_ekf_call(x + 4 * i, p + 16 * i, y + 4 * i, v + 2 * i, q, r,
                                    xo + 4 * i, po + 16 * i, nis + i);
  }
}
"""


def ekf_step_function(params: Aero2Params, dt: float, substeps: int):
    """CasADi function (x (4,), P (4, 4), y (4,), v (2,) volts, q (4,), r (4,) variances) ->
    (x, P, NIS): :meth:`KalmanEstimator.step <physafe.controllers.estimator.KalmanEstimator.step>`'s
    equations (predict with the model's RK4 and its exact Jacobian, update in Joseph form,
    symmetrised), traced symbolically so that they can be compiled."""
    from physafe.dynamics.symbolic import casadi, casadi_ops

    x, p = casadi.SX.sym("x", 4), casadi.SX.sym("p", 4, 4)
    y, v = casadi.SX.sym("y", 4), casadi.SX.sym("v", 2)
    q, r = casadi.SX.sym("q", 4), casadi.SX.sym("r", 4)
    nxt = casadi.vertcat(*rk4_components((x[0], x[1], x[2], x[3]), (v[0], v[1]), params, dt,
                                         substeps, casadi_ops()))
    a = casadi.jacobian(nxt, x)
    p_pred = casadi.mtimes([a, p, a.T]) + casadi.diag(q)
    s = p_pred + casadi.diag(r)
    nu = y - nxt
    nis = casadi.mtimes(nu.T, casadi.solve(s, nu))
    gain = casadi.solve(s, p_pred).T  # P- S^-1, both symmetric
    i_k = casadi.SX.eye(4) - gain
    p_new = casadi.mtimes([i_k, p_pred, i_k.T]) + casadi.mtimes([gain, casadi.diag(r), gain.T])
    return casadi.Function("physafe_ekf", [x, p, y, v, q, r],
                           [nxt + casadi.mtimes(gain, nu), 0.5 * (p_new + p_new.T), nis])


_EKF_LIBRARIES: dict = {}


def compiled_ekf_library(params: Aero2Params, dt: float, substeps: int):
    """The EKF step compiled to C (the shield kernel's compiler and cache,
    :mod:`physafe.shield.kernel`) as a ctypes library, or None (no compiler or CasADi)."""
    import ctypes

    from physafe.shield.kernel import cache_dir, casadi, compile_library, compiler

    if casadi is None or compiler() is None:
        return None
    key = (dataclasses.astuple(params), float(dt), int(substeps), str(cache_dir()))
    if key not in _EKF_LIBRARIES:
        fn = ekf_step_function(params, dt, substeps)
        gen = casadi.CodeGenerator("physafe_ekf", {"with_header": False})
        gen.add(fn)
        source = gen.dump() + EKF_DRIVER % {"sz_w": int(fn.sz_w()), "sz_iw": int(fn.sz_iw())}
        try:
            lib = ctypes.CDLL(str(compile_library(source, compiler())))
        except (RuntimeError, OSError):
            return None
        lib.physafe_ekf_call.argtypes = [ctypes.c_void_p] * 9
        lib.physafe_ekf_call.restype = None
        lib.physafe_ekf_rows.argtypes = [ctypes.c_longlong] + [ctypes.c_void_p] * 10
        lib.physafe_ekf_rows.restype = None
        _EKF_LIBRARIES[key] = lib
    return _EKF_LIBRARIES[key]


def compiled_ekf_step(params: Aero2Params, dt: float, substeps: int):
    """``step(x, p, y, v, q_var, r_var) -> (x, P, nis)`` compiled to C
    (:func:`compiled_ekf_library`), or None (the caller keeps the NumPy equations)."""
    lib = compiled_ekf_library(params, dt, substeps)
    if lib is None:
        return None
    xo, po, nis = np.zeros(4), np.zeros((4, 4)), np.zeros(1)

    def step(x, p, y, v, q_var, r_var):
        args = [np.ascontiguousarray(a, dtype=np.float64) for a in (x, p, y, v, q_var, r_var)]
        lib.physafe_ekf_call(*(a.ctypes.data for a in args), xo.ctypes.data, po.ctypes.data,
                             nis.ctypes.data)
        return xo.copy(), po.T.copy(), float(nis[0])  # CasADi's matrices are column-major

    return step


def compiled_ekf_rows(params: Aero2Params, dt: float, substeps: int):
    """``rows(active (N,) bool, x (N, 4), p (N, 4, 4), y (N, 4), v (N, 2) volts, q_var (4,),
    r_var (4,)) -> (x (N, 4), P (N, 4, 4), nis (N,))``: the compiled step on every active
    row in one call (each row the same C call as :func:`compiled_ekf_step`'s, so the same
    numbers; inactive rows come back as zeros), or None."""
    lib = compiled_ekf_library(params, dt, substeps)
    if lib is None:
        return None

    def rows(active, x, p, y, v, q_var, r_var):
        n = len(active)
        mask = np.ascontiguousarray(active, dtype=np.uint8)
        # P is symmetric (the update symmetrises it): row- and column-major agree on input
        args = [np.ascontiguousarray(a, dtype=np.float64) for a in (x, p, y, v, q_var, r_var)]
        xo, po, nis = np.zeros((n, 4)), np.zeros((n, 4, 4)), np.zeros(n)
        lib.physafe_ekf_rows(n, mask.ctypes.data, *(a.ctypes.data for a in args),
                             xo.ctypes.data, po.ctypes.data, nis.ctypes.data)
        # column-major out, but the update returns 0.5 (P + P^T): exactly symmetric
        return xo, po, nis

    return rows


def shield_kalman(params: Aero2Params, spec: EstimateSpec, dt: float, substeps: int):
    """The MPC's EKF on ``params``; its predict + update compiled when a C compiler is
    there (:func:`compiled_ekf_step`), else the NumPy equations. Returns (filter, backend)."""
    from physafe.controllers.estimator import KalmanEstimator
    from physafe.controllers.mpc import discrete_step_function

    kalman = KalmanEstimator(discrete_step_function(params, dt, substeps), spec.noise_std,
                             spec.process_std)
    compiled = compiled_ekf_step(params, dt, substeps)
    if compiled is None:
        return kalman, "numpy"
    q_var, r_var = np.diag(kalman.q).copy(), np.diag(kalman.r).copy()
    kalman.step = lambda x, p, y, v: compiled(x, p, y, v, q_var, r_var)
    return kalman, "c"


class StateEstimator:
    """The EKF a shield certifies from, over ``num_envs`` rows in lockstep.

    ``update(measured (N, 4) SI) -> estimate (N, 4)``, then ``sent(commands (N, 2))`` with
    the normalised commands sent this step. With a k-step delay the command that acted over
    the last step is the one sent k + 1 steps ago (zeros before: the plant starts with
    zeros queued, as the environment does).
    """

    def __init__(self, params: Aero2Params, spec: EstimateSpec, delay_steps: int, dt: float,
                 substeps: int):
        self.params, self.spec, self.delay_steps = params, spec, int(delay_steps)
        self.kalman, self.backend = shield_kalman(params, spec, dt, substeps)
        # every row's step in one compiled call (a Python loop over the rows cost ~0.2 ms
        # a row per environment step, 13 ms for 64 envs)
        self._rows = compiled_ekf_rows(params, dt, substeps) if self.backend == "c" else None
        self._q_var = np.diag(self.kalman.q).copy()
        self._r_var = np.diag(self.kalman.r).copy()
        self.reset(1)

    def reset(self, num_envs: int) -> None:
        self.kalman.reset(num_envs)
        self.num_envs = num_envs
        self._history = np.zeros((num_envs, self.delay_steps + 1, 2))
        self.steps = self.wide_steps = self.fallback_steps = 0

    def reset_rows(self, rows: np.ndarray) -> None:
        """Start the rows ``rows`` ((N,) bool) afresh: a new episode (the next measurement
        initialises them, no command is queued), the others untouched."""
        rows = np.asarray(rows, dtype=bool)
        self.kalman.started[rows] = False
        self.kalman.consistent[rows] = True
        self.kalman.nis_mean[rows] = 4.0
        self._history[rows] = 0.0

    def update(self, measured: np.ndarray) -> np.ndarray:
        y = np.asarray(measured, dtype=np.float64)
        if y.shape != (self.num_envs, 4):
            raise ValueError(f"measured state: shape {y.shape}, expected ({self.num_envs}, 4)")
        v = self.params.v_max * self._history[:, 0]
        out = self._estimate_rows(y, v)
        # a ufunc on the strided diagonal view measured ~0.25 ms a call between environment
        # steps (~0.01 ms on a contiguous copy); np.clip(..., 0.0, None) was as slow
        std = np.sqrt(np.maximum(np.diagonal(self.kalman.p, axis1=1, axis2=2).copy(), 0.0))
        self.steps += self.num_envs
        # counted without NumPy reductions: np.any(..., axis=1).sum() measured ~0.3 ms a call
        # between environment steps, these ~0.01 ms per row
        self.fallback_steps += self.num_envs - int(np.count_nonzero(self.kalman.consistent))
        self.wide_steps += sum(self.spec.wide(row) for row in std.tolist())
        return out

    def _estimate_rows(self, y: np.ndarray, v: np.ndarray) -> np.ndarray:
        """:meth:`KalmanEstimator.estimate <physafe.controllers.estimator.KalmanEstimator
        .estimate>` on every row at once (the same rules, the same numbers): a row not
        started (a reset) or switched off by the monitor takes the measurement (P = R); the
        others predict + update, and a row whose innovations' mean leaves ``NIS_LIMIT``
        switches off and takes the measurement."""
        k = self.kalman
        if len(y) == 1:  # one row (evaluation, the rig): its own call is cheaper than the
            # masks below (bench_shield --only ekf-rows), with the same numbers
            k.estimate(0, y[0], v[0])
            return k.x.copy()
        fresh = ~(k.started & k.consistent)
        stepped = ~fresh
        if stepped.any():
            if self._rows is not None:
                x_new, p_new, nis = self._rows(stepped, k.x, k.p, y, v, self._q_var,
                                               self._r_var)
            else:
                x_new, p_new, nis = np.zeros_like(k.x), np.zeros_like(k.p), np.zeros(len(y))
                for i in np.flatnonzero(stepped):
                    x_new[i], p_new[i], nis[i] = k.step(k.x[i], k.p[i], y[i], v[i])
            k.nis_mean[stepped] += (nis[stepped] - k.nis_mean[stepped]) / NIS_MEMORY
            failed = stepped & ~(k.nis_mean <= NIS_LIMIT)  # (NaN fails too)
            k.consistent[failed] = False
            kept = stepped & ~failed
            k.x[kept], k.p[kept] = x_new[kept], p_new[kept]
            fresh = fresh | failed
        k.x[fresh], k.p[fresh] = y[fresh], k.r
        k.started[fresh] = True
        return k.x.copy()

    def sent(self, commands: np.ndarray) -> None:
        c = np.minimum(np.maximum(np.asarray(commands, dtype=np.float64), -1.0), 1.0)
        self._history = np.concatenate([self._history[:, 1:], c[:, None]], axis=1)

    def state_dict(self) -> dict:
        """Everything the filter carries between steps (a training checkpoint's)."""
        k = self.kalman
        return {"x": k.x.copy(), "p": k.p.copy(), "started": k.started.copy(),
                "consistent": k.consistent.copy(), "nis_mean": k.nis_mean.copy(),
                "history": self._history.copy(), "steps": self.steps,
                "wide_steps": self.wide_steps, "fallback_steps": self.fallback_steps}

    def load_state_dict(self, state: dict) -> None:
        k = self.kalman
        n = state["x"].shape[0]
        if state["history"].shape != (n, self.delay_steps + 1, 2):
            raise ValueError(f"estimator state: command history of shape "
                             f"{state['history'].shape}, expected ({n}, "
                             f"{self.delay_steps + 1}, 2) for a {self.delay_steps}-step delay")
        self.num_envs = n
        k.x, k.p = state["x"].copy(), state["p"].copy()
        k.started, k.consistent = state["started"].copy(), state["consistent"].copy()
        k.nis_mean, self._history = state["nis_mean"].copy(), state["history"].copy()
        self.steps, self.wide_steps = state["steps"], state["wide_steps"]
        self.fallback_steps = state["fallback_steps"]

    def report(self) -> dict:
        n = self.steps
        return {"estimate_wide_rate": self.wide_steps / n if n else float("nan"),
                "estimate_fallback_rate": self.fallback_steps / n if n else float("nan")}


def estimator_for(shield) -> StateEstimator | None:
    """The EKF a shield built with ``estimator="ekf"`` certifies from (on one row; ``reset``
    it to the number of envs), else None (the shield certifies from the measurement)."""
    spec = getattr(shield, "estimate", None)
    if spec is None:
        return None
    return StateEstimator(shield.params, spec, shield.delay_steps, shield.dt, shield.substeps)


__all__ = ["EstimateSpec", "StateEstimator", "estimator_for", "shield_kalman", "estimate_spec",
           "riccati_steady_state",
           "steady_state_std", "model_step_error", "linearisations", "operating_samples",
           "check_estimator", "ESTIMATORS"]
