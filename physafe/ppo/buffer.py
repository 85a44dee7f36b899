"""Rollout storage and generalised advantage estimation."""

from __future__ import annotations

import numpy as np
import torch


class RolloutBuffer:
    """Fixed-size storage of (T, N, ...) tensors for one rollout.

    Besides the usual PPO fields it keeps any ``extras`` (for example the privileged
    physical state and the reference window ahead of each sample, for the safety loss).
    With ``cost_critic`` it also keeps the cost values V_c and the truncation bootstrap of
    the cost (PPO-Lagrangian); ``costs`` itself always holds the raw per-step costs.
    """

    def __init__(self, num_steps: int, num_envs: int, obs_dim: int, act_dim: int,
                 extras: dict[str, tuple[int, ...]] | None = None,
                 dtype: torch.dtype = torch.float32, cost_critic: bool = False,
                 device: str | torch.device = "cpu"):
        t, n = num_steps, num_envs
        zeros = lambda *shape: torch.zeros(*shape, dtype=dtype, device=device)  # noqa: E731
        self.num_steps, self.num_envs = t, n
        self.obs = zeros(t, n, obs_dim)
        self.actions = zeros(t, n, act_dim)
        self.logprobs = zeros(t, n)
        self.rewards = zeros(t, n)
        self.starts = zeros(t, n)  # 1 where obs[t] begins an episode
        self.values = zeros(t, n)
        self.costs = zeros(t, n)
        # PPO-Lagrangian only: V_c(obs[t]) and gamma * V_c(final obs) at truncations
        self.cost_values = zeros(t, n) if cost_critic else None
        self.cost_bootstrap = zeros(t, n) if cost_critic else None
        self.extras = {k: zeros(t, n, *shape) for k, shape in (extras or {}).items()}

    def compute_advantages(self, last_value: torch.Tensor, last_start: torch.Tensor,
                           gamma: float, gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
        """GAE(gamma, lambda); returns (advantages, returns), each (T, N).

        Truncated episodes are bootstrapped by the caller, who adds gamma * V(final_obs)
        to the last reward of the episode; an episode boundary cuts the recursion.
        """
        return self._gae(self.rewards, self.values, last_value, last_start, gamma, gae_lambda)

    def compute_cost_advantages(self, last_cost_value: torch.Tensor, last_start: torch.Tensor,
                                gamma: float, gae_lambda: float
                                ) -> tuple[torch.Tensor, torch.Tensor]:
        """The same GAE on the costs (plus their truncation bootstrap) and V_c; (T, N) each."""
        if self.cost_values is None:
            raise RuntimeError("this RolloutBuffer keeps no cost values (cost_critic=False)")
        return self._gae(self.costs + self.cost_bootstrap, self.cost_values, last_cost_value,
                         last_start, gamma, gae_lambda)

    def _gae(self, rewards, values, last_value, last_start, gamma, gae_lambda):
        # delta_t and the recursion's coefficient for all t at once (elementwise, so the
        # same numbers as step by step); only a_t = delta_t + c_t * a_{t+1} is sequential
        next_nonterminal = 1.0 - torch.cat((self.starts[1:], last_start[None]))
        next_value = torch.cat((values[1:], last_value[None]))
        delta = rewards + gamma * next_value * next_nonterminal - values
        coef = gamma * gae_lambda * next_nonterminal
        if delta.device.type == "cpu":
            # the same float32 multiply and add per step on NumPy rows: IEEE-rounded like
            # torch's (bit for bit, tested) at ~1 us per operation instead of ~5 (2,048
            # steps of one env: ~0.1 s -> ~0.02 s per rollout)
            d, c = delta.numpy(), coef.numpy()
            out = np.zeros_like(d)
            last = np.zeros_like(d[0])
            for t in reversed(range(self.num_steps)):
                last = d[t] + c[t] * last
                out[t] = last
            adv = torch.from_numpy(out)
        else:
            adv = torch.zeros_like(rewards)
            last = torch.zeros_like(last_value)
            for t in reversed(range(self.num_steps)):
                last = delta[t] + coef[t] * last
                adv[t] = last
        return adv, adv + values

    def fields(self, advantages: torch.Tensor, returns: torch.Tensor,
               cost_advantages: torch.Tensor | None = None,
               cost_returns: torch.Tensor | None = None) -> dict:
        """The rollout's update inputs as a dict of (T, N, ...) tensors (with the cost
        fields if given): obs, actions, logprobs, values, advantages, returns, extras."""
        batch = {"obs": self.obs, "actions": self.actions, "logprobs": self.logprobs,
                 "values": self.values, "advantages": advantages, "returns": returns}
        batch.update(self.extras)
        if cost_advantages is not None:
            batch.update({"cost_values": self.cost_values, "cost_advantages": cost_advantages,
                          "cost_returns": cost_returns})
        return batch

    def flatten(self, advantages: torch.Tensor, returns: torch.Tensor,
                cost_advantages: torch.Tensor | None = None,
                cost_returns: torch.Tensor | None = None) -> dict:
        """The rollout as a dict of (T * N, ...) tensors (with the cost fields if given)."""
        return {k: x.reshape(self.num_steps * self.num_envs, *x.shape[2:]) for k, x in
                self.fields(advantages, returns, cost_advantages, cost_returns).items()}
