"""The seed group (physafe.training.group): S seeds of one config trained in one process.

The reference is the single-seed update: :class:`~physafe.ppo.fused.FusedUpdate`'s step
(itself checked bit for bit against the eager ``ppo_update`` in test_fused_update.py). One
stacked minibatch step must give every seed the parameters and Adam moments its own
single-seed step gives it on the same data and draws (float32 rounding: the batched matrix
products round otherwise than one seed's), and no seed's data may reach another's update.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from physafe.config import ConfigError, load_config
from physafe.envs import BatchedAero2Env, make_task
from physafe.ppo import ActorCritic, NonFiniteLossError, PPOHyperparameters, RolloutBuffer
from physafe.ppo.fused import FusedUpdate
from physafe.ppo.ppo import ppo_losses
from physafe.safety import SafetyLookahead
from physafe.training import collect_rollout
from physafe.training.group import (
    GROUP_FILE,
    GroupUpdate,
    StackedPolicy,
    collect_group_rollout,
    group_actor,
    group_unsupported,
    train_group,
)

TASK = make_task(episode_seconds=2.0)
STEPS = 64
HP = PPOHyperparameters(num_minibatches=2, update_epochs=1, max_grad_norm=0.5)
RTOL, ATOL = 1e-5, 1e-6  # float32 rounding of batched vs single products, over one step


def make_policy(seed: int, normalize_obs: bool = True, cost: bool = False) -> ActorCritic:
    torch.manual_seed(seed)
    policy = ActorCritic(TASK.obs_dim, 2, (16, 16), "tanh", 0.0, normalize_obs,
                         cost_critic=cost)
    with torch.no_grad():  # a non-trivial observation normalisation
        policy.obs_norm.update(torch.randn(50, TASK.obs_dim) * 0.3 + 0.1)
    return policy


def seed_batch(policy: ActorCritic, lam: float, seed: int, cost: bool = False) -> dict:
    """One env's rollout under ``policy`` as a (T, ...) batch with the lookahead's keys
    (and the cost fields of PPO-Lagrangian with ``cost``)."""
    env = BatchedAero2Env(1, TASK, seed=seed)
    window = 3 + TASK.preview + 1
    buffer = RolloutBuffer(STEPS, 1, TASK.obs_dim, 2,
                           {"physical_state": (4,), "reference_window": (window,)},
                           cost_critic=cost)
    torch.manual_seed(seed + 100)
    obs, start = collect_rollout(env, policy, buffer, env.reset(seed=seed), torch.ones(1),
                                 0.99, window)
    with torch.no_grad():
        last = policy.value(obs)
    adv, ret = buffer.compute_advantages(last, start, 0.99, 0.95)
    extra = ()
    if cost:
        with torch.no_grad():
            extra = buffer.compute_cost_advantages(policy.cost_value(obs), start, 0.99, 0.95)
    batch = buffer.flatten(adv, ret, *extra)
    batch.update(SafetyLookahead(TASK, lam, 3, screen=False).rollout_keys(batch))
    return batch


def stack(policies):
    layout = FusedUpdate.layout(policies[0])
    w = torch.stack([torch.cat([p.detach().reshape(-1) for p in pol.parameters()])
                     for pol in policies])
    ops = [pol.obs_norm.operands(torch.float32) for pol in policies]
    norm = (torch.stack([o[0] for o in ops]), torch.stack([o[1] for o in ops]))
    return layout, w, norm


def adam_args(t: int = 1, lr: float = 3e-4):
    scalars = torch.tensor([(lr / (1 - 0.9 ** t)) * -1, (1 - 0.999 ** t) ** 0.5],
                           dtype=torch.float64)
    return scalars, (0.9, 0.999, 1e-5)


def test_ppo_losses_per_seed_rows_equal_each_seed_alone():
    policies = [make_policy(0), make_policy(1)]
    batches = [seed_batch(p, 0.0, s) for s, p in enumerate(policies)]
    layout, w, norm = stack(policies)
    stacked = StackedPolicy(layout, GroupUpdate.split(layout, w), norm)
    mb = {k: torch.stack([b[k] for b in batches]) for k in ("obs", "actions", "logprobs",
                                                             "values", "advantages",
                                                             "returns")}
    terms = ppo_losses(stacked, mb, HP)
    for s, (pol, b) in enumerate(zip(policies, batches)):
        alone = ppo_losses(pol, {k: b[k] for k in mb}, HP)
        for key in ("loss", "policy_gradient_loss", "value_loss", "entropy", "approx_kl"):
            torch.testing.assert_close(terms[key][s], alone[key], rtol=RTOL, atol=ATOL)


def test_stacked_policy_is_each_seeds_actor_critic():
    policies = [make_policy(0), make_policy(3), make_policy(7)]
    layout, w, norm = stack(policies)
    stacked = StackedPolicy(layout, GroupUpdate.split(layout, w), norm)
    obs = torch.randn(3, 5, TASK.obs_dim)
    mean, std = stacked.actor_params(obs)
    values = stacked.value(obs)
    for s, pol in enumerate(policies):
        m, sd = pol.actor_params(obs[s])
        torch.testing.assert_close(mean[s], m, rtol=RTOL, atol=ATOL)
        torch.testing.assert_close(std[s, 0], sd)
        torch.testing.assert_close(values[s], pol.value(obs[s]), rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("case", ["naive", "balanced", "adaptive", "lagrangian"])
def test_group_step_equals_each_seeds_fused_step(case):
    """One minibatch step of the stack = the single-seed fused step, per seed; seed 1's
    advantages are scaled down so that its gradient is below the clip norm while seed 0's
    is above it (gradient clipping must be per seed). ``adaptive``: each seed its own
    lambda (150 and 40); ``lagrangian``: each seed its own cost critic and multiplier
    (0.3 and 2.0)."""
    cost = case == "lagrangian"
    lams = {"naive": (0.0, 0.0), "balanced": (150.0, 150.0), "adaptive": (150.0, 40.0),
            "lagrangian": (0.0, 0.0)}[case]
    multipliers = (0.3, 2.0) if cost else None
    policies = [make_policy(0, cost=cost), make_policy(1, cost=cost)]
    batches = [seed_batch(p, lams[s], s, cost) for s, p in enumerate(policies)]
    batches[1]["advantages"] = batches[1]["advantages"] * 1e-4
    batches[1]["returns"] = batches[1]["values"] + 1e-4 * (batches[1]["returns"]
                                                          - batches[1]["values"])
    if cost:
        batches[1]["cost_advantages"] = batches[1]["cost_advantages"] * 1e-4
    safety = SafetyLookahead(TASK, lams[0], 3, seed=5, screen=False)
    layout, w, norm = stack(policies)
    group = GroupUpdate(HP, safety, 2, compile=False, adaptive=case == "adaptive",
                        cost_critic=cost)
    keys = ["obs", "actions", "logprobs", "values", "advantages", "returns",
            "physical_state", "reference_window", "first_obs_matches"]
    if cost:
        keys += ["cost_values", "cost_advantages", "cost_returns"]
    batch = {k: torch.stack([b[k] for b in batches]) for k in keys}
    idx = torch.randperm(STEPS, generator=torch.Generator().manual_seed(2))[:STEPS // 2]
    inputs = group.aux_inputs(batch, idx, torch.tensor(lams))
    cm = None if not cost else torch.tensor([[m] for m in multipliers])
    avg = torch.zeros_like(w)
    out_w, out_avg, out_sq, stats, flags = group._step(layout, w, avg, avg.clone(), batch,
                                                       idx, norm, inputs, cm, adam_args())
    assert bool(flags.all())
    coefs = []
    for s in range(2):
        aux = None
        alone = SafetyLookahead(TASK, lams[s], 3, seed=5, screen=False)
        if lams[s] > 0:
            m = idx.shape[0]
            aux = {"keep": None, "rows": None, "empty": False, "reuse": inputs["reuse"],
                   "noise": inputs["noise"][s * m:(s + 1) * m], "scale": inputs["scale"]}
        single = FusedUpdate(HP, alone if lams[s] > 0 else None, cost_critic=cost,
                             compile=False)._make_step()
        mb_batch = {k: batches[s][k] for k in keys if k != "first_obs_matches"}
        ref_cm = None if not cost else torch.tensor(multipliers[s], dtype=torch.float64)
        ref_w, ref_avg, ref_sq, ref_stats, _ = single(
            layout, w[s].clone(), torch.zeros_like(w[s]), torch.zeros_like(w[s]), mb_batch,
            idx, (norm[0][s], norm[1][s]), aux, ref_cm, adam_args())
        torch.testing.assert_close(out_w[s], ref_w, rtol=RTOL, atol=ATOL)
        torch.testing.assert_close(out_avg[s], ref_avg, rtol=1e-4, atol=1e-7)
        torch.testing.assert_close(out_sq[s], ref_sq, rtol=1e-4, atol=1e-10)
        torch.testing.assert_close(stats[s, :ref_stats.shape[0]], ref_stats, rtol=1e-4,
                                   atol=1e-6)
        coefs.append(float(torch.linalg.vector_norm(ref_avg) / 0.1))  # |grad| after clip
    assert coefs[0] == pytest.approx(0.5, rel=1e-3)  # seed 0 clipped to max_grad_norm
    assert coefs[1] < 0.5  # seed 1 below it, unclipped


def test_braking_group_loss_is_each_seeds_braking_lookahead():
    """The braking terminal in a seed group: per seed, lam * (H-step exceedance + terminal
    braking peak) and its gradient equal what each seed's own BrakingLookahead gives on
    its rows (action_mode mean: no draws), with the bar sent towards the limit so that
    both terms are active."""
    from physafe.safety.braking import BrakingLookahead
    from physafe.training.group import _FlatRows

    policies = [make_policy(0), make_policy(1)]
    batches = [seed_batch(p, 150.0, s) for s, p in enumerate(policies)]
    for b in batches:  # near the limit and moving towards it (the first obs no longer
        # matches: the lookahead builds its own, reuse False)
        b["physical_state"][:, 0] = 0.48
        b["physical_state"][:, 1] = 0.9
    layout, w, norm = stack(policies)
    lams = (150.0, 40.0)
    group_safety = BrakingLookahead(TASK, 150.0, 3, action_mode="mean", brake_steps=4)
    loss_fn = group_safety.fused_group_loss_function()
    mb = {k: torch.stack([b[k][:16] for b in batches])
          for k in ("obs", "physical_state", "reference_window")}

    def group_loss(params):
        policy = StackedPolicy(layout, params, norm)
        dist = policy.distribution(mb["obs"])
        loss, stats = loss_fn(_FlatRows(policy, 2),
                              {**mb, "actor_mean": dist.loc, "actor_std": dist.scale},
                              {"noise": None, "reuse": False, "scale": group_safety._scale,
                               "lam": torch.tensor(lams)})
        return loss.sum(), (loss.detach(), stats)

    params = GroupUpdate.split(layout, w)
    grads, (loss, stats) = torch.func.grad(group_loss, has_aux=True)(params)
    assert float(stats["braking_violation_rate"].min()) > 0
    assert float(stats["predicted_violation_rate"].min()) > 0
    for s, pol in enumerate(policies):
        alone = BrakingLookahead(TASK, lams[s], 3, action_mode="mean", brake_steps=4)
        pol.zero_grad()
        ref, ref_stats = alone(pol, {k: batches[s][k][:16] for k in mb})
        ref.backward()
        torch.testing.assert_close(loss[s], ref.detach(), rtol=RTOL, atol=ATOL)
        for key in ("safety_loss", "predicted_violation_rate", "braking_violation_rate"):
            assert float(stats[key][s]) == pytest.approx(ref_stats[key], rel=1e-5, abs=1e-7)
        for g, p in zip(grads, pol.parameters()):
            if p.grad is not None:
                torch.testing.assert_close(g[s], p.grad, rtol=1e-4, atol=1e-6)


def test_one_seeds_data_never_reaches_another_seed():
    policies = [make_policy(0), make_policy(1)]
    batches = [seed_batch(p, 150.0, s) for s, p in enumerate(policies)]
    safety = SafetyLookahead(TASK, 150.0, 3, seed=5, screen=False)
    layout, w, norm = stack(policies)
    group = GroupUpdate(HP, safety, 2, compile=False)
    keys = ("obs", "actions", "logprobs", "values", "advantages", "returns",
            "physical_state", "reference_window", "first_obs_matches")
    batch = {k: torch.stack([b[k] for b in batches]) for k in keys}
    idx = torch.arange(STEPS // 2)
    inputs = group.aux_inputs(batch, idx, torch.tensor([150.0, 150.0]))
    first = group._step(layout, w, torch.zeros_like(w), torch.zeros_like(w), batch, idx,
                        norm, inputs, None, adam_args())[0]
    changed = {k: v.clone() for k, v in batch.items()}
    changed["advantages"][1] = changed["advantages"][1] * -3.0
    changed["physical_state"][1, :, 0] += 0.2
    second = group._step(layout, w, torch.zeros_like(w), torch.zeros_like(w), changed, idx,
                         norm, inputs, None, adam_args())[0]
    assert torch.equal(first[0], second[0])
    assert not torch.equal(first[1], second[1])


def test_group_rollout_logprobs_and_values_are_each_seeds():
    policies = [make_policy(0), make_policy(1)]
    layout, w, norm = stack(policies)
    env = BatchedAero2Env(2, TASK, seed=0)
    window = 3 + TASK.preview + 1
    buffer = RolloutBuffer(40, 2, TASK.obs_dim, 2,
                           {"physical_state": (4,), "reference_window": (window,)})
    returns, costs = [[], []], [[], []]
    collect_group_rollout(env, layout, GroupUpdate.split(layout, w), norm, buffer,
                          env.reset(seed=0), torch.ones(2), 0.99, window, returns, costs)
    for s, pol in enumerate(policies):
        with torch.no_grad():
            dist = pol.distribution(buffer.obs[:, s])
            torch.testing.assert_close(buffer.logprobs[:, s],
                                       dist.log_prob(buffer.actions[:, s]).sum(-1),
                                       rtol=RTOL, atol=1e-5)
            # no episode ends within 40 steps of 2 s episodes at 10 Hz but at step 20
            values = pol.value(buffer.obs[:, s])
        torch.testing.assert_close(buffer.values[:, s], values, rtol=RTOL, atol=ATOL)
    assert len(returns[0]) == len(returns[1]) == 2  # 2 s episodes: 20 steps each


def _policy_then_step_pairs(compile: bool, steps: int = 45):
    """The fused step (``step_policy``: policy and physics in one function) beside the
    two-call reference (the stacked policy eagerly, then ``step``), same draws, over two
    2 s episode ends; yields both steps' outputs."""
    policies = [make_policy(0), make_policy(1)]
    layout, w, norm = stack(policies)
    params = GroupUpdate.split(layout, w)
    actor = group_actor(layout, True)
    window = 3 + TASK.preview + 1
    task = make_task(episode_seconds=2.0, reference="scurve")  # targets move every step
    fused_env = BatchedAero2Env(2, task, seed=4, compile=compile)
    plain_env = BatchedAero2Env(2, task, seed=4)
    obs_f, obs_p = fused_env.reset(seed=4), plain_env.reset(seed=4)
    g = torch.Generator().manual_seed(9)
    policy = StackedPolicy(layout, params, norm)
    for _ in range(steps):
        eps = torch.randn(2, 2, generator=g) * 3  # some actions saturate
        fused = fused_env.step_policy(actor, obs_f, [eps, *params, *norm], window)
        with torch.no_grad():
            mean = policy.actor(policy.obs_norm(obs_p.unsqueeze(1)))[:, 0]
            action = mean + policy.log_std.exp()[:, 0] * eps
        plain = plain_env.step(action)
        yield fused, plain, mean, action, plain_env.reference_windows(window)
        obs_f, obs_p = fused[0], plain[0]


