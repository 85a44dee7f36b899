"""The fused PPO update (physafe.ppo.fused) against the eager ``ppo_update``.

Uncompiled, the fused step performs the eager update's floating-point operations: several
updates of a real rollout give the same statistics, parameters and Adam state bit for bit
(naive, balanced and every option the fused step covers). Compiled (one Inductor graph),
it agrees within float32 rounding; the tolerance is stated and checked in the ``compiled``
tests, which compile cold once per machine (their graphs are cached on disk).
"""

from __future__ import annotations

import copy
import dataclasses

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
from physafe.ppo.fused import FusedUpdate
from physafe.safety import BrakingLookahead, SafetyLookahead
from physafe.training import collect_rollout

TASK = make_task(episode_seconds=2.0)
N_ENVS, N_STEPS = 16, 32  # 512 samples


def rollout_batch(policy: ActorCritic, lam: float, keys: bool = True, cost: bool = False,
                  seed: int = 0) -> dict:
    """A rollout of the batched env under ``policy``, flattened as train.py flattens it
    (with the lookahead's per-rollout keys where ``keys`` and lam > 0)."""
    env = BatchedAero2Env(N_ENVS, TASK, seed=seed)
    window = 3 + TASK.preview + 1
    buffer = RolloutBuffer(N_STEPS, N_ENVS, TASK.obs_dim, 2,
                           {"physical_state": (4,), "reference_window": (window,)},
                           cost_critic=cost)
    obs, start = collect_rollout(env, policy, buffer, env.reset(seed=seed),
                                 torch.ones(N_ENVS), 0.99, window)
    with torch.no_grad():
        last = policy.value(obs)
    adv, ret = buffer.compute_advantages(last, start, 0.99, 0.95)
    extra = ()
    if cost:
        with torch.no_grad():
            extra = buffer.compute_cost_advantages(policy.cost_value(obs), start, 0.99, 0.95)
    batch = buffer.flatten(adv, ret, *extra)
    if keys and lam > 0:
        batch.update(SafetyLookahead(TASK, lam, 3).rollout_keys(batch))
    return batch


def make_policy(activation="tanh", normalize_obs=False, cost=False, seed=0) -> ActorCritic:
    torch.manual_seed(seed)
    policy = ActorCritic(TASK.obs_dim, 2, (32, 32), activation, 0.0, normalize_obs,
                         cost_critic=cost)
    with torch.no_grad():  # bold actions, so that the lookahead predicts violations
        policy.actor[-1].weight.mul_(80.0)
    return policy


def run_updates(kind: str, policy: ActorCritic, batch: dict, hp: PPOHyperparameters,
                look_kwargs: dict | None, updates: int = 2, cost_multiplier=None):
    """``updates`` updates from the policy's state; returns (stats per update, params,
    Adam state). ``kind``: "eager" (ppo_update), "fused" (uncompiled), "compiled"."""
    policy = copy.deepcopy(policy)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-4, eps=1e-5, foreach=True)
    look = None if look_kwargs is None else SafetyLookahead(TASK, **look_kwargs)
    generator = torch.Generator().manual_seed(11)
    fused = None if kind == "eager" else FusedUpdate(
        hp, look, cost_critic=cost_multiplier is not None, compile=kind == "compiled")
    stats = []
    for _ in range(updates):
        if look is not None:
            look.new_update()
        if fused is None:
            stats.append(ppo_update(policy, optimizer, batch, hp, generator, look,
                                    cost_multiplier))
        else:
            stats.append(fused(policy, optimizer, batch, generator, cost_multiplier))
        policy.obs_norm.update(batch["obs"])  # as train.py does between updates
    return stats, copy.deepcopy(policy.state_dict()), copy.deepcopy(optimizer.state_dict())


