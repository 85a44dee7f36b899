"""The one-environment rollout on Python floats (physafe.training.rollout, physafe.envs.scalar)
against the tensor path.

* :class:`ScalarStepper` against ``BatchedAero2Env(dtype=float64)`` step by step, with
  resets, every optional effect of the model switched on: float64 rounding (relative 1e-12
  on the state, 1 float32 ulp on the observation), the same reset draws.
* :func:`collect_rollout_scalar` against the reference rollout of ``tests/test_rollout.py``
  on the float32 env that training uses: every buffer field within float32 rounding of
  the physics (the tolerances below), the start flags, costs and the consumption of both
  random generators exactly equal.
* The trainer's choice (``scalar_rollout``) and a refused impossible request.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_rollout import buffer_fields, make_case, reference_rollout

from physafe.envs import BatchedAero2Env, make_task
from physafe.envs.scalar import ScalarStepper, scalar_supported
from physafe.training.rollout import collect_rollout_scalar

# every optional effect of the model on (reverse thrust, Coulomb friction, rotor-1
# asymmetry, dead zone), so the stepper runs every branch of the one integrator
EFFECTS = {"reverse_thrust_ratio": 0.6, "Dc": 0.002, "K1_scale": 0.9, "tau1_scale": 1.2,
           "v_deadzone": 0.3}
# targets that change every 1-3 steps, so a window shifted by one step differs
JUMPY = {"hold_seconds": (0.1, 0.3), "transition_seconds": 0.0}


def test_stepper_equals_the_float64_batched_env():
    task = make_task(episode_seconds=0.7, initial_state="random", params=EFFECTS, **JUMPY)
    ref_env = BatchedAero2Env(1, task, dtype=torch.float64, seed=4)
    env = BatchedAero2Env(1, task, dtype=torch.float64, seed=4)
    ref_obs, obs = ref_env.reset(seed=4), env.reset(seed=4)
    assert torch.equal(obs, ref_obs)
    sim = ScalarStepper(env)
    assert np.array_equal(sim.observation(), ref_obs[0].numpy().astype(np.float32))
    gen = torch.Generator().manual_seed(0)
    ended = 0
    for _ in range(30):  # 7-step episodes: 4 resets
        a = torch.rand(1, 2, generator=gen, dtype=torch.float64) * 3 - 1.5  # some clipped
        assert np.allclose(sim.x, ref_env.physical_state[0].numpy(), rtol=1e-12, atol=1e-12)
        assert np.array_equal(sim.window(4), ref_env.reference_windows(4)[0].numpy())
        o, reward, cost, truncated = sim.step(*a[0].tolist())
        r_obs, r_reward, _, r_trunc, info = ref_env.step(a)
        assert truncated == bool(r_trunc[0])
        assert reward == pytest.approx(float(r_reward[0]), rel=1e-12, abs=1e-12)
        assert cost == float(info["cost"][0])
        assert np.allclose(o, info["final_obs"][0].numpy().astype(np.float32), rtol=1.2e-7,
                           atol=1e-7)
        if truncated:
            ended += 1
            assert sim.ret == pytest.approx(float(info["episode_return"][0]), rel=1e-12)
            sim.reset()
            assert np.array_equal(sim.observation(), r_obs[0].numpy().astype(np.float32))
    assert ended == 4
    sim.sync()  # the env's own state and generator continue as the reference's
    assert torch.allclose(env.physical_state, ref_env.physical_state, rtol=1e-12, atol=1e-12)
    assert torch.equal(env.time_index, ref_env.time_index)
    assert torch.equal(env.state_dict()["generator"], ref_env.state_dict()["generator"])
    assert torch.equal(env.state_dict()["ref"], ref_env.state_dict()["ref"])


def test_stepper_refuses_a_non_finite_command_before_changing_anything():
    sim = ScalarStepper(BatchedAero2Env(1, seed=0))
    sim.env.reset(seed=0)
    sim.load()
    before = (sim.x, sim.t, sim.ret)
    with pytest.raises(ValueError, match="NaN or infinite"):
        sim.step(float("nan"), 0.0)
    assert (sim.x, sim.t, sim.ret) == before


@pytest.mark.parametrize("env_kwargs", [
    {"num_envs": 2}, {"num_envs": 1, "obs_noise_std": (0.01, 0.0, 0.0, 0.0)},
    {"num_envs": 1, "delay_steps": 1},
])
def test_unsupported_envs_are_refused(env_kwargs):
    n = env_kwargs.pop("num_envs")
    env = BatchedAero2Env(n, make_task(**env_kwargs))
    assert not scalar_supported(env)
    with pytest.raises(ValueError, match="num_envs = 1"):
        ScalarStepper(env)


# Tolerances of the scalar rollout against the float32 tensor env (float64 physics against
# float32: the state differs by float32 rounding, ~1e-7 relative per step, carried through
# the closed loop over 80 steps). Measured maxima (this machine): obs 6e-8, actions 6e-8,
# log-probabilities 1.2e-7, rewards 9.5e-7, values 2.9e-6, cost values 6.8e-6, physical
# state 3.1e-5 (rotor speeds), reference windows 0.
ATOL = {"obs": 1e-6, "actions": 1e-6, "logprobs": 1e-5, "rewards": 1e-5, "values": 2e-5,
        "cost_values": 5e-5, "cost_bootstrap": 5e-5, "extras.reference_window": 0.0,
        # rotor speeds of a few hundred rad/s: one float32 ulp there is 3e-5 rad/s
        "extras.physical_state": 1e-4}


@pytest.mark.parametrize("case", [
    {"num_envs": 1, **JUMPY},  # normalised observations, tanh, safety extras
    {"num_envs": 1, "normalize": False, "activation": "relu", "window": None},
    {"num_envs": 1, "cost_critic": True, **JUMPY},  # PPO-Lagrangian: cost values, bootstrap
])
def test_scalar_rollout_equals_the_tensor_rollout_within_float32_rounding(case):
    results = []
    for fn in ("reference", "scalar"):
        env, policy, buf = make_case(**case)
        obs, start = env.reset(seed=11), torch.ones(1)
        torch.manual_seed(5)
        returns, costs = [], []
        window = buf.extras["reference_window"].shape[-1] if buf.extras else None
        for _ in range(2):  # a second rollout continues from the returned obs/start
            if fn == "reference":
                obs, start = reference_rollout(env, policy, buf, obs, start, 0.97, window,
                                               returns, costs)
            else:
                obs, start = collect_rollout_scalar(env, policy, buf, obs, start, 0.97,
                                                    window, returns, costs)
        results.append({**{k: v.clone() for k, v in buffer_fields(buf).items()},
                        "obs_out": obs, "start_out": start, "returns": returns,
                        "costs_list": costs, "rng": torch.get_rng_state(),
                        "env": env.state_dict()})
    ref, new = results
    assert ref.keys() == new.keys()
    assert len(ref["returns"]) >= 8  # 5-step episodes: truncations and bootstraps ran
    for key in ("starts", "costs", "start_out", "rng"):
        assert torch.equal(ref[key], new[key]), key
    assert ref["costs_list"] == new["costs_list"]
    assert np.allclose(ref["returns"], new["returns"], rtol=0, atol=2e-5)
    assert torch.equal(ref["env"]["generator"], new["env"]["generator"])
    assert torch.equal(ref["env"]["t"], new["env"]["t"])
    assert torch.allclose(ref["env"]["x"], new["env"]["x"], rtol=0, atol=2e-4)
    assert torch.allclose(ref["obs_out"], new["obs_out"], rtol=0, atol=ATOL["obs"])
    if "cost_bootstrap" in ref:
        assert (ref["cost_bootstrap"] != 0).any()
    for key in buffer_fields_names(ref):
        diff = (ref[key] - new[key]).abs().max().item()
        assert ref[key].dtype == new[key].dtype and diff <= ATOL[key], (key, diff)


def buffer_fields_names(result: dict) -> list[str]:
    return [k for k in ("obs", "actions", "logprobs", "rewards", "values", "cost_values",
                        "cost_bootstrap", "extras.physical_state", "extras.reference_window")
            if k in result]


def test_trainer_uses_the_scalar_rollout_where_it_applies():
    from physafe.config import ConfigError, TrainConfig
    from physafe.training.trainer import build_env, build_shield, use_scalar_rollout

    def cfg(**kw):
        return TrainConfig(**kw)

    one = cfg(ppo={"num_envs": 1, "num_steps": 64, "num_minibatches": 4})
    many = cfg(ppo={"num_envs": 2, "num_steps": 64, "num_minibatches": 4})
    assert use_scalar_rollout(one, build_env(one), None)
    assert not use_scalar_rollout(many, build_env(many), None)
    off = cfg(ppo={"num_envs": 1, "num_steps": 64, "num_minibatches": 4},
              scalar_rollout=False)
    assert not use_scalar_rollout(off, build_env(off), None)
    shielded = cfg(ppo={"num_envs": 1, "num_steps": 64, "num_minibatches": 4},
                   shield={"enabled": True})
    env = build_env(shielded)
    assert use_scalar_rollout(shielded, env, build_shield(shielded, env))  # no delay
    forced = cfg(ppo={"num_envs": 2, "num_steps": 64, "num_minibatches": 4},
                 scalar_rollout=True)
    with pytest.raises(ConfigError, match=r"scalar_rollout = true.*num_envs = 1 \(got 2\)"):
        use_scalar_rollout(forced, build_env(forced), None)


def test_shielded_scalar_rollout_equals_the_tensor_rollout():
    """With the shield (no delay), the float rollout filters each proposal as the tensor
    rollout does: the same interventions, executed actions within float32 rounding."""
    from physafe.shield import SafetyFilter
    from physafe.training import collect_rollout

    results = []
    for fn in ("tensor", "scalar"):
        env, policy, buf = make_case(num_envs=1, **JUMPY)
        with torch.no_grad():  # push the proposals towards the limit: the shield must act
            policy.actor[-1].bias.copy_(torch.tensor([1.5, -1.5]))
        # a 10 deg limit: in these 0.5 s episodes the proposals reach it, not 30 deg
        shield = SafetyFilter(10.0, model=env.task.params, dt=env.task.dt,
                              substeps=env.task.substeps)
        counts = {"interventions": 0}
        obs, start = env.reset(seed=11), torch.ones(1)
        torch.manual_seed(5)
        window = buf.extras["reference_window"].shape[-1]
        if fn == "tensor":
            collect_rollout(env, policy, buf, obs, start, 0.97, window, [], [], shield,
                            counts, True)
        else:
            collect_rollout_scalar(env, policy, buf, obs, start, 0.97, window, [], [],
                                   shield, counts, True)
        results.append((counts["interventions"], buf.actions.clone(), buf.costs.clone()))
    (n_ref, a_ref, c_ref), (n_new, a_new, c_new) = results
    assert n_ref > 0 and n_ref == n_new
    assert (a_ref - a_new).abs().max().item() <= 1e-5
    assert torch.equal(c_ref, c_new)
