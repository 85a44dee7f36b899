"""The paper's physics-informed safety penalty L_Safety.

From the privileged physical state x_t of each sample, the *current* policy acts on the
observation built (by the environment's own :func:`~physafe.envs.task.observe`) from the
predicted state and the reference window shifted by one step per horizon step; the actions
are mapped to voltages as the environment maps them and integrated with the same RK4::

    L_Safety = mean_{samples, h=1..H} ReLU(|theta_h| / theta_max - 1)

and ``lambda * L_Safety`` joins the actor loss. The gradient flows back through the unrolled
RK4 into the actor.

Action mapping: the environment clips actions to [-1, 1]. A plain clamp has zero gradient
for saturated actions, so the penalty could never push back the very actions that cause a
violation. A plain straight-through estimator has the opposite flaw: it also passes the
gradients that would push a saturated action further out, which the plant cannot follow;
the pre-clip mean then grows without bound (we saw means of +/-20, a bang-bang policy
that PPO's exploration noise can no longer move). :func:`clip_straight_through` clips in
the forward pass (the physics stays identical to the environment's) and in the backward
pass lets through the gradient of a saturated action only when gradient descent moves it
back towards [-1, 1].
"""

from __future__ import annotations

import torch

from physafe.dynamics import Aero2Params
from physafe.dynamics.model import torch_integrator
from physafe.envs.task import Aero2Task, exceedance_penalty, observe


class _ClipStraightThrough(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a):
        ctx.save_for_backward(a)
        return a.clamp(-1.0, 1.0)

    @staticmethod
    def backward(ctx, grad):
        (a,) = ctx.saved_tensors
        # descent moves a by -grad: keep the gradient inside the range, and outside it only
        # where -grad points back inside (a > 1 and grad > 0, or a < -1 and grad < 0)
        outward = ((a > 1.0) & (grad < 0)) | ((a < -1.0) & (grad > 0))
        return torch.where(outward, torch.zeros_like(grad), grad)


def clip_straight_through(a: torch.Tensor) -> torch.Tensor:
    """clip(a, -1, 1) forward; backward passes the gradient except where descent would push
    a saturated action further out of [-1, 1]. a: any shape."""
    return _ClipStraightThrough.apply(a)


class SafetyLookahead:
    """Auxiliary actor loss ``lam * L_Safety`` for :func:`physafe.ppo.ppo.ppo_update`.

    Reads from each minibatch ``physical_state`` (B, 4) and ``reference_window``
    (B, horizon + preview + 1): targets r_t .. r_{t+H+preview} in rad.
    With ``batch_size`` (m < B), the unroll runs on m samples drawn without replacement
    from each minibatch: an unbiased estimate of the same mean (and of its gradient) at
    about m/B of the arithmetic; None (default, the paper's) unrolls every sample.
    With ``lam == 0`` it returns a zero loss, so the update is exactly plain PPO, and measures
    the predicted violations (without a graph) on the first minibatch after each
    :meth:`new_update`, for logging.
    """

    def __init__(self, task: Aero2Task, lam: float, horizon: int = 3,
                 theta_max: float | None = None, substeps: int | None = None,
                 action_mode: str = "sample", model_params: Aero2Params | None = None,
                 seed: int = 0, compile: bool = False, batch_size: int | None = None):
        if not lam >= 0:
            raise ValueError(f"lam = {lam!r}: the safety weight lambda must be >= 0")
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon = {horizon!r}: H must be an integer >= 1")
        if theta_max is not None and not theta_max > 0:
            raise ValueError(f"theta_max = {theta_max!r}: must be > 0 rad")
        if substeps is not None and (not isinstance(substeps, int) or substeps < 1):
            raise ValueError(f"substeps = {substeps!r}: must be an integer >= 1")
        if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
            raise ValueError(f"batch_size = {batch_size!r}: must be an integer >= 1 or None")
        if action_mode not in ("sample", "mean"):
            raise ValueError(f"action_mode = {action_mode!r}: allowed 'sample', 'mean'")
        self.task, self.lam, self.horizon = task, float(lam), horizon
        self.theta_max = task.theta_max if theta_max is None else float(theta_max)
        self.substeps = task.substeps if substeps is None else substeps
        self.action_mode, self.batch_size = action_mode, batch_size
        self.params = task.params if model_params is None else model_params
        self.window_length = horizon + task.preview + 1
        self.generator = torch.Generator().manual_seed(int(seed))
        self._scale = torch.as_tensor(task.obs_scale(), dtype=torch.float32)
        self._integrate = torch_integrator(self.params, task.dt, self.substeps, compile)
        self._measured = False  # lam == 0: measured already in this update?

    def unroll(self, policy, x0: torch.Tensor, window: torch.Tensor,
               noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Predicted states (B, H, 4) and the observations the policy saw (B, H, obs_dim).

        x0: (B, 4) SI; window: (B, H + preview + 1) rad; noise: (B, H, 2) standard normal
        for ``action_mode == "sample"`` (drawn from this module's generator if None).
        """
        p, preview = self.params, self.task.preview
        scale = self._scale.to(x0.dtype)
        state = (x0[:, 0], x0[:, 1], x0[:, 2], x0[:, 3])
        states, observations = [], []
        for h in range(self.horizon):
            obs = observe(torch.stack(state, dim=1), window[:, h:h + preview + 1], scale)
            mean, std = policy.actor_params(obs)
            if self.action_mode == "sample":
                eps = noise[:, h] if noise is not None else torch.randn(
                    mean.shape, generator=self.generator, dtype=mean.dtype)
                action = mean + std * eps
            else:
                action = mean
            voltage = p.v_max * clip_straight_through(action)
            state = self._integrate(*state, voltage[:, 0], voltage[:, 1])
            states.append(torch.stack(state, dim=1))
            observations.append(obs)
        return torch.stack(states, dim=1), torch.stack(observations, dim=1)

    def penalty(self, theta: torch.Tensor) -> torch.Tensor:
        """Per-state ReLU(|theta| / theta_max - 1); theta (B, H) rad -> (B, H)."""
        return exceedance_penalty(theta, self.theta_max)

    def new_update(self) -> None:
        """Mark the start of a PPO update (with lam == 0, the next minibatch is measured)."""
        self._measured = False

    def __call__(self, policy, minibatch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        x0, window = minibatch["physical_state"], minibatch["reference_window"]
        if self.batch_size is not None and x0.shape[0] > self.batch_size:
            keep = torch.randperm(x0.shape[0], generator=self.generator)[:self.batch_size]
            x0, window = x0[keep], window[keep]
        if self.lam == 0.0:
            # nothing to optimise: measure once per update (the first minibatch), for logging
            if self._measured:
                return x0.new_zeros(()), {}
            self._measured = True
            with torch.no_grad():
                states, _ = self.unroll(policy, x0, window)
        else:
            states, _ = self.unroll(policy, x0, window)
        excess = self.penalty(states[..., 0])
        safety_loss = excess.mean()
        stats = {"safety_loss": safety_loss.item(),
                 "predicted_violation_rate": (excess > 0).float().mean().item()}
        loss = self.lam * safety_loss if self.lam > 0 else safety_loss.new_zeros(())
        return loss, stats