def assert_bit_identical(a, b):
    (sa, pa, oa), (sb, pb, ob) = a, b
    assert sa == sb  # same keys, same order of updates, same float64 means
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    assert oa["param_groups"] == ob["param_groups"]
    assert oa["state"].keys() == ob["state"].keys()
    for i in oa["state"]:
        for k in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(oa["state"][i][k], ob["state"][i][k]), (i, k)


HP = PPOHyperparameters(num_minibatches=2, update_epochs=2)
LAM = {"lam": 150.0, "horizon": 3, "seed": 5}
CASES = {  # name: (hp, lookahead kwargs, policy kwargs, batch kwargs)
    "naive": (HP, {**LAM, "lam": 0.0}, {}, {}),
    "balanced": (HP, LAM, {}, {}),
    "balanced_no_keys": (HP, LAM, {}, {"keys": False}),  # the screen per minibatch
    "subsample": (HP, {**LAM, "batch_size": 64}, {}, {}),
    "mean_action": (HP, {**LAM, "action_mode": "mean"}, {}, {}),
    "unscreened": (HP, {**LAM, "screen": False}, {}, {}),
    "normalised_relu": (HP, LAM, {"activation": "relu", "normalize_obs": True}, {}),
    "clip_vloss_entropy": (PPOHyperparameters(num_minibatches=4, update_epochs=2,
                                              clip_vloss=True, ent_coef=0.01), LAM, {}, {}),
    "no_aux": (HP, None, {}, {}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_uncompiled_fused_update_is_the_eager_update_bit_for_bit(case):
    hp, look, pol, bat = CASES[case]
    policy = make_policy(**pol)
    batch = rollout_batch(policy, 0.0 if look is None else look["lam"], **bat)
    eager = run_updates("eager", policy, batch, hp, look)
    assert_bit_identical(eager, run_updates("fused", policy, batch, hp, look))
    if look is not None:  # the safety term is live (measured at lam = 0, a loss above)
        assert all(s["safety_loss"] > 0 for s in eager[0])
        assert ("aux_actor_loss" in eager[0][0]) and (
            (eager[0][0]["aux_actor_loss"] > 0) == (look["lam"] > 0))


def test_uncompiled_fused_update_lagrangian_bit_for_bit():
    policy = make_policy(cost=True)
    batch = rollout_batch(policy, 0.0, cost=True)
    eager = run_updates("eager", policy, batch, HP, None, cost_multiplier=0.7)
    assert "cost_value_loss" in eager[0][0]
    assert_bit_identical(eager, run_updates("fused", policy, batch, HP, None,
                                            cost_multiplier=0.7))


def test_target_kl_stops_where_the_eager_update_stops():
    hp = PPOHyperparameters(num_minibatches=4, update_epochs=4, target_kl=1e-4)
    policy = make_policy()
    batch = rollout_batch(policy, 150.0)
    eager = run_updates("eager", policy, batch, hp, LAM, updates=2)
    assert all(s["minibatch_updates"] < 16 for s in eager[0])  # it did stop early
    assert_bit_identical(eager, run_updates("fused", policy, batch, hp, LAM, updates=2))


def test_a_non_finite_loss_stops_and_keeps_the_steps_before_it():
    """As ppo_update: NonFiniteLossError at the first non-finite step, the steps before it
    applied (parameters and Adam state), none after."""
    policy = make_policy()
    batch = rollout_batch(policy, 150.0)
    batch["returns"] = batch["returns"].clone()
    size = batch["obs"].shape[0]
    order = torch.randperm(size, generator=torch.Generator().manual_seed(11))
    batch["returns"][order[size // 2:]] = float("nan")  # only the second minibatch
    results = []
    for kind in ("eager", "fused"):
        p = copy.deepcopy(policy)
        opt = torch.optim.Adam(p.parameters(), lr=3e-4, eps=1e-5, foreach=True)
        look = SafetyLookahead(TASK, **LAM)
        with pytest.raises(NonFiniteLossError, match="non-finite loss"):
            if kind == "eager":
                ppo_update(p, opt, batch, HP, torch.Generator().manual_seed(11), look)
            else:
                FusedUpdate(HP, look, compile=False)(p, opt, batch,
                                                     torch.Generator().manual_seed(11))
        results.append((p.state_dict(), opt.state_dict()["state"]))
    (pa, oa), (pb, ob) = results
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert not torch.equal(pa["actor.0.weight"], policy.state_dict()["actor.0.weight"])
    assert float(oa[0]["step"]) == float(ob[0]["step"]) == 1.0
    assert all(torch.equal(oa[i][k], ob[i][k]) for i in oa for k in oa[i])


def test_the_fused_update_refuses_what_it_does_not_compute():
    hp = HP
    with pytest.raises(ValueError, match="BrakingLookahead"):
        FusedUpdate(hp, BrakingLookahead(TASK, 150.0, 3), compile=False)
    policy = make_policy()
    batch = rollout_batch(policy, 0.0)
    fused = FusedUpdate(hp, None, compile=False)
    for opt, match in (
            (torch.optim.SGD(policy.parameters(), lr=1e-3), "torch.optim.Adam"),
            (torch.optim.Adam(policy.parameters(), weight_decay=0.1), "weight_decay"),
            (torch.optim.Adam(policy.parameters(), amsgrad=True), "amsgrad"),
            (torch.optim.Adam(list(policy.parameters())[1:]), "parameters")):
        with pytest.raises(ValueError, match=match):
            fused(policy, opt, batch, torch.Generator())
    with pytest.raises(ValueError, match="cost_multiplier"):
        fused(policy, torch.optim.Adam(policy.parameters()), batch, torch.Generator(), 0.5)


# --------------------------------------------------------------------------- compiled
# The compiled step rounds differently (Inductor's fused reductions and kernels, not
# ATen's): after 2 updates (8 minibatch steps) of this case the statistics agree to a
# relative 1e-4 and the parameters to 1e-5 absolute (measured: ~1e-7 at the paper's 320
# steps per update). A stale graph (old parameters, old model) fails by orders of magnitude.
STATS_RTOL, PARAMS_ATOL = 1e-4, 1e-5


def assert_close_run(a, b):
    (sa, pa, _), (sb, pb, _) = a, b
    for x, y in zip(sa, sb):
        assert x.keys() == y.keys()
        for k in x:
            assert x[k] == pytest.approx(y[k], rel=STATS_RTOL, abs=1e-7), k
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], rtol=0, atol=PARAMS_ATOL)


@pytest.mark.compile
@pytest.mark.slow  # compiles the whole step cold: minutes on a loaded 2-core machine
@pytest.mark.parametrize("case", ["naive", "balanced"])
def test_compiled_fused_update_within_tolerance_and_never_stale(case):
    hp, look, pol, bat = CASES[case]
    policy = make_policy(**pol)
    batch = rollout_batch(policy, look["lam"], **bat)
    assert_close_run(run_updates("eager", policy, batch, hp, look),
                     run_updates("compiled", policy, batch, hp, look))
    # new parameter values (another seed's policy): the same graph, the new numbers
    other = make_policy(seed=3, **pol)
    eager_other = run_updates("eager", other, batch, hp, look)
    assert_close_run(eager_other, run_updates("compiled", other, batch, hp, look))
    # another lookahead model: a new graph (guarded by value), not the old one's numbers
    if look["lam"] > 0:
        heavy = {**look, "model_params": dataclasses.replace(TASK.params,
                                                             Jp=2.0 * TASK.params.Jp)}
        eager_heavy = run_updates("eager", policy, batch, hp, heavy)
        assert eager_heavy[0][0]["safety_loss"] != pytest.approx(
            run_updates("eager", policy, batch, hp, look)[0][0]["safety_loss"], rel=1e-3)
        assert_close_run(eager_heavy, run_updates("compiled", policy, batch, hp, heavy))
