"""Training: one interface (:func:`train`, :mod:`.api`) over the registered trainers.

:mod:`.trainer` is physafe's own PPO (with the physics-informed safety loss on the Aero 2);
:mod:`physafe.sb3` is SB3's PPO behind the same interface. Both keep the run directory
contract of :mod:`.run_dir`; :mod:`.policy` turns a trained network into a callable.
"""

from physafe.training.api import get_trainer, load_run_policy, register_trainer, train
from physafe.training.policy import Policy
from physafe.training.run_dir import PROGRESS_COLUMNS, check_run_dir, truncate_progress
from physafe.training.trainer import (
    TrainingDiverged,
    build_env,
    build_multiplier,
    build_policy,
    build_safety,
    build_shield,
    collect_rollout,
    init_policy_from,
    lookahead_model,
    save_policy,
    train_physafe,
    training_device,
)

__all__ = ["train", "get_trainer", "register_trainer", "load_run_policy", "Policy",
           "PROGRESS_COLUMNS", "check_run_dir", "truncate_progress", "TrainingDiverged",
           "build_env", "build_multiplier", "build_policy", "build_safety", "build_shield",
           "collect_rollout", "init_policy_from", "lookahead_model", "save_policy",
           "train_physafe", "training_device"]
