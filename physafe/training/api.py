"""One trainer interface: ``train(cfg, out)`` picks the trainer named by ``cfg.trainer``.

A trainer is registered by name with the dotted path of an object that implements
:class:`Trainer` and the files by which its run directories are recognised. The path is
imported only when that trainer is used, so this module imports no trainer (and no trainer
imports another's internals): physafe's own PPO is ``physafe``, Stable-Baselines3's PPO with
the same penalty is ``sb3`` (``pip install physafe[sb3]``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

UpdateCallback = Callable[[dict, Any], "bool | None"]


@runtime_checkable
class Trainer(Protocol):
    """What a trainer provides. Both keep the run directory contract of
    :mod:`physafe.training.run_dir` (``config.yaml``, ``progress.csv``, ``tb/``, resume)."""

    def train(self, cfg, out_dir: str | Path, *, progress: bool = True,
              max_updates: int | None = None,
              callback: UpdateCallback | None = None) -> dict:
        """Train (or resume) ``cfg`` in ``out_dir``; the last progress row."""

    def load_policy(self, run_dir: str | Path, deterministic: bool = True):
        """The run's final policy (else its last checkpoint's) as a
        :class:`physafe.training.policy.Policy`."""


@dataclass(frozen=True)
class TrainerEntry:
    """A registered trainer: ``target`` is ``"module:attribute"``; ``run_files`` are files
    of which any one marks a run directory as this trainer's."""

    target: str
    run_files: tuple[str, ...]


TRAINERS: dict[str, TrainerEntry] = {}
DEFAULT_TRAINER = "physafe"


def register_trainer(name: str, target: str, run_files: tuple[str, ...]) -> None:
    """Register (or replace) the trainer ``name``."""
    TRAINERS[name] = TrainerEntry(target, tuple(run_files))


register_trainer("physafe", "physafe.training.trainer:PHYSAFE_TRAINER",
                 ("policy.pt", "checkpoint.pt"))
register_trainer("sb3", "physafe.sb3.train:SB3_TRAINER", ("policy.zip", "checkpoint_sb3.pt"))


def get_trainer(name: str) -> Trainer:
    """The trainer registered as ``name`` (``ValueError`` names the known ones)."""
    if name not in TRAINERS:
        raise ValueError(f"trainer = {name!r}: unknown; registered trainers: "
                         f"{', '.join(sorted(TRAINERS))}")
    module, _, attr = TRAINERS[name].target.partition(":")
    return getattr(importlib.import_module(module), attr)


def trainer_of_run(run_dir: str | Path) -> str:
    """The name of the trainer whose files ``run_dir`` holds (non-default trainers are
    checked first, so an SB3 run is never mistaken for a physafe one)."""
    run = Path(run_dir)
    names = sorted(TRAINERS, key=lambda n: n == DEFAULT_TRAINER)
    for name in names:
        if any((run / f).exists() for f in TRAINERS[name].run_files):
            return name
    others = "; ".join(f"{n}: {' or '.join(TRAINERS[n].run_files)}" for n in names[:-1])
    raise FileNotFoundError(f"{run}: no {' or '.join(TRAINERS[DEFAULT_TRAINER].run_files)} "
                            f"(nor another trainer's run files, {others}); is it a run dir?")


def train(cfg, out_dir: str | Path, *, progress: bool = True, max_updates: int | None = None,
          callback: UpdateCallback | None = None) -> dict:
    """Train (or resume) the run of ``cfg`` in ``out_dir`` with ``cfg.trainer``; returns the
    last progress row.

    ``max_updates`` stops after that many updates in this call (the run stays resumable).
    ``callback(row, policy)`` runs after every update with that update's progress row;
    returning True stops the run there (a checkpoint is written first, so it can resume).
    """
    return get_trainer(cfg.trainer).train(cfg, out_dir, progress=progress,
                                          max_updates=max_updates, callback=callback)


def load_run_policy(run_dir: str | Path, deterministic: bool = True):
    """The policy of a run directory of any registered trainer."""
    return get_trainer(trainer_of_run(run_dir)).load_policy(run_dir, deterministic)


__all__ = ["Trainer", "TrainerEntry", "TRAINERS", "register_trainer", "get_trainer",
           "trainer_of_run", "train", "load_run_policy", "UpdateCallback"]
