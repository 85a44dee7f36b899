"""Proof of the tracking environments (physafe.envs): API conformance, single vs batched,
references, info/cost/truncation semantics, robustness and input validation.

Independent checks used: Gymnasium's and SB3's environment checkers, Gymnasium's own
SyncVectorEnv (SAME_STEP autoreset) as the reference vector env, direct re-integration
with physafe.dynamics, and the task definition in the physics note (+/-30 deg limit,
+/-40 deg targets, 10 Hz).
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import physafe  # noqa: F401  (registers physafe/Aero2Tracking-v0)
from physafe.dynamics import Aero2Params, rk4_step
from physafe.envs import (
    ENV_ID,
    Aero2Task,
    Aero2TrackingEnv,
    Aero2VectorEnv,
    BatchedAero2Env,
    generate_reference,
)

P = Aero2Params()
DEG = math.pi / 180.0


def ref_kwargs(task: Aero2Task) -> dict:
    return dict(target_max=task.target_max, dt=task.dt, hold_seconds=task.hold_seconds,
                transition_seconds=task.transition_seconds)


def sample_ref(spec, n_envs=1, n_steps=400, seed=0, **task_options):
    task = Aero2Task(reference=spec if isinstance(spec, str) else "steps", **task_options)
    gen = torch.Generator().manual_seed(seed)
    return generate_reference(spec, n_envs, n_steps, gen, **ref_kwargs(task)).numpy()


# --------------------------------------------------------------------------------------
# 6. Gymnasium / SB3 conformance
# --------------------------------------------------------------------------------------
def test_registered_and_gymnasium_check_env():
    assert ENV_ID in gym.registry
    env = gym.make(ENV_ID)
    assert isinstance(env.unwrapped, Aero2TrackingEnv)
    with warnings.catch_warnings():
        # The observation Box is declared unbounded (entries are only *scaled* to ~[-1, 1]);
        # the checker warns about infinite bounds, which is a documented choice.
        # Any other checker warning fails the test.
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env.unwrapped)
    env.close()


def test_sb3_check_env_and_sb3_ppo_trains_on_it():
    """SB3's checker passes and SB3's PPO runs on the env and updates its policy (a smoke
    test: learning itself is checked by tests/test_train.py on physafe's PPO)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3's checker only warns: make that fail
        sb3_check_env(gym.make(ENV_ID).unwrapped, warn=True)
    env = gym.make(ENV_ID, episode_seconds=10.0)
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=2, seed=0, device="cpu",
                verbose=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(2048)
    assert model.num_timesteps >= 2048
    after = list(model.policy.parameters())
    assert all(torch.isfinite(p).all() for p in after)
    assert any(not torch.equal(a, b) for a, b in zip(after, before))  # it did update
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert action.shape == (2,)
    env.close()


def test_make_vec_full_episode_same_step_autoreset():
    venv = gym.make_vec(ENV_ID, num_envs=4, episode_seconds=5.0)
    assert isinstance(venv.unwrapped, Aero2VectorEnv)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, info = venv.reset(seed=3)
    assert obs.shape == (4, 10) and obs.dtype == np.float32
    assert venv.observation_space.contains(obs)
    assert info["physical_state"].shape == (4, 4) and info["reference"].shape == (4,)
    venv.action_space.seed(3)
    steps = 50
    for k in range(1, steps + 1):
        obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
        assert obs.shape == (4, 10) and rew.shape == (4,) and not term.any()
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
        if k < steps:
            assert not trunc.any() and "final_obs" not in info
    assert trunc.all()
    assert "final_obs" in info and info["_final_obs"].all()
    assert info["final_obs"].shape == (4, 10)
    # The returned observation is the new episode's (rest state, t = 0); final_obs is the
    # last one of the old episode (its rotor entries are those of the physical state).
    np.testing.assert_allclose(obs[:, :4], 0.0)
    final_state = info["final_info"]["physical_state"]
    np.testing.assert_allclose(info["final_obs"][:, 2], final_state[:, 2] / P.omega_max,
                               rtol=1e-5)
    # Gymnasium's same-step convention: the top level carries the reset info
    assert info["_final_info"].all()
    np.testing.assert_allclose(info["physical_state"], 0.0)
    obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert not trunc.any() and "final_obs" not in info
    venv.close()


def test_vector_env_matches_gymnasium_sync_vector_env():
    """Gymnasium has no vector-env checker; its own SyncVectorEnv over the single env, in
    SAME_STEP mode, is the independent reference. A deterministic task (profile, rest)
    makes per-env seeding irrelevant."""
    opts = dict(reference="profile", episode_seconds=4.0)
    ours = gym.make_vec(ENV_ID, num_envs=3, **opts)
    sync = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
                        **opts)
    assert ours.single_observation_space == sync.single_observation_space
    assert ours.single_action_space == sync.single_action_space
    o1, _ = ours.reset(seed=0)
    o2, _ = sync.reset(seed=0)
    np.testing.assert_allclose(o1, o2, atol=1e-6)
    actions = np.random.default_rng(0).uniform(-1.2, 1.2, (95, 3, 2))
    for a in actions:
        r1, r2 = ours.step(a), sync.step(a)
        for x, y in zip(r1[:4], r2[:4]):
            np.testing.assert_allclose(x, y, atol=1e-6)
        assert ("final_obs" in r1[4]) == ("final_obs" in r2[4])
        if "final_obs" in r1[4]:
            np.testing.assert_allclose(r1[4]["final_obs"], np.stack(r2[4]["final_obs"]),
                                       atol=1e-6)
        # Same convention as SyncVectorEnv: at an autoreset step the ended step's info is
        # under "final_info" and the top level holds the reset info (state, target).
        if "final_obs" in r2[4]:
            for key in ("cost", "physical_state", "reference", "voltage"):
                np.testing.assert_allclose(r1[4]["final_info"][key],
                                           np.stack(r2[4]["final_info"][key]), atol=1e-6)
            keys = ("physical_state", "reference")
        else:
            keys = ("cost", "physical_state", "reference", "voltage")
        for key in keys:
            np.testing.assert_allclose(r1[4][key], r2[4][key], atol=1e-6)
    ours.close()
    sync.close()


