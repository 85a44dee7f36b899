"""The Aero 2 tracking task: options, observation, reward and cost, each defined once.

Both environments (single NumPy/float and batched PyTorch) and the safety lookahead call
these functions; nothing else computes an observation, a reward or a cost.

Observation (float32, length 5 + preview), every entry scaled to roughly [-1, 1]:

=====  ==========================  ==========================================
index  quantity                    scale
=====  ==========================  ==========================================
0      theta (pitch)               / theta_stop (70 deg)
1      theta_dot                   / 3 rad/s (172 deg/s)
2      omega0 (front rotor)        / (K * v_max) = 456 rad/s
3      omega1 (back rotor)         / (K * v_max)
4      target now, r_t             / theta_stop
5..    r_{t+1} .. r_{t+preview}    / theta_stop (the anticipatory preview)
=====  ==========================  ==========================================

Reward after the step t -> t+1, with a = clip(action, -1, 1)::

    r = -|theta_{t+1} - r_{t+1}| / target_max - effort_weight * mean(a**2)

It tracks the *raw* target (which may lie beyond the safety limit) and has no safety term:
safety enters only through the cost and, in training, the physics-informed loss. The
reward-shaping baseline (``shaping_weight = c > 0``) subtracts ``c * exceedance_penalty``::

    r -= c * ReLU(|theta_{t+1}| / theta_max - 1)

the same ReLU exceedance the physics-informed loss penalises over the lookahead.

Cost (Safety-Gymnasium convention): 1.0 if |theta_{t+1}| > theta_max else 0.0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from physafe.dynamics import CONTROL_DT, SUBSTEPS, Aero2Params, as_params
from physafe.envs.plant import MISMATCH_LEVELS, Plant, make_plant
from physafe.envs.reference import (
    REFERENCE_KINDS,
    ReferenceSpec,
    generate_reference,
    reference_length,
)

RATE_SCALE = 3.0  # rad/s; pitch rates of the task stay well inside (68 deg/s = 1.2 rad/s)
INITIAL_STATES = ("rest", "random")
RANDOM_INITIAL_THETA_DEG = 10.0  # "random": theta ~ U(+/-10 deg)
RANDOM_INITIAL_RATE = 0.2  # "random": theta_dot ~ U(+/-0.2 rad/s); rotors at rest
DEFAULT_EPISODE_SECONDS = 30.0


@dataclass(frozen=True)
class Aero2Task:
    """Options of the tracking task (degrees and seconds at this edge, rad inside)."""

    theta_max_deg: float = 30.0
    target_max_deg: float = 40.0
    episode_seconds: float | None = None  # None: 30 s, or the reference's own length
    reference: Any = "steps"  # kind, array of rad at 10 Hz, or callable t[s] -> rad
    preview: int = 5
    hold_seconds: tuple[float, float] = (3.0, 8.0)
    transition_seconds: float = 2.0
    effort_weight: float = 0.01
    shaping_weight: float = 0.0  # reward shaping c (0: the paper's reward)
    initial_state: str = "rest"
    dt: float = CONTROL_DT
    substeps: int = SUBSTEPS
    params: Aero2Params = field(default_factory=Aero2Params)
    # The plant the environment simulates (physafe.envs.plant): a preset drawn around
    # ``params`` (which stay the model's), and optional explicit boundary effects.
    mismatch: str = "none"  # none, mild, moderate, severe
    mismatch_seed: int = 0  # which plant of the preset
    obs_noise_std: tuple[float, float, float, float] | None = None  # SI std; None: preset's
    delay_steps: int | None = None  # actuation delay, control steps; None: preset's

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", as_params(self.params))
        if self.mismatch not in MISMATCH_LEVELS:
            raise ValueError(f"mismatch = {self.mismatch!r}: allowed {MISMATCH_LEVELS}")
        # drawn once here: the plant is part of what the task is
        object.__setattr__(self, "_plant", make_plant(
            self.params, self.mismatch, self.mismatch_seed, self.obs_noise_std,
            self.delay_steps))
        stop_deg = math.degrees(self.params.theta_stop)
        _check("theta_max_deg", self.theta_max_deg, 0.0, stop_deg, lo_open=True)
        _check("target_max_deg", self.target_max_deg, 0.0, stop_deg)
        _check("dt", self.dt, 0.0, math.inf, lo_open=True)
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps = {self.substeps!r}: must be an integer >= 1")
        if not isinstance(self.preview, int) or self.preview < 0:
            raise ValueError(f"preview = {self.preview!r}: must be an integer >= 0")
        if self.episode_seconds is not None:
            _check("episode_seconds", self.episode_seconds, self.dt, math.inf)
        hold = tuple(self.hold_seconds)
        if len(hold) != 2 or not self.dt <= hold[0] <= hold[1] < math.inf:
            raise ValueError(f"hold_seconds = {self.hold_seconds!r}: need "
                             f"{self.dt} <= min <= max (seconds)")
        object.__setattr__(self, "hold_seconds", (float(hold[0]), float(hold[1])))
        _check("transition_seconds", self.transition_seconds, 0.0, math.inf)
        if isinstance(self.reference, str) and self.reference == "scurve" \
                and self.transition_seconds > self.hold_seconds[0]:
            # Each S-curve starts from the previous *target*: a shorter hold would jump.
            raise ValueError(f"transition_seconds = {self.transition_seconds!r}: must be <= "
                             f"hold_seconds[0] = {self.hold_seconds[0]!r} for reference "
                             "'scurve' (each target is reached before the next begins)")
        _check("effort_weight", self.effort_weight, 0.0, math.inf)
        _check("shaping_weight", self.shaping_weight, 0.0, math.inf)
        if self.initial_state not in INITIAL_STATES:
            raise ValueError(f"initial_state = {self.initial_state!r}: allowed "
                             f"{INITIAL_STATES}")
        ref = self.reference
        if isinstance(ref, str) and ref not in REFERENCE_KINDS:
            raise ValueError(f"reference = {ref!r}: allowed kinds {REFERENCE_KINDS}, an "
                             "array of targets (rad) or a callable t -> rad")
        if isinstance(ref, (list, tuple, np.ndarray)):
            arr = np.asarray(ref, dtype=np.float64)
            if arr.size == 0 or not np.isfinite(arr).all():
                raise ValueError("reference array must be non-empty and finite (rad)")
            peak = float(np.abs(arr).max())
            if peak > self.params.theta_stop:
                raise ValueError(
                    f"reference reaches {peak:.3f} rad, beyond the end stop "
                    f"{self.params.theta_stop:.3f} rad: targets are in radians")
            object.__setattr__(self, "reference", arr)

    @property
    def plant(self) -> Plant:
        """What the environment simulates (``params`` itself unless a mismatch is set)."""
        return self._plant

    # --- derived quantities (radians) ---
    @property
    def theta_max(self) -> float:
        return math.radians(self.theta_max_deg)

    @property
    def target_max(self) -> float:
        return math.radians(self.target_max_deg)

    @property
    def episode_steps(self) -> int:
        """Control steps per episode (episodes end only by truncation)."""
        if self.episode_seconds is not None:
            return max(1, round(self.episode_seconds / self.dt))
        natural = reference_length(self.reference, self.dt)
        return natural if natural else round(DEFAULT_EPISODE_SECONDS / self.dt)

    @property
    def obs_dim(self) -> int:
        return 5 + self.preview

    def obs_scale(self) -> np.ndarray:
        """Per-entry multipliers of the observation (see module docstring), (obs_dim,)."""
        inv_theta = 1.0 / self.params.theta_stop
        inv_omega = 1.0 / self.params.omega_max
        head = [inv_theta, 1.0 / RATE_SCALE, inv_omega, inv_omega]
        return np.array(head + [inv_theta] * (1 + self.preview), dtype=np.float64)

    def sample_references(self, n_envs: int, generator: torch.Generator) -> torch.Tensor:
        """Targets for n_envs episodes, (n_envs, episode_steps + preview + 1) float64 rad.

        Index k is the target at time k * dt; the tail covers the last preview window.
        """
        ref = generate_reference(
            self.reference, n_envs, self.episode_steps + self.preview + 1, generator,
            target_max=self.target_max, dt=self.dt, hold_seconds=self.hold_seconds,
            transition_seconds=self.transition_seconds)
        if callable(self.reference):  # arrays are checked once, in __post_init__
            peak = float(ref.abs().max())
            if peak > self.params.theta_stop:
                raise ValueError(f"reference callable reaches {peak:.3f} rad, beyond the end "
                                 f"stop {self.params.theta_stop:.3f} rad: targets are in rad")
        return ref

    def sample_initial_states(self, n_envs: int, generator: torch.Generator) -> torch.Tensor:
        """Initial physical states, (n_envs, 4) float64 SI."""
        x = torch.zeros(n_envs, 4, dtype=torch.float64, device="cpu")  # drawn on the CPU
        if self.initial_state == "random":
            u = torch.rand(n_envs, 2, generator=generator, dtype=torch.float64,
                           device="cpu") * 2 - 1
            x[:, 0] = u[:, 0] * math.radians(RANDOM_INITIAL_THETA_DEG)
            x[:, 1] = u[:, 1] * RANDOM_INITIAL_RATE
        return x


def _check(name: str, value: float, lo: float, hi: float, lo_open: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (
        (lo < value if lo_open else lo <= value) and value <= hi)
    if not ok:
        bracket = "(" if lo_open else "["
        raise ValueError(f"{name} = {value!r}: allowed range {bracket}{lo}, {hi}]")


def _concat(a, b):
    if isinstance(a, torch.Tensor):
        return torch.cat((a, b), dim=-1)
    return np.concatenate((a, b), axis=-1)


def observe(x, window, scale):
    """The policy's observation from a physical state and a reference window.

    x: (..., 4) SI state; window: (..., preview + 1) targets r_t..r_{t+preview} in rad;
    scale: (obs_dim,) from :meth:`Aero2Task.obs_scale` (as array or tensor).
    Returns (..., 5 + preview). Used by the environments and by the safety lookahead.
    """
    return _concat(x, window) * scale


def exceedance_penalty(theta, theta_max: float):
    """ReLU(|theta| / theta_max - 1): relative exceedance of the limit, 0 inside it.

    theta in rad (floats, arrays or tensors; same shape out). The quantity both the reward
    shaping and the physics-informed lookahead penalise.
    """
    excess = abs(theta) / theta_max - 1.0
    if isinstance(excess, torch.Tensor):
        return torch.relu(excess)
    return np.maximum(excess, 0.0) if isinstance(excess, np.ndarray) else max(excess, 0.0)


def tracking_reward(theta, target, action_sq_mean, task: Aero2Task):
    """Per-step reward (see module docstring); works on floats, arrays and tensors."""
    r = -abs(theta - target) / task.target_max - task.effort_weight * action_sq_mean
    if task.shaping_weight > 0:  # the reward-shaping baseline only
        r = r - task.shaping_weight * exceedance_penalty(theta, task.theta_max)
    return r


def safety_cost(theta, task: Aero2Task):
    """1.0 where |theta| > theta_max else 0.0 (floats, arrays or tensors)."""
    violated = abs(theta) > task.theta_max
    if isinstance(violated, torch.Tensor):
        return violated.to(theta.dtype)
    return np.asarray(violated, dtype=np.float64) if isinstance(violated, np.ndarray) \
        else float(violated)


def make_task(task: Aero2Task | dict | None = None, **overrides) -> Aero2Task:
    """An :class:`Aero2Task` from a task, a dict, or keyword options; unknown keys raise."""
    import dataclasses

    base = {} if task is None else (
        dataclasses.asdict(task) if isinstance(task, Aero2Task) else dict(task))
    if isinstance(task, Aero2Task):
        base["params"] = task.params
    base.update(overrides)
    known = {f.name for f in dataclasses.fields(Aero2Task)}
    unknown = sorted(set(base) - known)
    if unknown:
        raise ValueError(f"unknown Aero2 task option(s) {unknown}; allowed: {sorted(known)}")
    return Aero2Task(**base)


__all__ = ["Aero2Task", "observe", "tracking_reward", "exceedance_penalty", "safety_cost",
           "make_task", "ReferenceSpec"]
