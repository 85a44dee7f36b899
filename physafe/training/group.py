"""Several seeds of one configuration trained in one process: a seed group.

At the paper's settings (one environment, minibatches of 64) a run spends its time on the
fixed cost of small tensor operations, not on arithmetic: one seed's minibatch step costs
about what ten seeds' cost when their tensors are stacked. :func:`train_group` trains S
seeds of one configuration in lockstep:

* the policies' parameters and Adam moments are stacked, (S, P); each minibatch step is one
  compiled function of them (:class:`GroupUpdate`), the per-seed loss terms of
  :func:`~physafe.ppo.ppo.ppo_losses` (its reductions run over the sample dimension) plus
  the lookahead's ``lambda * L_Safety`` of each seed
  (:meth:`~physafe.safety.SafetyLookahead.fused_group_loss_function`), summed over the
  seeds (their parameters are disjoint, so each seed's gradient is its own loss's), then
  gradient clipping per seed and Adam (elementwise, so the stacked moments are the
  per-seed ones);
* one :class:`~physafe.envs.BatchedAero2Env` of S environments, environment s is seed s's
  one environment; the policies act with their own parameters through batched matrix
  products (:class:`StackedPolicy`), inside the environment's compiled step
  (:meth:`~physafe.envs.BatchedAero2Env.step_policy`: one call per control step).

What stays each seed's own: its initial network (``torch.manual_seed(seed)``, as a single
run builds it), its observation normalisation, its episodes, progress, TensorBoard events
and final ``policy.pt`` in its own run directory (the run-directory contract of
:mod:`physafe.training.run_dir`, so evaluation and reports read it like any run).
What the group shares: the random streams (action noise, environment resets, minibatch
order, lookahead noise), seeded from the group's seeds. A seed trained in a group is
therefore not the same run as that seed trained alone (the draws differ, and a batched
product rounds differently); it is reproducible given the same configuration and the same
list of seeds, which ``group.json`` in every run directory records. Statistically the
seeds are as independent as separate runs: no seed reads another's data or parameters.

The group checkpoints as one file (``checkpoint.pt`` in the group directory, written
atomically), so an interrupted group resumes together, bit for bit, and a progress row is
never ahead of the checkpoint it resumes from.

A mixed group holds configurations that differ only in ``name`` and ``safety.lam``
(:func:`mixable_key`; the paper's naive, balanced and over-penalised, or a lambda grid):
lambda is already an input of the step per member, so they share the process, the env
and the graph. The lookahead is unrolled in the graph for the members whose lambda is
positive (sliced when they are contiguous, as the planner lists them; gathered by index
otherwise); the others' predicted violations are measured once per
update without a graph, as a naive run's are. Its members are (label, seed) pairs, its
streams seeded from the seeds and the labels (``group.json`` records both). Unrolling
only the penalised members gives every member the step it gets with all unrolled and the
naive lambda at 0 (tested): mixing changes the draws, not the arithmetic.

Supported: physafe's Aero 2 env with ``ppo.num_envs = 1`` on the CPU; plain PPO with or
without the lookahead (every sample unrolled; ``safety.terminal`` none or braking,
:meth:`~physafe.safety.braking.BrakingLookahead.fused_group_loss_function`), a fixed or an
adaptive lambda (one :class:`~physafe.safety.AdaptiveSafetyWeight` per seed, lambda a
(S,) input of the step), PPO-Lagrangian (one multiplier and cost critic per seed).
A runtime shield (``shield.enabled``) filters every seed's actions as in a single run.
Refused by name (:func:`group_unsupported`): lookahead subsampling,
``target_kl``, ``init_from``, Gymnasium ids, SB3.
"""

from __future__ import annotations

import collections
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from physafe.config import ConfigError, TrainConfig, to_task_kwargs
from physafe.envs import BatchedAero2Env, make_task
from physafe.io import append_csv_row, atomic_torch_save, atomic_write_json
from physafe.ppo import RolloutBuffer
from physafe.ppo.fused import FunctionalPolicy, FusedUpdate
from physafe.ppo.policy import ActorCritic
from physafe.ppo.ppo import STAT_KEYS, NonFiniteLossError, explained_variance, ppo_losses
from physafe.safety.lookahead import delay_extras
from physafe.training.policy import build_policy
from physafe.training.run_dir import (
    PROGRESS_COLUMNS,
    check_run_dir,
    truncate_progress,
    write_plant_record,
)

GROUP_FILE = "group.json"  # in every run directory of a group: its seeds and directory
EPISODE_WINDOW = 100  # as physafe.training.trainer


def group_unsupported(cfg: TrainConfig) -> str | None:
    """Why ``cfg`` cannot train in a seed group (a sentence naming the field), or None."""
    checks = (
        (cfg.trainer != "physafe", f"trainer = {cfg.trainer!r} (allowed: 'physafe')"),
        (cfg.env is not None, f"env = {cfg.env!r} (allowed: null, physafe's Aero 2)"),
        (cfg.device != "cpu", f"device = {cfg.device!r} (allowed: 'cpu')"),
        (cfg.ppo.num_envs != 1, f"ppo.num_envs = {cfg.ppo.num_envs} (allowed: 1)"),
        (cfg.ppo.target_kl is not None,
         f"ppo.target_kl = {cfg.ppo.target_kl} (allowed: null; early stopping would end "
         "the seeds' updates at different steps)"),
        (cfg.safety.batch_size is not None,
         f"safety.batch_size = {cfg.safety.batch_size} (allowed: null)"),
        (cfg.init_from is not None, f"init_from = {cfg.init_from!r} (allowed: null)"),
        (cfg.compile_update is False, "compile_update = false (allowed: null or true)"),
    )
    for bad, why in checks:
        if bad:
            return f"a seed group cannot train {why}"
    return None


def _check_seeds(seeds: Sequence[int], labels: Sequence[str] | None = None) -> list[int]:
    seeds = list(seeds)
    if not seeds or any(not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in seeds):
        raise ConfigError(f"seeds = {seeds!r}: a seed group needs one or more integers >= 0")
    labels = [""] * len(seeds) if labels is None else list(labels)
    if len(labels) != len(seeds):
        raise ConfigError(f"labels: {len(labels)} given for {len(seeds)} seeds")
    if len(set(zip(labels, seeds))) != len(seeds):
        raise ConfigError(f"seeds = {seeds!r}: each seed at most once per configuration")
    return seeds


