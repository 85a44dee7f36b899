"""physafe.sb3: the safety penalty inside Stable-Baselines3's PPO.

Oracles: plain SB3 PPO (lam = 0 must give its parameters bit for bit), torch.autograd on
the lookahead's loss (the hook's gradient), physafe's one observation function (the side
buffer's alignment), SB3's own check_env, DummyVecEnv (the batched adapter's semantics).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.vec_env import (  # noqa: E402
    DummyVecEnv,
    VecCheckNan,
    VecNormalize,
)

from physafe.envs import Aero2TrackingEnv, observe  # noqa: E402
from physafe.safety import SafetyLookahead  # noqa: E402
from physafe.sb3 import (  # noqa: E402
    BatchedVecEnv,
    PhysafePPO,
    ReferenceWindowInfo,
    SB3ActorView,
    make_aero2_vec_env,
)

SMALL = {"n_steps": 32, "batch_size": 16, "n_epochs": 2}
SHORT = {"episode_seconds": 0.7, "hold_seconds": (0.1, 0.3)}  # 7 steps, targets move
TIGHT = {"theta_max_deg": 3.0, "episode_seconds": 3.0}  # random actions exceed 3 deg


def _params(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


def test_lam_zero_gives_plain_sb3_parameters_bit_for_bit():
    # one after the other: SB3 seeds the global RNGs at construction, learn() draws from them
    plain = PPO("MlpPolicy", Aero2TrackingEnv(**SHORT), seed=3, **SMALL).learn(64)
    ours = PhysafePPO("MlpPolicy", Aero2TrackingEnv(**SHORT), lam=0.0, seed=3, **SMALL)
    ours.learn(64)
    a, b = _params(plain), _params(ours)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the lookahead still measured (logging only): it ran on this model's minibatches
    assert "train/predicted_violation_rate" in ours.logger.name_to_value


class _GradRecorder:
    """Replaces optimizer.step: records every parameter's gradient, leaves them unchanged."""

    def __init__(self, model):
        self.model, self.grads = model, []
        model.policy.optimizer.step = self

    def __call__(self, *args, **kwargs):
        self.grads.append({n: p.grad.clone() for n, p in self.model.policy.named_parameters()})


def _one_minibatch_model(lam: float, action_mode: str):
    # one env, one minibatch of the whole rollout, one epoch; no gradient clipping
    env = Aero2TrackingEnv(**TIGHT)
    model = PhysafePPO("MlpPolicy", env, lam=lam, action_mode=action_mode, seed=1,
                       n_steps=64, batch_size=64, n_epochs=1, max_grad_norm=1e9)
    recorder = _GradRecorder(model)
    model.learn(64)
    assert len(recorder.grads) == 1
    return model, recorder.grads[0]


def test_safety_gradient_is_lam_times_the_lookahead_gradient_on_actor_parameters_only():
    lam = 50.0
    base, g0 = _one_minibatch_model(0.0, "mean")
    hooked, g1 = _one_minibatch_model(lam, "mean")
    # same rollout (lam does not act before the first update), same initial parameters
    assert np.array_equal(base.rollout_buffer.observations, hooked.rollout_buffer.observations)
    buf = base.rollout_buffer
    x = torch.as_tensor(buf.physical_states.reshape(-1, 4))
    w = torch.as_tensor(buf.reference_windows.reshape(x.shape[0], -1))
    # the independent computation: physafe's lookahead, unscreened, on the whole minibatch
    look = SafetyLookahead(hooked.safety_task, lam, 3, action_mode="mean", screen=False)
    names, params = zip(*base.policy.named_parameters())
    loss, stats = look(SB3ActorView(base.policy), {"physical_state": x, "reference_window": w})
    assert stats["safety_loss"] > 0  # the test has something to check
    expected = dict(zip(names, torch.autograd.grad(loss, params, allow_unused=True)))
    actor = ("mlp_extractor.policy_net", "action_net")
    for name in names:
        diff = g1[name] - g0[name]
        if name.startswith(actor):
            assert diff.abs().max() > 0, name  # the safety gradient reaches the actor
            torch.testing.assert_close(diff, expected[name], rtol=1e-4, atol=1e-6)
        else:  # the value network (and log_std: the mean action does not use it)
            assert torch.equal(g1[name], g0[name]), name
            assert expected[name] is None or not expected[name].any(), name


