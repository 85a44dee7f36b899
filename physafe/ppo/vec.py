"""A torch view of any Gymnasium vector environment with Box spaces.

It offers the interface the trainer uses for every environment (the batched Aero 2 has
it natively): ``reset(seed) -> obs``, ``step(actions) -> (obs, reward, terminated,
truncated, info)`` with tensors, ``info["final_obs"]`` for ended episodes (same-step
autoreset) and ``info["episode_return"]`` / ``info["episode_cost"]``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch


class GymVectorAdapter:
    """``num_envs`` copies of Gymnasium env ``env_id`` (synchronous), as tensors.

    Actions outside the Box bounds are clipped before they reach the environment (the
    Gaussian policy is unbounded). ``info["cost"]`` is the env's own ``cost`` if it reports
    one (Safety-Gymnasium convention), else 0.
    """

    def __init__(self, env_id: str, num_envs: int, **env_kwargs):
        same_step = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        self.env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                                vector_kwargs=same_step, **env_kwargs)
        space, act = self.env.single_observation_space, self.env.single_action_space
        if not isinstance(space, gym.spaces.Box) or not isinstance(act, gym.spaces.Box):
            raise ValueError(f"env {env_id!r}: physafe's PPO needs Box observation and action "
                             f"spaces, got {type(space).__name__} and {type(act).__name__}")
        self.num_envs = num_envs
        self.obs_dim = int(np.prod(space.shape))
        self.act_dim = int(np.prod(act.shape))
        self._low = torch.as_tensor(act.low, dtype=torch.float32)
        self._high = torch.as_tensor(act.high, dtype=torch.float32)
        self._return = np.zeros(num_envs)
        self._cost = np.zeros(num_envs)

    def _obs(self, obs) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(self.num_envs, -1))

    def reset(self, seed: int | None = None) -> torch.Tensor:
        obs, _ = self.env.reset(seed=seed)
        self._return[:] = 0
        self._cost[:] = 0
        return self._obs(obs)

    def step(self, actions: torch.Tensor):
        a = torch.maximum(torch.minimum(actions.float(), self._high), self._low)
        obs, reward, terminated, truncated, infos = self.env.step(a.numpy())
        cost = np.asarray(infos.get("cost", np.zeros(self.num_envs)), dtype=np.float64)
        self._return += reward
        self._cost += cost
        done = np.logical_or(terminated, truncated)
        final = np.asarray(obs, dtype=np.float32).reshape(self.num_envs, -1).copy()
        if done.any() and "final_obs" in infos:
            for i in np.nonzero(done)[0]:
                final[i] = np.asarray(infos["final_obs"][i], dtype=np.float32).reshape(-1)
        info = {"cost": torch.as_tensor(cost, dtype=torch.float32),
                "final_obs": torch.as_tensor(final),
                "episode_return": torch.as_tensor(self._return.copy(), dtype=torch.float32),
                "episode_cost": torch.as_tensor(self._cost.copy(), dtype=torch.float32)}
        self._return[done] = 0
        self._cost[done] = 0
        return (self._obs(obs), torch.as_tensor(reward, dtype=torch.float32),
                torch.as_tensor(terminated), torch.as_tensor(truncated), info)

    def close(self) -> None:
        self.env.close()