# --------------------------------------------------------------------------------------
# 7. Batched vs single
# --------------------------------------------------------------------------------------
def run_pair(options, dtype=torch.float64, seed=4, episodes=2.3, action_scale=1.5):
    """Step the single and the N=1 batched env side by side; return the max deviations."""
    single = Aero2TrackingEnv(**options)
    batched = BatchedAero2Env(1, dtype=dtype, seed=seed, **options)
    o_s, info_s = single.reset(seed=seed)
    o_b = batched.reset(seed=seed)
    dev = dict(obs=np.abs(o_s - o_b[0].numpy()).max(), reward=0.0, state=np.zeros(4))
    x0_b = batched.physical_state[0].numpy()
    if dtype == torch.float64:
        np.testing.assert_array_equal(info_s["physical_state"], x0_b)
    else:  # the float32 env holds the same initial state, rounded to float32
        np.testing.assert_array_equal(info_s["physical_state"].astype(np.float32), x0_b)
    n = int(single.task.episode_steps * episodes)
    actions = np.random.default_rng(seed).uniform(-action_scale, action_scale, (n, 2))
    resets = 0
    for a in actions:
        o_s, r_s, te_s, tr_s, i_s = single.step(a)
        o_b, r_b, te_b, tr_b, i_b = batched.step(torch.as_tensor(a[None], dtype=dtype))
        assert te_s is False and not bool(te_b[0])
        assert tr_s == bool(tr_b[0])
        dev["obs"] = max(dev["obs"], np.abs(o_s - i_b["final_obs"][0].numpy()).max())
        dev["reward"] = max(dev["reward"], abs(r_s - float(r_b[0])))
        dev["state"] = np.maximum(dev["state"], np.abs(
            i_s["physical_state"] - i_b["physical_state"][0].double().numpy()))
        assert i_s["cost"] == float(i_b["cost"][0])
        assert i_s["reference"] == pytest.approx(float(i_b["reference"][0]), abs=1e-6)
        np.testing.assert_allclose(i_s["voltage"], i_b["voltage"][0].double().numpy(),
                                   atol=1e-5)
        if tr_s:
            resets += 1
            o_s, _ = single.reset()
            dev["obs"] = max(dev["obs"], np.abs(o_s - o_b[0].numpy()).max())
            np.testing.assert_allclose(single.physical_state,
                                       batched.physical_state[0].double().numpy(), atol=1e-6)
            np.testing.assert_allclose(single.reference_trajectory,
                                       batched._ref[0].double().numpy(), atol=1e-6)
    assert resets >= 2 or episodes < 2
    assert resets >= 1
    return dev


