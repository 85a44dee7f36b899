"""The paper configurations train with SB3's PPO defaults, read from SB3 itself; the
earlier large-batch settings stay a named preset; precedence and refusals of presets."""

from __future__ import annotations

import inspect
import math

import gymnasium as gym
import pytest
import stable_baselines3
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.policies import ActorCriticPolicy

from physafe.config import (
    ConfigError,
    PPOConfig,
    SB3Config,
    builtin_config_path,
    load_config,
    read_preset,
)
from physafe.training import build_policy

PAPER = ("naive", "balanced", "overpenalised", "ppo_lagrangian", "reward_shaping",
         "balanced_h6", "balanced_h10", "balanced_braking", "adaptive")


def sb3_defaults() -> dict:
    """SB3's PPO, policy and make_vec_env keyword defaults, from their signatures."""
    out = {}
    for fn in (stable_baselines3.PPO.__init__, ActorCriticPolicy.__init__, make_vec_env):
        for name, p in inspect.signature(fn).parameters.items():
            if p.default is not inspect.Parameter.empty:
                out.setdefault(name, p.default)
    return out


@pytest.fixture(scope="module")
def sb3_model():
    """An SB3 PPO at its defaults on a 1-D-action box env (for what no signature says:
    the default net_arch and Adam's settings)."""
    return stable_baselines3.PPO("MlpPolicy", gym.make("Pendulum-v1"), seed=0, device="cpu")


@pytest.mark.parametrize("name", PAPER)
def test_paper_configurations_use_sb3_s_ppo_defaults(name, sb3_model):
    d = sb3_defaults()
    cfg = load_config(builtin_config_path(name))
    p = cfg.ppo
    assert cfg.trainer == "physafe" and cfg.preset == "sb3"
    assert p.num_envs == d["n_envs"]
    assert p.num_steps == d["n_steps"]
    assert cfg.minibatch_size == d["batch_size"] and cfg.batch_size % d["batch_size"] == 0
    assert p.update_epochs == d["n_epochs"]
    assert p.learning_rate == d["learning_rate"] and not p.anneal_lr  # a float: constant
    assert p.gamma == d["gamma"] and p.gae_lambda == d["gae_lambda"]
    assert p.clip_coef == d["clip_range"]
    assert p.clip_vloss == (d["clip_range_vf"] is not None)
    assert p.norm_adv == d["normalize_advantage"]
    assert p.ent_coef == d["ent_coef"] and p.max_grad_norm == d["max_grad_norm"]
    assert p.target_kl == d["target_kl"]
    # physafe's value loss is 0.5 * MSE (tests/test_objectives.py pins it), SB3's is
    # F.mse_loss: the same loss where physafe's coefficient is twice SB3's
    assert 0.5 * p.vf_coef == d["vf_coef"]
    assert p.init_log_std == d["log_std_init"]
    assert not p.normalize_obs  # SB3's PPO does not normalise observations
    assert d["activation_fn"] is torch.nn.Tanh and p.activation == "tanh"
    widths = [m.out_features for m in sb3_model.policy.mlp_extractor.policy_net
              if isinstance(m, torch.nn.Linear)]
    assert list(p.hidden_sizes) == widths
    assert sb3_model.policy.optimizer.defaults["eps"] == 1e-5  # physafe's Adam eps (train.py)


def test_section_sb3_defaults_are_sb3_s():
    d, s = sb3_defaults(), SB3Config()
    for ours, theirs in (("n_envs", "n_envs"), ("n_steps", "n_steps"),
                         ("batch_size", "batch_size"), ("n_epochs", "n_epochs"),
                         ("learning_rate", "learning_rate"), ("gamma", "gamma"),
                         ("gae_lambda", "gae_lambda"), ("clip_range", "clip_range"),
                         ("normalize_advantage", "normalize_advantage"),
                         ("ent_coef", "ent_coef"), ("vf_coef", "vf_coef"),
                         ("max_grad_norm", "max_grad_norm"), ("target_kl", "target_kl"),
                         ("log_std_init", "log_std_init")):
        assert getattr(s, ours) == d[theirs], ours


def test_initialisation_is_sb3_s(sb3_model):
    """Orthogonal init with SB3's gains: every singular value of a layer is its gain
    (sqrt 2 hidden, 0.01 action mean, 1 value head); zero biases; log std at SB3's."""
    cfg = load_config(builtin_config_path("balanced"))
    ours = build_policy(cfg, 3, 1)
    theirs = sb3_model.policy

    def spectra(layers):
        return [torch.linalg.svdvals(m.weight.detach()) for m in layers
                if isinstance(m, torch.nn.Linear)]

    sb3_actor = spectra([*theirs.mlp_extractor.policy_net, theirs.action_net])
    sb3_critic = spectra([*theirs.mlp_extractor.value_net, theirs.value_net])
    for a, b in zip(spectra(ours.actor) + spectra(ours.critic), sb3_actor + sb3_critic):
        torch.testing.assert_close(a, b.to(a.dtype), rtol=1e-5, atol=1e-6)
    gains = [float(s.max()) for s in sb3_actor + sb3_critic]
    assert gains == pytest.approx([math.sqrt(2)] * 2 + [0.01] + [math.sqrt(2)] * 2 + [1.0],
                                  rel=1e-5)
    for m in [*ours.actor, *ours.critic]:
        if isinstance(m, torch.nn.Linear):
            assert not m.bias.any()
    assert torch.equal(ours.log_std, theirs.log_std.detach().to(ours.log_std.dtype))


