"""Stable-Baselines3 views of physafe's environments, and the privileged-state recorder.

The safety lookahead needs, for every sample PPO stores, the physical state ``x_t`` (4,) SI
and the reference window ``r_t .. r_{t+W-1}`` (W,) rad of the *observation* SB3 stores.
SB3 stores ``_last_obs``, the observation *before* a step, while a step's ``info``
describes the state *after* it; on an episode end the VecEnv resets at once and the new
episode's reset info sits in ``reset_infos`` (DummyVecEnv, SubprocVecEnv and
:class:`BatchedVecEnv` alike). Three pieces keep this straight:

* :class:`ReferenceWindowInfo` (single Gymnasium env): puts ``reference_window`` next to
  the env's own ``physical_state`` in the info of ``reset`` and ``step``.
* :class:`BatchedVecEnv`: physafe's batched Aero 2 as an SB3 ``VecEnv`` (same info keys,
  SB3's autoreset conventions).
* :class:`PrivilegedStateRecorder` (outermost VecEnv wrapper): after every ``reset`` and
  ``step`` it records the state and window *of the observation it returns* (from the step
  info, or from ``reset_infos`` where the episode ended) and keeps the previous one, so
  the rollout buffer can ask "which state belongs to this observation object?".
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from physafe.envs.aero2 import Aero2TrackingEnv
from physafe.envs.batched import BatchedAero2Env
from physafe.envs.task import Aero2Task

MISSING_WINDOW = ("the environment's info has no 'reference_window' (W,): wrap each Aero 2 "
                  "env in physafe.sb3.ReferenceWindowInfo(env, window_length), or use "
                  "physafe.sb3.BatchedVecEnv / physafe.sb3.make_aero2_vec_env")


def _check_window_length(window_length, task: Aero2Task) -> int:
    if not isinstance(window_length, int) or isinstance(window_length, bool) \
            or window_length < task.preview + 1:
        raise ValueError(f"window_length = {window_length!r}: must be an integer >= "
                         f"preview + 1 = {task.preview + 1} (horizon + preview + 1 for the "
                         "safety lookahead)")
    return window_length


class ReferenceWindowInfo(gym.Wrapper):
    """An :class:`~physafe.envs.aero2.Aero2TrackingEnv` whose ``reset`` and ``step`` infos
    also carry ``reference_window`` (window_length,) rad: the targets r_t .. r_{t+W-1} of
    the returned observation (the last target of the episode is held beyond its end, as
    :meth:`BatchedAero2Env.reference_windows` does). Observations and rewards are the
    env's own, untouched."""

    def __init__(self, env: gym.Env, window_length: int):
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, Aero2TrackingEnv):
            raise TypeError(f"ReferenceWindowInfo wraps physafe's Aero2TrackingEnv, got "
                            f"{type(base).__name__}")
        self.task = base.task
        self.window_length = _check_window_length(window_length, self.task)
        self._reference = np.zeros(1)
        self._t = 0

    def _window(self) -> np.ndarray:
        idx = np.minimum(np.arange(self._t, self._t + self.window_length),
                         self._reference.shape[0] - 1)
        return self._reference[idx]

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._reference = self.env.unwrapped.reference_trajectory
        self._t = 0
        return obs, {**info, "reference_window": self._window()}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1  # the env's own step counter advances by one per step, like this one
        return obs, reward, terminated, truncated, {**info, "reference_window": self._window()}