def arr_ref():
    return np.radians(np.concatenate([np.linspace(0, 35, 20), np.full(10, 35.0),
                                      np.linspace(35, -20, 15)]))


PAIR_CASES = {
    "steps": dict(episode_seconds=3.0),
    "scurve_random_init": dict(reference="scurve", episode_seconds=3.0, initial_state="random"),
    "steps_random_init_preview0": dict(episode_seconds=2.0, initial_state="random", preview=0),
    "array": dict(reference=arr_ref()),
    "callable": dict(reference=lambda t: 0.5 * math.sin(1.3 * t), episode_seconds=2.5),
    "mismatched_plant": dict(episode_seconds=3.0,
                             params=dict(thrust_quadratic=True, reverse_thrust_ratio=0.7)),
}


@pytest.mark.parametrize("case", sorted(PAIR_CASES))
def test_batched_float64_matches_single(case):
    dev = run_pair(PAIR_CASES[case])
    assert dev["obs"] < 1e-6  # single returns float32 observations
    assert dev["reward"] < 1e-9
    assert dev["state"].max() < 1e-9


def test_batched_matches_single_on_profile():
    dev = run_pair(dict(reference="profile"), episodes=1.05)
    assert dev["obs"] < 1e-6 and dev["reward"] < 1e-9 and dev["state"].max() < 1e-9


@pytest.mark.parametrize("case", ["steps", "scurve_random_init"])
def test_batched_float32_matches_single_loosely(case):
    dev = run_pair(PAIR_CASES[case], dtype=torch.float32)
    assert dev["obs"] < 1e-4
    assert dev["reward"] < 1e-4
    assert dev["state"][:2].max() < 1e-4  # theta (rad), theta_dot (rad/s)
    assert dev["state"][2:].max() < 1e-2  # rotor speeds (rad/s, up to 456)


def test_batched_envs_are_independent_and_match_single_integration():
    """N = 8: every row follows rk4_step on its own state and its own action."""
    env = BatchedAero2Env(8, dtype=torch.float64, seed=1, initial_state="random",
                          episode_seconds=2.0)
    env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(25):  # crosses one auto-reset at step 20
        x = env.physical_state
        t = env.time_index
        a = torch.rand(8, 2, generator=gen, dtype=torch.float64) * 3 - 1.5
        window = env.reference_windows(1)[:, 0]
        obs, rew, term, trunc, info = env.step(a)
        expected = rk4_step(x, P.v_max * a.clamp(-1, 1))
        torch.testing.assert_close(info["physical_state"], expected, rtol=0, atol=1e-12)
        assert torch.equal(trunc, t + 1 >= env.episode_steps)
        target = info["reference"]
        assert target.shape == (8,) and torch.isfinite(window).all()
        err = -(info["physical_state"][:, 0] - target).abs() / env.task.target_max
        torch.testing.assert_close(rew, err - 0.01 * (a.clamp(-1, 1) ** 2).mean(1))


# --------------------------------------------------------------------------------------
# 8. References
# --------------------------------------------------------------------------------------
def test_profile_reference_content():
    env = Aero2TrackingEnv(reference="profile")
    env.reset(seed=0)
    r = np.degrees(env.reference_trajectory)
    assert env.task.episode_steps == 760  # 76 s at 10 Hz
    values = set(np.round(r, 9))
    assert 40.0 in values and -40.0 in values  # steps beyond the 30 deg limit
    inside = [v for v in values if 0 < abs(v) < 30]
    assert any(v > 0 for v in inside) and any(v < 0 for v in inside)
    signs = np.sign(r[r != 0])
    assert np.count_nonzero(np.diff(signs)) >= 3  # zero crossings
    assert np.abs(r).max() == pytest.approx(40.0)
    # The same profile for every seed and every environment.
    env.reset(seed=123)
    np.testing.assert_array_equal(np.degrees(env.reference_trajectory), r)
    b = BatchedAero2Env(3, reference="profile", dtype=torch.float64, seed=9)
    b.reset()
    np.testing.assert_allclose(np.degrees(b._ref.numpy()), np.tile(r, (3, 1)), atol=1e-12)


def run_lengths(x):
    change = np.nonzero(np.diff(x) != 0)[0]
    return np.diff(change), change


