"""collect_rollout (through RolloutSampler) fills the buffer bit for bit as the module API does.

``reference_rollout`` is the rollout as train.py wrote it before the sampler: the policy's
``distribution`` (a ``torch.distributions.Normal``), ``.sample()``, ``.log_prob(a).sum(-1)``
and ``value``/``cost_value``, one buffer write per field and step. Every buffer field, the
episode lists, the returned obs/start and the global RNG state must be equal (torch.equal),
including truncations (short episodes), normalised observations, a shield and a cost critic.
"""

from __future__ import annotations

import math

import pytest
import torch

from physafe.envs import BatchedAero2Env, make_task
from physafe.ppo import ActorCritic, RolloutBuffer
from physafe.ppo.sampler import RolloutSampler
from physafe.training import collect_rollout


def reference_rollout(env, policy, buffer, obs, start, gamma, window_length=None,
                      returns=None, costs=None, shield=None, shield_counts=None,
                      store_executed=True):
    """The pre-sampler collect_rollout (the definition the fast one must reproduce)."""
    for t in range(buffer.num_steps):
        buffer.obs[t] = obs
        buffer.starts[t] = start
        if window_length is not None:
            buffer.extras["physical_state"][t] = env.physical_state
            buffer.extras["reference_window"][t] = env.reference_windows(window_length)
        with_costs = buffer.cost_values is not None
        with torch.no_grad():
            dist = policy.distribution(obs)
            action = dist.sample()
            executed = action
            if shield is not None:
                executed, changed, _ = shield.filter_batch(env.physical_state, action)
                shield_counts["interventions"] += int(changed.sum())
                if store_executed:
                    action = executed
            buffer.logprobs[t] = dist.log_prob(action).sum(-1)
            buffer.values[t] = policy.value(obs)
            if with_costs:
                buffer.cost_values[t] = policy.cost_value(obs)
        buffer.actions[t] = action
        obs, reward, terminated, truncated, info = env.step(executed)
        done = terminated | truncated
        bootstrap = truncated & ~terminated
        if with_costs:
            buffer.cost_bootstrap[t] = 0.0
        if bool(bootstrap.any()):
            with torch.no_grad():
                final_value = policy.value(info["final_obs"])
                if with_costs:
                    buffer.cost_bootstrap[t] = (gamma * policy.cost_value(info["final_obs"])
                                                * bootstrap.to(reward.dtype))
            reward = reward + gamma * final_value * bootstrap.to(reward.dtype)
        buffer.rewards[t] = reward
        buffer.costs[t] = info["cost"]
        if bool(done.any()):
            if returns is not None:
                returns.extend(info["episode_return"][done].tolist())
            if costs is not None:
                costs.extend(info["episode_cost"][done].tolist())
        start = done.to(torch.float32)
    return obs, start


def buffer_fields(buf: RolloutBuffer) -> dict:
    names = ["obs", "actions", "logprobs", "rewards", "starts", "values", "costs",
             "cost_values", "cost_bootstrap"]
    out = {n: getattr(buf, n) for n in names if getattr(buf, n) is not None}
    out.update({f"extras.{k}": v for k, v in buf.extras.items()})
    return out


def make_case(num_envs=6, num_steps=40, normalize=True, cost_critic=False, window=7,
              activation="tanh", seed=3, **task_options):
    """Env with 0.5 s episodes (truncations inside the rollout), a policy with non-trivial
    observation statistics and std, and a buffer; garbage in the buffer beforehand.
    ``task_options``: further options of the task."""
    task = make_task(episode_seconds=0.5, initial_state="random", **task_options)
    env = BatchedAero2Env(num_envs, task, seed=seed)
    torch.manual_seed(seed)
    policy = ActorCritic(task.obs_dim, 2, (16, 8), activation, init_log_std=0.3,
                         normalize_obs=normalize, cost_critic=cost_critic)
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([0.4, -0.7]))
        for p in policy.parameters():  # larger weights: saturating tanh, non-tiny values
            p.mul_(3.0) if p.dim() == 2 else p.add_(0.1)
    # some features with a small spread (normalised |z| beyond the clip of 10), some wide
    spread = torch.tensor([0.02, 2.0]).repeat(task.obs_dim)[:task.obs_dim]
    policy.obs_norm.update(torch.randn(50, task.obs_dim) * spread + 0.5)
    extras = {"physical_state": (4,), "reference_window": (window,)} if window else None
    buf = RolloutBuffer(num_steps, num_envs, task.obs_dim, 2, extras, cost_critic=cost_critic)
    for v in buffer_fields(buf).values():
        v.fill_(123.0)  # stale values from a previous rollout must all be overwritten
    return env, policy, buf


