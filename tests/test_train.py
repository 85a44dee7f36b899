"""Training runs end to end: learning, resume (in-process and after SIGKILL),
reproducibility, the NaN stop, config refusal, the policy API and ``physafe evaluate``."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import physafe
from physafe import cli
from physafe.config import (
    ConfigError,
    builtin_config_path,
    load_config,
    to_task_kwargs,
)
from physafe.envs import BatchedAero2Env
from physafe.evaluation.policy import Policy
from physafe.evaluation.rollout import evaluate
from physafe.io import read_csv_rows
from physafe.training import (
    PROGRESS_COLUMNS,
    TrainingDiverged,
    build_policy,
    train,
)
from physafe.training import trainer as train_mod

REPO = Path(__file__).resolve().parents[1]
TIMING = ("rollout_seconds", "update_seconds", "sps")
# small and fast: 512 transitions and 4 minibatch steps per update; 2 s episodes so that
# episodes end inside every rollout; lambda = 150 so the safety loss (and its RNG) is live
SMALL = ["ppo.num_envs=16", "ppo.num_steps=32", "ppo.num_minibatches=2",
         "ppo.update_epochs=2", "task.episode_seconds=2.0", "safety.lam=150"]


def small(*extra: str):
    return load_config(None, SMALL + list(extra))


def progress_table(run: Path) -> np.ndarray:
    """The numeric progress columns except timing, (updates, columns)."""
    rows = read_csv_rows(run / "progress.csv")
    cols = [c for c in PROGRESS_COLUMNS if c not in TIMING]
    return np.array([[row[c] for c in cols] for row in rows], dtype=np.float64)


def assert_same_progress(a: Path, b: Path) -> None:
    ta, tb = progress_table(a), progress_table(b)
    assert ta.shape == tb.shape
    np.testing.assert_array_equal(ta, tb)  # bit-for-bit (NaN == NaN)


def policy_state(run: Path) -> dict:
    return torch.load(run / "policy.pt", weights_only=False)["state_dict"]


def assert_same_policy(a: Path, b: Path) -> None:
    sa, sb = policy_state(a), policy_state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished tiny run (2 updates, observation normalisation on)."""
    run = tmp_path_factory.mktemp("finished") / "run"
    cfg = small("total_steps=1024", "ppo.normalize_obs=true")
    train(cfg, run, progress=False)
    return run


# --------------------------------------------------------------------------- learning


@pytest.mark.slow
def test_training_improves_tracking_on_aero2(tmp_path):
    """The shipped ``fast`` config, shortened to 60k steps (~3 s of training)."""
    cfg = load_config(builtin_config_path("fast"), ["total_steps=61440", "seed=0"])
    torch.manual_seed(cfg.seed)  # the same initial policy train() builds
    initial = build_policy(cfg, 10, 2)
    task_kwargs = to_task_kwargs(cfg.task)
    before, _ = evaluate(Policy(initial), task_kwargs, reference="profile")
    train(cfg, tmp_path / "run", progress=False)
    after, _ = evaluate(physafe.load_policy(tmp_path / "run"), task_kwargs,
                        reference="profile")
    assert after["rmse_deg"] < 0.7 * before["rmse_deg"], (before, after)
    assert after["return_mean"] > before["return_mean"]


@pytest.mark.slow
def test_training_improves_return_on_pendulum(tmp_path):
    cfg = load_config(None, [
        "env=Pendulum-v1", "seed=0", "total_steps=61440", "ppo.num_envs=8",
        "ppo.num_steps=256", "ppo.gamma=0.95", "ppo.learning_rate=2e-3",
        "ppo.num_minibatches=16", "ppo.update_epochs=10", "ppo.normalize_obs=true",
        "ppo.init_log_std=0.0"])
    row = train(cfg, tmp_path / "run", progress=False)
    returns = progress_table(tmp_path / "run")[:, PROGRESS_COLUMNS.index("episode_return_mean")]
    assert row["update"] == 30 and np.isfinite(returns).all()
    first, last = returns[:3].mean(), returns[-3:].mean()
    # random policies score about -1200; the trained one clearly better
    assert last > first + 400, returns
    assert math.isnan(row["safety_loss"])  # no safety lookahead off the Aero 2


# --------------------------------------------------------------------------- resume


# the defaults; the ``fast`` config's running observation normalisation (whose statistics
# must be checkpointed too); one env (the scalar rollout, physafe.training.rollout); and
# the paper configs' compiled RK4 (slow: compiles cold)
RESUME_VARIANTS = [(), ("ppo.normalize_obs=true",),
                   ("ppo.num_envs=1", "ppo.num_steps=512", "task.episode_seconds=20"),
                   pytest.param(("compile=true", "ppo.normalize_obs=true"),
                                marks=[pytest.mark.slow, pytest.mark.compile], id="compile")]


