"""Closed-loop evaluation of anything that acts: trained policies and classical controllers.

A :class:`Controller` sees what a lab controller could see: the observation, the physical
state and the reference window ahead. Policies use only the observation. Every controller
runs through :func:`rollout` and :func:`physafe.evaluation.metrics.compute_metrics`, so all
rows of a table come from the same episodes and the same metric code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from physafe.envs import BatchedAero2Env
from physafe.envs.task import Aero2Task, make_task
from physafe.evaluation.metrics import compute_metrics

# Evaluation seeds start here; training seeds are small integers (0..999), so the
# random-step evaluation episodes never share a seed with any training run.
EVAL_SEED_OFFSET = 1_000_000


@runtime_checkable
class Controller(Protocol):
    """Maps a batch of situations to actions in [-1, 1]^2.

    act(obs (N, obs_dim), state (N, 4) SI, window (N, preview + 1) rad) -> (N, 2).
    """

    def reset(self, num_envs: int) -> None: ...

    def act(self, obs: torch.Tensor, state: torch.Tensor,
            window: torch.Tensor) -> torch.Tensor: ...


@dataclass
class Trajectories:
    """Recorded closed-loop episodes; per-step arrays are (episodes, T)."""

    time: np.ndarray  # (T,) s, time of each post-step sample
    theta: np.ndarray  # rad, after each step
    target: np.ndarray  # rad, raw target at that instant
    reward: np.ndarray
    cost: np.ndarray
    action: np.ndarray  # (episodes, T, 2) clipped commands
    theta_max: float
    dt: float
    state: np.ndarray | None = None  # (episodes, T, 4) SI physical state *before* each step
    reference: np.ndarray | None = None  # (episodes, L) the episodes' whole target arrays

    def metrics(self) -> dict[str, float]:
        return compute_metrics(self.theta, self.target, self.reward, self.theta_max, self.dt,
                               self.action)


def rollout(controller: Controller, task: Aero2Task | dict, episodes: int = 1,
            seed: int = EVAL_SEED_OFFSET) -> Trajectories:
    """Run ``episodes`` full episodes of ``task`` in parallel (float64) and record them."""
    task = make_task(task)
    env = BatchedAero2Env(episodes, task, dtype=torch.float64)
    obs = env.reset(seed=seed)
    controller.reset(episodes)
    steps = env.episode_steps
    theta, target, reward, cost, action, states = [], [], [], [], [], []
    reference = env.reference_windows(steps + task.preview + 1).numpy()
    for _ in range(steps):
        state = env.physical_state
        states.append(state)
        window = env.reference_windows(task.preview + 1)
        # a controller sees the sensors (noisy on a noisy plant), not the true state
        measured = env.measured_state if env.plant.noisy else state
        with torch.no_grad():
            a = controller.act(obs, measured, window).to(torch.float64)
        obs, r, _, _, info = env.step(a)
        theta.append(info["physical_state"][:, 0])
        target.append(info["reference"])
        reward.append(r)
        cost.append(info["cost"])
        action.append(a.clamp(-1, 1))

    def stack(xs):
        return torch.stack(xs, dim=1).numpy()

    return Trajectories(
        time=np.arange(1, steps + 1) * task.dt, theta=stack(theta), target=stack(target),
        reward=stack(reward), cost=stack(cost), action=stack(action),
        theta_max=task.theta_max, dt=task.dt, state=stack(states), reference=reference)


def evaluate(controller: Controller, task: Aero2Task | dict, *, reference: str = "profile",
             episodes: int = 10, seed: int = EVAL_SEED_OFFSET) -> tuple[dict, Trajectories]:
    """Metrics and trajectories of ``controller`` on ``reference`` episodes of ``task``.

    The profile is deterministic, so it is run once whatever ``episodes`` says.
    """
    task = make_task(task)
    seconds = None if reference == "profile" else task.episode_seconds
    task = make_task(task, reference=reference, episode_seconds=seconds)
    n = 1 if reference == "profile" else episodes
    traj = rollout(controller, task, n, seed)
    out = traj.metrics()
    out["episodes"] = n
    out["reference"] = reference
    return out, traj


__all__ = ["Controller", "Trajectories", "rollout", "evaluate", "EVAL_SEED_OFFSET"]