def test_step_policy_is_the_policy_then_step():
    """Eagerly the fused function is the same operations: equal bit for bit, the reference
    window of the next observation included (after the resets too)."""
    resets = 0
    for fused, plain, mean, action, window in _policy_then_step_pairs(compile=False):
        for a, b in zip(fused[:4], plain[:4]):
            assert torch.equal(a, b)
        for key in ("cost", "physical_state", "reference", "voltage", "final_obs"):
            assert torch.equal(fused[4][key], plain[4][key]), key
        assert torch.equal(fused[4]["mean"], mean) and torch.equal(fused[4]["actions"], action)
        assert torch.equal(fused[4]["reference_window"], window)
        resets += int(plain[3].any())
    assert resets == 2


@pytest.mark.compile
def test_compiled_step_policy_within_float_rounding_of_the_two_calls():
    """Compiled, the policy's products and tanh are Inductor's kernels: the means agree
    within 1e-5 (float32 rounding of 16-wide layers) and the states stay within 1e-4 rad
    over 45 steps (the rounding carried through the closed loop)."""
    for fused, plain, mean, _action, window in _policy_then_step_pairs(compile=True):
        torch.testing.assert_close(fused[4]["mean"], mean, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(fused[4]["physical_state"], plain[4]["physical_state"],
                                   rtol=0, atol=1e-4)
        assert torch.equal(fused[3], plain[3])
        assert torch.equal(fused[4]["reference_window"], window)


def test_shielded_group_rollout_executes_each_seeds_filtered_proposal():
    """With a shield, every step of every seed executes shield.filter_batch(state,
    proposal), the proposals replayed by hand from the buffer's observations and the same
    global draws; the interventions are counted per seed; the bar stays inside the
    shield's 10 deg limit where the unshielded rollout leaves it."""
    from physafe.shield import SafetyFilter

    policies = [make_policy(0), make_policy(1)]
    for pol, bias in zip(policies, (1.5, -1.5)):  # proposals towards either limit
        with torch.no_grad():
            pol.actor[-1].bias.copy_(torch.tensor([bias, -bias]))
    layout, w, norm = stack(policies)
    params = GroupUpdate.split(layout, w)
    task = make_task(episode_seconds=2.0, hold_seconds=(0.1, 0.3), transition_seconds=0.0)
    shield = SafetyFilter(10.0, model=task.params, dt=task.dt, substeps=task.substeps)
    window = 3 + task.preview + 1
    runs = {}
    for shielded in (True, False):
        env = BatchedAero2Env(2, task, seed=0)
        buffer = RolloutBuffer(40, 2, task.obs_dim, 2,
                               {"physical_state": (4,), "reference_window": (window,)})
        counts = [0, 0]
        torch.manual_seed(5)
        collect_group_rollout(env, layout, params, norm, buffer, env.reset(seed=0),
                              torch.ones(2), 0.99, window, [[], []], [[], []],
                              shield=shield if shielded else None, interventions=counts)
        runs[shielded] = (buffer, counts)
    buffer, counts = runs[True]
    torch.manual_seed(5)
    policy = StackedPolicy(layout, params, norm)
    changed_total = torch.zeros(2, dtype=torch.long)
    with torch.no_grad():
        for t in range(40):
            mean = policy.actor(policy.obs_norm(buffer.obs[t].unsqueeze(1)))[:, 0]
            proposal = mean + policy.log_std.exp()[:, 0] * torch.randn(2, 2)
            executed, changed, _ = shield.filter_batch(buffer.extras["physical_state"][t],
                                                       proposal)
            assert torch.equal(buffer.actions[t], executed), t
            changed_total += changed.long()
    assert counts == changed_total.tolist() and min(counts) > 0
    limit = math.radians(10.0)
    assert float(buffer.extras["physical_state"][..., 0].abs().max()) <= limit + 1e-6
    unshielded = runs[False][0]
    assert float(unshielded.extras["physical_state"][..., 0].abs().max()) > limit


def test_ekf_shielded_group_rollout_certifies_from_each_envs_estimate(tmp_path):
    """An EKF shield in a group rollout is handed the filter's estimate over the seeds'
    envs: replayed on a fresh filter from the measurements, the executed actions and the
    episode starts the rollout recorded."""
    from test_shield_model_file import _identified_with_noise

    from physafe.shield import SafetyFilter
    from physafe.shield.estimate import estimator_for

    noise = (0.0035, 0.017, 2.0, 2.0)
    policies = [make_policy(0), make_policy(1)]
    layout, w, norm = stack(policies)
    params = GroupUpdate.split(layout, w)
    task = make_task(episode_seconds=2.0, obs_noise_std=noise)
    shield = SafetyFilter.from_identified(_identified_with_noise(tmp_path), estimator="ekf",
                                          dt=task.dt, substeps=task.substeps)
    env = BatchedAero2Env(2, task, seed=0)
    handed, measured = [], []
    filter_batch = shield.filter_batch

    def spy(states, actions, pending=None):
        handed.append(np.array(states, dtype=np.float64))
        measured.append(env.measured_state.double().numpy().copy())
        return filter_batch(states, actions, pending)

    shield.filter_batch = spy
    estimator = estimator_for(shield)
    estimator.reset(2)
    buffer = RolloutBuffer(45, 2, task.obs_dim, 2)
    torch.manual_seed(5)
    collect_group_rollout(env, layout, params, norm, buffer, env.reset(seed=0), torch.ones(2),
                          0.99, None, [[], []], [[], []], shield=shield,
                          interventions=[0, 0], estimator=estimator)
    starts = buffer.starts.numpy().astype(bool)  # (T, 2): the step begins an episode
    assert starts[1:].sum() == 2 * 2  # episodes of 20 steps: restarts at steps 20 and 40
    replay = estimator_for(shield)
    replay.reset(2)
    for t in range(45):
        if t:
            replay.reset_rows(starts[t])
        np.testing.assert_array_equal(handed[t], replay.update(measured[t]))
        replay.sent(buffer.actions[t].double().numpy())
        assert not np.any(np.all(handed[t][~starts[t]] == measured[t][~starts[t]], axis=1))


def test_non_finite_loss_names_the_seed():
    policies = [make_policy(0), make_policy(1)]
    batches = [seed_batch(p, 0.0, s) for s, p in enumerate(policies)]
    batches[1]["advantages"][3] = float("nan")
    layout, w, norm = stack(policies)
    group = GroupUpdate(HP, None, 2, compile=False)
    keys = ("obs", "actions", "logprobs", "values", "advantages", "returns")
    batch = {k: torch.stack([b[k] for b in batches]) for k in keys}
    with pytest.raises(NonFiniteLossError, match=r"seed positions \[1\]"):
        group(w, torch.zeros_like(w), torch.zeros_like(w), 0, batch,
              torch.Generator().manual_seed(0), norm, 3e-4, layout)


def small_config(name="balanced", extra=()):
    return load_config(None if name is None else f"physafe/configs/{name}.yaml", [
        "total_steps=192", "ppo.num_steps=64", "ppo.num_minibatches=2",
        "ppo.update_epochs=2", "compile=false", "task.episode_seconds=3.0",
        "checkpoint_every=1", *extra])


def read(path):
    return path.read_text()


@pytest.mark.parametrize("name", ["balanced", "ppo_lagrangian", "adaptive", "shielded",
                                  "braking", "ekf_shielded"])
def test_train_group_run_dirs_resume_and_reproducibility(tmp_path, name):
    from physafe.evaluation.policy import load_policy

    extra = {"shielded": ["shield.enabled=true", "shield.margin_deg=20.0"],
             "braking": ["safety.terminal=braking", "safety.brake_steps=3"]}.get(name, [])
    if name == "ekf_shielded":  # the filter's rows are checkpointed with the env's
        from test_shield_model_file import _identified_with_noise

        (tmp_path / "id").mkdir()
        extra = ["shield.enabled=true", "shield.estimator=ekf",
                 f"shield.model_file={_identified_with_noise(tmp_path / 'id')}",
                 "task.obs_noise_std=[0.0035,0.017,2.0,2.0]"]
    cfg = small_config("balanced" if name in ("shielded", "braking", "ekf_shielded")
                       else name, extra)
    seeds = [3, 5]
    dirs = [tmp_path / "a" / f"seed_{s}" for s in seeds]
    rows = train_group(cfg, seeds, dirs, tmp_path / "a" / "group", progress=False)
    assert [r["update"] for r in rows] == [3, 3]
    for d, s in zip(dirs, seeds):
        assert json.loads((d / GROUP_FILE).read_text())["seeds"] == seeds
        assert load_config(d / "config.yaml").seed == s
        assert len(read(d / "progress.csv").splitlines()) == 4
        policy = load_policy(d)
        assert policy(torch.zeros(TASK.obs_dim).numpy()).shape == (2,)
    assert read(dirs[0] / "progress.csv") != read(dirs[1] / "progress.csv")
    if name == "shielded":  # a 20 deg margin (a 10 deg limit): the shield acts
        assert all(0 < r["shield_intervention_rate"] < 1 for r in rows)
    # interrupted after one update, then resumed: the same numbers as without the stop
    dirs_b = [tmp_path / "b" / f"seed_{s}" for s in seeds]
    train_group(cfg, seeds, dirs_b, tmp_path / "b" / "group", progress=False, max_updates=1)
    train_group(cfg, seeds, dirs_b, tmp_path / "b" / "group", progress=False)
    for da, db in zip(dirs, dirs_b):
        strip = [",".join(f for i, f in enumerate(line.split(",")) if i not in (14, 15, 16))
                 for line in read(da / "progress.csv").splitlines()]
        strip_b = [",".join(f for i, f in enumerate(line.split(",")) if i not in (14, 15, 16))
                   for line in read(db / "progress.csv").splitlines()]
        assert strip == strip_b  # every column but the timings
        pa = torch.load(da / "policy.pt", weights_only=False)["state_dict"]
        pb = torch.load(db / "policy.pt", weights_only=False)["state_dict"]
        assert all(torch.equal(pa[k], pb[k]) for k in pa)


def test_train_group_refusals(tmp_path):
    cfg = small_config()
    with pytest.raises(ConfigError, match="each seed at most once"):
        train_group(cfg, [1, 1], [tmp_path / "x", tmp_path / "y"], tmp_path / "g")
    with pytest.raises(ConfigError, match="run_dirs: 1 given for 2 seeds"):
        train_group(cfg, [1, 2], [tmp_path / "x"], tmp_path / "g")
    for override, field in (("ppo.num_envs=2", "ppo.num_envs"),
                            ("safety.batch_size=16", "safety.batch_size"),
                            ("ppo.target_kl=0.02", "ppo.target_kl")):
        assert field in group_unsupported(small_config(extra=[override]))
    assert group_unsupported(cfg) is None
    assert group_unsupported(small_config(extra=["safety.terminal=braking"])) is None
    assert group_unsupported(small_config(extra=["shield.enabled=true"])) is None
    # a directory holding a run trained alone is not silently taken over
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "policy.pt").write_bytes(b"x")
    with pytest.raises(ConfigError, match="trained alone"):
        train_group(cfg, [1], [alone], tmp_path / "g2", progress=False)
    # a group directory of other seeds is refused on resume
    train_group(cfg, [1], [tmp_path / "one"], tmp_path / "g3", progress=False,
                max_updates=1)
    with pytest.raises(ConfigError, match=r"holds the seed group \[1\], not \[2\]"):
        train_group(cfg, [2], [tmp_path / "two"], tmp_path / "g3", progress=False)
    assert not (tmp_path / "two").exists()