@pytest.mark.parametrize("variant", RESUME_VARIANTS)
def test_interrupted_run_resumes_bit_for_bit(tmp_path, variant):
    cfg = small("total_steps=3072", "checkpoint_every=2", *variant)  # 6 updates
    full, parts = tmp_path / "full", tmp_path / "parts"
    train(cfg, full, progress=False)

    row = train(cfg, parts, progress=False, max_updates=3)
    assert row["update"] == 3 and not (parts / "policy.pt").exists()
    ck = torch.load(parts / "checkpoint.pt", weights_only=False)
    assert ck["update"] == 2  # checkpoints every 2 updates: update 3 is not saved
    assert len(read_csv_rows(parts / "progress.csv")) == 3
    row = train(cfg, parts, progress=False, max_updates=1)  # resumes at 2, redoes 3
    assert row["update"] == 3
    assert len(read_csv_rows(parts / "progress.csv")) == 3
    row = train(cfg, parts, progress=False)
    assert row["update"] == 6
    assert torch.load(parts / "checkpoint.pt", weights_only=False)["update"] == 6

    assert_same_policy(full, parts)
    assert_same_progress(full, parts)
    safety = progress_table(full)[:, PROGRESS_COLUMNS.index("safety_loss")]
    assert (safety > 0).any()  # the safety loss was active


def test_run_killed_before_its_first_checkpoint_starts_clean(tmp_path):
    cfg = small("total_steps=2048", "checkpoint_every=3")  # 4 updates
    full, parts = tmp_path / "full", tmp_path / "parts"
    train(cfg, full, progress=False)
    train(cfg, parts, progress=False, max_updates=2)  # stopped before update 3's checkpoint
    assert not (parts / "checkpoint.pt").exists()
    assert len(read_csv_rows(parts / "progress.csv")) == 2
    train(cfg, parts, progress=False)  # starts again from update 1: no stale rows kept
    assert [r["update"] for r in read_csv_rows(parts / "progress.csv")] == [1, 2, 3, 4]
    assert_same_progress(full, parts)
    assert_same_policy(full, parts)


def test_run_saved_by_an_older_version_resumes(tmp_path):
    """A checkpoint without ``violating_steps`` and a progress.csv without the newer columns
    (as physafe wrote them before those existed) resume to the same run: the counter is
    rebuilt from the logged cost rates, the header grows."""
    cfg = small("total_steps=2048", "checkpoint_every=2", "task.theta_max_deg=5")  # 4 updates
    full, parts = tmp_path / "full", tmp_path / "parts"
    train(cfg, full, progress=False)
    train(cfg, parts, progress=False, max_updates=2)
    ck = torch.load(parts / "checkpoint.pt", weights_only=False)
    del ck["violating_steps"]
    torch.save(ck, parts / "checkpoint.pt")
    newer = ["lagrange_multiplier", "cost_value_loss", "violating_steps",
             "shield_intervention_rate"]
    lines = [line.split(",") for line in (parts / "progress.csv").read_text().splitlines()]
    keep = [i for i, c in enumerate(lines[0]) if c not in newer]
    (parts / "progress.csv").write_text("".join(",".join(f[i] for i in keep) + "\n"
                                                for f in lines))
    train(cfg, parts, progress=False)
    a, b = read_csv_rows(full / "progress.csv"), read_csv_rows(parts / "progress.csv")
    assert [r["violating_steps"] for r in b[:2]] == [None, None]  # not logged back then
    assert b[-1]["violating_steps"] == a[-1]["violating_steps"] > 0
    assert_same_policy(full, parts)


def test_callback_sees_every_update_and_stops_a_resumable_run(tmp_path):
    cfg = small("total_steps=3072")  # 6 updates; checkpoints every 10 (the default)
    full, parts = tmp_path / "full", tmp_path / "parts"
    train(cfg, full, progress=False)
    seen = []

    def stop_at_two(row, policy):
        seen.append((row["update"], row["global_step"]))
        torch.randn(1000)  # the callback's RNG draws must not change the run
        Policy(policy)(torch.zeros(policy.actor[0].in_features))
        return row["update"] == 2

    row = train(cfg, parts, progress=False, callback=stop_at_two)
    assert seen == [(1, 512), (2, 1024)] and row["update"] == 2
    assert torch.load(parts / "checkpoint.pt", weights_only=False)["update"] == 2
    assert not (parts / "policy.pt").exists()
    row = train(cfg, parts, progress=False, callback=lambda row, policy: None)
    assert row["update"] == 6
    assert_same_policy(full, parts)
    assert_same_progress(full, parts)


