"""Plants that are not the model (physafe.envs.plant and the effects in physafe.dynamics).

Independent checks: values stored from the code before plants existed (the ``none`` preset
must reproduce them bit for bit), derivatives written out by hand, SciPy's solve_ivp on a
hand-written right-hand side, torch.autograd.gradcheck, and delay/noise compared with the
noise-free, undelayed environment fed shifted actions.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from physafe.dynamics import Aero2Params, f, rk4_step
from physafe.envs import Aero2TrackingEnv, BatchedAero2Env
from physafe.envs.plant import MISMATCH_LEVELS, MISMATCH_PRESETS, PERTURBED, draw_plant
from physafe.envs.task import Aero2Task

DATA = Path(__file__).parent / "data" / "nominal_trajectories.json"
P = Aero2Params()


def _hex(a) -> list:
    return [float(v).hex() for v in np.ravel(a)]


def _batched_run(**options):
    env = BatchedAero2Env(3, reference="steps", dtype=torch.float64, seed=5,
                          initial_state="random", **options)
    env.reset(seed=5)
    g = torch.Generator().manual_seed(2)
    for _ in range(40):
        obs, _, _, _, info = env.step(torch.rand(3, 2, generator=g, dtype=torch.float64) * 2 - 1)
    return obs, info


@pytest.mark.parametrize("options", [{}, {"mismatch": "none", "mismatch_seed": 9}])
def test_none_preset_reproduces_stored_trajectories(options):
    stored = json.loads(DATA.read_text())
    obs, info = _batched_run(**options)
    assert _hex(info["physical_state"]) == sum(stored["batched_state_after_40"], [])
    assert _hex(obs) == sum(stored["batched_obs_after_40"], [])
    env = Aero2TrackingEnv(reference="steps", initial_state="random", **options)
    env.reset(seed=7)
    rng = np.random.default_rng(3)
    for _ in range(40):
        obs, reward, _, _, info = env.step(rng.uniform(-1, 1, 2))
    assert _hex(info["physical_state"]) == stored["single_state_after_40"]
    assert _hex(obs) == stored["single_obs_after_40"]
    assert float(reward).hex() == stored["single_reward_40"]


def test_effects_in_derivatives_by_hand():
    p = P.replace(K1_scale=1.1, tau1_scale=0.8, v_deadzone=0.5, Dc=4e-4)
    x = np.array([0.3, 0.5, 100.0, -50.0])
    u = np.array([0.3, -2.0])  # rotor 0 inside the dead zone, rotor 1 beyond it
    d = f(x, u, p)
    torque = p.Dt * p.Kpp * (100.0 + 50.0) - p.Dp * 0.5 - p.Ksp * math.sin(0.3) \
        - 4e-4 * math.tanh(0.5 / 0.01)
    assert d[0] == 0.5
    assert d[1] == pytest.approx(torque / p.Jp, rel=1e-12)
    assert d[2] == pytest.approx((0.0 - 100.0) / p.tau, rel=1e-12)
    assert d[3] == pytest.approx((p.K * 1.1 * (-1.5) + 50.0) / (p.tau * 0.8), rel=1e-12)
    assert p.K1 == pytest.approx(p.K * 1.1) and p.tau1 == pytest.approx(p.tau * 0.8)


def test_rk4_with_effects_matches_solve_ivp():
    p = draw_plant("severe", 4).params
    u = np.array([9.0, -3.0])

    def rhs(_, x):  # written out again here, independently of physafe.dynamics.model
        v = np.clip(u, -24, 24)
        v = v - np.clip(v, -p.v_deadzone, p.v_deadzone)

        def thrust(w):
            force = p.kf * w * abs(w)
            return p.reverse_thrust_ratio * force if w < 0 else force
        dq = (p.Dt * (thrust(x[2]) - thrust(x[3])) - p.Dp * x[1] - p.Ksp * math.sin(x[0])
              - p.Dc * math.tanh(x[1] / p.coulomb_rate)) / p.Jp
        return [x[1], dq, (p.K * v[0] - x[2]) / p.tau,
                (p.K * p.K1_scale * v[1] - x[3]) / (p.tau * p.tau1_scale)]

    x = np.array([0.1, 0.0, 50.0, -20.0])
    ref = solve_ivp(rhs, (0, 0.5), x, rtol=1e-11, atol=1e-11).y[:, -1]
    for _ in range(5):
        x = rk4_step(x, u, p, dt=0.1, substeps=50)
    np.testing.assert_allclose(x, ref, rtol=1e-6, atol=1e-7)


def test_effects_differentiable_in_their_parameters():
    def step(dc, dz, k1):
        p = P.replace()
        object.__setattr__(p, "Dc", dc)  # tensors where identification puts them
        object.__setattr__(p, "v_deadzone", dz)
        object.__setattr__(p, "K1_scale", k1)
        x = torch.tensor([0.2, 0.3, 80.0, -40.0], dtype=torch.float64)
        return rk4_step(x, torch.tensor([5.0, -3.0], dtype=torch.float64), p)

    args = tuple(torch.tensor(v, dtype=torch.float64, requires_grad=True)
                 for v in (4e-4, 0.4, 1.1))
    assert torch.autograd.gradcheck(step, args)


def test_presets_within_documented_ranges_and_reproducible():
    for level in MISMATCH_LEVELS[1:]:
        pre = MISMATCH_PRESETS[level]
        for seed in range(30):
            plant = draw_plant(level, seed)
            p = plant.params
            for name in PERTURBED:
                ratio = getattr(p, name) / getattr(P, name)
                assert 1 - pre.relative <= ratio <= 1 + pre.relative
            assert abs(p.K1_scale - 1) <= pre.rotor_relative
            assert 0 <= p.v_deadzone <= pre.deadzone_max and 0 <= p.Dc <= pre.coulomb_max
            assert pre.reverse_min <= p.reverse_thrust_ratio <= 1
            assert (p.Dt, p.v_max, p.theta_stop) == (P.Dt, P.v_max, P.theta_stop)
            assert p.thrust_quadratic == pre.quadratic
            assert plant.obs_noise_std == pre.noise_std
            assert plant.delay_steps == pre.delay_steps
        assert draw_plant(level, 3) == draw_plant(level, 3) != draw_plant(level, 4)
    assert draw_plant("none", 5).params == P
    # the same seed draws the same unit numbers at every level: moderate is twice mild
    mild, moderate = draw_plant("mild", 1).params, draw_plant("moderate", 1).params
    assert (moderate.Jp / P.Jp - 1) == pytest.approx(2 * (mild.Jp / P.Jp - 1))


def test_plant_in_info_and_model_unchanged():
    env = Aero2TrackingEnv(mismatch="moderate", mismatch_seed=2)
    _, info = env.reset(seed=0)
    assert info["plant"] == draw_plant("moderate", 2).to_dict()
    assert env.task.params == P  # the model stays nominal; only the plant moved
    assert env.params == draw_plant("moderate", 2).params


def _shifted(actions: np.ndarray, k: int) -> np.ndarray:
    return np.concatenate([np.zeros((k, 2)), actions[:-k]]) if k else actions


def test_delay_equals_shifted_commands():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (30, 2))
    delayed = Aero2TrackingEnv(delay_steps=2)
    plain = Aero2TrackingEnv()
    delayed.reset(seed=1)
    plain.reset(seed=1)
    for a, b in zip(actions, _shifted(actions, 2)):
        _, _, _, _, i1 = delayed.step(a)
        _, _, _, _, i2 = plain.step(b)
        assert np.array_equal(i1["physical_state"], i2["physical_state"])
        np.testing.assert_array_equal(i1["voltage"], 24 * a)  # info: the command sent
    batched = BatchedAero2Env(1, delay_steps=2, dtype=torch.float64)
    batched.reset(seed=1)
    for a in actions:
        _, _, _, _, info = batched.step(torch.as_tensor(a)[None])
    np.testing.assert_allclose(info["physical_state"][0].numpy(), i1["physical_state"],
                               rtol=1e-12, atol=1e-12)


def test_noise_only_on_the_observation():
    std = (0.01, 0.05, 2.0, 3.0)
    noisy = BatchedAero2Env(2048, obs_noise_std=std, dtype=torch.float64, seed=0)
    clean = BatchedAero2Env(2048, dtype=torch.float64, seed=0)
    noisy.reset(seed=0)
    clean.reset(seed=0)
    a = torch.full((2048, 2), 0.3, dtype=torch.float64)
    for _ in range(3):
        o1, _, _, _, i1 = noisy.step(a)
        o2, _, _, _, i2 = clean.step(a)
    assert torch.equal(i1["physical_state"], i2["physical_state"])
    scale = torch.as_tensor(noisy.task.obs_scale()[:4])
    err = (o1[:, :4] - o2[:, :4]) / scale
    np.testing.assert_allclose(err.std(dim=0).numpy(), std, rtol=0.06)
    assert torch.equal(o1[:, 4:], o2[:, 4:])  # the targets are not measured
    # single env (N = 1) draws the same noise as the batched one
    single = Aero2TrackingEnv(obs_noise_std=std)
    one = BatchedAero2Env(1, obs_noise_std=std, dtype=torch.float64, seed=4)
    s_obs, _ = single.reset(seed=4)
    b_obs = one.reset(seed=4)
    np.testing.assert_allclose(s_obs, b_obs[0].numpy(), rtol=1e-6)
    for _ in range(5):
        s_obs, *_ = single.step(np.array([0.5, -0.2]))
        b_obs, *_ = one.step(torch.tensor([[0.5, -0.2]], dtype=torch.float64))
    np.testing.assert_allclose(s_obs, b_obs[0].numpy(), rtol=1e-6)


def test_checkpoint_continues_bit_for_bit_with_noise_and_delay():
    def make():
        env = BatchedAero2Env(4, mismatch="severe", mismatch_seed=1, dtype=torch.float64,
                              seed=2, episode_seconds=1.0)
        env.reset(seed=2)
        return env

    a = torch.full((4, 2), 0.4, dtype=torch.float64)
    env = make()
    for _ in range(7):
        env.step(a)
    saved = env.state_dict()
    tail = [env.step(a)[0] for _ in range(8)]
    other = make()
    other.load_state_dict(saved)
    assert all(torch.equal(x, other.step(a)[0]) for x in tail)


@pytest.mark.parametrize("options, match", [
    ({"mismatch": "huge"}, "mismatch"),
    ({"obs_noise_std": (0.1, -1, 0, 0)}, "obs_noise_std"),
    ({"obs_noise_std": (0.1, float("nan"), 0, 0)}, "obs_noise_std"),
    ({"delay_steps": 11}, "delay_steps"),
    ({"mismatch": "mild", "mismatch_seed": -1}, "mismatch_seed"),
])
def test_bad_plant_options_refused(options, match):
    with pytest.raises(ValueError, match=match):
        Aero2Task(**options)
    with pytest.raises(ValueError, match="Dc"):
        P.replace(Dc=-1.0)
