"""The filter in front of an environment (Gymnasium wrappers) or of a controller.

* :class:`SafetyShield` wraps ``physafe/Aero2Tracking-v0`` (single) and
  :class:`ShieldedVectorEnv` its vector form; :func:`shield_env` picks the right one.
  ``info["shield_intervened"]``, ``info["shield_action_change"]`` (executed minus proposed,
  both clipped to [-1, 1]) and ``info["shield_recovering"]`` report every step.
* :class:`ShieldedController` wraps any :class:`~physafe.evaluation.rollout.Controller`
  (a policy, ``mpc``, ``lqi``) for ``physafe evaluate TARGET --shield``.

Every filter certifies from what is measured: the observation's noisy state
(``env.unwrapped.measured_state`` on a noisy plant, which is also what the policy sees), never
the simulator's true state (a rig has none); a shield built with ``estimator="ekf"``
(:mod:`physafe.shield.estimate`) certifies from the EKF's estimate folding those
measurements in, which every wrapper here runs (``info["shield_estimate"]``). With a d-step
actuation delay in the shield's model, each wrapper keeps the d commands it has sent (zeros
after a reset, as the plant's queue) and passes them as ``pending``.

A start state outside the certified set (e.g. beyond the limit) cannot be made safe in the
first steps by any action. ``on_unsafe_start="raise"`` (default) refuses it at ``reset``;
``"recover"`` starts anyway: the filter then applies its backup controller, which brakes and
returns the bar, until the state is certified again, and reports ``shield_recovering``.
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import torch

from physafe.shield.estimate import estimator_for
from physafe.shield.filter import SafetyFilter

UNSAFE_START = ("raise", "recover")


def _check_start(shield: SafetyFilter, x: np.ndarray, mode: str, pending=None) -> bool:
    """Whether x (4,) is certified; raise or warn (mode) when it is not."""
    if shield.is_certified_state(x, pending) if pending is not None \
            else shield.is_certified_state(x):
        return True
    msg = (f"start state theta = {math.degrees(x[0]):.2f} deg, theta_dot = "
           f"{math.degrees(x[1]):.1f} deg/s is outside the shield's certified set (limit "
           f"{math.degrees(shield.theta_max):.2f} deg, margin {shield.margin_deg} deg): no "
           "action can be certified there. With on_unsafe_start='recover' the shield applies "
           "its backup controller until the state is certified again and reports "
           "info['shield_recovering']")
    if mode == "raise":
        raise ValueError(msg)
    warnings.warn(msg, RuntimeWarning, stacklevel=3)
    return False


def _make_filter(env_task, shield: SafetyFilter | None, options: dict) -> SafetyFilter:
    if shield is not None:
        if options:
            raise ValueError(f"pass either a SafetyFilter or its options, not both: {options}")
        return shield
    opts = {"theta_max_deg": env_task.theta_max_deg, "dt": env_task.dt,
            "substeps": env_task.substeps, **options}
    return SafetyFilter(**opts)


class SafetyShield(gym.Wrapper):
    """Shield a single Aero 2 environment: every action passes the filter first.

    ``SafetyShield(env, margin_deg=..., horizon=..., model=...)`` builds the filter from the
    environment's limit, dt and substeps (the model stays nominal unless ``model`` is given:
    model and plant are different things), or takes one as ``shield=SafetyFilter(...)``.
    Given a vector environment (``gym.make_vec``) it returns a :class:`ShieldedVectorEnv`.
    """

    def __new__(cls, env, *args, **kwargs):
        if isinstance(env, gym.vector.VectorEnv):
            return ShieldedVectorEnv(env, *args, **kwargs)
        return super().__new__(cls)

    def __init__(self, env: gym.Env, shield: SafetyFilter | None = None, *,
                 on_unsafe_start: str = "raise", **filter_options):
        super().__init__(env)
        if on_unsafe_start not in UNSAFE_START:
            raise ValueError(f"on_unsafe_start = {on_unsafe_start!r}: allowed {UNSAFE_START}")
        self.on_unsafe_start = on_unsafe_start
        self.shield = _make_filter(env.unwrapped.task, shield, filter_options)
        self.estimator = estimator_for(self.shield)

    def _measured(self) -> np.ndarray:
        env = self.env.unwrapped
        return env.measured_state if env.plant.noisy else env.physical_state

    def _certified_from(self) -> np.ndarray:
        """What the filter certifies from: the measurement, or the EKF's estimate folding
        it in (a shield built with ``estimator="ekf"``)."""
        if self.estimator is None:
            return self._measured()
        return self.estimator.update(np.asarray(self._measured(), dtype=np.float64)[None])[0]

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._sent = np.zeros((getattr(self.shield, "delay_steps", 0), 2))
        pending = self._sent if getattr(self.shield, "delay_steps", 0) else None
        if self.estimator is not None:
            self.estimator.reset(1)
        self._state = self._certified_from()
        ok = _check_start(self.shield, self._state, self.on_unsafe_start, pending)
        info["shield_start_certified"] = ok
        return obs, info

    def step(self, action):
        proposed = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        d = getattr(self.shield, "delay_steps", 0)
        safe, report = self.shield.filter(self._state, action, self._sent if d else None)
        if d:
            self._sent = np.concatenate([self._sent[1:], np.clip(
                np.asarray(safe, dtype=np.float64), -1, 1)[None]])
        if self.estimator is not None:
            self.estimator.sent(np.asarray(safe, dtype=np.float64)[None])
        obs, reward, terminated, truncated, info = self.env.step(safe)
        self._state = self._certified_from()
        if self.estimator is not None:
            info["shield_estimate"] = self._state
        info["shield_intervened"] = report["intervened"]
        info["shield_recovering"] = report["recovering"]
        info["shield_action_change"] = np.clip(np.asarray(safe, dtype=np.float64), -1, 1) \
            - proposed
        return obs, reward, terminated, truncated, info


class ShieldedVectorEnv(gym.vector.VectorWrapper):
    """Shield :class:`~physafe.envs.batched.Aero2VectorEnv` (``gym.make_vec``): per-env
    reports are (num_envs,) arrays under the same ``info`` keys as :class:`SafetyShield`."""

    def __init__(self, env: gym.vector.VectorEnv, shield: SafetyFilter | None = None, *,
                 on_unsafe_start: str = "raise", **filter_options):
        super().__init__(env)
        if on_unsafe_start not in UNSAFE_START:
            raise ValueError(f"on_unsafe_start = {on_unsafe_start!r}: allowed {UNSAFE_START}")
        self.on_unsafe_start = on_unsafe_start
        self._batched = env.unwrapped.batched
        self.shield = _make_filter(self._batched.task, shield, filter_options)
        self.estimator = estimator_for(self.shield)

    def _measured(self) -> np.ndarray:
        b = self._batched
        return (b.measured_state if b.plant.noisy else b.physical_state).numpy()

    def _certified_from(self) -> np.ndarray:
        if self.estimator is None:
            return self._measured()
        return self.estimator.update(self._measured().astype(np.float64))

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.estimator is not None:
            self.estimator.reset(self.num_envs)
        states = self._state = self._certified_from()
        d = getattr(self.shield, "delay_steps", 0)
        self._sent = np.zeros((states.shape[0], d, 2))
        info["shield_start_certified"] = np.array(
            [_check_start(self.shield, x, self.on_unsafe_start, self._sent[i] if d else None)
             for i, x in enumerate(states)])
        return obs, info

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float64)
        d = getattr(self.shield, "delay_steps", 0)
        safe, intervened, recovering = self.shield.filter_batch(
            self._state, actions, self._sent if d else None)
        if d:  # an env that resets starts with an empty queue (zeros), as the plant's
            self._sent = np.concatenate([self._sent[:, 1:], np.clip(safe, -1, 1)[:, None]], 1)
        if self.estimator is not None:
            self.estimator.sent(safe)
        obs, reward, terminated, truncated, info = self.env.step(safe)
        done = np.asarray(terminated) | np.asarray(truncated)
        if d:
            self._sent[done] = 0.0
        if self.estimator is not None:  # same-step autoreset: a new episode's first sample
            self.estimator.reset_rows(done)
        self._state = self._certified_from()
        if self.estimator is not None:
            info["shield_estimate"] = self._state
        info["shield_intervened"] = intervened
        info["shield_recovering"] = recovering
        info["shield_action_change"] = np.clip(safe, -1, 1) - np.clip(actions, -1, 1)
        return obs, reward, terminated, truncated, info


class ShieldedController:
    """Any controller (``act(obs, state, window) -> (N, 2)``) behind the filter.

    Counts steps and interventions (:attr:`intervention_rate`) and the mean absolute action
    change per intervened step over everything since :meth:`reset`.
    """

    def __init__(self, controller, shield: SafetyFilter):
        self.controller, self.shield = controller, shield
        self.steps = self.interventions = self.recoveries = 0
        self.change_sum = 0.0
        # a shield built to certify from an EKF's estimate (from_identified(estimator=)):
        # the filter runs here, on the measurements and the commands sent
        self.estimator = estimator_for(shield)
        self.estimates: list[np.ndarray] = []  # (N, 4) per step, with an estimator

    def reset(self, num_envs: int) -> None:
        self.controller.reset(num_envs)
        self.steps = self.interventions = self.recoveries = 0
        self.change_sum = 0.0
        self._sent = np.zeros((num_envs, getattr(self.shield, "delay_steps", 0), 2))
        self.estimates = []
        if self.estimator is not None:
            self.estimator.reset(num_envs)

    def act(self, obs: torch.Tensor, state: torch.Tensor, window: torch.Tensor):
        """``state``: what the controller is given (the measurement on a noisy plant, as
        :func:`~physafe.evaluation.rollout.rollout` hands it); episodes run in lockstep
        (no resets inside), so the commands already sent are this wrapper's own."""
        # float64: a corrected action is executed exactly as it was certified
        proposed = torch.as_tensor(self.controller.act(obs, state, window)).to(torch.float64)
        d = getattr(self.shield, "delay_steps", 0)
        if d and self._sent.shape[0] != proposed.shape[0]:
            self._sent = np.zeros((proposed.shape[0], d, 2))
        certified_from = state
        if self.estimator is not None:
            measured = torch.as_tensor(state).detach().cpu().numpy().astype(np.float64)
            if self.estimator.num_envs != measured.shape[0]:
                self.estimator.reset(measured.shape[0])
            certified_from = self.estimator.update(measured)  # filter_batch takes arrays
            self.estimates.append(certified_from)
        safe, intervened, recovering = self.shield.filter_batch(
            certified_from, proposed, self._sent if d else None)
        executed = safe.clamp(-1, 1).detach().cpu().numpy()  # what reaches the plant
        if self.estimator is not None:
            self.estimator.sent(executed)
        if hasattr(self.controller, "sent"):  # e.g. the MPC's queue through a delay
            self.controller.sent(executed)
        if d:
            self._sent = np.concatenate([self._sent[:, 1:], executed[:, None]], axis=1)
        self.steps += int(intervened.numel())
        self.interventions += int(intervened.sum())
        self.recoveries += int(recovering.sum())
        self.change_sum += float((safe.clamp(-1, 1) - proposed.clamp(-1, 1)).abs().sum())
        return safe

    @property
    def intervention_rate(self) -> float:
        """Fraction of (env, step) pairs where the action was changed."""
        return self.interventions / self.steps if self.steps else float("nan")

    def report(self) -> dict:
        """Intervention statistics for eval.json."""
        return {**shield_report(self.shield, self.steps, self.interventions, self.recoveries,
                                self.change_sum),
                **({} if self.estimator is None else
                   {f"shield_{k}": v for k, v in self.estimator.report().items()})}


def shield_report(shield, steps: int, interventions: int, recoveries: int,
                  change_sum: float) -> dict:
    """eval.json's shield fields, the evaluation's and the rig's: over ``steps`` (env,
    step) pairs, the rates of changed and recovering actions, the mean absolute change per
    action component, and what the shield certified (margin, horizon, delay, whether its
    terminal set covers the state box, its uncertainty set and estimator)."""
    def per_step(value: float) -> float:
        return value / steps if steps else float("nan")

    return {"shield_intervention_rate": per_step(interventions),
            "shield_recovery_rate": per_step(recoveries),
            "shield_action_change_mean": per_step(change_sum / 2),
            "shield_margin_deg": shield.margin_deg,
            "shield_horizon": shield.horizon,
            "shield_delay_steps": getattr(shield, "delay_steps", 0),
            "shield_terminal_covers_noise": getattr(shield, "terminal_covers_noise", None),
            "shield_uncertainty": None if getattr(shield, "uncertainty", None) is None
            else shield.uncertainty.to_dict(),
            "shield_estimator": None if getattr(shield, "estimate", None) is None
            else shield.estimate.to_dict()}