def mixable_key(cfg: TrainConfig) -> TrainConfig:
    """What the members of one seed group must share: ``cfg`` with its name, seed and
    lambda blanked (lambda is an input of the group's minibatch step, per member)."""
    import dataclasses

    return dataclasses.replace(cfg, name="-", seed=0,
                               safety=dataclasses.replace(cfg.safety, lam=0.0))


def mixable_difference(a: TrainConfig, b: TrainConfig) -> str:
    """The first fields (dotted) in which ``a`` and ``b`` differ beyond name, seed, lambda."""
    import dataclasses

    def flat(x, prefix=""):
        out = {}
        for f in dataclasses.fields(x):
            value = getattr(x, f.name)
            if dataclasses.is_dataclass(value):
                out.update(flat(value, f"{prefix}{f.name}."))
            else:
                out[prefix + f.name] = value
        return out

    fa, fb = flat(mixable_key(a)), flat(mixable_key(b))
    diff = [f"{k}: {fa[k]!r} vs {fb[k]!r}" for k in fa if fa[k] != fb[k]]
    return "; ".join(diff[:3]) or "none"


def describe_members(seeds: Sequence[int], labels: Sequence[str] | None) -> str:
    """A group's members as text: ``[0, 1]``, or ``[naive:0, balanced:0]`` with labels."""
    if labels is None:
        return str(list(seeds))
    return "[" + ", ".join(f"{label}:{seed}" for label, seed in zip(labels, seeds)) + "]"


# ----------------------------------------------------------------------------- policies

def _run_stacked(layout: tuple, params: list, x: torch.Tensor) -> torch.Tensor:
    """:func:`physafe.ppo.fused._run_mlp` for S stacked MLPs: x (S, M, in) -> (S, M, out);
    weight (S, out, in), bias (S, out)."""
    for layer in layout:
        if layer[0] == "linear":
            x = torch.baddbmm(params[layer[2]].unsqueeze(1), x,
                              params[layer[1]].transpose(1, 2))
        else:
            x = torch.tanh(x) if layer[1] == "Tanh" else torch.relu(x)
    return x


class StackedPolicy(FunctionalPolicy):
    """:class:`~physafe.ppo.policy.ActorCritic`'s methods on S seeds' parameters stacked
    along a leading dimension: obs (S, M, obs_dim) -> mean (S, M, act_dim), std
    (S, 1, act_dim), values (S, M). ``params``: (S, *shape) per parameter of the layout
    (:meth:`FusedUpdate.layout`); ``norm``: ``(mean, std)`` (S, obs_dim) or None."""

    _run_mlp = staticmethod(_run_stacked)

    @staticmethod
    def _lift(t: torch.Tensor) -> torch.Tensor:
        """(S, d) -> (S, 1, d): each seed's vector broadcast over its M rows."""
        return t.unsqueeze(1)


class _Subset:
    """K of a group's S members (``members``, increasing positions): their rows of (S, ...)
    tensors, by slicing where they are contiguous (its backward a copy into zeros), by
    ``index_select`` otherwise (its backward a scatter-add, slower on the CPU)."""

    def __init__(self, members: Sequence[int], size: int):
        self.members, self.size, self.count = list(members), size, len(members)
        first = self.members[0]
        contiguous = self.members == list(range(first, first + self.count))
        self.span = (first, first + self.count) if contiguous else None
        self.index = torch.tensor(self.members)

    def take(self, t: torch.Tensor) -> torch.Tensor:
        """(S, ...) -> (K, ...): the members' rows (differentiable)."""
        if self.span is not None:
            return t[self.span[0]:self.span[1]]
        return t.index_select(0, self.index)

    def spread(self, values: torch.Tensor, fill: float) -> torch.Tensor:
        """(K,) values of the members -> (S,), ``fill`` for the other members."""
        if self.span is not None:
            a, b = self.span
            return torch.cat([torch.full((a,), fill, dtype=values.dtype), values,
                              torch.full((self.size - b,), fill, dtype=values.dtype)])
        return torch.full((self.size,), fill, dtype=values.dtype).index_copy(0, self.index,
                                                                               values)


def _members(layout: dict, params: list, norm, subset: _Subset) -> StackedPolicy:
    """The :class:`StackedPolicy` of the members ``subset`` of a group's stacked parameters
    (differentiable: each member's gradient flows to its own rows)."""
    sub_norm = None if norm is None else (subset.take(norm[0]), subset.take(norm[1]))
    return StackedPolicy(layout, [subset.take(p) for p in params], sub_norm)


class _FlatRows:
    """A :class:`StackedPolicy` seen on flat rows (S * M, obs_dim), seed-major, as the
    lookahead's unroll calls it: ``actor_params`` -> mean and std (S * M, act_dim)."""

    def __init__(self, policy: StackedPolicy, num_seeds: int):
        self.policy, self.num_seeds = policy, num_seeds

    def actor_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs.reshape(self.num_seeds, -1, obs.shape[-1])
        mean, std = self.policy.actor_params(x)
        return mean.reshape(-1, mean.shape[-1]), std.expand_as(mean).reshape(
            -1, mean.shape[-1])

    def parameters(self):
        return self.policy.parameters()


# ------------------------------------------------------------------------------ update

