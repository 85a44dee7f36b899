"""PPO core: GAE against an independent reference, explained variance, and the lambda = 0
identity (the safety lookahead with lambda = 0 leaves the PPO update bit-for-bit unchanged).
"""

from __future__ import annotations

import copy
import math
import random

import numpy as np
import pytest
import torch

from physafe.envs import BatchedAero2Env, make_task
from physafe.ppo import (
    ActorCritic,
    NonFiniteLossError,
    PPOHyperparameters,
    RolloutBuffer,
    ppo_update,
)
from physafe.ppo.ppo import explained_variance
from physafe.safety import SafetyLookahead
from physafe.training import collect_rollout

# --------------------------------------------------------------------------- GAE


def reference_gae(rewards, values, starts, last_value, last_start, gamma, lam):
    """GAE written independently of the buffer: per environment, cut the rollout into
    episode segments and sum the discounted TD errors of each segment explicitly,
    A_t = sum_k (gamma lam)^k delta_{t+k}, with V(next) = 0 at an episode's end and
    V(last obs) bootstrapping only the segment that runs into the end of the rollout.

    All arguments are nested Python lists ([t][n]); returns (advantages, returns) lists.
    """
    steps, envs = len(rewards), len(rewards[0])
    adv = [[0.0] * envs for _ in range(steps)]
    for n in range(envs):
        # segment boundaries: a segment starts at 0 and at every t with starts[t][n] == 1
        bounds = [0] + [t for t in range(1, steps) if starts[t][n] == 1.0] + [steps]
        for s0, s1 in zip(bounds[:-1], bounds[1:]):
            runs_to_end = s1 == steps
            deltas = []
            for t in range(s0, s1):
                if t + 1 < s1:
                    next_v = values[t + 1][n]
                elif runs_to_end and last_start[n] == 0.0:
                    next_v = last_value[n]  # the episode continues past the rollout
                else:
                    next_v = 0.0  # the episode ended with this step
                deltas.append(rewards[t][n] + gamma * next_v - values[t][n])
            for i in range(len(deltas)):
                adv[s0 + i][n] = sum((gamma * lam) ** k * d
                                     for k, d in enumerate(deltas[i:]))
    rets = [[adv[t][n] + values[t][n] for n in range(envs)] for t in range(steps)]
    return adv, rets


def _random_buffer(rng: random.Random, steps: int, envs: int) -> tuple[RolloutBuffer, list]:
    buf = RolloutBuffer(steps, envs, obs_dim=3, act_dim=2, dtype=torch.float64)
    rewards = [[rng.gauss(0, 1) for _ in range(envs)] for _ in range(steps)]
    values = [[rng.gauss(0, 1) for _ in range(envs)] for _ in range(steps)]
    starts = [[1.0 if rng.random() < 0.2 else 0.0 for _ in range(envs)] for _ in range(steps)]
    buf.rewards[:] = torch.tensor(rewards, dtype=torch.float64)
    buf.values[:] = torch.tensor(values, dtype=torch.float64)
    buf.starts[:] = torch.tensor(starts, dtype=torch.float64)
    return buf, [rewards, values, starts]


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 0.0), (0.97, 1.0), (1.0, 0.5)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_matches_independent_reference(seed, gamma, lam):
    rng = random.Random(seed)
    steps, envs = 17, 5
    buf, (rewards, values, starts) = _random_buffer(rng, steps, envs)
    last_value = [rng.gauss(0, 1) for _ in range(envs)]
    last_start = [1.0 if rng.random() < 0.5 else 0.0 for _ in range(envs)]
    adv, rets = buf.compute_advantages(torch.tensor(last_value, dtype=torch.float64),
                                       torch.tensor(last_start, dtype=torch.float64),
                                       gamma, lam)
    ref_adv, ref_ret = reference_gae(rewards, values, starts, last_value, last_start,
                                     gamma, lam)
    np.testing.assert_allclose(adv.numpy(), np.array(ref_adv), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rets.numpy(), np.array(ref_ret), rtol=1e-12, atol=1e-12)


def test_gae_hand_computed_case():
    """One env, T = 3, an episode boundary before t = 2: worked out by hand."""
    buf = RolloutBuffer(3, 1, obs_dim=1, act_dim=1, dtype=torch.float64)
    buf.rewards[:, 0] = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    buf.values[:, 0] = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    buf.starts[:, 0] = torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)
    g, lam = 0.5, 0.5
    adv, ret = buf.compute_advantages(torch.tensor([4.0], dtype=torch.float64),
                                      torch.tensor([0.0], dtype=torch.float64), g, lam)
    d2 = 3.0 + g * 4.0 - 2.0  # bootstrapped from last_value
    d1 = 2.0 + 0.0 - 1.0  # episode ended at t = 1
    d0 = 1.0 + g * 1.0 - 0.5
    expected = [d0 + g * lam * d1, d1, d2]
    np.testing.assert_allclose(adv[:, 0].numpy(), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ret[:, 0].numpy(), np.array(expected) + [0.5, 1.0, 2.0])