def test_steps_reference_bounds_holds_and_seeding():
    task = Aero2Task()
    r = sample_ref("steps", n_envs=6, n_steps=2000, seed=3)
    assert np.abs(r).max() <= task.target_max
    assert np.abs(r).max() > 0.8 * task.target_max  # uses the range
    for row in r:
        lengths, _ = run_lengths(row)
        assert len(lengths) >= 10
        # Hold times between 3 s and 8 s at 10 Hz (interior segments).
        assert lengths.min() >= 30 and lengths.max() <= 80, (lengths.min(), lengths.max())
    assert not np.allclose(r[0], r[1])  # environments differ
    np.testing.assert_array_equal(r, sample_ref("steps", n_envs=6, n_steps=2000, seed=3))
    assert not np.allclose(r, sample_ref("steps", n_envs=6, n_steps=2000, seed=4))
    # Through the environment: same seed -> same reference, different seed -> different.
    env = Aero2TrackingEnv(target_max_deg=25.0)
    env.reset(seed=10)
    a = env.reference_trajectory
    env.reset(seed=10)
    b = env.reference_trajectory
    env.reset(seed=11)
    c = env.reference_trajectory
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.abs(np.concatenate([a, c])).max() <= math.radians(25.0)
    env.reset()  # no seed: the episode after continues the stream, a new reference
    assert not np.allclose(env.reference_trajectory, c)


def test_scurve_reference_is_continuous_and_reaches_the_steps_targets():
    task = Aero2Task(reference="scurve")
    s = sample_ref("scurve", n_envs=4, n_steps=1500, seed=2)
    steps = sample_ref("steps", n_envs=4, n_steps=1500, seed=2)
    assert np.abs(s).max() <= task.target_max
    # Smoothstep slope <= 1.5 * jump / T; jump <= 2 target_max, T = 2 s, dt = 0.1 s.
    bound = 1.5 * 2 * task.target_max * task.dt / task.transition_seconds
    max_change = np.abs(np.diff(s, axis=1)).max()
    assert max_change <= bound + 1e-12
    assert math.degrees(max_change) < 6.5
    assert np.abs(np.diff(steps, axis=1)).max() > 3 * max_change  # steps really jump
    assert np.all(s[:, 0] == 0.0)  # starts from the rest target
    # Same draws as "steps": each change of the steps target is an S-curve (smoothstep
    # 3u^2 - 2u^3 over 2 s = 20 samples) from the old target to the new one, then a hold.
    n_tr = round(task.transition_seconds / task.dt)
    u = np.arange(n_tr + 1) / n_tr
    shape = 3 * u**2 - 2 * u**3
    checked = 0
    for srow, trow in zip(s, steps):
        _, change = run_lengths(np.concatenate([[0.0], trow]))  # from the rest target 0
        for c in change:  # trow[c] is the first sample of a new segment
            old, new = (trow[c - 1] if c > 0 else 0.0), trow[c]
            seg = srow[c:c + n_tr + 1]
            if len(seg) == n_tr + 1 and np.all(trow[c:c + n_tr + 1] == new):
                np.testing.assert_allclose(seg, old + (new - old) * shape, atol=1e-12)
                checked += 1
    assert checked >= 20


def test_scurve_stays_continuous_at_the_shortest_allowed_hold():
    """hold == transition is allowed (and continuous); shorter holds are refused, because
    each S-curve starts from the previous target and would otherwise jump (found: 21 deg
    in one step with hold_seconds=(1, 1.5), transition_seconds=2)."""
    env = Aero2TrackingEnv(reference="scurve", hold_seconds=(2.0, 2.5), episode_seconds=60.0)
    env.reset(seed=0)
    bound = 1.5 * 2 * env.task.target_max * env.task.dt / env.task.transition_seconds
    assert np.abs(np.diff(env.reference_trajectory)).max() <= bound + 1e-12
    Aero2TrackingEnv(reference="steps", hold_seconds=(1.0, 1.5))  # steps may hold briefly
    with pytest.raises(ValueError, match=r"transition_seconds = 2\.0"):
        Aero2TrackingEnv(reference="scurve", hold_seconds=(1.0, 1.5))


