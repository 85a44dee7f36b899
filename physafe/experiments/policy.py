"""Trained policies as plain callables: ``physafe.load_policy(RUN_DIR)``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from physafe.experiments.config import config_from_dict
from physafe.ppo import ActorCritic


class Policy:
    """A trained policy: maps observations (B, obs_dim) or (obs_dim,) to actions.

    Deterministic (the Gaussian mean) by default. NumPy in gives NumPy out; tensors give
    tensors. It also satisfies :class:`physafe.experiments.evaluation.Controller`.
    """

    def __init__(self, model: ActorCritic, deterministic: bool = True, config=None):
        self.model = model.eval()
        self.deterministic = deterministic
        self.config = config
        self.obs_dim = model.actor[0].in_features

    def __call__(self, obs):
        as_numpy = not isinstance(obs, torch.Tensor)
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32) if as_numpy else obs,
                            dtype=torch.float32)
        single = x.ndim == 1
        if single:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"observation has shape {tuple(x.shape)}: expected "
                             f"(batch, {self.obs_dim}) or ({self.obs_dim},)")
        if not torch.isfinite(x).all():
            raise ValueError("observation contains NaN or infinite values")
        a = self.model.act(x, deterministic=self.deterministic)
        a = a[0] if single else a
        return a.numpy() if as_numpy else a

    # Controller protocol
    def reset(self, num_envs: int) -> None:
        pass

    def act(self, obs: torch.Tensor, state: torch.Tensor, window: torch.Tensor):
        return self(obs.to(torch.float32))


def load_policy(run_dir: str | Path, deterministic: bool = True) -> Policy:
    """The policy of a finished run (``policy.pt``), else of its last checkpoint."""
    run = Path(run_dir)
    final, ckpt = run / "policy.pt", run / "checkpoint.pt"
    if (run / "policy.zip").exists() or (run / "checkpoint_sb3.pt").exists():
        from physafe.sb3.policy import load_sb3_policy  # a trainer: sb3 run

        return load_sb3_policy(run, deterministic)
    from physafe.experiments.config import load_config
    from physafe.experiments.train import build_policy

    if final.exists():
        saved = torch.load(final, weights_only=False)
        cfg = config_from_dict(saved["config"])
        model = build_policy(cfg, saved["obs_dim"], saved["act_dim"])
        model.load_state_dict(saved["state_dict"])
    elif ckpt.exists():
        cfg = load_config(run / "config.yaml")
        state = torch.load(ckpt, weights_only=False)["policy"]
        model = build_policy(cfg, state["obs_norm.mean"].numel(), state["log_std"].numel())
        model.load_state_dict(state)
    else:
        raise FileNotFoundError(f"{run}: no policy.pt or checkpoint.pt (is it a run dir?)")
    return Policy(model, deterministic, cfg)
