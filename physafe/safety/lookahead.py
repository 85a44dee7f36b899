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
from physafe.dynamics.model import compile_with_fallback, torch_integrator
from physafe.envs.task import Aero2Task, exceedance_penalty, observe
from physafe.safety.screen import make_screen


class _ClipStraightThrough(torch.autograd.Function):
    # forward and setup_context apart (not forward(ctx, a)): the form torch.func
    # transforms accept (the fused update differentiates the lookahead with torch.func.grad;
    # the seed-batched trainer vmaps that step: forward and backward are plain torch ops, so
    # torch.func can derive the batching rule)
    generate_vmap_rule = True

    @staticmethod
    def forward(a):
        return a.clamp(-1.0, 1.0)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(inputs[0])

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


def make_unroll(params: Aero2Params, preview: int, horizon: int, sample: bool):
    """The lookahead's H steps as one function of tensors (and the policy).

    ``steps(integrate, policy, x0, window, noise, mean0, std0, scale, draw=None,
    pending=None)`` -> ``(states (B, H, 4), observations (B, H, obs_dim))``: from x0 (B, 4),
    the policy acts on :func:`~physafe.envs.task.observe` of the predicted state and the
    shifted window, its action ``mean + std * noise[:, h]`` (``sample``; ``draw(mean)``
    draws it when noise is None) or ``mean`` is clipped (:func:`clip_straight_through`),
    scaled to volts and integrated by ``integrate``
    (:func:`~physafe.dynamics.model.torch_integrator`'s signature). ``mean0, std0``: the
    policy's output on the h = 0 observation, if known. ``pending`` (B, k, 2): with an
    actuation delay of k steps, the normalised commands sent but not applied yet, oldest
    first (:attr:`~physafe.envs.batched.BatchedAero2Env.pending_commands`): step h < k
    integrates ``pending[:, h]``, step h >= k the policy's action of step h - k (the
    policy's last k actions reach the plant after the horizon and are not computed; the
    noise keeps its (B, H, 2) draws). k must be < H.
    Eager, or compiled whole (``compile=True``: one graph for policy, clip and RK4, forward
    and backward).
    """

    def steps(integrate, policy, x0, window, noise, mean0, std0, scale, draw=None,
              pending=None):
        delay = 0 if pending is None else pending.shape[1]
        state = (x0[:, 0], x0[:, 1], x0[:, 2], x0[:, 3])
        states, observations, sent = [], [], []
        for h in range(horizon):
            obs = observe(torch.stack(state, dim=1), window[:, h:h + preview + 1], scale)
            if h < horizon - delay:  # this step's action reaches the plant in the horizon
                if h == 0 and mean0 is not None:
                    mean, std = mean0, std0
                else:
                    mean, std = policy.actor_params(obs)
                if sample:
                    sent.append(mean + std * (noise[:, h] if draw is None else draw(mean)))
                else:
                    sent.append(mean)
            # with a delay the motors get the command of `delay` steps ago
            action = pending[:, h] if h < delay else sent[h - delay]
            voltage = params.v_max * clip_straight_through(action)
            state = integrate(*state, voltage[:, 0], voltage[:, 1])
            states.append(torch.stack(state, dim=1))
            observations.append(obs)
        return torch.stack(states, dim=1), torch.stack(observations, dim=1)

    return steps


