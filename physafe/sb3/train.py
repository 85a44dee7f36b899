"""``trainer: sb3``: one training run with Stable-Baselines3's PPO into a physafe run directory.

The directory has the physafe trainer's layout: ``config.yaml``, ``progress.csv`` (the same
columns, :data:`physafe.training.run_dir.PROGRESS_COLUMNS`; those SB3 has no counterpart
for are NaN), ``plant.json`` (Aero 2), TensorBoard events in ``tb/`` (SB3's own logger:
``rollout/*``, ``train/*`` including ``train/safety_loss`` and
``train/predicted_violation_rate``), and, instead of the physafe trainer's ``.pt`` files:

* ``checkpoint_sb3.pt``: the SB3 model zip (bytes) plus the run's counters (update,
  episode windows), written atomically every ``checkpoint_every`` updates. Restarting the
  same command resumes from it: SB3 restores the policy, optimiser, step count and the
  learning-rate schedule's progress; the environments restart from a fresh reset (SB3
  cannot save a VecEnv), so a resumed run is not bit-identical to an uninterrupted one.
* ``policy.zip``: the final SB3 model (``stable_baselines3.PPO.load`` reads it;
  ``physafe.load_policy(run_dir)`` wraps it as physafe's policy callable).

Hyperparameters come from section ``sb3`` (SB3's PPO defaults: one env, n_steps 2048,
batch 64, 10 epochs, lr 3e-4 constant, [64, 64] tanh, log_std 0); the penalty from
section ``safety`` (lam, horizon, theta_max_deg, substeps, action_mode) and ``compile``.
"""

from __future__ import annotations

import collections
import io
import math
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from physafe.config import TrainConfig, to_task_kwargs
from physafe.io import (
    append_csv_row,
    atomic_torch_save,
    atomic_write_bytes,
    read_csv_rows,
)
from physafe.sb3.policy import CHECKPOINT, FINAL
from physafe.training.run_dir import (
    PROGRESS_COLUMNS,
    check_run_dir,
    truncate_progress,
    write_plant_record,
)


def _ppo_kwargs(cfg: TrainConfig) -> dict:
    s = cfg.sb3
    act = torch.nn.Tanh if s.activation == "tanh" else torch.nn.ReLU
    return {"n_steps": s.n_steps, "batch_size": s.batch_size, "n_epochs": s.n_epochs,
            "learning_rate": s.learning_rate, "gamma": s.gamma, "gae_lambda": s.gae_lambda,
            "clip_range": s.clip_range, "normalize_advantage": s.normalize_advantage,
            "ent_coef": s.ent_coef, "vf_coef": s.vf_coef, "max_grad_norm": s.max_grad_norm,
            "target_kl": s.target_kl, "seed": cfg.seed, "device": cfg.device,
            "policy_kwargs": {"net_arch": list(s.net_arch), "activation_fn": act,
                              "log_std_init": s.log_std_init}}


def window_length(cfg: TrainConfig) -> int:
    """Targets per reference window the lookahead reads: H + preview + 1."""
    return cfg.safety.horizon + cfg.task.preview + 1


def build_sb3_env(cfg: TrainConfig):
    """The SB3 VecEnv of the run: the Aero 2 (``sb3.vec_env``), or a Gymnasium id."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from physafe.envs import make_task
    from physafe.sb3.envs import make_aero2_vec_env

    s = cfg.sb3
    if cfg.env is None:
        return make_aero2_vec_env(s.n_envs, window_length(cfg), s.vec_env, seed=cfg.seed,
                                  task=make_task(**to_task_kwargs(cfg.task)),
                                  compile=cfg.compile)
    if s.vec_env == "batched":
        raise ValueError(f"sb3.vec_env = 'batched': the batched env is the Aero 2's "
                         f"(env = {cfg.env!r}); allowed 'dummy', 'subproc'")
    cls = DummyVecEnv if s.vec_env == "dummy" else SubprocVecEnv
    return make_vec_env(cfg.env, n_envs=s.n_envs, seed=cfg.seed, vec_env_cls=cls)


def build_sb3_model(cfg: TrainConfig, env):
    """PhysafePPO on the Aero 2 (lam from ``safety``), SB3's plain PPO on any other env."""
    from stable_baselines3 import PPO

    from physafe.sb3.ppo import PhysafePPO

    if cfg.env is not None:
        return PPO("MlpPolicy", env, **_ppo_kwargs(cfg))
    s = cfg.safety
    theta_max = None if s.theta_max_deg is None else math.radians(s.theta_max_deg)
    return PhysafePPO("MlpPolicy", env, lam=s.lam, horizon=s.horizon, theta_max=theta_max,
                      substeps=s.substeps, action_mode=s.action_mode, compile=cfg.compile,
                      **_ppo_kwargs(cfg))


