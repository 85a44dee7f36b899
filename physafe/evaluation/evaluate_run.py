"""``physafe evaluate``: deterministic evaluation of a run directory or a named controller."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from physafe.config import TrainConfig, load_config, to_task_kwargs
from physafe.evaluation.metrics import METRIC_NAMES
from physafe.evaluation.rollout import EVAL_SEED_OFFSET, Trajectories, evaluate
from physafe.io import atomic_write_json


def predicted_violation_rate(policy, cfg: TrainConfig, traj: Trajectories) -> float:
    """Fraction of the lookahead's predicted states beyond theta_max, from every recorded
    state of ``traj``, with the policy's mean actions (as in deterministic evaluation), on
    the run's lookahead model (``safety.model_params``, else the task's parameters)."""
    import torch

    from physafe.envs import make_task
    from physafe.safety import SafetyLookahead

    task = make_task(**to_task_kwargs(cfg.task))
    s = cfg.safety
    theta_max = None if s.theta_max_deg is None else math.radians(s.theta_max_deg)
    from physafe.training import lookahead_model

    look = SafetyLookahead(task, 0.0, s.horizon, theta_max, s.substeps, "mean",
                           model_params=lookahead_model(cfg))  # the run's own model
    episodes, steps = traj.state.shape[:2]
    idx = np.arange(steps)[:, None] + np.arange(look.window_length)[None, :]
    idx = np.minimum(idx, traj.reference.shape[1] - 1)
    windows = traj.reference[:, idx]  # (episodes, T, window_length)
    x = torch.as_tensor(traj.state.reshape(-1, 4), dtype=torch.float32)
    w = torch.as_tensor(windows.reshape(episodes * steps, -1), dtype=torch.float32)
    with torch.no_grad():
        states, _ = look.unroll(policy.model, x, w)
    return float((look.penalty(states[..., 0]) > 0).float().mean())


def resolve_controller(target: str, task_kwargs: dict | None = None,
                       model_params: str | Path | None = None):
    """(controller, config or None, default task kwargs) for a run dir or a controller name.

    ``model_params``: a params.yaml (physafe identify) as the controller's model."""
    path = Path(target)
    if (path / "config.yaml").exists():
        from physafe.evaluation.policy import load_policy

        cfg = load_config(path / "config.yaml")
        return load_policy(path), cfg, to_task_kwargs(cfg.task)
    try:
        from physafe.controllers import CONTROLLER_NAMES, make_controller
    except ImportError:  # controllers are optional (CasADi)
        CONTROLLER_NAMES, make_controller = (), None
    if target in CONTROLLER_NAMES:
        from physafe.envs import make_task

        kwargs = task_kwargs or to_task_kwargs(TrainConfig().task)
        options = {}
        if model_params is not None:
            from physafe.identification.params_io import load_delay_steps, load_params_yaml

            options["model_params"] = load_params_yaml(model_params)
            delay = load_delay_steps(model_params)
            if delay and target == "mpc":  # the MPC plans through the identified delay
                options["delay_steps"] = delay
        return make_controller(target, make_task(**kwargs), **options), None, kwargs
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
    # an identified model (a params.yaml with its fit.json beside it, or ``fit`` given)
    # certifies its uncertainty set (SafetyFilter.from_identified); ``fit: False`` does not
    fit = options.pop("fit", None)
    model = options.get("model")
    if isinstance(model, (str, Path)) and fit is not False:
        beside = (Path(model) if Path(model).is_dir() else Path(model).parent) / "fit.json"
        if fit is not None or beside.exists():
            options.pop("model")
            return ShieldedController(controller, SafetyFilter.from_identified(
                model, fit, **options))
    if options.pop("estimator", None) is not None:
        raise ValueError(f"shield estimator: needs an identified model with its fit.json "
                         f"(the sensors' noise and the parameters' errors); got model = "
                         f"{model!r}, fit = {fit!r}")
    return ShieldedController(controller, SafetyFilter(**options))


def evaluate_target(target: str, *, reference: str = "profile", episodes: int = 10,
                    out: str | Path | None = None, seed: int = EVAL_SEED_OFFSET,
                    shield: dict | None = None, model_params: str | Path | None = None,
                    plant: dict | None = None) -> dict:
    """Evaluate and write ``eval.json`` (into the run directory, or ``out``).

    ``shield``: None, or :class:`physafe.shield.SafetyFilter` options (``{}`` for the
    defaults) to evaluate the controller behind the shield; the intervention statistics join
    the result and the file is ``eval_shield.json``.
    ``model_params``: a controller's model (params.yaml); ``plant``: task options of the
    plant to evaluate on (``mismatch``, ``mismatch_seed``, ...), recorded in the result.
    """
    if episodes < 1:
        raise ValueError(f"episodes = {episodes!r}: must be >= 1")
    controller, cfg, task_kwargs = resolve_controller(target, model_params=model_params)
    if model_params is not None and cfg is not None:
        raise ValueError("--model-params chooses a controller's model (mpc, lqi); a trained "
                         "policy's lookahead model is its config's safety.model_params")
    from physafe.evaluation.gym_eval import evaluate_gym, is_gym_run

    if is_gym_run(cfg):  # trained on another Gymnasium env: evaluate it there
        if shield is not None or plant:
            raise ValueError(f"--shield / --mismatch need the Aero 2; this run was trained "
                             f"on env = {cfg.env!r}")
        result = {"target": str(target), **evaluate_gym(controller, cfg.env, episodes, seed)}
        atomic_write_json(Path(out if out is not None else target) / "eval.json", result)
        return result
    if plant:
        task_kwargs = {**task_kwargs, **plant}
    acting = controller if shield is None else shield_controller(controller, task_kwargs,
                                                                 shield)
    metrics, traj = evaluate(acting, task_kwargs, reference=reference,
                             episodes=episodes, seed=seed)
    result = {"target": str(target), **metrics}
    if shield is not None:
        result.update(acting.report())
    if plant or model_params is not None:
        from physafe.envs import make_task

        result["plant"] = make_task(**task_kwargs).plant.to_dict()
        result["model_params"] = None if model_params is None else str(model_params)
    if cfg is not None:
        result["predicted_violation_rate"] = predicted_violation_rate(controller, cfg, traj)
    out_dir = Path(out) if out is not None else (Path(target) if cfg is not None else None)
    if out_dir is None:
        raise ValueError("evaluating a controller needs --out DIR for eval.json")
    name = "eval.json" if shield is None else "eval_shield.json"
    atomic_write_json(Path(out_dir) / name, result)
    return result


def format_table(result: dict) -> str:
    from physafe.evaluation.gym_eval import GYM_METRIC_NAMES

    keys = [k for k in dict.fromkeys((*METRIC_NAMES, *GYM_METRIC_NAMES)) if k in result]
    keys += ["predicted_violation_rate"] if "predicted_violation_rate" in result else []
    keys += [k for k in ("shield_intervention_rate", "shield_recovery_rate",
                         "shield_action_change_mean") if k in result]
    rows = [f"{'metric':<26} value"] + [f"{k:<26} {result[k]:.4g}" for k in keys]
    return "\n".join(rows)