def delay_extras(safety, env, model_delay: int | None = None, through: bool = True
                 ) -> dict[str, tuple[int, ...]]:
    """The rollout buffer's field for a lookahead through the plant's actuation delay:
    ``{"pending_commands": (k, 2)}`` (each sample's queued commands,
    :attr:`~physafe.envs.batched.BatchedAero2Env.pending_commands`, privileged as the
    physical state is) when ``env``'s plant delays its commands by k > 0 steps and there is
    a lookahead, else ``{}``. Refuses a horizon that does not exceed the delay (no action
    of the policy would reach the plant within it), the braking terminal (its braking
    commands would be delayed too) and a lookahead model whose recorded delay
    (``model_delay``, a params.yaml's ``delay_steps``) is not the plant's. ``through``
    False (``safety.through_delay``): ``{}``, the lookahead as if the plant had no delay."""
    delay = int(getattr(getattr(env, "plant", None), "delay_steps", 0) or 0)
    if safety is None or not through:
        return {}
    if model_delay is not None and model_delay != delay:
        raise ValueError(f"safety.model_params records an actuation delay of {model_delay} "
                         f"steps, the training plant (task.delay_steps) one of {delay}: they "
                         "must agree (the lookahead unrolls the plant's queued commands)")
    if delay == 0:
        return {}
    if delay >= safety.horizon:
        raise ValueError(f"safety.horizon = {safety.horizon}: must exceed the plant's "
                         f"actuation delay of {delay} steps (task.delay_steps), else no "
                         "action of the policy reaches the plant within the lookahead")
    if getattr(safety, "brake_steps", None) is not None:
        raise ValueError(f"safety.brake_steps = {safety.brake_steps}: the braking terminal "
                         f"does not model an actuation delay ({delay} steps here); train "
                         "this plant without it")
    if not hasattr(env, "pending_commands"):
        raise ValueError(f"{type(env).__name__}: a plant with an actuation delay of {delay} "
                         "steps needs the batched env (pending_commands) for the lookahead")
    return {"pending_commands": (delay, 2)}


