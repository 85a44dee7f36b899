"""N Aero 2 environments as one set of tensors, stepped together, auto-resetting.

Same semantics as :class:`~physafe.envs.aero2.Aero2TrackingEnv` (same task functions, same
integrator, same seeding): with N = 1 and the same seed and actions both give the same
trajectory. Resets happen in the same step as the truncation (the returned observation is
the new episode's; the old one's is in ``info["final_obs"]``).

It exposes what the safety lookahead needs: :attr:`physical_state` (the privileged state)
and :meth:`reference_windows` (the targets ahead of each environment).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from physafe.dynamics import Aero2Params
from physafe.dynamics.model import TORCH_OPS, compile_static, rk4_components
from physafe.envs.aero2 import NOISE_SEED_OFFSET, check_action, raise_non_finite
from physafe.envs.device import check_device
from physafe.envs.task import Aero2Task, make_task, observe, safety_cost, tracking_reward


def make_step(task: Aero2Task, params: Aero2Params, *, noisy: bool, delayed: bool):
    """The whole control step of :class:`BatchedAero2Env` as one pure tensor function.

    ``step(x, t, ref, ret, cost, actions, pending, z, noise_std, scale, offsets)`` with
    x (4, N) the physical state, one row per component (contiguous rows: a compiled kernel
    vectorises over the environments); t (N,) int64 steps since reset; ref (N, L) targets,
    rad; ret, cost (N,) running sums; actions (2, N) raw commands; pending (k, 2, N)
    voltages not applied yet (None: no delay); z (N, 4) float64 standard normals (None: no
    noise) and noise_std (4,) float64 SI; scale (obs_dim,); offsets (preview + 1,) int64.
    Returns a dict of the next state (``x``, ``t``, ``ret``, ``cost``, ``pending``, ``noise``
    (4, N)) and the step's outputs (``obs`` (N, obs_dim), ``reward``, ``step_cost``,
    ``truncated`` (N,), ``target`` (N,), ``voltage`` (N, 2), ``physical_state`` (N, 4),
    ``episode_return``, ``episode_cost`` (N,)), fresh tensors that never alias the state,
    and ``flags`` (2,) bool: every action finite, any environment truncated (read with one
    synchronisation; a step with a non-finite action is refused before it is committed).

    Physics, observation, reward and cost are the one definitions of
    :func:`~physafe.dynamics.model.rk4_components` and :mod:`physafe.envs.task`; the eager
    environment calls this function as it is, ``compile=True`` calls ``torch.compile`` of it
    (auto-reset draws random numbers from a ``torch.Generator`` and stays outside it).
    """
    def step(x, t, ref, ret, cost, actions, pending, z, noise_std, scale, offsets):
        a = actions.clamp(-1.0, 1.0)
        voltage = params.v_max * a
        applied = voltage
        if delayed:  # the motors get the command of delay_steps ago
            applied = pending[0]
            pending = torch.cat((pending[1:], voltage[None]), dim=0)
        x = torch.stack(rk4_components((x[0], x[1], x[2], x[3]), (applied[0], applied[1]),
                                       params, task.dt, task.substeps, TORCH_OPS), dim=0)
        t = t + 1
        noise = None
        if noisy:  # drawn in float64 (the generator's stream), applied in the env's dtype
            noise = (z * noise_std).to(x.dtype).T
        theta = x[0]
        target = ref.gather(1, t[:, None])[:, 0]
        reward = tracking_reward(theta, target, a.square().mean(dim=0), task)
        step_cost = safety_cost(theta, task)
        ret = ret + reward
        cost = cost + step_cost
        seen = x if noise is None else x + noise
        obs = observe(seen.T, ref.gather(1, t[:, None] + offsets), scale)
        truncated = t >= task.episode_steps
        flags = torch.stack((torch.isfinite(actions).all(), truncated.any()))
        return {"flags": flags, "x": x, "t": t, "ret": ret, "cost": cost, "pending": pending,
                "noise": noise, "obs": obs, "reward": reward, "step_cost": step_cost,
                "truncated": truncated, "target": target,
                "voltage": voltage.T.contiguous(), "physical_state": x.T.contiguous(),
                "episode_return": ret.clone(), "episode_cost": cost.clone()}

    return step


_COMPILED_STEPS: dict = {}  # (task, params, noisy, delayed) -> compiled step, per process


def _step_function(task: Aero2Task, params: Aero2Params, noisy: bool, delayed: bool,
                   compile: bool):
    """:func:`make_step`'s function, compiled (:func:`compile_static`) once per process and
    (task, plant parameters, effects): environments of the same task share it."""
    if not compile:
        return make_step(task, params, noisy=noisy, delayed=delayed)
    key = (task, params, noisy, delayed)
    try:
        step = _COMPILED_STEPS.get(key)
    except TypeError:  # an unhashable task (a custom reference): compiled for this env only
        return compile_static(make_step(task, params, noisy=noisy, delayed=delayed))
    if step is None:
        step = _COMPILED_STEPS[key] = compile_static(
            make_step(task, params, noisy=noisy, delayed=delayed))
    return step


class BatchedAero2Env:
    """``num_envs`` Aero 2 tracking environments in PyTorch (no NumPy in :meth:`step`).

    Tensors: observations (N, obs_dim), actions (N, 2) in [-1, 1] (clipped), rewards,
    costs, truncations (N,). One step is :func:`make_step`'s function: ``compile=True``
    runs it as one ``torch.compile`` graph (physics, reference lookup, observation, reward,
    cost and bookkeeping; the same values as eager up to float rounding), the auto-reset
    (random draws, once per episode) runs eagerly after it.
    All environments simulate one plant, ``task.plant`` (:mod:`physafe.envs.plant`): its
    observation noise and actuation delay are part of the step (both skipped for a plant
    without them). ``device`` holds every tensor of the simulation; the random draws come
    from CPU generators and are moved there, so a seed gives the same episodes anywhere.
    """

    def __init__(self, num_envs: int, task: Aero2Task | dict | None = None, *,
                 dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu",
                 seed: int | None = None, compile: bool = False, **options):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs = {num_envs!r}: must be an integer >= 1")
        self.num_envs = num_envs
        self.task = make_task(task, **options)
        self.plant = self.task.plant
        self.params = self.plant.params  # the plant's (the model's are task.params)
        self.dtype, self.device = dtype, check_device(device)
        self.obs_dim = self.task.obs_dim
        self.episode_steps = self.task.episode_steps
        self.scale = torch.as_tensor(self.task.obs_scale(), dtype=dtype, device=self.device)
        self._generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        n, length = num_envs, self.episode_steps + self.task.preview + 1
        self._state = torch.zeros(4, n, dtype=dtype, device=self.device)  # rows: components
        self._ref = torch.zeros(n, length, dtype=dtype, device=self.device)
        self._t = torch.zeros(n, dtype=torch.int64, device=self.device)
        self._window_offsets = torch.arange(self.task.preview + 1, device=self.device)
        self._offsets: dict[int, torch.Tensor] = {}  # reference_windows' aranges, by length
        self._return = torch.zeros(n, dtype=dtype, device=self.device)
        self._cost = torch.zeros(n, dtype=dtype, device=self.device)
        # plant effects at the boundary (None when the plant has none)
        self._noise_generator = torch.Generator().manual_seed(
            (0 if seed is None else int(seed)) + NOISE_SEED_OFFSET)
        noisy, k = self.plant.noisy, self.plant.delay_steps
        self._noise_std = torch.tensor(self.plant.obs_noise_std, dtype=torch.float64,
                                       device=self.device) if noisy else None
        self._noise = torch.zeros(4, n, dtype=dtype, device=self.device) if noisy else None
        self._pending = torch.zeros(k, 2, n, dtype=dtype, device=self.device) if k else None
        self._step = _step_function(self.task, self.params, noisy, bool(k), compile)
        self._eager_step = make_step(self.task, self.params, noisy=noisy, delayed=bool(k))
        self._compile = compile
        self._policy_steps: dict = {}  # (policy function, window length) -> fused step

    # --- what the safety lookahead and the rollout read ---
    @property
    def physical_state(self) -> torch.Tensor:
        """(N, 4) [theta, theta_dot, omega0, omega1] in SI units (a copy)."""
        return self._state.T.contiguous()

    @property
    def measured_state(self) -> torch.Tensor:
        """(N, 4) what the sensors report: the physical state plus the plant's noise."""
        x = self._state if self._noise is None else self._state + self._noise
        return x.T.contiguous()

    @property
    def pending_commands(self) -> torch.Tensor | None:
        """(N, k, 2) the normalised commands sent but not applied yet (actuation delay of k
        steps), oldest first: what a shield with the delay certifies through. None without
        a delay."""
        if self._pending is None:
            return None
        return (self._pending / self.params.v_max).permute(2, 0, 1).contiguous()

    @property
    def time_index(self) -> torch.Tensor:
        """(N,) control steps since each environment's reset."""
        return self._t.clone()

    def reference_windows(self, length: int) -> torch.Tensor:
        """(N, length) targets r_t .. r_{t+length-1} in rad (the last target is held)."""
        offsets = self._offsets.get(length)
        if offsets is None:  # the rollout asks every step: one arange per length
            offsets = self._offsets[length] = torch.arange(length, device=self.device)
        idx = self._t[:, None] + offsets
        return self._ref.gather(1, idx.clamp(max=self._ref.shape[1] - 1))

    def observation(self) -> torch.Tensor:
        """(N, obs_dim) current observation."""
        idx = self._t[:, None] + self._window_offsets
        x = self._state if self._noise is None else self._state + self._noise
        return observe(x.T, self._ref.gather(1, idx), self.scale)

    # --- checkpointing: everything needed to continue bit-for-bit ---
    def state_dict(self) -> dict:
        """Tensors in the layout of the public API: x (N, 4), noise (N, 4), pending
        (N, k, 2); plus the generators' states."""
        state = {"x": self.physical_state, "ref": self._ref.clone(), "t": self._t.clone(),
                 "return": self._return.clone(), "cost": self._cost.clone(),
                 "generator": self._generator.get_state()}
        if self._noise is not None:
            state["noise"] = self._noise.T.contiguous()
            state["noise_generator"] = self._noise_generator.get_state()
        if self._pending is not None:
            state["pending"] = self._pending.permute(2, 0, 1).contiguous()
        return state

    def load_state_dict(self, state: dict) -> None:
        put = lambda v: v.to(self.device).clone()  # noqa: E731 - a checkpoint may be on CPU
        self._state = put(state["x"]).T.contiguous()
        self._ref, self._t = put(state["ref"]), put(state["t"])
        self._return, self._cost = put(state["return"]), put(state["cost"])
        self._generator.set_state(state["generator"])
        if self._noise is not None:
            self._noise = put(state["noise"]).T.contiguous()
            self._noise_generator.set_state(state["noise_generator"])
        if self._pending is not None:
            self._pending = put(state["pending"]).permute(1, 2, 0).contiguous()

    # --- API ---
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Reset every environment; returns (N, obs_dim) observations."""
        if seed is not None:
            self._generator = torch.Generator().manual_seed(int(seed))
            self._noise_generator = torch.Generator().manual_seed(int(seed) + NOISE_SEED_OFFSET)
        self._reset_envs(torch.arange(self.num_envs, device=self.device))
        return self.observation()

    def _reset_envs(self, idx: torch.Tensor) -> None:
        """New episodes for environments ``idx`` (N,) int64. Out of place: the tensors of
        the ended step (returned in its ``info``) keep their values."""
        n = int(idx.numel())
        x0 = self.task.sample_initial_states(n, self._generator)
        ref = self.task.sample_references(n, self._generator)
        self._state = self._state.clone()
        self._state[:, idx] = x0.T.to(self.device, self.dtype)
        self._ref[idx] = ref.to(self.device, self.dtype)  # never handed out: in place
        self._t = self._t.index_fill(0, idx, 0)
        self._return = self._return.index_fill(0, idx, 0)
        self._cost = self._cost.index_fill(0, idx, 0)
        if self._pending is not None:
            self._pending = self._pending.index_fill(2, idx, 0)
        if self._noise is not None:  # new observation noise for the new episodes
            self._noise = self._noise.clone()
            self._noise[:, idx] = (self._noise_draw(n) * self._noise_std).to(self.dtype).T

    def _noise_draw(self, n: int) -> torch.Tensor:
        """(n, 4) float64 standard normals from the noise generator, on the device."""
        return torch.randn(n, 4, generator=self._noise_generator, dtype=torch.float64,
                           device="cpu").to(self.device)

    @torch.no_grad()
    def step(self, actions: torch.Tensor):
        """Advance all environments by one control step.

        Returns ``(obs, reward, terminated, truncated, info)``; ``info`` holds (N, ...)
        tensors ``cost``, ``physical_state`` (after the step, before any reset),
        ``reference`` (the target the reward used), ``voltage``, ``final_obs``, and
        ``episode_return`` / ``episode_cost`` (valid where ``truncated``).
        """
        check_action(actions, self.num_envs, finite=False)  # finiteness: in the step itself
        a = actions.to(self.device, self.dtype).T.contiguous()
        z, rng = self._draw_noise()
        out = self._step(self._state, self._t, self._ref, self._return, self._cost, a,
                         self._pending, z, self._noise_std, self.scale, self._window_offsets)
        return self._commit(out, actions, rng)

    @torch.no_grad()
    def step_policy(self, policy, obs: torch.Tensor, tensors, window_length: int | None = None):
        """One step whose actions ``policy`` computes in the same compiled graph as the
        physics (one call per control step instead of the policy's eager operations and
        then :meth:`step`).

        ``policy(obs, *tensors) -> (actions (N, 2), extras)``: a pure tensor function
        (no branching on values), ``obs`` (N, obs_dim) the current observations,
        ``extras`` a dict of tensors; the same function object should be passed each
        step (its compiled graph is kept per function). Returns :meth:`step`'s five
        values; ``info`` adds ``actions``, the extras and, with ``window_length``,
        ``reference_window`` (N, window_length): the targets ahead of the returned
        observations (:meth:`reference_windows` after the step and any reset).
        """
        key = (policy, window_length)
        fused = self._policy_steps.get(key)
        if fused is None:
            fused = make_policy_step(self._eager_step, policy, window_length is not None)
            if self._compile:
                fused = compile_static(fused)
            self._policy_steps[key] = fused
        offsets = None
        if window_length is not None:
            offsets = self._offsets.get(window_length)
            if offsets is None:
                offsets = self._offsets[window_length] = torch.arange(window_length,
                                                                      device=self.device)
        z, rng = self._draw_noise()
        out = self._fused_call(fused, obs, z, offsets, tensors)
        result = self._commit(out, out["actions"], rng)
        info = result[4]
        for k, v in out.items():
            if k not in info and k not in _STATE_KEYS:
                info[k] = v
        if window_length is not None and bool(result[3].any()):
            info["reference_window"] = torch.where(
                result[3][:, None], self.reference_windows(window_length),
                out["reference_window"])
        return result

    def _fused_call(self, fused, obs, z, offsets, tensors):
        return fused(self._state, self._t, self._ref, self._return, self._cost,
                     self._pending, z, self._noise_std, self.scale, self._window_offsets,
                     offsets, obs, *tensors)

    def _draw_noise(self):
        """This step's observation-noise draws (N, 4) and the generator state before them
        (restored if the step is refused), or (None, None) without noise."""
        if self._noise is None:
            return None, None
        rng = self._noise_generator.get_state()
        return self._noise_draw(self.num_envs), rng

    def _commit(self, out: dict, actions: torch.Tensor, rng):
        """Commit a step's outputs (refused, nothing changed, on a non-finite action) and
        reset the truncated environments; returns :meth:`step`'s five values."""
        finite, any_truncated = out["flags"].tolist()
        if not finite:  # nothing committed yet: the environment is as before the call
            if rng is not None:
                self._noise_generator.set_state(rng)
            raise_non_finite(actions)
        self._state, self._t, self._pending = out["x"], out["t"], out["pending"]
        self._return, self._cost = out["ret"], out["cost"]
        if self._noise is not None:
            self._noise = out["noise"]
        obs, truncated = out["obs"], out["truncated"]
        info = {"cost": out["step_cost"], "physical_state": out["physical_state"],
                "reference": out["target"], "voltage": out["voltage"], "final_obs": obs,
                "episode_return": out["episode_return"], "episode_cost": out["episode_cost"]}
        if any_truncated:
            self._reset_envs(truncated.nonzero()[:, 0])
            obs = torch.where(truncated[:, None], self.observation(), obs)
        return obs, out["reward"], torch.zeros_like(truncated), truncated, info


