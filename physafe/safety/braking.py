"""The lookahead penalty plus a terminal braking-feasibility term (physafe's variant).

The paper's H = 3 lookahead sees 0.3 s ahead, but from 68 deg/s at the limit the bar needs
about 0.7 s to stop at full reverse voltage: a state inside the limit at h = H may already
be unable to stay inside. The variant asks of the predicted state x_H whether it *can*
still be kept inside under full braking, with the same model::

    x_{H+k} = RK4(x_{H+k-1}, -sign(theta_H) * v_max * (1, -1)),   k = 1..K
    T       = max_{k=1..K} ReLU(|theta_{H+k}| / theta_max - 1)
    L       = mean_{samples, h=1..H} ReLU(|theta_h| / theta_max - 1) + mean_{samples} T

Full braking drives the front rotor to -v_max and the back one to +v_max (or the reverse):
the largest torque back towards zero the plant has. ``lambda * L`` joins the actor loss;
the gradient of T flows through x_H (the braking voltages are fixed) into the policy's H
actions, so the policy learns to arrive at the limit slowly enough to stop there.
"""

from __future__ import annotations

import torch

from physafe.dynamics.model import torch_integrator
from physafe.safety.lookahead import (
    SafetyLookahead,
    exceedance_penalty,
    unroll_group_rows,
)


def brake_thetas(integrate, x: torch.Tensor, brake_steps: int, v_max: float) -> torch.Tensor:
    """theta (B, K) of K = ``brake_steps`` control steps of full braking from states x
    (B, 4): front rotor at -sign(theta) v_max, back at +sign(theta) v_max (the sign fixed,
    no gradient through it), stepped by ``integrate(theta, q, w0, w1, v0, v1)``."""
    direction = torch.sign(x[:, 0]).detach()  # push back towards theta = 0
    v0, v1 = -direction * v_max, direction * v_max
    state = (x[:, 0], x[:, 1], x[:, 2], x[:, 3])
    thetas = []
    for _ in range(brake_steps):
        state = integrate(*state, v0, v1)
        thetas.append(state[0])
    return torch.stack(thetas, dim=1)


class BrakingLookahead(SafetyLookahead):
    """:class:`SafetyLookahead` with the terminal braking term over ``brake_steps`` steps.

    Same inputs and options as the base class (no screen: every sample is unrolled, and
    ``could_violate`` in the minibatch is ignored); the logged ``predicted_violation_rate`` is
    the base class's (over the H policy steps), ``braking_violation_rate`` the fraction of
    samples whose braking trajectory leaves the limit.
    """

    def __init__(self, task, lam: float, horizon: int = 3, *args, brake_steps: int = 10,
                 compile: bool = False, **kwargs):
        # the base class's screen skips samples that cannot violate within H steps; the
        # braking term can be positive for those, so every sample is unrolled here
        kwargs["screen"] = False
        super().__init__(task, lam, horizon, *args, compile=compile, **kwargs)
        if not isinstance(brake_steps, int) or brake_steps < 1:
            raise ValueError(f"brake_steps = {brake_steps!r}: must be an integer >= 1")
        self.brake_steps = brake_steps
        self._brake_integrate = torch_integrator(self.params, task.dt, self.substeps, compile)
        self._logged = False  # lam == 0: measured already in this update?

    def new_update(self) -> None:
        super().new_update()
        self._logged = False

    def brake(self, x: torch.Tensor) -> torch.Tensor:
        """theta (B, K) of ``brake_steps`` steps of full braking from states x (B, 4)."""
        return brake_thetas(self._brake_integrate, x, self.brake_steps, self.params.v_max)

    def terminal(self, x_h: torch.Tensor) -> torch.Tensor:
        """(B,) peak exceedance T of the braking trajectory from x_H (B, 4)."""
        return self.penalty(self.brake(x_h)).amax(dim=1)

    def __call__(self, policy, minibatch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        x0, window = minibatch["physical_state"], minibatch["reference_window"]
        if self.batch_size is not None and x0.shape[0] > self.batch_size:
            keep = torch.randperm(x0.shape[0], generator=self.generator,
                                  device="cpu")[:self.batch_size].to(x0.device)
            x0, window = x0[keep], window[keep]
        measure_only = self.lam == 0.0
        if measure_only and self._logged:
            return x0.new_zeros(()), {}
        self._logged = True
        with torch.set_grad_enabled(not measure_only and torch.is_grad_enabled()):
            states, _ = self.unroll(policy, x0, window)
            excess = self.penalty(states[..., 0])
            term = self.terminal(states[:, -1])
            safety_loss = excess.mean() + term.mean()
        stats = {"safety_loss": safety_loss.item(),
                 "predicted_violation_rate": (excess > 0).float().mean().item(),
                 "braking_violation_rate": (term > 0).float().mean().item()}
        loss = self.lam * safety_loss if not measure_only else safety_loss.new_zeros(())
        return loss, stats


    # ------------------------------------------------------------------ seed groups
    fused_stat_names = ("safety_loss", "predicted_violation_rate", "braking_violation_rate")

    def fused_group_loss_function(self):
        """:meth:`SafetyLookahead.fused_group_loss_function` with the braking term:
        per seed, lam * (mean of its M * H exceedances + mean of its M terminal peaks T),
        the arithmetic of :meth:`__call__` (every row unrolled, as here always), traceable;
        stats add ``braking_violation_rate`` (S,)."""
        steps, rk4, theta_max = self._steps, self._plain_rk4, self.theta_max
        brake_steps, v_max = self.brake_steps, self.params.v_max

        def loss(policy, minibatch, inputs):
            states, seeds = unroll_group_rows(steps, rk4, policy, minibatch, inputs)
            excess = exceedance_penalty(states[..., 0], theta_max).reshape(seeds, -1)
            term = exceedance_penalty(brake_thetas(rk4, states[:, -1], brake_steps, v_max),
                                      theta_max).amax(dim=1).reshape(seeds, -1)
            safety_loss = excess.mean(-1) + term.mean(-1)
            stats = {"safety_loss": safety_loss,
                     "predicted_violation_rate": (excess > 0).float().mean(-1),
                     "braking_violation_rate": (term > 0).float().mean(-1)}
            return inputs["lam"].to(safety_loss.dtype) * safety_loss, stats

        return loss


__all__ = ["BrakingLookahead", "brake_thetas"]