def test_explained_variance_known_values():
    y = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(y, y) == pytest.approx(1.0)
    assert explained_variance(y + 7.0, y) == pytest.approx(1.0)  # offset is not variance
    assert explained_variance(torch.full_like(y, 2.5), y) == pytest.approx(0.0)
    # residual [0, 0, 0, -1]: Var = 0.25 (unbiased), Var[y] = 5/3 -> 1 - 0.15
    assert explained_variance(torch.tensor([1.0, 2.0, 3.0, 5.0]), y) == pytest.approx(0.85)
    assert explained_variance(-y, y) == pytest.approx(1 - 4.0)
    assert math.isnan(explained_variance(y, torch.ones(4)))


# --------------------------------------------------------------------------- lambda = 0


def rollout_batch(num_envs=8, num_steps=24, horizon=3, seed=0, theta_push=True):
    """A PPO batch collected as train.py collects it (with the safety extras)."""
    torch.manual_seed(seed)
    task = make_task(episode_seconds=1.5)  # short episodes: boundaries inside the rollout
    env = BatchedAero2Env(num_envs, task, seed=seed)
    policy = ActorCritic(task.obs_dim, 2)
    window = horizon + task.preview + 1
    buf = RolloutBuffer(num_steps, num_envs, task.obs_dim, 2,
                        {"physical_state": (4,), "reference_window": (window,)})
    obs, start = env.reset(seed=seed), torch.ones(num_envs)
    obs, start = collect_rollout(env, policy, buf, obs, start, 0.99, window)
    with torch.no_grad():
        last_value = policy.value(obs)
    adv, ret = buf.compute_advantages(last_value, start, 0.99, 0.95)
    batch = buf.flatten(adv, ret)
    if theta_push:
        # half of the samples start near/past the limit, so that violations are predicted
        x = batch["physical_state"]
        sign = torch.where(torch.arange(x.shape[0]) % 2 == 0, 1.0, -1.0)
        x[::2, 0] = sign[::2] * math.radians(33.0)
        x[::2, 1] = sign[::2] * 0.8
    return task, policy, batch


def _run_update(task, policy, batch, aux_factory, seed=5):
    policy = copy.deepcopy(policy)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3, eps=1e-5)
    generator = torch.Generator().manual_seed(seed)
    hp = PPOHyperparameters(num_minibatches=4, update_epochs=3)
    stats = ppo_update(policy, optimizer, {k: v.clone() for k, v in batch.items()}, hp,
                       generator, aux_factory(task) if aux_factory else None)
    return policy, optimizer, stats


@pytest.mark.parametrize("action_mode", ["sample", "mean"])
def test_lambda_zero_is_exactly_plain_ppo(action_mode):
    task, policy, batch = rollout_batch()
    plain, plain_opt, plain_stats = _run_update(task, policy, batch, None)
    zero, zero_opt, zero_stats = _run_update(
        task, policy, batch, lambda t: SafetyLookahead(t, lam=0.0, action_mode=action_mode))
    for (name, a), (_, b) in zip(plain.state_dict().items(), zero.state_dict().items()):
        assert torch.equal(a, b), name
    for sa, sb in zip(plain_opt.state_dict()["state"].values(),
                      zero_opt.state_dict()["state"].values()):
        for k in sa:
            assert torch.equal(sa[k], sb[k]), k
    # the lambda = 0 lookahead still measures: violations were predicted and logged
    assert zero_stats["safety_loss"] > 0 and zero_stats["predicted_violation_rate"] > 0
    assert zero_stats["aux_actor_loss"] == 0.0
    for key in ("policy_gradient_loss", "value_loss", "entropy", "approx_kl"):
        assert zero_stats[key] == plain_stats[key], key

    # the comparison can fail: any lambda > 0 changes the parameters on this batch
    pos, _, _ = _run_update(task, policy, batch,
                            lambda t: SafetyLookahead(t, lam=150.0, action_mode=action_mode))
    assert not torch.equal(pos.actor[-1].weight, plain.actor[-1].weight)


def test_ppo_update_refuses_non_finite_loss_before_stepping():
    task, policy, batch = rollout_batch(num_steps=8, theta_push=False)
    batch["returns"][3] = float("nan")
    before = copy.deepcopy(policy.state_dict())
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    with pytest.raises(NonFiniteLossError, match="non-finite loss"):
        ppo_update(policy, optimizer, batch, PPOHyperparameters(num_minibatches=1,
                                                                update_epochs=1),
                   torch.Generator().manual_seed(0))
    for k, v in policy.state_dict().items():
        assert torch.equal(v, before[k]), k