class BatchedVecEnv(VecEnv):
    """physafe's :class:`~physafe.envs.batched.BatchedAero2Env` (float32, CPU) as an SB3
    ``VecEnv``: ``num_envs`` Aero 2 stepped as one set of tensors.

    SB3 conventions: NumPy observations (N, obs_dim) float32; on an episode end the env
    resets in the same step, ``infos[i]`` holds ``terminal_observation``,
    ``TimeLimit.truncated`` and ``episode`` ({"r", "l", "t"}, as SB3's ``Monitor`` writes
    it, so no ``VecMonitor`` is needed) and ``reset_infos[i]`` the new episode's state.
    Every info holds ``cost``, ``physical_state`` (4,) and ``reference_window``
    (window_length,) of the state it describes. One seed drives all N envs
    (``seed(s)`` then ``reset()``, as :meth:`BatchedAero2Env.reset` takes one seed).
    """

    def __init__(self, num_envs: int, task: Aero2Task | dict | None = None,
                 window_length: int | None = None, seed: int | None = None,
                 compile: bool = False, **options):
        self.batched = BatchedAero2Env(num_envs, task, seed=seed, compile=compile, **options)
        self.task = self.batched.task
        self.window_length = _check_window_length(
            self.task.preview + 1 if window_length is None else window_length, self.task)
        high = np.full(self.batched.obs_dim, np.inf, dtype=np.float32)
        self.render_mode = None  # read by VecEnv.__init__ through get_attr
        super().__init__(num_envs, gym.spaces.Box(-high, high, dtype=np.float32),
                         gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32))
        self._actions: np.ndarray | None = None
        self._length = np.zeros(num_envs, dtype=np.int64)
        self._start = time.time()

    def _states(self) -> tuple[np.ndarray, np.ndarray]:
        return (self.batched.physical_state.numpy(),
                self.batched.reference_windows(self.window_length).numpy())

    def reset(self) -> np.ndarray:
        obs = self.batched.reset(seed=self._seeds[0])
        self._reset_seeds()
        self._reset_options()
        self._length[:] = 0
        x, w = self._states()
        self.reset_infos = [{"physical_state": x[i], "reference_window": w[i]}
                            for i in range(self.num_envs)]
        return obs.numpy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(actions)")
        a = torch.as_tensor(self._actions.reshape(self.num_envs, 2), dtype=torch.float32)
        self._actions = None
        obs, reward, terminated, truncated, info = self.batched.step(a)
        done = (terminated | truncated).numpy()
        self._length += 1
        x, w = self._states()  # after the autoreset: the returned observations' states
        cost, before = info["cost"].numpy(), info["physical_state"].numpy()
        infos = []
        for i in range(self.num_envs):
            if done[i]:
                infos.append({
                    "cost": float(cost[i]), "physical_state": before[i],
                    "terminal_observation": info["final_obs"][i].numpy(),
                    "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                    "episode": {"r": float(info["episode_return"][i]),
                                "l": int(self._length[i]),
                                "t": round(time.time() - self._start, 6)}})
                self.reset_infos[i] = {"physical_state": x[i], "reference_window": w[i]}
                self._length[i] = 0
            else:
                infos.append({"cost": float(cost[i]), "physical_state": x[i],
                              "reference_window": w[i]})
        return obs.numpy(), reward.numpy().astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)

    def get_attr(self, attr_name: str, indices=None) -> list:
        """One shared value per env (all N envs are one batched object)."""
        return [getattr(self, attr_name) for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        return [getattr(self, method_name)(*method_args, **method_kwargs)
                for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._indices(indices)]


class PrivilegedStateRecorder(VecEnvWrapper):
    """Records the physical state (N, 4) and reference window (N, window_length) of the
    observations this wrapper returns, current and previous (see the module docstring).

    :meth:`privileged` maps an observation *object* returned by ``reset``/``step`` to its
    states; SB3 passes exactly that object (``_last_obs``) to ``RolloutBuffer.add``, so the
    lookup is by identity and never guesses. Put it outermost (PhysafePPO does).
    """

    def __init__(self, venv: VecEnv, window_length: int):
        super().__init__(venv)
        self.window_length = window_length
        self._current: tuple | None = None  # (obs, states, windows) of the last returned obs
        self._previous: tuple | None = None

    def _collect(self, sources) -> tuple[np.ndarray, np.ndarray]:
        try:
            x = np.stack([np.asarray(s["physical_state"], dtype=np.float32)
                          for s in sources])
            w = [np.asarray(s["reference_window"], dtype=np.float32) for s in sources]
        except KeyError as err:
            raise KeyError(f"{MISSING_WINDOW} (missing key {err})") from None
        if any(v.shape[0] < self.window_length for v in w):
            raise ValueError(f"reference_window has {min(v.shape[0] for v in w)} targets: "
                             f"the lookahead needs window_length = {self.window_length}")
        return x, np.stack([v[:self.window_length] for v in w])

    def reset(self):
        obs = self.venv.reset()
        self._previous = None
        self._current = (obs, *self._collect(self.venv.unwrapped.reset_infos))
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        resets = self.venv.unwrapped.reset_infos
        sources = [resets[i] if dones[i] else infos[i] for i in range(self.num_envs)]
        self._previous = self._current
        self._current = (obs, *self._collect(sources))
        return obs, rewards, dones, infos

    def privileged(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """(states (N, 4) float32 SI, windows (N, window_length) float32 rad) of ``obs``,
        an observation object this wrapper returned (the current or the previous one)."""
        for record in (self._previous, self._current):
            if record is not None and record[0] is obs:
                return record[1], record[2]
        raise RuntimeError("PrivilegedStateRecorder: this observation was not returned by the "
                           "last reset/step, so its physical state is unknown (did a wrapper "
                           "outside the recorder change the observations?)")


def make_aero2_vec_env(n_envs: int = 1, window_length: int | None = None,
                       vec_env: str = "dummy", seed: int | None = None,
                       task: Aero2Task | dict | None = None, compile: bool = False,
                       **options) -> VecEnv:
    """An SB3 VecEnv of the Aero 2 that reports what the lookahead reads.

    ``vec_env``: ``dummy`` (SB3 DummyVecEnv of Monitor-wrapped single envs), ``subproc``
    (SubprocVecEnv, one process per env) or ``batched`` (:class:`BatchedVecEnv`).
    window_length: targets per info window (default preview + 1; PhysafePPO needs
    horizon + preview + 1). ``task``/``options``: :class:`Aero2Task` options.
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from physafe.envs.task import make_task

    kinds = ("dummy", "subproc", "batched")
    if vec_env not in kinds:
        raise ValueError(f"vec_env = {vec_env!r}: allowed {kinds}")
    if not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs = {n_envs!r}: must be an integer >= 1")
    t = make_task(task, **options)
    length = t.preview + 1 if window_length is None else window_length
    if vec_env == "batched":
        env = BatchedVecEnv(n_envs, t, length, compile=compile)
        if seed is not None:
            env.seed(seed)
        return env
    _check_window_length(length, t)
    cls = DummyVecEnv if vec_env == "dummy" else SubprocVecEnv
    return make_vec_env(lambda: ReferenceWindowInfo(Aero2TrackingEnv(t), length),
                        n_envs=n_envs, seed=seed, vec_env_cls=cls)


__all__ = ["ReferenceWindowInfo", "BatchedVecEnv", "PrivilegedStateRecorder",
           "make_aero2_vec_env"]