def _model_class(cfg: TrainConfig):
    from stable_baselines3 import PPO

    from physafe.sb3.ppo import PhysafePPO

    return PPO if cfg.env is not None else PhysafePPO


def model_bytes(model) -> bytes:
    buf = io.BytesIO()
    model.save(buf)
    return buf.getvalue()


class _RunRecorder(BaseCallback):
    """Writes physafe's progress.csv rows (one per PPO update) and the checkpoints.

    SB3 calls ``on_rollout_start`` after the previous update's ``train()``, so the row of
    update k (with SB3's ``train/*`` values of k, not yet dumped) is written there, and the
    last one at ``on_training_end``.
    """

    def __init__(self, cfg: TrainConfig, out: Path, state: dict, user_callback, bar):
        super().__init__()
        self.cfg, self.out, self.state = cfg, out, state
        self.user_callback, self.bar = user_callback, bar
        self.returns = collections.deque(state["returns"], maxlen=EPISODE_WINDOW)
        self.costs = collections.deque(state["costs"], maxlen=EPISODE_WINDOW)
        self.stop = False
        self.row: dict = {}
        self._pending = False  # a rollout was collected and trained since the last row

    def _on_training_start(self) -> None:
        self._episode_cost = np.zeros(self.training_env.num_envs)

    def _on_rollout_start(self) -> None:
        if self._pending:
            self._write_row()
        self._rollout_cost = 0.0
        self._rollout_steps = 0
        self._t0 = time.perf_counter()

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        cost = np.array([float(info.get("cost", 0.0)) for info in infos])
        self._episode_cost += cost
        self._rollout_cost += float(cost.sum())
        self._rollout_steps += len(infos)
        self.state["violating_steps"] += int((cost > 0).sum())
        for i in np.nonzero(dones)[0]:
            episode = infos[i].get("episode")
            if episode is not None:
                self.returns.append(float(episode["r"]))
            self.costs.append(float(self._episode_cost[i]))
            self._episode_cost[i] = 0.0
        return not self.stop

    def _on_rollout_end(self) -> None:
        self._t1 = time.perf_counter()
        self._pending = True

    def _on_training_end(self) -> None:
        if self._pending:
            self._write_row()

    def _write_row(self) -> None:
        self._pending = False
        t2 = time.perf_counter()
        logged = self.model.logger.name_to_value
        nan = float("nan")
        state = self.state
        state["update"] += 1
        state["global_step"] = int(self.model.num_timesteps)
        steps = max(self._rollout_steps, 1)
        row = {
            "update": state["update"], "global_step": state["global_step"],
            "episode_return_mean": float(np.mean(self.returns)) if self.returns else nan,
            "episode_cost_mean": float(np.mean(self.costs)) if self.costs else nan,
            "cost_rate": self._rollout_cost / steps,
            "policy_gradient_loss": float(logged.get("train/policy_gradient_loss", nan)),
            "value_loss": float(logged.get("train/value_loss", nan)),
            "entropy": -float(logged.get("train/entropy_loss", nan)),
            "safety_loss": float(logged.get("train/safety_loss", nan)),
            "predicted_violation_rate": float(logged.get("train/predicted_violation_rate",
                                                         nan)),
            "approx_kl": float(logged.get("train/approx_kl", nan)),
            "clip_fraction": float(logged.get("train/clip_fraction", nan)),
            "explained_variance": float(logged.get("train/explained_variance", nan)),
            "learning_rate": float(logged.get("train/learning_rate", nan)),
            "rollout_seconds": self._t1 - self._t0, "update_seconds": t2 - self._t1,
            "sps": steps / (t2 - self._t0),
            "lagrange_multiplier": nan, "cost_value_loss": nan,
            "violating_steps": state["violating_steps"], "shield_intervention_rate": nan,
            "safety_lambda": self.cfg.safety.lam if self.cfg.env is None else nan,
        }
        self.row = {k: row[k] for k in PROGRESS_COLUMNS}
        append_csv_row(self.out / "progress.csv", self.row)
        state["returns"], state["costs"] = list(self.returns), list(self.costs)
        stop = False
        if self.user_callback is not None:
            from physafe.sb3.policy import SB3Policy

            rng = torch.get_rng_state()  # whatever the callback draws, training continues
            # the live policy (SB3's distribution object holds graph tensors, so it does not
            # deepcopy); SB3 sets train/eval mode itself before every rollout and update
            stop = bool(self.user_callback(dict(self.row), SB3Policy(self.model.policy)))
            torch.set_rng_state(rng)
        done = state["global_step"] >= self.cfg.total_steps
        if stop or done or state["update"] % self.cfg.checkpoint_every == 0:
            save_checkpoint(self.out, self.model, state)
        self.stop = stop
        if self.bar is not None:
            self.bar.update(self.cfg.batch_size)
            self.bar.set_postfix(ret=f"{self.row['episode_return_mean']:.1f}",
                                 cost=f"{self.row['cost_rate']:.3f}", refresh=False)