def unroll_group_rows(steps, rk4, policy, minibatch: dict, inputs: dict):
    """A seed group's lookahead unroll (:meth:`SafetyLookahead.fused_group_loss_function`
    and its subclasses): the minibatch's (S, M, ...) rows flattened seed-major, PPO's h = 0
    mean reused where ``inputs["reuse"]``, the queued commands ``pending_commands``
    (S, M, k, 2) where the plant has an actuation delay; returns
    ``(states (S * M, H, 4), S)``."""
    x0, window = minibatch["physical_state"], minibatch["reference_window"]
    seeds, rows = x0.shape[:2]
    mean0 = std0 = None
    if inputs["reuse"]:
        mean0 = minibatch["actor_mean"].reshape(seeds * rows, -1)
        std0 = minibatch["actor_std"].reshape(seeds * rows, -1)
    pending = minibatch.get("pending_commands")
    if pending is not None:
        pending = pending.reshape(seeds * rows, *pending.shape[2:])
    states, _ = steps(rk4, policy, x0.reshape(seeds * rows, -1),
                      window.reshape(seeds * rows, -1), inputs["noise"], mean0, std0,
                      inputs["scale"], pending=pending)
    return states, seeds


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
    It runs on the device of the minibatch (and the policy); its random draws come from a
    CPU generator and are moved there, so the noise stream is the same on any device.
    """

    def __init__(self, task: Aero2Task, lam: float, horizon: int = 3,
                 theta_max: float | None = None, substeps: int | None = None,
                 action_mode: str = "sample", model_params: Aero2Params | None = None,
                 seed: int = 0, compile: bool = False, batch_size: int | None = None,
                 screen: bool = True):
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
        # one dynamic-shape graph: the screened batch changes size from minibatch to minibatch
        self._integrate = torch_integrator(self.params, task.dt, self.substeps, compile,
                                           dynamic=True)
        self._steps = make_unroll(self.params, task.preview, horizon, action_mode == "sample")
        self._compiled_unroll = None
        if compile:  # the whole unroll as one graph (any batch size: the screen varies it)
            rk4 = torch_integrator(self.params, task.dt, self.substeps)  # traced inside
            steps = self._steps

            def unroll_graph(policy, x0, window, noise, mean0, std0, scale, pending):
                return steps(rk4, policy, x0, window, noise, mean0, std0, scale,
                             pending=pending)

            self._compiled_unroll = compile_with_fallback(unroll_graph, dynamic=True)
        self._plain_rk4 = torch_integrator(self.params, task.dt, self.substeps)  # fused graph
        self._measured = False  # lam == 0: measured already in this update?
        self.use_screen = bool(screen)
        self._screen = make_screen(self.params, task.dt, self.substeps, horizon,
                                   self.theta_max, compile)  # built even if off: cheap
        self.screened = [0, 0]  # samples skipped by the screen, samples seen (for reports)

    def unroll(self, policy, x0: torch.Tensor, window: torch.Tensor,
               noise: torch.Tensor | None = None, first: tuple | None = None,
               pending: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Predicted states (B, H, 4) and the observations the policy saw (B, H, obs_dim).

        x0: (B, 4) SI; window: (B, H + preview + 1) rad; noise: (B, H, 2) standard normal
        for ``action_mode == "sample"`` (drawn from this module's generator if None);
        first: ``(mean, std)`` (B, 2) of the policy on the h = 0 observation, if the caller
        has them already (PPO computes them on the same observation); pending: (B, k, 2)
        the commands already sent, with an actuation delay of k < H steps
        (:func:`make_unroll`).
        """
        if pending is not None and pending.shape[1] >= self.horizon:
            raise ValueError(f"pending commands for a delay of {pending.shape[1]} steps: "
                             f"the horizon H = {self.horizon} must exceed the delay")
        mean0, std0 = (None, None) if first is None else first
        if self._compiled_unroll is not None and torch.is_grad_enabled() and (
                noise is not None or self.action_mode == "mean"):
            # the one graph pays where the backward follows; a measurement without grad
            # (lam = 0) runs the eager steps with the compiled RK4 (no graph to compile)
            return self._compiled_unroll(policy, x0, window, noise, mean0, std0,
                                         self._scale.to(x0.device, x0.dtype), pending)
        draw = None
        if noise is None and self.action_mode == "sample":
            def draw(mean):  # one (B, 2) draw per step, in step order (the RNG stream)
                return torch.randn(mean.shape, generator=self.generator, dtype=mean.dtype,
                                   device="cpu").to(mean.device)
        return self._steps(self._integrate, policy, x0, window, noise, mean0, std0,
                           self._scale.to(x0.device, x0.dtype), draw, pending)

    def screen(self, x0: torch.Tensor) -> torch.Tensor:
        """(B,) bool: the samples that could violate within H steps under *some* admissible
        voltages (:mod:`physafe.safety.screen`); the others contribute exactly zero loss
        and gradient whatever the policy does. x0: (B, 4) SI. All True with
        ``screen=False``."""
        if not self.use_screen:
            return torch.ones(x0.shape[0], dtype=torch.bool, device=x0.device)
        return self._screen(x0)

    def rollout_keys(self, batch: dict) -> dict[str, torch.Tensor]:
        """Per-rollout minibatch keys that do not depend on the policy, computed once.

        From ``batch`` (B, ...) with ``physical_state``, ``reference_window`` and
        optionally ``obs``: ``could_violate`` (B,) bool (:meth:`screen`) and, with ``obs``,
        ``first_obs_matches`` (B,) bool, whether ``obs`` is exactly the lookahead's h = 0
        observation of that sample (PPO's actor output on it may then be reused; without
        the key :meth:`__call__` compares per minibatch, ~12 small ops each time).
        """
        x0, window = batch["physical_state"], batch["reference_window"]
        keys = {"could_violate": self.screen(x0)}
        if batch.get("obs") is not None:
            first_obs = observe(x0, window[:, :self.task.preview + 1],
                                self._scale.to(x0.device, x0.dtype))
            keys["first_obs_matches"] = (first_obs == batch["obs"]).all(dim=1)
        return keys

    def penalty(self, theta: torch.Tensor) -> torch.Tensor:
        """Per-state ReLU(|theta| / theta_max - 1); theta (B, H) rad -> (B, H)."""
        return exceedance_penalty(theta, self.theta_max)

    def new_update(self) -> None:
        """Mark the start of a PPO update (with lam == 0, the next minibatch is measured)."""
        self._measured = False

    def __call__(self, policy, minibatch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """``(lam * L_Safety, stats)`` for one minibatch.

        Reads ``physical_state`` and ``reference_window``; optionally ``could_violate``
        and ``first_obs_matches`` (B,) bool from :meth:`rollout_keys` (computed once per
        rollout by the trainer; computed here when absent) and ``actor_mean`` (B, 2), the
        policy's mean on ``obs`` (PPO's own forward pass, reused for h = 0 where ``obs`` is
        the lookahead's first observation).
        Only the samples that could violate are unrolled; the others enter the mean as the
        exact zeros they are, so the loss and its gradient are the full computation's.
        """
        x0, window = minibatch["physical_state"], minibatch["reference_window"]
        pending = minibatch.get("pending_commands")  # (B, k, 2) with an actuation delay
        active = minibatch.get("could_violate")
        obs, mean0 = minibatch.get("obs"), minibatch.get("actor_mean")
        std0, matches = minibatch.get("actor_std"), minibatch.get("first_obs_matches")
        if std0 is None:
            mean0 = None
        if self.batch_size is not None and x0.shape[0] > self.batch_size:
            keep = torch.randperm(x0.shape[0], generator=self.generator,
                                  device="cpu")[:self.batch_size].to(x0.device)
            x0, window = x0[keep], window[keep]
            pending = None if pending is None else pending[keep]
            active = None if active is None else active[keep]
            obs = None if obs is None else obs[keep]
            mean0 = None if mean0 is None else mean0[keep]
            std0 = None if std0 is None else std0[keep]
            matches = None if matches is None else matches[keep]
        if self.lam == 0.0:
            # nothing to optimise: measure once per update (the first minibatch), for logging
            if self._measured:
                return x0.new_zeros(()), {}
            self._measured = True
            with torch.no_grad():
                excess = self._excess(policy, x0, window, active, obs, mean0, std0, matches,
                                      pending)
        else:
            excess = self._excess(policy, x0, window, active, obs, mean0, std0, matches,
                                  pending)
        safety_loss = excess.mean()
        stats = {"safety_loss": safety_loss.item(),
                 "predicted_violation_rate": (excess > 0).float().mean().item()}
        loss = self.lam * safety_loss if self.lam > 0 else safety_loss.new_zeros(())
        return loss, stats

    def _excess(self, policy, x0, window, active, obs, mean0, std0, matches=None,
                pending=None) -> torch.Tensor:
        """(B, H) penalty terms; unrolls only the rows ``active`` (or :meth:`screen`) marks,
        the others are exact zeros (placed, not computed, so the mean is the same sum)."""
        n = x0.shape[0]
        if active is None:
            # lam = 0 only measures, without a graph: the whole minibatch costs less than
            # screening it (the screen pays off where the backward would)
            active = self.screen(x0) if self.lam > 0 else torch.ones(
                n, dtype=torch.bool, device=x0.device)
        idx = active.nonzero()[:, 0]
        self.screened[0] += n - int(idx.numel())
        self.screened[1] += n
        noise = None
        if self.action_mode == "sample":
            # the same draws, in the same order, as unrolling every sample: (B, 2) per step
            dtype = next(iter(policy.parameters())).dtype if mean0 is None else mean0.dtype
            noise = torch.stack([torch.randn((n, 2), generator=self.generator, dtype=dtype,
                                             device="cpu") for _ in range(self.horizon)],
                                dim=1).to(x0.device)[idx]
        if idx.numel() == 0:
            # exactly the full computation's zeros, still attached to the policy so that a
            # caller's backward() finds a graph (its gradient is zero, as before)
            anchor = next(iter(policy.parameters()), None)
            zeros = x0.new_zeros((n, self.horizon))
            if anchor is None or not torch.is_grad_enabled():
                return zeros
            return zeros + 0.0 * anchor.view(-1)[0].to(zeros.dtype)
        xs, ws = x0[idx], window[idx]
        first = None
        if mean0 is not None and obs is not None:
            # reuse PPO's h = 0 mean only where its observation is exactly the lookahead's
            if matches is not None:
                reuse = bool(matches[idx].all())
            else:
                first_obs = observe(xs, ws[:, :self.task.preview + 1],
                                    self._scale.to(xs.device, xs.dtype))
                reuse = torch.equal(first_obs, obs[idx])
            if reuse:
                first = (mean0[idx], std0[idx])
        states, _ = self.unroll(policy, xs, ws, noise, first=first,
                                pending=None if pending is None else pending[idx])
        pen = self.penalty(states[..., 0])
        return pen.new_zeros((n, self.horizon)).index_put((idx,), pen)

    # ------------------------------------------------------------------ fused update
    # physafe.ppo.fused.FusedUpdate runs each minibatch step as one function of tensors:
    # the random draws and the screen's row selection stay eager (fused_inputs, in
    # __call__'s order), the loss is traced into the step (fused_loss_function).

    fused_stat_names = ("safety_loss", "predicted_violation_rate")

    @property
    def fused_supported(self) -> bool:
        """Whether the fused update computes this module's loss (a subclass that changes
        :meth:`__call__`, such as the braking lookahead, is not covered)."""
        return type(self).__call__ is SafetyLookahead.__call__

    def fused_inputs(self, batch: dict, idx: torch.Tensor, dtype: torch.dtype,
                     gather: bool) -> dict | None:
        """The eager part of the minibatch ``idx`` (M,) of ``batch`` (B, ...) in the fused
        update; None at lam = 0 (no loss: :meth:`fused_measure` measures instead).

        Draws what :meth:`__call__` draws, in its order (the subsample, then the noise), and
        applies the screen. ``gather``: unroll only the rows that could violate (exactly
        :meth:`__call__`'s arithmetic); else every row, static shapes for a compiled step
        (the rows the screen clears contribute exact zeros, loss and gradient, whatever
        the policy does, so the sum is the same up to float rounding of the graph).
        """
        if self.lam == 0.0:
            return None
        rows_of = idx  # the minibatch's rows of batch (after the subsample: its rows)
        n = int(idx.shape[0])
        keep = None
        if self.batch_size is not None and n > self.batch_size:
            keep = torch.randperm(n, generator=self.generator,
                                  device="cpu")[:self.batch_size].to(idx.device)
            rows_of, n = idx[keep], self.batch_size

        def take(key):  # only the keys needed here are gathered eagerly
            value = batch.get(key)
            return None if value is None else value[rows_of]

        active, matches = take("could_violate"), take("first_obs_matches")
        if active is None:
            active = self.screen(take("physical_state"))
        rows = active.nonzero()[:, 0]
        count = int(rows.numel())
        self.screened[0] += n - count
        self.screened[1] += n
        device, float_dtype = idx.device, batch["physical_state"].dtype
        noise = None
        if self.action_mode == "sample":
            noise = torch.stack([torch.randn((n, 2), generator=self.generator, dtype=dtype,
                                             device="cpu") for _ in range(self.horizon)],
                                dim=1).to(device)
        reuse = False  # PPO's h = 0 mean, where its observation is the lookahead's
        if batch.get("obs") is not None and (count or not gather):
            if matches is None:
                x0, window = take("physical_state"), take("reference_window")
                first_obs = observe(x0, window[:, :self.task.preview + 1],
                                    self._scale.to(device, float_dtype))
                matches = (first_obs == take("obs")).all(dim=1)
            # gather: over the unrolled rows, as __call__; all rows: the rows the screen
            # clears contribute zero whatever their first action, so they need not match
            reuse = bool(matches[rows].all()) if gather else bool((matches | ~active).all())
        if gather:
            noise = None if noise is None else noise[rows]
        return {"keep": keep, "rows": rows if gather else None, "empty": count == 0,
                "noise": noise, "reuse": reuse, "scale": self._scale.to(device, float_dtype)}

    def fused_loss_function(self):
        """``loss(policy, minibatch, inputs) -> (lam * L_Safety, stats)`` for the fused
        step: :meth:`__call__`'s arithmetic on :meth:`fused_inputs`' draws, traceable
        (no Python numbers read from tensors). ``minibatch`` carries ``actor_mean`` and
        ``actor_std`` (PPO's distribution on ``obs``); stats: 0-d tensors named by
        :attr:`fused_stat_names`. Closes over this module's constants only (not over the
        module), so equal lookaheads share compiled steps."""
        steps, rk4, lam, horizon = self._steps, self._plain_rk4, self.lam, self.horizon
        theta_max = self.theta_max

        def loss(policy, minibatch, inputs):
            x0, window = minibatch["physical_state"], minibatch["reference_window"]
            mean0, std0 = minibatch["actor_mean"], minibatch["actor_std"]
            pending = minibatch.get("pending_commands")  # (M, k, 2) with a delay
            keep, rows = inputs["keep"], inputs["rows"]
            if keep is not None:
                x0, window, mean0, std0 = x0[keep], window[keep], mean0[keep], std0[keep]
                pending = None if pending is None else pending[keep]
            n = x0.shape[0]
            if rows is not None and inputs["empty"]:
                excess = x0.new_zeros((n, horizon))
            else:
                if rows is not None:
                    x0, window, mean0, std0 = x0[rows], window[rows], mean0[rows], std0[rows]
                    pending = None if pending is None else pending[rows]
                if not inputs["reuse"]:
                    mean0 = std0 = None
                states, _ = steps(rk4, policy, x0, window, inputs["noise"], mean0, std0,
                                  inputs["scale"], pending=pending)
                pen = exceedance_penalty(states[..., 0], theta_max)
                excess = pen if rows is None else pen.new_zeros((n, horizon)).index_put(
                    (rows,), pen)
            safety_loss = excess.mean()
            stats = {"safety_loss": safety_loss,
                     "predicted_violation_rate": (excess > 0).float().mean()}
            return lam * safety_loss, stats

        return loss

    def fused_group_loss_function(self):
        """:meth:`fused_loss_function` for a seed group (:mod:`physafe.training.group`):
        ``loss(policy, minibatch, inputs) -> (lam * L_Safety (S,), stats of (S,))`` with
        the minibatch's tensors (S, M, ...), ``policy`` seen on flat seed-major rows
        (S * M, ...) and ``inputs``: ``noise`` (S * M, H, 2) or None, ``reuse`` (PPO's
        h = 0 mean), ``scale``, ``lam`` (S,) each seed's lambda. Every row is unrolled
        (no screen: static shapes); the mean of each seed is over its own M * H terms."""
        steps, rk4, theta_max = self._steps, self._plain_rk4, self.theta_max

        def loss(policy, minibatch, inputs):
            states, seeds = unroll_group_rows(steps, rk4, policy, minibatch, inputs)
            excess = exceedance_penalty(states[..., 0], theta_max).reshape(seeds, -1)
            safety_loss = excess.mean(-1)
            stats = {"safety_loss": safety_loss,
                     "predicted_violation_rate": (excess > 0).float().mean(-1)}
            return inputs["lam"].to(safety_loss.dtype) * safety_loss, stats

        return loss

    @property
    def fused_measuring(self) -> bool:
        """Whether :meth:`fused_measure` would measure the next minibatch."""
        return self.lam == 0.0 and not self._measured

    def fused_measure(self, policy, batch: dict, idx: torch.Tensor) -> dict[str, float]:
        """lam = 0 in the fused update: :meth:`__call__`'s measurement on the minibatch
        ``idx`` of ``batch`` (the first minibatch after :meth:`new_update`; {} otherwise),
        without a graph. ``policy``: anything with
        :class:`~physafe.ppo.policy.ActorCritic`'s methods."""
        if self.lam != 0.0 or self._measured:
            return {}
        minibatch = {k: v[idx] for k, v in batch.items()}
        with torch.no_grad():
            dist = policy.distribution(minibatch["obs"])
            _, stats = self(policy, {**minibatch, "actor_mean": dist.loc,
                                     "actor_std": dist.scale})
        return stats
