"""A trained policy as a plain callable, and loading physafe-trainer runs.

``physafe.load_policy(RUN_DIR)`` (:mod:`physafe.evaluation.policy`) loads a run of any
trainer through the registry of :mod:`physafe.training.api`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from physafe.config import TrainConfig, config_from_dict
from physafe.ppo import ActorCritic


def build_policy(cfg: TrainConfig, obs_dim: int, act_dim: int) -> ActorCritic:
    """The actor-critic network ``cfg.ppo`` describes (untrained)."""
    p = cfg.ppo
    return ActorCritic(obs_dim, act_dim, p.hidden_sizes, p.activation, p.init_log_std,
                       p.normalize_obs, cost_critic=cfg.lagrangian.enabled)


class Policy:
    """A trained policy: maps observations (B, obs_dim) or (obs_dim,) to actions.

    Deterministic (the Gaussian mean) by default. NumPy in gives NumPy out; tensors give
    tensors. It also satisfies :class:`physafe.evaluation.rollout.Controller`.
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


def load_physafe_policy(run_dir: str | Path, deterministic: bool = True) -> Policy:
    """The policy of a physafe-trainer run: ``policy.pt``, else its last checkpoint's."""
    run = Path(run_dir)
    final, ckpt = run / "policy.pt", run / "checkpoint.pt"
    from physafe.config import load_config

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


__all__ = ["Policy", "build_policy", "load_physafe_policy"]
