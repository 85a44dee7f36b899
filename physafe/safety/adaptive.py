"""An adaptive weight on the physics-informed safety loss, driven by *predicted* violations.

The paper's penalty is ``lam * L_Safety`` with a fixed ``lam``. Here ``lam`` is the
multiplier of the constraint "the lookahead's predicted violation rate stays at or below a
target" and takes one projected dual step per PPO update::

    lam <- clip(lam + lr * (p - target), lam_min, lam_max)

with ``p`` the update's predicted violation rate (the fraction of lookahead states beyond
the limit, :class:`physafe.safety.SafetyLookahead`'s ``predicted_violation_rate``, a number
in [0, 1]). PPO-Lagrangian (:class:`physafe.ppo.LagrangeMultiplier`) steps on the
*measured* episode cost, so it can only react once the policy has visited unsafe states;
``p`` comes from the model's unroll of the policy's own actions from the rollout's states,
so it rises while the policy is still drifting towards the limit. Because the multiplier
only falls while ``p`` is below the target, it does not hand safety back for tracking as a
fixed ``lam`` can late in training.

Units: ``lr`` is lambda per unit of predicted rate per update (``lr = 2000`` moves lambda
by 20 when ``p`` exceeds the target by 0.01); ``lam_min``/``lam_max`` bound it (the paper's
lambdas 0, 150 and 1000 are the natural scale).
"""

from __future__ import annotations

import math


class AdaptiveSafetyWeight:
    """lambda of ``lam * L_Safety``, stepped once per update from the predicted rate.

    ``target_rate`` in [0, 1]: the allowed predicted violation rate; ``lr`` >= 0: step per
    unit of rate error; ``init``: lambda before the first update, inside
    ``[lam_min, lam_max]`` (0 <= lam_min <= lam_max, finite).
    """

    def __init__(self, target_rate: float, lr: float, init: float, lam_min: float = 0.0,
                 lam_max: float = 1000.0):
        for name, value in (("target_rate", target_rate), ("lr", lr), ("init", init),
                            ("lam_min", lam_min), ("lam_max", lam_max)):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value)):
                raise ValueError(f"{name} = {value!r}: must be a finite number")
        if not 0.0 <= target_rate <= 1.0:
            raise ValueError(f"target_rate = {target_rate!r}: allowed range [0, 1] (a "
                             "fraction of lookahead states)")
        if lr < 0:
            raise ValueError(f"lr = {lr!r}: allowed range [0, inf)")
        if lam_min < 0:
            raise ValueError(f"lam_min = {lam_min!r}: allowed range [0, inf)")
        if lam_max < lam_min:
            raise ValueError(f"lam_max = {lam_max!r}: allowed range [lam_min = {lam_min!r}, "
                             "inf)")
        if not lam_min <= init <= lam_max:
            raise ValueError(f"init = {init!r}: allowed range [lam_min, lam_max] = "
                             f"[{lam_min!r}, {lam_max!r}]")
        self.target_rate, self.lr = float(target_rate), float(lr)
        self.lam_min, self.lam_max = float(lam_min), float(lam_max)
        self.value = float(init)

    def update(self, predicted_rate: float) -> float:
        """One step from the update's predicted violation rate in [0, 1]; returns lambda.

        A NaN rate (an update that measured nothing) leaves lambda unchanged.
        """
        if isinstance(predicted_rate, float) and math.isnan(predicted_rate):
            return self.value
        if not (isinstance(predicted_rate, (int, float)) and 0.0 <= predicted_rate <= 1.0):
            raise ValueError(f"predicted_rate = {predicted_rate!r}: allowed range [0, 1]")
        step = self.value + self.lr * (float(predicted_rate) - self.target_rate)
        self.value = min(self.lam_max, max(self.lam_min, step))
        return self.value

    def state_dict(self) -> dict:
        return {"value": self.value}

    def load_state_dict(self, state: dict) -> None:
        self.value = float(state["value"])


__all__ = ["AdaptiveSafetyWeight"]
