"""The *plant*: what an environment simulates, as opposed to the *model* a controller believes.

A plant is the model's own equations (:mod:`physafe.dynamics.model`) with other parameter
values and with effects no model knows about. Two kinds of effect:

* in the equations (fields of :class:`~physafe.dynamics.params.Aero2Params`): parameter
  values, rotor 1's own gain and time constant, a voltage dead zone, Coulomb friction on the
  pitch axis, asymmetric (and, at ``severe``, quadratic) thrust;
* at the environment's boundary (:class:`Plant`): Gaussian noise on what the policy observes
  (pitch, pitch rate, rotor speeds; std in SI units) and an actuation delay of k control
  steps. ``info["physical_state"]`` stays the true state; only the observation is noisy.

Presets (``mismatch=`` of the task, with ``mismatch_seed``). Each preset multiplies every
listed nominal parameter by its own factor drawn uniformly from the range, and draws the
effects uniformly from ``[0, max]`` (dead zone, friction) or ``[min, 1]`` (reverse thrust):

=============================  ======  ========  ==========  =============
quantity                       none    mild      moderate    severe
=============================  ======  ========  ==========  =============
Jp, Kpp, Dp, Ksp, K, tau       x1      x(1+-10%) x(1+-20%)   x(1+-35%)
K1_scale, tau1_scale (rotor 1) 1       1+-5%     1+-10%      1+-20%
v_deadzone, V                  0       U(0,0.2)  U(0,0.5)    U(0,1.0)
Dc (Coulomb), N m              0       U(0,2e-4) U(0,5e-4)   U(0,1e-3)
reverse_thrust_ratio           1       U(0.9,1)  U(0.8,1)    U(0.6,1)
thrust                         linear  linear    linear      quadratic (kf drawn +-35%)
noise std theta, deg           0       0.1       0.2         0.5
noise std theta_dot, deg/s     0       0.5       1.0         2.0
noise std omega0/1, rad/s      0       1         2           5
actuation delay, steps         0       0         0           1
=============================  ======  ========  ==========  =============

``Dt`` (a length of the CAD drawing), ``v_max`` and ``theta_stop`` are never perturbed.
The draw is a fixed sequence from ``numpy.random.default_rng(mismatch_seed)`` (same seed,
same plant, whatever the level). ``"none"`` draws nothing: the plant *is* the task's
``params``, and the environments run exactly the code they ran before plants existed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from physafe.dynamics import Aero2Params

MISMATCH_LEVELS = ("none", "mild", "moderate", "severe")
STATE_NAMES = ("theta", "theta_dot", "omega0", "omega1")
PERTURBED = ("Jp", "Kpp", "Dp", "Ksp", "K", "tau")


@dataclass(frozen=True)
class MismatchPreset:
    """Sizes of one mismatch level (see the module table)."""

    relative: float  # each PERTURBED parameter x U(1 - relative, 1 + relative)
    rotor_relative: float  # K1_scale, tau1_scale ~ U(1 - r, 1 + r)
    deadzone_max: float  # V
    coulomb_max: float  # N m
    reverse_min: float  # reverse_thrust_ratio ~ U(reverse_min, 1)
    quadratic: bool  # F = kf w|w| instead of Kpp w
    noise_std: tuple[float, float, float, float]  # theta rad, theta_dot rad/s, omega rad/s
    delay_steps: int


MISMATCH_PRESETS = {
    "mild": MismatchPreset(0.10, 0.05, 0.2, 2e-4, 0.9, False,
                           (math.radians(0.1), math.radians(0.5), 1.0, 1.0), 0),
    "moderate": MismatchPreset(0.20, 0.10, 0.5, 5e-4, 0.8, False,
                               (math.radians(0.2), math.radians(1.0), 2.0, 2.0), 0),
    "severe": MismatchPreset(0.35, 0.20, 1.0, 1e-3, 0.6, True,
                             (math.radians(0.5), math.radians(2.0), 5.0, 5.0), 1),
}


@dataclass(frozen=True)
class Plant:
    """What an environment simulates: parameters (with their effects) and boundary effects.

    ``obs_noise_std``: (4,) std of the Gaussian noise added to [theta rad, theta_dot rad/s,
    omega0 rad/s, omega1 rad/s] before the observation is built; ``delay_steps``: the
    command sent at step t reaches the motors at step t + k (zero volts before).
    """

    params: Aero2Params = dataclasses.field(default_factory=Aero2Params)
    obs_noise_std: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    delay_steps: int = 0
    mismatch: str = "none"
    mismatch_seed: int = 0

    def __post_init__(self) -> None:
        std = tuple(float(s) for s in self.obs_noise_std)
        if len(std) != 4 or not all(math.isfinite(s) and s >= 0 for s in std):
            raise ValueError(f"obs_noise_std = {self.obs_noise_std!r}: need 4 finite values "
                             ">= 0 (theta rad, theta_dot rad/s, omega0 rad/s, omega1 rad/s)")
        object.__setattr__(self, "obs_noise_std", std)
        if isinstance(self.delay_steps, bool) or not isinstance(self.delay_steps, int) \
                or not 0 <= self.delay_steps <= 10:
            raise ValueError(f"delay_steps = {self.delay_steps!r}: allowed integers [0, 10]")

    @property
    def noisy(self) -> bool:
        return any(s > 0 for s in self.obs_noise_std)

    def to_dict(self) -> dict:
        """Plain dict (JSON/YAML-safe): the exact plant a result was measured on."""
        return {"mismatch": self.mismatch, "mismatch_seed": self.mismatch_seed,
                "params": dataclasses.asdict(self.params),
                "obs_noise_std": list(self.obs_noise_std), "delay_steps": self.delay_steps}


def draw_plant(mismatch: str = "none", mismatch_seed: int = 0,
               params: Aero2Params | None = None) -> Plant:
    """The plant of a preset: ``params`` (the nominal) perturbed as the module table says."""
    base = params if params is not None else Aero2Params()
    if mismatch not in MISMATCH_LEVELS:
        raise ValueError(f"mismatch = {mismatch!r}: allowed {MISMATCH_LEVELS}")
    if isinstance(mismatch_seed, bool) or not isinstance(mismatch_seed, int) \
            or mismatch_seed < 0:
        raise ValueError(f"mismatch_seed = {mismatch_seed!r}: must be an integer >= 0")
    if mismatch == "none":
        return Plant(base, mismatch="none", mismatch_seed=mismatch_seed)
    pre = MISMATCH_PRESETS[mismatch]
    rng = np.random.default_rng(mismatch_seed)
    factors = rng.uniform(-1.0, 1.0, len(PERTURBED))  # the same sequence at every level
    rotor = rng.uniform(-1.0, 1.0, 2)
    deadzone, coulomb, reverse, kf = rng.uniform(0.0, 1.0, 4)
    changes = {name: float(getattr(base, name) * (1.0 + pre.relative * u))
               for name, u in zip(PERTURBED, factors)}
    changes.update(
        K1_scale=float(1.0 + pre.rotor_relative * rotor[0]),
        tau1_scale=float(1.0 + pre.rotor_relative * rotor[1]),
        v_deadzone=float(pre.deadzone_max * deadzone),
        Dc=float(pre.coulomb_max * coulomb),
        reverse_thrust_ratio=float(1.0 - (1.0 - pre.reverse_min) * reverse),
    )
    if pre.quadratic:
        changes.update(thrust_quadratic=True,
                       kf=float(base.kf * (1.0 + pre.relative * (2.0 * kf - 1.0))))
    return Plant(base.replace(**changes), pre.noise_std, pre.delay_steps, mismatch,
                 mismatch_seed)


def make_plant(params: Aero2Params, mismatch: str = "none", mismatch_seed: int = 0,
               obs_noise_std=None, delay_steps: int | None = None) -> Plant:
    """A preset's plant with the boundary effects optionally set explicitly (None: preset's)."""
    plant = draw_plant(mismatch, mismatch_seed, params)
    changes = {}
    if obs_noise_std is not None:
        changes["obs_noise_std"] = tuple(obs_noise_std)
    if delay_steps is not None:
        changes["delay_steps"] = delay_steps
    return dataclasses.replace(plant, **changes) if changes else plant


__all__ = ["Plant", "MismatchPreset", "MISMATCH_LEVELS", "MISMATCH_PRESETS", "draw_plant",
           "make_plant", "STATE_NAMES"]