class GroupUpdate:
    """One PPO update of S seeds on their stacked rollouts, each minibatch step one
    compiled function (``compile``; False: the same function eagerly).

    ``compiler``: ``"static"`` (default: :attr:`COMPILER`) traces the step once per
    signature and calls Inductor's kernel directly
    (:func:`~physafe.dynamics.model.compile_static`, no Dynamo frame or guards per call:
    ``bench/bench_compile.py`` measures Dynamo at 1.03x its time per update, warm, for a
    group of 3); ``"dynamo"``: ``torch.compile``. Both
    hand Inductor the same graph: the same kernels, the same numbers bit for bit (tested),
    both within float32 rounding of the eager step.

    Call: ``update(w, avg, sq, step_count, batch, generator, norm, lr, layout)`` with w,
    avg, sq (S, P) float32 (parameters, Adam moments), the Adam step count, ``batch`` of
    (S, T, ...) tensors, the minibatch-order generator, ``norm`` ((S, d), (S, d)) or None,
    the learning rate, the layout; returns ``(w, avg, sq, steps_taken, stats)`` with stats
    a dict of (S,) float64 means over the minibatch steps.
    """

    OPTIONS = FusedUpdate._OPTIONS  # Inductor's options for the compiled step
    COMPILERS = ("static", "dynamo")
    COMPILER = "static"  # the default of ``compiler``

    def __init__(self, hp, safety, num_seeds: int, *, compile: bool = True,
                 compiler: str | None = None,
                 betas=(0.9, 0.999), eps: float = 1e-5, adaptive: bool = False,
                 cost_critic: bool = False, penalised: Sequence[bool] | None = None):
        self.hp, self.safety, self.num_seeds = hp, safety, num_seeds
        self.betas, self.eps, self.cost_critic = betas, eps, cost_critic
        # the lookahead is in the graph with a positive or an adaptive lambda (a seed whose
        # adaptive lambda reaches 0 gets a zero gradient from it, as plain PPO);
        # ``penalised``: per member, whether its lambda is (a group of configurations that
        # differ in lambda, :func:`mixable_key`); None: every member as ``safety.lam``
        if penalised is None:
            penalised = [safety is not None and (safety.lam > 0 or adaptive)] * num_seeds
        penalised = [bool(x) and safety is not None for x in penalised]
        if len(penalised) != num_seeds:
            raise ValueError(f"penalised: {len(penalised)} flags for {num_seeds} members")
        self.with_aux = with_aux = any(penalised)
        # the members the lookahead unrolls in the graph (None: all of them), and those
        # whose predicted violations are only measured, once per update, without a graph
        self.unrolled = None if all(penalised) else [s for s, x in enumerate(penalised) if x]
        self.measured = [s for s, x in enumerate(penalised) if not x] \
            if safety is not None else []
        self._aux_loss = safety.fused_group_loss_function() if safety is not None else None
        self._aux_names = tuple(safety.fused_stat_names) if with_aux else ()
        self.names = (list(STAT_KEYS) + (["cost_value_loss"] if cost_critic else [])
                      + [*self._aux_names] + (["aux_actor_loss"] if with_aux else []))
        step = self._make_step(with_aux)
        compiler = self.COMPILER if compiler is None else compiler
        if compiler not in self.COMPILERS:
            raise ValueError(f"compiler = {compiler!r}: one of {', '.join(self.COMPILERS)}")
        if compile and compiler == "dynamo":
            from physafe.dynamics.model import compile_with_fallback

            step = compile_with_fallback(step, options=self.OPTIONS)
        elif compile:
            step = _static_step(step, self.OPTIONS)
        self._step = step

    @staticmethod
    def split(layout: dict, flat: torch.Tensor) -> list:
        """Views (S, *shape) of the stacked flat parameters (S, P)."""
        o, s = layout["offsets"], flat.shape[0]
        return [flat[:, o[i]:o[i + 1]].reshape(s, *shape)
                for i, shape in enumerate(layout["shapes"])]

    def _make_step(self, with_aux: bool):
        hp, aux_loss, split = self.hp, self._aux_loss, self.split
        aux_names, num_seeds = self._aux_names, self.num_seeds
        unrolled = _Subset(self.unrolled, num_seeds) if self.with_aux and self.unrolled \
            else None
        max_norm = float(hp.max_grad_norm)

        def step(layout, w, avg, sq, batch, idx, norm, aux_inputs, cost_multiplier, adam):
            scalars, (beta1, beta2, eps) = adam
            mb = {k: v[:, idx] for k, v in batch.items()}

            def loss_fn(params):
                policy = StackedPolicy(layout, params, norm)
                terms = ppo_losses(policy, mb, hp, cost_multiplier)
                loss = terms["loss"]  # (S,)
                stats = [terms[k] for k in STAT_KEYS]
                if cost_multiplier is not None:
                    stats.append(terms["cost_value_loss"])
                if with_aux:
                    dist = terms["dist"]
                    if unrolled is None:
                        aux, aux_stats = aux_loss(
                            _FlatRows(policy, num_seeds),
                            {**mb, "actor_mean": dist.loc, "actor_std": dist.scale},
                            aux_inputs)
                    else:  # only the penalised members: the others' term is zero
                        part, part_stats = aux_loss(
                            _FlatRows(_members(layout, params, norm, unrolled),
                                      unrolled.count),
                            {**{k: unrolled.take(v) for k, v in mb.items()},
                             "actor_mean": unrolled.take(dist.loc),
                             "actor_std": unrolled.take(dist.scale)},
                            aux_inputs)
                        aux = unrolled.spread(part, 0.0)
                        aux_stats = {k: unrolled.spread(part_stats[k], math.nan)
                                     for k in aux_names}
                    loss = loss + aux
                    stats += [aux_stats[k] for k in aux_names] + [aux]
                # the seeds' parameters are disjoint: d(sum)/d(params_s) = d(loss_s)/d(params_s)
                return loss.sum(), (loss.detach(),
                                    torch.stack([s.detach() for s in stats], dim=1))

            params = [p.clone() for p in split(layout, w)]
            grads, (loss, stats) = torch.func.grad(loss_fn, has_aux=True)(params)
            grad = torch.cat([g.reshape(num_seeds, -1) for g in grads], dim=1)
            # clip_grad_norm_ per seed: each parameter's norm, their norm, the factor
            o = layout["offsets"]
            norms = torch.stack([torch.linalg.vector_norm(grad[:, o[i]:o[i + 1]], 2.0, dim=1)
                                 for i in range(len(o) - 1)], dim=1)
            total = torch.linalg.vector_norm(norms, 2.0, dim=1)
            coef = torch.clamp(max_norm / (total + 1e-6), max=1.0)
            grad = grad * coef.unsqueeze(1)
            # torch.optim.Adam, elementwise (FusedUpdate's arithmetic)
            avg = torch.lerp(avg, grad, 1 - beta1)
            sq = torch.addcmul(sq * beta2, grad, grad, value=1 - beta2)
            denom = sq.sqrt() / scalars[1].to(sq.dtype) + eps
            w = w + (scalars[0].to(sq.dtype) * avg) / denom
            flags = torch.stack((torch.isfinite(loss), torch.isfinite(total)), dim=1)
            return w, avg, sq, stats, flags

        return step

    def aux_inputs(self, batch: dict, idx: torch.Tensor, lam: torch.Tensor) -> dict | None:
        """The lookahead's eager draws for minibatch ``idx`` (M,): its action noise
        (S * M, H, 2) from the lookahead's generator (one draw per minibatch), whether
        PPO's h = 0 mean may be reused (every row's observation is the lookahead's), and
        each seed's lambda ``lam`` (S,)."""
        safety = self.safety
        if not self.with_aux:
            return None
        m = int(idx.shape[0])
        rows = self.num_seeds if self.unrolled is None else len(self.unrolled)
        noise = None
        if safety.action_mode == "sample":
            noise = torch.randn((rows * m, safety.horizon, 2),
                                generator=safety.generator, device="cpu")
        matches = batch["first_obs_matches"][:, idx]
        if self.unrolled is not None:
            matches, lam = matches[self.unrolled], lam[self.unrolled]
        return {"noise": noise, "reuse": bool(matches.all()), "scale": safety._scale,
                "lam": lam}

    def measure(self, layout, w, norm, batch, idx) -> dict[str, torch.Tensor]:
        """The lookahead's predicted violations of minibatch ``idx`` for the members it
        does not unroll in the graph (``self.measured``; lam = 0), without a graph (for the
        progress log): (S,) each, NaN for the other members."""
        safety, members = self.safety, self.measured
        whole = len(members) == self.num_seeds
        subset = _Subset(members, self.num_seeds)
        mb = {k: v[:, idx] if whole else subset.take(v[:, idx]) for k, v in batch.items()}
        with torch.no_grad():
            params = self.split(layout, w)
            policy = StackedPolicy(layout, params, norm) if whole else _members(
                layout, params, norm, subset)
            dist = policy.distribution(mb["obs"])
            noise = None
            if safety.action_mode == "sample":
                noise = torch.randn((len(members) * int(idx.shape[0]), safety.horizon, 2),
                                    generator=safety.generator, device="cpu")
            inputs = {"noise": noise, "reuse": bool(mb["first_obs_matches"].all()),
                      "scale": safety._scale, "lam": torch.zeros(len(members))}
            _, stats = self._aux_loss(_FlatRows(policy, len(members)),
                                      {**mb, "actor_mean": dist.loc, "actor_std": dist.scale},
                                      inputs)
        if whole:
            return stats
        return {k: subset.spread(v, math.nan) for k, v in stats.items()}

    def __call__(self, w, avg, sq, step_count: int, batch: dict, generator, norm, lr: float,
                 layout: dict, lam: torch.Tensor | None = None,
                 cost_multiplier: torch.Tensor | None = None):
        hp = self.hp
        beta1, beta2 = self.betas
        size = batch["obs"].shape[1]
        mb_size = max(1, size // hp.num_minibatches)
        records, measured = [], None
        count = 0
        for _ in range(hp.update_epochs):
            order = torch.randperm(size, generator=generator, device="cpu")
            for start in range(0, size - mb_size + 1, mb_size):
                idx = order[start:start + mb_size]
                if measured is None and self.measured:
                    measured = self.measure(layout, w, norm, batch, idx)
                t = step_count + count + 1
                scalars = torch.tensor([(lr / (1 - beta1 ** t)) * -1,
                                        (1 - beta2 ** t) ** 0.5], dtype=torch.float64)
                new_w, new_avg, new_sq, stats, flags = self._step(
                    layout, w, avg, sq, batch, idx, norm, self.aux_inputs(batch, idx, lam),
                    cost_multiplier, (scalars, (beta1, beta2, self.eps)))
                if not bool(flags.all()):
                    bad = (~flags.all(dim=1)).nonzero()[:, 0].tolist()
                    what = "loss" if not bool(flags[:, 0].all()) else "gradient norm"
                    raise NonFiniteLossError(
                        f"non-finite {what} in the seed group (seed positions {bad}): "
                        "stopping; the last good checkpoint is kept")
                w, avg, sq = new_w, new_avg, new_sq
                count += 1
                records.append(stats)
        means = torch.stack(records).to(torch.float64).mean(0)  # (S, K)
        out = {name: means[:, k] for k, name in enumerate(self.names)}
        if measured is not None:
            if len(self.measured) == self.num_seeds:
                out.update({k: measured[k].to(torch.float64) for k in
                            ("safety_loss", "predicted_violation_rate")})
                out["aux_actor_loss"] = torch.zeros(self.num_seeds, dtype=torch.float64)
            else:  # the measured members' columns; the unrolled members keep their means
                index = torch.tensor(self.measured)
                for k in ("safety_loss", "predicted_violation_rate"):
                    out[k] = out[k].index_copy(0, index,
                                               measured[k][index].to(torch.float64))
                out["aux_actor_loss"] = out["aux_actor_loss"].index_fill(0, index, 0.0)
        return w, avg, sq, count, out


def _static_step(step, options: dict):
    """``step`` (:meth:`GroupUpdate._make_step`'s signature) compiled by
    :func:`~physafe.dynamics.model.compile_static`: its non-tensor inputs (the layout, the
    batch's keys, whether PPO's h = 0 mean is reused, Adam's constants) are closed over,
    one compiled function per distinct set of them; the tensors are its arguments."""
    from physafe.dynamics.model import compile_static

    compiled: dict = {}

    def call(layout, w, avg, sq, batch, idx, norm, aux_inputs, cost_multiplier, adam):
        scalars, constants = adam
        keys = tuple(batch)
        reuse = None if aux_inputs is None else bool(aux_inputs["reuse"])
        key = (id(layout), keys, reuse, constants)
        entry = compiled.get(key)
        if entry is None:
            def flat(w, avg, sq, idx, scalars, norm_mean, norm_std, noise, scale, lam,
                     cost_multiplier, *values):
                norm = None if norm_mean is None else (norm_mean, norm_std)
                aux = None if reuse is None else {"noise": noise, "reuse": reuse,
                                                  "scale": scale, "lam": lam}
                out = step(layout, w, avg, sq, dict(zip(keys, values)), idx, norm, aux,
                           cost_multiplier, (scalars, constants))
                return dict(zip(("w", "avg", "sq", "stats", "flags"), out))

            flat.__name__ = "group_minibatch_step"
            # the layout is kept with its function: its id stays this layout's
            entry = compiled[key] = (compile_static(flat, options), layout)
        aux = aux_inputs or {}
        out = entry[0](w, avg, sq, idx, scalars, *(norm or (None, None)), aux.get("noise"),
                       aux.get("scale"), aux.get("lam"), cost_multiplier, *batch.values())
        return out["w"], out["avg"], out["sq"], out["stats"], out["flags"]

    call.compiled = compiled
    return call


# ----------------------------------------------------------------------------- rollout

def group_actor(layout: dict, with_norm: bool):
    """The rollout's policy for :meth:`BatchedAero2Env.step_policy`: ``act(obs, eps,
    *params[, norm mean, norm std]) -> (mean + std * eps, {"mean": mean})`` with obs and
    eps (S, act_dim... ) one row per seed, params the stacked (S, *shape) parameters."""
    count = len(layout["shapes"])

    def act(obs, eps, *tensors):
        norm = (tensors[count], tensors[count + 1]) if with_norm else None
        policy = StackedPolicy(layout, list(tensors[:count]), norm)
        mean = policy.actor(policy.obs_norm(obs.unsqueeze(1)))[:, 0]  # (S, act_dim)
        return mean + policy.log_std.exp()[:, 0] * eps, {"mean": mean}

    return act


def collect_group_rollout(env: BatchedAero2Env, layout: dict, params: list, norm,
                          buffer: RolloutBuffer, obs: torch.Tensor, start: torch.Tensor,
                          gamma: float, window_length: int | None,
                          returns: list, costs: list, actor=None, shield=None,
                          interventions: list | None = None, store_executed: bool = True,
                          estimator=None):
    """Fill ``buffer`` (T, S, ...) with one rollout of the S seeds' env (S envs), each acting
    with its own stacked parameters (sampled: mean + std * standard normal from torch's
    global generator); values, log-probabilities and buffer writes once per rollout.
    obs (S, obs_dim), start (S,); ``returns``/``costs``: per seed lists, finished episodes
    appended; ``actor``: :func:`group_actor` of the layout (made here if None; pass the
    same one every rollout: its compiled step with the env is kept per function), run in
    the env's step graph (:meth:`BatchedAero2Env.step_policy`). With a ``shield``
    (:class:`physafe.shield.SafetyFilter`) the policy runs eagerly (the same arithmetic),
    the env gets ``shield.filter_batch`` of the proposals, certified from what the sensors
    report (and the queued commands with a delay), as the single run's
    :func:`~physafe.training.trainer.collect_rollout`; the buffer stores the executed
    actions (``store_executed``) or the proposals; ``interventions[s]`` counts seed s's
    changed actions; an EKF shield certifies from ``estimator``'s estimate over the S
    envs. Returns the observations and start flags to continue from."""
    policy = StackedPolicy(layout, params, norm)
    std = policy.log_std.exp()[:, 0]  # (S, act_dim)
    actor = actor if actor is not None else group_actor(layout, norm is not None)
    tensors = [*params, *(norm if norm is not None else ())]
    with_costs = buffer.cost_values is not None  # PPO-Lagrangian
    if with_costs:
        buffer.cost_bootstrap.zero_()  # nonzero only at truncations (set below)
    fields = collections.defaultdict(list)
    dones = []
    state = window = None
    with torch.no_grad():
        for t in range(buffer.num_steps):
            fields["obs"].append(obs)
            if window_length is not None:
                state = env.physical_state if state is None else state
                window = env.reference_windows(window_length) if window is None else window
                fields["physical_state"].append(state)
                fields["reference_window"].append(window)
                if "pending_commands" in buffer.extras:  # the lookahead through a delay
                    fields["pending_commands"].append(env.pending_commands)
            eps = torch.randn(std.shape, device="cpu")
            if shield is None:
                obs, reward, terminated, truncated, info = env.step_policy(
                    actor, obs, [eps, *tensors], window_length)
                fields["means"].append(info["mean"])
                fields["actions"].append(info["actions"])
            else:
                state = env.physical_state if state is None else state
                action, extras = actor(obs, eps, *tensors)
                seen = env.measured_state if env.plant.noisy else state
                if estimator is not None:
                    seen = estimator.update(seen.numpy().astype(np.float64))
                pending = env.pending_commands.numpy() if shield.delay_steps else None
                executed, changed, _ = shield.filter_batch(seen, action, pending)
                if estimator is not None:
                    estimator.sent(executed.numpy())
                for s in changed.nonzero()[:, 0].tolist():
                    interventions[s] += 1
                fields["means"].append(extras["mean"])
                fields["actions"].append(executed if store_executed else action)
                obs, reward, terminated, truncated, info = env.step(executed)
                window = None  # reference_windows at the next step
            done = terminated | truncated
            if estimator is not None:  # a new episode's first measurement starts its row
                estimator.reset_rows(done.numpy())
            state, window = info.get("physical_state"), info.get("reference_window", window)
            if bool(done.any()):
                state = None
                bootstrap = truncated & ~terminated
                if bool(bootstrap.any()):  # a time limit: bootstrap from the final obs
                    final_obs = info["final_obs"].unsqueeze(1)
                    final = policy.value(final_obs)[:, 0]
                    if with_costs:
                        buffer.cost_bootstrap[t] = (gamma * policy.cost_value(final_obs)[:, 0]
                                                    * bootstrap.to(reward.dtype))
                    reward = reward + gamma * final * bootstrap.to(reward.dtype)
                for s in done.nonzero()[:, 0].tolist():
                    returns[s].append(float(info["episode_return"][s]))
                    costs[s].append(float(info["episode_cost"][s]))
            fields["rewards"].append(reward)
            fields["costs"].append(info["cost"])
            dones.append(done)
        for name in ("obs", "actions", "rewards", "costs", "physical_state",
                     "reference_window", "pending_commands"):
            if name in fields:
                target = buffer.extras[name] if name in buffer.extras else getattr(buffer,
                                                                                   name)
                target.copy_(torch.stack(fields[name]))
        obs_all = buffer.obs.transpose(0, 1)  # (S, T, obs_dim)
        buffer.values.copy_(policy.value(obs_all).transpose(0, 1))
        if with_costs:
            buffer.cost_values.copy_(policy.cost_value(obs_all).transpose(0, 1))
        actions = buffer.actions.transpose(0, 1)
        means = torch.stack(fields["means"]).transpose(0, 1)
        dist = torch.distributions.Normal(means, std.unsqueeze(1).expand_as(means),
                                          validate_args=False)
        buffer.logprobs.copy_(dist.log_prob(actions).sum(-1).transpose(0, 1))
        dones = torch.stack(dones).to(torch.float32)
        buffer.starts[0] = start
        buffer.starts[1:] = dones[:-1]
    return obs, dones[-1].clone()


# ------------------------------------------------------------------------------- train

GroupCallback = Callable[[dict, ActorCritic], "bool | None"]


def train_group(cfg: TrainConfig | Sequence[TrainConfig], seeds: Sequence[int],
                run_dirs: Sequence[str | Path], group_dir: str | Path, *,
                progress: bool = True, max_updates: int | None = None,
                callbacks: Sequence[GroupCallback | None] | None = None,
                labels: Sequence[str] | None = None) -> list[dict]:
    """Train (or resume) ``cfg`` for every seed of ``seeds`` into ``run_dirs`` (one each),
    the group's checkpoint in ``group_dir``; returns each seed's last progress row.

    ``cfg``: one configuration for every member, or one per member, differing only in
    ``name`` and ``safety.lam`` (a mixed group, :func:`mixable_key`: the paper's three
    configurations in one process; the lookahead is unrolled for the members whose lambda
    is positive). ``labels``: each member's configuration label (default its ``name``;
    a member is its (label, seed), each at most once). ``cfg.seed`` is ignored (each run
    directory's config holds its own seed). The group's random streams are seeded from
    ``seeds`` (and the labels of a mixed group; module docstring). ``callbacks[s](row,
    policy)``: after every update, per seed (as :func:`~physafe.training.train`'s
    ``callback``; its time excluded, the global RNG restored; returning True stops the
    group after a checkpoint). ``max_updates``: stop after that many updates in this call.
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    from physafe.training.trainer import (
        _hyperparameters,
        build_adaptive,
        build_multiplier,
        build_safety,
        build_shield,
        lookahead_delay,
        lookahead_model,
        save_policy,
        shield_estimator,
    )

    member_cfgs = [cfg] * len(list(seeds)) if isinstance(cfg, TrainConfig) else list(cfg)
    if not member_cfgs:
        raise ConfigError("a seed group needs one or more members")
    cfg = member_cfgs[0]  # what the members share (mixable_key)
    for c in member_cfgs:
        why = group_unsupported(c)
        if why:
            raise ConfigError(why)
    labels = [c.name for c in member_cfgs] if labels is None else list(labels)
    seeds = _check_seeds(seeds, labels)
    if len(member_cfgs) != len(seeds):
        raise ConfigError(f"cfg: {len(member_cfgs)} configurations given for {len(seeds)} "
                          "seeds")
    for c, label in zip(member_cfgs, labels):
        if mixable_key(c) != mixable_key(cfg):
            raise ConfigError(f"{label}: a seed group's configurations may differ only in "
                              f"name and safety.lam ({mixable_difference(cfg, c)})")
    mixed = len(set(labels)) > 1
    run_dirs = [Path(d) for d in run_dirs]
    if len(run_dirs) != len(seeds):
        raise ConfigError(f"run_dirs: {len(run_dirs)} given for {len(seeds)} seeds")
    callbacks = list(callbacks) if callbacks is not None else [None] * len(seeds)
    if len(callbacks) != len(seeds):
        raise ConfigError(f"callbacks: {len(callbacks)} given for {len(seeds)} seeds")
    num = len(seeds)
    group_dir = Path(group_dir)
    group_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = group_dir / "checkpoint.pt"
    ck = torch.load(ckpt_path, weights_only=False) if ckpt_path.exists() else None
    ck_labels = None if ck is None else ck.get("labels")
    if ck is not None and (ck["seeds"] != seeds or ck_labels != (labels if mixed else None)):
        raise ConfigError(  # refused before anything is written
            f"{group_dir} holds the seed group {describe_members(ck['seeds'], ck_labels)}, not "
            f"{describe_members(seeds, labels if mixed else None)}; resume with the same members "
            "or another directory")
    cfgs = [_with_seed(c, s) for c, s in zip(member_cfgs, seeds)]
    record = {"seeds": seeds, "group_dir": str(group_dir), "trainer": "physafe seed group"}
    if mixed:
        record["labels"] = labels
    for c, d in zip(cfgs, run_dirs):
        d.mkdir(parents=True, exist_ok=True)
        check_run_dir(c, d)
        _check_group_record(d, record)
    torch.set_num_threads(cfg.torch_threads)
    group_seed = _group_seed(seeds, labels if mixed else None)
    torch.manual_seed(group_seed)
    task = make_task(**to_task_kwargs(cfg.task))
    env = BatchedAero2Env(num, task, seed=group_seed, compile=cfg.compile, device="cpu")
    for d in run_dirs:
        write_plant_record(d, env.plant, lookahead_model(cfg))
    policies = []
    rng = torch.get_rng_state()
    for c in cfgs:  # each seed's network as its single run initialises it
        torch.manual_seed(c.seed)
        policies.append(build_policy(c, env.obs_dim, 2))
    torch.set_rng_state(rng)
    layout = FusedUpdate.layout(policies[0])
    w = torch.stack([torch.cat([p.detach().reshape(-1) for p in pol.parameters()])
                     for pol in policies])
    avg, sq = torch.zeros_like(w), torch.zeros_like(w)
    adam_steps = 0
    # the lookahead of a penalised member (the members' lookaheads differ only in lambda,
    # which is an input of the step)
    safety = build_safety(_with_seed(max(cfgs, key=lambda c: c.safety.lam), group_seed), env)
    shield = build_shield(cfg, env)  # one filter for every seed's env (it is stateless)
    estimator = shield_estimator(shield, num)  # an EKF shield's filter: one row per env
    hp = _hyperparameters(cfg)
    multipliers = [build_multiplier(c) for c in cfgs]  # PPO-Lagrangian: one per seed
    lagrangian = multipliers[0] is not None
    adaptives = [build_adaptive(c) if safety is not None else None for c in cfgs]
    adaptive = adaptives[0] is not None
    update_fn = GroupUpdate(hp, safety, num, compile=cfg.compile, adaptive=adaptive,
                            cost_critic=lagrangian,
                            penalised=[c.safety.lam > 0 or adaptive for c in cfgs])
    shuffle = torch.Generator().manual_seed(group_seed + 104729)
    p = cfg.ppo
    batch_size, num_updates = cfg.batch_size, cfg.num_updates
    window_length = None if safety is None else safety.window_length
    extras = {} if safety is None else {"physical_state": (4,),
                                        "reference_window": (window_length,),
                                        **delay_extras(safety, env, lookahead_delay(cfg),
                                                       cfg.safety.through_delay)}
    buffer = RolloutBuffer(p.num_steps, num, env.obs_dim, 2, extras, cost_critic=lagrangian)
    update, global_step = 0, 0
    returns = [collections.deque(maxlen=EPISODE_WINDOW) for _ in seeds]
    costs = [collections.deque(maxlen=EPISODE_WINDOW) for _ in seeds]
    violating = [0] * num
    obs = env.reset(seed=group_seed)
    start = torch.ones(num)
    if ck is not None:
        w, avg, sq, adam_steps = ck["w"], ck["avg"], ck["sq"], ck["adam_steps"]
        for pol, norm_state in zip(policies, ck["obs_norm"]):
            pol.obs_norm.load_state_dict(norm_state)
        torch.set_rng_state(ck["torch_rng"])
        shuffle.set_state(ck["shuffle_rng"])
        if safety is not None:
            safety.generator.set_state(ck["safety_rng"])
        env.load_state_dict(ck["env"])
        obs, start = ck["obs"], ck["start"]
        if estimator is not None:
            estimator.load_state_dict(ck["shield_estimator"])
        update, global_step = ck["update"], ck["global_step"]
        for dq, saved in zip(returns, ck["returns"]):
            dq.extend(saved)
        for dq, saved in zip(costs, ck["costs"]):
            dq.extend(saved)
        violating = list(ck["violating_steps"])
        for m, state in zip(multipliers, ck["multipliers"]):
            if m is not None:
                m.load_state_dict(state)
        for a, state in zip(adaptives, ck["adaptive"]):
            if a is not None:
                a.load_state_dict(state)
    for d in run_dirs:  # rows beyond the checkpoint (a run killed after them) are redone
        truncate_progress(d / "progress.csv", update)

    def save_checkpoint() -> None:
        atomic_torch_save({
            "seeds": seeds, "labels": labels if mixed else None, "w": w, "avg": avg,
            "sq": sq, "adam_steps": adam_steps,
            "obs_norm": [pol.obs_norm.state_dict() for pol in policies],
            "torch_rng": torch.get_rng_state(), "shuffle_rng": shuffle.get_state(),
            "safety_rng": None if safety is None else safety.generator.get_state(),
            "env": env.state_dict(), "obs": obs, "start": start, "update": update,
            "global_step": global_step, "returns": [list(r) for r in returns],
            "costs": [list(c) for c in costs], "violating_steps": violating,
            "multipliers": [None if m is None else m.state_dict() for m in multipliers],
            "adaptive": [None if a is None else a.state_dict() for a in adaptives],
            "shield_estimator": None if estimator is None else estimator.state_dict(),
        }, ckpt_path)

    def write_back() -> None:  # the stacked parameters into each seed's module
        with torch.no_grad():
            for s, pol in enumerate(policies):
                for param, new in zip(pol.parameters(), GroupUpdate.split(layout, w[s:s + 1])):
                    param.copy_(new[0])

    writers = [SummaryWriter(str(d / "tb"), purge_step=global_step) for d in run_dirs]
    bar = tqdm(total=num_updates * batch_size, initial=global_step, unit="step",
               disable=not progress, dynamic_ncols=True, smoothing=0.1,
               desc=f"{'+'.join(dict.fromkeys(labels))} x{num} runs")
    rows: list[dict] = [{} for _ in seeds]
    calls = 0
    actor = group_actor(layout, policies[0].obs_norm.enabled)
    try:
        while update < num_updates and (max_updates is None or calls < max_updates):
            lr = p.learning_rate * (1.0 - update / num_updates if p.anneal_lr else 1.0)
            t0 = time.perf_counter()
            norm = _stacked_norm(policies)
            params = GroupUpdate.split(layout, w)
            ended = ([[] for _ in seeds], [[] for _ in seeds])
            interventions = [0] * num
            obs, start = collect_group_rollout(
                env, layout, params, norm, buffer, obs, start, p.gamma, window_length, *ended,
                actor=actor, shield=shield, interventions=interventions,
                store_executed=cfg.shield.stored_action == "executed", estimator=estimator)
            for s in range(num):
                returns[s].extend(ended[0][s])
                costs[s].extend(ended[1][s])
                violating[s] += int((buffer.costs[:, s] > 0).sum())
            stacked = StackedPolicy(layout, params, norm)
            with torch.no_grad():
                last_value = stacked.value(obs.unsqueeze(1))[:, 0]
            advantages, value_targets = buffer.compute_advantages(
                last_value, start, p.gamma, p.gae_lambda)
            cost_fields, cost_multiplier = (), None
            if lagrangian:
                for s, m in enumerate(multipliers):
                    if ended[1][s]:  # the dual step needs measured episodes
                        m.update(float(np.mean(ended[1][s])))
                with torch.no_grad():
                    last_cost = stacked.cost_value(obs.unsqueeze(1))[:, 0]
                cost_fields = buffer.compute_cost_advantages(last_cost, start, p.gamma,
                                                             p.gae_lambda)
                # float32 (S, 1): as the single run's 0-d multiplier, the arithmetic stays
                # in the advantages' float32 (a float64 (S, 1) would promote it)
                cost_multiplier = torch.tensor([[m.value] for m in multipliers],
                                               dtype=torch.float32)
            lams = [c.safety.lam if a is None else a.value for c, a in zip(cfgs, adaptives)] \
                if safety is not None else [float("nan")] * num
            t1 = time.perf_counter()
            batch = _seed_major(buffer, advantages, value_targets, *cost_fields)
            if safety is not None:
                batch["first_obs_matches"] = _first_obs_matches(safety, batch)
            try:
                w, avg, sq, taken, stats = update_fn(
                    w, avg, sq, adam_steps, batch, shuffle, norm, lr, layout,
                    torch.tensor(lams, dtype=torch.float32), cost_multiplier)
            except NonFiniteLossError as err:
                from physafe.training.trainer import TrainingDiverged

                raise TrainingDiverged(f"update {update + 1}: {err}") from err
            adam_steps += taken
            if not bool(torch.isfinite(w).all()):
                from physafe.training.trainer import TrainingDiverged

                raise TrainingDiverged(f"update {update + 1}: non-finite policy parameters: "
                                       "stopping; the last good checkpoint is kept")
            write_back()
            for s, a in enumerate(adaptives):  # the next update's weight, from this one's
                if a is not None:
                    a.update(float(stats["predicted_violation_rate"][s]))
            for s, pol in enumerate(policies):
                pol.obs_norm.update(buffer.obs[:, s])
            t2 = time.perf_counter()
            update += 1
            calls += 1
            global_step += batch_size
            stop = False
            for s in range(num):
                row = {
                    "update": update, "global_step": global_step,
                    "episode_return_mean": float(np.mean(returns[s])) if returns[s]
                    else float("nan"),
                    "episode_cost_mean": float(np.mean(costs[s])) if costs[s]
                    else float("nan"),
                    "cost_rate": buffer.costs[:, s].mean().item(),
                    "safety_loss": float(stats.get("safety_loss", [math.nan] * num)[s]),
                    "predicted_violation_rate": float(
                        stats.get("predicted_violation_rate", [math.nan] * num)[s]),
                    "explained_variance": explained_variance(batch["values"][s],
                                                             batch["returns"][s]),
                    "learning_rate": lr, "rollout_seconds": (t1 - t0) / num,
                    "update_seconds": (t2 - t1) / num, "sps": batch_size * num / (t2 - t0),
                    "lagrange_multiplier": multipliers[s].value if lagrangian
                    else float("nan"),
                    "cost_value_loss": float(stats["cost_value_loss"][s]) if lagrangian
                    else float("nan"),
                    "violating_steps": violating[s],
                    "shield_intervention_rate": interventions[s] / batch_size
                    if shield is not None else float("nan"),
                    "safety_lambda": lams[s],
                }
                for key in ("policy_gradient_loss", "value_loss", "entropy", "approx_kl",
                            "clip_fraction"):
                    row[key] = float(stats[key][s])
                row = {k: row[k] for k in PROGRESS_COLUMNS}
                rows[s] = row
                append_csv_row(run_dirs[s] / "progress.csv", row, extend_header=True)
                for key, value in row.items():
                    if key not in ("update", "global_step"):
                        writers[s].add_scalar(key, value, global_step)
                if callbacks[s] is not None:
                    state = torch.get_rng_state()
                    stop = bool(callbacks[s](dict(row), policies[s])) or stop
                    torch.set_rng_state(state)
            if update % cfg.checkpoint_every == 0 or update == num_updates or stop:
                save_checkpoint()
            bar.update(batch_size)
            bar.set_postfix(ret=f"{np.nanmean([r['episode_return_mean'] for r in rows]):.1f}",
                            refresh=False)
            if stop:
                break
    finally:
        bar.close()
        for writer in writers:
            writer.close()
    if update >= num_updates:
        for c, pol, d in zip(cfgs, policies, run_dirs):
            save_policy(pol, c, env.obs_dim, d / "policy.pt")
    return rows


def _with_seed(cfg: TrainConfig, seed: int) -> TrainConfig:
    import dataclasses

    return dataclasses.replace(cfg, seed=int(seed))


def _group_seed(seeds: Sequence[int], labels: Sequence[str] | None = None) -> int:
    """One seed for the group's shared streams, from its list of seeds (order counts) and,
    for a mixed group, its members' labels."""
    import zlib

    entropy = list(seeds) + ([zlib.crc32(label.encode()) for label in labels]
                             if labels is not None else [])
    seq = np.random.SeedSequence(entropy)
    return int(seq.generate_state(1)[0] % (2 ** 31))


def _check_group_record(run_dir: Path, record: dict) -> None:
    """Write ``group.json``, or refuse a directory trained in another group (or alone)."""
    path = run_dir / GROUP_FILE
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("seeds") != record["seeds"] or old.get("labels") != record.get("labels"):
            raise ConfigError(
                f"{run_dir} was trained in the seed group "
                f"{describe_members(old.get('seeds'), old.get('labels'))}, not "
                f"{describe_members(record['seeds'], record.get('labels'))}")
        return
    if (run_dir / "checkpoint.pt").exists() or (run_dir / "policy.pt").exists():
        raise ConfigError(f"{run_dir} holds a run trained alone; a seed group needs fresh "
                          "run directories")
    atomic_write_json(path, record)


def _stacked_norm(policies: list[ActorCritic]):
    if not policies[0].obs_norm.enabled:
        return None
    ops = [pol.obs_norm.operands(torch.float32) for pol in policies]
    return torch.stack([o[0] for o in ops]), torch.stack([o[1] for o in ops])


def _seed_major(buffer: RolloutBuffer, advantages, value_targets, cost_advantages=None,
                cost_returns=None) -> dict:
    """The rollout as (S, T, ...) tensors, each seed's own samples in time order."""
    return {k: x.transpose(0, 1).contiguous() for k, x in
            buffer.fields(advantages, value_targets, cost_advantages, cost_returns).items()}


def _first_obs_matches(safety, batch: dict) -> torch.Tensor:
    """(S, T) bool: the sample's observation is exactly the lookahead's h = 0 one."""
    s, t = batch["obs"].shape[:2]
    flat = {k: batch[k].reshape(s * t, *batch[k].shape[2:])
            for k in ("obs", "physical_state", "reference_window")}
    return safety.rollout_keys(flat)["first_obs_matches"].reshape(s, t)