def test_sampled_actions_send_the_safety_gradient_to_log_std_but_never_the_value_net():
    _, g0 = _one_minibatch_model(0.0, "sample")
    _, g1 = _one_minibatch_model(50.0, "sample")
    assert (g1["log_std"] - g0["log_std"]).abs().max() > 0
    for name in g0:
        if name.startswith(("mlp_extractor.value_net", "value_net")):
            assert torch.equal(g1[name], g0[name]), name


class _AlignmentCheck(BaseCallback):
    """At the end of every rollout: each stored sample's privileged state and window rebuild
    the stored observation through physafe.envs.task.observe."""

    def __init__(self):
        super().__init__()
        self.checked = self.starts = 0

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        buf, task = self.model.rollout_buffer, self.model.safety_task
        scale = task.obs_scale()
        x, w = buf.physical_states, buf.reference_windows  # (T, N, 4), (T, N, W)
        rebuilt = observe(x.astype(np.float64), w[..., :task.preview + 1].astype(np.float64),
                          scale)
        np.testing.assert_allclose(rebuilt, buf.observations, rtol=1e-5, atol=1e-6)
        # the window continues one step at a time inside an episode (entries beyond preview)
        same_episode = buf.episode_starts[1:] == 0
        np.testing.assert_array_equal(w[1:, :, :-1][same_episode], w[:-1, :, 1:][same_episode])
        self.checked += x.shape[0] * x.shape[1]
        self.starts += int(buf.episode_starts[1:].sum())


@pytest.mark.parametrize("kind,n_envs", [("dummy", 2), ("subproc", 2), ("batched", 4)])
def test_side_buffer_reproduces_every_stored_observation_across_episode_ends(kind, n_envs):
    env = make_aero2_vec_env(n_envs, window_length=9, vec_env=kind, seed=4,
                             initial_state="random", **SHORT)
    model = PhysafePPO("MlpPolicy", env, lam=10.0, seed=0, **SMALL)
    check = _AlignmentCheck()
    model.learn(2 * SMALL["n_steps"] * n_envs, callback=check)
    env.close()
    assert check.checked == 2 * SMALL["n_steps"] * n_envs
    assert check.starts >= 4 * n_envs  # episode ends inside the rollouts were covered


class _Recording:
    """Delegates to the lookahead and records the minibatches it is handed."""

    def __init__(self, inner):
        self.inner, self.seen = inner, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __call__(self, policy, minibatch):
        self.seen.append(minibatch)
        return self.inner(policy, minibatch)


def test_minibatch_side_data_follows_sb3_permutation():
    model = PhysafePPO("MlpPolicy", Aero2TrackingEnv(initial_state="random", **SHORT),
                       lam=1.0, seed=2, **SMALL)
    model.safety = _Recording(model.safety)
    drawn = []
    own_get = model.rollout_buffer._get_samples

    def get_samples(inds, env=None):  # what SB3's train loop receives, in its order
        samples = own_get(inds, env)
        drawn.append(samples.observations)
        return samples

    model.rollout_buffer._get_samples = get_samples
    model.learn(SMALL["n_steps"])
    scale = torch.as_tensor(model.safety_task.obs_scale(), dtype=torch.float32)
    assert len(model.safety.seen) == len(drawn) == SMALL["n_epochs"] * 2
    for mb, obs in zip(model.safety.seen, drawn):
        rebuilt = observe(mb["physical_state"], mb["reference_window"][:, :6], scale)
        torch.testing.assert_close(rebuilt, obs, rtol=1e-5, atol=1e-6)
        assert mb["could_violate"].shape == (obs.shape[0],)


def test_check_env_on_the_single_env_with_windows():
    env = ReferenceWindowInfo(Aero2TrackingEnv(), 9)
    check_env(env)
    _, info = env.reset(seed=0)
    assert info["reference_window"].shape == (9,)


