"""``physafe evaluate``: deterministic evaluation of a run directory or a named controller."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from physafe.experiments.config import TrainConfig, load_config, to_task_kwargs
from physafe.experiments.evaluation import EVAL_SEED_OFFSET, Trajectories, evaluate
from physafe.experiments.io import atomic_write_json
from physafe.experiments.metrics import METRIC_NAMES


def predicted_violation_rate(policy, cfg: TrainConfig, traj: Trajectories) -> float:
    """Fraction of the lookahead's predicted states beyond theta_max, from every recorded
    state of ``traj``, with the policy's mean actions (as in deterministic evaluation)."""
    import torch

    from physafe.envs import make_task
    from physafe.safety import SafetyLookahead

    task = make_task(**to_task_kwargs(cfg.task))
    s = cfg.safety
    theta_max = None if s.theta_max_deg is None else math.radians(s.theta_max_deg)
    look = SafetyLookahead(task, 0.0, s.horizon, theta_max, s.substeps, "mean")
    episodes, steps = traj.state.shape[:2]
    idx = np.arange(steps)[:, None] + np.arange(look.window_length)[None, :]
    idx = np.minimum(idx, traj.reference.shape[1] - 1)
    windows = traj.reference[:, idx]  # (episodes, T, window_length)
    x = torch.as_tensor(traj.state.reshape(-1, 4), dtype=torch.float32)
    w = torch.as_tensor(windows.reshape(episodes * steps, -1), dtype=torch.float32)
    with torch.no_grad():
        states, _ = look.unroll(policy.model, x, w)
    return float((look.penalty(states[..., 0]) > 0).float().mean())


def resolve_controller(target: str, task_kwargs: dict | None = None):
    """(controller, config or None, default task kwargs) for a run dir or a controller name."""
    path = Path(target)
    if (path / "config.yaml").exists():
        from physafe.experiments.policy import load_policy

        cfg = load_config(path / "config.yaml")
        return load_policy(path), cfg, to_task_kwargs(cfg.task)
    try:
        from physafe.controllers import CONTROLLER_NAMES, make_controller
    except ImportError:  # controllers are optional (CasADi)
        CONTROLLER_NAMES, make_controller = (), None
    if target in CONTROLLER_NAMES:
        from physafe.envs import make_task

        kwargs = task_kwargs or to_task_kwargs(TrainConfig().task)
        return make_controller(target, make_task(**kwargs)), None, kwargs
    raise ValueError(f"{target!r} is neither a run directory (no config.yaml) nor a "
                     f"controller name {tuple(CONTROLLER_NAMES)}")


def shield_controller(controller, task_kwargs: dict, shield_options: dict | None):
    """``controller`` behind a :class:`physafe.shield.SafetyFilter` built for the task (its
    limit, dt, substeps; the model is nominal unless ``shield_options["model"]`` says)."""
    from physafe.envs import make_task
    from physafe.shield import SafetyFilter, ShieldedController

    task = make_task(**task_kwargs)
    options = {"theta_max_deg": task.theta_max_deg, "dt": task.dt, "substeps": task.substeps,
               **(shield_options or {})}
    return ShieldedController(controller, SafetyFilter(**options))


def evaluate_target(target: str, *, reference: str = "profile", episodes: int = 10,
                    out: str | Path | None = None, seed: int = EVAL_SEED_OFFSET,
                    shield: dict | None = None) -> dict:
    """Evaluate and write ``eval.json`` (into the run directory, or ``out``).

    ``shield``: None, or :class:`physafe.shield.SafetyFilter` options (``{}`` for the
    defaults) to evaluate the controller behind the shield; the intervention statistics join
    the result and the file is ``eval_shield.json``.
    """
    if episodes < 1:
        raise ValueError(f"episodes = {episodes!r}: must be >= 1")
    controller, cfg, task_kwargs = resolve_controller(target)
    acting = controller if shield is None else shield_controller(controller, task_kwargs,
                                                                 shield)
    metrics, traj = evaluate(acting, task_kwargs, reference=reference,
                             episodes=episodes, seed=seed)
    result = {"target": str(target), **metrics}
    if shield is not None:
        result.update(acting.report())
    if cfg is not None:
        result["predicted_violation_rate"] = predicted_violation_rate(controller, cfg, traj)
    out_dir = Path(out) if out is not None else (Path(target) if cfg is not None else None)
    if out_dir is None:
        raise ValueError("evaluating a controller needs --out DIR for eval.json")
    name = "eval.json" if shield is None else "eval_shield.json"
    atomic_write_json(Path(out_dir) / name, result)
    return result


def format_table(result: dict) -> str:
    keys = [*METRIC_NAMES, *(["predicted_violation_rate"] if "predicted_violation_rate" in result
                             else [])]
    keys += [k for k in ("shield_intervention_rate", "shield_recovery_rate",
                         "shield_action_change_mean") if k in result]
    rows = [f"{'metric':<26} value"] + [f"{k:<26} {result[k]:.4g}" for k in keys]
    return "\n".join(rows)
