"""A safe identification experiment on a simulated plant, recorded as a rig records it.

The LQI controller of :mod:`physafe.controllers.lqi` (on the *nominal* model: the plant is
unknown) holds the pitch near setpoints drawn in +/-``target_deg`` (held 2-5 s), and a
pseudo-random binary signal (PRBS) of +/-``prbs_volts`` is added to each rotor's command
independently (switching with probability 0.3 per 0.1 s step): both signs of voltage and
rotor speed, differential and common mode, are excited. A supervisor drops the PRBS while
the measured |theta| exceeds ``guard_deg`` (default 20 deg) and the setpoints stay well
inside, so the pitch keeps inside the 30 deg limit (checked: the record says its peak).

The supervisor also backs the LQI off. An LQI designed on the nominal model can be unstable
on the plant (severe plants 102 and 103: a 1-step delay and ~1.5x the nominal loop gain
grow a bang-bang limit cycle that reached 53 deg). Each time the measured |theta| crosses
``guard_deg`` upwards, the LQI is redesigned with its effort weight R times
:data:`BACKOFF_R` (a lower gain, a larger delay and gain margin), at most
:data:`MAX_BACKOFFS` times; its integrator is kept. A record that never crosses the guard
is the same as without the back-off. A later record on the same plant starts at the gain
the earlier one ended with (``start_backoffs``): severe plant 102's common-mode record,
started at the nominal gain again, reached 31.8 deg.

Measurements as a rig makes them: the pitch encoder's 2880 counts/rev (0.125 deg
quantisation) on top of the plant's own pitch noise (``obs_noise_std[0]``), and the plant's
rotor speed noise (``obs_noise_std[2:]``; ``OMEGA_NOISE`` rad/s, an assumption, for a
noise-free plant); ``noise=False`` records the true states.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from physafe.envs import BatchedAero2Env
from physafe.envs.task import Aero2Task, make_task
from physafe.identification.data import Experiment

ENCODER_COUNTS = 2880  # pitch encoder counts per revolution (Aero 2 user manual)
OMEGA_NOISE = 1.0  # rad/s, std of the rotor speed measurement (assumption)
BACKOFF_R = 10.0  # the LQI's effort weight grows this much at each guard crossing
MAX_BACKOFFS = 3  # after that the gain stays (R x 1000: the LQI still holds the bar)


def record_excitation(task: Aero2Task | dict | None = None, seconds: float = 60.0,
                      seed: int = 0, *, noise: bool = True, prbs_volts: float = 4.0,
                      target_deg: float = 15.0, guard_deg: float = 20.0,
                      common_volts: float = 0.0, name: str = "excitation",
                      supervisor: dict | None = None,
                      start_backoffs: int = 0) -> tuple[Experiment, np.ndarray]:
    """Run the experiment on ``task.plant`` at 10 Hz; returns (record, true states (T, 4)).

    The record's voltage k is the command sent at t_k (held until t_k+1).
    ``common_volts`` > 0: both rotors also get a common-mode bias of that size whose sign
    alternates with each setpoint (:func:`common_mode_phase` says why).
    ``supervisor``: a dict that receives ``backoff_steps``, the sample indices at which the
    LQI was backed off (module docstring). ``start_backoffs``: back-offs already made on this
    plant (an earlier record's): the LQI starts at that gain and they count towards
    :data:`MAX_BACKOFFS`.
    """
    from physafe.controllers import make_controller
    from physafe.controllers.lqi import DEFAULT_R

    task = make_task(task)
    rng = np.random.default_rng(seed)
    steps = max(2, round(seconds / task.dt))
    targets, t, bias = [], 0, []
    while t < steps + task.preview + 1:
        hold = int(rng.integers(20, 51))
        targets += [math.radians(float(rng.uniform(-target_deg, target_deg)))] * hold
        bias += [common_volts * (1.0 if len(targets) == hold or bias[-1] < 0 else -1.0)] \
            * hold  # the sign alternates per setpoint (no draw: the record is unchanged)
        t += hold
    task = make_task(task, reference=np.array(targets[:steps + task.preview + 1]),
                     episode_seconds=steps * task.dt)
    env = BatchedAero2Env(1, task, dtype=torch.float64)
    env.reset(seed=seed)
    if not (isinstance(start_backoffs, int) and not isinstance(start_backoffs, bool)
            and 0 <= start_backoffs <= MAX_BACKOFFS):
        raise ValueError(f"start_backoffs = {start_backoffs!r}: allowed an integer in "
                         f"[0, {MAX_BACKOFFS}]")
    nominal = make_task(task, mismatch="none")

    def lqi_after(backoffs: int):
        weight = BACKOFF_R ** backoffs
        return make_controller("lqi", nominal, **(
            {"r": tuple(weight * r for r in DEFAULT_R)} if backoffs else {}))

    lqi = lqi_after(start_backoffs)
    lqi.reset(1)
    backoff_steps, above = [], False
    prbs = rng.choice([-1.0, 1.0], size=2)
    v_max = task.params.v_max
    true, meas, volts = [], [], []
    rate, previous = 0.0, None
    for _ in range(steps):
        x = env.physical_state[0].numpy()
        m = measure(x, rng, task.plant.obs_noise_std) if noise else x.copy()
        if noise:  # the rig differentiates its encoder (backward difference, low-passed)
            if previous is not None:
                rate = 0.5 * rate + 0.5 * (m[0] - previous) / task.dt
            previous, m[1] = m[0], rate
        beyond = abs(m[0]) >= math.radians(guard_deg)
        crossed, above = beyond and not above, beyond
        if crossed and start_backoffs + len(backoff_steps) < MAX_BACKOFFS:
            backoff_steps.append(len(volts))
            integral = lqi.z.copy()
            lqi = lqi_after(start_backoffs + len(backoff_steps))
            lqi.reset(1)
            lqi.z = integral
        window = env.reference_windows(task.preview + 1)
        a = lqi.act(None, torch.as_tensor(m[None]), window).numpy()[0]
        flip = rng.uniform(size=2) < 0.3
        prbs = np.where(flip, -prbs, prbs)
        if not above:
            a = a + prbs * prbs_volts / v_max
        if common_volts:  # the LQI holds the pitch through it (it adds no torque at rest)
            a = a + bias[len(volts)] / v_max
        a = np.clip(a, -1.0, 1.0)
        true.append(x)
        meas.append(m)
        volts.append(a * v_max)
        env.step(torch.as_tensor(a[None]))
    meas, true = np.array(meas), np.array(true)
    if supervisor is not None:
        supervisor["backoff_steps"] = backoff_steps
    record = Experiment(name, task.dt, meas[:, 0], meas[:, 2:], np.array(volts))
    return record, true


def measure(x: np.ndarray, rng: np.random.Generator, noise_std=(0.0, 0.0, 0.0, 0.0)
            ) -> np.ndarray:
    """Encoder-quantised noisy pitch, noisy rotor speeds; the rate is not measured (NaN).

    noise_std: the plant's (4,) observation noise std, SI (rotors: OMEGA_NOISE if zero).
    """
    q = 2.0 * math.pi / ENCODER_COUNTS
    out = np.array(x, dtype=np.float64)
    theta = x[0] + (rng.normal(0.0, noise_std[0]) if noise_std[0] > 0 else 0.0)
    out[0] = q * np.round(theta / q)
    out[1] = np.nan
    omega_std = [s if s > 0 else OMEGA_NOISE for s in noise_std[2:]]
    out[2:] = x[2:] + rng.normal(0.0, 1.0, 2) * omega_std
    return out


def rest_noise_std(task: Aero2Task | dict | None = None, seconds: float = 10.0,
                   seed: int = 0) -> tuple[float, float, float, float]:
    """The sensors' noise std, SI (4,), from a record of the plant at rest (zero volts).

    What a lab does before an experiment: log the rig hanging still and take each measured
    channel's std (the true state is constant, so the spread is the noise). Zeros on a
    noise-free plant.
    """
    task = make_task(task)
    steps = max(2, round(seconds / task.dt))
    task = make_task(task, reference="profile", episode_seconds=None)
    env = BatchedAero2Env(1, task, dtype=torch.float64)
    env.reset(seed=seed)
    zero = torch.zeros(1, 2, dtype=torch.float64)
    rows = []
    for _ in range(steps):
        rows.append(env.measured_state[0].numpy().copy())
        env.step(zero)
        if env.time_index[0] == 0:  # the episode ended and reset: stop the record
            break
    std = np.std(np.array(rows), axis=0, ddof=1)
    return tuple(float(s) for s in std)


__all__ = ["record_excitation", "measure", "rest_noise_std", "ENCODER_COUNTS", "OMEGA_NOISE",
           "BACKOFF_R", "MAX_BACKOFFS"]
