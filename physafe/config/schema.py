"""Typed configuration of a training run: sections, fields, defaults, ranges, validation.

Longer than ~500 lines on purpose: every field of every section, with its range, is
defined here once, next to the one validator that enforces it.

A run is one :class:`TrainConfig` with three sections (``task``, ``ppo``, ``safety``).
Every field's range or allowed choices live once, in its ``dataclasses.field`` metadata,
and one generic validator enforces them whenever a config is constructed, so a
:class:`TrainConfig` that exists is valid. Errors are :class:`ConfigError` and name the
full dotted key (``ppo.learning_rate``) and what is allowed.

Precedence: defaults < YAML file (may set only some keys) < ``--set key=value`` items.
The paper's three configurations ship in :data:`CONFIG_DIR` (``naive``, ``balanced``,
``overpenalised``), with the extensions ``balanced_h6`` and ``balanced_h10`` (longer
horizons) and the quick ``fast``; see :func:`builtin_config_path`.

Metadata keys understood by the validator (numbers; for tuples they apply to each item):
``min``/``max`` (inclusive), ``min_open``/``max_open`` (make that bound exclusive),
``choices`` (tuple of allowed values), ``min_len`` (strings and tuples).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from physafe.dynamics import SUBSTEPS, Aero2Params
from physafe.envs.plant import MISMATCH_LEVELS
from physafe.envs.reference import REFERENCE_KINDS
from physafe.envs.task import INITIAL_STATES, make_task

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
# named PPO settings (``preset: NAME`` in a config file, ``--preset NAME`` on the command
# line): a partial config laid under the file, so defaults < preset < file < --set.
# "sb3": SB3's PPO defaults, the paper's setup; "large_batch": physafe's earlier settings
PRESET_DIR = CONFIG_DIR / "presets"
PRESET_NAMES = ("sb3", "large_batch")


class ConfigError(ValueError):
    """An invalid configuration: unknown key, wrong type or value out of range."""


def _f(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, **meta):
    """A dataclass field with validation metadata (see the module docstring)."""
    if factory is not dataclasses.MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


class _Section:
    """Base of the config dataclasses: validates and normalises fields on construction."""

    _prefix: ClassVar[str] = ""  # dotted prefix of this section's keys in messages

    def __post_init__(self) -> None:
        hints = _type_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            key = self._prefix + f.name
            if f.metadata.get("aero2_params"):
                value = _coerce_params(key, getattr(self, f.name))
            else:
                value = _coerce(key, getattr(self, f.name), hints[f.name])
                _check_meta(key, value, f.metadata)
            object.__setattr__(self, f.name, value)
        self._check()

    def _check(self) -> None:
        """Cross-field checks of the section (after every field is valid)."""


@dataclass(frozen=True)
class TaskConfig(_Section):
    """The tracking task (see :class:`physafe.envs.task.Aero2Task`)."""

    _prefix: ClassVar[str] = "task."

    theta_max_deg: float = _f(30.0, min=0, min_open=True)  # safety limit on |pitch|, deg
    target_max_deg: float = _f(40.0, min=0)  # largest |target| the reference draws, deg
    episode_seconds: float | None = _f(None, min=0, min_open=True)  # None: 30 s / ref's own
    reference: str = _f("steps", choices=REFERENCE_KINDS)  # kind of target trajectory
    preview: int = _f(5, min=0)  # future targets r_{t+1..t+preview} in the observation
    hold_seconds: tuple[float, float] = _f((3.0, 8.0), min=0, min_open=True)  # hold min/max, s
    transition_seconds: float = _f(2.0, min=0)  # S-curve length between targets, s (0: step)
    effort_weight: float = _f(0.01, min=0)  # reward weight on mean(action**2), -
    shaping_weight: float = _f(0.0, min=0)  # reward shaping c: r -= c*ReLU(|th|/th_max - 1)
    initial_state: str = _f("rest", choices=INITIAL_STATES)  # rest, or random theta/rate
    params: dict[str, float] = _f(factory=dict, aero2_params=True)  # Aero2Params overrides
    # the simulated plant (physafe.envs.plant): a preset drawn around params, which stay
    # the model's; noise std (theta rad, theta_dot rad/s, omega0/1 rad/s), None: preset's
    mismatch: str = _f("none", choices=MISMATCH_LEVELS)  # none, mild, moderate, severe
    mismatch_seed: int = _f(0, min=0)  # which plant of the preset
    obs_noise_std: tuple[float, float, float, float] | None = _f(None, min=0)
    delay_steps: int | None = _f(None, min=0, max=10)  # actuation delay, control steps

    def _check(self) -> None:
        try:
            make_task(**to_task_kwargs(self))
        except ValueError as exc:  # ranges that depend on others, e.g. the end stop
            msg = str(exc)
            named = msg.split(" ", 1)[0] in {f.name for f in dataclasses.fields(self)}
            raise ConfigError(f"task.{msg}" if named else f"task: {msg}") from None


@dataclass(frozen=True)
class PPOConfig(_Section):
    """PPO hyper-parameters (CleanRL-style continuous-action PPO)."""

    _prefix: ClassVar[str] = "ppo."

    num_envs: int = _f(64, min=1)  # parallel environments
    num_steps: int = _f(64, min=1)  # rollout length per env per update, control steps
    learning_rate: float = _f(3e-4, min=0, min_open=True)  # Adam step size (initial)
    anneal_lr: bool = _f(True)  # decay the learning rate linearly to 0 over the run
    gamma: float = _f(0.99, min=0, max=1)  # discount factor per control step
    gae_lambda: float = _f(0.95, min=0, max=1)  # GAE lambda
    num_minibatches: int = _f(4, min=1)  # minibatches per epoch (1024 samples by default)
    update_epochs: int = _f(4, min=1)  # passes over each rollout
    clip_coef: float = _f(0.2, min=0, min_open=True)  # PPO ratio clip epsilon
    clip_vloss: bool = _f(False)  # clip the value loss as well
    ent_coef: float = _f(0.0, min=0)  # entropy bonus weight
    vf_coef: float = _f(0.5, min=0)  # value loss weight
    max_grad_norm: float = _f(0.5, min=0, min_open=True)  # global gradient-norm clip
    target_kl: float | None = _f(None, min=0, min_open=True)  # early-stop KL; None: never
    norm_adv: bool = _f(True)  # normalise advantages per minibatch
    hidden_sizes: tuple[int, ...] = _f((64, 64), min=1, min_len=1)  # MLP layer widths
    activation: str = _f("tanh", choices=("tanh", "relu"))  # MLP nonlinearity
    init_log_std: float = _f(-0.5)  # initial log std of the Gaussian policy (action units)
    normalize_obs: bool = _f(False)  # running mean/std normalisation of observations


@dataclass(frozen=True)
class SafetyConfig(_Section):
    """The physics-informed safety penalty (lambda * predicted violation over H steps)."""

    _prefix: ClassVar[str] = "safety."

    lam: float = _f(0.0, min=0)  # the paper's lambda, penalty weight (0: plain PPO)
    horizon: int = _f(3, min=1)  # H, lookahead control steps through the model
    theta_max_deg: float | None = _f(None, min=0, min_open=True)  # limit, deg; None: task's
    substeps: int | None = _f(None, min=1)  # RK4 substeps per step; None: the env's (5)
    action_mode: str = _f("sample", choices=("sample", "mean"))  # policy action in lookahead
    batch_size: int | None = _f(None, min=1)  # samples unrolled per minibatch; None: all
    # the lookahead's model: path of a params.yaml (physafe identify), read when training
    # starts (and copied into the run directory); None: the task's params
    model_params: str | None = _f(None, min_len=1)
    # "braking": add the terminal braking-feasibility term (physafe.safety.braking)
    terminal: str = _f("none", choices=("none", "braking"))
    brake_steps: int = _f(10, min=1)  # control steps of full braking after step H
    # with an actuation delay (task.delay_steps): unroll the plant's queued commands first;
    # False: as if the plant had none (a comparison, the earlier behaviour)
    through_delay: bool = _f(True)


@dataclass(frozen=True)
class AdaptiveConfig(_Section):
    """An adaptive safety weight (physafe.safety.adaptive): lambda of ``lam * L_Safety``
    stepped once per update from the lookahead's predicted violation rate."""

    _prefix: ClassVar[str] = "adaptive."

    enabled: bool = _f(False)  # step lambda once per update (else safety.lam is fixed)
    target_rate: float = _f(0.01, min=0, max=1)  # allowed predicted violation rate
    lr: float = _f(2000.0, min=0)  # lambda per unit of rate error per update
    init: float | None = _f(None, min=0)  # lambda before the first update; None: safety.lam
    lam_min: float = _f(0.0, min=0)  # lower bound of lambda
    lam_max: float = _f(1000.0, min=0)  # upper bound of lambda

    def _check(self) -> None:
        if self.lam_max < self.lam_min:
            raise ConfigError(f"adaptive.lam_max = {self.lam_max!r}: allowed range "
                              f"[adaptive.lam_min = {self.lam_min!r}, inf)")