GROUP_TINY = ["compile=false", "ppo.num_steps=64", "ppo.num_minibatches=2",
              "ppo.update_epochs=1", "task.episode_seconds=3.0", "total_steps=128"]


def test_sweep_trains_seed_groups_and_keeps_earlier_single_runs(tmp_path):
    from physafe.studies.sweep import group_jobs, plan_jobs, sweep
    from physafe.training import train

    out = tmp_path / "out"
    jobs = plan_jobs(out, ["balanced", "balanced_braking"], 3, GROUP_TINY, eval_episodes=1,
                     config_overrides={"balanced_braking": [*GROUP_TINY,
                                                            "safety.batch_size=16"]})
    planned = group_jobs(out, jobs, 2)
    groups = [j for j in planned if "members" in j]
    # balanced: seeds 0-1 in a group, seed 2 (a group of one) alone; the subsampled
    # lookahead (not supported) alone
    assert [[m["seed"] for m in g["members"]] for g in groups] == [[0, 1]]
    assert sum("members" not in j for j in planned) == 4
    assert group_jobs(out, jobs, 1) == jobs
    with pytest.raises(ValueError, match="group_size = 0"):
        group_jobs(out, jobs, 0)
    # a run finished alone before stays alone; the rest of its chunk forms the group
    cfg = load_config(jobs[0]["config_path"], [*GROUP_TINY, "seed=0"])
    run0 = Path(jobs[0]["run_dir"])
    train(cfg, run0, progress=False)
    (run0 / "result.json").write_text("{}")
    planned = group_jobs(out, jobs[:3], 2)
    assert [("members" in j, j.get("seed")) for j in planned] == [(False, 0), (True, None)]
    assert [m["seed"] for m in planned[1]["members"]] == [1, 2]
    (run0 / "result.json").unlink()
    import shutil

    shutil.rmtree(run0)
    summary = sweep(out, configs=["balanced"], seeds=2, overrides=GROUP_TINY,
                    eval_episodes=1, controllers=(), workers=1, progress=False, group_size=2)
    assert len(summary["rows"]) >= 1
    for seed in (0, 1):
        result = json.loads((out / "runs" / "balanced" / f"seed_{seed}" /
                             "result.json").read_text())
        assert result["seed"] == seed and result["seed_group"] == [0, 1]
    assert (out / "groups" / "balanced_seeds_0-1" / "result.json").exists()
    assert json.loads((out / "meta.json").read_text())["group_size"] == 2


