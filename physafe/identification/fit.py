"""Fit the model's parameters to recorded data through the same torch RK4 (multiple shooting).

Each experiment's first ``1 - holdout`` is cut into windows of ``window_seconds``. Every
window starts from its own free initial state x0 (initialised from the measurements; the
pitch rate by central differences when it is not measured) and is simulated by
:func:`physafe.dynamics.model.rk4_components` with the recorded voltages (zero-order hold,
``ceil(dt / 0.02 s)`` RK4 micro-steps per sample: at 10 Hz the environments' 5). Unknowns:
the fitted parameters and every window's x0. Residuals: measured minus simulated pitch,
rotor speeds (and pitch rate, when recorded), each channel divided by its noise level
(re-estimated from the residuals' median absolute deviation).

* Positivity by construction: a fitted value is ``start * exp(z)`` (``reverse_thrust_ratio``
  is ``sigmoid(z)``, inside (0, 1)).
* Robust loss: Huber (threshold 1.345 noise levels), by iteratively reweighted
  Levenberg-Marquardt steps. The Jacobian: central differences through the torch RK4,
  every perturbation in one batched pass (one per parameter, and one per initial-state
  component serving all windows at once, the windows being independent). Forward-mode
  autodiff (``torch.func.jvp`` / ``torch.autograd.forward_ad``) gives the same columns but
  ran 35-50x slower in eager PyTorch here; the tests check the columns against autograd.
* Standard errors: the Gauss-Newton covariance ``(J^T W J / s^2 + P)^-1`` (initial states
  included, so they are the marginal errors of the parameters). ``P``: a weak log-normal
  prior (one e-fold around the start) on the parameters with a non-zero start, which keeps
  what the data cannot determine finite; it moves well-determined estimates by far less
  than their standard errors. Effects starting at zero have none.
* Identifiability: the pitch equation ``Jp q' = Dt (F0 - F1) - Dp q - Ksp sin(theta) - ...``
  determines ``Dt Kpp / Jp``, ``Dp / Jp``, ``Ksp / Jp`` (``Dc / Jp``), not ``Jp`` or ``Dt``:
  those stay fixed at their starting (nominal) values, and the fitted ``Kpp``, ``Dp``,
  ``Ksp`` are right *at that* ``Jp`` and ``Dt`` (the model behaves exactly as the plant).
  ``v_max``, ``theta_stop`` are not excited and stay fixed.
* An effect the data show to be absent (dead zone < 1 mV, Coulomb < 1e-7 N m, reverse
  thrust ratio > 0.999) ends at its bound: it is set to the bound (0, or 1)
  (``FitResult.at_bound``) and gets no standard error, but an interval
  (``FitResult.absent_range``): how far from the bound the data still allow it, 3 standard
  errors in its own units. The other parameters' errors are marginal over it.
* Poor excitation: an :class:`IdentificationWarning` when the data's information about the
  parameters (initial states eliminated, no prior, scaled to a correlation matrix) has a
  condition number above 1e6, or a relative standard error exceeds 10 %.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from physafe.dynamics import Aero2Params
from physafe.dynamics.model import TORCH_OPS, rk4_components
from physafe.identification.data import Experiment

DEFAULT_FIT = ("Kpp", "Dp", "Ksp", "K", "tau", "K1_scale", "tau1_scale")
EFFECTS = ("v_deadzone", "Dc", "reverse_thrust_ratio", "kf")
FITTABLE = DEFAULT_FIT + EFFECTS
FIXED_NOT_IDENTIFIABLE = ("Jp", "Dt")
START_OF_ZERO = {"v_deadzone": 0.1, "Dc": 1e-4}  # start of fits whose nominal is 0
MAX_MICROSTEP = 0.02  # s, the environments' 0.1 s / 5
HUBER = 1.345
COND_LIMIT = 1e6
REL_SE_LIMIT = 0.10
DEBUG = bool(__import__("os").environ.get("PHYSAFE_FIT_DEBUG"))
PRIOR_SIGMA = 1.0  # log units: the start value times e^(+/-1) at one standard deviation
FD_STEP = 1e-6  # central-difference step in log-parameter and scaled-state units
# an effect found within these bounds is absent: it is fixed at its neutral value (0, or
# ratio 1), and the interval is what the fit can say of it (fit.json's ``absent_range``,
# which the shield certifies over: physafe.shield.uncertainty)
ABSENT = {
    "v_deadzone": (0.0, 1e-3),  # V
    "Dc": (0.0, 1e-7),  # N m (0.02 % of the gravity torque at 30 deg)
    "reverse_thrust_ratio": (0.999, 1.0),
}
BOUND = {
    "v_deadzone": lambda v: v < ABSENT["v_deadzone"][1],
    "Dc": lambda v: v < ABSENT["Dc"][1],
    "reverse_thrust_ratio": lambda v: v > ABSENT["reverse_thrust_ratio"][0],
}
NOISE_FLOOR = {"theta": 1e-7, "theta_dot": 1e-6, "omega": 1e-5}


ABSENT_SE_FACTOR = 3.0  # standard errors an absent effect's interval reaches into the data


def _marginal_covariance(keep, at_bound, values, prior, J, w, s2, n_g, residual_of, xv, fit):
    """Covariance (k + a, k + a) of the k kept parameters (the fit's log/logit units) and
    the a effects found absent (their own units), the windows' initial states and the
    absent effects marginalised: the kept parameters' errors allow for the absent effects
    not being exactly at their bound (moderate plant 102: with the reverse-thrust ratio at
    1 and its truth 0.978, Kpp's error is 3x the one with the ratio held at 1).

    At its bound an effect has no sensitivity in the fit's coordinates, so its column is a
    one-sided difference of the residuals from the bound inward by ABSENT's width (where the
    effect acts linearly). ``J`` (R, n_g + 4 W): the fit's Jacobian; ``w`` (R,) Huber
    weights; ``s2`` the residuals' scale; the kept parameters' weak prior is kept.
    """
    k = len(keep)
    idx = torch.tensor(keep, dtype=torch.long)
    at = {n: torch.tensor(values[n], dtype=torch.float64) for n in fit}
    base = residual_of(at, xv).reshape(-1)
    columns = []
    for n in at_bound:
        lo, hi = ABSENT[n]
        inward = -(hi - lo) if n == "reverse_thrust_ratio" else hi - lo
        moved = dict(at, **{n: at[n] + inward})
        columns.append((residual_of(moved, xv).reshape(-1) - base) / inward)
    full = torch.cat([J[:, idx]] + ([torch.stack(columns, dim=1)] if columns else [])
                     + [J[:, n_g:]], dim=1)
    info = ((full.T * w) @ full) / s2
    info[:k, :k] += torch.diag(prior[idx].square())
    m = k + len(at_bound)
    try:
        return torch.linalg.inv(info)[:m, :m]
    except RuntimeError:
        return torch.full((m, m), math.inf, dtype=torch.float64)


def _absent_ranges(at_bound, variances) -> dict:
    """name -> (lo, hi) for each effect found absent, from its marginal variance in its own
    units: the neutral value and how far from it the data still allow it,
    ABSENT_SE_FACTOR standard errors, never less than ABSENT's detection interval (before
    this the interval was ABSENT's alone: severe plant 104's reverse-thrust ratio, truth
    0.974, was "absent" in [0.999, 1] while the data could not tell it from 1)."""
    ranges = {}
    for n, v in zip(at_bound, variances):
        v = float(v)
        reach = ABSENT_SE_FACTOR * math.sqrt(v) if math.isfinite(v) and v >= 0 else math.inf
        lo, hi = ABSENT[n]
        if n == "reverse_thrust_ratio":
            ranges[n] = (max(0.0, min(lo, 1.0 - reach)), 1.0)
        else:
            ranges[n] = (0.0, max(hi, reach))
    return ranges


class IdentificationWarning(UserWarning):
    """The data do not determine some parameters well (poor excitation)."""


class _View:
    """Attribute view of Aero2Params with some fields replaced (tensors being fitted)."""

    def __init__(self, base: Aero2Params, values: dict):
        self.__dict__.update({f.name: getattr(base, f.name)
                              for f in dataclasses.fields(base)})
        self.__dict__.update(values)


@dataclass
class FitResult:
    """Outcome of :func:`identify`; values in SI units (see Aero2Params)."""

    params: Aero2Params  # the identified model (fixed fields at their start values)
    start: Aero2Params
    fitted: tuple[str, ...]
    estimate: dict[str, float]
    stderr: dict[str, float]
    noise: dict[str, float]  # estimated noise std per channel
    condition_number: float
    warnings: list[str]
    iterations: int
    windows: int
    validation: dict = field(default_factory=dict)
    at_bound: list[str] = field(default_factory=list)  # effects found absent (0, or 1)
    # name -> (lo, hi): the interval an absent effect lies in (what the data allow, at least
    # ABSENT's detection interval: _absent_ranges)
    absent_range: dict = field(default_factory=dict)
    delay_steps: int = 0  # actuation delay the record was aligned for (identify --delays)


def _map(name: str, z):
    if name == "reverse_thrust_ratio":
        return torch.sigmoid(z)
    return torch.exp(z)


def _start_z(name: str, start: Aero2Params) -> tuple[float, float]:
    """(scale, z0): value = scale * map(z)."""
    if name == "reverse_thrust_ratio":
        r = min(max(start.reverse_thrust_ratio, 0.05), 0.95)
        return 1.0, math.log(r / (1 - r))
    value = getattr(start, name)
    return (value if value > 0 else START_OF_ZERO[name]), 0.0


def _substeps(dt: float) -> int:
    return max(1, math.ceil(dt / MAX_MICROSTEP - 1e-9))


def _initial_rate(e: Experiment) -> np.ndarray:
    return e.theta_dot if e.theta_dot is not None else np.gradient(e.theta, e.dt)


class _Windows:
    """Training windows of equal length and sample period, as (W, L) tensors."""

    def __init__(self, experiments: list[Experiment], length: int):
        dts = {round(e.dt, 9) for e in experiments}
        if len(dts) != 1:
            raise ValueError(f"experiments have different sample periods {sorted(dts)} s: "
                             "record (or resample) them at one rate")
        self.dt = experiments[0].dt
        theta, omega, volt, rate, x0, rate_meas = [], [], [], [], [], []
        for e in experiments:
            r = _initial_rate(e)
            for s in range(0, e.samples - length + 1, length):
                sl = slice(s, s + length)
                theta.append(e.theta[sl])
                omega.append(e.omega[sl])
                volt.append(e.voltage[sl])
                rate_meas.append(e.theta_dot[sl] if e.theta_dot is not None
                                 else np.full(length, np.nan))
                x0.append([e.theta[s], r[s], e.omega[s, 0], e.omega[s, 1]])
                rate.append(r[sl])
        if not theta:
            raise ValueError(f"no complete window of {length} samples in the training data")
        t = torch.float64
        self.theta = torch.tensor(np.array(theta), dtype=t)
        self.omega = torch.tensor(np.array(omega), dtype=t)
        self.voltage = torch.tensor(np.array(volt), dtype=t)
        self.theta_dot = torch.tensor(np.array(rate_meas), dtype=t)
        self.has_rate = not bool(torch.isnan(self.theta_dot).any())
        self.x0 = torch.tensor(np.array(x0), dtype=t)
        self.count, self.length = self.theta.shape


def simulate(params, x0: torch.Tensor, voltage: torch.Tensor, dt: float) -> torch.Tensor:
    """States (W, L, 4) from x0 (W, 4) under voltages (W, L, 2) held for dt each.

    Sample k is the state at t_k (k = 0 is x0); ``params`` may hold tensors.
    """
    n = _substeps(dt)
    state = (x0[:, 0], x0[:, 1], x0[:, 2], x0[:, 3])
    out = [torch.stack(state, dim=-1)]
    for k in range(voltage.shape[1] - 1):
        state = rk4_components(state, (voltage[:, k, 0], voltage[:, k, 1]), params, dt, n,
                               TORCH_OPS)
        out.append(torch.stack(state, dim=-1))
    return torch.stack(out, dim=1)


def identify(experiments: list[Experiment], fit: tuple[str, ...] = DEFAULT_FIT, *,
             start: Aero2Params | None = None, window_seconds: float = 3.0,
             holdout: float = 0.2, max_iterations: int = 40, tol: float = 1e-7) -> FitResult:
    """Fit ``fit`` (names of :data:`FITTABLE`) to ``experiments``; see the module docstring.

    ``holdout``: the last fraction of every experiment, kept for the free-run validation.
    """
    start = start or Aero2Params()
    fit = tuple(fit)
    bad = [n for n in fit if n not in FITTABLE]
    if bad or not fit or len(set(fit)) != len(fit):
        raise ValueError(f"--fit {','.join(fit)}: allowed names {', '.join(FITTABLE)} "
                         f"(each once); not identifiable from these signals: "
                         f"{', '.join(FIXED_NOT_IDENTIFIABLE)}")
    if "kf" in fit and not start.thrust_quadratic:
        raise ValueError("fit kf: the start model has linear thrust (set thrust_quadratic "
                         "in it to fit the quadratic coefficient)")
    if "Kpp" in fit and start.thrust_quadratic:
        raise ValueError("fit Kpp: the start model has quadratic thrust (fit kf instead)")
    if not 0.0 <= holdout < 0.9:
        raise ValueError(f"holdout = {holdout!r}: allowed range [0, 0.9)")
    if not window_seconds > 0:
        raise ValueError(f"window_seconds = {window_seconds!r}: must be > 0")
    dt = experiments[0].dt
    length = max(2, round(window_seconds / dt))
    train = [e.slice(0, e.samples - int(round(holdout * e.samples))) for e in experiments]
    held = [e.slice(e.samples - int(round(holdout * e.samples)), e.samples)
            for e in experiments if holdout > 0]
    win = _Windows(train, length)

    scales, z0 = zip(*(_start_z(n, start) for n in fit))
    scale = torch.tensor(scales, dtype=torch.float64)
    z = torch.tensor(z0, dtype=torch.float64)
    x0 = win.x0.clone()
    x_scale = torch.tensor([0.1, 1.0, 100.0, 100.0], dtype=torch.float64)  # conditioning
    channels = ["theta", "omega0", "omega1"] + (["theta_dot"] if win.has_rate else [])
    sigma = torch.tensor([1e-3, 1.0, 1.0] + ([1e-2] if win.has_rate else []),
                         dtype=torch.float64)
    floor = torch.tensor([NOISE_FLOOR["theta"], NOISE_FLOOR["omega"], NOISE_FLOOR["omega"]]
                         + ([NOISE_FLOOR["theta_dot"]] if win.has_rate else []),
                         dtype=torch.float64)
    measured = torch.stack([win.theta, win.omega[..., 0], win.omega[..., 1]]
                           + ([win.theta_dot] if win.has_rate else []), dim=-1)

    def residual(zv, xv):
        """Scaled residuals (B, L, C); zv (n_g,) or (B, n_g) per-window parameters."""
        return residual_of({n: scale[i] * _map(n, zv[..., i]) for i, n in enumerate(fit)},
                           xv)

    def residual_of(values, xv):
        """Scaled residuals (B, L, C) for parameter ``values`` (name -> value)."""
        reps = xv.shape[0] // n_w
        volts = win.voltage if reps == 1 else win.voltage.repeat(reps, 1, 1)
        states = simulate(_View(start, values), xv * x_scale, volts, win.dt)
        pred = torch.stack([states[..., 0], states[..., 2], states[..., 3]]
                           + ([states[..., 1]] if win.has_rate else []), dim=-1)
        meas = measured if reps == 1 else measured.repeat(reps, 1, 1, 1).reshape(
            -1, *measured.shape[1:])
        return (meas - pred) / sigma

    n_g, n_w = len(fit), win.count
    xv = x0 / x_scale

    def jacobian(zv, xv):
        """Residuals (W, L, C) and their derivatives (n_g + 4, W, L, C) by central
        differences, every perturbation in one batched pass of the RK4: the windows are
        independent, so one perturbation of x0's component j serves all windows at once.
        (Forward-mode autodiff gives the same numbers; eager PyTorch ran it ~35x slower.)"""
        d = n_g + 4
        dz = torch.zeros(2 * d + 1, n_g, dtype=torch.float64)
        dx = torch.zeros(2 * d + 1, 4, dtype=torch.float64)
        for j in range(d):
            target = dz if j < n_g else dx
            col = j if j < n_g else j - n_g
            target[1 + 2 * j, col] = FD_STEP
            target[2 + 2 * j, col] = -FD_STEP
        z_all = (zv[None] + dz).repeat_interleave(n_w, dim=0)  # (B, n_g)
        x_all = (xv[None] + dx[:, None]).reshape(-1, 4)
        r_all = residual(z_all, x_all).reshape(2 * d + 1, n_w, win.length, -1)
        jac = (r_all[1::2] - r_all[2::2]) / (2 * FD_STEP)
        return r_all[0], jac

    def dense(jac):
        """J (R, n_g + 4 W): window w's state columns are block-diagonal."""
        n_res = n_w * win.length * len(channels)
        full = torch.zeros(n_res, n_g + 4 * n_w, dtype=torch.float64)
        per = jac.reshape(n_g + 4, n_w, -1)  # (n_g+4, W, L*C)
        full[:, :n_g] = per[:n_g].reshape(n_g, -1).T
        rows = per.shape[2]
        for j in range(4):
            for w in range(n_w):
                full[w * rows:(w + 1) * rows, n_g + 4 * w + j] = per[n_g + j, w]
        return full

    def huber_weights(r):
        a = r.abs()
        return torch.where(a <= HUBER, torch.ones_like(a), HUBER / a)

    # weak log-normal prior around the start (one e-fold) on the parameters whose start is
    # not zero: keeps what the data cannot determine finite (Dp trades against Dc under
    # noise and would run to 0); well-determined estimates move by far less than their
    # standard errors. Effects starting at zero (dead zone, Coulomb) and the thrust ratio
    # have none, so an absent effect can reach its bound.
    prior = torch.tensor([1.0 / PRIOR_SIGMA if n in DEFAULT_FIT + ("kf",) else 0.0
                          for n in fit], dtype=torch.float64)
    z_start = z.clone()

    def cost_of(r, zv):
        a = r.abs()
        data = torch.where(a <= HUBER, 0.5 * a * a, HUBER * (a - 0.5 * HUBER)).sum()
        return float(data + 0.5 * (prior * (zv - z_start)).square().sum())

    def with_prior(H, g, zv):
        H = H.clone()
        H[:n_g, :n_g] += torch.diag(prior.square())
        return H, g + torch.cat([prior.square() * (zv - z_start), g.new_zeros(4 * n_w)])

    mu, iterations = 1e-3, 0
    with torch.no_grad():
        for rounds in range(3):  # outer rounds re-estimate the noise levels
            r = residual(z, xv)
            cost = cost_of(r, z)
            for _ in range(max_iterations):
                iterations += 1
                r, jac = jacobian(z, xv)
                J = dense(jac)
                w = huber_weights(r).reshape(-1)
                JtW = J.T * w
                H, g = with_prior(JtW @ J, JtW @ r.reshape(-1), z)
                improved = False
                for _ in range(12):
                    A = H + mu * torch.diag(torch.diag(H).clamp_min(1e-12))
                    step = -torch.linalg.solve(A, g)
                    z_new = z + step[:n_g]
                    x_new = xv + step[n_g:].reshape(n_w, 4)
                    r_new = residual(z_new, x_new)
                    new_cost = cost_of(r_new, z_new) if bool(torch.isfinite(r_new).all()) \
                        else math.inf
                    if new_cost < cost:
                        improved = True
                        break
                    mu *= 10.0
                if not improved:
                    break
                decrease = (cost - new_cost) / max(cost, 1e-300)
                z, xv, cost = z_new, x_new, new_cost
                mu = max(mu / 10.0, 1e-12)
                if DEBUG:
                    print(f"round {rounds} it {iterations} cost {cost:.6g} mu {mu:.1e} "
                          f"step {float(step.abs().max()):.2e}")
                if decrease < tol or float(step.abs().max()) < 1e-9:
                    break
            r = residual(z, xv)
            mad = (r * sigma).reshape(-1, len(channels)).abs().median(dim=0).values * 1.4826
            new_sigma = torch.maximum(mad, floor)
            if rounds > 0 and bool(((new_sigma / sigma - 1).abs() < 0.05).all()):
                sigma = new_sigma
                break
            sigma = new_sigma

        r, jac = jacobian(z, xv)
        J = dense(jac)
        w = huber_weights(r).reshape(-1)
        dof = max(1, J.shape[0] - J.shape[1])
        s2 = max(float((w * r.reshape(-1) ** 2).sum()) / dof, 1e-300)
        # the data's information in noise units (the residuals' scale is estimated, s2)
        H = ((J.T * w) @ J) / s2
        # an effect the data show to be absent ends at its bound (value 0, or ratio 1),
        # where it has no sensitivity in z: fix it there; its error is taken in its own
        # units (_marginal_covariance)
        values = {n: float(scale[i] * _map(n, z[i])) for i, n in enumerate(fit)}
        at_bound = [n for n in fit if n in BOUND and BOUND[n](values[n])]
        for n in at_bound:
            values[n] = 1.0 if n == "reverse_thrust_ratio" else 0.0
        keep = [i for i, n in enumerate(fit) if n not in at_bound]
        cols = torch.tensor(keep + list(range(n_g, H.shape[0])), dtype=torch.long)
        H = H[cols][:, cols]
        k = len(keep)
        cov = _marginal_covariance(keep, at_bound, values, prior, J, w, s2, n_g,
                                   residual_of, xv, fit)
        cov_g = cov[:k, :k]
        absent_range = _absent_ranges(at_bound, torch.diag(cov)[k:])
        # Schur complement: what the data alone (no prior) hold about the parameters
        Hgg, Hgx, Hxx = H[:k, :k], H[:k, k:], H[k:, k:]
        info = Hgg - Hgx @ torch.linalg.solve(Hxx, Hgx.T)
        d = torch.diag(info).clamp_min(1e-300).rsqrt()  # correlation form: units drop out
        eig = torch.linalg.eigvalsh(0.5 * (info + info.T) * d[:, None] * d[None, :])
        cond = float(eig.max() / eig.min()) if float(eig.min()) > 0 else math.inf

    se = {n: math.nan for n in at_bound}
    for j, i in enumerate(keep):
        n = fit[i]
        var = float(cov_g[j, j])
        dz = math.sqrt(var) if math.isfinite(var) and var >= 0 else math.inf
        v = values[n]
        se[n] = v * (1 - v) * dz if n == "reverse_thrust_ratio" else v * dz
    notes = []
    if not cond < COND_LIMIT:
        notes.append(f"ill-conditioned information matrix (condition number {cond:.3g} > "
                     f"{COND_LIMIT:.0e}): the excitation does not separate the parameters")
    poor = [n for n in fit if n not in at_bound and not se[n] <= REL_SE_LIMIT * abs(values[n])]
    if poor:
        notes.append(f"poorly determined: {', '.join(poor)} (standard error above "
                     f"{REL_SE_LIMIT:.0%} of the estimate): excite more (larger, richer "
                     "voltages, both signs, longer records)")
    for note in notes:
        warnings.warn(note, IdentificationWarning, stacklevel=2)
    params = start.replace(**values)
    noise = dict(zip(channels, (float(s) for s in sigma)))
    result = FitResult(params, start, fit, values, se, noise, cond, notes, iterations, n_w,
                       at_bound=at_bound, absent_range=absent_range)
    if held:
        result.validation = {
            "identified": free_run_errors(params, held),
            "start": free_run_errors(start, held),
            "seconds": float(sum(e.samples for e in held) * dt),
        }
    return result