@dataclass(frozen=True)
class LagrangianConfig(_Section):
    """PPO-Lagrangian (physafe.ppo.lagrangian): a cost critic and a multiplier lambda."""

    _prefix: ClassVar[str] = "lagrangian."

    enabled: bool = _f(False)  # train on (A_r - lambda A_c) / (1 + lambda)
    cost_limit: float = _f(5.0, min=0)  # d: allowed cost (steps beyond the limit) per episode
    ki: float = _f(0.05, min=0)  # integral gain = learning rate of lambda, per unit cost
    kp: float = _f(0.0, min=0)  # proportional gain (PID-Lagrangian; 0: classic)
    kd: float = _f(0.0, min=0)  # derivative gain (PID-Lagrangian; 0: classic)
    init: float = _f(0.0, min=0)  # lambda before the first update


@dataclass(frozen=True)
class ShieldConfig(_Section):
    """The runtime safety shield in training rollouts (:mod:`physafe.shield`)."""

    _prefix: ClassVar[str] = "shield."

    enabled: bool = _f(False)  # filter every rollout action through the shield
    margin_deg: float = _f(0.1, min=0)  # certified bound theta_max - margin, deg (< limit)
    horizon: int | None = _f(None, min=1)  # backup steps simulated; None: the default (30)
    candidates: int = _f(8, min=1)  # line-search resolution between proposal and backup
    model_params: dict[str, float] = _f(factory=dict, aero2_params=True)  # model overrides
    # an identified model (physafe identify's params.yaml): the shield certifies the set its
    # fit.json gives (3 standard errors, the estimated sensor noise) through its delay;
    # None: the nominal model with ``model_params`` overrides (exact, with the margin)
    model_file: str | None = _f(None, min_len=1)
    # certify from what: None, the measurement (the sensors' box); "ekf": the estimate of
    # an EKF on the identified model, over its steady-state error (needs model_file;
    # physafe.shield.estimate)
    estimator: str | None = _f(None, choices=("ekf",))
    # which action PPO learns from: the proposal (the shield is part of the environment;
    # default, on-policy) or the executed one with its log-probability; see train.py
    stored_action: str = _f("proposed", choices=("proposed", "executed"))

    def _check(self) -> None:
        if self.estimator is not None and self.model_file is None:
            raise ConfigError(f"shield.estimator = {self.estimator!r}: needs shield.model_file "
                              "(physafe identify's params.yaml with its fit.json: the "
                              "filter's box is built from the fit's noise and standard "
                              "errors); allowed without it: null")


