"""An SB3 model's policy as physafe's policy callable (for evaluation and the reports)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from physafe.sb3.ppo import SB3ActorView
from physafe.training.policy import Policy

CHECKPOINT = "checkpoint_sb3.pt"  # SB3 model zip + the run's counters (resume)
FINAL = "policy.zip"  # the finished run's SB3 model


class SB3Policy(Policy):
    """:class:`physafe.training.policy.Policy` over an SB3 ``ActorCriticPolicy``:
    observations (B, obs_dim) or (obs_dim,) -> the Gaussian's mean (deterministic) or a
    sample; ``model`` is the :class:`SB3ActorView` the safety lookahead reads."""

    def __init__(self, policy, deterministic: bool = True, config=None):
        self.model = SB3ActorView(policy).eval()
        self.deterministic = deterministic
        self.config = config
        self.obs_dim = int(np.prod(policy.observation_space.shape))


def load_sb3_policy(run_dir: str | Path, deterministic: bool = True) -> SB3Policy:
    """The policy of an SB3 run directory: ``policy.zip``, else the last checkpoint's."""
    import io

    import torch
    from stable_baselines3 import PPO

    from physafe.config import load_config

    run = Path(run_dir)
    cfg = load_config(run / "config.yaml")
    if (run / FINAL).exists():
        source = run / FINAL
    elif (run / CHECKPOINT).exists():
        source = io.BytesIO(torch.load(run / CHECKPOINT, weights_only=False)["sb3_zip"])
    else:
        raise FileNotFoundError(f"{run}: no {FINAL} or {CHECKPOINT} (an SB3 run directory?)")
    # plain PPO.load reads PhysafePPO's zips too (the policy is SB3's own MlpPolicy)
    model = PPO.load(source, device="cpu", custom_objects={"rollout_buffer_class": None})
    return SB3Policy(model.policy, deterministic, cfg)


__all__ = ["SB3Policy", "load_sb3_policy"]
