"""The safety lookahead through an actuation delay of k steps (issue 20).

* its predicted trajectory is the delayed environment's: the k commands already sent act
  first, then the policy's, k steps late (the env's own queue, an independent
  implementation of the delay);
* the first k predicted states do not depend on the policy (zero gradient, by value) and
  the (k + 1)-th does;
* the training rollout stores each sample's queued commands: for k = 1, the previous
  step's clipped action, zeros at an episode's start; the single run and the seed group
  train on such a plant; a horizon that does not exceed the delay and the braking
  terminal are refused by field name.
"""

from __future__ import annotations

import pytest
import torch

from physafe.envs import BatchedAero2Env, make_task
from physafe.ppo import ActorCritic
from physafe.safety import SafetyLookahead
from physafe.safety.lookahead import delay_extras

TINY = ["compile=false", "ppo.num_envs=4", "ppo.num_steps=64", "ppo.num_minibatches=2",
        "ppo.update_epochs=1", "task.episode_seconds=3.0", "total_steps=256",
        "task.delay_steps=1"]


def make_policy(task, scale=1.0, seed=0):
    torch.manual_seed(seed)
    policy = ActorCritic(task.obs_dim, 2)
    with torch.no_grad():
        policy.actor[-1].weight.mul_(scale)
    return policy


@pytest.mark.parametrize("delay,horizon", [(1, 3), (2, 3), (1, 5)])
def test_delayed_unroll_equals_the_delayed_env(delay, horizon):
    """From a mid-episode state with commands in the queue, the lookahead (mean actions)
    predicts the states the delayed float32 env produces when it is sent the policy's
    actions on its own observations."""
    n = 8
    task = make_task(delay_steps=delay)
    env = BatchedAero2Env(n, task, seed=3)
    env.reset(seed=3)
    g = torch.Generator().manual_seed(2)
    for _ in range(40):
        env.step(torch.rand(n, 2, generator=g) * 2 - 1)
    pending = env.pending_commands
    assert pending.shape == (n, delay, 2) and pending.abs().min() > 0  # real commands
    policy = make_policy(task, scale=300.0)  # saturating actions, as the env clips them
    look = SafetyLookahead(task, lam=1.0, horizon=horizon, action_mode="mean")
    x0 = env.physical_state
    window = env.reference_windows(horizon + task.preview + 1)
    with torch.no_grad():
        states, _ = look.unroll(policy, x0, window, pending=pending)
        undelayed, _ = look.unroll(policy, x0, window)
    for h in range(horizon):
        with torch.no_grad():
            env.step(policy.actor_params(env.observation())[0])
        torch.testing.assert_close(states[:, h], env.physical_state, rtol=1e-5, atol=1e-5)
    # the delay matters: ignoring it predicts another trajectory
    assert (undelayed[:, -1, 0] - states[:, -1, 0]).abs().max() > 1e-3


def test_the_first_k_predicted_states_do_not_depend_on_the_policy():
    """k = 2, H = 3: d theta_h / d(actor) is exactly zero for h = 0, 1 (the queued
    commands act) and nonzero for h = 2 (the policy's first action)."""
    task = make_task(delay_steps=2)
    policy = make_policy(task)
    look = SafetyLookahead(task, lam=1.0, horizon=3, action_mode="mean")
    x0 = torch.tensor([[0.3, 0.5, 100.0, -80.0]])
    window = torch.full((1, 3 + task.preview + 1), 0.2)
    pending = torch.tensor([[[0.5, -0.5], [0.25, 0.0]]])
    states, _ = look.unroll(policy, x0, window, pending=pending)
    for h, moves in ((0, False), (1, False), (2, True)):
        grads = torch.autograd.grad(states[0, h, 0], list(policy.actor.parameters()),
                                    retain_graph=True, allow_unused=True)
        total = sum(float(g.abs().sum()) for g in grads if g is not None)
        assert (total > 0) is moves, (h, total)
    # the queued commands are what acts first: the same as the undelayed unroll whose
    # first two actions are those commands (a policy that outputs them exactly)


def test_lookahead_refuses_pending_commands_as_long_as_the_horizon():
    task = make_task(delay_steps=3)
    look = SafetyLookahead(task, lam=1.0, horizon=3, action_mode="mean")
    with pytest.raises(ValueError, match="horizon H = 3 must exceed the delay"):
        look.unroll(make_policy(task), torch.zeros(1, 4), torch.zeros(1, 8),
                    pending=torch.zeros(1, 3, 2))


