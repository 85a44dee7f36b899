"""shield.model_file: training rollouts shielded by an identified model and its uncertainty."""

from __future__ import annotations

import json

import numpy as np
import pytest

from physafe.config import ConfigError, builtin_config_path, load_config
from physafe.dynamics import Aero2Params
from physafe.identification.fit import FitResult
from physafe.identification.params_io import save_params_yaml
from physafe.identification.run import _summary
from physafe.training import build_env, build_shield

MODEL = Aero2Params(Kpp=2.3e-4, v_deadzone=0.2, reverse_thrust_ratio=0.9)
STDERR = {"Kpp": 2e-6, "v_deadzone": 0.005, "reverse_thrust_ratio": 0.01}


def _identified(tmp_path, delay=0):
    save_params_yaml(MODEL, tmp_path / "params.yaml", "test", delay)
    fit = FitResult(params=MODEL, start=Aero2Params(), fitted=tuple(STDERR),
                    estimate={k: getattr(MODEL, k) for k in STDERR}, stderr=dict(STDERR),
                    noise={"theta": 0.003}, condition_number=1.0, warnings=[], iterations=1,
                    windows=1)
    (tmp_path / "fit.json").write_text(json.dumps(_summary(fit, None)))
    return tmp_path / "params.yaml"


def _cfg(*items):
    return load_config(builtin_config_path("fast"), ["shield.enabled=true", *items])


def test_model_file_gives_the_identified_set(tmp_path):
    cfg = _cfg(f"shield.model_file={_identified(tmp_path)}", "shield.margin_deg=0.2")
    sh = build_shield(cfg, build_env(cfg))
    assert sh.params == MODEL and sh.margin_deg == 0.2 and sh.delay_steps == 0
    ranges = sh.uncertainty.param_ranges
    assert ranges["Kpp"] == pytest.approx((2.3e-4 - 6e-6, 2.3e-4 + 6e-6))  # 3 s.e.
    assert sh.uncertainty.state_radius[0] > 0  # the fit's pitch noise (and the encoder)


def test_model_file_refusals_name_the_field(tmp_path):
    cfg = _cfg(f"shield.model_file={tmp_path / 'missing.yaml'}")
    with pytest.raises(ConfigError, match="shield.model_file = .*missing.yaml.*not found"):
        build_shield(cfg, build_env(cfg))
    path = _identified(tmp_path)
    cfg = _cfg(f"shield.model_file={path}", "shield.model_params.Kpp=3e-4")
    with pytest.raises(ConfigError, match="either overrides of the nominal model or "
                                          "shield.model_file"):
        build_shield(cfg, build_env(cfg))
    delayed = tmp_path / "delayed"
    delayed.mkdir()
    cfg = _cfg(f"shield.model_file={_identified(delayed, delay=1)}")
    with pytest.raises(ConfigError, match="actuation delay of 1 steps, the training plant "
                                          "one of 0: they must agree"):
        build_shield(cfg, build_env(cfg))


def test_delayed_shield_gets_the_queued_commands_in_rollouts(tmp_path):
    """A 1-step delay: each step the shield is handed the command executed one step
    before (0 after a reset), and the true pitch never leaves the limit."""
    import torch

    from physafe.ppo import RolloutBuffer
    from physafe.training import build_policy, collect_rollout

    cfg = _cfg(f"shield.model_file={_identified(tmp_path, delay=1)}", "task.delay_steps=1",
               "task.mismatch=none")
    env = build_env(cfg)
    sh = build_shield(cfg, env)
    assert sh.delay_steps == 1
    seen, executed, thetas = [], [], []

    class Spy:  # what reaches the shield and the environment
        def __init__(self, shield):
            self.shield = shield

        def __getattr__(self, name):
            return getattr(self.shield, name)

        def filter_batch(self, states, actions, pending=None):
            seen.append(np.array(pending))
            return self.shield.filter_batch(states, actions, pending)

    class Env:
        def __getattr__(self, name):
            return getattr(env, name)

        def step(self, a):
            executed.append(a.clone())
            out = env.step(a)
            thetas.append(env.physical_state[:, 0].clone())
            return out

    torch.manual_seed(0)
    policy = build_policy(cfg, env.obs_dim, 2)
    buf = RolloutBuffer(60, env.num_envs, env.obs_dim, 2)
    obs = env.reset(seed=0)
    collect_rollout(Env(), policy, buf, obs, torch.ones(env.num_envs), 0.99, None, None, None,
                    Spy(sh), {"interventions": 0})
    assert seen[0].shape == (env.num_envs, 1, 2) and not seen[0].any()  # 0 V at the reset
    for t in range(1, 60):  # no episode ends within 60 steps of the fast config
        # the env queues volts (v_max a) in float32: back to a within a few float32 ulps
        want = executed[t - 1].clamp(-1, 1).double().numpy()
        assert np.allclose(seen[t][:, 0, :], want, rtol=3e-7, atol=1e-12), t
    limit = np.radians(cfg.task.theta_max_deg)
    assert float(torch.stack(thetas).abs().max()) <= limit


# --------------------------------------------------------------------------- EKF shield

FULL_NOISE = {"theta": 0.0035, "theta_dot": 0.017, "omega0": 2.0, "omega1": 2.0}  # moderate


def _identified_with_noise(tmp_path, noise=None):
    """The nominal model identified with every sensor's noise in fit.json (the EKF weighs
    each; default ``FULL_NOISE``), for a plant with noisy sensors."""
    model, stderr = Aero2Params(), {"Kpp": 2e-6, "K": 0.03}
    save_params_yaml(model, tmp_path / "params.yaml", "test", 0)
    fit = FitResult(params=model, start=Aero2Params(), fitted=tuple(stderr),
                    estimate={k: getattr(model, k) for k in stderr}, stderr=dict(stderr),
                    noise=dict(FULL_NOISE if noise is None else noise), condition_number=1.0,
                    warnings=[], iterations=1, windows=1)
    (tmp_path / "fit.json").write_text(json.dumps(_summary(fit, None)))
    return tmp_path / "params.yaml"