EPISODE_WINDOW = 100  # as the physafe trainer: means over the last this-many episodes


def save_checkpoint(out: Path, model, state: dict) -> None:
    """The SB3 model zip and the run's counters, in one atomically written file."""
    atomic_torch_save({"sb3_zip": model_bytes(model), **state}, out / CHECKPOINT)


def train_sb3(cfg: TrainConfig, out_dir: str | Path, *, progress: bool = True,
              max_updates: int | None = None, callback=None) -> dict:
    """Train (or resume) ``cfg`` with SB3's PPO in ``out_dir``; the last progress row.

    Same contract as :func:`physafe.training.api.train` (``max_updates`` stops after
    that many updates in this call, ``callback(row, policy)`` after every update may stop
    the run by returning True; a checkpoint is written first).
    """
    from stable_baselines3.common.logger import configure
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    check_run_dir(cfg, out)
    torch.set_num_threads(cfg.torch_threads)
    env = build_sb3_env(cfg)
    if cfg.env is None:
        write_plant_record(out, env.get_attr("task", [0])[0].plant, None)
    state = {"update": 0, "global_step": 0, "returns": [], "costs": [], "violating_steps": 0}
    ckpt = out / CHECKPOINT
    if ckpt.exists():
        saved = torch.load(ckpt, weights_only=False)
        model = _model_class(cfg).load(io.BytesIO(saved.pop("sb3_zip")), env=env,
                                       device=cfg.device)
        state.update(saved)
        truncate_progress(out / "progress.csv", state["update"])
    else:  # a fresh start: rows of an attempt killed before its first checkpoint go
        truncate_progress(out / "progress.csv", 0)
        model = build_sb3_model(cfg, env)
    model.set_logger(configure(str(out / "tb"), ["tensorboard"]))
    remaining = cfg.total_steps - int(model.num_timesteps)
    if max_updates is not None:
        remaining = min(remaining, max_updates * cfg.batch_size)
    bar = tqdm(total=cfg.num_updates * cfg.batch_size, initial=state["global_step"],
               unit="step", disable=not progress, dynamic_ncols=True, desc=out.name) \
        if progress else None
    recorder = _RunRecorder(cfg, out, state, callback, bar)
    try:
        if remaining > 0:
            model.learn(remaining, callback=recorder, reset_num_timesteps=False)
    finally:
        if bar is not None:
            bar.close()
        env.close()
    if model.num_timesteps >= cfg.total_steps:
        atomic_write_bytes(out / FINAL, model_bytes(model))
    row = recorder.row
    if not row and (out / "progress.csv").exists():
        rows = read_csv_rows(out / "progress.csv")
        row = rows[-1] if rows else {}
    return row


class SB3Trainer:
    """SB3's PPO (with the penalty: :class:`physafe.sb3.PhysafePPO`) behind
    :class:`physafe.training.api.Trainer`."""

    name = "sb3"

    def train(self, cfg: TrainConfig, out_dir: str | Path, *, progress: bool = True,
              max_updates: int | None = None, callback=None) -> dict:
        return train_sb3(cfg, out_dir, progress=progress, max_updates=max_updates,
                         callback=callback)

    def load_policy(self, run_dir: str | Path, deterministic: bool = True):
        from physafe.sb3.policy import load_sb3_policy

        return load_sb3_policy(run_dir, deterministic)


SB3_TRAINER = SB3Trainer()

__all__ = ["SB3_TRAINER", "SB3Trainer", "train_sb3", "build_sb3_env", "build_sb3_model",
           "window_length", "CHECKPOINT", "FINAL"]