def test_cli_train_seeds_range(tmp_path):
    from physafe.cli import main, parse_seed_range

    assert parse_seed_range("0-3") == [0, 1, 2, 3]
    assert parse_seed_range("4,1") == [4, 1]
    with pytest.raises(SystemExit, match="--seeds '3-1'"):
        parse_seed_range("3-1")
    with pytest.raises(SystemExit, match="--seeds 'a'"):
        parse_seed_range("a")
    code = main(["train", "--config", "naive", "--seeds", "0-1", "--out", str(tmp_path),
                 "--no-progress", *[f"--set={item}" for item in GROUP_TINY]])
    assert code == 0
    assert json.loads((tmp_path / "seed_1" / GROUP_FILE).read_text())["seeds"] == [0, 1]
    assert (tmp_path / "group" / "checkpoint.pt").exists()


@pytest.mark.compile
def test_compiled_group_step_within_float_rounding_of_the_eager_one():
    """The compiled stack step (Inductor fuses and reorders) against the same function
    eagerly, with the lookahead in the graph (:func:`_check_compilers`)."""
    policies = [make_policy(0), make_policy(1)]
    batches = [seed_batch(p, 150.0, s) for s, p in enumerate(policies)]
    safety = SafetyLookahead(TASK, 150.0, 3, seed=5, screen=False)
    layout, w, norm = stack(policies)
    keys = ("obs", "actions", "logprobs", "values", "advantages", "returns",
            "physical_state", "reference_window", "first_obs_matches")
    batch = {k: torch.stack([b[k] for b in batches]) for k in keys}
    idx = torch.arange(STEPS // 2)
    inputs = GroupUpdate(HP, safety, 2, compile=False).aux_inputs(
        batch, idx, torch.tensor([150.0, 150.0]))  # the same draws for all
    _check_compilers(lambda **k: GroupUpdate(HP, safety, 2, **k),
                     (layout, w, torch.zeros_like(w), torch.zeros_like(w), batch, idx, norm,
                      inputs, None, adam_args()))


def _check_compilers(make, args):
    """The step of ``make(compile=..., compiler=...)`` on ``args``: each compiler within
    float32 rounding of the eager step (1e-5 relative; Inductor fuses and reorders), the
    static one really compiled (one signature, no fallback) and bit for bit Dynamo's (the
    same graph handed to Inductor)."""
    eager = make(compile=False)._step(*args)
    static_update = make(compile=True, compiler="static")
    static = static_update._step(*args)
    dynamo = make(compile=True, compiler="dynamo")._step(*args)
    for out in (static, dynamo):
        for got, want in zip(out[:3], eager[:3]):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    (fn, _layout), = static_update._step.compiled.values()
    assert len(fn.signatures) == 1 and not fn.state["failed"]
    for a, b in zip(static, dynamo):  # bit for bit (NaN: an unpenalised member's stats)
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)


