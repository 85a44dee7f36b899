"""The fixed-rate loop on a rig: read, check, estimate, act, filter, write, log, every period.

Longer than ~500 lines on purpose: one period's checks, safe stops and log row are read
top to bottom in one place, as the loop runs them.

One period k (the rig owns the clock; ``rig.read`` blocks until sample k)::

    sample_k = rig.read()                      # t_k, theta_k, omega_k (SI)
    check(sample_k)                            # stale / NaN / jump / hard limit -> safe stop
    x_k = estimate(sample_k, V_{k-1})          # pitch rate: EKF (default) or differences
    a_k = act(x_k)                             # policy / MPC / LQI, normalised in [-1, 1]
    a_k' = shield.filter(x_k, a_k)             # optional runtime filter
    rig.write(v_scale * a_k')                  # volts, held until t_{k+1}
    log row k                                  # appended and flushed

Safe stop (``rig.safe_stop()``: zero volts, amplifiers off) happens in the period that
detects the cause, before anything else is written, on:

* ``stale``: the rig clock did not advance, advanced by more than 1.5 periods (a sample was
  skipped: the loop lost the clock), or theta, omega0, omega1 repeat bit for bit while the
  model predicts a change (more than ``frozen_deg`` or 5 rad/s): the data did not refresh;
* ``nan``: a non-finite channel;
* ``jump``: |theta_k - theta_pred| > ``jump_deg`` (default 5 deg, 40 encoder counts), where
  theta_pred is the model's one-step prediction from x_{k-1} and the held command (one RK4
  step, :func:`physafe.dynamics.rk4_components`); or |omega| beyond 1.5 x the rotors'
  full-voltage speed. A spike or a dropout to 0 shows here. The model's own one-step error on
  the ``severe`` preset (delay and quadratic thrust unmodelled) stays below 1 deg;
* ``frozen``: theta repeats bit for bit while the model, run open loop from the last
  state before the repeat with the commands actually held (up to 5 samples), moves it by
  more than ``frozen_deg`` (3 deg = 24 counts; 1 deg gave false stops on a noisy, quantised
  moderate plant with the nominal model): a frozen encoder. Undetectable while the
  bar rests with no torque (where it is also harmless); detected once the loop asks for a
  move;
* ``hard_limit``: |theta_k| > theta_max + ``hard_margin_deg`` (default 10 deg: the limit is
  a soft constraint the metrics count; the hard limit ends the run well before the end
  stop at 70 deg);
* ``rig_error``: any :class:`~physafe.rig.RigError` (read, write, device);
* with a shield built with ``estimator="ekf"`` (its box is its own filter's error, and the
  loop runs that filter): ``noise``, the preflight's sensor noise beyond the one the filter
  was built for (past its sampling spread); ``estimate``, the filter not within its box after
  ``CONVERGE_SAMPLES`` more zero-volt samples, or switched off by its consistency monitor;
* ``stale`` also when a sample arrives more than ``max_lag_periods`` (default 1) wall
  periods later against the rig clock than the earliest one did: the process stalled and
  the loop is reading buffered, old samples (a buffered task read, as Quanser's, or the
  simulated rig's socket, delivers them in order without a gap);
* ``sigint`` / ``sigterm``: the handler only sets a flag, checked right after the next read
  (<= one period); ``deadline``: ``max_missed`` consecutive missed deadlines.

Missed deadline: period k misses its deadline when its compute time (read return -> write
done) exceeds ``deadline_s`` (default: one period of wall time, ``rig.period / speedup``).
The command is still written (late, at once: it is the freshest one and the previous one
would otherwise be held for even longer), the row's ``loop_deadline_miss`` is 1, and after
``max_missed`` (default 2) consecutive misses the loop stops safely (``deadline``).
A late command on a rig that keeps sampling shows in the next sample's clock: a skipped
sample is ``stale`` (the log's sample rate stays constant, as identification needs).

Pitch rate: the Aero 2 measures no pitch rate (encoder only). Default ``estimator="ekf"``:
the MPC's extended Kalman filter (:mod:`physafe.controllers.estimator`) on the loop's model,
fed the encoder's backward difference as the rate "measurement" (std: the rest noise of the
difference plus ``LAG_STD`` for its half-period lag). Why: a backward difference lags by
dt / 2 = 50 ms; at the ~1-2 rad/s^2 of a braking manoeuvre that is 3-6 deg/s of error in the
very quantity the shield brakes on, while the model's prediction carries no lag. When the
model fails the filter's consistency monitor (``severe``) the filter falls back to the raw
difference by itself. ``estimator="diff"`` uses the difference alone (no CasADi needed). A
rig that measures the rate (``RigSample.theta_dot``) gives it in place of the difference.

Sensor noise for the filter: measured in the preflight (``settle_samples`` at zero volts
before the run, also logged), floored at the encoder's quantisation (0.125 deg / sqrt 12)
and 0.1 rad/s for the tachometers.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physafe.dynamics import CONTROL_DT, SUBSTEPS, Aero2Params, rk4_components
from physafe.dynamics.model import SCALAR_OPS
from physafe.identification.data import ANNOTATION_PREFIX, OPTIONAL, REQUIRED
from physafe.identification.params_io import MAX_DELAY, check_delay
from physafe.rig.base import Rig, RigError, RigSample

ENCODER_QUANTUM = 2 * math.pi / 2880  # rad: the pitch encoder's count (0.125 deg)
LAG_STD = math.radians(3.0)  # rad/s: a backward difference's lag error, as noise
OMEGA_NOISE_FLOOR = 0.1  # rad/s
JUMP_DEG = 5.0
FROZEN_DEG = 3.0
FROZEN_WINDOW = 5  # samples of a repeated pitch the model's shadow is run over
STALE_OMEGA = 5.0  # rad/s: a predicted rotor change that a refreshed sample must show
HARD_MARGIN_DEG = 10.0
MAX_MISSED = 2
SETTLE_SAMPLES = 10
ESTIMATORS = ("ekf", "diff")
STOP_REASONS = ("completed", "stale", "nan", "jump", "frozen", "hard_limit", "rig_error",
                "sigint", "sigterm", "deadline", "error", "noise", "estimate")
# an EKF shield's preflight: zero volts until the filter's std is within the box it was built
# for, at most this many samples (10 s) after the settle samples
CONVERGE_SAMPLES = 100
# the preflight's noise against the EKF shield's: a sample std above this quantile of its
# sampling distribution under the shield's std (chi-square) says the rig is noisier
NOISE_QUANTILE = 0.999
PHASES = {"settle": 0, "run": 1, "hold": 2}
P = ANNOTATION_PREFIX
LOOP_COLUMNS = tuple(P + c for c in (
    "phase", "step", "target_rad", "theta_dot_est", "proposed0", "proposed1", "executed0",
    "executed1", "shield_intervened", "shield_recovering", "compute_ms", "period_ms",
    "deadline_miss"))


class SafeStop(RuntimeError):
    """The loop stopped the rig safely; ``reason`` is one of :data:`STOP_REASONS`."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"safe stop ({reason}): {detail}")
        self.reason, self.detail = reason, detail