# the step's outputs that are the environment's next state (not handed out by step_policy)
_STATE_KEYS = ("flags", "x", "t", "ret", "cost", "pending", "noise", "obs", "reward",
               "step_cost", "truncated", "target", "voltage", "physical_state",
               "episode_return", "episode_cost")


def make_policy_step(step, policy, with_window: bool):
    """:func:`make_step`'s ``step`` with the actions of ``policy`` computed first, as one
    function (see :meth:`BatchedAero2Env.step_policy`): ``fused(x, t, ref, ret, cost,
    pending, z, noise_std, scale, offsets, window_offsets, obs, *tensors)``; the window
    offsets (L,) int64 or None."""
    def fused(x, t, ref, ret, cost, pending, z, noise_std, scale, offsets, window_offsets,
              obs, *tensors):
        actions, extras = policy(obs, *tensors)
        out = dict(step(x, t, ref, ret, cost, actions.to(x.dtype).T, pending, z, noise_std,
                        scale, offsets))
        out["actions"] = actions
        out.update(extras)
        if with_window:
            idx = (out["t"][:, None] + window_offsets).clamp(max=ref.shape[1] - 1)
            out["reference_window"] = ref.gather(1, idx)
        return out

    return fused


class Aero2VectorEnv(gym.vector.VectorEnv):
    """Gymnasium vector-API view of :class:`BatchedAero2Env` (NumPy in and out).

    ``gymnasium.make_vec("physafe/Aero2Tracking-v0", num_envs=N)`` builds one. Autoreset
    mode is SAME_STEP: ``infos["final_obs"]`` holds the last observation of ended episodes.
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, task: Aero2Task | dict | None = None,
                 dtype: torch.dtype = torch.float64, **options):
        self.batched = BatchedAero2Env(num_envs, task, dtype=dtype, **options)
        self.num_envs = num_envs
        dim = self.batched.obs_dim
        high = np.full(dim, np.inf, dtype=np.float32)
        self.single_observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and not isinstance(seed, int):
            raise ValueError(f"seed = {seed!r}: Aero2VectorEnv takes one int seed")
        obs = self.batched.reset(seed=seed)
        info = {"physical_state": self.batched.physical_state.numpy(),
                "reference": self.batched.reference_windows(1)[:, 0].numpy()}
        return obs.numpy().astype(np.float32), info

    def step(self, actions):
        a = torch.as_tensor(np.asarray(actions, dtype=np.float64))
        obs, reward, terminated, truncated, info = self.batched.step(a)
        out = {k: v.numpy() for k, v in info.items()
               if k not in ("final_obs", "episode_return", "episode_cost")}
        trunc = truncated.numpy()
        if trunc.any():
            # Gymnasium's same-step convention: the ended step's info goes to "final_info";
            # the top level carries the reset info (new state and target) for those envs
            out["final_obs"] = info["final_obs"].numpy().astype(np.float32)
            out["_final_obs"] = trunc.copy()
            out["final_info"] = {k: v.copy() for k, v in out.items()
                                 if not k.startswith(("final", "_final"))}
            out["_final_info"] = trunc.copy()
            out["physical_state"][trunc] = self.batched.physical_state.numpy()[trunc]
            out["reference"][trunc] = self.batched.reference_windows(1)[:, 0].numpy()[trunc]
        return (obs.numpy().astype(np.float32), reward.numpy(), terminated.numpy(),
                trunc, out)
