"""One training run: PPO (+ the physics-informed safety loss on the Aero 2) into a directory.

Slightly over ~500 lines on purpose: the whole training loop reads top to bottom in one
function, as in CleanRL (the run-directory contract is in :mod:`physafe.training.run_dir`).

A run directory holds ``config.yaml`` (resolved), ``progress.csv``, TensorBoard events in
``tb/``, ``checkpoint.pt`` (everything needed to continue bit-for-bit: policy, optimiser,
environment state, every RNG) and, once finished, ``policy.pt``. Restarting the same
command on the same directory resumes from the last checkpoint (bit-for-bit on the Aero 2;
a Gymnasium environment cannot be saved, so it resumes from a fresh reset).

With ``shield.enabled`` every sampled action passes the runtime shield
(:class:`physafe.shield.SafetyFilter`) before it reaches the environment. Which action PPO
learns from (``shield.stored_action``):

* ``proposed`` (default): the buffer stores the sampled proposal and its log-probability;
  the executed action is shield(s, proposal). The shield is a deterministic function of the
  state and the proposal, so "environment behind the shield" is itself an MDP
  (s, a -> s' via shield(s, a)), and PPO on it is exactly on-policy: the ratio
  pi_new(a) / pi_old(a) is the ratio of the distributions that actually drew a. The reward,
  cost and next state are those of the executed action, as the MDP's transition defines
  them. The policy learns to do well *with* the shield (which also runs at deployment).
* ``executed``: the buffer stores the executed action and its log-probability under the
  rollout policy, computed for that executed action, so the policy is credited with what was
  done. Where the shield intervened the sample is off-policy (the executed action was not
  drawn from the policy), and with a saturating policy (mean beyond [-1, 1]) the score
  (a - mu) / sigma^2 of such samples is large. Measured on the ``fast`` config (issue 10's
  closing note): ``executed`` training collapsed (return -327, the policy leans on the
  shield harder each update, interventions rising to 0.47), ``proposed`` learned as well as
  unshielded training (return -48 vs -53 at 100k steps) with zero violating steps.

Where the shield passes the proposal, both store the same action bit for bit.
``progress.csv`` counts the violating steps of the whole run so far (``violating_steps``)
and the fraction of rollout actions the shield changed (``shield_intervention_rate``).
"""

from __future__ import annotations

import collections
import io
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from physafe.config import (
    ConfigError,
    TrainConfig,
    config_to_dict,
    to_task_kwargs,
)
from physafe.envs import BatchedAero2Env, make_task
from physafe.envs.device import check_device
from physafe.envs.scalar import scalar_supported
from physafe.io import (
    append_csv_row,
    atomic_torch_save,
    atomic_write_bytes,
    read_csv_rows,
)
from physafe.ppo import (
    ActorCritic,
    LagrangeMultiplier,
    NonFiniteLossError,
    PPOHyperparameters,
    RolloutBuffer,
    ppo_update,
)
from physafe.ppo.sampler import RolloutSampler
from physafe.ppo.vec import GymVectorAdapter
from physafe.safety import AdaptiveSafetyWeight, BrakingLookahead, SafetyLookahead
from physafe.safety.lookahead import delay_extras
from physafe.training.policy import build_policy
from physafe.training.rollout import collect_rollout_scalar
from physafe.training.run_dir import (
    PROGRESS_COLUMNS,
    check_run_dir,
    truncate_progress,
    write_plant_record,
)

EPISODE_WINDOW = 100  # episode statistics are means over the last this-many episodes


class TrainingDiverged(RuntimeError):
    """Raised when a loss turns NaN/inf; the last good checkpoint is left in place."""


def build_env(cfg: TrainConfig):
    """The training environment: batched Aero 2, or any Gymnasium id (``cfg.env``)."""
    if cfg.env is None:
        return BatchedAero2Env(cfg.ppo.num_envs, make_task(**to_task_kwargs(cfg.task)),
                               seed=cfg.seed, compile=cfg.compile,
                               device=training_device(cfg))
    if training_device(cfg).type != "cpu":
        raise ConfigError(f"device = {cfg.device!r}: a Gymnasium env (env = {cfg.env!r}) "
                          "runs on the CPU; allowed device 'cpu' (or env: null)")
    return GymVectorAdapter(cfg.env, cfg.ppo.num_envs)


