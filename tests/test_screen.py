"""The physics screen of the safety lookahead (physafe/safety/screen.py).

* sound: on random and adversarial states, no voltage sequence (every bang-bang sequence
  of +/-v_max, and random ones, integrated by the model's own RK4 in float64) brings
  |theta| above the bound at any control step;
* tight where it should be: from rest, full differential thrust reaches the bound within
  a few per cent (a bound inflated by mistake fails here);
* the screened lookahead gives the full computation's loss (bit for bit) and gradient,
  in both action modes, with and without PPO's h = 0 mean.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from physafe.dynamics import Aero2Params, rk4_components
from physafe.envs import make_task
from physafe.ppo import ActorCritic, PPOHyperparameters, ppo_update
from physafe.safety import SafetyLookahead
from physafe.safety.screen import MARGIN, could_violate, make_screen, reach_radii, theta_bound

TASK = make_task()
P = Aero2Params()
DEG = math.radians(1.0)


def _states(n=64, seed=0):
    """Random states over the task's range, plus adversarial ones: just inside the limit,
    moving outwards, rotors already spun up in the outward direction."""
    g = torch.Generator().manual_seed(seed)
    rand = torch.stack([(torch.rand(n, generator=g) * 2 - 1) * 45 * DEG,
                        torch.randn(n, generator=g) * 0.6,
                        (torch.rand(n, generator=g) * 2 - 1) * 456,
                        (torch.rand(n, generator=g) * 2 - 1) * 456], dim=1)
    adv = torch.tensor([[27.0 * DEG, 0.3, 400.0, -400.0], [-27.5 * DEG, -0.2, -456, 456],
                        [28.0 * DEG, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0],
                        [20.0 * DEG, 1.2, 456.0, -456.0], [29.9 * DEG, -1.0, -456, 456],
                        [65.0 * DEG, 2.0, 456.0, -456.0]])
    return torch.cat([rand, adv]).to(torch.float64)


def _simulate(x0, volts):
    """theta after each control step for voltage sequence volts: (H, 2) V."""
    state = tuple(x0.T)
    out = []
    for v0, v1 in volts:
        state = rk4_components(state, (torch.full_like(state[0], v0),
                                       torch.full_like(state[0], v1)), P, 0.1, 5)
        out.append(state[0])
    return torch.stack(out, dim=1)


@pytest.mark.parametrize("horizon", [1, 3])
def test_bound_holds_for_every_bang_bang_and_random_voltage_sequence(horizon):
    x0 = _states()
    bounds, peak = theta_bound(x0, P, 0.1, 5, horizon)
    v = P.v_max
    corners = [(v, -v), (-v, v), (v, v), (-v, -v)]
    seqs = list(itertools.product(corners, repeat=horizon))
    g = torch.Generator().manual_seed(1)
    seqs += [tuple((torch.rand(2, generator=g) * 2 - 1).mul(v).tolist()
                   for _ in range(horizon)) for _ in range(20)]
    reached = torch.zeros_like(bounds)
    for seq in seqs:
        theta = _simulate(x0, seq).abs()
        reached = torch.maximum(reached, theta)
    inside = peak < P.theta_stop  # the proof covers trajectories that miss the end stop
    assert inside.sum() >= len(x0) - 3
    assert (reached[inside] <= bounds[inside] + 1e-12).all()
    # the worst sequence comes close to the bound (within 0.6 deg at H = 3)
    assert (bounds[inside] - reached[inside]).max() < (0.6 if horizon == 3 else 0.05) * DEG


def test_bound_from_rest_is_full_differential_thrust():
    """From rest the zero-voltage trajectory stays at 0, so the bound is the radius alone;
    full differential thrust (+24 V / -24 V) attains it up to the small gravity/damping
    cross terms the bound adds conservatively."""
    radii = reach_radii(P, 0.1, 5, 3)
    assert len(radii) == 15
    at_steps = torch.tensor(radii[4::5], dtype=torch.float64)
    theta = _simulate(torch.zeros(1, 4, dtype=torch.float64), [(24.0, -24.0)] * 3)[0]
    ratio = at_steps / theta
    assert (ratio >= 1.0).all() and (ratio < 1.03).all(), ratio
    # by value (degrees): 0.083, 0.586, 1.760 after 0.1, 0.2, 0.3 s
    assert [round(math.degrees(r), 3) for r in at_steps.tolist()] == [0.083, 0.586, 1.76]


def test_could_violate_flags_near_limit_and_fast_states_only():
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0], [25.0 * DEG, 0.0, 0.0, 0.0],
                       [29.0 * DEG, 0.1, 0.0, 0.0], [10.0 * DEG, 2.0, 0.0, 0.0],
                       [float("nan"), 0.0, 0.0, 0.0]], dtype=torch.float64)
    flags = could_violate(x0, P, 0.1, 5, 3, TASK.theta_max)
    assert flags.tolist() == [False, False, True, True, True]
    # the margin: a state whose bound lands just inside theta_max is still unrolled
    bounds, _ = theta_bound(x0[:1], P, 0.1, 5, 3)
    tight = could_violate(x0[:1], P, 0.1, 5, 3, float(bounds.max()) + 0.5 * MARGIN)
    assert tight.tolist() == [True]
    # quadratic thrust: no global Lipschitz constant, nothing is skipped
    quad = P.replace(thrust_quadratic=True)
    assert could_violate(x0, quad, 0.1, 5, 3, TASK.theta_max).all()


@pytest.mark.compile
def test_compiled_screen_marks_the_same_samples_as_the_eager_one():
    """The compiled micro-step (floats specialised) decides as the eager screen does, on
    random and adversarial states, NaN included, at two batch sizes (one graph)."""
    x0 = torch.cat([_states(n=500, seed=3), torch.tensor([[float("nan"), 0.0, 0.0, 0.0]],
                                                         dtype=torch.float64)])
    eager = make_screen(P, 0.1, 5, 3, TASK.theta_max)
    compiled = make_screen(P, 0.1, 5, 3, TASK.theta_max, compile=True)
    for rows in (slice(None), slice(0, 77)):
        flags = compiled(x0[rows].to(torch.float32))
        assert torch.equal(flags, eager(x0[rows].to(torch.float32)))
    assert flags.dtype == torch.bool and bool(compiled(x0)[-1])  # NaN: never skipped
    assert 0.1 < compiled(x0).float().mean() < 0.9  # both kinds of sample present


def _minibatch(n=96, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.stack([(torch.rand(n, generator=g) * 2 - 1) * 40 * DEG,
                      torch.randn(n, generator=g) * 0.5,
                      (torch.rand(n, generator=g) * 2 - 1) * 300,
                      (torch.rand(n, generator=g) * 2 - 1) * 300], dim=1)
    x0[:4] = _states()[-7:-3].to(x0.dtype)  # adversarial rows
    window = (torch.rand(n, 3 + TASK.preview + 1, generator=g) * 2 - 1) * 40 * DEG
    return {"physical_state": x0.to(dtype), "reference_window": window.to(dtype)}


def _loss_and_grads(look, policy, mb):
    policy.zero_grad(set_to_none=True)
    loss, stats = look(policy, mb)
    loss.backward()
    grads = [p.grad.clone() if p.grad is not None else torch.zeros_like(p)
             for p in policy.parameters()]
    return loss.detach(), stats, grads


@pytest.mark.parametrize("action_mode", ["mean", "sample"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_screened_loss_and_gradient_equal_the_full_computation(action_mode, dtype):
    torch.manual_seed(0)
    policy = ActorCritic(TASK.obs_dim, 2).to(dtype)
    with torch.no_grad():
        policy.actor[-1].weight.mul_(80.0)  # actions of order 1: some violations
    mb = _minibatch(dtype=dtype)
    full = SafetyLookahead(TASK, 150.0, 3, action_mode=action_mode, seed=3, screen=False)
    scr = SafetyLookahead(TASK, 150.0, 3, action_mode=action_mode, seed=3)
    want, want_stats, want_g = _loss_and_grads(full, policy, mb)
    got, got_stats, got_g = _loss_and_grads(scr, policy, mb)
    skipped = scr.screened[0] / scr.screened[1]
    assert 0.3 < skipped < 0.95  # the screen really skipped samples, not all of them
    assert want.item() > 0 and torch.equal(got, want)
    assert got_stats == want_stats
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for a, b in zip(got_g, want_g):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol * 1e-3)
    assert any(torch.count_nonzero(g) > 0 for g in got_g)
    # the generator advanced exactly as in the full computation
    assert torch.equal(scr.generator.get_state(), full.generator.get_state())


def test_all_screened_minibatch_gives_zero_loss_with_a_graph():
    policy = ActorCritic(TASK.obs_dim, 2).double()
    mb = {"physical_state": torch.zeros(8, 4, dtype=torch.float64),
          "reference_window": torch.zeros(8, 9, dtype=torch.float64)}
    loss, stats, grads = _loss_and_grads(SafetyLookahead(TASK, 150.0), policy, mb)
    assert loss.item() == 0.0 and stats["predicted_violation_rate"] == 0.0
    assert all(torch.count_nonzero(g) == 0 for g in grads)


def test_ppo_update_with_reused_first_mean_equals_recomputing_it():
    """ppo_update hands its h = 0 mean to the lookahead; the update it produces equals the
    one where the lookahead computes that mean itself (observations made consistent)."""
    torch.manual_seed(1)
    n = 256
    mb = _minibatch(n, seed=2)
    scale = torch.as_tensor(TASK.obs_scale(), dtype=torch.float32)
    obs = torch.cat([mb["physical_state"], mb["reference_window"][:, :TASK.preview + 1]],
                    dim=1) * scale
    batch = {"obs": obs, "actions": torch.randn(n, 2), "logprobs": torch.zeros(n),
             "values": torch.zeros(n), "advantages": torch.randn(n),
             "returns": torch.randn(n), **mb}
    hp = PPOHyperparameters(num_minibatches=2, update_epochs=2)
    results = []
    for reuse in (True, False):
        torch.manual_seed(1)
        policy = ActorCritic(TASK.obs_dim, 2)
        with torch.no_grad():
            policy.actor[-1].weight.mul_(80.0)
        look = SafetyLookahead(TASK, 150.0, 3, seed=4)
        calls = []
        if not reuse:
            inner = look.__call__
            look = (lambda pol, m, inner=inner: inner(pol, {k: v for k, v in m.items()
                                                            if k != "actor_mean"}))
        else:
            original = look.unroll
            look.unroll = (lambda *a, original=original, calls=calls, **k: (
                calls.append(k.get("first") is not None), original(*a, **k))[1])
        opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
        stats = ppo_update(policy, opt, batch, hp, torch.Generator().manual_seed(0), look)
        results.append((stats, [p.detach().clone() for p in policy.parameters()]))
        if reuse:
            assert calls and all(calls)  # the reuse really happened
    (s1, p1), (s2, p2) = results
    assert s1["safety_loss"] == pytest.approx(s2["safety_loss"], rel=1e-5)
    for a, b in zip(p1, p2):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_rollout_keys_mark_the_screen_and_exact_first_observations():
    """rollout_keys computes once what __call__ would check per minibatch: the screen's
    flags and, per sample, whether obs is exactly the h = 0 observation (a perturbed row
    is not). The lookahead reuses PPO's mean exactly where the per-minibatch check did, so
    loss and gradient are bit for bit the same with and without the keys."""
    n = 96
    mb = _minibatch(n, seed=5)
    scale = torch.as_tensor(TASK.obs_scale(), dtype=torch.float32)
    obs = torch.cat([mb["physical_state"], mb["reference_window"][:, :TASK.preview + 1]],
                    dim=1) * scale
    look = SafetyLookahead(TASK, 150.0, 3, seed=4)
    keys = look.rollout_keys({**mb, "obs": obs})
    assert torch.equal(keys["could_violate"], look.screen(mb["physical_state"]))
    assert keys["first_obs_matches"].all()
    moved = obs.clone()
    moved[7, 0] += 1e-6  # one sample's observation no longer the lookahead's
    flags = look.rollout_keys({**mb, "obs": moved})["first_obs_matches"]
    assert flags.tolist() == [i != 7 for i in range(n)]
    assert set(look.rollout_keys(mb)) == {"could_violate"}  # no obs: nothing to compare

    torch.manual_seed(3)
    policy = ActorCritic(TASK.obs_dim, 2)
    with torch.no_grad():
        policy.actor[-1].weight.mul_(80.0)  # actions that reach the limit
    for o in (obs, moved):
        results = []
        for with_keys in (True, False):
            look = SafetyLookahead(TASK, 150.0, 3, seed=4)
            dist = policy.distribution(o)
            batch = {**mb, "obs": o, "actor_mean": dist.loc, "actor_std": dist.scale}
            if with_keys:
                batch.update(look.rollout_keys(batch))
            results.append(_loss_and_grads(look, policy, batch))
        (la, _, ga), (lb, _, gb) = results
        assert la > 0 and torch.equal(la, lb)
        assert all(torch.equal(a, b) for a, b in zip(ga, gb))
