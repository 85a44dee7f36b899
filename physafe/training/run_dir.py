"""The run directory contract every trainer keeps (physafe's and SB3's).

A run directory holds ``config.yaml`` (the resolved config; a directory is resumed only with
the same config), ``progress.csv`` (one row per update, columns :data:`PROGRESS_COLUMNS`),
``plant.json`` (the simulated plant and the lookahead's model), TensorBoard events in ``tb/``
and the trainer's own checkpoint and final policy files.
"""

from __future__ import annotations

import csv
from pathlib import Path

from physafe.config import ConfigError, TrainConfig, config_to_dict, load_config, save_config
from physafe.io import atomic_write_text

PROGRESS_COLUMNS = (
    "update", "global_step", "episode_return_mean", "episode_cost_mean", "cost_rate",
    "policy_gradient_loss", "value_loss", "entropy", "safety_loss",
    "predicted_violation_rate", "approx_kl", "clip_fraction", "explained_variance",
    "learning_rate", "rollout_seconds", "update_seconds", "sps",
    "lagrange_multiplier", "cost_value_loss",
    "violating_steps", "shield_intervention_rate", "safety_lambda",
)


def truncate_progress(path: Path, last_update: int) -> None:
    """Keep only the complete rows up to ``last_update`` (after a resume)."""
    if not path.exists():
        return
    lines = path.read_text().splitlines()
    if not lines:
        return
    header = next(csv.reader([lines[0]]))
    kept = [lines[0]]
    for line in lines[1:]:
        fields = next(csv.reader([line]), [])
        if len(fields) == len(header) and fields[0].isdigit() and int(fields[0]) <= last_update:
            kept.append(line)
    atomic_write_text(path, "\n".join(kept) + "\n")


def check_run_dir(cfg: TrainConfig, out: Path) -> None:
    """Write ``config.yaml``, or refuse a directory that holds a run of another config."""
    path = out / "config.yaml"
    if path.exists():
        existing = config_to_dict(load_config(path))
        if existing != config_to_dict(cfg):
            diff = sorted(k for k in set(existing) | set(config_to_dict(cfg))
                          if existing.get(k) != config_to_dict(cfg).get(k))
            raise ConfigError(f"{out} holds a run with a different config (sections {diff}); "
                              "resume with the same config or choose another --out")
    else:
        save_config(cfg, path)



def write_plant_record(out: Path, plant, model) -> None:
    """``plant.json`` in a run directory: the simulated plant and the lookahead's model."""
    import dataclasses

    from physafe.io import atomic_write_json

    atomic_write_json(out / "plant.json", {
        "plant": plant.to_dict(),
        "model_params": None if model is None else dataclasses.asdict(model)})


__all__ = ["PROGRESS_COLUMNS", "truncate_progress", "check_run_dir", "write_plant_record"]