def test_ekf_shield_config_refusals_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="shield.estimator = 'ekf': needs shield.model_file"):
        _cfg("shield.estimator=ekf")
    with pytest.raises(ConfigError, match="shield.estimator = 'kf': allowed choices 'ekf'"):
        _cfg(f"shield.model_file={_identified(tmp_path)}", "shield.estimator=kf")
    cfg = _cfg(f"shield.model_file={_identified_with_noise(tmp_path)}", "shield.estimator=ekf",
               "scalar_rollout=true", "ppo.num_envs=1")
    with pytest.raises(ConfigError, match="scalar_rollout = true: .*no delayed or EKF shield"):
        from physafe.training.trainer import use_scalar_rollout

        env = build_env(cfg)
        use_scalar_rollout(cfg, env, build_shield(cfg, env))


def test_ekf_shield_certifies_rollouts_from_the_estimate(tmp_path):
    """With noisy sensors the rollout hands the shield the EKF's estimate: a reset
    env's first sample as it is, then the filter folding in each measurement and executed
    command (replayed here on a fresh filter from the recorded data); the estimate's rate is
    closer to the truth than the sensor's, and the true pitch never leaves the limit."""
    import torch

    from physafe.ppo import RolloutBuffer
    from physafe.shield.estimate import estimator_for
    from physafe.training import build_policy, collect_rollout
    from physafe.training.trainer import shield_estimator

    cfg = _cfg(f"shield.model_file={_identified_with_noise(tmp_path)}", "shield.estimator=ekf",
               "task.obs_noise_std=[0.0035,0.017,2.0,2.0]", "ppo.num_envs=4",
               "task.episode_seconds=2.0")
    env = build_env(cfg)
    sh = build_shield(cfg, env)
    assert sh.estimate is not None and sh.terminal_covers_noise
    handed, measured, truth, executed, dones = [], [], [], [], []

    class Spy:
        def __getattr__(self, name):
            return getattr(sh, name)

        def filter_batch(self, states, actions, pending=None):
            handed.append(np.array(states, dtype=np.float64))
            measured.append(env.measured_state.double().numpy().copy())
            truth.append(env.physical_state.double().numpy().copy())
            return sh.filter_batch(states, actions, pending)

    class Env:
        def __getattr__(self, name):
            return getattr(env, name)

        def step(self, a):
            executed.append(a.double().numpy().copy())
            out = env.step(a)
            dones.append((out[2] | out[3]).numpy().copy())
            return out

    torch.manual_seed(0)
    policy = build_policy(cfg, env.obs_dim, 2)
    steps = 60  # three 20-step episodes per env
    buf = RolloutBuffer(steps, env.num_envs, env.obs_dim, 2)
    estimator = shield_estimator(sh, env.num_envs)
    collect_rollout(Env(), policy, buf, env.reset(seed=0), torch.ones(env.num_envs), 0.99,
                    None, None, None, Spy(), {"interventions": 0}, estimator=estimator)
    assert len(handed) == steps and np.array(dones).sum() == 3 * env.num_envs
    replay = estimator_for(sh)
    replay.reset(env.num_envs)
    for t in range(steps):
        np.testing.assert_array_equal(handed[t], replay.update(measured[t]))
        replay.sent(executed[t])
        replay.reset_rows(dones[t])
    first = [0] + [t + 1 for t in range(steps - 1) if dones[t].any()]
    for t in first:  # a (re)started row: the sample itself; a running one: the filter's
        rows = np.ones(env.num_envs, bool) if t == 0 else dones[t - 1]
        np.testing.assert_array_equal(handed[t][rows], measured[t][rows])
    assert not np.any(np.all(handed[5] == measured[5], axis=1))
    assert estimator.report()["estimate_fallback_rate"] == 0.0
    err_est = np.abs(np.array(handed) - np.array(truth))[10:, :, 1].mean()
    err_raw = np.abs(np.array(measured) - np.array(truth))[10:, :, 1].mean()
    assert err_est < 0.6 * err_raw, (err_est, err_raw)
    assert np.abs(np.array(truth)[:, :, 0]).max() <= np.radians(cfg.task.theta_max_deg)


def test_ekf_shielded_training_resumes_bit_for_bit(tmp_path):
    """The filter's rows are checkpointed with the env: a run interrupted and resumed ends
    with the same policy, progress and filter state as one run straight through."""
    import torch

    from physafe.training import train

    cfg = _cfg(f"shield.model_file={_identified_with_noise(tmp_path)}", "shield.estimator=ekf",
               "task.obs_noise_std=[0.0035,0.017,2.0,2.0]", "ppo.num_envs=4", "ppo.num_steps=24",
               "task.episode_seconds=2.0", "total_steps=384", "checkpoint_every=2",
               "ppo.normalize_obs=false")
    full, parts = tmp_path / "full", tmp_path / "parts"
    train(cfg, full, progress=False)
    train(cfg, parts, progress=False, max_updates=3)  # checkpoint at 2, update 3 redone
    train(cfg, parts, progress=False)
    a = torch.load(full / "checkpoint.pt", weights_only=False)
    b = torch.load(parts / "checkpoint.pt", weights_only=False)
    assert a["update"] == b["update"] == 4
    for key, value in a["shield_estimator"].items():
        np.testing.assert_array_equal(value, b["shield_estimator"][key], err_msg=key)
    for key, value in a["policy"].items():
        assert torch.equal(value, b["policy"][key]), key