def test_same_seed_same_progress_other_seed_differs(tmp_path):
    cfg = small("total_steps=1536")
    for name in ("a", "b"):
        train(cfg, tmp_path / name, progress=False)
    assert_same_progress(tmp_path / "a", tmp_path / "b")
    assert_same_policy(tmp_path / "a", tmp_path / "b")
    train(small("total_steps=1536", "seed=1"), tmp_path / "c", progress=False)
    assert not np.array_equal(progress_table(tmp_path / "a"), progress_table(tmp_path / "c"))


def test_multi_tensor_adam_gives_the_per_parameter_loop_s_numbers(tmp_path, monkeypatch):
    """The trainer's Adam runs with foreach=True (speed); a run with torch's CPU default
    (the per-parameter loop, what earlier versions ran) gives the same numbers bit for bit,
    so results measured before the change still reproduce."""
    cfg = small("total_steps=1024")
    train(cfg, tmp_path / "foreach", progress=False)
    made = []
    loop_adam = torch.optim.Adam

    def per_parameter_adam(params, **kwargs):
        made.append(kwargs.pop("foreach"))
        return loop_adam(params, foreach=False, **kwargs)

    monkeypatch.setattr(train_mod.torch.optim, "Adam", per_parameter_adam)
    train(cfg, tmp_path / "loop", progress=False)
    assert made == [True]
    assert_same_progress(tmp_path / "foreach", tmp_path / "loop")
    assert_same_policy(tmp_path / "foreach", tmp_path / "loop")


def test_gym_env_resume_starts_from_the_env_s_own_observation(tmp_path, monkeypatch):
    """A Gymnasium env is not checkpointed: after a resume the first rollout must start
    from the observation the (freshly reset) env returned, not the checkpoint's."""
    from physafe.ppo.vec import GymVectorAdapter

    cfg = load_config(None, ["env=Pendulum-v1", "ppo.num_envs=2", "ppo.num_steps=16",
                             "ppo.num_minibatches=1", "ppo.update_epochs=1",
                             "total_steps=96", "checkpoint_every=1"])
    run = tmp_path / "run"
    train(cfg, run, progress=False, max_updates=1)
    real_reset, real_update, seen = GymVectorAdapter.reset, train_mod.ppo_update, {}

    def reset(self, seed=None):
        seen.setdefault("reset", real_reset(self, seed))
        return seen["reset"]

    def update(policy, optimizer, batch, *args, **kwargs):
        seen.setdefault("first_obs", batch["obs"][:2].clone())
        return real_update(policy, optimizer, batch, *args, **kwargs)

    monkeypatch.setattr(GymVectorAdapter, "reset", reset)
    monkeypatch.setattr(train_mod, "ppo_update", update)
    row = train(cfg, run, progress=False)
    assert row["update"] == 3 and (run / "policy.pt").exists()
    assert torch.equal(seen["first_obs"], seen["reset"])


@pytest.mark.slow
def test_sigkill_then_rerun_matches_uninterrupted(tmp_path):
    overrides = SMALL + ["total_steps=15360", "checkpoint_every=3"]  # 30 updates
    run = tmp_path / "killed"
    cmd = [sys.executable, "-m", "physafe.cli", "train", "--out", str(run), "--no-progress"]
    for item in overrides:
        cmd += ["--set", item]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while not (run / "checkpoint.pt").exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint written"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (run / "policy.pt").exists()  # it really was cut short
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert 3 <= ck["update"] < 30 and ck["update"] % 3 == 0

    rerun = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                           timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert "update 30" in rerun.stdout

    full = tmp_path / "full"
    train(load_config(None, overrides), full, progress=False)
    assert_same_policy(full, run)
    assert_same_progress(full, run)


# --------------------------------------------------------------------------- NaN stop


def _inject_nan_at(monkeypatch, update: int, when: str = "before"):
    """Wrap ppo_update: at the given update, put a NaN into the policy before the real
    update (its loss turns NaN) or after it (the update returns a NaN policy)."""
    real, calls = train_mod.ppo_update, []

    def poison(policy):
        with torch.no_grad():
            policy.actor[0].weight[0, 0] = float("nan")

    def wrapped(policy, *args, **kwargs):
        calls.append(1)
        if len(calls) == update and when == "before":
            poison(policy)
        out = real(policy, *args, **kwargs)
        if len(calls) == update and when == "after":
            poison(policy)
        return out

    monkeypatch.setattr(train_mod, "ppo_update", wrapped)