def run_both(case_kwargs, gamma=0.97, shield_factory=None, **kwargs):
    """(reference, fast): each a dict of buffer fields, lists, obs/start and RNG state."""
    results = []
    for fn in (reference_rollout, collect_rollout):
        env, policy, buf = make_case(**case_kwargs)
        shield = shield_factory(env) if shield_factory else None
        counts = {"interventions": 0}
        obs, start = env.reset(seed=11), torch.ones(env.num_envs)
        torch.manual_seed(5)
        returns, costs = [], []
        window = buf.extras["reference_window"].shape[-1] if buf.extras else None
        for _ in range(2):  # a second rollout continues from the returned obs/start
            obs, start = fn(env, policy, buf, obs, start, gamma, window, returns, costs,
                            shield, counts, **kwargs)
        results.append({**{k: v.clone() for k, v in buffer_fields(buf).items()},
                        "obs_out": obs, "start_out": start, "returns": returns,
                        "costs_list": costs, "interventions": counts["interventions"],
                        "rng": torch.get_rng_state()})
    return results


def assert_identical(ref: dict, new: dict) -> None:
    assert ref.keys() == new.keys()
    for k in ref:
        if isinstance(ref[k], torch.Tensor):
            assert ref[k].dtype == new[k].dtype and torch.equal(ref[k], new[k]), k
        else:
            assert ref[k] == new[k], k


@pytest.mark.parametrize("case", [
    {},  # normalised observations, tanh, safety extras
    {"normalize": False, "activation": "relu", "window": None},
    {"cost_critic": True},  # PPO-Lagrangian: cost values and cost bootstrap
])
def test_rollout_is_bit_identical_to_the_distribution_path(case):
    ref, new = run_both(case)
    assert len(ref["returns"]) >= 6  # episodes ended inside the rollouts (bootstraps ran)
    assert not torch.equal(ref["values"], torch.full_like(ref["values"], 123.0))
    if "cost_bootstrap" in ref:
        assert (ref["cost_bootstrap"] != 0).any() and (ref["cost_bootstrap"] == 0).any()
    assert_identical(ref, new)


@pytest.mark.parametrize("store_executed", [True, False])
def test_rollout_with_a_shield_is_bit_identical(store_executed):
    from physafe.shield import SafetyFilter

    def shield(env):  # a tight limit, so that it intervenes
        return SafetyFilter(5.0, 1.0, None, 4, None, env.task.dt, env.task.substeps)

    ref, new = run_both({"num_envs": 4, "num_steps": 12}, shield_factory=shield,
                        store_executed=store_executed)
    assert ref["interventions"] > 0
    assert_identical(ref, new)