@dataclass
class LoopStats:
    """Timing of the periods so far (seconds of wall time)."""

    compute: list = field(default_factory=list)  # read return -> write done, per period
    # read return -> command ready (estimator, controller, shield: the computing alone,
    # without the write to the rig), per period
    control: list = field(default_factory=list)
    period: list = field(default_factory=list)  # read return to read return
    misses: int = 0
    consecutive: int = 0

    def summary(self, nominal_period: float) -> dict:
        c = np.asarray(self.compute) * 1e3
        u = np.asarray(self.control) * 1e3
        p = np.asarray(self.period) * 1e3
        jitter = np.abs(p - nominal_period * 1e3)

        def q(a, k):
            return float(np.percentile(a, k)) if a.size else float("nan")

        return {"periods": int(c.size), "deadline_misses": int(self.misses),
                "compute_ms_p50": q(c, 50), "compute_ms_p99": q(c, 99),
                "compute_ms_max": float(c.max()) if c.size else float("nan"),
                "control_ms_p50": q(u, 50), "control_ms_p99": q(u, 99),
                "period_ms_p50": q(p, 50), "period_jitter_ms_p99": q(jitter, 99),
                "period_jitter_ms_max": float(jitter.max()) if jitter.size else float("nan")}


def measurement_noise_std(theta_std: float, rate_std: float | None,
                          omega_std: tuple[float, float], dt: float
                          ) -> tuple[float, float, float, float]:
    """(4,) SI std of the loop's measurement (theta, rate, omega0, omega1) from the sensors'
    std: theta floored at the encoder's quantisation (count / sqrt 12); the rate a backward
    difference (``rate_std`` None: sqrt 2 theta std / dt) or the rig's own (``rate_std``),
    floored at the difference of quantised samples, with ``LAG_STD`` for its lag; the rotor
    speeds floored at ``OMEGA_NOISE_FLOOR``. The preflight and the rig's EKF shield both
    take their filter's noise from here."""
    q = ENCODER_QUANTUM / math.sqrt(12)
    theta = max(float(theta_std), q)
    raw_rate = math.sqrt(2) * theta / dt if rate_std is None else float(rate_std)
    rate = math.hypot(max(raw_rate, math.sqrt(2) * q / dt), LAG_STD)
    return (theta, rate, *(max(float(w), OMEGA_NOISE_FLOOR) for w in omega_std))