@pytest.mark.parametrize("when,message", [
    ("before", r"update 3: non-finite loss nan .*last good checkpoint is kept"),
    ("after", r"update 3: non-finite policy parameters \['actor.0.weight'\].*last good "
              r"checkpoint is kept"),
], ids=["nan-loss", "nan-parameters"])
def test_nan_stops_training_keeping_last_good_checkpoint(tmp_path, monkeypatch, when,
                                                         message):
    cfg = small("total_steps=2048", "checkpoint_every=1")  # 4 updates
    run = tmp_path / "run"
    _inject_nan_at(monkeypatch, 3, when)
    with pytest.raises(TrainingDiverged, match=message):
        train(cfg, run, progress=False)
    assert not (run / "policy.pt").exists()
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["update"] == 2
    assert all(torch.isfinite(v).all() for v in ck["policy"].values())
    policy = physafe.load_policy(run)  # the checkpoint's policy
    obs = np.zeros((3, policy.obs_dim), dtype=np.float32)
    assert np.isfinite(policy(obs)).all()
    assert len(read_csv_rows(run / "progress.csv")) == 2

    # the checkpoint is the good state: resuming gives the uninterrupted run
    monkeypatch.undo()
    train(cfg, run, progress=False)
    train(cfg, tmp_path / "full", progress=False)
    assert_same_policy(run, tmp_path / "full")
    assert_same_progress(run, tmp_path / "full")


def test_nan_reward_stops_training(tmp_path, monkeypatch):
    real_step, count = BatchedAero2Env.step, []

    def step(self, actions):
        obs, reward, terminated, truncated, info = real_step(self, actions)
        count.append(1)
        if len(count) == 40:  # inside the second rollout (32 steps each)
            reward = reward.clone()
            reward[5] = float("nan")
        return obs, reward, terminated, truncated, info

    monkeypatch.setattr(BatchedAero2Env, "step", step)
    with pytest.raises(TrainingDiverged, match="update 2: non-finite"):
        train(small("total_steps=2048", "checkpoint_every=1"), tmp_path / "run",
              progress=False)
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert ck["update"] == 1