def test_delay_extras_refuses_a_short_horizon_and_the_braking_terminal():
    from physafe.safety import BrakingLookahead

    task = make_task(delay_steps=2)
    env = BatchedAero2Env(1, task)
    assert delay_extras(SafetyLookahead(task, 1.0, horizon=3), env) == {
        "pending_commands": (2, 2)}
    assert delay_extras(None, env) == {}
    assert delay_extras(SafetyLookahead(make_task(), 1.0), BatchedAero2Env(1)) == {}
    with pytest.raises(ValueError, match=r"safety.horizon = 2: must exceed .* delay of 2"):
        delay_extras(SafetyLookahead(task, 1.0, horizon=2), env)
    with pytest.raises(ValueError, match="safety.brake_steps = 10: the braking terminal"):
        delay_extras(BrakingLookahead(task, 1.0, horizon=3), env)


def _check_stored_commands(batch_actions, pending, starts):
    """k = 1: each sample's queued command is the previous step's clipped action of its
    env, zero at an episode's first step. (T, N, 2), (T, N, 1, 2), (T, N)."""
    expected = torch.zeros_like(pending[:, :, 0])
    expected[1:] = batch_actions[:-1].clamp(-1.0, 1.0)
    expected[starts.bool()] = 0.0
    torch.testing.assert_close(pending[:, :, 0], expected, rtol=1e-6, atol=1e-7)


def test_training_rollout_stores_the_queued_commands():
    from physafe.config import builtin_config_path, load_config
    from physafe.ppo import RolloutBuffer
    from physafe.training.trainer import build_env, build_safety, collect_rollout

    cfg = load_config(builtin_config_path("balanced"), TINY)
    env = build_env(cfg)
    safety = build_safety(cfg, env)
    extras = {"physical_state": (4,), "reference_window": (safety.window_length,),
              **delay_extras(safety, env)}
    buffer = RolloutBuffer(64, 4, env.obs_dim, 2, extras)
    policy = make_policy(env.task if hasattr(env, "task") else make_task(), scale=50.0)
    obs = env.reset(seed=0)
    collect_rollout(env, policy, buffer, obs, torch.ones(4), 0.99, safety.window_length)
    _check_stored_commands(buffer.actions, buffer.extras["pending_commands"], buffer.starts)
    assert buffer.starts[1:].any()  # an episode ended inside the rollout (3 s episodes)


@pytest.mark.parametrize("group", [False, True])
def test_training_on_a_delayed_plant_runs_the_lookahead_through_the_delay(tmp_path, group):
    """A balanced run (alone, and a seed group of 2) on a plant with a 1-step delay trains
    and logs a finite safety loss; the lookahead saw the queued commands (its buffer field)."""
    from physafe.config import builtin_config_path, load_config

    cfg = load_config(builtin_config_path("balanced"),
                      TINY + (["ppo.num_envs=1"] if group else []))
    if group:
        from physafe.training.group import train_group

        rows = train_group(cfg, [0, 1], [tmp_path / "s0", tmp_path / "s1"],
                           tmp_path / "group", progress=False)
        assert all(torch.isfinite(torch.tensor(r["safety_loss"])) for r in rows)
    else:
        from physafe.training.trainer import train_physafe

        summary = train_physafe(cfg, tmp_path / "run", progress=False)
        assert summary is not None
        text = (tmp_path / "run" / "progress.csv").read_text().splitlines()
        column = text[0].split(",").index("safety_loss")
        assert all(float(line.split(",")[column]) >= 0 for line in text[1:])


def test_group_rollout_stores_the_queued_commands():
    """The seed group's rollout (the policy inside the env's step graph) stores each
    sample's queued command: the previous step's clipped action of its env."""
    from physafe.ppo import RolloutBuffer
    from physafe.ppo.fused import FusedUpdate
    from physafe.training.group import GroupUpdate, collect_group_rollout

    task = make_task(delay_steps=1, episode_seconds=3.0)
    env = BatchedAero2Env(2, task, seed=0)
    policies = [make_policy(task, scale=50.0, seed=s) for s in (0, 1)]
    layout = FusedUpdate.layout(policies[0])
    w = torch.stack([torch.cat([p.detach().reshape(-1) for p in pol.parameters()])
                     for pol in policies])
    safety = SafetyLookahead(task, 1.0, horizon=3)
    extras = {"physical_state": (4,), "reference_window": (safety.window_length,),
              **delay_extras(safety, env)}
    buffer = RolloutBuffer(64, 2, env.obs_dim, 2, extras)
    obs = env.reset(seed=0)
    collect_group_rollout(env, layout, GroupUpdate.split(layout, w), None, buffer, obs,
                          torch.ones(2), 0.99, safety.window_length, [[], []], [[], []])
    _check_stored_commands(buffer.actions, buffer.extras["pending_commands"], buffer.starts)
    assert buffer.starts[1:].any()