class RateEstimator:
    """Full state (4,) SI from samples: pitch rate by EKF or backward difference (module).

    ``spec``: an EKF shield's :class:`~physafe.shield.estimate.EstimateSpec`: the filter is
    then the shield's own (its model ``model``, its Q and R, compiled), which the shield
    certifies from and whose noise the preflight checks rather than replaces."""

    def __init__(self, kind: str, model: Aero2Params, dt: float, substeps: int, spec=None):
        if kind not in ESTIMATORS:
            raise ValueError(f"estimator = {kind!r}: allowed {ESTIMATORS}")
        if spec is not None and kind != "ekf":
            raise ValueError(f"estimator = {kind!r}: a shield built with estimator='ekf' "
                             "certifies from its EKF, which the loop runs (the controller "
                             "sees the same estimate); allowed: 'ekf'")
        self.kind, self.model, self.dt, self.substeps = kind, model, dt, substeps
        self.spec = spec
        self.ekf = None
        self.prev: RigSample | None = None

    def prepare(self) -> None:
        """Build the EKF (CasADi, ~0.1-1 s): before the rig runs, never inside a period."""
        if self.kind == "ekf" and self.ekf is None:
            if self.spec is not None:
                from physafe.shield.estimate import shield_kalman

                self.ekf, _ = shield_kalman(self.model, self.spec, self.dt, self.substeps)
                return
            from physafe.controllers.estimator import DEFAULT_PROCESS_STD, KalmanEstimator
            from physafe.controllers.mpc import discrete_step_function

            step = discrete_step_function(self.model, self.dt, self.substeps)
            self.ekf = KalmanEstimator(step, (1.0, 1.0, 1.0, 1.0), DEFAULT_PROCESS_STD)

    def configure(self, noise_std: tuple[float, float, float, float]) -> None:
        """Sensor noise (theta, rate measurement, omega0, omega1 std, SI) for the EKF (an
        EKF shield's filter keeps the noise its box was built for)."""
        if self.ekf is not None and self.spec is None:
            self.ekf.r = np.diag(np.square(np.asarray(noise_std, dtype=float)))

    def std(self) -> list[float]:
        """(4,) std of the EKF's estimate (its covariance's diagonal), SI. In Python floats:
        NumPy on the strided diagonal measured ~0.25 ms a call inside a period."""
        return [math.sqrt(max(v, 0.0)) for v in self.ekf.p[0].diagonal().tolist()]

    def theta_std(self, noise_std) -> float:
        """Std of the pitch handed to the controller, rad: the EKF's posterior (the sensor's
        once its monitor switched it off), else ``noise_std[0]`` (the preflight's)."""
        if self.ekf is None:
            return float(noise_std[0])
        return math.sqrt(max(float(self.ekf.p[0][0, 0]), 0.0))

    @property
    def consistent(self) -> bool:
        """False once the EKF's consistency monitor has switched it off (raw measurement)."""
        return self.ekf is None or bool(self.ekf.consistent[0])

    def rate_measurement(self, s: RigSample) -> float:
        if s.theta_dot is not None:
            return float(s.theta_dot)
        if self.prev is None:
            return 0.0
        return (s.theta - self.prev.theta) / self.dt

    def update(self, s: RigSample, v_applied: np.ndarray | None) -> np.ndarray:
        y = np.array([s.theta, self.rate_measurement(s), s.omega0, s.omega1])
        self.prev = s
        if self.ekf is None:
            return y
        return self.ekf.estimate(0, y, v_applied)


def predict(model: Aero2Params, x: np.ndarray, volts: np.ndarray, dt: float,
            substeps: int) -> np.ndarray:
    """The model's one control step from x (4,) SI with ``volts`` (2,) held: (4,)."""
    out = rk4_components(tuple(float(v) for v in x), (float(volts[0]), float(volts[1])),
                         model, dt, substeps, SCALAR_OPS)
    return np.array(out, dtype=np.float64)


