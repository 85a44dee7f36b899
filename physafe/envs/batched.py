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

from physafe.dynamics.model import torch_integrator
from physafe.envs.aero2 import NOISE_SEED_OFFSET, check_action
from physafe.envs.task import Aero2Task, make_task, observe, safety_cost, tracking_reward


class BatchedAero2Env:
    """``num_envs`` Aero 2 tracking environments in PyTorch (no NumPy in :meth:`step`).

    Tensors: observations (N, obs_dim), actions (N, 2) in [-1, 1] (clipped), rewards,
    costs, truncations (N,). ``compile=True`` wraps the integrator in ``torch.compile``.
    All environments simulate one plant, ``task.plant`` (:mod:`physafe.envs.plant`): its
    observation noise and actuation delay are applied by :meth:`_draw_noise` and
    :meth:`_delayed` (both skipped for a plant without them).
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
        self.dtype, self.device = dtype, torch.device(device)
        self.obs_dim = self.task.obs_dim
        self.episode_steps = self.task.episode_steps
        self.scale = torch.as_tensor(self.task.obs_scale(), dtype=dtype, device=self.device)
        self._integrator = torch_integrator(self.params, self.task.dt, self.task.substeps,
                                            compile)
        self._generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        n, length = num_envs, self.episode_steps + self.task.preview + 1
        self._x = torch.zeros(n, 4, dtype=dtype, device=self.device)
        self._ref = torch.zeros(n, length, dtype=dtype, device=self.device)
        self._t = torch.zeros(n, dtype=torch.int64, device=self.device)
        self._window_offsets = torch.arange(self.task.preview + 1, device=self.device)
        self._return = torch.zeros(n, dtype=dtype, device=self.device)
        self._cost = torch.zeros(n, dtype=dtype, device=self.device)
        # plant effects at the boundary (None when the plant has none)
        self._noise_generator = torch.Generator().manual_seed(
            (0 if seed is None else int(seed)) + NOISE_SEED_OFFSET)
        self._noise_std = torch.tensor(self.plant.obs_noise_std, dtype=torch.float64) \
            if self.plant.noisy else None
        self._noise = torch.zeros(n, 4, dtype=dtype, device=self.device) \
            if self.plant.noisy else None
        k = self.plant.delay_steps
        self._pending = torch.zeros(n, k, 2, dtype=dtype, device=self.device) if k else None

    # --- what the safety lookahead and the rollout read ---
    @property
    def physical_state(self) -> torch.Tensor:
        """(N, 4) [theta, theta_dot, omega0, omega1] in SI units (a copy)."""
        return self._x.clone()

    @property
    def measured_state(self) -> torch.Tensor:
        """(N, 4) what the sensors report: the physical state plus the plant's noise."""
        return self._x.clone() if self._noise is None else self._x + self._noise

    @property
    def time_index(self) -> torch.Tensor:
        """(N,) control steps since each environment's reset."""
        return self._t.clone()

    def reference_windows(self, length: int) -> torch.Tensor:
        """(N, length) targets r_t .. r_{t+length-1} in rad (the last target is held)."""
        idx = self._t[:, None] + torch.arange(length, device=self.device)
        return self._ref.gather(1, idx.clamp(max=self._ref.shape[1] - 1))

    def observation(self) -> torch.Tensor:
        """(N, obs_dim) current observation."""
        idx = self._t[:, None] + self._window_offsets
        x = self._x if self._noise is None else self._x + self._noise
        return observe(x, self._ref.gather(1, idx), self.scale)

    # --- checkpointing: everything needed to continue bit-for-bit ---
    def state_dict(self) -> dict:
        state = {"x": self._x.clone(), "ref": self._ref.clone(), "t": self._t.clone(),
                 "return": self._return.clone(), "cost": self._cost.clone(),
                 "generator": self._generator.get_state()}
        if self._noise is not None:
            state["noise"] = self._noise.clone()
            state["noise_generator"] = self._noise_generator.get_state()
        if self._pending is not None:
            state["pending"] = self._pending.clone()
        return state

    def load_state_dict(self, state: dict) -> None:
        self._x, self._ref, self._t = state["x"].clone(), state["ref"].clone(), state["t"].clone()
        self._return, self._cost = state["return"].clone(), state["cost"].clone()
        self._generator.set_state(state["generator"])
        if self._noise is not None:
            self._noise = state["noise"].clone()
            self._noise_generator.set_state(state["noise_generator"])
        if self._pending is not None:
            self._pending = state["pending"].clone()

    # --- API ---
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Reset every environment; returns (N, obs_dim) observations."""
        if seed is not None:
            self._generator = torch.Generator().manual_seed(int(seed))
            self._noise_generator = torch.Generator().manual_seed(int(seed) + NOISE_SEED_OFFSET)
        self._reset_envs(torch.arange(self.num_envs, device=self.device))
        return self.observation()

    def _reset_envs(self, idx: torch.Tensor) -> None:
        n = int(idx.numel())
        x0 = self.task.sample_initial_states(n, self._generator)
        ref = self.task.sample_references(n, self._generator)
        self._x[idx] = x0.to(self.device, self.dtype)
        self._ref[idx] = ref.to(self.device, self.dtype)
        self._t[idx] = 0
        self._return[idx] = 0
        self._cost[idx] = 0
        if self._pending is not None:
            self._pending[idx] = 0
        self._draw_noise(idx)

    def _draw_noise(self, idx: torch.Tensor | None = None) -> None:
        """New observation noise for environments ``idx`` (all if None); float64 normals."""
        if self._noise is None:
            return
        n = self.num_envs if idx is None else int(idx.numel())
        z = torch.randn(n, 4, generator=self._noise_generator, dtype=torch.float64)
        noise = (z * self._noise_std).to(self.device, self.dtype)
        if idx is None:
            self._noise = noise
        else:
            self._noise[idx] = noise

    def _delayed(self, voltage: torch.Tensor) -> torch.Tensor:
        """The voltage that reaches the motors now: the command of ``delay_steps`` ago."""
        if self._pending is None:
            return voltage
        applied = self._pending[:, 0]
        self._pending = torch.cat((self._pending[:, 1:], voltage[:, None]), dim=1)
        return applied

    def _advance(self, x: torch.Tensor, voltage: torch.Tensor) -> torch.Tensor:
        out = self._integrator(x[:, 0], x[:, 1], x[:, 2], x[:, 3], voltage[:, 0],
                               voltage[:, 1])
        return torch.stack(out, dim=1)

    @torch.no_grad()
    def step(self, actions: torch.Tensor):
        """Advance all environments by one control step.

        Returns ``(obs, reward, terminated, truncated, info)``; ``info`` holds (N, ...)
        tensors ``cost``, ``physical_state`` (after the step, before any reset),
        ``reference`` (the target the reward used), ``voltage``, ``final_obs``, and
        ``episode_return`` / ``episode_cost`` (valid where ``truncated``).
        """
        check_action(actions, self.num_envs)
        a = actions.to(self.device, self.dtype).clamp(-1.0, 1.0)
        voltage = self.params.v_max * a
        self._x = self._advance(self._x, self._delayed(voltage))
        self._t += 1
        self._draw_noise()
        theta = self._x[:, 0]
        target = self._ref.gather(1, self._t[:, None])[:, 0]
        reward = tracking_reward(theta, target, a.square().mean(dim=1), self.task)
        cost = safety_cost(theta, self.task)
        self._return += reward
        self._cost += cost
        truncated = self._t >= self.episode_steps
        obs = self.observation()
        info = {"cost": cost, "physical_state": self._x.clone(), "reference": target,
                "voltage": voltage, "final_obs": obs,
                "episode_return": self._return.clone(), "episode_cost": self._cost.clone()}
        if bool(truncated.any()):
            obs = obs.clone()
            done = truncated.nonzero()[:, 0]
            self._reset_envs(done)
            obs[done] = self.observation()[done]
        terminated = torch.zeros_like(truncated)
        return obs, reward, terminated, truncated, info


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
