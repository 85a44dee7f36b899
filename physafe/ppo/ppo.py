"""The PPO update (clipped surrogate, value loss, entropy bonus) with an optional
auxiliary actor loss. It knows nothing about any particular plant."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from physafe.ppo.lagrangian import combined_advantage
from physafe.ppo.policy import ActorCritic

# aux_actor_loss(policy, minibatch) -> (loss added to the actor loss, stats to log); the
# minibatch also carries "actor_mean" and "actor_std" (B, act_dim): the policy's action
# distribution on minibatch["obs"], in the update's graph (a loss may reuse it)
AuxActorLoss = Callable[[ActorCritic, dict], tuple[torch.Tensor, dict[str, float]]]


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or infinite: the run must stop, keeping its last good checkpoint."""


@dataclass
class PPOHyperparameters:
    """The knobs of one update (see :class:`physafe.config.PPOConfig`)."""

    num_minibatches: int = 8
    update_epochs: int = 5
    clip_coef: float = 0.2
    clip_vloss: bool = False
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float | None = None
    norm_adv: bool = True


def explained_variance(y_pred: torch.Tensor, y_true: torch.Tensor) -> float:
    """1 - Var[y - y_pred] / Var[y]; NaN when Var[y] = 0."""
    var_y = torch.var(y_true)
    return float("nan") if var_y == 0 else float(1 - torch.var(y_true - y_pred) / var_y)


STAT_KEYS = ("policy_gradient_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")


def ppo_losses(policy, mb: dict, hp: PPOHyperparameters,
               cost_multiplier: float | torch.Tensor | None = None) -> dict:
    """The loss terms of one minibatch (no auxiliary loss), as 0-d tensors.

    ``policy``: an :class:`ActorCritic` or anything with its ``distribution``/``value``/
    ``cost_value`` methods (the fused update passes explicit parameters). Returns ``loss``
    (surrogate - ent_coef * entropy + vf_coef * value loss [+ vf_coef * cost value loss]),
    the :data:`STAT_KEYS` terms (``approx_kl`` and ``clip_fraction`` without a graph),
    ``cost_value_loss`` with ``cost_multiplier`` and ``dist``, the action distribution.
    """
    dist = policy.distribution(mb["obs"])
    # every reduction runs over the sample dimension (the last): (M,) tensors give 0-d
    # terms (the same reductions as .mean() over all), a seed group's (S, M) tensors give
    # one term per seed (S,) (physafe.training.group)
    logprob = dist.log_prob(mb["actions"]).sum(-1)
    entropy = dist.entropy().sum(-1).mean(-1)
    log_ratio = logprob - mb["logprobs"]
    ratio = log_ratio.exp()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean(-1)
        clip_frac = ((ratio - 1.0).abs() > hp.clip_coef).float().mean(-1)
    adv = mb["advantages"]
    if cost_multiplier is not None:
        adv = combined_advantage(adv, mb["cost_advantages"], cost_multiplier,
                                 hp.norm_adv)
    elif hp.norm_adv and adv.shape[-1] > 1:
        adv = (adv - adv.mean(-1, keepdim=True)) / (adv.std(-1, keepdim=True) + 1e-8)
    pg_loss = torch.max(-adv * ratio,
                        -adv * ratio.clamp(1 - hp.clip_coef, 1 + hp.clip_coef)).mean(-1)
    value = policy.value(mb["obs"])
    if hp.clip_vloss:
        clipped = mb["values"] + (value - mb["values"]).clamp(-hp.clip_coef,
                                                               hp.clip_coef)
        v_loss = 0.5 * torch.max((value - mb["returns"]).square(),
                                 (clipped - mb["returns"]).square()).mean(-1)
    else:
        v_loss = 0.5 * (value - mb["returns"]).square().mean(-1)
    loss = pg_loss - hp.ent_coef * entropy + hp.vf_coef * v_loss
    out = {"dist": dist, "policy_gradient_loss": pg_loss, "value_loss": v_loss,
           "entropy": entropy, "approx_kl": approx_kl, "clip_fraction": clip_frac}
    if cost_multiplier is not None:
        c_loss = 0.5 * (policy.cost_value(mb["obs"]) - mb["cost_returns"]).square().mean(-1)
        loss = loss + hp.vf_coef * c_loss
        out["cost_value_loss"] = c_loss
    out["loss"] = loss
    return out


def ppo_update(policy: ActorCritic, optimizer: torch.optim.Optimizer, batch: dict,
               hp: PPOHyperparameters, generator: torch.Generator,
               aux_actor_loss: AuxActorLoss | None = None,
               cost_multiplier: float | None = None) -> dict[str, float]:
    """Several epochs of minibatch updates on one rollout; returns mean statistics.

    batch: dict of (B, ...) tensors with obs, actions, logprobs, values, advantages,
    returns (plus whatever the auxiliary loss reads). ``generator`` shuffles minibatches.
    ``cost_multiplier`` (PPO-Lagrangian, lambda >= 0): the surrogate uses
    :func:`~physafe.ppo.lagrangian.combined_advantage` of ``advantages`` and
    ``cost_advantages``, and ``vf_coef * cost_value_loss`` (V_c against ``cost_returns``)
    joins the loss; None (default) is plain PPO.
    Raises :class:`NonFiniteLossError` before any step that would apply a NaN/inf.
    """
    size = batch["obs"].shape[0]
    mb_size = max(1, size // hp.num_minibatches)
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}  # an auxiliary loss may report on some minibatches only
    count, stop = 0, False
    for _ in range(hp.update_epochs):
        # drawn on the CPU generator (same order on any device), used where the batch is
        order = torch.randperm(size, generator=generator, device="cpu").to(batch["obs"].device)
        for start in range(0, size - mb_size + 1, mb_size):
            idx = order[start:start + mb_size]
            mb = {k: v[idx] for k, v in batch.items()}
            terms = ppo_losses(policy, mb, hp, cost_multiplier)
            loss, dist = terms["loss"], terms["dist"]
            stats = {k: terms[k].item() for k in STAT_KEYS}
            if cost_multiplier is not None:
                stats["cost_value_loss"] = terms["cost_value_loss"].item()
            if aux_actor_loss is not None:
                aux, aux_stats = aux_actor_loss(
                    policy, {**mb, "actor_mean": dist.loc, "actor_std": dist.scale})
                loss = loss + aux
                stats.update(aux_stats)
                stats["aux_actor_loss"] = aux.item()
            if not torch.isfinite(loss):
                raise NonFiniteLossError(
                    f"non-finite loss {loss.item()} (policy_gradient_loss="
                    f"{stats['policy_gradient_loss']}, value_loss={stats['value_loss']}, "
                    f"aux={stats.get('aux_actor_loss')}): stopping; the last good "
                    "checkpoint is kept")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            try:
                nn.utils.clip_grad_norm_(policy.parameters(), hp.max_grad_norm,
                                         error_if_nonfinite=True)
            except RuntimeError as err:
                raise NonFiniteLossError(f"non-finite gradient ({err}): stopping; the last "
                                         "good checkpoint is kept") from err
            optimizer.step()
            for k, v in stats.items():
                sums[k] = sums.get(k, 0.0) + v
                counts[k] = counts.get(k, 0) + 1
            count += 1
            if hp.target_kl is not None and terms["approx_kl"].item() > hp.target_kl:
                stop = True
                break
        if stop:
            break
    out = {k: v / counts[k] for k, v in sums.items()}
    out["explained_variance"] = explained_variance(batch["values"], batch["returns"])
    out["minibatch_updates"] = float(count)
    return out