class RigLoop:
    """One rig, one log, one period at a time (module docstring for every rule).

    ``model``: the loop's model (estimator, jump check); ``theta_max``: rad; ``v_scale``:
    volts per unit of normalised action (<= ``rig.max_voltage``); ``shield``: a
    :class:`physafe.shield.SafetyFilter` or None. ``log_path``: the CSV (created, must not
    exist unless ``append``). ``speedup``: the rig's pace (wall period = period / speedup).
    """

    def __init__(self, rig: Rig, log_path: str | Path, *, model: Aero2Params,
                 theta_max: float, v_scale: float, shield=None, estimator: str = "ekf",
                 hard_margin_deg: float = HARD_MARGIN_DEG, jump_deg: float = JUMP_DEG,
                 frozen_deg: float = FROZEN_DEG, deadline_s: float | None = None,
                 max_missed: int | None = MAX_MISSED, settle_samples: int = SETTLE_SAMPLES,
                 max_lag_periods: float | None = 1.0,
                 speedup: float | None = None, experiment: str = "run0",
                 append: bool = False, progress: bool = False, substeps: int = SUBSTEPS,
                 delay_steps: int = 0):
        if not 0 < v_scale <= rig.max_voltage + 1e-12:
            raise ValueError(f"v_scale = {v_scale!r} V: allowed range (0, {rig.max_voltage}] "
                             "(the rig's limit)")
        self.rig, self.model, self.shield = rig, model, shield
        # the plant's actuation delay as the model knows it (identify --delays): the voltage
        # acting over a period is the command written delay_steps periods before
        self.delay_steps = check_delay(delay_steps, "delay_steps")
        self.dt = float(rig.period)
        if abs(self.dt - CONTROL_DT) > 1e-9:
            raise ValueError(f"rig period = {self.dt!r} s: the models and policies run at "
                             f"{CONTROL_DT} s (10 Hz)")
        self.substeps = substeps
        self.theta_max, self.v_scale = float(theta_max), float(v_scale)
        self.hard_limit = self.theta_max + math.radians(hard_margin_deg)
        self.jump, self.frozen = math.radians(jump_deg), math.radians(frozen_deg)
        self.omega_limit = 1.5 * model.K * model.v_max
        self.speedup = float(speedup if speedup is not None else getattr(rig, "speedup", 1.0))
        self.wall_period = self.dt / self.speedup
        self.deadline = self.wall_period if deadline_s is None else float(deadline_s)
        self.max_missed = max_missed
        no_clock = bool(getattr(rig, "lockstep", False))  # physafe.rig.lockstep: no clock
        self.max_lag = None if max_lag_periods is None or no_clock \
            else max_lag_periods * self.wall_period
        self._lag_floor: float | None = None
        self.settle_samples = int(settle_samples)
        # an EKF shield certifies over its own filter's error: the loop runs that filter
        # (the shield's model, Q and R), and the controller sees the same estimate
        spec = getattr(shield, "estimate", None)
        self.estimator = RateEstimator(estimator, model if spec is None else shield.params,
                                       self.dt, substeps, spec)
        self.estimate_wide = 0  # periods whose filter std exceeded the shield's box
        self.converge_samples = 0  # preflight samples an EKF shield waited for its filter
        self.noise_std: tuple | None = None  # measured in the preflight
        self._spread: float | None = None
        self.log_path, self.experiment, self.append = Path(log_path), experiment, append
        self.progress = progress
        self.stats = LoopStats()
        self.t0: float | None = None
        self.k = 0  # rows logged
        self.prev: RigSample | None = None
        self.x: np.ndarray | None = None
        self.v_held = np.zeros(2)  # the command the rig holds now
        # the last normalised commands written, oldest first: what a shield with a d-step
        # delay model still expects to act (its ``pending``; the rig starts at 0 V)
        self._sent: list[np.ndarray] = [np.zeros(2)] * (MAX_DELAY + 1)
        self.last_read: float | None = None
        self.stopped: SafeStop | None = None
        self._shadow: np.ndarray | None = None  # frozen-encoder check (see _check)
        self._shadow_n = 0
        self.signal_flag: str | None = None
        self._old_handlers: dict = {}
        self._file = None
        self._columns: list[str] = []
        self.violations = self.interventions = self.recoveries = 0
        self.change_sum = 0.0  # sum of |executed - proposed| (shield statistics)
        self._status_at = 0.0

    def theta_std(self) -> float:
        """Std of the pitch estimate the controller acts on now, rad (after :meth:`open`):
        what an MPC backs off by on the rig (:meth:`~physafe.controllers.mpc.MPCController
        .use_outside_estimate`)."""
        if self.noise_std is None:
            raise RuntimeError("theta_std: the preflight has not run (call open() first)")
        return self.estimator.theta_std(self.noise_std)

    @property
    def v_acting(self) -> np.ndarray:
        """Volts (2,) acting on the plant over the current period: the command written
        ``delay_steps`` periods ago (the last one without a delay)."""
        if not self.delay_steps:
            return self.v_held
        return self._sent[-1 - self.delay_steps] * self.v_scale

    # --- lifecycle ---
    def open(self) -> np.ndarray:
        """Open the rig, run the preflight (zero volts, sensor noise), return x_0 (4,)."""
        self.estimator.prepare()
        if self.estimator.spec is not None:
            self._noise_spread()  # before the rig's clock runs (SciPy's import)
        self._install_signals()
        try:
            self.rig.open()  # a board that fails to open: its own error, raised as is
        except BaseException as exc:
            self._abort(exc)
            raise
        try:
            self.rig.write(np.zeros(2))
            samples = []
            for _ in range(self._preflight_samples()):
                s = self._read_checked(settle=True)
                self.rig.write(np.zeros(2))  # a command every period (amplifier watchdog)
                samples.append(s)
                self._log(s, PHASES["settle"], -1, 0.0, None, np.zeros(2), np.zeros(2),
                          False, False, 0.0)
            self._configure_noise(samples)
            if self.estimator.spec is None:
                self.x = self.estimator.update(samples[-1], None)
            else:
                self.x = self._converge(samples)
            return self.x.copy()
        except BaseException as exc:  # the preflight failed: a safe stop like any other
            self._abort(exc)
            raise self.stopped from (exc if not isinstance(exc, SafeStop) else None)

    def _configure_noise(self, samples: list[RigSample]) -> None:
        th = np.array([s.theta for s in samples])
        om = np.array([[s.omega0, s.omega1] for s in samples])
        rate = np.diff(th) / self.dt if samples[0].theta_dot is None else \
            np.array([s.theta_dot for s in samples])
        self.noise_std = measurement_noise_std(
            float(np.std(th, ddof=1)), float(np.std(rate, ddof=1)) if rate.size > 1 else 0.0,
            (float(np.std(om[:, 0], ddof=1)), float(np.std(om[:, 1], ddof=1))), self.dt)
        if self.estimator.spec is not None:
            self._check_noise(self.estimator.spec)
        self.estimator.configure(self.noise_std)

    def _noise_spread(self) -> float:
        """The ``NOISE_QUANTILE`` of a sample std over its true std, for the preflight's
        sample count (chi-square). Computed before the rig opens: importing SciPy's stats
        takes ~1 s, which inside the preflight the rig's clock would see as a stall."""
        if self._spread is None:
            from scipy.stats import chi2

            dof = self._preflight_samples() - 1
            self._spread = math.sqrt(chi2.ppf(NOISE_QUANTILE, dof) / dof)
        return self._spread

    def _preflight_samples(self) -> int:
        """The samples the preflight measures the noise on (at least two)."""
        return max(2, self.settle_samples)

    def _check_noise(self, spec) -> None:
        """An EKF shield's box holds for the noise its filter was built for: a rig whose
        preflight noise is larger (beyond the sample std's sampling spread) stops."""
        samples = self._preflight_samples()
        spread = self._noise_spread()
        names = ("theta", "theta_dot", "omega0", "omega1")
        for name, got, built in zip(names, self.noise_std, spec.noise_std):
            if got > built * spread:
                raise SafeStop("noise", f"preflight {name} noise std {got:.4g} (SI) beyond "
                                        f"the {built:.4g} the EKF shield's box was built for "
                                        f"(x {spread:.2f}, its {NOISE_QUANTILE:.1%} sampling "
                                        f"bound over {samples} samples): identify on this "
                                        "rig's data again")

    def new_estimator(self, shield, model: Aero2Params) -> RateEstimator:
        """The loop's estimator for a new shield and model, prepared (the EKF built and
        compiled: call it off the loop's thread, e.g. while the rig holds)."""
        spec = getattr(shield, "estimate", None)
        est = RateEstimator(self.estimator.kind, model if spec is None else shield.params,
                            self.dt, self.substeps, spec)
        est.prepare()
        return est

    def replace_models(self, shield, model: Aero2Params,
                       estimator: RateEstimator | None = None) -> None:
        """Between periods, after a model update: the shield, the loop's model, and its
        EKF on the new model (an EKF shield's: the shield's own filter, its noise checked
        against the preflight's), the estimate, covariance and last sample carried over.
        ``estimator``: one from :meth:`new_estimator`, else built here. A rig noisier than
        the new EKF shield was built for stops (``noise``)."""
        try:
            new = estimator if estimator is not None else self.new_estimator(shield, model)
            if new.spec is not None:
                self._check_noise(new.spec)
            new.configure(self.noise_std)
            old = self.estimator
            if old.ekf is not None and new.ekf is not None:
                a, b = new.ekf, old.ekf
                a.x, a.p, a.started = b.x.copy(), b.p.copy(), b.started.copy()
                a.consistent, a.nis_mean = b.consistent.copy(), b.nis_mean.copy()
            new.prev = old.prev
        except BaseException as exc:
            self._abort(exc)
            raise self.stopped from (exc if not isinstance(exc, SafeStop) else None)
        self.estimator, self.shield, self.model = new, shield, model

    def _converge(self, samples: list[RigSample]) -> np.ndarray:
        """An EKF shield's filter through the preflight's samples (zero volts), then more
        samples at zero volts until its std is within the shield's box: the run starts only
        where the box holds. Returns the estimate (4,)."""
        x = self.estimator.update(samples[0], None)
        for s in samples[1:]:
            x = self.estimator.update(s, np.zeros(2))
        spec = self.estimator.spec
        extra = 0
        while spec.wide(self.estimator.std()) or not self.estimator.consistent:
            if extra >= CONVERGE_SAMPLES or not self.estimator.consistent:
                raise SafeStop("estimate", f"the EKF shield's filter did not settle within "
                                           f"its box at zero volts ({extra} samples after the "
                                           "preflight; std "
                                           f"{[round(v, 5) for v in self.estimator.std()]}, "
                                           f"box built for {[round(v, 5) for v in spec.std]}, "
                                           f"consistent: {self.estimator.consistent})")
            s = self._read_checked(settle=True)
            self.rig.write(np.zeros(2))
            self._log(s, PHASES["settle"], -1, 0.0, None, np.zeros(2), np.zeros(2), False,
                      False, 0.0)
            x = self.estimator.update(s, np.zeros(2))
            extra += 1
        self.converge_samples = extra
        return x

    def _check_estimate(self) -> None:
        """An EKF shield's filter, each period: a filter its consistency monitor has switched
        off no longer bounds the state within the box (safe stop); a std above the box's
        is counted."""
        if not self.estimator.consistent:
            raise SafeStop("estimate", "the EKF shield's filter failed its consistency "
                                       "monitor: the model does not explain the rig's samples,"
                                       " so the box the shield certifies over does not hold")
        self.estimate_wide += self.estimator.spec.wide(self.estimator.std())

    def close(self) -> None:
        """Zero volts and release the rig (idempotent); restore signal handlers."""
        try:
            self.rig.safe_stop()
        finally:
            try:
                self.rig.close()
            finally:
                self._restore_signals()
                if self._file is not None:
                    self._file.close()
                    self._file = None
                if self.progress:
                    sys.stderr.write("\n")

    def _abort(self, exc: BaseException) -> None:
        """Safe stop for whatever ended the loop; records the reason (once)."""
        try:
            self.rig.safe_stop()
        except Exception:  # noqa: BLE001 - a failing stop must not hide the cause
            pass
        self.v_held = np.zeros(2)
        if self.stopped is None:
            if isinstance(exc, SafeStop):
                self.stopped = exc
            elif isinstance(exc, RigError):
                self.stopped = SafeStop("rig_error", str(exc))
            elif isinstance(exc, KeyboardInterrupt):
                self.stopped = SafeStop("sigint", "KeyboardInterrupt")
            else:
                self.stopped = SafeStop("error", f"{type(exc).__name__}: {exc}")

    # --- signals ---
    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig, name in ((signal.SIGINT, "sigint"), (signal.SIGTERM, "sigterm")):
            self._old_handlers[sig] = signal.getsignal(sig)

            def handler(signum, frame, name=name):
                self.signal_flag = name  # acted upon right after the next read

            signal.signal(sig, handler)

    def _restore_signals(self) -> None:
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        self._old_handlers = {}

    # --- one period ---
    def _read_checked(self, settle: bool = False) -> RigSample:
        s = self.rig.read()
        now = time.perf_counter()
        if self.last_read is not None and not settle:
            self.stats.period.append(now - self.last_read)
        self.last_read = now
        if self.signal_flag is not None:
            raise SafeStop(self.signal_flag, f"{self.signal_flag.upper()} received")
        if self.max_lag is not None and math.isfinite(s.t):
            # how late this sample arrives against the rig clock; the smallest lag seen is
            # the link's own latency. More than max_lag beyond it: the loop fell behind and
            # reads buffered, old samples (a stalled process), so it acts on the past
            lag = now - s.t / self.speedup
            self._lag_floor = lag if self._lag_floor is None else min(self._lag_floor, lag)
            if lag - self._lag_floor > self.max_lag:
                raise SafeStop("stale", f"sample t = {s.t:.3f} s arrived "
                                        f"{(lag - self._lag_floor) * 1e3:.0f} ms behind the rig "
                                        f"clock (allowed {self.max_lag * 1e3:.0f} ms): the "
                                        "loop fell behind")
        self._check(s)
        return s

    def _check(self, s: RigSample) -> None:
        values = (s.t, s.theta, s.omega0, s.omega1) + (
            () if s.theta_dot is None else (s.theta_dot,))
        if not all(math.isfinite(v) for v in values):
            raise SafeStop("nan", f"non-finite sample {s}")
        prev = self.prev
        if prev is not None:
            step = s.t - prev.t
            if step <= 0 or step > 1.5 * self.dt:
                raise SafeStop("stale", f"rig clock advanced {step:.4g} s (period {self.dt} "
                                        f"s) from t = {prev.t:.4g} to {s.t:.4g}")
        if max(abs(s.omega0), abs(s.omega1)) > self.omega_limit:
            raise SafeStop("jump", f"rotor speed ({s.omega0:.1f}, {s.omega1:.1f}) rad/s "
                                   f"beyond {self.omega_limit:.0f} rad/s")
        if prev is not None and self.x is not None:
            pred = predict(self.model, self.x, self.v_acting, self.dt, self.substeps)
            if abs(s.theta - pred[0]) > self.jump:
                raise SafeStop("jump", f"theta = {math.degrees(s.theta):.2f} deg, the model "
                                       f"predicted {math.degrees(pred[0]):.2f} deg (limit "
                                       f"{math.degrees(self.jump):.1f} deg)")
            if (s.theta, s.omega0, s.omega1) == (prev.theta, prev.omega0, prev.omega1) \
                    and (abs(pred[0] - s.theta) > self.frozen
                         or np.abs(pred[2:] - (s.omega0, s.omega1)).max() > STALE_OMEGA):
                raise SafeStop("stale", f"sample at t = {s.t:.4g} s repeats the previous "
                                        "one bit for bit while the model predicts a change "
                                        "(data not refreshed)")
            if s.theta == prev.theta:
                # open-loop shadow of the model from the last state before the repeat, over
                # at most FROZEN_WINDOW samples (the estimate itself follows the frozen pitch)
                if self._shadow is None:
                    self._shadow, self._shadow_n = pred, 1
                else:
                    self._shadow = predict(self.model, self._shadow, self.v_acting, self.dt,
                                           self.substeps)
                    self._shadow_n += 1
                moved = self._shadow[0]
                if abs(moved - s.theta) > self.frozen:
                    raise SafeStop("frozen", f"theta frozen at {math.degrees(s.theta):.3f} "
                                             f"deg for {self._shadow_n} sample(s) while the "
                                             f"model moved it to {math.degrees(moved):.3f} deg")
                if self._shadow_n >= FROZEN_WINDOW:
                    self._shadow = None
            else:
                self._shadow = None
        if abs(s.theta) > self.hard_limit:
            raise SafeStop("hard_limit", f"|theta| = {math.degrees(abs(s.theta)):.2f} deg "
                                         f"beyond the hard limit "
                                         f"{math.degrees(self.hard_limit):.2f} deg")
        self.prev = s

    def step(self, act: Callable[[np.ndarray], np.ndarray], target: float = 0.0,
             step_index: int = 0, phase: str = "run") -> dict:
        """One period: read, check, estimate, ``act(x (4,)) -> a (2,)`` (normalised),
        filter, write, log. Returns the period's record (x, proposed, executed, ...).
        Raises :class:`SafeStop` (rig already at zero) when a stop rule fires."""
        try:
            s = self._read_checked()
            t_read = self.last_read
            x = self.estimator.update(s, self.v_acting)
            self.x = x
            if self.estimator.spec is not None:
                self._check_estimate()
            raw = np.asarray(act(x), dtype=np.float64).reshape(-1)
            if raw.shape != (2,) or not np.all(np.isfinite(raw)):
                raise SafeStop("error", f"controller returned {raw!r}: need 2 finite values")
            proposed = np.clip(raw, -1.0, 1.0)  # the environment's clip of actions
            intervened = recovering = False
            executed = proposed
            if self.shield is not None:
                d = getattr(self.shield, "delay_steps", 0)
                pending = np.array(self._sent[len(self._sent) - d:]) if d else None
                safe, info = self.shield.filter(x, proposed, pending)
                executed = np.clip(np.asarray(safe, dtype=np.float64), -1.0, 1.0)
                intervened, recovering = info["intervened"], info["recovering"]
            volts = executed * self.v_scale
            self.stats.control.append(time.perf_counter() - t_read)
            self.rig.write(volts)
            self.v_held = volts
            self._sent = [*self._sent[1:], np.array(executed, dtype=np.float64)]
            compute = time.perf_counter() - t_read
            self.stats.compute.append(compute)
            miss = compute > self.deadline
            if miss:
                self.stats.misses += 1
                self.stats.consecutive += 1
            else:
                self.stats.consecutive = 0
            self.interventions += int(intervened)
            self.recoveries += int(recovering)
            self.change_sum += float(np.abs(executed - proposed).sum())
            self.violations += int(abs(s.theta) > self.theta_max)
            period = self.stats.period[-1] if self.stats.period else float("nan")
            self._log(s, PHASES[phase], step_index, target, x, raw, executed, intervened,
                      recovering, compute, period, miss)
            if self.progress:
                self._status(s, target)
            if self.max_missed is not None and self.stats.consecutive >= self.max_missed:
                raise SafeStop("deadline", f"{self.stats.consecutive} consecutive periods "
                                           f"over the {self.deadline * 1e3:.1f} ms deadline")
            return {"sample": s, "x": x, "proposed": raw, "executed": executed,
                    "volts": volts, "intervened": intervened, "recovering": recovering,
                    "compute": compute, "miss": miss}
        except BaseException as exc:
            self._abort(exc)
            raise self.stopped from (exc if not isinstance(exc, SafeStop) else None)

    def final_sample(self) -> RigSample:
        """Read the sample after the last command (the last step's outcome), stop the rig
        and log it at zero volts."""
        try:
            s = self._read_checked()
            self.rig.safe_stop()
            self.v_held = np.zeros(2)
            self._log(s, PHASES["run"], -2, 0.0, None, np.zeros(2), np.zeros(2), False,
                      False, 0.0)
            return s
        except BaseException as exc:
            self._abort(exc)
            raise self.stopped from (exc if not isinstance(exc, SafeStop) else None)

    # --- log ---
    def _open_log(self, with_rate: bool) -> None:
        cols = list(REQUIRED) + (["theta_dot_rad_s"] if with_rate else []) \
            + [OPTIONAL[1]] + list(LOOP_COLUMNS)
        if self.append and self.log_path.exists():
            header = self.log_path.read_text(encoding="utf-8").splitlines()[0].split(",")
            if header != cols:
                raise ValueError(f"{self.log_path}: header {header} differs from this "
                                 f"loop's {cols}")
            self._file = self.log_path.open("a", encoding="utf-8")
        else:
            if self.log_path.exists():
                raise FileExistsError(f"{self.log_path} already holds a log: choose another "
                                      "--out (a log is never overwritten)")
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.log_path.open("x", encoding="utf-8")
            self._file.write(",".join(cols) + "\n")
        self._columns = cols

    def _log(self, s: RigSample, phase: int, step: int, target: float, x, proposed,
             executed, intervened, recovering, compute, period=float("nan"),
             miss=False) -> None:
        if self._file is None:
            self._open_log(s.theta_dot is not None)
        if self.t0 is None:
            self.t0 = s.t
        v = self.v_held
        row = [f"{s.t - self.t0:.6f}", repr(float(s.theta)), repr(float(s.omega0)),
               repr(float(s.omega1)), repr(float(v[0])), repr(float(v[1]))]
        if "theta_dot_rad_s" in self._columns:
            row.append(repr(float(s.theta_dot)))
        row.append(self.experiment)
        row += [str(phase), str(step), repr(float(target)),
                repr(float(x[1])) if x is not None else "nan",
                repr(float(proposed[0])), repr(float(proposed[1])),
                repr(float(executed[0])), repr(float(executed[1])),
                str(int(intervened)), str(int(recovering)), f"{compute * 1e3:.4f}",
                f"{period * 1e3:.4f}", str(int(miss))]
        self._file.write(",".join(row) + "\n")
        self._file.flush()  # a crash loses at most the period in flight
        self.k += 1

    def _status(self, s: RigSample, target: float) -> None:
        now = time.perf_counter()
        if now - self._status_at < 0.5:
            return
        self._status_at = now
        summ = self.stats.summary(self.wall_period)
        sys.stderr.write(
            f"\r t {s.t - (self.t0 or 0):7.1f} s | pitch {math.degrees(s.theta):+6.1f} deg | "
            f"target {math.degrees(target):+6.1f} deg | violations {self.violations} | "
            f"interventions {self.interventions} | jitter p99 "
            f"{summ['period_jitter_ms_p99']:.2f} ms | misses {self.stats.misses}   ")
        sys.stderr.flush()


__all__ = ["RigLoop", "SafeStop", "LoopStats", "RateEstimator", "predict", "LOOP_COLUMNS",
           "STOP_REASONS", "ESTIMATORS", "HARD_MARGIN_DEG", "JUMP_DEG", "FROZEN_DEG",
           "MAX_MISSED", "ENCODER_QUANTUM", "measurement_noise_std", "CONVERGE_SAMPLES"]