def _start_rate(e: Experiment) -> float:
    """Pitch rate at the first sample: measured, else the slope of a quadratic fitted to
    the first 7 samples (a plain difference of noisy angles would start the free run
    with a rate error that the lightly damped pendulum keeps for tens of seconds)."""
    if e.theta_dot is not None:
        return float(e.theta_dot[0])
    n = min(7, e.samples)
    coef = np.polyfit(np.arange(n) * e.dt, e.theta[:n], 2 if n >= 3 else 1)
    return float(coef[-2])


def free_run(params: Aero2Params, e: Experiment) -> np.ndarray:
    """Open-loop simulation of a whole record from its first sample, (T, 4)."""
    x0 = torch.tensor([[e.theta[0], _start_rate(e), e.omega[0, 0], e.omega[0, 1]]],
                      dtype=torch.float64)
    v = torch.as_tensor(e.voltage[None], dtype=torch.float64)
    with torch.no_grad():
        return simulate(params, x0, v, e.dt)[0].numpy()


def free_run_errors(params: Aero2Params, experiments: list[Experiment]) -> dict[str, float]:
    """RMSE of the free-run simulation: pitch (deg) and rotor speeds (rad/s)."""
    th, om = [], []
    for e in experiments:
        sim = free_run(params, e)
        th.append(sim[:, 0] - e.theta)
        om.append(sim[:, 2:] - e.omega)
    th, om = np.concatenate(th), np.concatenate(om)
    return {"theta_rmse_deg": math.degrees(float(np.sqrt(np.mean(th ** 2)))),
            "omega_rmse_rad_s": float(np.sqrt(np.mean(om ** 2)))}


def identifiable_values(p: Aero2Params, jp: float | None = None, dt_arm: float | None = None
                        ) -> dict[str, float]:
    """The plant's parameters as the fit sees them: ``Kpp``, ``Dp``, ``Ksp``, ``Dc`` rescaled
    to the fixed ``Jp`` and ``Dt`` (default nominal), so that a plant with another ``Jp``
    is compared with what its data can determine."""
    nominal = Aero2Params()
    jp = nominal.Jp if jp is None else jp
    dt_arm = nominal.Dt if dt_arm is None else dt_arm
    ratio = jp / p.Jp
    out = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
    out.update(Kpp=p.Kpp * p.Dt / p.Jp * jp / dt_arm, Dp=p.Dp * ratio, Ksp=p.Ksp * ratio,
               Dc=p.Dc * ratio, kf=p.kf * p.Dt / p.Jp * jp / dt_arm, Jp=jp, Dt=dt_arm)
    return out


__all__ = ["identify", "FitResult", "IdentificationWarning", "DEFAULT_FIT", "FITTABLE",
           "simulate", "free_run", "free_run_errors", "identifiable_values"]
