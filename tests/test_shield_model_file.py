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