@dataclass(frozen=True)
class SB3Config(_Section):
    """Stable-Baselines3 PPO (``trainer: sb3``): SB3's own defaults (the paper's setup)."""

    _prefix: ClassVar[str] = "sb3."

    vec_env: str = _f("dummy", choices=("dummy", "subproc", "batched"))  # SB3 VecEnv kind
    n_envs: int = _f(1, min=1)  # parallel environments (the paper: 1)
    n_steps: int = _f(2048, min=1)  # rollout length per env per update
    batch_size: int = _f(64, min=2)  # minibatch size
    n_epochs: int = _f(10, min=1)  # passes over each rollout
    learning_rate: float = _f(3e-4, min=0, min_open=True)  # Adam step size (constant)
    gamma: float = _f(0.99, min=0, max=1)  # discount factor
    gae_lambda: float = _f(0.95, min=0, max=1)  # GAE lambda
    clip_range: float = _f(0.2, min=0, min_open=True)  # PPO ratio clip
    normalize_advantage: bool = _f(True)  # normalise advantages per minibatch
    ent_coef: float = _f(0.0, min=0)  # entropy bonus weight
    vf_coef: float = _f(0.5, min=0)  # value loss weight
    max_grad_norm: float = _f(0.5, min=0, min_open=True)  # global gradient-norm clip
    target_kl: float | None = _f(None, min=0, min_open=True)  # early-stop KL; None: never
    net_arch: tuple[int, ...] = _f((64, 64), min=1, min_len=1)  # actor and critic widths
    activation: str = _f("tanh", choices=("tanh", "relu"))  # MLP nonlinearity
    log_std_init: float = _f(0.0)  # initial log std of the Gaussian policy