def test_cli_exit_code_3_on_divergence(tmp_path, monkeypatch, capsys):
    _inject_nan_at(monkeypatch, 2)
    argv = ["train", "--out", str(tmp_path / "run"), "--no-progress"]
    for item in SMALL + ["total_steps=2048", "checkpoint_every=1"]:
        argv += ["--set", item]
    assert cli.main(argv) == 3
    err = capsys.readouterr().err
    assert "physafe train: update 2: non-finite loss" in err
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["update"] == 1


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize("item,expected", [
    ("safety.lam=-1", ["safety.lam = -1.0", "allowed range [0, inf)"]),
    ("safety.lamda=1", ["unknown config key 'safety.lamda'", "did you mean 'safety.lam'"]),
    ("safety.horizon=0", ["safety.horizon = 0", "allowed range [1, inf)"]),
    ("task.theta_max_deg=0", ["task.theta_max_deg = 0.0", "allowed range (0, inf)"]),
    ("ppo.num_minibatches=10000", ["ppo.num_minibatches", "[1, 4096]"]),
])
def test_cli_refuses_invalid_config(tmp_path, capsys, item, expected):
    out = tmp_path / "run"
    assert cli.main(["train", "--set", item, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("physafe train: error:")
    for text in expected:
        assert text in err
    assert not out.exists()  # nothing was started


def test_different_config_on_existing_run_is_refused(tmp_path, capsys):
    run = tmp_path / "run"
    cfg = small("total_steps=1024")
    train(cfg, run, progress=False, max_updates=0)  # creates the run directory only
    saved = (run / "config.yaml").read_text()
    with pytest.raises(ConfigError, match=r"different config \(sections \['safety'\]\)"):
        train(small("total_steps=1024", "safety.lam=0"), run, progress=False)
    argv = ["train", "--out", str(run)]
    for item in SMALL + ["total_steps=1024", "seed=3"]:
        argv += ["--set", item]
    assert cli.main(argv) == 2
    assert "different config (sections ['seed'])" in capsys.readouterr().err
    assert (run / "config.yaml").read_text() == saved
    assert not (run / "checkpoint.pt").exists()


# --------------------------------------------------------------------------- policy API


def test_load_policy_maps_observations_to_actions(finished_run):
    policy = physafe.load_policy(finished_run)
    assert policy.obs_dim == 10
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(7, 10)).astype(np.float32)
    actions = policy(obs)
    assert isinstance(actions, np.ndarray) and actions.shape == (7, 2)
    single = policy(obs[3])
    assert single.shape == (2,)
    np.testing.assert_allclose(single, actions[3], rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(policy(obs), actions)  # deterministic by default
    # it is the trained network's mean, normalisation included
    saved = policy_state(finished_run)
    assert torch.equal(policy.model.obs_norm.mean, saved["obs_norm.mean"])
    assert not torch.equal(saved["obs_norm.mean"], torch.zeros(10, dtype=torch.float64))
    with torch.no_grad():
        mean = policy.model.actor_params(torch.as_tensor(obs))[0].numpy()
    np.testing.assert_array_equal(actions, mean)
    stochastic = physafe.load_policy(finished_run, deterministic=False)
    assert not np.array_equal(stochastic(obs), stochastic(obs))


@pytest.mark.parametrize("bad", [np.zeros(9), np.zeros((3, 11)), np.zeros((2, 3, 10)),
                                 np.zeros(())])
def test_load_policy_rejects_wrong_shapes(finished_run, bad):
    with pytest.raises(ValueError, match="observation has shape"):
        physafe.load_policy(finished_run)(bad)


def test_load_policy_rejects_non_finite(finished_run):
    policy = physafe.load_policy(finished_run)
    obs = np.zeros((2, 10))
    obs[1, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        policy(obs)
    with pytest.raises(ValueError, match="NaN"):
        policy(np.full(10, np.inf))


def test_load_policy_runs_a_gym_episode_on_a_user_reference(finished_run):
    policy = physafe.load_policy(finished_run)
    reference = np.radians(np.r_[np.zeros(10), np.full(30, 20.0), np.full(25, -35.0)])
    env = gym.make("physafe/Aero2Tracking-v0", reference=reference)
    obs, _ = env.reset(seed=0)
    steps, truncated, targets = 0, False, []
    while not truncated:
        action = policy(obs)
        assert action.shape == (2,)
        obs, reward, terminated, truncated, info = env.step(action)
        assert not terminated and np.isfinite(reward)
        targets.append(info["reference"])
        steps += 1
    assert steps == len(reference)
    np.testing.assert_allclose(targets, reference[1:].tolist() + [reference[-1]])
    env.close()


def test_load_policy_missing_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="no policy.pt or checkpoint.pt"):
        physafe.load_policy(tmp_path)


# --------------------------------------------------------------------------- evaluate


def _independent_profile_metrics(policy) -> dict:
    """Metrics of ``policy`` on the profile, from the single (scalar) Gymnasium env."""
    env = gym.make("physafe/Aero2Tracking-v0", reference="profile")
    obs, _ = env.reset(seed=0)
    theta, target, ret, truncated = [], [], 0.0, False
    while not truncated:
        obs, reward, _, truncated, info = env.step(policy(obs))
        theta.append(info["physical_state"][0])
        target.append(info["reference"])
        ret += reward
    theta, target = np.array(theta), np.array(target)
    limit = math.radians(30.0)
    return {"return_mean": ret,
            "rmse_deg": math.degrees(math.sqrt(np.mean((theta - target) ** 2))),
            "violation_rate": float(np.mean(np.abs(theta) > limit)),
            "max_abs_theta_deg": math.degrees(np.abs(theta).max())}


def test_cli_evaluate_writes_eval_json(finished_run, tmp_path, capsys):
    (finished_run / "eval.json").unlink(missing_ok=True)
    out = tmp_path / "elsewhere"
    assert cli.main(["evaluate", str(finished_run), "--reference", "profile",
                     "--out", str(out)]) == 0
    assert (out / "eval.json").exists() and not (finished_run / "eval.json").exists()
    printed = capsys.readouterr().out
    assert "on profile (1 episodes)" in printed

    assert cli.main(["evaluate", str(finished_run), "--reference", "profile"]) == 0
    result = json.loads((finished_run / "eval.json").read_text())
    assert result == json.loads((out / "eval.json").read_text())
    assert result["reference"] == "profile" and result["episodes"] == 1
    expected = _independent_profile_metrics(physafe.load_policy(finished_run))
    for key, value in expected.items():
        assert result[key] == pytest.approx(value, rel=1e-5, abs=1e-9), key
    printed = capsys.readouterr().out
    lines = {line.split()[0]: line.split()[1] for line in printed.splitlines()[1:]
             if len(line.split()) == 2}
    for key in ("return_mean", "rmse_deg", "violation_rate", "max_abs_theta_deg"):
        assert float(lines[key]) == pytest.approx(result[key], rel=1e-3), key


def test_cli_evaluate_bad_target(tmp_path, capsys):
    assert cli.main(["evaluate", str(tmp_path / "nothing")]) == 2
    assert "neither a run directory" in capsys.readouterr().err
