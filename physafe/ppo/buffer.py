"""Rollout storage and generalised advantage estimation."""

from __future__ import annotations

import torch


class RolloutBuffer:
    """Fixed-size storage of (T, N, ...) tensors for one rollout.

    Besides the usual PPO fields it keeps any ``extras`` (for example the privileged
    physical state and the reference window ahead of each sample, for the safety loss).
    """

    def __init__(self, num_steps: int, num_envs: int, obs_dim: int, act_dim: int,
                 extras: dict[str, tuple[int, ...]] | None = None,
                 dtype: torch.dtype = torch.float32):
        t, n = num_steps, num_envs
        self.num_steps, self.num_envs = t, n
        self.obs = torch.zeros(t, n, obs_dim, dtype=dtype)
        self.actions = torch.zeros(t, n, act_dim, dtype=dtype)
        self.logprobs = torch.zeros(t, n, dtype=dtype)
        self.rewards = torch.zeros(t, n, dtype=dtype)
        self.starts = torch.zeros(t, n, dtype=dtype)  # 1 where obs[t] begins an episode
        self.values = torch.zeros(t, n, dtype=dtype)
        self.costs = torch.zeros(t, n, dtype=dtype)
        self.extras = {k: torch.zeros(t, n, *shape, dtype=dtype)
                       for k, shape in (extras or {}).items()}

    def compute_advantages(self, last_value: torch.Tensor, last_start: torch.Tensor,
                           gamma: float, gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
        """GAE(gamma, lambda); returns (advantages, returns), each (T, N).

        Truncated episodes are bootstrapped by the caller, who adds gamma * V(final_obs)
        to the last reward of the episode; an episode boundary cuts the recursion.
        """
        adv = torch.zeros_like(self.rewards)
        last = torch.zeros_like(last_value)
        for t in reversed(range(self.num_steps)):
            if t == self.num_steps - 1:
                next_nonterminal, next_value = 1.0 - last_start, last_value
            else:
                next_nonterminal, next_value = 1.0 - self.starts[t + 1], self.values[t + 1]
            delta = self.rewards[t] + gamma * next_value * next_nonterminal - self.values[t]
            last = delta + gamma * gae_lambda * next_nonterminal * last
            adv[t] = last
        return adv, adv + self.values

    def flatten(self, advantages: torch.Tensor, returns: torch.Tensor) -> dict:
        """The rollout as a dict of (T * N, ...) tensors."""
        def flat(x):
            return x.reshape(self.num_steps * self.num_envs, *x.shape[2:])

        batch = {"obs": flat(self.obs), "actions": flat(self.actions),
                 "logprobs": flat(self.logprobs), "values": flat(self.values),
                 "advantages": flat(advantages), "returns": flat(returns)}
        batch.update({k: flat(v) for k, v in self.extras.items()})
        return batch