@dataclass(frozen=True)
class TrainConfig(_Section):
    """One training run."""

    _prefix: ClassVar[str] = ""

    name: str = _f("run", min_len=1)  # label of the run (used in output names)
    seed: int = _f(0, min=0)  # seed of torch, NumPy and the environments
    total_steps: int = _f(1_000_000, min=1)  # environment steps over the run (all envs)
    env: str | None = _f(None, min_len=1)  # Gymnasium id; None: physafe's batched Aero 2
    # torch device of the environment, policy, rollout buffer and lookahead: "cpu" or
    # "cuda" (refused at the start of training where CUDA is not available)
    device: str = _f("cpu", choices=("cpu", "cuda"))
    torch_threads: int = _f(1, min=1)  # torch.set_num_threads
    checkpoint_every: int = _f(10, min=1)  # updates between checkpoints
    compile: bool = _f(False)  # torch.compile the env step and the lookahead's RK4
    # each PPO minibatch step (losses, lookahead, backward, clipping, Adam) as one compiled
    # graph (physafe.ppo.fused; float32 rounding of the eager update); None: with compile
    # where supported (CPU, no braking terminal), false: the eager update
    compile_update: bool | None = _f(None)
    # one Aero 2 env (no noise, delay or shield): step it in Python floats, the policy's
    # values once per rollout (physafe.training.rollout; float64 physics, so float32
    # rounding of the tensor env's numbers); None: where it applies; false: tensor env
    scalar_rollout: bool | None = _f(None)
    init_from: str | None = _f(None, min_len=1)  # run dir whose policy.pt starts this run
    # named settings laid under the file (PRESET_DIR/<preset>.yaml); None: the defaults
    preset: str | None = _f(None, choices=PRESET_NAMES)
    task: TaskConfig = _f(factory=TaskConfig)  # the tracking task
    ppo: PPOConfig = _f(factory=PPOConfig)  # PPO hyper-parameters
    safety: SafetyConfig = _f(factory=SafetyConfig)  # the safety penalty
    lagrangian: LagrangianConfig = _f(factory=LagrangianConfig)  # PPO-Lagrangian baseline
    adaptive: AdaptiveConfig = _f(factory=AdaptiveConfig)  # adaptive safety weight
    shield: ShieldConfig = _f(factory=ShieldConfig)  # the runtime shield in rollouts
    # physafe's own PPO (section ppo) or Stable-Baselines3's PPO (section sb3, physafe.sb3)
    trainer: str = _f("physafe", choices=("physafe", "sb3"))
    sb3: SB3Config = _f(factory=SB3Config)  # SB3 PPO hyper-parameters (trainer: sb3)

    def _check(self) -> None:
        ppo = self.ppo
        ad = self.adaptive
        if ad.enabled and not ad.lam_min <= self.adaptive_init <= ad.lam_max:
            key = "safety.lam" if ad.init is None else "adaptive.init"
            raise ConfigError(f"{key} = {self.adaptive_init!r}: the adaptive weight's first "
                              f"value; allowed range [adaptive.lam_min, adaptive.lam_max] = "
                              f"[{ad.lam_min!r}, {ad.lam_max!r}]")
        if ad.enabled and self.env is not None:
            raise ConfigError("adaptive.enabled = True: the adaptive weight needs the Aero 2's "
                              f"lookahead (env = {self.env!r}); allowed: false")
        if self.trainer == "sb3":
            _check_sb3_options(self)
        elif self.batch_size < ppo.num_minibatches:
            raise ConfigError(
                f"ppo.num_minibatches = {ppo.num_minibatches}: exceeds the batch "
                f"ppo.num_envs * ppo.num_steps = {self.batch_size}; allowed range "
                f"[1, {self.batch_size}]")

    # --- derived quantities ---
    @property
    def batch_size(self) -> int:
        """Transitions per update, num_envs * num_steps (of section sb3 for trainer sb3)."""
        if self.trainer == "sb3":
            return self.sb3.n_envs * self.sb3.n_steps
        return self.ppo.num_envs * self.ppo.num_steps

    @property
    def minibatch_size(self) -> int:
        """Transitions per minibatch, batch_size // num_minibatches."""
        return self.batch_size // self.ppo.num_minibatches

    @property
    def num_updates(self) -> int:
        """PPO updates in the run, max(1, total_steps // batch_size); SB3 rounds up (its
        learn() collects rollouts until total_steps is reached)."""
        if self.trainer == "sb3":
            return max(1, -(-self.total_steps // self.batch_size))
        return max(1, self.total_steps // self.batch_size)

    @property
    def adaptive_init(self) -> float:
        """The adaptive weight's first lambda (adaptive.init, else safety.lam)."""
        return self.safety.lam if self.adaptive.init is None else self.adaptive.init

    @property
    def safety_theta_max_deg(self) -> float:
        """The limit the safety penalty uses, deg (safety's, else the task's)."""
        s = self.safety.theta_max_deg
        return self.task.theta_max_deg if s is None else s

    @property
    def safety_substeps(self) -> int:
        """RK4 substeps of the safety lookahead (safety's, else the environment's)."""
        return SUBSTEPS if self.safety.substeps is None else self.safety.substeps


def _check_sb3_options(cfg: TrainConfig) -> None:
    """What ``trainer: sb3`` does not offer is refused by name (not silently ignored)."""
    unsupported = [
        ("lagrangian.enabled", cfg.lagrangian.enabled, False),
        ("adaptive.enabled", cfg.adaptive.enabled, False),
        ("shield.enabled", cfg.shield.enabled, False),
        ("safety.terminal", cfg.safety.terminal, "none"),
        ("safety.batch_size", cfg.safety.batch_size, None),
        ("safety.model_params", cfg.safety.model_params, None),
        ("init_from", cfg.init_from, None),
        ("device", cfg.device, "cpu"),  # physafe.sb3 runs its envs and lookahead on the CPU
    ]
    for key, value, allowed in unsupported:
        if value != allowed:
            raise ConfigError(f"{key} = {value!r}: not available with trainer = 'sb3' "
                              f"(allowed: {allowed!r}); use trainer = 'physafe'")
    if cfg.env is not None and cfg.safety.lam > 0:
        raise ConfigError(f"safety.lam = {cfg.safety.lam!r}: the safety penalty needs the "
                          f"Aero 2 (env = {cfg.env!r}); allowed: 0 with a Gymnasium id")


# --------------------------------------------------------------------------- validation

_HINTS: dict[type, dict[str, Any]] = {}


def _type_hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _coerce(key: str, value: Any, tp: Any) -> Any:
    """``value`` as type ``tp`` (int -> float, list -> tuple, integral float -> int)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise ConfigError(f"{key} = None: expected {_type_name(tp)}")
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(key, value, inner)
    if value is None:
        raise ConfigError(f"{key} = None: expected {_type_name(tp)} (None is not allowed)")
    if tp is float:
        if not _is_number(value):
            raise ConfigError(f"{key} = {value!r}: expected a number (float), "
                              f"got {type(value).__name__}")
        if not math.isfinite(value):
            raise ConfigError(f"{key} = {value!r}: must be finite")
        return float(value)
    if tp is int:
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            return int(value)
        if not _is_number(value) or isinstance(value, float):
            raise ConfigError(f"{key} = {value!r}: expected an integer, "
                              f"got {type(value).__name__}")
        return int(value)
    if tp in (bool, str):
        if not isinstance(value, tp):
            raise ConfigError(f"{key} = {value!r}: expected {tp.__name__}, "
                              f"got {type(value).__name__}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r}: expected a list ({_type_name(tp)}), "
                              f"got {type(value).__name__}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                raise ConfigError(f"{key} = {list(value)!r}: expected a list of "
                                  f"{len(args)} items, got {len(value)}")
            item_types = list(args)
        return tuple(_coerce(f"{key}[{i}]", v, t)
                     for i, (v, t) in enumerate(zip(value, item_types)))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} = {value!r}: expected a mapping, "
                              f"got {type(value).__name__}")
        key_type, value_type = typing.get_args(tp)
        out = {}
        for k, v in value.items():
            if not isinstance(k, key_type):
                raise ConfigError(f"{key}: key {k!r} must be {key_type.__name__}")
            out[k] = _coerce(f"{key}.{k}", v, value_type)
        return out
    if dataclasses.is_dataclass(tp):
        if isinstance(value, Mapping):
            return _build(tp, value, f"{key}.")
        if not isinstance(value, tp):
            raise ConfigError(f"{key}: expected a mapping (or {tp.__name__}), "
                              f"got {type(value).__name__}")
        return value
    raise TypeError(f"{key}: unsupported config type {tp!r}")  # a bug in this module


def _range_text(meta: Mapping[str, Any]) -> str:
    lo, hi = meta.get("min", -math.inf), meta.get("max", math.inf)
    left = "(" if meta.get("min_open") or lo == -math.inf else "["
    right = ")" if meta.get("max_open") or hi == math.inf else "]"
    return f"{left}{lo}, {hi}{right}"


def _in_range(value: float, meta: Mapping[str, Any]) -> bool:
    lo, hi = meta.get("min", -math.inf), meta.get("max", math.inf)
    above = value > lo if meta.get("min_open") else value >= lo
    below = value < hi if meta.get("max_open") else value <= hi
    return above and below


def _check_meta(key: str, value: Any, meta: Mapping[str, Any]) -> None:
    """Enforce a field's metadata (range, choices, length) on its coerced value."""
    if value is None:
        return
    shown = list(value) if isinstance(value, tuple) else value
    if "min_len" in meta and isinstance(value, (str, tuple)) and len(value) < meta["min_len"]:
        raise ConfigError(f"{key} = {shown!r}: needs at least {meta['min_len']} "
                          f"{'character' if isinstance(value, str) else 'item'}(s)")
    if "choices" in meta and value not in meta["choices"]:
        allowed = ", ".join(repr(c) for c in meta["choices"])
        raise ConfigError(f"{key} = {value!r}: allowed choices {allowed}")
    if "min" in meta or "max" in meta:
        items = value if isinstance(value, tuple) else (value,)
        for item in items:
            if _is_number(item) and not _in_range(item, meta):
                each = "each item: " if isinstance(value, tuple) else ""
                raise ConfigError(f"{key} = {shown!r}: {each}allowed range "
                                  f"{_range_text(meta)}")


def _coerce_params(key: str, params: Any) -> dict[str, Any]:
    """Aero2Params overrides: known names, numbers (true/false for flags), valid values."""
    if not isinstance(params, Mapping):
        raise ConfigError(f"{key} = {params!r}: expected a mapping of Aero2Params fields, "
                          f"got {type(params).__name__}")
    fields = {f.name: f for f in dataclasses.fields(Aero2Params)}
    unknown = [str(k) for k in params if k not in fields]
    if unknown:
        hints = [m for u in unknown for m in difflib.get_close_matches(u, fields, n=1)]
        hint = f" (did you mean {', '.join(repr(h) for h in hints)}?)" if hints else ""
        raise ConfigError(f"{key}: unknown Aero2Params field(s) {unknown}{hint}; "
                          f"allowed: {', '.join(fields)}")
    out = {}
    for name, value in params.items():
        flag = isinstance(fields[name].default, bool)
        out[name] = _coerce(f"{key}.{name}", value, bool if flag else float)
    try:
        Aero2Params().replace(**out)
    except ValueError as exc:
        raise ConfigError(f"{key}: {exc}") from None
    return out


# --------------------------------------------------------------------------- dict <-> config


def _build(cls: type, data: Any, prefix: str) -> Any:
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        where = prefix.rstrip(".") or "config"
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in data:
        if not isinstance(k, str) or k not in fields:
            full = f"{prefix}{k}"
            close = difflib.get_close_matches(str(k), fields, n=1)
            hint = f" (did you mean '{prefix}{close[0]}'?)" if close else ""
            raise ConfigError(f"unknown config key '{full}'{hint}; allowed keys"
                              f"{' in ' + repr(prefix.rstrip('.')) if prefix else ''}: "
                              f"{', '.join(fields)}")
    hints = _type_hints(cls)
    kwargs = {}
    for k, v in data.items():
        tp = hints[k]
        kwargs[k] = _build(tp, v, f"{prefix}{k}.") if dataclasses.is_dataclass(tp) else v
    return cls(**kwargs)


def config_from_dict(d: Mapping[str, Any]) -> TrainConfig:
    """A validated :class:`TrainConfig` from nested dicts; missing keys take defaults.

    Raises :class:`ConfigError` on unknown keys, wrong types or out-of-range values.
    """
    return _build(TrainConfig, d, "")


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """Plain nested dicts/lists/scalars (YAML- and JSON-safe); inverse of config_from_dict."""
    return _plain(cfg)


def to_task_kwargs(task: TaskConfig) -> dict[str, Any]:
    """Keyword options for :func:`physafe.envs.task.make_task` (``params`` as a dict)."""
    kwargs = {f.name: getattr(task, f.name) for f in dataclasses.fields(task)}
    kwargs["params"] = dict(task.params)
    return kwargs


__all__ = ["ConfigError", "TaskConfig", "AdaptiveConfig", "PRESET_NAMES", "PRESET_DIR",
           "PPOConfig", "SafetyConfig", "LagrangianConfig",
           "ShieldConfig", "SB3Config", "TrainConfig", "config_from_dict", "config_to_dict",
           "to_task_kwargs", "CONFIG_DIR"]
