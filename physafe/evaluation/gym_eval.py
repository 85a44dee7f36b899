"""Evaluation of a policy on the Gymnasium environment it was trained on (``env`` in its
config, e.g. ``Pendulum-v1``): the return over whole episodes; the Aero 2's tracking and
safety metrics do not apply there."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from physafe.evaluation.metrics import return_mean
from physafe.evaluation.rollout import EVAL_SEED_OFFSET

GYM_METRIC_NAMES = ("return_mean", "return_std", "episode_length_mean")


def evaluate_gym(policy, env_id: str, episodes: int = 10,
                 seed: int = EVAL_SEED_OFFSET) -> dict:
    """Run ``episodes`` episodes of ``env_id`` (the first reset seeded with ``seed``, the
    next ones continuing the env's RNG, as SB3's ``evaluate_policy`` on a seeded env) under
    ``policy`` (obs (obs_dim,) -> action; clipped to a Box action space's bounds, as in
    training) and return :data:`GYM_METRIC_NAMES`, ``episodes`` and ``reference`` (the id).
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes = {episodes!r}: must be an integer >= 1")
    env = gym.make(env_id)
    space = env.action_space
    returns, lengths = [], []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed if k == 0 else None)
            total, steps, done = 0.0, 0, False
            while not done:
                action = np.asarray(policy(np.asarray(obs, dtype=np.float32).reshape(-1)))
                if isinstance(space, gym.spaces.Box):
                    action = np.clip(action.reshape(space.shape), space.low, space.high)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                steps += 1
                done = terminated or truncated
            returns.append(total)
            lengths.append(steps)
    finally:
        env.close()
    return {"return_mean": return_mean(returns), "return_std": float(np.std(returns)),
            "episode_length_mean": float(np.mean(lengths)), "episodes": episodes,
            "reference": env_id}


def is_gym_run(cfg) -> bool:
    """A run trained on a Gymnasium id other than physafe's own Aero 2."""
    from physafe.envs import ENV_ID

    return cfg is not None and cfg.env is not None and cfg.env != ENV_ID


__all__ = ["evaluate_gym", "is_gym_run", "GYM_METRIC_NAMES"]
