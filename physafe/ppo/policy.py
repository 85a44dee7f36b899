"""Gaussian actor-critic for continuous actions (separate actor and critic MLPs)."""

from __future__ import annotations

import math

import torch
from torch import nn

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}


def normalize_obs(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor,
                  clip: float) -> torch.Tensor:
    """(x - mean) / std clipped to +/- clip; x (..., dim), mean and std (dim,)."""
    return ((x - mean) / std).clamp(-clip, clip)


class RunningNorm(nn.Module):
    """Running mean/variance of observations (Chan et al. parallel update); a buffer, so it
    is saved with the policy. Disabled instances are the identity."""

    def __init__(self, dim: int, enabled: bool, clip: float = 10.0):
        super().__init__()
        self.enabled, self.clip = enabled, clip
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        if not self.enabled:
            return
        x = x.reshape(-1, x.shape[-1]).to(torch.float64)
        b_mean, b_var, b_n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, total = b_mean - self.mean, self.count + b_n
        self.mean += delta * b_n / total
        self.var.copy_((self.var * self.count + b_var * b_n
                        + delta.square() * self.count * b_n / total) / total)
        self.count.copy_(total)

    def operands(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) (dim,) in ``dtype``, as :meth:`forward` uses them (a caller that
        normalises many batches between updates may compute them once)."""
        return self.mean.to(dtype), torch.sqrt(self.var.to(dtype) + 1e-8)

    def normalize_with(self, x: torch.Tensor, mean: torch.Tensor,
                       std: torch.Tensor) -> torch.Tensor:
        """(x - mean) / std clipped to +/- clip, with :meth:`operands`; x (B, dim)."""
        return normalize_obs(x, mean, std, self.clip)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return x
        return self.normalize_with(x, *self.operands(x.dtype))


def _mlp(sizes: list[int], activation: str, out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        linear = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(linear.weight, out_gain if last else math.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """pi(a | o) = N(mu(o), diag(exp(log_std))^2) and V(o).

    obs: (B, obs_dim) raw observations (normalised inside when ``normalize_obs``).
    With ``cost_critic`` it also has V_c(o), the expected discounted cost (PPO-Lagrangian);
    without it (the default) the module and its state dict are those of plain PPO.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes=(64, 64),
                 activation: str = "tanh", init_log_std: float = -0.5,
                 normalize_obs: bool = False, cost_critic: bool = False):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation = {activation!r}: allowed {sorted(ACTIVATIONS)}")
        sizes = list(hidden_sizes)
        self.obs_norm = RunningNorm(obs_dim, normalize_obs)
        self.actor = _mlp([obs_dim, *sizes, act_dim], activation, 0.01)
        self.critic = _mlp([obs_dim, *sizes, 1], activation, 1.0)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self.cost_critic = _mlp([obs_dim, *sizes, 1], activation, 1.0) if cost_critic else None

    def actor_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean (B, act_dim) and std (act_dim,) of the action distribution."""
        return self.actor(self.obs_norm(obs)), self.log_std.exp()

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """No argument validation: a NaN mean must give a NaN loss, which the update
        reports as :class:`~physafe.ppo.ppo.NonFiniteLossError` (not a ValueError)."""
        mean, std = self.actor_params(obs)
        return torch.distributions.Normal(mean, std.expand_as(mean), validate_args=False)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """(B,) state values."""
        return self.critic(self.obs_norm(obs)).squeeze(-1)

    def cost_value(self, obs: torch.Tensor) -> torch.Tensor:
        """(B,) expected discounted cost V_c(o); only with ``cost_critic``."""
        if self.cost_critic is None:
            raise RuntimeError("this ActorCritic has no cost critic (cost_critic=False)")
        return self.cost_critic(self.obs_norm(obs)).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        mean, std = self.actor_params(obs)
        return mean if deterministic else mean + std * torch.randn_like(mean)
