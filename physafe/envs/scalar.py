"""One environment of a :class:`BatchedAero2Env` stepped in Python floats: the N = 1 rollout.

With one environment (the paper's setup: SB3's PPO defaults) a step of the batched env is
~20 tensor operations for 4 numbers, and their dispatch, not the arithmetic, is the cost:
the compiled graph call alone takes about twice the whole step of the Gymnasium env
(``bench/results/env.md``). :class:`ScalarStepper` runs the same step on Python floats,
as :class:`~physafe.envs.aero2.Aero2TrackingEnv` does: the one integrator
(:func:`~physafe.dynamics.model.rk4_components` with ``SCALAR_OPS``) and the task's own
:func:`~physafe.envs.task.observe`, :func:`~physafe.envs.task.tracking_reward` and
:func:`~physafe.envs.task.safety_cost`.

The batched env stays the owner of the state and of the random generators: the stepper
reads its state once (:meth:`ScalarStepper.__init__`), writes it back (:meth:`sync`)
before the env resets an episode (the env's own auto-reset, from its own generator) and at
the end. Arithmetic is float64 (the Gymnasium env's), where the batched env computes in
its dtype (float32 for training): the numbers equal ``BatchedAero2Env(dtype=float64)``'s
up to float64 rounding and the float32 env's up to float32 rounding
(``tests/test_rollout_fast.py`` states and checks both tolerances); the state written back
is rounded to the env's dtype.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from physafe.dynamics.model import SCALAR_OPS, rk4_components
from physafe.envs.aero2 import raise_non_finite
from physafe.envs.batched import BatchedAero2Env
from physafe.envs.task import observe, safety_cost, tracking_reward


def scalar_supported(env) -> bool:
    """Whether :class:`ScalarStepper` covers ``env``: a :class:`BatchedAero2Env` of one
    environment whose plant has no observation noise and no actuation delay."""
    return (isinstance(env, BatchedAero2Env) and env.num_envs == 1
            and not env.plant.noisy and env.plant.delay_steps == 0)


class ScalarStepper:
    """Steps environment 0 of ``env`` (one env, no noise, no delay) in Python floats.

    State: :attr:`x` (theta, theta_dot, omega0, omega1) SI floats, :attr:`t` steps since
    reset, :attr:`ret` / :attr:`cost` the episode's running sums.
    """

    def __init__(self, env: BatchedAero2Env):
        if not scalar_supported(env):
            raise ValueError("ScalarStepper: needs a BatchedAero2Env with num_envs = 1 and "
                             "a plant without observation noise or delay")
        self.env, self.task, self.params = env, env.task, env.params
        self._scale = env.task.obs_scale()  # float64, as the Gymnasium env applies it
        self._v_max = env.params.v_max
        self.load()

    def load(self) -> None:
        """Read the env's state (after a reset, or at the start of a rollout)."""
        env = self.env
        self.x = tuple(env._state[:, 0].double().tolist())
        self.t = int(env._t[0])
        self.ref = env._ref[0].double().numpy().copy()  # targets, rad (env's dtype values)
        self.ret, self.cost = float(env._return[0]), float(env._cost[0])

    def sync(self) -> None:
        """Write the state back into the env (rounded to its dtype)."""
        env = self.env
        like = dict(dtype=env.dtype, device=env.device)
        env._state = torch.tensor(self.x, **like)[:, None]
        env._t = torch.tensor([self.t], dtype=torch.int64, device=env.device)
        env._return = torch.tensor([self.ret], **like)
        env._cost = torch.tensor([self.cost], **like)

    def observation(self) -> np.ndarray:
        """(obs_dim,) float32: ``observe`` of the state and targets r_t .. r_{t+preview}."""
        window = self.ref[self.t:self.t + self.task.preview + 1]
        return observe(np.array(self.x), window, self._scale).astype(np.float32)

    def window(self, length: int) -> np.ndarray:
        """(length,) targets r_t .. r_{t+length-1} (the last target held), as
        ``BatchedAero2Env.reference_windows``."""
        idx = np.minimum(np.arange(self.t, self.t + length), len(self.ref) - 1)
        return self.ref[idx]

    def step(self, a0: float, a1: float) -> tuple[np.ndarray, float, float, bool]:
        """One control step with commands (a0, a1) (clipped to [-1, 1]); returns
        (observation (obs_dim,) float32, reward, cost, truncated). A non-finite command is
        refused (ValueError) before anything changes."""
        if not (math.isfinite(a0) and math.isfinite(a1)):
            raise_non_finite([a0, a1])
        a0, a1 = min(max(a0, -1.0), 1.0), min(max(a1, -1.0), 1.0)
        v = self._v_max
        self.x = rk4_components(self.x, (v * a0, v * a1), self.params, self.task.dt,
                                self.task.substeps, SCALAR_OPS)
        self.t += 1
        theta = self.x[0]
        reward = tracking_reward(theta, float(self.ref[self.t]), 0.5 * (a0 * a0 + a1 * a1),
                                 self.task)
        cost = safety_cost(theta, self.task)
        self.ret += reward
        self.cost += cost
        return self.observation(), reward, cost, self.t >= self.task.episode_steps

    def reset(self) -> None:
        """A new episode from the env's own generator (its auto-reset of environment 0)."""
        self.sync()
        self.env._reset_envs(torch.zeros(1, dtype=torch.int64, device=self.env.device))
        self.load()
