"""``physafe deploy TARGET --rig SPEC --out DIR``: any controller on a rig, in real time.

TARGET is a run directory (either trainer), ``mpc`` or ``lqi``. The loop
(:class:`physafe.rig.loop.RigLoop`) runs at the rig's 10 Hz, optionally behind the shield;
``DIR/log.csv`` is ``physafe identify`` data (plus ``loop_*`` columns) and ``DIR/eval.json``
holds the metrics of ``physafe evaluate`` (:func:`physafe.evaluation.metrics.compute_metrics`
on the recorded pitch, target and reward), the shield's statistics, the loop's timing and
how the run ended (``stop.reason``, one of :data:`physafe.rig.loop.STOP_REASONS`).

Steps and metrics: the run has ``n = seconds / 0.1`` control steps; the command of step k is
written at sample k, and its outcome is sample k + 1 (one more sample is read at the end),
so theta and target are compared at the same instant, as in the simulator's evaluation.
The reward is :func:`physafe.envs.task.tracking_reward` of the measured pitch and the
executed (normalised) action.

Action range: actions are normalised (a = V / v_max of the model the target was built for,
24 V for the Aero 2). A rig that accepts less (Quanser's driver: 15 V) refuses a target
whose range exceeds it, unless ``rescale_actions``: then a = +/-1 is +/-rig.max_voltage and
every model the loop uses (estimator, shield, MPC/LQI) gets that ``v_max``. Nothing is
ever clipped to the rig's limit.

Refused, before the rig is opened (so it stays at zero): an unknown rig spec, a policy
trained for another limit (``theta_max_deg``) or a wider action range, a reference beyond
the task's target range, an output directory that already holds a log. A board that fails
to open: the rig's own error text, the rig stopped and closed.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import torch

from physafe.envs.reference import profile_seconds
from physafe.envs.task import make_task, observe, tracking_reward
from physafe.evaluation.metrics import compute_metrics
from physafe.io import atomic_write_json
from physafe.rig.base import Rig, RigError
from physafe.rig.factory import make_rig
from physafe.rig.loop import ESTIMATORS, HARD_MARGIN_DEG, MAX_MISSED, RigLoop, SafeStop

REFERENCES = ("profile", "steps")
# The shield's default margin on a rig: the encoder's count (0.125 deg, a reading just past
# a count is past the limit) plus about two std of a moderate plant's pitch noise (0.2 deg);
# the simulator's default 0.1 deg is below one count.
RIG_SHIELD_MARGIN_DEG = 0.5
DEFAULT_STEPS_SECONDS = 30.0
REFERENCE_SEED = 1_000_000  # the evaluation seed offset of physafe evaluate


def open_spec(spec: str, options: dict | None = None) -> Rig:
    """The rig of a spec (not opened): ``lockstep:LEVEL:SEED`` (:mod:`physafe.rig.lockstep`)
    or any :func:`physafe.rig.make_rig` spec."""
    if spec.startswith("lockstep:"):
        from physafe.rig.lockstep import make_lockstep

        return make_lockstep(spec, **(options or {}))
    return make_rig(spec, **(options or {}))


def read_reference_csv(path: str | Path, dt: float) -> np.ndarray:
    """Targets (rad, (T,)) from a CSV with a ``target_deg`` column, one row per control
    step (an optional ``time_s`` column must step by ``dt``)."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise ValueError(f"--reference {path}: cannot read ({exc})") from None
    if not rows or "target_deg" not in rows[0]:
        raise ValueError(f"--reference {path}: need a header with a 'target_deg' column "
                         "(one row per 0.1 s control step)")
    try:
        deg = np.array([float(r["target_deg"]) for r in rows])
        times = np.array([float(r["time_s"]) for r in rows]) if "time_s" in rows[0] else None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--reference {path}: not a number ({exc})") from None
    if not np.isfinite(deg).all():
        raise ValueError(f"--reference {path}: target_deg holds NaN/inf")
    if times is not None and times.size > 1 and \
            np.abs(np.diff(times) - dt).max() > 0.01 * dt:
        raise ValueError(f"--reference {path}: time_s must step by the control period {dt} s")
    return np.radians(deg)


def build_reference(kind: str, task, steps: int, seed: int) -> np.ndarray:
    """Targets r_0 .. r_{steps + preview} (rad) for ``kind`` (profile, steps, FILE.csv)."""
    length = steps + task.preview + 1
    if kind in REFERENCES:
        t = make_task(task, reference=kind, episode_seconds=steps * task.dt)
        ref = t.sample_references(1, torch.Generator().manual_seed(seed))[0].numpy()
        return ref[:length]
    arr = read_reference_csv(kind, task.dt)
    peak = float(np.abs(arr).max())
    if peak > task.target_max + 1e-12:
        raise ValueError(f"--reference {kind}: target {math.degrees(peak):.2f} deg beyond the "
                         f"target range; allowed [-{task.target_max_deg:g}, "
                         f"{task.target_max_deg:g}] deg")
    return np.concatenate([arr, np.full(max(0, length - arr.size), arr[-1])])[:length]