@pytest.mark.parametrize("name", PAPER)
def test_large_batch_preset_gives_the_earlier_settings(name):
    """--preset large_batch: the PPO settings the paper configs had before (the
    PPOConfig defaults, which stay the defaults of a config without a preset)."""
    cfg = load_config(builtin_config_path(name), ["preset=large_batch"])
    assert cfg.preset == "large_batch" and cfg.ppo == PPOConfig()
    assert cfg.batch_size == 4096 and cfg.minibatch_size == 1024
    same = load_config(builtin_config_path(name))
    assert cfg.safety == same.safety and cfg.task == same.task  # only the PPO changes


def test_precedence_defaults_preset_file_set(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("preset: sb3\nppo:\n  update_epochs: 3\n")
    cfg = load_config(path)
    assert cfg.ppo.update_epochs == 3 and cfg.ppo.num_steps == 2048  # file over preset
    cfg = load_config(path, ["ppo.update_epochs=7"])
    assert cfg.ppo.update_epochs == 7  # --set over the file
    cfg = load_config(path, ["preset=large_batch"])  # --set preset replaces the file's
    assert cfg.ppo.update_epochs == 3 and cfg.ppo.num_steps == 64
    assert load_config(None).preset is None and load_config(None).ppo == PPOConfig()
    # a saved config (every key explicit) loads back equal
    from physafe.config import save_config

    save_config(load_config(builtin_config_path("balanced")), tmp_path / "saved.yaml")
    assert load_config(tmp_path / "saved.yaml") == load_config(builtin_config_path("balanced"))


def test_unknown_preset_is_refused_by_name():
    with pytest.raises(ConfigError, match=r"preset = 'huge'.*'sb3', 'large_batch'"):
        load_config(builtin_config_path("balanced"), ["preset=huge"])
    with pytest.raises(ConfigError, match="preset"):
        read_preset("../naive")


def test_cli_preset_flag(tmp_path):
    from physafe.cli import _preset_overrides, build_parser

    args = build_parser().parse_args(["reproduce", "--preset", "large_batch", "--quick"])
    assert _preset_overrides(args) == ["preset=large_batch"]
    args = build_parser().parse_args(["train", "--config", "naive", "--out", "x"])
    assert _preset_overrides(args) == []


def test_settings_label_names_the_matching_preset():
    from physafe.config.settings import settings_label

    cfg = load_config(builtin_config_path("balanced"))
    assert settings_label(cfg) == ("preset sb3 (1 env x 2048 steps, minibatch 64, 10 epochs, "
                                   "lr 0.0003 constant, log-std init 0)")
    cfg = load_config(builtin_config_path("naive"), ["preset=large_batch"])
    assert settings_label(cfg) == ("preset large_batch (64 envs x 64 steps, minibatch 1024, "
                                   "4 epochs, lr 0.0003 annealed, log-std init -0.5)")
    # a changed key is no preset any more, whatever the file says
    cfg = load_config(builtin_config_path("naive"), ["ppo.update_epochs=3"])
    assert settings_label(cfg).startswith("custom PPO settings (1 env x 2048 steps")
    assert settings_label(load_config(builtin_config_path("naive"), ["trainer=sb3"])) \
        .startswith("SB3's PPO (trainer sb3: 1 env x 2048 steps, minibatch 64, 10 epochs")


def test_report_section_of_another_preset_says_its_settings(tmp_path):
    """`physafe report --also DIR`: the other reproduction's tables, headed by the
    settings its runs' resolved configs were trained with."""
    import json

    from physafe.config import save_config
    from physafe.evaluation.metrics import METRIC_NAMES
    from physafe.reporting.report import other_settings_section, settings_line
    from physafe.reporting.summary import collect_results

    for seed in (0, 1):
        run = tmp_path / "runs" / "naive" / f"seed_{seed}"
        run.mkdir(parents=True)
        save_config(load_config(builtin_config_path("naive"),
                                ["preset=large_batch", f"seed={seed}"]), run / "config.yaml")
        metrics = {k: 0.1 * (seed + 1) for k in (*METRIC_NAMES, "predicted_violation_rate")}
        (run / "result.json").write_text(json.dumps(
            {"config": "naive", "name": "naive", "lam": 0.0, "seed": seed,
             "profile": metrics, "steps": metrics}))
    line = settings_line(collect_results(tmp_path))
    assert line == ("Settings: naive: preset large_batch (64 envs x 64 steps, minibatch "
                    "1024, 4 epochs, lr 0.0003 annealed, log-std init -0.5).")
    text = "\n".join(other_settings_section(tmp_path))
    assert line in text and "| naive (lambda=0) | 2 |" in text
    assert "rings" in text and "no MPC row" in text
