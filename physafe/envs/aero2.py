"""Gymnasium environment ``physafe/Aero2Tracking-v0``: one simulated Aero 2.

It steps the shared RK4 on Python floats (the light path over the same equations as the
batched and differentiable uses), so a single environment is cheap enough that an outside
training loop, not the simulator, is the bottleneck.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from physafe.dynamics import rk4_components
from physafe.dynamics.model import SCALAR_OPS
from physafe.envs.task import Aero2Task, make_task, observe, safety_cost, tracking_reward

NOISE_SEED_OFFSET = 7_777_777  # the noise stream's seed is the reset seed + this


def check_action(action, n_envs: int | None = None, finite: bool = True) -> None:
    """Refuse actions of the wrong shape or (unless ``finite=False``: the caller checks)
    with NaN/inf (never propagate them)."""
    shape = (2,) if n_envs is None else (n_envs, 2)
    if tuple(action.shape) != shape:
        raise ValueError(f"action has shape {tuple(action.shape)}: expected {shape} "
                         "(two motor commands in [-1, 1])")
    if not finite:
        return
    if not (torch.isfinite(action).all() if isinstance(action, torch.Tensor)
            else np.isfinite(action).all()):
        raise_non_finite(action)


def raise_non_finite(action) -> None:
    raise ValueError(f"action contains NaN or infinite values: {action}")


class Aero2TrackingEnv(gym.Env):
    """Pitch tracking on the 1-DoF Aero 2 (see :mod:`physafe.envs.task` for the spaces).

    Keyword options are the fields of :class:`~physafe.envs.task.Aero2Task`
    (``theta_max_deg``, ``target_max_deg``, ``episode_seconds``, ``reference``, ``preview``,
    ``params`` as a dict of overrides, ...). Action: Box [-1, 1]^2, V_i = v_max clip(a_i).
    ``reset(options={"initial_state": x})`` starts from a given SI state (4,).

    The simulated plant is ``task.plant`` (``mismatch``, ``mismatch_seed``, ``obs_noise_std``,
    ``delay_steps``; see :mod:`physafe.envs.plant`), written into ``info["plant"]`` at reset.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: Aero2Task | dict | None = None, **options):
        self.task = make_task(task, **options)
        self.plant = self.task.plant
        self.params = self.plant.params  # the plant's (the model's are task.params)
        self._scale = self.task.obs_scale()
        high = np.full(self.task.obs_dim, np.inf, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._generator = torch.Generator().manual_seed(0)
        self._state = (0.0, 0.0, 0.0, 0.0)
        self._reference = np.zeros(self.task.episode_steps + self.task.preview + 1)
        self._t = 0
        self._noise_generator = torch.Generator().manual_seed(NOISE_SEED_OFFSET)
        self._noise = (0.0, 0.0, 0.0, 0.0)
        self._pending: list[tuple[float, float]] = []  # commands still on their way (delay)

    # --- helpers ---
    @property
    def physical_state(self) -> np.ndarray:
        """Current [theta, theta_dot, omega0, omega1] in SI units, (4,) float64."""
        return np.array(self._state, dtype=np.float64)

    @property
    def reference_trajectory(self) -> np.ndarray:
        """This episode's targets in rad, (episode_steps + preview + 1,)."""
        return self._reference.copy()

    @property
    def measured_state(self) -> np.ndarray:
        """What the sensors report: the physical state plus the plant's noise, (4,)."""
        return self.physical_state + np.array(self._noise)

    def _observation(self, x: np.ndarray) -> np.ndarray:
        window = self._reference[self._t:self._t + self.task.preview + 1]
        return observe(x, window, self._scale).astype(np.float32)

    def _draw_noise(self) -> None:
        if self.plant.noisy:  # float64 standard normals, as the batched env draws them
            z = torch.randn(1, 4, generator=self._noise_generator, dtype=torch.float64)[0]
            self._noise = tuple(float(v) * s for v, s in zip(z, self.plant.obs_noise_std))

    # --- Gymnasium API ---
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._generator = torch.Generator().manual_seed(int(seed))
            self._noise_generator = torch.Generator().manual_seed(int(seed) + NOISE_SEED_OFFSET)
        x0 = self.task.sample_initial_states(1, self._generator)[0].numpy()
        self._reference = self.task.sample_references(1, self._generator)[0].numpy()
        if options and "initial_state" in options:
            x0 = np.asarray(options["initial_state"], dtype=np.float64)
            if x0.shape != (4,) or not np.isfinite(x0).all():
                raise ValueError(f"options['initial_state'] = {x0!r}: need 4 finite SI "
                                 "values [theta, theta_dot, omega0, omega1]")
        self._state = tuple(float(v) for v in x0)
        self._t = 0
        self._pending = [(0.0, 0.0)] * self.plant.delay_steps
        self._draw_noise()
        x = self.physical_state
        info = {"physical_state": x, "reference": float(self._reference[0]),
                "plant": self.plant.to_dict()}
        return self._observation(self.measured_state if self.plant.noisy else x), info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        check_action(a)
        a0 = min(max(float(a[0]), -1.0), 1.0)
        a1 = min(max(float(a[1]), -1.0), 1.0)
        v_max = self.params.v_max
        voltage = (v_max * a0, v_max * a1)
        applied = voltage
        if self._pending:  # actuation delay: the oldest queued command acts now
            self._pending.append(voltage)
            applied = self._pending.pop(0)
        self._state = rk4_components(self._state, applied, self.params, self.task.dt,
                                     self.task.substeps, SCALAR_OPS)
        self._t += 1
        theta = self._state[0]
        target = float(self._reference[self._t])
        reward = tracking_reward(theta, target, 0.5 * (a0 * a0 + a1 * a1), self.task)
        x = self.physical_state
        info = {
            "cost": safety_cost(theta, self.task),
            "physical_state": x,
            "reference": target,
            "voltage": np.array(voltage),
        }
        truncated = self._t >= self.task.episode_steps
        if self.plant.noisy:
            self._draw_noise()
            return self._observation(self.measured_state), float(reward), False, truncated, info
        return self._observation(x), float(reward), False, truncated, info