def rig_shield(shield_model, task, margin_deg: float, v_max: float | None = None,
               estimator: str | None = None):
    """The deployment's shield. An identified model (a params.yaml with identify's fit.json
    beside it) certifies its uncertainty set and its delay
    (:meth:`~physafe.shield.SafetyFilter.from_identified`: 3 standard errors, the fit's
    sensor noise estimate plus an encoder count); any other model (None: nominal, a dict, a
    params.yaml alone) is taken as exact, with ``margin_deg``. ``v_max``: the volts of a
    normalised action when the policy's actions are rescaled to the rig. ``estimator="ekf"``
    (an identified model only): the shield certifies from the loop's EKF on its model, over
    that filter's error box, the filter weighing the loop's measurements with the fit's
    sensor noise (:func:`~physafe.rig.loop.measurement_noise_std`: the rate an encoder
    difference)."""
    from physafe.shield import SafetyFilter, resolve_model
    from physafe.shield.estimate import check_estimator

    overrides = {} if v_max is None else {"v_max": float(v_max)}
    estimator = check_estimator(estimator)
    if isinstance(shield_model, (str, Path)):
        path = Path(shield_model)
        fit = (path if path.is_dir() else path.parent) / "fit.json"
        if fit.exists():
            noise = None
            if estimator is not None:
                from physafe.identification.params_io import load_params_yaml
                from physafe.rig.loop import measurement_noise_std
                from physafe.shield.uncertainty import load_fit_uncertainty, noise_std_from_fit

                params = load_params_yaml(path / "params.yaml" if path.is_dir() else path)
                _, fit_noise = load_fit_uncertainty(fit, params, 3.0)
                theta, _, om0, om1 = noise_std_from_fit(fit_noise, task.dt)
                noise = measurement_noise_std(theta, None, (om0, om1), task.dt)
            return SafetyFilter.from_identified(
                path, theta_max_deg=task.theta_max_deg, margin_deg=margin_deg, dt=task.dt,
                substeps=task.substeps, overrides=overrides, noise_std=noise,
                estimator=estimator)
    if estimator is not None:
        raise ValueError(f"--shield-estimator {estimator}: needs --shield-model with an "
                         "identified model (params.yaml with identify's fit.json beside it; "
                         f"got {shield_model!r})")
    model = resolve_model(shield_model)
    return SafetyFilter(task.theta_max_deg, margin_deg=margin_deg,
                        model=model.replace(**overrides), dt=task.dt, substeps=task.substeps)


def resolve_target(target: str, model_params: str | None, theta_max_deg: float | None):
    """(controller, config or None, task) for a run dir or a controller name; refuses a
    policy trained for another limit than ``theta_max_deg``."""
    from physafe.config import TrainConfig, load_config, to_task_kwargs

    path = Path(target)
    if (path / "config.yaml").exists():
        if model_params is not None:
            raise ValueError("--model-params chooses a controller's model (mpc, lqi); a "
                             "trained policy's lookahead model is its config's "
                             "safety.model_params")
        from physafe.evaluation.policy import load_policy

        cfg = load_config(path / "config.yaml")
        if cfg.env is not None:
            raise ValueError(f"{target}: trained on env = {cfg.env!r}, not the Aero 2")
        task = make_task(**to_task_kwargs(cfg.task))
        if theta_max_deg is not None and abs(task.theta_max_deg - theta_max_deg) > 1e-9:
            raise ValueError(f"{target}: the policy was trained for theta_max_deg = "
                             f"{task.theta_max_deg:g}; this deployment's limit is "
                             f"--theta-max {theta_max_deg:g} (retrain or deploy at its limit)")
        return load_policy(path), cfg, task
    from physafe.controllers import CONTROLLER_NAMES

    if target not in CONTROLLER_NAMES:
        raise ValueError(f"TARGET {target!r} is neither a run directory (no config.yaml) nor "
                         f"a controller name {tuple(CONTROLLER_NAMES)}")
    kwargs = to_task_kwargs(TrainConfig().task)
    if theta_max_deg is not None:
        kwargs["theta_max_deg"] = float(theta_max_deg)
    task = make_task(**kwargs)
    return None, None, task


def loop_model(task, cfg, model_params, shield_model):
    """The loop's model (estimator, jump check): ``--model-params``, else the shield's
    model, else a policy's lookahead model (``safety.model_params``), else the task's."""
    if model_params is not None:
        from physafe.identification.params_io import load_params_yaml

        return load_params_yaml(model_params)
    if shield_model is not None:
        from physafe.shield import resolve_model

        return resolve_model(shield_model)
    if cfg is not None and cfg.safety.model_params is not None:
        from physafe.training import lookahead_model

        return lookahead_model(cfg)
    return task.params


