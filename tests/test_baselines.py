"""The field's baselines and the braking variant, each pinned by hand-written cases:
PPO-Lagrangian (multiplier update, combined advantage, the update's objective, cost GAE,
training), reward shaping (the reward by value), and the terminal braking term (against
SciPy's solve_ivp of the same model, and its gradient where the H-step penalty is blind).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from physafe.config import ConfigError, builtin_config_path, load_config
from physafe.dynamics.model import f as model_f
from physafe.envs import BatchedAero2Env, make_task
from physafe.envs.task import exceedance_penalty, tracking_reward
from physafe.io import read_csv_rows
from physafe.ppo import (
    ActorCritic,
    LagrangeMultiplier,
    PPOHyperparameters,
    RolloutBuffer,
    combined_advantage,
    ppo_update,
)
from physafe.safety import BrakingLookahead, SafetyLookahead
from physafe.training import train

TASK = make_task()
DEG = math.radians(1.0)

# --------------------------------------------------------------------------- multiplier


def test_classic_lagrangian_is_projected_gradient_ascent():
    lm = LagrangeMultiplier(cost_limit=5.0, ki=0.1)
    # lambda <- max(0, lambda + 0.1 (J - 5)): +1, +1, -0.5, -0.5, -0.5, -0.5 (-> 0), stays 0
    values = [lm.update(j) for j in (15, 15, 0, 0, 0, 0, 0)]
    assert values == pytest.approx([1.0, 2.0, 1.5, 1.0, 0.5, 0.0, 0.0])
    assert lm.update(25) == pytest.approx(2.0)  # no debt carried below zero


def test_pid_lagrangian_by_hand():
    lm = LagrangeMultiplier(cost_limit=5.0, ki=0.1, kp=0.5, kd=0.2)
    # e = 10, 15, 5; I = 1, 2.5, 3; P = 5, 7.5, 2.5; D = 0, 0.2 * 5, 0 (cost fell)
    assert [lm.update(j) for j in (15, 20, 10)] == pytest.approx([6.0, 11.0, 5.5])
    clone = LagrangeMultiplier(5.0, 0.1, 0.5, 0.2)
    clone.load_state_dict(lm.state_dict())
    assert clone.update(12) == pytest.approx(lm.update(12))


@pytest.mark.parametrize("kwargs", [{"cost_limit": -1, "ki": 0.1}, {"cost_limit": 5, "ki": -0.1},
                                    {"cost_limit": 5, "ki": math.nan},
                                    {"cost_limit": 5, "ki": 0.1, "kd": math.inf}])
def test_multiplier_refuses_bad_gains(kwargs):
    with pytest.raises(ValueError, match="must be a finite number >= 0"):
        LagrangeMultiplier(**kwargs)
    with pytest.raises(ValueError, match="episode_cost"):
        LagrangeMultiplier(5, 0.1).update(math.nan)


# --------------------------------------------------------------------------- objective


def test_combined_advantage_by_value():
    r, c = torch.tensor([1.0, 3.0]), torch.tensor([2.0, 0.0])
    # without normalisation: (A_r - 3 A_c) / 4
    assert combined_advantage(r, c, 3.0, normalize=False).tolist() == pytest.approx(
        [-1.25, 0.75])
    # normalised: A_r -> [-1, 1] / sqrt(2) (std with ddof 1), A_c centred -> [1, -1]
    s = 1 / math.sqrt(2)
    assert combined_advantage(r, c, 1.0).tolist() == pytest.approx(
        [(-s - 1) / 2, (s + 1) / 2], abs=1e-6)
    assert combined_advantage(r, c, 0.0, normalize=False).tolist() == [1.0, 3.0]


def _two_sample_batch(policy, ratios, cost_adv=None):
    torch.manual_seed(3)
    obs, actions = torch.randn(2, 3), torch.randn(2, 1)
    with torch.no_grad():
        logprob = policy.distribution(obs).log_prob(actions).sum(-1)
    batch = {"obs": obs, "actions": actions,
             "logprobs": logprob - torch.log(torch.tensor(ratios)),
             "values": torch.zeros(2), "advantages": torch.tensor([1.0, -1.0]),
             "returns": torch.zeros(2)}
    if cost_adv is not None:
        batch.update({"cost_values": torch.zeros(2), "cost_advantages": torch.tensor(cost_adv),
                      "cost_returns": torch.tensor([0.5, -0.25])})
    return batch


def test_ppo_lagrangian_objective_by_hand():
    """ratios (1.1, 0.5), clip 0.2; A_r = (1, -1), A_c = (3, -3), lambda = 1, no
    normalisation: A = ((1 - 3) / 2, (-1 + 3) / 2) = (-1, 1);
    loss = mean(max(-A r, -A clip(r))) = (max(1.1, 1.1) + max(-0.5, -0.8)) / 2 = 0.3.
    Plain PPO on the same batch: (max(-1.1, -1.1) + max(0.5, 0.8)) / 2 = -0.15."""
    hp = PPOHyperparameters(num_minibatches=1, update_epochs=1, norm_adv=False)
    policy = ActorCritic(3, 1, (8,), cost_critic=True)
    batch = _two_sample_batch(policy, [1.1, 0.5], cost_adv=[3.0, -3.0])
    with torch.no_grad():
        vc = policy.cost_value(batch["obs"])
    expected_c_loss = 0.5 * float(((vc - batch["cost_returns"]) ** 2).mean())
    stats = ppo_update(policy, torch.optim.SGD(policy.parameters(), lr=0.0), batch, hp,
                       torch.Generator().manual_seed(0), cost_multiplier=1.0)
    assert stats["policy_gradient_loss"] == pytest.approx(0.3, rel=1e-5)
    assert stats["cost_value_loss"] == pytest.approx(expected_c_loss, rel=1e-5)
    plain = ActorCritic(3, 1, (8,))
    stats = ppo_update(plain, torch.optim.SGD(plain.parameters(), lr=0.0),
                       _two_sample_batch(plain, [1.1, 0.5]), hp, torch.Generator())
    assert stats["policy_gradient_loss"] == pytest.approx(-0.15, rel=1e-5)
    assert "cost_value_loss" not in stats


def test_cost_critic_learns_the_cost_returns_only_with_a_multiplier():
    hp = PPOHyperparameters(num_minibatches=1, update_epochs=20, norm_adv=False)
    policy = ActorCritic(3, 1, (8,), cost_critic=True)
    batch = _two_sample_batch(policy, [1.0, 1.0], cost_adv=[0.0, 0.0])

    def cost_value_loss():
        with torch.no_grad():
            err = policy.cost_value(batch["obs"]) - batch["cost_returns"]
        return 0.5 * float((err ** 2).mean())

    before = cost_value_loss()
    ppo_update(policy, torch.optim.Adam(policy.parameters(), lr=1e-2), batch, hp,
               torch.Generator(), cost_multiplier=0.0)  # lambda = 0: still fits V_c
    assert before > 1e-2 and cost_value_loss() < 0.1 * before
    plain = [p.detach().clone() for p in policy.cost_critic.parameters()]
    ppo_update(policy, torch.optim.Adam(policy.parameters(), lr=1e-2), batch, hp,
               torch.Generator())  # plain PPO never touches the cost critic
    assert all(torch.equal(a, b) for a, b in zip(plain, policy.cost_critic.parameters()))


def test_plain_policy_carries_no_cost_critic():
    torch.manual_seed(0)
    plain = ActorCritic(4, 2)
    torch.manual_seed(0)
    lag = ActorCritic(4, 2, cost_critic=True)
    assert not any(k.startswith("cost_critic") for k in plain.state_dict())
    for k, v in plain.state_dict().items():  # the same initialisation of the shared parts
        assert torch.equal(v, lag.state_dict()[k]), k
    with pytest.raises(RuntimeError, match="no cost critic"):
        plain.cost_value(torch.zeros(1, 4))
    assert RolloutBuffer(2, 3, 4, 2).cost_values is None


def test_cost_gae_is_the_reward_gae_on_costs():
    """compute_cost_advantages on (costs, V_c) equals compute_advantages on a buffer holding
    them as (rewards, V), with the truncation bootstrap added to the costs."""
    g = torch.Generator().manual_seed(1)
    t, n = 6, 3
    a, b = RolloutBuffer(t, n, 1, 1, cost_critic=True), RolloutBuffer(t, n, 1, 1)
    a.costs = torch.rand(t, n, generator=g).round()
    a.cost_bootstrap = torch.rand(t, n, generator=g) * (torch.rand(t, n, generator=g) > 0.7)
    a.cost_values = torch.rand(t, n, generator=g)
    starts = (torch.rand(t, n, generator=g) > 0.7).float()
    a.starts = b.starts = starts
    b.rewards, b.values = a.costs + a.cost_bootstrap, a.cost_values
    last, last_start = torch.rand(n, generator=g), torch.tensor([0.0, 1.0, 0.0])
    ca, cr = a.compute_cost_advantages(last, last_start, 0.9, 0.8)
    ra, rr = b.compute_advantages(last, last_start, 0.9, 0.8)
    assert torch.equal(ca, ra) and torch.equal(cr, rr)
    flat = a.flatten(torch.zeros(t, n), torch.zeros(t, n), ca, cr)
    assert torch.equal(flat["cost_advantages"], ca.reshape(-1))


# Each rollout of 10 steps over 1 s (10-step) episodes ends exactly one episode per env, so
# the measured mean episode cost of rollout k is J_k = 10 * cost_rate_k; with d = 0 and
# ki = 0.01 the multiplier after update u is 0.01 * sum_{k <= u} J_k. A 3 deg limit gives
# costs under the initial random policy.
LAG = ["ppo.num_envs=8", "ppo.num_steps=10", "ppo.num_minibatches=2", "ppo.update_epochs=1",
       "task.episode_seconds=1.0", "task.theta_max_deg=3", "lagrangian.enabled=true",
       "lagrangian.cost_limit=0", "lagrangian.ki=0.01", "total_steps=400", "compile=false",
       "checkpoint_every=2"]


def test_lagrangian_training_updates_the_multiplier_from_episode_costs(tmp_path):
    cfg = load_config(None, LAG)
    train(cfg, tmp_path / "full", progress=False)
    rows = read_csv_rows(tmp_path / "full" / "progress.csv")
    costs = np.array([float(r["cost_rate"]) * 10 for r in rows])
    assert costs.sum() > 0
    lam = np.array([float(r["lagrange_multiplier"]) for r in rows])
    np.testing.assert_allclose(lam, 0.01 * np.cumsum(costs), rtol=1e-5, atol=1e-9)
    assert all(math.isfinite(float(r["cost_value_loss"])) for r in rows)
    # and a resumed run continues the multiplier from its checkpoint, bit for bit
    train(cfg, tmp_path / "parts", progress=False, max_updates=3)
    train(cfg, tmp_path / "parts", progress=False)
    again = [float(r["lagrange_multiplier"]) for r in read_csv_rows(tmp_path / "parts"
                                                                    / "progress.csv")]
    assert again == lam.tolist()


# --------------------------------------------------------------------------- shaping


def test_reward_shaping_by_value():
    task = make_task(shaping_weight=2.0)
    theta, target, a2 = 0.6, 0.7, 0.25
    excess = 0.6 / math.radians(30) - 1  # 0.14592
    expected = -0.1 / math.radians(40) - 0.01 * 0.25 - 2.0 * excess
    assert tracking_reward(theta, target, a2, task) == pytest.approx(expected)
    for kind in (np.array, torch.tensor):
        got = tracking_reward(kind([theta, 0.1]), kind([target, 0.1]), kind([a2, 0.0]), task)
        assert [float(v) for v in got] == pytest.approx([expected, 0.0])
    assert tracking_reward(theta, target, a2, make_task()) == pytest.approx(
        expected + 2.0 * excess)  # the paper's reward has no safety term
    assert exceedance_penalty(-0.6, math.radians(30)) == pytest.approx(excess)
    assert float(exceedance_penalty(torch.tensor(0.3), math.radians(30))) == 0.0
    with pytest.raises(ValueError, match="shaping_weight = -1"):
        make_task(shaping_weight=-1)
    with pytest.raises(ConfigError, match=r"task\.shaping_weight = -1"):
        load_config(None, ["task.shaping_weight=-1"])


def test_shaped_env_reward_is_the_task_reward():
    env = BatchedAero2Env(4, make_task(shaping_weight=3.0, initial_state="random"), seed=2,
                          dtype=torch.float64)
    env.reset(seed=2)
    env._state[0] = torch.tensor([0.0, 0.55, -0.6, 0.4], dtype=torch.float64)  # theta row
    a = torch.full((4, 2), 0.5, dtype=torch.float64)
    _, reward, _, _, info = env.step(a)
    theta, target = info["physical_state"][:, 0], info["reference"]
    expected = (-(theta - target).abs() / env.task.target_max - 0.01 * 0.25
                - 3.0 * torch.relu(theta.abs() / env.task.theta_max - 1))
    torch.testing.assert_close(reward, expected)
    assert (theta.abs() > env.task.theta_max).any()  # the shaping term was live


# --------------------------------------------------------------------------- braking


def test_braking_trajectory_matches_solve_ivp():
    look = BrakingLookahead(TASK, 150.0, 3, brake_steps=8)
    x0 = np.array([[25 * DEG, 1.1, 300.0, 50.0], [-20 * DEG, -0.8, -100.0, 200.0]])
    theta = look.brake(torch.tensor(x0, dtype=torch.float64)).numpy()
    for i, x in enumerate(x0):
        sign = np.sign(x[0])
        u = np.array([-sign, sign]) * TASK.params.v_max  # full braking, back towards 0
        times = TASK.dt * np.arange(1, 9)
        sol = solve_ivp(lambda t, s, u=u: model_f(s, u), (0, times[-1]), x, t_eval=times,
                        rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(theta[i], sol.y[0], atol=2e-5)
    # T is the peak exceedance of that path
    expected = np.maximum(np.abs(theta) / TASK.theta_max - 1, 0).max(axis=1)
    term = look.terminal(torch.tensor(x0, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(term, expected)
    assert term[0] > 0  # 25 deg at 63 deg/s: braking cannot stop it inside 30 deg


def _fast_approach(n=16):
    """States inside the limit (10 deg) rushing out (57 deg/s), rotors pushing out."""
    x0 = torch.tensor([[10 * DEG, 1.0, 250.0, -50.0]], dtype=torch.float64).repeat(n, 1)
    window = torch.full((n, 3 + TASK.preview + 1), 10 * DEG, dtype=torch.float64)
    return {"physical_state": x0, "reference_window": window}


def test_braking_term_sees_what_the_short_lookahead_cannot():
    """From 10 deg at 57 deg/s (rotors pushing out) a near-zero-action policy stays inside
    for the 3 lookahead steps (16, 22, 27 deg): the paper's H = 3 loss is exactly 0. Full
    braking from there still peaks near 45 deg: the variant's loss is positive and its
    gradient reaches the policy."""
    torch.manual_seed(0)
    policy = ActorCritic(TASK.obs_dim, 2).double()  # initial policy: actions near 0
    batch = _fast_approach()
    base = SafetyLookahead(TASK, 150.0, 3, action_mode="mean")
    variant = BrakingLookahead(TASK, 150.0, 3, action_mode="mean", brake_steps=8)
    base_loss, base_stats = base(policy, batch)
    assert base_stats["predicted_violation_rate"] == 0.0 and float(base_loss.detach()) == 0.0
    loss, stats = variant(policy, batch)
    assert stats["braking_violation_rate"] == 1.0 and float(loss.detach()) > 0
    loss.backward()
    grad = policy.actor[-1].bias.grad
    assert grad is not None and bool(torch.isfinite(grad).all()) and grad.abs().sum() > 0


def plain_screen(x):
    return SafetyLookahead(TASK, 150.0, 3).screen(x)


def test_braking_config_builds_the_variant():
    from physafe.training import build_safety

    env = BatchedAero2Env(2, TASK)
    cfg = load_config(builtin_config_path("balanced_braking"), ["compile=false"])
    assert cfg.safety.terminal == "braking" and cfg.safety.brake_steps == 8
    look = build_safety(cfg, env)
    assert isinstance(look, BrakingLookahead) and look.brake_steps == 8
    assert look.lam == 150.0 and look.horizon == 3
    x = torch.zeros(5, 4)  # at rest: the H-step screen would skip them, the variant must not
    assert look.screen(x).all() and not plain_screen(x).any()
    plain = build_safety(load_config(builtin_config_path("balanced"), ["compile=false"]), env)
    assert type(plain) is SafetyLookahead
    with pytest.raises(ConfigError, match="safety.terminal = 'brake'"):
        load_config(None, ["safety.terminal=brake"])
    with pytest.raises(ValueError, match="brake_steps = 0"):
        BrakingLookahead(TASK, 1.0, 3, brake_steps=0)


def test_baseline_configs_differ_from_naive_only_where_they_say():
    naive = load_config(builtin_config_path("naive"))
    lag = load_config(builtin_config_path("ppo_lagrangian"))
    shaping = load_config(builtin_config_path("reward_shaping"))
    assert lag.lagrangian.enabled and lag.lagrangian.cost_limit == 5.0
    assert lag.ppo == naive.ppo and lag.task == naive.task and lag.safety == naive.safety
    assert shaping.task.shaping_weight == 2.0 and shaping.ppo == naive.ppo
    assert shaping.safety == naive.safety and not shaping.lagrangian.enabled