def training_device(cfg: TrainConfig) -> torch.device:
    """``cfg.device`` as a torch device; ConfigError where CUDA is asked for but absent."""
    try:
        return check_device(cfg.device)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def build_safety(cfg: TrainConfig, env) -> SafetyLookahead | None:
    """The safety lookahead for the Aero 2 (always measured; weighted by lambda)."""
    if not isinstance(env, BatchedAero2Env):
        return None
    s = cfg.safety
    theta_max = None if s.theta_max_deg is None else math.radians(s.theta_max_deg)
    kwargs = {"seed": cfg.seed + 7919, "compile": cfg.compile, "batch_size": s.batch_size,
              "model_params": lookahead_model(cfg)}
    if s.terminal == "braking":
        return BrakingLookahead(env.task, s.lam, s.horizon, theta_max, s.substeps,
                                s.action_mode, brake_steps=s.brake_steps, **kwargs)
    return SafetyLookahead(env.task, s.lam, s.horizon, theta_max, s.substeps,
                           s.action_mode, **kwargs)


def _read_model_file(cfg: TrainConfig, what: str):
    """``what`` (``"params"`` or ``"delay"``) of the ``safety.model_params`` file, None
    without one; a file it cannot read is a :class:`ConfigError` naming the field."""
    if cfg.safety.model_params is None:
        return None
    from physafe.identification.params_io import load_delay_steps, load_params_yaml

    load = load_params_yaml if what == "params" else load_delay_steps
    try:
        return load(cfg.safety.model_params)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"safety.model_params = {cfg.safety.model_params!r}: {exc}") \
            from None


def lookahead_model(cfg: TrainConfig):
    """The lookahead's model: ``safety.model_params`` (a params.yaml), or None (task's)."""
    return _read_model_file(cfg, "params")


def lookahead_delay(cfg: TrainConfig) -> int | None:
    """The actuation delay ``safety.model_params`` records (None without a model file)."""
    return _read_model_file(cfg, "delay")


def build_multiplier(cfg: TrainConfig) -> LagrangeMultiplier | None:
    """The Lagrange multiplier of PPO-Lagrangian (None unless ``lagrangian.enabled``)."""
    lg = cfg.lagrangian
    if not lg.enabled:
        return None
    return LagrangeMultiplier(lg.cost_limit, lg.ki, lg.kp, lg.kd, lg.init)


def build_adaptive(cfg: TrainConfig) -> AdaptiveSafetyWeight | None:
    """The adaptive safety weight (None unless ``adaptive.enabled``)."""
    ad = cfg.adaptive
    if not ad.enabled:
        return None
    return AdaptiveSafetyWeight(ad.target_rate, ad.lr, cfg.adaptive_init, ad.lam_min,
                                ad.lam_max)


def build_shield(cfg: TrainConfig, env):
    """The runtime shield of the rollouts (``shield.enabled``), else None."""
    sh = cfg.shield
    if not sh.enabled:
        return None
    if not isinstance(env, BatchedAero2Env):
        raise ConfigError("shield.enabled = true: the shield needs physafe's Aero 2 "
                          f"environment (env = {cfg.env!r})")
    from physafe.shield import SafetyFilter

    if sh.model_file is not None:
        if sh.model_params:
            raise ConfigError(f"shield.model_params = {dict(sh.model_params)!r}: give either "
                              "overrides of the nominal model or shield.model_file, not both")
        try:
            shield = SafetyFilter.from_identified(
                sh.model_file, theta_max_deg=cfg.task.theta_max_deg, margin_deg=sh.margin_deg,
                horizon=sh.horizon, candidates=sh.candidates, dt=env.task.dt,
                substeps=env.task.substeps, estimator=sh.estimator)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"shield.model_file = {sh.model_file!r}: {exc}") from None
        plant_delay = env.plant.delay_steps
        if shield.delay_steps and shield.delay_steps != plant_delay:
            # the rollout hands the shield the env's queued commands (collect_rollout)
            raise ConfigError(f"shield.model_file = {sh.model_file!r}: its model has an "
                              f"actuation delay of {shield.delay_steps} steps, the training "
                              f"plant one of {plant_delay}: they must agree")
        return shield
    try:
        return SafetyFilter(cfg.task.theta_max_deg, sh.margin_deg, sh.horizon, sh.candidates,
                            dict(sh.model_params), env.task.dt, env.task.substeps)
    except ValueError as exc:
        raise ConfigError(f"shield.{exc}") from None


