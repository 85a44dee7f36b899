"""The batched env's whole step compiled as one graph (``compile=True``) against the eager
step it is compiled from, over whole episodes with auto-resets, for the nominal plant and
for one with every plant effect (noise, delay, dead zone, friction, quadratic thrust); plus
the device option (CUDA cases skip without a GPU)."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from physafe.envs import BatchedAero2Env
from physafe.envs.device import check_device

N = 64
THETA_TOL = 2e-5  # rad: float32 rounding of the two kernels, amplified over 300 steps


def _pair(options):
    from torch._dynamo.utils import counters

    eager = BatchedAero2Env(N, seed=3, **options)
    fused = BatchedAero2Env(N, seed=3, compile=True, **options)
    counters.clear()
    return eager, fused, counters


@pytest.mark.compile
@pytest.mark.slow
@pytest.mark.parametrize("options", [
    {"initial_state": "random"},
    {"mismatch": "severe", "mismatch_seed": 1, "reference": "scurve"},
])
def test_compiled_step_follows_eager_over_whole_episodes(options):
    eager, fused, counters = _pair(options)
    assert eager.plant.noisy == fused.plant.noisy == ("mismatch" in options)
    torch.testing.assert_close(fused.reset(seed=3), eager.reset(seed=3), rtol=0, atol=0)
    steps = int(eager.episode_steps * 1.3)  # one whole episode, a reset, part of the next
    g = torch.Generator().manual_seed(1)
    actions = (torch.rand(steps, N, 2, generator=g) * 2 - 1) * 1.3  # some saturate
    worst = {"theta": 0.0, "state": 0.0, "obs": 0.0, "reward": 0.0, "return": 0.0}
    resets = 0
    with warnings.catch_warnings():
        # a failed compile falls back to eager with this warning: here it must fail
        warnings.filterwarnings("error", message=".*compile failed")
        for a in actions:
            o_e, r_e, te_e, tr_e, i_e = eager.step(a)
            o_f, r_f, te_f, tr_f, i_f = fused.step(a)
            assert torch.equal(tr_e, tr_f) and torch.equal(te_e, te_f)
            assert torch.equal(i_e["reference"], i_f["reference"])
            torch.testing.assert_close(i_f["voltage"], i_e["voltage"], rtol=0, atol=1e-6)
            x_e, x_f = i_e["physical_state"], i_f["physical_state"]
            scale = eager.scale[:4]
            worst["theta"] = max(worst["theta"], float((x_e[:, 0] - x_f[:, 0]).abs().max()))
            worst["state"] = max(worst["state"], float(((x_e - x_f) * scale).abs().max()))
            worst["obs"] = max(worst["obs"], float((i_e["final_obs"] - i_f["final_obs"])
                                                   .abs().max()))
            worst["reward"] = max(worst["reward"], float((r_e - r_f).abs().max()))
            # the cost is a threshold: equal wherever theta is not within rounding of it
            clear = (x_e[:, 0].abs() - eager.task.theta_max).abs() > THETA_TOL
            assert torch.equal(i_e["cost"][clear], i_f["cost"][clear])
            if bool(tr_e.any()):
                resets += 1
                worst["return"] = max(worst["return"], float(
                    (i_e["episode_return"] - i_f["episode_return"]).abs().max()))
                assert torch.equal(i_e["episode_cost"], i_f["episode_cost"])
                # the new episodes start from the same draws: exactly equal
                assert torch.equal(o_e, o_f)
                assert torch.equal(eager.physical_state, fused.physical_state)
    # Inductor really compiled the step (compile_static: one signature, no fallback)
    assert len(fused._step.signatures) >= 1 and not fused._step.state["failed"]
    assert resets == 1
    assert (actions.abs() > 1).any() and eager.task.theta_max > 0
    assert worst["theta"] < THETA_TOL, worst
    assert worst["state"] < 1e-5 and worst["obs"] < 1e-5, worst
    assert worst["reward"] < 1e-5 and worst["return"] < 1e-3, worst


def test_non_finite_action_refused_before_anything_changes():
    env = BatchedAero2Env(3, mismatch="severe", seed=0, episode_seconds=1.0)
    env.reset(seed=0)
    env.step(torch.full((3, 2), 0.5))
    before = env.state_dict()
    bad = torch.tensor([[0.1, 0.2], [float("nan"), 0.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match="NaN or infinite"):
        env.step(bad)
    after = env.state_dict()
    for key, value in before.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, after[key]), key
    with pytest.raises(ValueError, match=r"shape \(3,\): expected \(3, 2\)"):
        env.step(torch.zeros(3))


def test_state_dict_keeps_the_public_layout():
    env = BatchedAero2Env(5, mismatch="severe", seed=1)
    env.reset(seed=1)
    env.step(torch.full((5, 2), 0.3))
    state = env.state_dict()
    assert state["x"].shape == (5, 4) and state["noise"].shape == (5, 4)
    assert state["pending"].shape == (5, env.plant.delay_steps, 2)
    torch.testing.assert_close(state["x"], env.physical_state)
    # the pending command is the one just sent: V = v_max * 0.3 on both rotors
    torch.testing.assert_close(state["pending"][:, -1], torch.full((5, 2), 0.3 * 24.0))


def test_device_option_refused_clearly():
    assert check_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"device = 'tpu'"):
        check_device("tpu")
    with pytest.raises(ValueError, match=r"device = 'meta'.*allowed 'cpu', 'cuda'"):
        BatchedAero2Env(2, device="meta")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device = 'cuda': CUDA is not available"):
            BatchedAero2Env(2, device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_env_follows_cpu_env():
    cpu = BatchedAero2Env(16, dtype=torch.float64, seed=2, mismatch="severe")
    gpu = BatchedAero2Env(16, dtype=torch.float64, seed=2, mismatch="severe", device="cuda")
    torch.testing.assert_close(gpu.reset(seed=2).cpu(), cpu.reset(seed=2))
    g = torch.Generator().manual_seed(0)
    for _ in range(int(cpu.episode_steps * 1.2)):
        a = torch.rand(16, 2, generator=g, dtype=torch.float64) * 2 - 1
        o_c, r_c, _, t_c, i_c = cpu.step(a)
        o_g, r_g, _, t_g, i_g = gpu.step(a.cuda())
        assert o_g.device.type == "cuda" and i_g["physical_state"].device.type == "cuda"
        torch.testing.assert_close(o_g.cpu(), o_c, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(r_g.cpu(), r_c, rtol=1e-9, atol=1e-9)
        assert torch.equal(t_g.cpu(), t_c)
    assert math.isfinite(float(i_g["episode_return"].sum()))


def test_no_tensor_is_created_on_a_hidden_default_device():
    """Every tensor the env step, its resets and the lookahead create is placed on purpose:
    with the default device set to ``meta`` a factory call without a device would make a
    meta tensor, and the first operation mixing it with the CPU tensors raises. (No GPU
    here: this is the CPU-side audit of ``device="cuda"``.)"""
    from physafe.ppo.policy import ActorCritic
    from physafe.safety import SafetyLookahead

    env = BatchedAero2Env(4, mismatch="severe", seed=0, episode_seconds=0.3,
                          initial_state="random")
    policy = ActorCritic(env.obs_dim, 2)
    look = SafetyLookahead(env.task, 150.0, horizon=3, batch_size=3)
    env.reset(seed=0)
    with torch.device("meta"):
        for _ in range(4):  # crosses an auto-reset (episodes of 3 steps)
            obs, reward, *_ = env.step(torch.full((4, 2), 0.9, device="cpu"))
        batch = {"physical_state": env.physical_state + torch.tensor(
                     [0.5, 1.0, 0.0, 0.0], device="cpu"),
                 "reference_window": env.reference_windows(look.window_length),
                 "obs": obs}
        loss, stats = look(policy, batch)
        loss.backward()
    assert obs.device.type == reward.device.type == loss.device.type == "cpu"
    assert stats["safety_loss"] > 0  # the unroll really ran (0.5 rad, 1 rad/s: violates)
    assert policy.actor[0].weight.grad is not None


SMALL_RUN = ["ppo.num_envs=16", "ppo.num_steps=32", "ppo.num_minibatches=2",
             "ppo.update_epochs=2", "task.episode_seconds=2.0", "safety.lam=150",
             "total_steps=1024"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present: nothing to refuse")
def test_training_on_cuda_refused_clearly_without_it(tmp_path):
    from physafe.config import ConfigError, load_config
    from physafe.training import train

    cfg = load_config(None, [*SMALL_RUN, "device=cuda"])
    with pytest.raises(ConfigError, match=r"device = 'cuda': CUDA is not available"):
        train(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()  # refused before anything was written
    with pytest.raises(ConfigError, match=r"device = 'tpu'.*allowed"):
        load_config(None, ["device=tpu"])


def test_rollout_and_update_create_no_tensor_on_a_hidden_device():
    """The training loop's rollout and PPO update (with the lookahead) under default device
    ``meta``, as in :func:`test_no_tensor_is_created_on_a_hidden_default_device`."""
    from physafe.config import load_config
    from physafe.ppo.buffer import RolloutBuffer
    from physafe.ppo.ppo import ppo_update
    from physafe.training.trainer import (
        _hyperparameters,
        build_env,
        build_policy,
        build_safety,
        collect_rollout,
    )

    cfg = load_config(None, SMALL_RUN)
    env = build_env(cfg)
    policy = build_policy(cfg, env.obs_dim, 2)
    safety = build_safety(cfg, env)
    buffer = RolloutBuffer(32, 16, env.obs_dim, 2, {"physical_state": (4,),
                           "reference_window": (safety.window_length,)}, device="cpu")
    obs, start = env.reset(seed=0), torch.ones(16, device="cpu")
    optimizer = torch.optim.SGD(policy.parameters(), lr=1e-3)
    shuffle = torch.Generator().manual_seed(0)
    returns = []
    with torch.device("meta"):
        obs, start = collect_rollout(env, policy, buffer, obs, start, 0.99,
                                     safety.window_length, returns)
        adv, targets = buffer.compute_advantages(policy.value(obs).detach(), start, 0.99,
                                                 0.95)
        batch = buffer.flatten(adv, targets)
        batch["could_violate"] = safety.screen(batch["physical_state"])
        stats = ppo_update(policy, optimizer, batch, _hyperparameters(cfg), shuffle, safety)
    assert returns and all(math.isfinite(r) for r in returns)  # episodes of 20 steps ended
    assert math.isfinite(stats["safety_loss"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_training_on_cuda_runs_and_its_policy_loads_on_the_cpu(tmp_path):
    from physafe.config import load_config
    from physafe.training import train

    row = train(load_config(None, [*SMALL_RUN, "device=cuda"]), tmp_path / "run",
                progress=False)
    assert math.isfinite(row["episode_return_mean"]) and math.isfinite(row["safety_loss"])
    saved = torch.load(tmp_path / "run" / "policy.pt", weights_only=False)
    assert all(v.device.type == "cpu" for v in saved["state_dict"].values())


@pytest.mark.compile
@pytest.mark.slow
def test_compiled_unroll_matches_eager_loss_and_gradient():
    """``SafetyLookahead(compile=True)`` runs the whole unroll (policy, clip, RK4) as one
    dynamic-shape graph: same loss and gradient as the eager unroll up to float rounding,
    for two batch sizes without a second graph; PPO's h = 0 output reused as in training."""
    from torch._dynamo.utils import counters

    from physafe.envs.task import make_task, observe
    from physafe.ppo.policy import ActorCritic
    from physafe.safety import SafetyLookahead

    task = make_task()
    policy = ActorCritic(task.obs_dim, 2)  # the training configs' network
    scale = torch.as_tensor(task.obs_scale(), dtype=torch.float32)
    eager = SafetyLookahead(task, 150.0, 3, seed=1, screen=False)
    compiled = SafetyLookahead(task, 150.0, 3, seed=1, screen=False, compile=True)
    g = torch.Generator().manual_seed(0)

    def loss_and_grads(look, n):
        x0 = torch.stack([(torch.rand(n, generator=g) * 2 - 1) * 0.6,
                          torch.randn(n, generator=g), torch.randn(n, generator=g) * 100,
                          torch.randn(n, generator=g) * 100], dim=1)
        window = (torch.rand(n, look.window_length, generator=g) * 2 - 1) * 0.7
        obs = observe(x0, window[:, :task.preview + 1], scale)
        policy.zero_grad()
        dist = policy.distribution(obs)  # as ppo_update hands it over
        batch = {"physical_state": x0, "reference_window": window, "obs": obs,
                 "actor_mean": dist.loc, "actor_std": dist.scale}
        loss, _ = look(policy, batch)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in policy.actor.parameters()]

    counters.clear()
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*compile failed")
        for n in (300, 77):
            state = g.get_state()
            loss_c, grads_c = loss_and_grads(compiled, n)
            g.set_state(state)
            loss_e, grads_e = loss_and_grads(eager, n)
            assert loss_e > 0  # states near the limit: the penalty is live
            assert any(bool(a.abs().sum() > 0) for a in grads_c)  # and reaches the actor
            torch.testing.assert_close(loss_c, loss_e, rtol=1e-5, atol=0)
            for a, b in zip(grads_c, grads_e):
                torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    graphs = counters["stats"]["unique_graphs"]
    assert 1 <= graphs <= 2, graphs  # one dynamic graph (dynamo may specialise once first)

    # as trained: the compiled screen (its own float64 micro-step graph) picks the samples
    # to unroll; the loss is the unscreened eager one's, the gradient up to rounding
    screened = SafetyLookahead(task, 150.0, 3, seed=1, compile=True)
    unscreened = SafetyLookahead(task, 150.0, 3, seed=1, screen=False)  # same noise stream
    for n in (300, 77):
        state = g.get_state()
        loss_s, grads_s = loss_and_grads(screened, n)
        g.set_state(state)
        loss_e, grads_e = loss_and_grads(unscreened, n)
        torch.testing.assert_close(loss_s, loss_e, rtol=1e-5, atol=0)
        for a, b in zip(grads_s, grads_e):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    skipped, seen = screened.screened
    assert 0 < skipped < seen  # the screen did skip samples, and not all of them