# ------------------------------------------------------------------ mixed groups (lambda)

MIX_KEYS = ("obs", "actions", "logprobs", "values", "advantages", "returns",
            "physical_state", "reference_window", "first_obs_matches")


def _mixed_case(lams, order=None):
    """Members with lambdas ``lams``, member k with policy and data seed ``order[k]``."""
    order = list(range(len(lams))) if order is None else order
    policies = [make_policy(o) for o in order]
    batches = [seed_batch(p, lam, o) for o, p, lam in zip(order, policies, lams)]
    layout, w, norm = stack(policies)
    batch = {k: torch.stack([b[k] for b in batches]) for k in MIX_KEYS}
    return layout, w, norm, batch


@pytest.mark.parametrize("naive", [0, 1])
def test_mixed_group_unrolls_only_the_penalised_members(naive):
    """Members with lambda 0, 150, 1000 in one step (the naive one first: the others
    sliced; or in the middle: gathered by index): unrolling only the penalised members
    gives every member the parameters and statistics of unrolling all three with the
    naive member's lambda at 0 (whose term, 0 * L_Safety, has a zero gradient), on the
    same draws (the unrolled members' rows of the noise)."""
    order = [naive] + [s for s in range(3) if s != naive]
    lams = torch.tensor([0.0, 150.0, 1000.0])[torch.tensor(order).argsort()]
    on = [s for s in range(3) if s != naive]
    layout, w, norm, batch = _mixed_case(lams.tolist(), order)  # naive: policy 0
    safety = SafetyLookahead(TASK, 150.0, 3, seed=5, screen=False)
    idx = torch.randperm(STEPS, generator=torch.Generator().manual_seed(3))[:STEPS // 2]
    full = GroupUpdate(HP, safety, 3, compile=False)
    penalised = [s != naive for s in range(3)]
    part = GroupUpdate(HP, safety, 3, compile=False, penalised=penalised)
    assert full.unrolled is None and part.unrolled == on and part.measured == [naive]
    inputs = full.aux_inputs(batch, idx, lams)
    m = idx.shape[0]
    sub = dict(inputs, lam=lams[on],
               noise=inputs["noise"].reshape(3, m, 3, 2)[on].reshape(2 * m, 3, 2))
    zero = torch.zeros_like(w)
    ref = full._step(layout, w, zero, zero.clone(), batch, idx, norm, inputs, None,
                     adam_args())
    out = part._step(layout, w, zero, zero.clone(), batch, idx, norm, sub, None,
                     adam_args())
    for a, b in zip(out[:3], ref[:3]):
        torch.testing.assert_close(a, b, rtol=RTOL, atol=ATOL)
    names = part.names
    for k, name in enumerate(names):
        if name in ("safety_loss", "predicted_violation_rate"):  # naive: not unrolled
            assert math.isnan(float(out[3][naive, k]))
            torch.testing.assert_close(out[3][on, k], ref[3][on, k], rtol=1e-5, atol=1e-7)
        else:
            torch.testing.assert_close(out[3][:, k], ref[3][:, k], rtol=1e-5, atol=1e-7)
    assert float(out[3][naive, names.index("aux_actor_loss")]) == 0.0
    assert float(ref[3][on[1], names.index("aux_actor_loss")]) > 0.0  # the penalty acts
    # the naive member's predicted violations, measured without a graph (action_mode
    # mean: no draws) = what the full unroll reports for it
    mean_safety = SafetyLookahead(TASK, 150.0, 3, seed=5, screen=False, action_mode="mean")
    full_mean = GroupUpdate(HP, mean_safety, 3, compile=False)
    part_mean = GroupUpdate(HP, mean_safety, 3, compile=False, penalised=penalised)
    ref_mean = full_mean._step(layout, w, zero, zero.clone(), batch, idx, norm,
                               full_mean.aux_inputs(batch, idx, lams), None, adam_args())
    measured = part_mean.measure(layout, w, norm, batch, idx)
    for name in ("safety_loss", "predicted_violation_rate"):
        k = names.index(name)
        torch.testing.assert_close(measured[name][naive], ref_mean[3][naive, k], rtol=1e-5,
                                   atol=1e-7)
        assert math.isnan(float(measured[name][on[0]]))
    assert float(ref_mean[3][naive, names.index("predicted_violation_rate")]) > 0


def test_train_mixed_group_run_dirs_resume_and_refusals(tmp_path):
    cfgs = [small_config("naive"), small_config("balanced"), small_config("overpenalised")]
    members = [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1)]  # (configuration, seed)
    labels = [cfgs[c].name for c, _ in members]
    seeds = [s for _, s in members]
    member_cfgs = [cfgs[c] for c, _ in members]

    def dirs(root):
        return [root / label / f"seed_{s}" for label, s in zip(labels, seeds)]

    rows = train_group(member_cfgs, seeds, dirs(tmp_path / "a"), tmp_path / "a" / "g",
                       progress=False, labels=labels)
    assert [r["update"] for r in rows] == [3] * 5
    assert [r["safety_lambda"] for r in rows] == [0.0, 150.0, 1000.0, 0.0, 150.0]
    for d, label, s, c in zip(dirs(tmp_path / "a"), labels, seeds, member_cfgs):
        record = json.loads((d / GROUP_FILE).read_text())
        assert record["seeds"] == seeds and record["labels"] == labels
        saved = load_config(d / "config.yaml")
        assert (saved.name, saved.seed, saved.safety.lam) == (label, s, c.safety.lam)
    for r in rows:  # every member's predicted violations are logged
        assert 0.0 <= r["predicted_violation_rate"] <= 1.0
    # interrupted after one update and resumed: the same numbers
    train_group(member_cfgs, seeds, dirs(tmp_path / "b"), tmp_path / "b" / "g",
                progress=False, labels=labels, max_updates=1)
    train_group(member_cfgs, seeds, dirs(tmp_path / "b"), tmp_path / "b" / "g",
                progress=False, labels=labels)
    for da, db in zip(dirs(tmp_path / "a"), dirs(tmp_path / "b")):
        pa = torch.load(da / "policy.pt", weights_only=False)["state_dict"]
        pb = torch.load(db / "policy.pt", weights_only=False)["state_dict"]
        assert all(torch.equal(pa[k], pb[k]) for k in pa)
    # the same members under other labels are another group
    with pytest.raises(ConfigError, match=r"holds the seed group \[naive:0, balanced:0"):
        train_group(member_cfgs, seeds, dirs(tmp_path / "c"), tmp_path / "a" / "g",
                    progress=False, labels=["x", *labels[1:]])
    with pytest.raises(ConfigError, match="each seed at most once per configuration"):
        train_group(cfgs[:2], [0, 0], [tmp_path / "x", tmp_path / "y"], tmp_path / "g2",
                    labels=["naive", "naive"])
    with pytest.raises(ConfigError, match=r"only in name and safety.lam \(safety.horizon: "
                                          r"3 vs 6"):
        train_group([cfgs[1], small_config("balanced_h6")], [0, 0],
                    [tmp_path / "x", tmp_path / "y"], tmp_path / "g3")