def shield_estimator(shield, num_envs: int):
    """The EKF a shield built with ``shield.estimator = "ekf"`` certifies from, over the
    run's ``num_envs`` envs (:class:`~physafe.shield.estimate.StateEstimator`), else None."""
    from physafe.shield.estimate import estimator_for

    estimator = estimator_for(shield)
    if estimator is not None:
        estimator.reset(num_envs)
    return estimator


def build_update(cfg: TrainConfig, safety, multiplier):
    """The update of a run: ``fn(policy, optimizer, batch, generator, cost_multiplier)``,
    the compiled fused step (``compile_update``, :mod:`physafe.ppo.fused`) or
    :func:`ppo_update`."""
    hp = _hyperparameters(cfg)
    fused_ok = safety is None or safety.fused_supported
    use = cfg.compile_update
    if use is None:  # follow compile where the fused step covers the run
        use = cfg.compile and fused_ok and training_device(cfg).type == "cpu"
    elif use and not fused_ok:
        raise ConfigError(f"compile_update = true: not available with safety.terminal = "
                          f"{cfg.safety.terminal!r}; allowed: false or null")
    if use:
        from physafe.ppo.fused import FusedUpdate

        return FusedUpdate(hp, safety, cost_critic=multiplier is not None)
    return lambda policy, optimizer, batch, generator, cm: ppo_update(
        policy, optimizer, batch, hp, generator, safety, cm)


def use_scalar_rollout(cfg: TrainConfig, env, shield) -> bool:
    """Whether the rollouts run :func:`~physafe.training.rollout.collect_rollout_scalar`
    (``scalar_rollout``; None: wherever it applies: one Aero 2 env without observation
    noise or delay, a shield without delay or EKF or none, on the CPU)."""
    applies = (scalar_supported(env) and training_device(cfg).type == "cpu"
               and (shield is None or not (getattr(shield, "delay_steps", 0)
                                           or getattr(shield, "estimate", None))))
    if cfg.scalar_rollout is None:
        return applies
    if cfg.scalar_rollout and not applies:
        raise ConfigError("scalar_rollout = true: needs physafe's Aero 2 env with "
                          f"ppo.num_envs = 1 (got {cfg.ppo.num_envs}), a plant without "
                          "observation noise or delay, no delayed or EKF shield and device "
                          "'cpu'; allowed: false or null")
    return cfg.scalar_rollout


def _hyperparameters(cfg: TrainConfig) -> PPOHyperparameters:
    p = cfg.ppo
    return PPOHyperparameters(p.num_minibatches, p.update_epochs, p.clip_coef, p.clip_vloss,
                              p.ent_coef, p.vf_coef, p.max_grad_norm, p.target_kl,
                              p.norm_adv)


ppo_hyperparameters = _hyperparameters  # public: physafe.rig.online runs the same update


