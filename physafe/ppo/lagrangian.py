"""PPO-Lagrangian: the constrained-MDP baseline (a per-episode cost limit).

The problem is ``max_pi J_r(pi)  s.t.  J_c(pi) <= d`` with ``J_c`` the expected cost of an
episode (the sum of ``info["cost"]`` over its steps) and ``d`` the cost limit. Its
Lagrangian ``J_r - lambda (J_c - d)`` is maximised over the policy and minimised over
``lambda >= 0``:

* the policy takes a PPO step on the combined advantage (:func:`combined_advantage`),
  ``(A_r - lambda A_c) / (1 + lambda)`` (dividing by ``1 + lambda`` keeps the scale of the
  step as lambda grows, as OmniSafe's PPOLag does);
* the multiplier takes a step from the *measured* mean episode cost
  (:class:`LagrangeMultiplier`).

Nothing here knows about the plant; the trainer feeds in the episode costs.
"""

from __future__ import annotations

import math

import torch


class LagrangeMultiplier:
    """lambda >= 0, updated from the measured mean episode cost ``J_c``.

    PID form (Stooke, Achiam & Abbeel 2020, "Responsive safety in RL by PID Lagrangian
    methods") on the error ``e = J_c - d``::

        I      <- max(0, I + ki * e)
        lambda  = max(0, kp * e + I + kd * max(0, J_c - J_c_previous))

    With ``kp = kd = 0`` this is the classic Lagrangian update, projected gradient ascent
    on the dual with learning rate ``ki``: ``lambda <- max(0, lambda + ki * (J_c - d))``.
    The proportional and derivative terms damp the overshoot of the pure integral form.

    ``cost_limit`` d: allowed cost per episode (here: steps beyond the limit); ``init``:
    lambda (and I) before any update.
    """

    def __init__(self, cost_limit: float, ki: float, kp: float = 0.0, kd: float = 0.0,
                 init: float = 0.0):
        for name, value in (("cost_limit", cost_limit), ("ki", ki), ("kp", kp), ("kd", kd),
                            ("init", init)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} = {value!r}: must be a finite number >= 0")
        self.cost_limit, self.ki, self.kp, self.kd = (float(cost_limit), float(ki), float(kp),
                                                      float(kd))
        self.integral = float(init)
        self.value = float(init)
        self.previous_cost: float | None = None

    def update(self, episode_cost: float) -> float:
        """One step from the mean cost of the episodes just measured; returns lambda."""
        if not math.isfinite(episode_cost):
            raise ValueError(f"episode_cost = {episode_cost!r}: must be finite")
        error = episode_cost - self.cost_limit
        self.integral = max(0.0, self.integral + self.ki * error)
        rise = 0.0 if self.previous_cost is None else max(0.0, episode_cost
                                                          - self.previous_cost)
        self.value = max(0.0, self.kp * error + self.integral + self.kd * rise)
        self.previous_cost = float(episode_cost)
        return self.value

    def state_dict(self) -> dict:
        return {"integral": self.integral, "value": self.value,
                "previous_cost": self.previous_cost}

    def load_state_dict(self, state: dict) -> None:
        self.integral, self.value = float(state["integral"]), float(state["value"])
        prev = state["previous_cost"]
        self.previous_cost = None if prev is None else float(prev)


def combined_advantage(reward_adv: torch.Tensor, cost_adv: torch.Tensor, multiplier: float,
                       normalize: bool = True) -> torch.Tensor:
    """(A_r - lambda A_c) / (1 + lambda), per sample; (B,) each (or (S, B) with lambda
    (S, 1)).

    With ``normalize``, A_r is standardised over the minibatch (as plain PPO does) and A_c
    only centred: its scale carries how costly an action is, which lambda weighs.
    """
    # reductions over the last (sample) dimension: a seed group's (S, M) rows with a
    # multiplier per seed (S, 1) give each seed its own (physafe.training.group)
    if normalize and reward_adv.shape[-1] > 1:
        reward_adv = ((reward_adv - reward_adv.mean(-1, keepdim=True))
                      / (reward_adv.std(-1, keepdim=True) + 1e-8))
        cost_adv = cost_adv - cost_adv.mean(-1, keepdim=True)
    return (reward_adv - multiplier * cost_adv) / (1.0 + multiplier)


__all__ = ["LagrangeMultiplier", "combined_advantage"]