def test_sampler_against_closed_form():
    """log N(a; mu, sigma) by hand, and the sample's law: mean + sigma * (the standard
    normals torch.normal draws from the same generator state)."""
    torch.manual_seed(0)
    policy = ActorCritic(3, 2, (4,), init_log_std=0.0)
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([math.log(2.0), math.log(0.5)]))
    s = RolloutSampler(policy, 1)
    mean = torch.tensor([[0.25, -1.0]])
    a = torch.tensor([[1.25, -0.5]])
    # z = (1.25 - 0.25) / 2 = 0.5, (-0.5 + 1) / 0.5 = 1
    expected = (-0.5 * 0.25 - math.log(2.0)) + (-0.5 * 1.0 - math.log(0.5)) \
        - 2 * 0.5 * math.log(2 * math.pi)
    assert s.log_prob(a, mean).item() == pytest.approx(expected, abs=1e-6)
    gen_state = torch.get_rng_state()
    draw = s.sample(mean)
    torch.set_rng_state(gen_state)
    eps = torch.normal(torch.zeros(1, 2), torch.ones(1, 2))
    assert torch.allclose(draw, mean + eps * torch.tensor([2.0, 0.5]), rtol=0, atol=1e-6)


def reference_gae(buf, rewards, values, last_value, last_start, gamma, gae_lambda):
    """GAE step by step, as RolloutBuffer computed it before the vectorised deltas."""
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(last_value)
    for t in reversed(range(buf.num_steps)):
        if t == buf.num_steps - 1:
            next_nonterminal, next_value = 1.0 - last_start, last_value
        else:
            next_nonterminal, next_value = 1.0 - buf.starts[t + 1], values[t + 1]
        delta = rewards[t] + gamma * next_value * next_nonterminal - values[t]
        last = delta + gamma * gae_lambda * next_nonterminal * last
        adv[t] = last
    return adv, adv + values


def test_gae_is_bit_identical_to_the_step_by_step_recursion():
    torch.manual_seed(0)
    buf = RolloutBuffer(33, 16, 3, 2, cost_critic=True)
    for v in (buf.rewards, buf.values, buf.costs, buf.cost_values, buf.cost_bootstrap):
        v.normal_()
    buf.starts.bernoulli_(0.1)
    last_value, last_cost = torch.randn(16), torch.randn(16)
    last_start = torch.bernoulli(torch.full((16,), 0.5))
    for gamma, lam in [(0.99, 0.95), (0.9, 1.0), (0.97, 0.0)]:
        got = buf.compute_advantages(last_value, last_start, gamma, lam)
        want = reference_gae(buf, buf.rewards, buf.values, last_value, last_start, gamma, lam)
        assert all(map(torch.equal, got, want))
        got = buf.compute_cost_advantages(last_cost, last_start, gamma, lam)
        want = reference_gae(buf, buf.costs + buf.cost_bootstrap, buf.cost_values, last_cost,
                             last_start, gamma, lam)
        assert all(map(torch.equal, got, want))


def test_rollout_on_a_gymnasium_vector_env_is_bit_identical():
    """A Gymnasium env through GymVectorAdapter (Pendulum: one action dimension, 15-step
    episodes, so time limits and bootstraps fall inside the rollouts), no safety extras."""
    from physafe.ppo.vec import GymVectorAdapter

    results = []
    for fn in (reference_rollout, collect_rollout):
        env = GymVectorAdapter("Pendulum-v1", 3, max_episode_steps=15)
        torch.manual_seed(3)
        policy = ActorCritic(env.obs_dim, env.act_dim, (16, 8), init_log_std=0.3)
        buf = RolloutBuffer(20, env.num_envs, env.obs_dim, env.act_dim, None)
        for v in buffer_fields(buf).values():
            v.fill_(123.0)
        obs, start = env.reset(seed=11), torch.ones(env.num_envs)
        torch.manual_seed(5)
        returns, costs, counts = [], [], {"interventions": 0}
        for _ in range(2):
            obs, start = fn(env, policy, buf, obs, start, 0.97, None, returns, costs,
                            None, counts)
        env.close()
        results.append({**{k: v.clone() for k, v in buffer_fields(buf).items()},
                        "obs_out": obs, "start_out": start, "returns": returns,
                        "costs_list": costs, "rng": torch.get_rng_state()})
    ref, new = results
    assert env.act_dim == 1 and len(ref["returns"]) >= 6
    assert_identical(ref, new)