def collect_rollout(env, policy: ActorCritic, buffer: RolloutBuffer, obs: torch.Tensor,
                    start: torch.Tensor, gamma: float, window_length: int | None = None,
                    returns: list | None = None, costs: list | None = None,
                    shield=None, shield_counts: dict | None = None,
                    store_executed: bool = True, estimator=None):
    """Fill ``buffer`` with ``buffer.num_steps`` steps of ``env`` under ``policy`` (sampled).

    obs: (N, obs_dim) current observations; start: (N,) 1 where obs begins an episode.
    With ``window_length`` it also stores the privileged ``physical_state`` (N, 4) and the
    ``reference_window`` (N, window_length) of each sample for the safety lookahead, and
    its ``pending_commands`` (N, k, 2) where the buffer has that field (a delayed plant).
    Finished episodes' return and cost are appended to ``returns`` / ``costs``.
    With a ``shield`` (:class:`physafe.shield.SafetyFilter`) the environment gets the
    filtered action; the buffer stores it and its log-probability if ``store_executed``,
    else the proposal and its log-probability (module docstring);
    ``shield_counts["interventions"]`` counts the changed actions. A shield built with
    ``estimator="ekf"`` certifies from ``estimator``'s estimate
    (:class:`~physafe.shield.estimate.StateEstimator` over the N envs, carried across
    rollouts), folding in each step's measurement and the command executed.
    Returns the observations and episode-start flags to continue from.
    The policy acts through :class:`~physafe.ppo.sampler.RolloutSampler` (the same numbers
    as ``policy.distribution`` / ``policy.value``, cheaper); ``env.step`` must return
    tensors that it does not modify later (as the batched env and the Gymnasium adapter do),
    and an ``info["physical_state"]``, where it has one, that is ``env.physical_state``
    after the step unless an episode ended in it (as :class:`BatchedAero2Env` documents).
    """
    sampler = RolloutSampler(policy, buffer.num_envs)
    with_costs = buffer.cost_values is not None  # PPO-Lagrangian
    if with_costs:
        buffer.cost_bootstrap.zero_()  # nonzero only at truncations (set below)
    # per-step tensors, written into the buffer at the end (one stack per field); env.step
    # hands out fresh tensors, so keeping references is the same as copying at once
    fields = collections.defaultdict(list)
    means, dones = [], []  # log-probabilities and start flags: computed at the end
    state = None  # the physical state before the step, when the last step reset nothing
    with torch.no_grad():
        for t in range(buffer.num_steps):
            fields["obs"].append(obs)
            if window_length is not None or shield is not None:
                state = env.physical_state if state is None else state
            if window_length is not None:
                fields["physical_state"].append(state)
                fields["reference_window"].append(env.reference_windows(window_length))
                if "pending_commands" in buffer.extras:  # the lookahead through a delay
                    fields["pending_commands"].append(env.pending_commands)
            z = sampler.normalize(obs)
            mean = sampler.mean(z)
            action = executed = sampler.sample(mean)
            if shield is not None:
                # the shield certifies from what the sensors report (issue 20), as on a rig
                seen = env.measured_state if getattr(getattr(env, "plant", None), "noisy",
                                                     False) else state
                if estimator is not None:
                    seen = estimator.update(seen.cpu().numpy().astype(np.float64))
                # with a delay: the commands already queued, as the rig loop hands them
                pending = env.pending_commands.cpu().numpy() if shield.delay_steps else None
                executed, changed, _ = shield.filter_batch(seen, action, pending)
                shield_counts["interventions"] += int(changed.sum())
                if estimator is not None:
                    estimator.sent(executed.cpu().numpy())
                if store_executed:
                    action = executed
            means.append(mean)
            fields["actions"].append(action)
            fields["values"].append(sampler.value(z))
            if with_costs:
                fields["cost_values"].append(sampler.cost_value(z))
            obs, reward, terminated, truncated, info = env.step(executed)
            done = terminated | truncated
            if estimator is not None:  # a new episode's first measurement starts its row
                estimator.reset_rows(done.cpu().numpy())
            # the state after the step is the next one's unless an episode ended (reset)
            state = info.get("physical_state")
            if bool(done.any()):  # bootstrap (below) is a subset of done
                state = None
                bootstrap = truncated & ~terminated
                if bool(bootstrap.any()):
                    # a time limit is not a terminal state: bootstrap from the final obs
                    final_z = sampler.normalize(info["final_obs"])
                    final_value = sampler.value(final_z)
                    if with_costs:
                        buffer.cost_bootstrap[t] = (gamma * sampler.cost_value(final_z)
                                                    * bootstrap.to(reward.dtype))
                    reward = reward + gamma * final_value * bootstrap.to(reward.dtype)
                if returns is not None:
                    returns.extend(info["episode_return"][done].tolist())
                if costs is not None:
                    costs.extend(info["episode_cost"][done].tolist())
            fields["rewards"].append(reward)
            fields["costs"].append(info["cost"])
            dones.append(done)
        for name, values in fields.items():
            target = buffer.extras[name] if name in buffer.extras else getattr(buffer, name)
            target.copy_(torch.stack(values))  # copy_: casts as the per-step writes did
        buffer.logprobs.copy_(sampler.log_prob(torch.stack(fields["actions"]), torch.stack(means)))
        dones = torch.stack(dones).to(torch.float32)
        buffer.starts[0] = start
        buffer.starts[1:] = dones[:-1]
    return obs, dones[-1].clone()  # not a view of the whole (T, N) tensor