def test_sweep_trains_a_mixed_group_and_reports_each_configuration(tmp_path):
    from physafe.studies.sweep import sweep

    out = tmp_path / "mix"
    summary = sweep(out, configs=["naive", "balanced"], seeds=2, overrides=GROUP_TINY,
                    eval_episodes=1, controllers=(), workers=1, progress=False,
                    group_size=30)
    groups = sorted(p.name for p in (out / "groups").iterdir())
    assert groups == ["naive+balanced_seeds_0-1"]
    results = [json.loads((out / "runs" / c / f"seed_{s}" / "result.json").read_text())
               for c in ("naive", "balanced") for s in (0, 1)]
    assert [(r["config"], r["seed"], r["lam"]) for r in results] == [
        ("naive", 0, 0.0), ("naive", 1, 0.0), ("balanced", 0, 150.0), ("balanced", 1, 150.0)]
    assert results[0]["seed_group"] == ["naive:0", "naive:1", "balanced:0", "balanced:1"]
    assert {row["config"] for row in summary["rows"]} >= {"naive", "balanced"}


@pytest.mark.compile
def test_compiled_mixed_group_step_within_float_rounding_of_the_eager_one():
    """The mixed group's compiled step (the penalised members gathered in the graph)
    against the same function eagerly (:func:`_check_compilers`)."""
    lams = torch.tensor([0.0, 150.0, 1000.0])
    layout, w, norm, batch = _mixed_case(lams.tolist())
    safety = SafetyLookahead(TASK, 150.0, 3, seed=5, screen=False)
    idx = torch.arange(STEPS // 2)
    penalised = [False, True, True]
    inputs = GroupUpdate(HP, safety, 3, compile=False, penalised=penalised).aux_inputs(
        batch, idx, lams)
    _check_compilers(lambda **k: GroupUpdate(HP, safety, 3, penalised=penalised, **k),
                     (layout, w, torch.zeros_like(w), torch.zeros_like(w), batch, idx, norm,
                      inputs, None, adam_args()))


def test_group_update_refuses_an_unknown_compiler():
    with pytest.raises(ValueError, match="compiler = 'jit': one of static, dynamo"):
        GroupUpdate(HP, None, 2, compiler="jit")
