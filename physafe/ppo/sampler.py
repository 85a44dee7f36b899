"""The rollout's view of an :class:`~physafe.ppo.policy.ActorCritic`: cheap, bit-identical.

A rollout step asks the policy for a sample, its log-probability and the value(s) of one
(N, obs_dim) batch of observations. Through the module API that is ~20 small torch calls plus
a ``torch.distributions.Normal`` per step, and the observation normalisation, the std and
its log are recomputed on every call although they are constant for the whole rollout.
:class:`RolloutSampler` hoists those constants (computed once, with the same operations on
tensors of the same shapes) and runs the MLPs as bare ``addmm`` + activation calls (what
``nn.Linear`` dispatches to for 2-D input). Every number it returns is bit for bit what
``policy.distribution(obs)`` / ``.sample()`` / ``.log_prob(a).sum(-1)`` / ``policy.value(obs)``
return (``tests/test_rollout.py`` checks whole rollouts against that path).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from physafe.ppo.policy import ActorCritic

# torch.distributions.Normal.log_prob's constant, written as it writes it
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


def _layers(mlp: nn.Sequential) -> list:
    """The MLP as a list of callables on a 2-D batch: Linear -> addmm with a hoisted W^T,
    Tanh/ReLU in place on the fresh output of the layer before (the same values)."""
    out: list = []
    after_linear = False  # in place only on a Linear's fresh output, never on the input
    for layer in mlp:
        if isinstance(layer, nn.Linear) and layer.bias is not None:
            # F.linear(x, W, b) is addmm(b, x, W^T) for 2-D x
            wt, bias = layer.weight.detach().t(), layer.bias.detach()
            out.append(lambda x, b=bias, wt=wt: torch.addmm(b, x, wt))
        elif type(layer) is nn.Tanh and after_linear:
            out.append(torch.tanh_)
        elif type(layer) is nn.ReLU and after_linear:
            out.append(torch.relu_)
        else:  # anything else runs as the module itself
            out.append(layer)
        after_linear = isinstance(layer, nn.Linear)
    return out


def _run(layers: list, x: torch.Tensor) -> torch.Tensor:
    for layer in layers:
        x = layer(x)
    return x


class RolloutSampler:
    """Acting with ``policy`` on batches of ``num_envs`` observations, under no_grad.

    Valid while the policy's parameters and observation statistics stay as they were at
    construction (one rollout: the update comes after it). Tensors: obs (N, obs_dim) raw,
    ``z`` the normalised obs (N, obs_dim), mean and actions (N, act_dim), log-probabilities
    and values (N,).
    """

    @torch.no_grad()
    def __init__(self, policy: ActorCritic, num_envs: int):
        self._obs_norm = policy.obs_norm
        self._norm: dict = {}  # dtype -> RunningNorm.forward's operands (mean, std)
        self._actor = _layers(policy.actor)
        self._critic = _layers(policy.critic)
        self._cost_critic = None if policy.cost_critic is None else _layers(policy.cost_critic)
        # Normal(mean, std.expand_as(mean)): its scale, and log_prob's 2 var and log(scale)
        act_dim = policy.log_std.shape[0]
        self.scale = policy.log_std.detach().exp().expand(num_envs, act_dim)
        if not bool((self.scale >= 0).all()):  # torch.normal's own check, once per rollout
            raise RuntimeError(f"normal expects all elements of std >= 0.0: std = "
                               f"{self.scale[0].tolist()}")
        self._two_var = 2 * self.scale ** 2
        self._log_scale = self.scale.log()

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        """``policy.obs_norm(obs)``."""
        norm = self._obs_norm
        if not norm.enabled:
            return obs
        if obs.dtype not in self._norm:
            with torch.no_grad():
                self._norm[obs.dtype] = norm.operands(obs.dtype)
        return norm.normalize_with(obs, *self._norm[obs.dtype])

    def mean(self, z: torch.Tensor) -> torch.Tensor:
        """The action mean of normalised observations ``z``."""
        return _run(self._actor, z)

    def sample(self, mean: torch.Tensor) -> torch.Tensor:
        """``Normal(mean, std).sample()``, i.e. ``torch.normal(mean, std)``: standard normals
        from the global generator, times std, plus mean (its std check is in __init__)."""
        return torch.empty_like(mean).normal_().mul_(self.scale).add_(mean)

    def log_prob(self, actions: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """``Normal(mean, std).log_prob(actions).sum(-1)`` (the same operations, in order).

        actions, mean: (..., N, act_dim); elementwise, so a whole rollout (T, N, act_dim)
        at once gives the numbers of T separate steps."""
        return (-((actions - mean) ** 2) / self._two_var - self._log_scale
                - _LOG_SQRT_2PI).sum(-1)

    def value(self, z: torch.Tensor) -> torch.Tensor:
        """``policy.value`` of normalised observations ``z``."""
        return _run(self._critic, z).squeeze(-1)

    def cost_value(self, z: torch.Tensor) -> torch.Tensor:
        """``policy.cost_value`` of normalised observations ``z`` (cost critic only)."""
        if self._cost_critic is None:
            raise RuntimeError("this ActorCritic has no cost critic (cost_critic=False)")
        return _run(self._cost_critic, z).squeeze(-1)