def test_batched_adapter_matches_dummy_vec_env_of_the_single_env():
    """SB3 has no VecEnv checker: DummyVecEnv over the Gymnasium env is the reference."""
    batched = VecCheckNan(BatchedVecEnv(1, window_length=9, episode_seconds=0.5),
                          raise_exception=True)
    dummy = DummyVecEnv([lambda: ReferenceWindowInfo(Aero2TrackingEnv(episode_seconds=0.5),
                                                     9)])
    batched.seed(11)
    dummy.seed(11)
    ob, od = batched.reset(), dummy.reset()
    np.testing.assert_allclose(ob, od, rtol=1e-5, atol=1e-6)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(12):  # two episode ends
        a = rng.uniform(-1, 1, size=(1, 2)).astype(np.float32)
        ob, rb, db, ib = batched.step(a)
        od, rd, dd, idd = dummy.step(a)
        np.testing.assert_allclose(ob, od, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(rb, rd, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(db, dd)
        for key in ("physical_state", "cost"):
            np.testing.assert_allclose(ib[0][key], idd[0][key], rtol=1e-5, atol=1e-6)
        if db[0]:
            ends += 1
            np.testing.assert_allclose(ib[0]["terminal_observation"],
                                       idd[0]["terminal_observation"], rtol=1e-5, atol=1e-6)
            assert ib[0]["TimeLimit.truncated"] == idd[0]["TimeLimit.truncated"] is True
            pairs = (batched.unwrapped.reset_infos[0], dummy.reset_infos[0])
        else:
            pairs = (ib[0], idd[0])
        for key in ("physical_state", "reference_window"):
            np.testing.assert_allclose(pairs[0][key], pairs[1][key], rtol=1e-5, atol=1e-6)
    assert ends == 2


def test_save_load_round_trip_gives_the_same_actions_and_keeps_training(tmp_path):
    env = make_aero2_vec_env(2, window_length=9, vec_env="batched", seed=0, **SHORT)
    model = PhysafePPO("MlpPolicy", env, lam=150.0, seed=0, **SMALL)
    model.learn(SMALL["n_steps"] * 2)
    model.save(tmp_path / "model.zip")
    obs = np.random.default_rng(1).normal(size=(5, 10)).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    alone = PhysafePPO.load(tmp_path / "model.zip")  # no env: acting only
    assert alone.lam == 150.0 and alone.horizon == 3
    np.testing.assert_array_equal(alone.predict(obs, deterministic=True)[0], expected)
    env2 = make_aero2_vec_env(2, window_length=9, vec_env="batched", seed=0, **SHORT)
    again = PhysafePPO.load(tmp_path / "model.zip", env=env2)
    np.testing.assert_array_equal(again.predict(obs, deterministic=True)[0], expected)
    assert torch.equal(again.safety.generator.get_state(), model.safety.generator.get_state())
    again.learn(SMALL["n_steps"] * 2, reset_num_timesteps=False)
    assert again.num_timesteps == 4 * SMALL["n_steps"] * 2 // 2
    assert "train/safety_loss" in again.logger.name_to_value


@pytest.mark.parametrize("kwargs,match", [
    ({"lam": -1.0}, "lam = -1.0"),
    ({"lam": math.nan}, "lam = nan"),
    ({"lam": math.inf}, "lam = inf"),
    ({"horizon": 0}, "horizon = 0"),
    ({"theta_max": -0.1}, "theta_max = -0.1"),
    ({"action_mode": "max"}, "action_mode = 'max'"),
    ({"substeps": 0}, "substeps = 0"),
])
def test_bad_safety_options_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PhysafePPO("MlpPolicy", Aero2TrackingEnv(), **kwargs)


def test_unusable_environments_and_policies_are_refused():
    with pytest.raises(TypeError, match="Aero 2"):
        PhysafePPO("MlpPolicy", gym.make("Pendulum-v1"), lam=1.0)
    venv = make_aero2_vec_env(1, window_length=9)
    with pytest.raises(ValueError, match="VecNormalize"):
        PhysafePPO("MlpPolicy", VecNormalize(venv), lam=1.0)
    with pytest.raises(ValueError, match="diagonal Gaussian"):
        PhysafePPO("MlpPolicy", make_aero2_vec_env(1, window_length=9), use_sde=True)
    short = PhysafePPO("MlpPolicy", make_aero2_vec_env(1, window_length=6), lam=1.0, **SMALL)
    with pytest.raises(ValueError, match="window_length = 9"):
        short.learn(32)
    bare = PhysafePPO("MlpPolicy", DummyVecEnv([lambda: Aero2TrackingEnv()]), lam=1.0, **SMALL)
    with pytest.raises(KeyError, match="ReferenceWindowInfo"):
        bare.learn(32)
    with pytest.raises(ValueError, match="window_length = 3"):
        BatchedVecEnv(2, window_length=3)
