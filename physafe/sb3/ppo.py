"""SB3's PPO with the paper's physics-informed actor loss ``lam * L_Safety``.

:class:`PhysafePPO` is SB3's :class:`~stable_baselines3.PPO`, whose ``train()`` it runs
unchanged, plus three small pieces:

* the rollout buffer (:class:`SafetyRolloutBuffer`) also stores, for every sample, the
  physical state (4,) and reference window (H + preview + 1,) of the observation SB3
  stores, asked from the :class:`~physafe.sb3.envs.PrivilegedStateRecorder` by observation
  identity; its ``_get_samples`` (called by SB3's ``get`` with the permuted indices of
  each minibatch) hands the same rows of those arrays to the safety loss, so the side data
  follows SB3's permutation by construction;
* during ``train()`` the policy's ``evaluate_actions`` (which SB3 calls exactly once per
  minibatch) is wrapped: it computes ``lam * L_Safety`` with physafe's own
  :class:`~physafe.safety.SafetyLookahead` (screen included) on that minibatch and returns
  ``log_prob`` through :class:`_AddSafetyGradient`, the identity in the forward pass whose
  backward also sends gradient 1 into ``lam * L_Safety``. SB3's ``loss.backward()`` always
  reaches ``log_prob`` (through the ratio of the clipped surrogate, whichever branch the
  min takes: autograd runs every node on the path, with zero gradients too), so the
  parameters receive SB3's gradient plus exactly ``lam * dL_Safety/dtheta``, in the same
  backward pass and therefore *before* SB3's ``clip_grad_norm_``, as physafe's own
  trainer adds its auxiliary loss to the total loss before clipping
  (:func:`physafe.ppo.ppo.ppo_update`). The wrapper is removed when ``train()`` returns;
* ``safety_loss`` and ``predicted_violation_rate`` (means over the minibatches that
  measured them) go to SB3's logger as ``train/safety_loss`` and
  ``train/predicted_violation_rate``.

Why this hook: SB3's train loop is not copied or re-implemented; the safety term enters
SB3's own loss and gradient step, so SB3's clipping, learning-rate schedule, target-KL
stop, callbacks and loggers all apply unchanged. With ``lam = 0`` no gradient hook is
applied at all (the lookahead only measures, without a graph, on one minibatch per
update, with its own RNG), so training is plain SB3 PPO bit for bit
(``tests/test_sb3.py`` checks the parameters).

The lookahead reads the policy through :class:`SB3ActorView` (``get_distribution``: the
Gaussian's mean and std). The observation it builds from a predicted state must be what
the policy sees, so observation normalisation outside the env (``VecNormalize`` with
``norm_obs``) is refused, as are squashed or state-dependent-noise policies.
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import VecEnv, VecNormalize, unwrap_vec_wrapper

from physafe.envs.aero2 import Aero2TrackingEnv
from physafe.safety import SafetyLookahead
from physafe.sb3.envs import PrivilegedStateRecorder, ReferenceWindowInfo

SAFETY_SEED_OFFSET = 7919  # the lookahead's RNG seed is the run's seed + this (as physafe's)


class _AddSafetyGradient(torch.autograd.Function):
    """forward(log_prob (B,), aux ()) = log_prob; backward also hands gradient 1 to aux."""

    @staticmethod
    def forward(ctx, log_prob, aux):
        return log_prob.clone()

    @staticmethod
    def backward(ctx, grad):
        aux_grad = grad.new_ones(()) if ctx.needs_input_grad[1] else None
        return grad, aux_grad


class SB3ActorView:
    """What :class:`SafetyLookahead` and physafe's evaluation read from an SB3 policy.

    ``actor_params(obs (B, obs_dim)) -> (mean, std)`` (B, act_dim) of the Gaussian, in the
    autograd graph; ``act(obs, deterministic)`` (B, act_dim); ``parameters()``.
    """

    def __init__(self, policy: ActorCriticPolicy):
        self.policy = policy

    def actor_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.policy.get_distribution(obs).distribution
        return d.mean, d.stddev

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        return self.policy.get_distribution(obs).get_actions(deterministic=deterministic)

    def parameters(self):
        return self.policy.parameters()

    def eval(self) -> SB3ActorView:
        self.policy.set_training_mode(False)
        return self


class SafetyRolloutBuffer(RolloutBuffer):
    """SB3's RolloutBuffer plus ``physical_states`` (n_steps, n_envs, 4) and
    ``reference_windows`` (n_steps, n_envs, W), float32, aligned with ``observations``.

    :meth:`attach` names the recorder and W (before it, the buffer is SB3's own).
    After :meth:`prepare_safety`, every minibatch SB3 draws sets :attr:`minibatch` to
    ``(observations tensor, {"physical_state", "reference_window"[, "could_violate"]})``
    for the same (permuted) indices.
    """

    recorder: PrivilegedStateRecorder | None = None
    window_length: int | None = None

    def attach(self, recorder: PrivilegedStateRecorder, window_length: int) -> None:
        self.recorder, self.window_length = recorder, window_length
        self.reset()

    def reset(self) -> None:
        super().reset()
        if self.window_length is not None:
            self.physical_states = np.zeros((self.buffer_size, self.n_envs, 4), np.float32)
            self.reference_windows = np.zeros(
                (self.buffer_size, self.n_envs, self.window_length), np.float32)
        self._safety_batch: dict | None = None
        self.minibatch: tuple | None = None

    def add(self, obs, *args, **kwargs) -> None:
        if self.recorder is not None:
            x, w = self.recorder.privileged(obs)  # the states of exactly this observation
            self.physical_states[self.pos] = x
            self.reference_windows[self.pos] = w
        super().add(obs, *args, **kwargs)

    def prepare_safety(self, screen=None) -> None:
        """Flatten the side arrays as SB3 flattens ``observations`` (env-major); with
        ``screen`` (x (B, 4) -> (B,) bool) mark once per rollout the samples that could
        violate (the screen does not depend on the policy)."""
        x = self.to_torch(self.swap_and_flatten(self.physical_states))
        w = self.to_torch(self.swap_and_flatten(self.reference_windows))
        self._safety_batch = {"physical_state": x, "reference_window": w}
        if screen is not None:
            self._safety_batch["could_violate"] = screen(x)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None):
        samples = super()._get_samples(batch_inds, env)
        if self._safety_batch is not None:
            idx = torch.as_tensor(batch_inds, device=self.device)
            self.minibatch = (samples.observations,
                              {k: v[idx] for k, v in self._safety_batch.items()})
        return samples


def _check_safety_options(lam, horizon, theta_max, substeps, action_mode) -> None:
    """Clear errors before SB3 builds anything (the lookahead checks them again)."""
    for name, value in (("lam", lam), ("theta_max", theta_max)):
        if value is None and name == "theta_max":
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not np.isfinite(value):
            raise ValueError(f"{name} = {value!r}: must be a finite number")
    if lam < 0:
        raise ValueError(f"lam = {lam!r}: the safety weight lambda must be >= 0")
    if theta_max is not None and theta_max <= 0:
        raise ValueError(f"theta_max = {theta_max!r}: must be > 0 rad")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon = {horizon!r}: H must be an integer >= 1")
    if substeps is not None and (isinstance(substeps, bool) or not isinstance(substeps, int)
                                 or substeps < 1):
        raise ValueError(f"substeps = {substeps!r}: must be an integer >= 1 or None")
    if action_mode not in ("sample", "mean"):
        raise ValueError(f"action_mode = {action_mode!r}: allowed 'sample', 'mean'")


class PhysafePPO(PPO):
    """SB3 PPO whose actor loss adds ``lam * L_Safety`` (module docstring).

    env: an SB3 VecEnv whose infos carry ``physical_state`` and ``reference_window``
    (:func:`physafe.sb3.make_aero2_vec_env`), or a single
    :class:`~physafe.envs.aero2.Aero2TrackingEnv` / ``"physafe/Aero2Tracking-v0"`` (wrapped
    in :class:`ReferenceWindowInfo` here). lam >= 0: the paper's lambda; horizon: H
    (control steps); theta_max: the penalty's limit in rad (None: the task's);
    substeps, action_mode, screen, compile: as :class:`SafetyLookahead`; safety_seed: the
    lookahead's RNG (None: ``seed + 7919``, or 7919 without a seed). Every other keyword is
    SB3 PPO's, at SB3's defaults.
    """

    def __init__(self, policy, env, lam: float = 0.0, horizon: int = 3,
                 theta_max: float | None = None, substeps: int | None = None,
                 action_mode: str = "sample", screen: bool = True, compile: bool = False,
                 safety_seed: int | None = None, _init_setup_model: bool = True, **kwargs):
        _check_safety_options(lam, horizon, theta_max, substeps, action_mode)
        if kwargs.get("rollout_buffer_class") not in (None, SafetyRolloutBuffer):
            raise ValueError("rollout_buffer_class: PhysafePPO needs its SafetyRolloutBuffer "
                             f"(got {kwargs['rollout_buffer_class']!r})")
        kwargs["rollout_buffer_class"] = SafetyRolloutBuffer
        self.lam, self.horizon, self.theta_max = float(lam), horizon, theta_max
        self.substeps, self.action_mode = substeps, action_mode
        self.screen, self.compile, self.safety_seed = bool(screen), bool(compile), safety_seed
        self.safety_task = None  # the Aero2Task of the env (saved with the model)
        self.safety_rng_state: torch.Tensor | None = None  # the lookahead's RNG, for resume
        self.safety: SafetyLookahead | None = None
        if env is not None and not isinstance(env, VecEnv):
            env = self._window_env(env, horizon)
        super().__init__(policy, env, _init_setup_model=False, **kwargs)
        if _init_setup_model:
            self._setup_model()

    @staticmethod
    def _window_env(env, horizon: int):
        """A single Aero 2 env (or its id) with the reference window in its infos."""
        import gymnasium as gym

        if isinstance(env, str):
            env = gym.make(env)
        base = env.unwrapped
        if not isinstance(base, Aero2TrackingEnv):
            raise TypeError(f"env: PhysafePPO needs physafe's Aero 2 (got "
                            f"{type(base).__name__}); its lookahead is the Aero 2 model")
        wrapper = env
        while isinstance(wrapper, gym.Wrapper):
            if isinstance(wrapper, ReferenceWindowInfo):
                return env
            wrapper = wrapper.env
        return ReferenceWindowInfo(env, horizon + base.task.preview + 1)

    # --- model setup (also runs on PPO.load, after the saved attributes are restored) ---
    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.policy, ActorCriticPolicy) or not isinstance(
                self.policy.action_dist, DiagGaussianDistribution):
            raise ValueError("PhysafePPO needs an ActorCriticPolicy with a diagonal Gaussian "
                             "(use_sde = False, no squashing): the lookahead reads its mean "
                             "and std")
        if self.env is not None:
            self._attach(self.env)

    def _attach(self, env: VecEnv) -> None:
        vec_normalize = unwrap_vec_wrapper(env, VecNormalize)
        if vec_normalize is not None and vec_normalize.norm_obs:
            raise ValueError("VecNormalize(norm_obs=True): the lookahead builds observations "
                             "with physafe.envs.task.observe, which the normalised policy "
                             "input would not match; use norm_obs=False")
        if self.safety_task is None:
            self.safety_task = env.get_attr("task", [0])[0]
        task = self.safety_task
        window = self.horizon + task.preview + 1
        if self.observation_space.shape != (task.obs_dim,):
            raise ValueError(f"observation space {self.observation_space.shape}: the Aero 2 "
                             f"lookahead builds ({task.obs_dim},) observations")
        if not isinstance(env, PrivilegedStateRecorder):
            env = PrivilegedStateRecorder(env, window)
        self.env = env
        self.rollout_buffer.attach(env, window)
        seed = self.safety_seed if self.safety_seed is not None else (
            (self.seed or 0) + SAFETY_SEED_OFFSET)
        self.safety = SafetyLookahead(task, self.lam, self.horizon, self.theta_max,
                                      self.substeps, self.action_mode, seed=seed,
                                      compile=self.compile, screen=self.screen)
        if self.safety_rng_state is not None:
            self.safety.generator.set_state(self.safety_rng_state)

    def set_env(self, env, force_reset: bool = True) -> None:
        if not isinstance(env, VecEnv):
            env = self._window_env(env, self.horizon)
        super().set_env(env, force_reset)
        self._attach(self.env)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "safety"]

    # --- the update ---
    def train(self) -> None:
        if self.safety is None:
            raise RuntimeError("PhysafePPO.train(): no environment set (set_env first)")
        buffer, safety, view = self.rollout_buffer, self.safety, SB3ActorView(self.policy)
        safety.new_update()
        buffer.prepare_safety(safety.screen if self.lam > 0 and safety.use_screen else None)
        original = self.policy.evaluate_actions
        sums: dict[str, list[float]] = {}

        def evaluate_actions(obs, actions):
            values, log_prob, entropy = original(obs, actions)
            mb_obs, mb = buffer.minibatch
            if mb_obs is not obs:  # SB3 must evaluate the minibatch it drew just now
                raise RuntimeError("PhysafePPO: evaluate_actions got observations other than "
                                   "the rollout buffer's current minibatch")
            aux, stats = safety(view, mb)
            if not bool(torch.isfinite(aux)):
                raise FloatingPointError(f"non-finite safety loss {aux.item()} (lam = "
                                         f"{self.lam}): stopping before the gradient step")
            for key, value in stats.items():
                sums.setdefault(key, []).append(value)
            if self.lam > 0:
                log_prob = _AddSafetyGradient.apply(log_prob, aux)
            return values, log_prob, entropy

        self.policy.evaluate_actions = evaluate_actions
        try:
            super().train()
        finally:
            del self.policy.evaluate_actions  # back to the class's own method
            buffer.minibatch = None
        self.safety_rng_state = safety.generator.get_state()
        for key in ("safety_loss", "predicted_violation_rate"):
            if sums.get(key):
                self.logger.record(f"train/{key}", float(np.mean(sums[key])))


__all__ = ["PhysafePPO", "SafetyRolloutBuffer", "SB3ActorView"]