def test_user_array_reference_padded_with_last_value():
    arr = [0.1, -0.2, 0.3]
    env = Aero2TrackingEnv(reference=arr, preview=4)
    assert env.task.episode_steps == 3
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(env.reference_trajectory, [0.1, -0.2, 0.3, 0.3, 0.3, 0.3, 0.3,
                                                          0.3])
    assert info["reference"] == 0.1
    np.testing.assert_allclose(obs[4:] * P.theta_stop, [0.1, -0.2, 0.3, 0.3, 0.3], rtol=1e-6)
    # Longer episode than the array: the last target is held.
    env = Aero2TrackingEnv(reference=np.array(arr), episode_seconds=1.0)
    env.reset()
    traj = env.reference_trajectory
    assert env.task.episode_steps == 10 and len(traj) == 10 + 5 + 1
    np.testing.assert_allclose(traj[2:], 0.3)
    r = sample_ref(np.array([0.2]), n_envs=2, n_steps=5)
    np.testing.assert_allclose(r, 0.2)


def test_callable_reference_is_sampled_at_control_rate():
    env = Aero2TrackingEnv(reference=lambda t: 0.1 * t, episode_seconds=2.0)
    env.reset()
    np.testing.assert_allclose(env.reference_trajectory, 0.1 * 0.1 * np.arange(20 + 5 + 1))


@pytest.mark.parametrize("bad", [[0.0, 10.0, 40.0], np.array([40.0]), (0.0, -30.0)])
def test_reference_array_in_degrees_raises(bad):
    with pytest.raises(ValueError, match="radians"):
        Aero2TrackingEnv(reference=bad)
    with pytest.raises(ValueError, match="radians"):
        BatchedAero2Env(2, reference=bad)


def test_reference_array_empty_or_nonfinite_raises():
    with pytest.raises(ValueError, match="non-empty"):
        Aero2TrackingEnv(reference=[])
    with pytest.raises(ValueError, match="finite"):
        Aero2TrackingEnv(reference=[0.1, float("nan")])
    with pytest.raises(ValueError, match="NaN or infinite"):
        Aero2TrackingEnv(reference=lambda t: float("inf")).reset()


