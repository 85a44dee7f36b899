"""Which PPO settings produced a run: the named preset its ``ppo`` section matches, in words.

Every table of the report says which settings produced it (issue 22: that the settings
decide the paper's verdict is itself a finding), so the label is computed from each run's
resolved ``config.yaml``, never from the name it was launched with.
"""

from __future__ import annotations

import dataclasses

from physafe.config import PRESET_NAMES, TrainConfig, read_preset


def matching_preset(cfg: TrainConfig) -> str | None:
    """The preset whose every ``ppo`` key ``cfg`` has (physafe's trainer), else None."""
    if cfg.trainer != "physafe":
        return None
    ppo = dataclasses.asdict(cfg.ppo)
    for name in PRESET_NAMES:
        keys = read_preset(name).get("ppo", {})
        if all(ppo[k] == (tuple(v) if isinstance(v, list) else v) for k, v in keys.items()):
            return name
    return None


def settings_label(cfg: TrainConfig) -> str:
    """A short description of the PPO settings of ``cfg``, e.g. ``preset sb3 (1 env x
    2048 steps, minibatch 64, 10 epochs, lr 3e-4 constant, log-std init 0)``."""
    if cfg.trainer == "sb3":
        s = cfg.sb3
        return (f"SB3's PPO (trainer sb3: {s.n_envs} env x {s.n_steps} steps, minibatch "
                f"{s.batch_size}, {s.n_epochs} epochs, lr {s.learning_rate:g} constant, "
                f"log-std init {s.log_std_init:g})")
    p = cfg.ppo
    name = matching_preset(cfg)
    head = f"preset {name}" if name else "custom PPO settings"
    return (f"{head} ({p.num_envs} env{'s' if p.num_envs > 1 else ''} x {p.num_steps} "
            f"steps, minibatch {cfg.minibatch_size}, {p.update_epochs} epochs, lr "
            f"{p.learning_rate:g} {'annealed' if p.anneal_lr else 'constant'}, log-std init "
            f"{p.init_log_std:g})")


__all__ = ["matching_preset", "settings_label"]
