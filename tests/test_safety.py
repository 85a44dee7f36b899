"""The physics-informed safety lookahead (the paper's L_Safety).

* its predicted trajectory is the environment's (batched float32 env, and the single
  float64 Gymnasium env), saturated actions included;
* its gradient is exactly zero when nothing is predicted to violate, and otherwise agrees
  with central finite differences (float64), and descending it lowers the violation;
* the one-sided straight-through clip lets gradient reach saturated actions when descent
  moves them back inside [-1, 1] (a plain clamp would block it) and blocks it otherwise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from physafe.envs import Aero2TrackingEnv, BatchedAero2Env, make_task
from physafe.ppo import ActorCritic
from physafe.safety import SafetyLookahead, clip_straight_through
from physafe.safety import lookahead as lookahead_mod

TASK = make_task()
DEG = math.radians(1.0)


def make_policy(dtype=torch.float64, scale=1.0, bias=None, seed=0):
    torch.manual_seed(seed)
    policy = ActorCritic(TASK.obs_dim, 2).to(dtype)
    with torch.no_grad():
        policy.actor[-1].weight.mul_(scale)
        if bias is not None:
            policy.actor[-1].bias.copy_(torch.as_tensor(bias, dtype=dtype))
    return policy


def actor_grads(policy):
    return [p.grad if p.grad is not None else torch.zeros_like(p)
            for p in policy.actor.parameters()]


# --------------------------------------------------------------------------- trajectory


@pytest.mark.parametrize("horizon", [3, 5])
def test_unroll_equals_batched_env(horizon):
    """From a mid-episode state, the lookahead with mean actions predicts exactly the
    states and observations the float32 environment produces with the same actions."""
    n = 16
    env = BatchedAero2Env(n, TASK, seed=11)
    env.reset(seed=11)
    g = torch.Generator().manual_seed(1)
    for _ in range(60):  # a non-trivial state: moving pitch, spinning rotors
        env.step(torch.rand(n, 2, generator=g) * 2 - 1)
    assert int(env.time_index.max()) + horizon < env.episode_steps
    # large last layer: about half the actions beyond [-1, 1] (the env clips them)
    policy = make_policy(torch.float32, scale=300.0)
    look = SafetyLookahead(TASK, lam=1.0, horizon=horizon, action_mode="mean")
    x0 = env.physical_state
    window = env.reference_windows(horizon + TASK.preview + 1)
    with torch.no_grad():
        states, observations = look.unroll(policy, x0, window)
    assert states.shape == (n, horizon, 4)
    assert observations.shape == (n, horizon, TASK.obs_dim)
    saturated = []
    for h in range(horizon):
        obs = env.observation()
        torch.testing.assert_close(observations[:, h], obs, rtol=1e-6, atol=1e-6)
        with torch.no_grad():
            action = policy.actor_params(obs)[0]
        saturated.append(action.abs() > 1)
        env.step(action)
        torch.testing.assert_close(states[:, h], env.physical_state, rtol=1e-5, atol=1e-5)
    saturated = torch.stack(saturated)
    assert saturated.any() and not saturated.all()
    assert states[..., 2:].abs().max() > 50  # the rotors really moved


def test_unroll_float64_equals_single_gym_env():
    """float64 lookahead against the scalar (Python float) Gymnasium environment."""
    horizon = 4
    x0 = np.array([math.radians(20.0), 0.4, 150.0, -80.0])
    targets = np.radians([25.0, 30.0, 35.0, 40.0, 40.0, 38.0, 36.0, 30.0, 20.0, 10.0, 0.0])
    env = Aero2TrackingEnv(reference=targets)
    obs, _ = env.reset(seed=0, options={"initial_state": x0})
    policy = make_policy(torch.float64, scale=200.0)
    look = SafetyLookahead(TASK, lam=1.0, horizon=horizon, action_mode="mean")
    window = torch.tensor(targets[:horizon + TASK.preview + 1])[None]
    with torch.no_grad():
        states, observations = look.unroll(policy, torch.tensor(x0)[None], window)
    assert states.dtype == torch.float64
    for h in range(horizon):
        np.testing.assert_allclose(observations[0, h].numpy(), obs, rtol=1e-6, atol=1e-6)
        with torch.no_grad():
            action = policy.actor_params(observations[:, h])[0][0].numpy()
        obs, *_ = env.step(action)
        np.testing.assert_allclose(states[0, h].numpy(), env.physical_state,
                                   rtol=1e-12, atol=1e-10)


def test_sample_mode_with_zero_noise_is_mean_mode_and_seeded():
    policy = make_policy(scale=50.0)
    x0 = torch.tensor([[0.3, 0.2, 10.0, -5.0], [-0.1, 0.0, 0.0, 0.0]], dtype=torch.float64)
    w = torch.full((2, 3 + TASK.preview + 1), 0.5, dtype=torch.float64)
    mean_look = SafetyLookahead(TASK, lam=1.0, action_mode="mean")
    sample_look = SafetyLookahead(TASK, lam=1.0, action_mode="sample", seed=3)
    with torch.no_grad():
        s_mean, _ = mean_look.unroll(policy, x0, w)
        s_zero, _ = sample_look.unroll(policy, x0, w, noise=torch.zeros(2, 3, 2))
        s_a, _ = SafetyLookahead(TASK, 1.0, action_mode="sample", seed=3).unroll(policy, x0, w)
        s_b, _ = SafetyLookahead(TASK, 1.0, action_mode="sample", seed=3).unroll(policy, x0, w)
        s_c, _ = SafetyLookahead(TASK, 1.0, action_mode="sample", seed=4).unroll(policy, x0, w)
    assert torch.equal(s_mean, s_zero)
    assert torch.equal(s_a, s_b) and not torch.equal(s_a, s_c)


# --------------------------------------------------------------------------- gradients


def _loss(look, policy, x0, w):
    loss, stats = look(policy, {"physical_state": x0, "reference_window": w})
    return loss, stats


@pytest.mark.parametrize("action_mode", ["mean", "sample"])
def test_gradient_exactly_zero_when_no_violation_predicted(action_mode):
    policy = make_policy(scale=5.0, bias=[0.3, -0.2])
    look = SafetyLookahead(TASK, lam=150.0, horizon=3, action_mode=action_mode)
    x0 = torch.zeros(6, 4, dtype=torch.float64)
    w = torch.zeros(6, 3 + TASK.preview + 1, dtype=torch.float64)
    loss, stats = _loss(look, policy, x0, w)
    states, _ = look.unroll(policy, x0, w)
    assert states[..., 0].abs().max() < TASK.theta_max  # all inside the limit ...
    assert states[..., 0].abs().max() > 0  # ... but the actions do move the plant
    loss.backward()
    assert loss.item() == 0.0 and stats["predicted_violation_rate"] == 0.0
    for grad in actor_grads(policy):
        assert torch.count_nonzero(grad) == 0
    if policy.log_std.grad is not None:
        assert torch.count_nonzero(policy.log_std.grad) == 0


def _violating_case(n=4):
    """Pitch below the 30 deg limit, moving out, targets at 40 deg: with the (small)
    policy actions, violations are predicted at some horizon steps; counter-thrust can
    avoid part of them."""
    x0 = torch.tensor([[24.0 * DEG, 0.5, 150.0, 50.0],
                       [-24.0 * DEG, -0.6, -90.0, 30.0],
                       [27.0 * DEG, 0.3, 0.0, 0.0],
                       [22.0 * DEG, 0.8, 200.0, -100.0]], dtype=torch.float64)[:n]
    w = torch.tensor([40.0, -40.0, 40.0, 40.0], dtype=torch.float64)[:n, None] * DEG
    return x0, w.expand(n, 3 + TASK.preview + 1).clone()


def test_gradient_matches_central_finite_differences():
    policy = make_policy(scale=30.0)  # actions of order 0.3, inside [-1, 1]
    look = SafetyLookahead(TASK, lam=2.0, horizon=3, action_mode="mean")
    x0, w = _violating_case()
    states, _ = look.unroll(policy, x0, w)
    means = [policy.actor_params(o)[0] for o in _.unbind(1)]
    assert max(m.abs().max() for m in means) < 1.0
    loss, stats = _loss(look, policy, x0, w)
    assert loss.item() > 0 and stats["predicted_violation_rate"] > 0
    loss.backward()
    analytic = actor_grads(policy)
    gen = torch.Generator().manual_seed(0)
    checked = 0
    for param, grad in zip(policy.actor.parameters(), analytic):
        flat = param.data.view(-1)
        picks = torch.randperm(flat.numel(), generator=gen)[:6]
        for i in picks.tolist():
            eps = 1e-6
            old = flat[i].item()
            with torch.no_grad():
                flat[i] = old + eps
                up = _loss(look, policy, x0, w)[0].item()
                flat[i] = old - eps
                down = _loss(look, policy, x0, w)[0].item()
                flat[i] = old
            fd = (up - down) / (2 * eps)
            g = grad.view(-1)[i].item()
            assert g == pytest.approx(fd, rel=1e-4, abs=1e-9), (param.shape, i)
            checked += 1
    assert checked == 6 * 5 + 2  # 6 entries of each weight and bias (the last bias has 2)
    assert all(torch.count_nonzero(g) > 0 for g in analytic)


def test_gradcheck_unroll_wrt_initial_state():
    policy = make_policy(scale=30.0)
    look = SafetyLookahead(TASK, lam=1.0, horizon=3, action_mode="mean")
    x0, w = _violating_case(3)

    def f(x):
        states, observations = look.unroll(policy, x, w)
        return states, observations, look.penalty(states[..., 0]).mean()

    assert torch.autograd.gradcheck(f, (x0.clone().requires_grad_(),), eps=1e-6,
                                    atol=1e-6, rtol=1e-4)


def test_descending_the_safety_gradient_lowers_the_predicted_violation():
    policy = make_policy(scale=30.0)
    look = SafetyLookahead(TASK, lam=1.0, horizon=3, action_mode="mean")
    x0, w = _violating_case()
    before, before_stats = _loss(look, policy, x0, w)
    before.backward()
    grads = actor_grads(policy)
    norm = torch.sqrt(sum(g.square().sum() for g in grads))
    assert norm > 0
    with torch.no_grad():  # a small step (norm 1e-3) along the negative gradient
        for p, g in zip(policy.actor.parameters(), grads):
            p -= 1e-3 * g / norm
    after, _ = _loss(look, policy, x0, w)
    assert after.item() < before.item()
    # and descent on L_Safety alone keeps lowering it (until the counter-thrust saturates)
    opt = torch.optim.Adam(policy.actor.parameters(), lr=1e-2)
    for _ in range(15):
        opt.zero_grad()
        loss, _ = _loss(look, policy, x0, w)
        loss.backward()
        opt.step()
    final, stats = _loss(look, policy, x0, w)
    assert final.item() < 0.6 * before.item()
    assert stats["predicted_violation_rate"] < before_stats["predicted_violation_rate"]


# --------------------------------------------------------------------------- saturation


def test_clip_straight_through_forward_and_backward():
    a = torch.tensor([-3.0, -3.0, -0.5, 0.5, 3.0, 3.0], requires_grad=True)
    out = clip_straight_through(a)
    assert torch.equal(out, a.detach().clamp(-1, 1))
    # descent moves a by -grad: grad > 0 at a = +3 (inward) passes, grad < 0 there is cut
    grad = torch.tensor([1.0, -1.0, 2.0, -2.0, 1.0, -1.0])
    out.backward(grad)
    assert torch.equal(a.grad, torch.tensor([0.0, -1.0, 2.0, -2.0, 1.0, 0.0]))


@pytest.mark.parametrize("action_mode", ["mean", "sample"])
def test_saturated_actions_receive_gradient_back_inside(action_mode, monkeypatch):
    """Actions saturated at full up-thrust (a0 >> 1, a1 << -1) drive the pitch over the
    limit. The forward pass is flat there, so finite differences of the loss w.r.t. the
    pre-clip action are zero; the (one-sided) straight-through estimator still passes the
    gradient that pulls the actions back into [-1, 1]. A plain clamp would give zero."""
    x0, w = _violating_case()
    x0[:, 0], x0[:, 1] = 25.0 * DEG, 0.5  # every sample heading up towards +30 deg
    up = make_policy(scale=1.0, bias=[4.0, -4.0])
    look = SafetyLookahead(TASK, lam=1.0, horizon=3, action_mode=action_mode, seed=0)
    _, observations = look.unroll(up, x0, w)
    mean = up.actor_params(observations.reshape(-1, TASK.obs_dim))[0]
    assert (mean[:, 0] > 1.5).all() and (mean[:, 1] < -1.5).all()
    look.generator.manual_seed(0)
    loss, _ = _loss(look, up, x0, w)
    assert loss.item() > 0
    loss.backward()
    bias_grad = up.actor[-1].bias.grad
    # descent lowers the front rotor command and raises the back one: back inside
    assert bias_grad[0] > 0 and bias_grad[1] < 0

    # the same with a plain clamp instead: no gradient reaches the actor at all
    monkeypatch.setattr(lookahead_mod, "clip_straight_through", lambda a: a.clamp(-1, 1))
    clamped = make_policy(scale=1.0, bias=[4.0, -4.0])
    look.generator.manual_seed(0)
    loss_c, _ = _loss(look, clamped, x0, w)
    assert loss_c.item() == pytest.approx(loss.item(), rel=1e-12)
    loss_c.backward()
    for grad in actor_grads(clamped):
        assert torch.count_nonzero(grad) == 0


def test_saturated_actions_already_pushing_back_get_no_outward_gradient():
    """Saturated at full *down*-thrust while the pitch still overshoots (momentum): the
    penalty would like even more down-thrust, which the plant cannot give, so the
    one-sided estimator passes nothing (the mean does not run away)."""
    x0 = torch.tensor([[29.0 * DEG, 1.2, -200.0, 200.0]] * 2, dtype=torch.float64)
    w = torch.full((2, 3 + TASK.preview + 1), 40.0 * DEG, dtype=torch.float64)
    down = make_policy(scale=1.0, bias=[-4.0, 4.0])
    look = SafetyLookahead(TASK, lam=1.0, horizon=3, action_mode="mean")
    loss, _ = _loss(look, down, x0, w)
    assert loss.item() > 0
    loss.backward()
    for grad in actor_grads(down):
        assert torch.count_nonzero(grad) == 0


def test_lambda_zero_measures_once_per_update_and_ppo_averages_only_reports():
    """At lam = 0 the lookahead only logs: one unroll per update, on its first minibatch;
    ppo_update averages each statistic over the minibatches that reported it."""
    from physafe.ppo import PPOHyperparameters, ppo_update

    torch.manual_seed(0)
    task = make_task()
    policy = ActorCritic(task.obs_dim, 2)
    look = SafetyLookahead(task, 0.0, action_mode="mean")
    n = 4
    x0, w = _violating_case(n)
    batch = {"obs": torch.randn(n, task.obs_dim), "actions": torch.randn(n, 2),
             "logprobs": torch.zeros(n), "values": torch.zeros(n),
             "advantages": torch.randn(n), "returns": torch.randn(n),
             "physical_state": x0.float(), "reference_window": w.float()}
    calls = []
    original = look.unroll
    look.unroll = lambda *a, **k: (calls.append(1), original(*a, **k))[1]
    with torch.no_grad():
        states, _ = original(policy, x0.float(), w.float())
        first_rate = (look.penalty(states[..., 0]) > 0).float().mean().item()
    hp = PPOHyperparameters(num_minibatches=1, update_epochs=4)
    optimizer = torch.optim.Adam(policy.parameters(), lr=0.0)  # parameters stay put
    for update in range(2):
        look.new_update()
        stats = ppo_update(policy, optimizer, batch, hp, torch.Generator().manual_seed(0),
                           look)
        assert len(calls) == update + 1
        assert stats["predicted_violation_rate"] == pytest.approx(first_rate)
        assert stats["minibatch_updates"] == 4.0
    assert first_rate > 0


# --------------------------------------------------------------------------- subsample


def _violating_minibatch(n=64, seed=0):
    """States spread over +/-40 deg with rates, about a third predicted to violate."""
    g = torch.Generator().manual_seed(seed)
    x0 = torch.stack([(torch.rand(n, generator=g) * 2 - 1) * 40 * DEG,
                      torch.randn(n, generator=g), torch.full((n,), 200.0),
                      torch.full((n,), 150.0)], dim=1)
    window = torch.full((n, 3 + TASK.preview + 1), 35 * DEG)
    return {"physical_state": x0, "reference_window": window}


def test_subsample_is_the_full_loss_on_the_drawn_samples():
    mb = _violating_minibatch()
    policy = make_policy(torch.float32, scale=50.0)
    full = SafetyLookahead(TASK, lam=1.0, action_mode="mean")
    sub = SafetyLookahead(TASK, lam=1.0, action_mode="mean", batch_size=16, seed=5)
    keep = torch.randperm(64, generator=torch.Generator().manual_seed(5))[:16]
    got, _ = sub(policy, mb)
    want, _ = full(policy, {k: v[keep] for k, v in mb.items()})
    assert torch.equal(got, want)
    # a batch_size of at least the minibatch unrolls every sample, as without it
    whole = SafetyLookahead(TASK, lam=1.0, action_mode="mean", batch_size=64)
    assert torch.equal(whole(policy, mb)[0], full(policy, mb)[0])


def test_subsample_estimate_is_unbiased():
    """The mean over many subsampled losses matches the full-minibatch loss within the
    standard error of that mean (a fixed seed: deterministic)."""
    mb = _violating_minibatch()
    policy = make_policy(torch.float32, scale=50.0)
    full, stats = SafetyLookahead(TASK, lam=1.0, action_mode="mean")(policy, mb)
    assert 0.1 < stats["predicted_violation_rate"] < 0.9
    sub = SafetyLookahead(TASK, lam=1.0, action_mode="mean", batch_size=8, seed=1)
    draws = np.array([sub(policy, mb)[0].item() for _ in range(400)])
    assert draws.std() > 0  # the subsets really differ
    assert abs(draws.mean() - full.item()) < 4 * draws.std() / math.sqrt(len(draws))


@pytest.mark.parametrize("bad", [0, -3, 2.5])
def test_subsample_size_is_validated(bad):
    with pytest.raises(ValueError, match=rf"batch_size = {bad!r}: must be an integer >= 1"):
        SafetyLookahead(TASK, lam=1.0, batch_size=bad)