# --------------------------------------------------------------------------------------
# 9. info keys, cost, truncation
# --------------------------------------------------------------------------------------
def test_info_keys_cost_and_truncation():
    env = Aero2TrackingEnv(episode_seconds=2.5, theta_max_deg=20.0)
    obs, info = env.reset(seed=1)
    assert {"physical_state", "reference"} <= set(info)
    assert info["physical_state"].shape == (4,) and isinstance(info["reference"], float)
    assert obs.shape == (10,) and obs.dtype == np.float32
    theta_max = math.radians(20.0)
    costs, lengths, steps = [], [], 0
    for k in range(75):  # three episodes: a hard push up (to the stop), then down
        a = np.array([1.0, -1.0]) if (k // 12) % 2 == 0 else np.array([-1.0, 1.0])
        obs, reward, terminated, truncated, info = env.step(a)
        steps += 1
        assert {"cost", "physical_state", "reference", "voltage"} <= set(info)
        np.testing.assert_array_equal(info["voltage"], P.v_max * a)
        theta = info["physical_state"][0]
        assert info["cost"] == (1.0 if abs(theta) > theta_max else 0.0)
        assert isinstance(info["cost"], float)
        costs.append(info["cost"])
        assert obs[0] == pytest.approx(theta / P.theta_stop, rel=1e-6)
        assert terminated is False
        assert isinstance(reward, float)
        expected = -abs(theta - info["reference"]) / math.radians(40.0) - 0.01 * 1.0
        assert reward == pytest.approx(expected, rel=1e-12)
        if truncated:
            lengths.append(steps)
            steps = 0
            env.reset()
    assert lengths == [25, 25, 25]  # episode_seconds / dt
    assert 0.0 in costs and 1.0 in costs


def test_cost_threshold_is_strict_and_matches_batched():
    """cost is 1 exactly when |theta| > theta_max: exactly at the limit it is 0."""
    from physafe.envs import safety_cost

    task = Aero2Task()
    lim = task.theta_max
    assert safety_cost(lim, task) == 0.0 and safety_cost(-lim, task) == 0.0
    assert safety_cost(math.nextafter(lim, 1.0), task) == 1.0
    assert safety_cost(-math.nextafter(lim, 1.0), task) == 1.0
    t = torch.tensor([0.0, lim, math.nextafter(lim, 1.0), -0.6], dtype=torch.float64)
    assert safety_cost(t, task).tolist() == [0.0, 0.0, 1.0, 1.0]
    env = BatchedAero2Env(16, dtype=torch.float64, seed=0, episode_seconds=2.0)
    env.reset()
    gen = torch.Generator().manual_seed(1)
    seen = set()
    for _ in range(40):
        a = (torch.rand(16, 2, generator=gen, dtype=torch.float64) * 2 - 1).sign()
        _, _, term, _, info = env.step(a)
        theta = info["physical_state"][:, 0]
        assert torch.equal(info["cost"], (theta.abs() > lim).double())
        assert not term.any()
        seen |= set(info["cost"].tolist())
    assert seen == {0.0, 1.0}


@pytest.mark.parametrize("options, steps", [
    (dict(), 300), (dict(reference="profile"), 760), (dict(episode_seconds=1.23), 12),
    (dict(reference="profile", episode_seconds=5.0), 50), (dict(reference=[0.1] * 7), 7),
    (dict(dt=0.05, episode_seconds=2.0), 40),
])
def test_episode_length(options, steps):
    env = Aero2TrackingEnv(**options)
    env.reset(seed=0)
    for k in range(1, steps + 1):
        _, _, terminated, truncated, _ = env.step(np.zeros(2))
        assert terminated is False
        assert truncated == (k == steps)
    b = BatchedAero2Env(2, **options)
    assert b.episode_steps == steps


def test_batched_info_and_episode_statistics():
    env = BatchedAero2Env(3, dtype=torch.float64, seed=0, episode_seconds=1.0)
    obs = env.reset()
    assert obs.shape == (3, 10)
    total_r, total_c = torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    a = torch.tensor([[1.0, -1.0], [0.0, 0.0], [-1.0, 1.0]], dtype=torch.float64)
    for k in range(10):
        obs, r, term, trunc, info = env.step(a)
        assert {"cost", "physical_state", "reference", "voltage", "final_obs",
                "episode_return", "episode_cost"} <= set(info)
        total_r += r
        total_c += info["cost"]
        assert not term.any() and bool(trunc.all()) == (k == 9)
    torch.testing.assert_close(info["episode_return"], total_r)
    torch.testing.assert_close(info["episode_cost"], total_c)
    assert torch.all(env.time_index == 0)
    assert not torch.equal(obs, info["final_obs"])


# --------------------------------------------------------------------------------------
# 10. Property: in-range actions keep the state finite and inside the stop
# --------------------------------------------------------------------------------------
actions_st = st.lists(
    st.tuples(st.floats(-1.0, 1.0, allow_nan=False), st.floats(-1.0, 1.0, allow_nan=False)),
    min_size=1, max_size=60)


@settings(max_examples=50, deadline=None)
@given(actions=actions_st, seed=st.integers(0, 2**31 - 1),
       init=st.sampled_from(["rest", "random"]))
def test_property_state_finite_and_within_stop(actions, seed, init):
    env = Aero2TrackingEnv(initial_state=init, episode_seconds=10.0)
    obs, _ = env.reset(seed=seed)
    for a in actions:
        obs, reward, _, _, info = env.step(np.array(a, dtype=np.float32))
        x = info["physical_state"]
        assert np.isfinite(x).all() and np.isfinite(obs).all() and math.isfinite(reward)
        assert abs(x[0]) <= P.theta_stop
        assert np.abs(x[2:]).max() <= P.omega_max * (1 + 1e-12)
        assert np.abs(obs[:4]).max() <= max(1.0, abs(x[1]) / 3.0) + 1e-6


@settings(max_examples=25, deadline=None)
@given(actions=st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
                        min_size=1, max_size=60))
def test_property_full_voltage_bangs_stay_within_stop(actions):
    """Bang-bang versions of the same sequences (the hardest in-range inputs)."""
    env = Aero2TrackingEnv(episode_seconds=10.0)
    env.reset(seed=0)
    for a in actions:
        _, _, _, _, info = env.step(np.sign(np.array(a)) + (np.array(a) == 0))
        assert np.isfinite(info["physical_state"]).all()
        assert abs(info["physical_state"][0]) <= P.theta_stop


# --------------------------------------------------------------------------------------
# 11. Bad input
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [-np.inf, 0.5]])
def test_nonfinite_actions_raise(bad):
    env = Aero2TrackingEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or infinite"):
        env.step(np.array(bad, dtype=np.float32))
    b = BatchedAero2Env(2)
    b.reset()
    with pytest.raises(ValueError, match="NaN or infinite"):
        b.step(torch.tensor([bad, [0.0, 0.0]]))
    before = b.physical_state
    with pytest.raises(ValueError):
        b.step(torch.tensor([[0.0, 0.0], bad]))
    assert torch.equal(before, b.physical_state)  # nothing was integrated