def test_eager_fused_and_group_losses_all_see_the_queued_commands():
    """lam * L_Safety of one minibatch with queued commands (k = 1): the eager lookahead,
    the fused step's loss and the seed group's loss (one member) agree, and each differs
    from the same minibatch without the commands (the field is really read)."""
    task = make_task(delay_steps=1)
    look = SafetyLookahead(task, 150.0, 3, action_mode="mean", screen=False)
    policy = make_policy(task, scale=80.0)
    g = torch.Generator().manual_seed(4)
    m = 64
    x0 = torch.stack([0.40 + 0.1 * torch.rand(m, generator=g),
                      0.5 + torch.rand(m, generator=g),
                      400 * torch.rand(m, generator=g) - 200,
                      400 * torch.rand(m, generator=g) - 200], dim=1)
    window = torch.full((m, look.window_length), 0.3)
    pending = 2 * torch.rand(m, 1, 2, generator=g) - 1
    fused, group = look.fused_loss_function(), look.fused_group_loss_function()

    def losses(with_pending):
        mb = {"physical_state": x0, "reference_window": window}
        if with_pending:
            mb["pending_commands"] = pending
        eager, _ = look(policy, mb)
        with torch.no_grad():
            obs = torch.zeros(m, task.obs_dim)  # not reused (reuse False): any values
            mean, std = policy.actor_params(obs)
        inputs = {"keep": None, "rows": None, "empty": False, "noise": None,
                  "reuse": False, "scale": look._scale}
        one, _ = fused(policy, {**mb, "actor_mean": mean, "actor_std": std}, inputs)
        stacked = {k: v[None] for k, v in mb.items()}
        inputs = {"noise": None, "reuse": False, "scale": look._scale,
                  "lam": torch.tensor([150.0])}
        per_seed, _ = group(policy, {**stacked, "actor_mean": mean[None],
                                     "actor_std": std[None]}, inputs)
        return float(eager.detach()), float(one.detach()), float(per_seed[0].detach())

    delayed, undelayed = losses(True), losses(False)
    assert delayed[0] > 0 and undelayed[0] > 0
    for values in (delayed, undelayed):
        assert values[1] == pytest.approx(values[0], rel=1e-6)
        assert values[2] == pytest.approx(values[0], rel=1e-6)
    assert abs(delayed[0] - undelayed[0]) > 1e-3 * undelayed[0]


def test_a_lookahead_model_with_another_delay_than_the_plant_is_refused(tmp_path):
    """safety.model_params recording delay_steps 2 on a plant with delay 1: refused,
    naming both (the lookahead unrolls the plant's own queue)."""
    from physafe.config import builtin_config_path, load_config
    from physafe.dynamics import Aero2Params
    from physafe.identification.params_io import save_params_yaml
    from physafe.training.trainer import train_physafe

    path = save_params_yaml(Aero2Params(), tmp_path / "params.yaml", delay_steps=2)
    cfg = load_config(builtin_config_path("balanced"),
                      TINY + [f"safety.model_params={path}"])
    with pytest.raises(ValueError, match="records an actuation delay of 2 steps, the "
                                         r"training plant \(task.delay_steps\) one of 1"):
        train_physafe(cfg, tmp_path / "run", progress=False)
    env = BatchedAero2Env(1, make_task(delay_steps=1))
    look = SafetyLookahead(make_task(delay_steps=1), 1.0)
    assert delay_extras(look, env, model_delay=1) == {"pending_commands": (1, 2)}


def test_through_delay_false_trains_as_if_undelayed():
    """safety.through_delay = false: no queued-commands field (the lookahead as if the
    plant had none), the horizon check and the braking refusal then do not apply."""
    from physafe.safety import BrakingLookahead

    task = make_task(delay_steps=2)
    env = BatchedAero2Env(1, task)
    assert delay_extras(SafetyLookahead(task, 1.0, horizon=2), env, through=False) == {}
    assert delay_extras(BrakingLookahead(task, 1.0, horizon=3), env, through=False) == {}
