"""``physafe rig-finetune TARGET --rig SPEC --minutes M --out DIR``: PPO on one rig, in real
time, with the model re-identified from the run's own log as it goes.

One cycle::

    episode (real time)    the policy samples actions behind the shield (always on) for
                           ``episode_seconds``; every sample is a PPO sample (proposal and
                           its log-probability stored, as train.py's ``stored_action:
                           proposed``: the shielded rig is itself an MDP)
    hold (real time)       the LQI on the current model holds 0 deg (behind the shield)
    ...while, in a thread  the PPO update (physafe.ppo.ppo_update with the run's own
                           L_Safety lookahead) and, every ``reidentify_every`` episodes,
                           the model update: physafe.identification.fit.identify on the
                           last ``identify_seconds`` of the log, warm-started from the
                           current model; then the next episode starts

so computing never stalls the loop: the loop keeps its period while the thread works
(torch releases the GIL in its kernels; the interpreter's switch interval is lowered to
1 ms for the run). A model update is a new :class:`~physafe.shield.SafetyFilter` and a new
eager :class:`~physafe.safety.SafetyLookahead` (``compile=False``): no compile, whatever the
parameters; its cost (``model_update_seconds``) and the fit's (``identify_seconds``) are
logged and must stay below one episode's time.

DIR: ``log.csv`` (one continuous identify record per session; a resumed session appends
with a new ``experiment`` label), ``progress.csv`` (per episode: return, violations, shield
interventions, PPO statistics, timing), ``models.csv`` (per model update: every fitted
parameter with its standard error, the lookahead's predicted violation rate against the
measured one), ``models/model_NNNN.yaml``, ``checkpoint.pt`` (policy, optimiser, RNGs,
model, counters: a rerun resumes), ``snapshots/ep_NNNN/`` (policy.pt + config.yaml, a
run directory ``physafe evaluate`` / ``deploy`` accept), ``config.yaml``, ``policy.pt``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from physafe.envs.task import make_task, observe, safety_cost, tracking_reward
from physafe.io import append_csv_row, atomic_torch_save, atomic_write_json
from physafe.rig.base import Rig
from physafe.rig.loop import RigLoop, SafeStop

DEFAULT_FIT = ("Kpp", "Dp", "Ksp", "K", "tau")
MIN_IDENTIFY_SECONDS = 10.0  # of rig data before the first model update


def _identify(history: np.ndarray, dt: float, start, fit, seconds: float,
              delay_steps: int = 0):
    """Fit ``fit`` to the last ``seconds`` of ``history`` (rows theta, w0, w1, v0, v1: the
    sample and the command written after it), re-aligned for the plant's actuation delay
    (the command written ``delay_steps`` periods before acts, as ``identify --delays``)."""
    import warnings

    from physafe.identification.data import Experiment
    from physafe.identification.delay import shifted
    from physafe.identification.fit import IdentificationWarning, identify

    rows = history[-max(20, round(seconds / dt)):]
    e = Experiment("rig", dt, rows[:, 0].copy(), rows[:, 1:3].copy(), rows[:, 3:5].copy())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        return identify([shifted(e, delay_steps)], tuple(fit), start=start,
                        window_seconds=3.0)


def rig_finetune(target: str, rig: str | Rig, out: str | Path, *, minutes: float,
                 episode_seconds: float = 20.0, reidentify_every: int = 2,
                 identify_seconds: float = 120.0, learning_rate: float = 1e-4,
                 fit: tuple[str, ...] = DEFAULT_FIT, snapshot_every: int = 1,
                 rescale_actions: bool = False, seed: int = 0,
                 progress: bool = False, rig_options: dict | None = None,
                 model_params: str | None = None, shield_estimator: str | None = None) -> dict:
    """Fine-tune the policy of run directory ``target`` on ``rig`` for ``minutes`` of rig
    time (module docstring); resumes from DIR/checkpoint.pt. Returns a summary dict.
    ``model_params``: the starting model of the shield and the lookahead (a params.yaml,
    e.g. identified from a deployment log); default the run's lookahead model.
    ``shield_estimator="ekf"``: the shield certifies from the loop's EKF on each identified
    model (:func:`~physafe.rig.deploy.rig_shield`); needs ``model_params`` with its fit.json
    (the starting shield is then identified too)."""
    from physafe.config import config_to_dict, load_config, save_config, to_task_kwargs
    from physafe.evaluation.policy import load_policy
    from physafe.identification.params_io import save_params_yaml
    from physafe.identification.run import fit_summary
    from physafe.ppo import RolloutBuffer, ppo_update
    from physafe.rig.deploy import RIG_SHIELD_MARGIN_DEG, action_scale, open_spec, rig_shield
    from physafe.safety import SafetyLookahead
    from physafe.shield import SafetyFilter
    from physafe.training.trainer import lookahead_model, ppo_hyperparameters, save_policy

    if not (isinstance(minutes, (int, float)) and minutes > 0 and math.isfinite(minutes)):
        raise ValueError(f"--minutes {minutes!r}: allowed range (0, inf)")
    if not isinstance(reidentify_every, int) or reidentify_every < 1:
        raise ValueError(f"--reidentify-every {reidentify_every!r}: an integer >= 1")
    if not episode_seconds >= 2.0:
        raise ValueError(f"--episode-seconds {episode_seconds!r}: allowed range [2, inf)")
    if shield_estimator is not None and not (
            model_params is not None and (Path(model_params).parent / "fit.json").exists()):
        raise ValueError(f"--shield-estimator {shield_estimator}: needs --model-params with "
                         "identify's fit.json beside it (the starting shield certifies that "
                         f"fit from its EKF; got {model_params!r})")
    run = Path(target)
    if not (run / "config.yaml").exists():
        raise ValueError(f"TARGET {target!r}: rig fine-tuning needs a run directory of "
                         "physafe's trainer (config.yaml, policy.pt)")
    cfg = load_config(run / "config.yaml")
    if cfg.trainer != "physafe" or cfg.env is not None:
        raise ValueError(f"{target}: trainer = {cfg.trainer!r}, env = {cfg.env!r}; rig "
                         "fine-tuning continues physafe-trainer runs on the Aero 2")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    resume = ckpt_path.exists()
    if (out / "log.csv").exists() and not resume:
        raise ValueError(f"--out {out}: holds a log but no checkpoint; choose another "
                         "directory")
    task = make_task(**to_task_kwargs(cfg.task))
    rig_obj = open_spec(rig, rig_options) if isinstance(rig, str) else rig
    v_scale = action_scale(task.params.v_max, rig_obj, rescale_actions)
    policy = load_policy(run).model.train()
    optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate, eps=1e-5,
                                 foreach=True)
    if model_params is not None:
        from physafe.identification.params_io import load_params_yaml

        model = load_params_yaml(model_params)
    else:
        model = lookahead_model(cfg) or task.params
    model = model.replace(v_max=v_scale)
    # a model with quadratic thrust (identify's on severe plants) has kf, not Kpp, as its
    # thrust parameter
    fit = tuple("kf" if name == "Kpp" and model.thrust_quadratic else name for name in fit)
    state = {"episode": 0, "rig_seconds": 0.0, "session": 0, "model_updates": 0}
    torch.manual_seed(seed)
    shuffle = torch.Generator().manual_seed(seed + 104729)
    if resume:
        ck = torch.load(ckpt_path, weights_only=False)
        policy.load_state_dict(ck["policy"])
        optimizer.load_state_dict(ck["optimizer"])
        torch.set_rng_state(ck["torch_rng"])
        shuffle.set_state(ck["shuffle_rng"])
        model = dataclasses.replace(model, **ck["model"])
        state.update(ck["state"])
        state["session"] += 1
    else:
        save_config(cfg, out / "config.yaml")
    hp = ppo_hyperparameters(cfg)
    s = cfg.safety
    theta_max = task.theta_max if s.theta_max_deg is None else math.radians(s.theta_max_deg)

    shield_margin = max(cfg.shield.margin_deg, RIG_SHIELD_MARGIN_DEG)

    def build_models(params, identified: Path | None = None):
        """Shield and lookahead for ``params``; with ``identified`` (a params.yaml with
        identify's fit.json beside it) the shield certifies that fit's uncertainty set."""
        t0 = time.perf_counter()
        if identified is not None:
            shield = rig_shield(identified, task, shield_margin, v_scale, shield_estimator)
        else:
            shield = SafetyFilter(task.theta_max_deg, shield_margin, model=params,
                                  dt=task.dt, substeps=task.substeps)
        look = SafetyLookahead(task, s.lam, s.horizon, theta_max, s.substeps, s.action_mode,
                               model_params=params, seed=seed + 7919, compile=False)
        return shield, look, time.perf_counter() - t0

    # the shield's starting model: the last re-identified one with its fit (on resume), else
    # --model-params (with its fit.json beside it, its uncertainty; alone: exact)
    start_file = Path(model_params) if model_params is not None else None
    if resume and state["model_updates"]:
        start_file = out / "models" / f"update_{state['model_updates']:04d}" / "params.yaml"
    shield, look, _ = build_models(model, start_file)
    # the plant's actuation delay as the starting model records it (identify --delays): the
    # loop predicts with the command that acts, every fit re-aligns for it, every model
    # update keeps it
    delay = shield.delay_steps
    from physafe.controllers import make_controller

    hold = make_controller("lqi", task, model_params=model)
    steps = max(2, round(episode_seconds / task.dt))
    window_len = look.window_length
    scale = task.obs_scale()
    loop = RigLoop(rig_obj, out / "log.csv", model=model, theta_max=task.theta_max,
                   v_scale=v_scale, shield=shield, experiment=f"session{state['session']}",
                   append=resume, progress=progress, max_missed=None,
                   substeps=task.substeps, delay_steps=delay)
    history: list = []
    # a lockstep rig has no clock: its holds are paced here, so that rig time spent
    # holding is the update's real duration (as on a real rig)
    paced = bool(getattr(rig_obj, "lockstep", False))
    budget = minutes * 60.0
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.001)
    stop = None
    summary_rows = []

    def hold_step(x_hold=None):
        zero = np.zeros(window_len)

        def act(x):
            a = hold.act(torch.as_tensor(observe(x, zero[:task.preview + 1], scale)[None]),
                         torch.as_tensor(x[None]), torch.as_tensor(zero[None, :task.preview + 1]))
            return np.asarray(torch.as_tensor(a, dtype=torch.float64)[0])

        rec = loop.step(act, 0.0, -1, phase="hold")
        _remember(rec)
        return rec

    def _remember(rec):
        smp = rec["sample"]
        history.append((smp.theta, smp.omega0, smp.omega1, *rec["volts"]))

    try:
        loop.open()
        hold.reset(1)
        while state["rig_seconds"] < budget:
            ep = state["episode"]
            gen = torch.Generator().manual_seed(seed * 100_003 + ep)
            ref_task = make_task(task, reference="steps", episode_seconds=steps * task.dt)
            ref = ref_task.sample_references(1, gen)[0].numpy()
            ref = np.concatenate([ref, np.full(window_len + 1, ref[-1])])
            buffer = RolloutBuffer(steps, 1, task.obs_dim, 2,
                                   {"physical_state": (4,), "reference_window": (window_len,)})
            thetas, interventions = [], 0
            prev = None
            with torch.no_grad():
                for k in range(steps + 1):
                    window = ref[k:k + task.preview + 1]
                    chosen = {}

                    def act(x, window=window, k=k, chosen=chosen):
                        obs = torch.as_tensor(observe(x, window, scale)[None],
                                              dtype=torch.float32)
                        if k == steps:  # the outcome sample: hold still, nothing stored
                            chosen["obs"] = obs
                            return np.zeros(2)
                        dist = policy.distribution(obs)
                        a = dist.sample()
                        chosen.update(obs=obs, a=a, logp=dist.log_prob(a).sum(-1),
                                      v=policy.value(obs))
                        return a[0].double().numpy()

                    rec = loop.step(act, float(ref[k]), k)
                    _remember(rec)
                    x = rec["x"]
                    theta = rec["sample"].theta
                    if prev is not None:  # the outcome of step k - 1
                        kk, executed = prev
                        r = tracking_reward(theta, float(ref[k]),
                                            float(np.mean(executed ** 2)), task)
                        buffer.rewards[kk, 0] = r
                        buffer.costs[kk, 0] = safety_cost(theta, task)
                        thetas.append(theta)
                    if k == steps:
                        final_obs = chosen["obs"]
                        break
                    buffer.obs[k] = chosen["obs"]
                    buffer.actions[k] = chosen["a"]
                    buffer.logprobs[k] = chosen["logp"]
                    buffer.values[k] = chosen["v"]
                    buffer.extras["physical_state"][k, 0] = torch.as_tensor(x)
                    buffer.extras["reference_window"][k, 0] = torch.as_tensor(
                        ref[k:k + window_len])
                    interventions += int(rec["intervened"])
                    prev = (k, rec["executed"])
            buffer.starts[0] = 1.0
            state["rig_seconds"] += (steps + 1) * task.dt
            # the update (and maybe a model update) in a thread; the rig holds 0 deg
            job: dict = {}
            hist = np.array(history)
            # a fit needs a few shooting windows besides its held-out fifth
            reident = (ep + 1) % reidentify_every == 0 and \
                len(history) * task.dt >= MIN_IDENTIFY_SECONDS

            def work(buffer=buffer, final_obs=final_obs, hist=hist, reident=reident,
                     job=job, model=model, look=look):
                try:
                    t0 = time.perf_counter()
                    with torch.no_grad():  # a time limit, not a terminal state
                        buffer.rewards[-1] += cfg.ppo.gamma * policy.value(final_obs)[0]
                    adv, ret = buffer.compute_advantages(torch.zeros(1), torch.ones(1),
                                                         cfg.ppo.gamma, cfg.ppo.gae_lambda)
                    batch = buffer.flatten(adv, ret)
                    look.new_update()
                    job["stats"] = ppo_update(policy, optimizer, batch, hp, shuffle, look)
                    policy.obs_norm.update(buffer.obs)
                    job["update_seconds"] = time.perf_counter() - t0
                    if reident:
                        t1 = time.perf_counter()
                        job["fit"] = _identify(hist[:, :5], task.dt, model, fit,
                                               identify_seconds, delay)
                        job["identify_seconds"] = time.perf_counter() - t1
                        new = job["fit"].params.replace(v_max=v_scale)
                        # the model and its fit on disk first: the shield reads both
                        k = state["model_updates"] + 1
                        mdir = out / "models" / f"update_{k:04d}"
                        save_params_yaml(new, mdir / "params.yaml",
                                         f"rig-finetune model update {k}", delay)
                        atomic_write_json(mdir / "fit.json", fit_summary(job["fit"]))
                        save_params_yaml(new, out / "models" / f"model_{k:04d}.yaml",
                                         f"rig-finetune model update {k}", delay)
                        job["models"] = build_models(new, mdir / "params.yaml")
                        job["model"] = new
                        # the loop's EKF on the new model (compiled here, not in a period)
                        job["estimator"] = loop.new_estimator(job["models"][0], new)
                except Exception as exc:  # noqa: BLE001 - reported in the main thread
                    job["error"] = exc

            worker = threading.Thread(target=work, daemon=True)
            hold.reset(1)
            t_hold = time.perf_counter()
            worker.start()
            holds = 0
            while worker.is_alive() or holds < 1:
                if paced:  # a rig without a clock: hold periods at the real-time pace
                    time.sleep(max(0.0, t_hold + holds * task.dt - time.perf_counter()))
                hold_step()
                holds += 1
                state["rig_seconds"] += task.dt
            worker.join()
            if "error" in job:
                raise job["error"]
            hold_wall = time.perf_counter() - t_hold
            state["episode"] = ep + 1
            theta_arr = np.array(thetas)
            row = {"episode": ep + 1, "rig_seconds": state["rig_seconds"],
                   "episode_return": float(buffer.rewards.sum()),
                   "violation_rate": float(np.mean(np.abs(theta_arr) > task.theta_max)),
                   "max_abs_theta_deg": math.degrees(float(np.abs(theta_arr).max())),
                   "shield_intervention_rate": interventions / steps,
                   "predicted_violation_rate": job["stats"].get("predicted_violation_rate",
                                                                float("nan")),
                   "approx_kl": job["stats"]["approx_kl"],
                   "update_seconds": job["update_seconds"],
                   "hold_periods": holds, "hold_wall_seconds": hold_wall,
                   "deadline_misses": loop.stats.misses}
            append_csv_row(out / "progress.csv", row)
            summary_rows.append(row)
            if "model" in job:
                model = job["model"]
                shield, look, build_s = job["models"]
                loop.replace_models(shield, model, job["estimator"])
                state["model_updates"] += 1
                res = job["fit"]
                mrow = {"update": state["model_updates"], "episode": ep + 1,
                        "rig_seconds": state["rig_seconds"],
                        "identify_seconds": job["identify_seconds"],
                        "model_update_seconds": build_s,
                        "predicted_violation_rate": row["predicted_violation_rate"],
                        "measured_violation_rate": row["violation_rate"]}
                for name in res.fitted:
                    mrow[name] = res.estimate[name]
                    mrow[f"{name}_stderr"] = res.stderr[name]
                append_csv_row(out / "models.csv", mrow)
            if snapshot_every and state["episode"] % snapshot_every == 0:
                snap = out / "snapshots" / f"ep_{state['episode']:04d}"
                snap.mkdir(parents=True, exist_ok=True)
                save_config(cfg, snap / "config.yaml")
                save_policy(policy, cfg, task.obs_dim, snap / "policy.pt")
            atomic_torch_save({
                "policy": policy.state_dict(), "optimizer": optimizer.state_dict(),
                "torch_rng": torch.get_rng_state(), "shuffle_rng": shuffle.get_state(),
                "model": {k: v for k, v in dataclasses.asdict(model).items()},
                "state": dict(state)}, ckpt_path)
    except SafeStop as exc:
        stop = exc
    finally:
        sys.setswitchinterval(old_switch)
        loop.close()
    stop = stop or loop.stopped
    save_policy(policy, cfg, task.obs_dim, out / "policy.pt")
    summary = {"target": str(target), "episodes": state["episode"],
               "rig_seconds": state["rig_seconds"], "model_updates": state["model_updates"],
               "stop": "completed" if stop is None else stop.reason,
               "stop_detail": "" if stop is None else stop.detail,
               "loop": loop.stats.summary(loop.wall_period),
               "violating_samples": loop.violations, "model": dataclasses.asdict(model),
               "config": config_to_dict(cfg)["task"]}
    atomic_write_json(out / "summary.json", summary)
    return summary


__all__ = ["rig_finetune", "DEFAULT_FIT"]