def action_scale(task_vmax: float, rig: Rig, rescale: bool) -> float:
    """Volts per unit action: the model's v_max, or the rig's limit when ``rescale``;
    ValueError when the model's range exceeds the rig's and no rescale is asked for."""
    if task_vmax <= rig.max_voltage + 1e-12:
        return float(task_vmax)
    if not rescale:
        raise ValueError(f"the target's action range is +/-{task_vmax:g} V (v_max of its "
                         f"model) but the rig accepts +/-{rig.max_voltage:g} V: refused "
                         "(never clipped); pass --rescale-actions to map a = +/-1 to "
                         f"+/-{rig.max_voltage:g} V (every model then uses that v_max)")
    return float(rig.max_voltage)


def deploy(target: str, rig: str | Rig, out: str | Path, *, reference: str = "profile",
           seconds: float | None = None, shield: bool = False, shield_model=None,
           shield_margin_deg: float | None = None, model_params: str | None = None,
           theta_max_deg: float | None = None, rescale_actions: bool = False,
           estimator: str = "ekf", hard_margin_deg: float = HARD_MARGIN_DEG,
           max_missed: int | None = MAX_MISSED, deadline_s: float | None = None,
           seed: int = REFERENCE_SEED, progress: bool = False, act_hook=None,
           rig_options: dict | None = None, max_lag_periods: float | None = 1.0,
           shield_estimator: str | None = None) -> dict:
    """Run ``target`` on ``rig`` (a spec or a :class:`Rig`) and write DIR/log.csv and
    DIR/eval.json; returns the eval.json dict. ``act_hook(k)`` (tests) runs inside each
    period before the controller acts. ``shield_estimator="ekf"``: the shield certifies
    from the loop's EKF (:func:`rig_shield`)."""
    out = Path(out)
    if (out / "log.csv").exists():
        raise ValueError(f"--out {out}: already holds a log (log.csv); choose another "
                         "directory (a log is never overwritten)")
    if estimator not in ESTIMATORS:
        raise ValueError(f"--estimator {estimator!r}: allowed {ESTIMATORS}")
    if seconds is not None and not (isinstance(seconds, (int, float)) and seconds >= 1.0
                                    and math.isfinite(seconds)):
        raise ValueError(f"--seconds {seconds!r}: allowed range [1, inf)")
    spec = rig if isinstance(rig, str) else type(rig).__name__
    # an unknown spec raises ValueError here, before anything is opened
    rig_obj = open_spec(rig, rig_options) if isinstance(rig, str) else rig
    controller, cfg, task = resolve_target(target, model_params, theta_max_deg)
    v_scale = action_scale(task.params.v_max, rig_obj, rescale_actions)
    rescaled = v_scale != task.params.v_max
    model = loop_model(task, cfg, model_params, shield_model)
    model = model.replace(v_max=v_scale) if rescaled else model
    if controller is None:  # mpc / lqi on the (possibly identified) model
        from physafe.controllers import make_controller

        options = {}
        if target == "mpc" and model_params is not None:  # plan through the identified delay
            from physafe.identification.params_io import load_delay_steps

            options["delay_steps"] = load_delay_steps(model_params)
        controller = make_controller(target, task, model_params=model, **options)
    if seconds is None:
        seconds = DEFAULT_STEPS_SECONDS if reference == "steps" else (
            profile_seconds() if reference == "profile" else None)
    ref_task = make_task(task, reference="profile")
    if reference not in REFERENCES:
        file_ref = read_reference_csv(reference, task.dt)
        seconds = seconds if seconds is not None else file_ref.size * task.dt
    steps = max(1, round(seconds / task.dt))
    ref = build_reference(reference, ref_task, steps, seed)
    filt = None
    if shield:

        margin = RIG_SHIELD_MARGIN_DEG if shield_margin_deg is None else shield_margin_deg
        filt = rig_shield(shield_model, task, margin, v_scale if rescaled else None,
                          shield_estimator)
    elif shield_estimator is not None:
        raise ValueError(f"--shield-estimator {shield_estimator}: needs --shield")
    out.mkdir(parents=True, exist_ok=True)
    delay = filt.delay_steps if filt is not None else 0
    if not delay and model_params is not None:
        from physafe.identification.params_io import load_delay_steps

        delay = load_delay_steps(model_params)
    loop = RigLoop(rig_obj, out / "log.csv", model=model, theta_max=task.theta_max,
                   v_scale=v_scale, shield=filt, estimator=estimator,
                   hard_margin_deg=hard_margin_deg, max_missed=max_missed,
                   deadline_s=deadline_s, progress=progress, substeps=task.substeps,
                   max_lag_periods=max_lag_periods, delay_steps=delay)
    if cfg is None and hasattr(controller, "use_outside_estimate"):
        # the MPC acts on the loop's estimate: its constraint backs off by that estimate's
        # pitch std, as the MPC with its own filter does in simulation
        controller.use_outside_estimate(lambda row: loop.theta_std())
    scale = task.obs_scale()
    controller.reset(1)
    window_len = task.preview + 1
    thetas, actions, states, targets = [], [], [], []
    stop = None
    try:
        loop.open()
        for k in range(steps):
            window = ref[k:k + window_len]

            def act(x, window=window, k=k):
                if act_hook is not None:
                    act_hook(k)
                obs = observe(x, window, scale)
                with torch.no_grad():
                    a = controller.act(torch.as_tensor(obs[None]),
                                       torch.as_tensor(x[None]), torch.as_tensor(window[None]))
                return np.asarray(torch.as_tensor(a, dtype=torch.float64)[0])

            rec = loop.step(act, float(ref[k]), k)
            if hasattr(controller, "sent"):  # the MPC plans on from what was sent
                sent = rec["executed"][None]
                if v_scale != controller.v_max:  # its action unit: its own v_max
                    sent = sent * (v_scale / controller.v_max)
                controller.sent(sent)
            thetas.append(rec["sample"].theta)
            actions.append(rec["executed"])
            states.append(rec["x"])
            targets.append(float(ref[k]))
        thetas.append(loop.final_sample().theta)
    except SafeStop as exc:
        stop = exc
    finally:
        loop.close()
    stop = stop or loop.stopped
    result = _result(target, spec, reference, task, thetas, actions, states, ref, loop,
                     stop, controller if cfg is not None else None, cfg, filt, v_scale,
                     rescaled, estimator, model_params, shield_model)
    atomic_write_json(out / "eval.json", result)
    return result