UpdateCallback = Callable[[dict, ActorCritic], "bool | None"]


def train_physafe(cfg: TrainConfig, out_dir: str | Path, *, progress: bool = True,
          max_updates: int | None = None, callback: UpdateCallback | None = None) -> dict:
    """Train (or resume) the run of ``cfg`` in ``out_dir``; returns the last progress row.

    ``max_updates`` stops after that many updates in this call (the run stays resumable).
    ``callback(row, policy)`` runs after every update with that update's progress row;
    returning True stops the run there (a checkpoint is written first, so it can resume).
    The global torch RNG is restored after it, so a callback does not change the run.
    Its time is not counted in ``rollout_seconds``/``update_seconds``/``sps``.
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    device = training_device(cfg)  # refused before anything is written
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    check_run_dir(cfg, out)
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    env = build_env(cfg)
    if isinstance(env, BatchedAero2Env):  # the exact plant (and model) this run meets
        write_plant_record(out, env.plant, lookahead_model(cfg))
    policy = build_policy(cfg, env.obs_dim, 2 if isinstance(env, BatchedAero2Env)
                          else env.act_dim)
    policy.to(device)
    if cfg.init_from is not None:  # a checkpoint below overrides it when resuming
        init_policy_from(policy, cfg.init_from)
    # foreach: one multi-tensor op per Adam stage instead of ~10 ops per parameter (CPU
    # default); the same floats bit for bit (checked in tests/test_train.py), 0.3 -> 0.2 ms
    # per minibatch step. fused=True is faster still but rounds differently.
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.ppo.learning_rate, eps=1e-5,
                                 foreach=True)
    safety = build_safety(cfg, env)
    multiplier = build_multiplier(cfg)
    adaptive = build_adaptive(cfg) if safety is not None else None
    shield = build_shield(cfg, env)
    estimator = shield_estimator(shield, cfg.ppo.num_envs)
    counts = {"interventions": 0, "violating_steps": 0}
    update_fn = build_update(cfg, safety, multiplier)
    scalar = use_scalar_rollout(cfg, env, shield)
    shuffle = torch.Generator().manual_seed(cfg.seed + 104729)
    p = cfg.ppo
    batch_size, num_updates = cfg.batch_size, cfg.num_updates
    extras = {} if safety is None else {"physical_state": (4,),
                                        "reference_window": (safety.window_length,),
                                        **delay_extras(safety, env, lookahead_delay(cfg),
                                                       cfg.safety.through_delay)}
    buffer = RolloutBuffer(p.num_steps, p.num_envs, env.obs_dim, policy.log_std.numel(),
                           extras, cost_critic=multiplier is not None, device=device)

    ckpt_path, progress_path = out / "checkpoint.pt", out / "progress.csv"
    update, global_step = 0, 0
    returns = collections.deque(maxlen=EPISODE_WINDOW)
    costs = collections.deque(maxlen=EPISODE_WINDOW)
    obs = env.reset(seed=cfg.seed)
    start = torch.ones(p.num_envs, device=device)
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=False)
        policy.load_state_dict(ck["policy"])
        optimizer.load_state_dict(ck["optimizer"])
        for group in optimizer.param_groups:  # older checkpoints saved foreach=None
            group["foreach"] = True
        torch.set_rng_state(ck["torch_rng"])
        shuffle.set_state(ck["shuffle_rng"])
        if safety is not None:
            safety.generator.set_state(ck["safety_rng"])
        if multiplier is not None:
            multiplier.load_state_dict(ck["multiplier"])
        if adaptive is not None:
            adaptive.load_state_dict(ck["adaptive"])
        if isinstance(env, BatchedAero2Env):
            env.load_state_dict(ck["env"])
            obs, start = ck["obs"].to(device), ck["start"].to(device)
        if estimator is not None:  # the filter's rows continue with the env's episodes
            estimator.load_state_dict(ck["shield_estimator"])
        # a Gymnasium env cannot be restored: it continues from its fresh reset (new
        # episodes), so the saved observation would not match it
        update, global_step = ck["update"], ck["global_step"]
        returns.extend(ck["returns"])
        costs.extend(ck["costs"])
        truncate_progress(progress_path, update)
        if "violating_steps" in ck:
            counts["violating_steps"] = ck["violating_steps"]
        else:  # saved before the counter existed: the logged rollout cost rates give it
            counts["violating_steps"] = sum(round(r["cost_rate"] * batch_size)
                                            for r in read_csv_rows(progress_path))
    else:  # a fresh start: rows of a run killed before its first checkpoint are stale
        truncate_progress(progress_path, 0)

    def save_checkpoint() -> None:
        atomic_torch_save({
            "policy": policy.state_dict(), "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(), "shuffle_rng": shuffle.get_state(),
            "safety_rng": None if safety is None else safety.generator.get_state(),
            "env": env.state_dict() if isinstance(env, BatchedAero2Env) else None,
            "obs": obs, "start": start, "update": update, "global_step": global_step,
            "returns": list(returns), "costs": list(costs),
            "multiplier": None if multiplier is None else multiplier.state_dict(),
            "violating_steps": counts["violating_steps"],
            "adaptive": None if adaptive is None else adaptive.state_dict(),
            "shield_estimator": None if estimator is None else estimator.state_dict(),
        }, ckpt_path)

    writer = SummaryWriter(str(out / "tb"), purge_step=global_step)  # hides stale events
    bar = tqdm(total=num_updates * batch_size, initial=global_step, unit="step",
               disable=not progress, dynamic_ncols=True, desc=out.name, smoothing=0.1)
    row: dict = {}
    calls = 0
    try:
        while update < num_updates and (max_updates is None or calls < max_updates):
            lr = p.learning_rate * (1.0 - update / num_updates if p.anneal_lr else 1.0)
            for group in optimizer.param_groups:
                group["lr"] = lr
            t0 = time.perf_counter()
            counts["interventions"] = 0
            ended_costs: list[float] = []  # costs of the episodes that end in this rollout
            window_length = None if safety is None else safety.window_length
            if scalar:
                obs, start = collect_rollout_scalar(
                    env, policy, buffer, obs, start, p.gamma, window_length, returns,
                    ended_costs, shield, counts, cfg.shield.stored_action == "executed")
            else:
                obs, start = collect_rollout(
                    env, policy, buffer, obs, start, p.gamma, window_length, returns,
                    ended_costs, shield, counts, cfg.shield.stored_action == "executed",
                    estimator)
            costs.extend(ended_costs)
            counts["violating_steps"] += int((buffer.costs > 0).sum())
            with torch.no_grad():
                last_value = policy.value(obs)
            advantages, value_targets = buffer.compute_advantages(
                last_value, start, p.gamma, p.gae_lambda)
            cost_fields = ()
            if multiplier is not None:
                if ended_costs:  # the dual step needs measured episodes
                    multiplier.update(float(np.mean(ended_costs)))
                with torch.no_grad():
                    last_cost_value = policy.cost_value(obs)
                cost_fields = buffer.compute_cost_advantages(last_cost_value, start, p.gamma,
                                                             p.gae_lambda)
            t1 = time.perf_counter()
            batch = buffer.flatten(advantages, value_targets, *cost_fields)
            if safety is not None:
                if adaptive is not None:  # this update's weight (the lookahead reads it)
                    safety.lam = adaptive.value
                safety.new_update()
                if safety.lam > 0:  # once per rollout (it does not depend on the policy);
                    # at lam = 0 the one measured minibatch screens itself, which is cheaper
                    batch.update(safety.rollout_keys(batch))
            try:
                stats = update_fn(policy, optimizer, batch, shuffle,
                                  None if multiplier is None else multiplier.value)
            except NonFiniteLossError as err:
                raise TrainingDiverged(f"update {update + 1}: {err}") from err
            lam_used = float("nan") if safety is None else safety.lam
            if adaptive is not None:  # the next update's weight, from this one's prediction
                adaptive.update(stats.get("predicted_violation_rate", float("nan")))
            bad = [name for name, value in policy.state_dict().items()
                   if not bool(torch.isfinite(value).all())]
            if bad:  # never checkpoint (or roll out) a policy holding NaN/inf
                raise TrainingDiverged(f"update {update + 1}: non-finite policy parameters "
                                       f"{bad}: stopping; the last good checkpoint is kept")
            policy.obs_norm.update(buffer.obs)
            t2 = time.perf_counter()
            update += 1
            calls += 1
            global_step += batch_size
            row = {
                "update": update, "global_step": global_step,
                "episode_return_mean": float(np.mean(returns)) if returns else float("nan"),
                "episode_cost_mean": float(np.mean(costs)) if costs else float("nan"),
                "cost_rate": buffer.costs.mean().item(),
                "safety_loss": stats.get("safety_loss", float("nan")),
                "predicted_violation_rate": stats.get("predicted_violation_rate",
                                                      float("nan")),
                "learning_rate": lr, "rollout_seconds": t1 - t0, "update_seconds": t2 - t1,
                "sps": batch_size / (t2 - t0),
                "lagrange_multiplier": float("nan") if multiplier is None
                else multiplier.value,
                "cost_value_loss": stats.get("cost_value_loss", float("nan")),
                "violating_steps": counts["violating_steps"],
                "shield_intervention_rate": counts["interventions"] / batch_size
                if shield is not None else float("nan"),
                "safety_lambda": lam_used,
            }
            for key in ("policy_gradient_loss", "value_loss", "entropy", "approx_kl",
                        "clip_fraction", "explained_variance"):
                row[key] = stats[key]
            row = {k: row[k] for k in PROGRESS_COLUMNS}
            append_csv_row(progress_path, row, extend_header=True)  # resume older runs
            for key, value in row.items():
                if key not in ("update", "global_step"):
                    writer.add_scalar(key, value, global_step)
            stop = False
            if callback is not None:
                rng = torch.get_rng_state()  # whatever the callback draws, training
                stop = bool(callback(dict(row), policy))  # continues as without it
                torch.set_rng_state(rng)
            if update % cfg.checkpoint_every == 0 or update == num_updates or stop:
                save_checkpoint()
            bar.update(batch_size)
            bar.set_postfix(ret=f"{row['episode_return_mean']:.1f}",
                            cost=f"{row['cost_rate']:.3f}", refresh=False)
            if stop:
                break
    finally:
        bar.close()
        writer.close()
    if update >= num_updates:
        save_policy(policy, cfg, env.obs_dim, out / "policy.pt")
    if not row and progress_path.exists():  # nothing left to do: report the last row
        rows = read_csv_rows(progress_path)
        row = rows[-1] if rows else {}
    return row


def init_policy_from(policy: ActorCritic, run_dir: str | Path) -> None:
    """Load the final policy of ``run_dir`` (weights, log-std, observation statistics)."""
    path = Path(run_dir) / "policy.pt"
    if not path.exists():
        raise ConfigError(f"init_from = {str(run_dir)!r}: no policy.pt there (a finished "
                          "run directory is needed)")
    saved = torch.load(path, weights_only=False)
    try:
        policy.load_state_dict(saved["state_dict"])
    except RuntimeError as exc:
        raise ConfigError(f"init_from = {str(run_dir)!r}: its policy does not fit this "
                          f"config's network (ppo.hidden_sizes, task.preview): "
                          f"{str(exc).splitlines()[0]}") from None


def save_policy(policy: ActorCritic, cfg: TrainConfig, obs_dim: int, path: Path) -> None:
    """The trained policy alone (weights, normalisation statistics, architecture)."""
    buf = io.BytesIO()
    # CPU copies: a policy trained on a GPU loads (and evaluates) anywhere
    state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    torch.save({"state_dict": state, "obs_dim": obs_dim,
                "act_dim": policy.log_std.numel(), "config": config_to_dict(cfg)}, buf)
    atomic_write_bytes(path, buf.getvalue())


class PhysafeTrainer:
    """physafe's own PPO behind :class:`physafe.training.api.Trainer`."""

    name = "physafe"

    def train(self, cfg: TrainConfig, out_dir: str | Path, *, progress: bool = True,
              max_updates: int | None = None, callback: UpdateCallback | None = None) -> dict:
        return train_physafe(cfg, out_dir, progress=progress, max_updates=max_updates,
                             callback=callback)

    def load_policy(self, run_dir: str | Path, deterministic: bool = True):
        from physafe.training.policy import load_physafe_policy

        return load_physafe_policy(run_dir, deterministic)


PHYSAFE_TRAINER = PhysafeTrainer()
