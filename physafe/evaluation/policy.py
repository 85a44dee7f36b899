"""Trained policies as plain callables: ``physafe.load_policy(RUN_DIR)`` for any trainer."""

from __future__ import annotations

from pathlib import Path

from physafe.training.api import load_run_policy
from physafe.training.policy import Policy


def load_policy(run_dir: str | Path, deterministic: bool = True) -> Policy:
    """The policy of a finished run (its final policy file), else of its last checkpoint,
    whichever trainer (:data:`physafe.training.api.TRAINERS`) wrote the directory."""
    return load_run_policy(run_dir, deterministic)


__all__ = ["Policy", "load_policy"]