def _result(target, spec, reference, task, thetas, actions, states, ref, loop, stop,
            policy, cfg, filt, v_scale, rescaled, estimator, model_params, shield_model):
    n = len(thetas) - 1  # completed steps (each has its outcome sample)
    result: dict = {"target": str(target), "rig": spec, "reference": str(reference),
                    "episodes": 1, "steps": max(n, 0), "seconds": max(n, 0) * task.dt}
    if n >= 1:
        theta = np.array(thetas[1:n + 1])[None]
        tgt = ref[1:n + 1][None]
        a = np.array(actions[:n])
        reward = tracking_reward(theta[0], tgt[0], np.mean(a ** 2, axis=1), task)[None]
        result.update(compute_metrics(theta, tgt, reward, task.theta_max, task.dt))
        if policy is not None:
            from physafe.evaluation.evaluate_run import predicted_violation_rate
            from physafe.evaluation.rollout import Trajectories

            traj = Trajectories(time=np.arange(1, n + 1) * task.dt, theta=theta, target=tgt,
                                reward=reward, cost=(np.abs(theta) > task.theta_max) * 1.0,
                                action=a[None], theta_max=task.theta_max, dt=task.dt,
                                state=np.array(states[:n])[None], reference=ref[None])
            result["predicted_violation_rate"] = predicted_violation_rate(policy, cfg, traj)
    if filt is not None:
        from physafe.shield.wrappers import shield_report

        steps = max(len(loop.stats.compute), 1)
        result.update(shield_report(filt, steps, loop.interventions, loop.recoveries,
                                    loop.change_sum))
        result["shield_model"] = None if shield_model is None else str(shield_model)
        if getattr(filt, "estimate", None) is not None:
            result["shield_estimate_wide_rate"] = loop.estimate_wide / steps
            result["shield_converge_samples"] = loop.converge_samples
    result["model_params"] = None if model_params is None else str(model_params)
    result["action"] = {"v_scale": v_scale, "rescaled": rescaled,
                        "rig_max_voltage": loop.rig.max_voltage}
    result["estimator"] = estimator
    result["sensor_noise_std"] = list(loop.noise_std or ())
    result["loop"] = {**loop.stats.summary(loop.wall_period),
                      "deadline_ms": loop.deadline * 1e3, "wall_period_ms":
                      loop.wall_period * 1e3, "speedup": loop.speedup,
                      "hard_limit_deg": math.degrees(loop.hard_limit)}
    result["stop"] = {"reason": "completed" if stop is None else stop.reason,
                      "detail": "" if stop is None else stop.detail,
                      "at_step": n if stop is not None else None}
    result["task"] = {"theta_max_deg": task.theta_max_deg,
                      "target_max_deg": task.target_max_deg,
                      "model": dataclasses.asdict(loop.model)}
    return result


__all__ = ["deploy", "build_reference", "read_reference_csv", "action_scale", "REFERENCES",
           "RigError"]