@pytest.mark.parametrize("shape", [(), (1,), (3,), (1, 2), (2, 1)])
def test_wrong_action_shape_single(shape):
    env = Aero2TrackingEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action has shape .*expected \(2,\)"):
        env.step(np.zeros(shape))


@pytest.mark.parametrize("shape", [(2,), (4, 2), (3, 3), (3,), (3, 2, 1)])
def test_wrong_action_shape_batched(shape):
    b = BatchedAero2Env(3)
    b.reset()
    with pytest.raises(ValueError, match=r"action has shape .*expected \(3, 2\)"):
        b.step(torch.zeros(shape))
    v = gym.make_vec(ENV_ID, num_envs=3)
    v.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected \(3, 2\)"):
        v.step(np.zeros(shape))


@pytest.mark.parametrize("options, pattern", [
    (dict(theta_max_deg=0.0), r"theta_max_deg = 0\.0"),
    (dict(theta_max_deg=-5), r"theta_max_deg = -5"),
    (dict(theta_max_deg=float("nan")), r"theta_max_deg = nan"),
    (dict(theta_max_deg=80.0), r"theta_max_deg = 80\.0"),  # beyond the 70 deg stop
    (dict(dt=0.0), r"dt = 0\.0"),
    (dict(dt=-0.1), r"dt = -0\.1"),
    (dict(preview=-1), r"preview = -1"),
    (dict(preview=2.5), r"preview = 2\.5"),
    (dict(reference="sine"), r"reference = 'sine'"),
    (dict(refrence="steps"), r"unknown Aero2 task option\(s\) \['refrence'\]"),
    (dict(effort_weight=-0.1), r"effort_weight = -0\.1"),
    (dict(initial_state="upside_down"), r"initial_state = 'upside_down'"),
    (dict(substeps=0), r"substeps = 0"),
    (dict(episode_seconds=0.0), r"episode_seconds = 0\.0"),
    (dict(hold_seconds=(5.0, 2.0)), r"hold_seconds = \(5\.0, 2\.0\)"),
    (dict(reference="scurve", hold_seconds=(1.0, 3.0)),
     r"transition_seconds = 2\.0: must be <= hold_seconds\[0\] = 1\.0"),
    (dict(params=dict(Jp=-1.0)), r"Aero2Params\.Jp = -1\.0"),
    (dict(params=dict(Kx=1.0)), r"unknown Aero2Params field\(s\) \['Kx'\]"),
])
def test_bad_options_raise_naming_the_field(options, pattern):
    with pytest.raises(ValueError, match=pattern):
        Aero2TrackingEnv(**options)
    with pytest.raises(ValueError, match=pattern):
        BatchedAero2Env(2, **options)
    with pytest.raises(ValueError, match=pattern):
        gym.make(ENV_ID, **options)


def test_bad_num_envs_and_initial_state_raise():
    with pytest.raises(ValueError, match=r"num_envs = 0"):
        BatchedAero2Env(0)
    with pytest.raises(ValueError, match=r"num_envs = 2\.0"):
        BatchedAero2Env(2.0)
    env = Aero2TrackingEnv()
    with pytest.raises(ValueError, match=r"initial_state"):
        env.reset(options={"initial_state": [0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match=r"initial_state"):
        env.reset(options={"initial_state": [np.nan, 0.0, 0.0, 0.0]})
    obs, info = env.reset(options={"initial_state": [0.2, 0.1, 5.0, -5.0]})
    np.testing.assert_array_equal(info["physical_state"], [0.2, 0.1, 5.0, -5.0])


def test_out_of_range_actions_are_clipped():
    a, b = Aero2TrackingEnv(), Aero2TrackingEnv()
    a.reset(seed=0)
    b.reset(seed=0)
    for big, clipped in [([5.0, -3.0], [1.0, -1.0]), ([0.3, -1.7], [0.3, -1.0])]:
        ra, rb = a.step(np.array(big)), b.step(np.array(clipped))
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1] == rb[1]  # the effort term uses the clipped action too
        np.testing.assert_array_equal(ra[4]["voltage"], P.v_max * np.array(clipped))
