"""``trainer: sb3`` run directories, resume, the reproduction job, and evaluating any run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

from physafe.cli import main  # noqa: E402
from physafe.config import ConfigError, load_config  # noqa: E402
from physafe.evaluation.evaluate_run import evaluate_target  # noqa: E402
from physafe.evaluation.policy import load_policy  # noqa: E402
from physafe.io import read_csv_rows  # noqa: E402
from physafe.sb3.policy import SB3Policy  # noqa: E402
from physafe.training import PROGRESS_COLUMNS, train  # noqa: E402

TINY = ["trainer=sb3", "total_steps=256", "sb3.n_steps=64", "sb3.batch_size=32",
        "sb3.n_epochs=1", "compile=false", "checkpoint_every=1",
        "task.episode_seconds=3.0"]


def test_cli_trains_sb3_into_the_physafe_run_layout_and_evaluates(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--config", "balanced", "--trainer", "sb3", "--out", str(out),
            "--no-progress"]
    assert main([*args, *sum((["--set", s] for s in TINY[1:]), [])]) == 0
    for name in ("config.yaml", "progress.csv", "plant.json", "policy.zip",
                 "checkpoint_sb3.pt"):
        assert (out / name).exists(), name
    assert any((out / "tb").iterdir())
    rows = read_csv_rows(out / "progress.csv")
    assert list(rows[0]) == list(PROGRESS_COLUMNS)
    assert [int(r["update"]) for r in rows] == [1, 2, 3, 4]
    assert [int(r["global_step"]) for r in rows] == [64, 128, 192, 256]
    assert all(np.isfinite(float(r["safety_loss"])) for r in rows)
    assert load_config(out / "config.yaml").safety.lam == 150.0
    # the policy physafe evaluates is the one plain SB3 loads from policy.zip
    policy = load_policy(out)
    assert isinstance(policy, SB3Policy)
    obs = np.random.default_rng(0).normal(size=(4, 10)).astype(np.float32)
    sb3_actions, _ = PPO.load(out / "policy.zip", device="cpu").predict(obs, deterministic=True)
    np.testing.assert_allclose(np.clip(policy(obs), -1, 1), sb3_actions, rtol=1e-6)
    result = evaluate_target(str(out), reference="steps", episodes=2)
    assert result["episodes"] == 2 and 0 <= result["predicted_violation_rate"] <= 1
    assert json.loads((out / "eval.json").read_text())["rmse_deg"] == result["rmse_deg"]


def test_sb3_run_resumes_from_its_checkpoint(tmp_path):
    cfg = load_config(None, TINY)
    out = tmp_path / "run"
    train(cfg, out, progress=False, max_updates=2)
    assert not (out / "policy.zip").exists()
    assert [int(r["update"]) for r in read_csv_rows(out / "progress.csv")] == [1, 2]
    row = train(cfg, out, progress=False)
    assert int(row["update"]) == 4 and int(row["global_step"]) == 256
    rows = read_csv_rows(out / "progress.csv")
    assert [int(r["global_step"]) for r in rows] == [64, 128, 192, 256]
    saved = torch.load(out / "checkpoint_sb3.pt", weights_only=False)
    assert saved["update"] == 4 and saved["global_step"] == 256
    assert (out / "policy.zip").exists()
    with pytest.raises(ConfigError, match="different config"):
        train(load_config(None, [*TINY, "seed=1"]), out, progress=False)


def test_reproduction_job_on_an_sb3_config_writes_the_usual_result(tmp_path):
    from physafe.studies.jobs import resolve_config_path, run_one

    job = {"run_dir": str(tmp_path / "seed_0"), "config": "naive",
           "config_path": str(resolve_config_path("naive")), "overrides": TINY, "seed": 0,
           "eval_episodes": 1, "eval_every": 2}
    result = run_one(job)
    assert {"steps", "profile"} <= set(result)
    assert np.isfinite(result["profile"]["rmse_deg"])
    curve = read_csv_rows(tmp_path / "seed_0" / "eval_curve.csv")
    assert [int(r["update"]) for r in curve] == [2, 4]


@pytest.mark.parametrize("trainer", ["physafe", "sb3"])
def test_a_pendulum_run_is_evaluated_on_pendulum(tmp_path, trainer):
    items = ["env=Pendulum-v1", f"trainer={trainer}", "total_steps=256",
             "ppo.num_envs=2", "ppo.num_steps=64", "sb3.n_steps=128", "sb3.batch_size=64",
             "sb3.n_epochs=1"]
    out = tmp_path / trainer
    train(load_config(None, items), out, progress=False)
    result = evaluate_target(str(out), episodes=2, seed=5)
    assert result["reference"] == "Pendulum-v1" and result["episodes"] == 2
    assert result["episode_length_mean"] == 200
    if trainer == "sb3":  # SB3's own evaluation of the same model on the same episodes
        import gymnasium as gym

        env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
        env.seed(5)
        model = PPO.load(out / "policy.zip", device="cpu")
        mean, _ = evaluate_policy(model, env, n_eval_episodes=2, deterministic=True,
                                  warn=False)
        assert result["return_mean"] == pytest.approx(mean, rel=1e-6)
    with pytest.raises(ValueError, match="need the Aero 2"):
        evaluate_target(str(out), episodes=1, plant={"mismatch": "mild"})


@pytest.mark.parametrize("items,match", [
    (["trainer=sb3", "lagrangian.enabled=true"], "lagrangian.enabled = True"),
    (["trainer=sb3", "shield.enabled=true"], "shield.enabled = True"),
    (["trainer=sb3", "safety.terminal=braking"], "safety.terminal = 'braking'"),
    (["trainer=sb3", "env=Pendulum-v1", "safety.lam=5"], "safety.lam = 5.0"),
    (["trainer=sb3", "sb3.batch_size=1"], "sb3.batch_size"),
    (["trainer=sb3", "sb3.vec_env=ray"], "sb3.vec_env"),
    (["trainer=keras"], "trainer"),
    (["trainer=sb3", "device=cuda"], "device = 'cuda'"),
])
def test_sb3_config_errors_name_the_key(items, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, items)


def test_sb3_defaults_are_sb3_ppo_defaults():
    """The section's defaults are SB3's own (read from SB3, not restated)."""
    import inspect

    from stable_baselines3.common.policies import ActorCriticPolicy

    cfg = load_config(None, ["trainer=sb3"]).sb3
    sig = inspect.signature(PPO.__init__).parameters
    for key in ("n_steps", "batch_size", "n_epochs", "learning_rate", "gamma", "gae_lambda",
                "clip_range", "normalize_advantage", "ent_coef", "vf_coef", "max_grad_norm",
                "target_kl"):
        assert getattr(cfg, key) == sig[key].default, key
    pol = inspect.signature(ActorCriticPolicy.__init__).parameters
    assert cfg.log_std_init == pol["log_std_init"].default
    assert pol["activation_fn"].default is torch.nn.Tanh and cfg.activation == "tanh"
    assert cfg.n_envs == 1 and cfg.net_arch == (64, 64)  # SB3's MlpPolicy: [64, 64] each
