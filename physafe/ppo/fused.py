"""The PPO update with every minibatch step as one function of tensors, compiled whole.

:func:`~physafe.ppo.ppo.ppo_update` spends most of a small minibatch's step on fixed
per-operation costs: ~100 separate tensor operations for the losses and the lookahead,
the autograd engine's backward, ``clip_grad_norm_`` and Adam, each dispatched from Python.
:class:`FusedUpdate` writes the step as one pure function,

    (parameters, Adam moments, minibatch, draws) -> (new parameters, new moments, stats)

(``torch.func.grad`` for the gradient, gradient clipping and Adam as the same tensor
operations as ``clip_grad_norm_`` and ``torch.optim.Adam`` run, on explicit lists) and
``torch.compile``\\ s it as one graph. The policy's mathematics stay
:class:`~physafe.ppo.policy.ActorCritic`'s own: its methods run on a view that holds the
parameters as explicit tensors (:class:`FunctionalPolicy`), and the loss terms are
:func:`~physafe.ppo.ppo.ppo_losses`, the eager update's.

Numbers. Uncompiled (``compile=False``) the step performs exactly the eager update's
floating-point operations, and a run gives the eager update's numbers bit for bit
(``tests/test_fused_update.py`` checks it). Compiled, Inductor fuses and reorders the
elementwise and reduction arithmetic, so the numbers agree with the eager update only up
to float32 rounding (tolerance and its test: the same file). What stays exact either way:
the random streams (minibatch order, lookahead noise and subsamples are drawn eagerly,
in the eager update's order), the statistics' summation (float64, in order), the
non-finite checks (a step whose loss or gradient norm is not finite is never applied).

Parameters, Adam's moments and step count live in explicit tensors during one update and
are written back into the module and the optimiser's state at its end (or when it stops
with an error), so checkpoints, resume and ``optimizer.state_dict()`` are those of the
eager update. Every call reads them afresh from the module and the optimiser (and the
observation statistics), so a loaded checkpoint or changed parameters are always used; the
compiled step closes over constants only (hyper-parameters, network layout, the
lookahead's model), and TorchDynamo guards them by value.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from physafe.ppo.policy import ActorCritic, normalize_obs
from physafe.ppo.ppo import (
    STAT_KEYS,
    NonFiniteLossError,
    PPOHyperparameters,
    explained_variance,
    ppo_losses,
)

_ACTIVATIONS = {nn.Tanh: torch.tanh, nn.ReLU: torch.relu}  # what their forward calls


def _layout(mlp: nn.Sequential, index: dict[int, int]) -> tuple:
    """An MLP as a static tuple: ("linear", weight index, bias index) / ("act", name)."""
    out = []
    for layer in mlp:
        if type(layer) is nn.Linear and layer.bias is not None:
            out.append(("linear", index[id(layer.weight)], index[id(layer.bias)]))
        elif type(layer) in _ACTIVATIONS:
            out.append(("act", type(layer).__name__))
        else:
            raise ValueError(f"the fused update runs Linear/Tanh/ReLU MLPs; got {layer!r}")
    return tuple(out)


def _run_mlp(layout: tuple, params: list, x: torch.Tensor) -> torch.Tensor:
    """nn.Sequential's forward on explicit parameters (F.linear: what nn.Linear calls)."""
    for layer in layout:
        if layer[0] == "linear":
            x = F.linear(x, params[layer[1]], params[layer[2]])
        else:
            x = torch.tanh(x) if layer[1] == "Tanh" else torch.relu(x)
    return x


class FunctionalPolicy:
    """:class:`ActorCritic`'s methods on explicit parameter tensors.

    ``layout``: :meth:`FusedUpdate.layout` of the policy; ``params``: tensors in the
    policy's ``parameters()`` order; ``norm``: the observation normalisation's operands
    ``(mean, std)`` (:meth:`RunningNorm.operands`) or None where it is disabled.
    """

    actor_params = ActorCritic.actor_params
    distribution = ActorCritic.distribution
    value = ActorCritic.value
    cost_value = ActorCritic.cost_value

    def __init__(self, layout: dict, params: list, norm: tuple | None):
        run, lift = self._run_mlp, self._lift
        self._params = params
        self.log_std = lift(params[layout["log_std"]])
        self.actor = lambda x: run(layout["actor"], params, x)
        self.critic = lambda x: run(layout["critic"], params, x)
        self.cost_critic = None if layout["cost_critic"] is None else (
            lambda x: run(layout["cost_critic"], params, x))
        if norm is None:
            self.obs_norm = lambda x: x
        else:
            # a plain function of tensors and a float: it traces inside torch.compile (a
            # SimpleNamespace holder broke a transformed graph there)
            mean, std, clip = lift(norm[0]), lift(norm[1]), layout["clip"]
            self.obs_norm = lambda x: normalize_obs(x, mean, std, clip)

    # how the parameters are applied: one policy's (here), or S stacked policies'
    # (physafe.training.group.StackedPolicy: batched products, a seed dimension lifted)
    _run_mlp = staticmethod(_run_mlp)

    @staticmethod
    def _lift(t: torch.Tensor) -> torch.Tensor:
        """A per-policy vector (log-std, normalisation operands) as the MLPs' inputs
        broadcast it: unchanged for one policy."""
        return t

    def parameters(self):
        return iter(self._params)


def _check_optimizer(optimizer, params: list) -> dict:
    if type(optimizer) is not torch.optim.Adam or len(optimizer.param_groups) != 1:
        raise ValueError("the fused update runs torch.optim.Adam with one parameter group")
    group = optimizer.param_groups[0]
    if len(group["params"]) != len(params) or any(
            a is not b for a, b in zip(group["params"], params)):
        raise ValueError("the optimiser's parameters must be the policy's parameters(), "
                         "in that order")
    for key, allowed in (("weight_decay", 0), ("amsgrad", False), ("maximize", False),
                         ("capturable", False), ("differentiable", False)):
        if group.get(key) != allowed:
            raise ValueError(f"Adam {key} = {group.get(key)!r}: the fused update runs "
                             f"{key} = {allowed!r}")
    if group.get("fused"):
        raise ValueError("Adam fused = True rounds differently; use foreach (or the loop)")
    return group


class FusedUpdate:
    """:func:`~physafe.ppo.ppo.ppo_update` with each minibatch step as one function.

    ``hp``: the update's hyper-parameters; ``aux``: an auxiliary actor loss with the fused
    protocol (:class:`~physafe.safety.SafetyLookahead`: ``fused_supported``,
    ``fused_stat_names``, ``fused_inputs``, ``fused_loss_function``, ``fused_measuring``,
    ``fused_measure``) or
    None; ``cost_critic``: PPO-Lagrangian (pass ``cost_multiplier`` to each call).
    ``compile``: torch.compile the step (one graph; within float32 rounding of the eager
    update); False runs it uncompiled (the eager update's numbers bit for bit, slower).
    Call it as ``ppo_update`` without the hyper-parameters:
    ``fused(policy, optimizer, batch, generator, cost_multiplier=None)``.
    """

    _OPTIONS = {"cpp_wrapper": True}

    def __init__(self, hp: PPOHyperparameters, aux=None, *, cost_critic: bool = False,
                 compile: bool = True):
        if aux is not None and not getattr(aux, "fused_supported", False):
            raise ValueError(f"{type(aux).__name__}: not supported by the fused update "
                             "(use ppo_update)")
        self.hp, self.aux, self.cost_critic, self.compiled = hp, aux, cost_critic, compile
        self._aux_loss = None if aux is None else aux.fused_loss_function()
        self._aux_names = () if aux is None else tuple(aux.fused_stat_names)
        step = self._make_step()
        if compile:
            from physafe.dynamics.model import compile_with_fallback

            step = compile_with_fallback(step, options=self._OPTIONS)
        self._step = step

    @staticmethod
    def layout(policy: ActorCritic) -> dict:
        """The policy's structure as static values: for each MLP its layers (indices into
        ``parameters()``), the index of ``log_std``, the normalisation's clip, and each
        parameter's shape and offset in the flat vector the step works on."""
        params = list(policy.parameters())
        index = {id(p): i for i, p in enumerate(params)}
        sizes = [p.numel() for p in params]
        offsets = [sum(sizes[:i]) for i in range(len(sizes) + 1)]
        return {"actor": _layout(policy.actor, index), "critic": _layout(policy.critic, index),
                "cost_critic": None if policy.cost_critic is None
                else _layout(policy.cost_critic, index),
                "log_std": index[id(policy.log_std)], "clip": float(policy.obs_norm.clip),
                "shapes": tuple(tuple(p.shape) for p in params), "offsets": tuple(offsets)}

    @staticmethod
    def _split(layout: dict, flat: torch.Tensor) -> list:
        """Views of the flat vector in the parameters' shapes."""
        o = layout["offsets"]
        return [flat[o[i]:o[i + 1]].view(shape) for i, shape in enumerate(layout["shapes"])]

    def _make_step(self):
        hp, aux_loss, cost_critic = self.hp, self._aux_loss, self.cost_critic
        aux_names, split = self._aux_names, self._split
        max_norm = float(hp.max_grad_norm)

        def step(layout, w, avg, sq, batch, idx, norm, aux_inputs, cost_multiplier, adam):
            """One minibatch: flat (P,) parameters and Adam moments -> new ones, the
            statistics (K,) and flags (2,) bool (loss finite, gradient norm finite).

            batch: the update's (B, ...) tensors, idx (M,) the minibatch's rows;
            adam: (scalars, (beta1, beta2, eps)), scalars float64 (2,): the step's
            -lr / (1 - beta1^t) and sqrt(1 - beta2^t), computed as Adam computes them."""
            scalars, (beta1, beta2, eps) = adam
            mb = {k: v[idx] for k, v in batch.items()}

            def loss_fn(params):
                policy = FunctionalPolicy(layout, params, norm)
                terms = ppo_losses(policy, mb, hp, cost_multiplier if cost_critic else None)
                loss = terms["loss"]
                stats = [terms[k] for k in STAT_KEYS]
                if cost_critic:
                    stats.append(terms["cost_value_loss"])
                if aux_inputs is not None:
                    dist = terms["dist"]
                    aux, aux_stats = aux_loss(
                        policy, {**mb, "actor_mean": dist.loc, "actor_std": dist.scale},
                        aux_inputs)
                    loss = loss + aux
                    stats += [aux_stats[k] for k in aux_names] + [aux]
                return loss, (loss.detach(), torch.stack([s.detach() for s in stats]))

            # each parameter its own tensor (a copy: BLAS rounds some products of a view into
            # the flat vector differently, its memory aligned otherwise than a parameter's)
            params = [p.clone() for p in split(layout, w)]
            grads, (loss, stats) = torch.func.grad(loss_fn, has_aux=True)(params)
            grad = torch.cat([g.reshape(-1) for g in grads])
            # clip_grad_norm_: norm per parameter (vector_norm: the numbers of its
            # _foreach_norm, and a reduction Inductor compiles), their norm, the factor
            o = layout["offsets"]
            norms = [torch.linalg.vector_norm(grad[o[i]:o[i + 1]], 2.0)
                     for i in range(len(o) - 1)]
            total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
            coef = torch.clamp(max_norm / (total + 1e-6), max=1.0)
            grad = grad * coef
            # torch.optim.Adam (not capturable), elementwise, so one flat vector gives the
            # per-parameter numbers
            avg = torch.lerp(avg, grad, 1 - beta1)
            sq = torch.addcmul(sq * beta2, grad, grad, value=1 - beta2)
            denom = sq.sqrt() / scalars[1].to(sq.dtype) + eps
            # addcdiv(p, m, d, value=s) computes p + s * m / d, in this order
            w = w + (scalars[0].to(sq.dtype) * avg) / denom
            flags = torch.stack((torch.isfinite(loss), torch.isfinite(total)))
            return w, avg, sq, stats, flags

        return step

    def __call__(self, policy: ActorCritic, optimizer: torch.optim.Optimizer, batch: dict,
                 generator: torch.Generator, cost_multiplier: float | None = None
                 ) -> dict[str, float]:
        """One update on ``batch``, as :func:`~physafe.ppo.ppo.ppo_update` (same
        arguments without ``hp`` and the auxiliary loss, same returned statistics)."""
        hp, aux = self.hp, self.aux
        if (cost_multiplier is not None) != self.cost_critic:
            raise ValueError(f"cost_multiplier = {cost_multiplier!r}: this FusedUpdate was "
                             f"built with cost_critic = {self.cost_critic}")
        params = list(policy.parameters())
        group = _check_optimizer(optimizer, params)
        layout = self.layout(policy)  # read afresh: the policy may change between calls
        lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
        for name, value in (("lr", lr), ("beta1", beta1), ("beta2", beta2), ("eps", eps)):
            if isinstance(value, torch.Tensor):
                raise ValueError(f"Adam {name} as a tensor is not supported by the fused "
                                 "update")
        state = [optimizer.state[p] for p in params]
        if any(len(s) == 0 for s in state):  # Adam's own lazy initialisation
            for p, s in zip(params, state):
                s["step"] = torch.tensor(0.0, dtype=torch.float32)
                s["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                s["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        steps = {float(s["step"]) for s in state}
        if len(steps) != 1:
            raise ValueError(f"Adam step counts differ between parameters: {sorted(steps)}")
        step_count = steps.pop()
        with torch.no_grad():
            w = torch.cat([p.detach().reshape(-1) for p in params])
            avg = torch.cat([s["exp_avg"].reshape(-1) for s in state])
            sq = torch.cat([s["exp_avg_sq"].reshape(-1) for s in state])
            norm = policy.obs_norm.operands(batch["obs"].dtype) if policy.obs_norm.enabled \
                else None
        cm = None if cost_multiplier is None else torch.tensor(float(cost_multiplier),
                                                               dtype=torch.float64)
        size = batch["obs"].shape[0]
        mb_size = max(1, size // hp.num_minibatches)
        records: list = []  # per step: (stats tensor, eager aux stats, aux outside graph)
        count, stop = 0, False
        try:
            for _ in range(hp.update_epochs):
                order = torch.randperm(size, generator=generator,
                                       device="cpu").to(batch["obs"].device)
                for start in range(0, size - mb_size + 1, mb_size):
                    idx = order[start:start + mb_size]
                    aux_inputs, measured = None, {}
                    if aux is not None:
                        aux_inputs = aux.fused_inputs(batch, idx, w.dtype,
                                                      gather=not self.compiled)
                        if aux_inputs is None and aux.fused_measuring:
                            measured = aux.fused_measure(
                                FunctionalPolicy(layout, self._split(layout, w), norm),
                                batch, idx)
                    t = step_count + count + 1
                    scalars = torch.tensor([(lr / (1 - beta1 ** t)) * -1,
                                            (1 - beta2 ** t) ** 0.5], dtype=torch.float64)
                    new_w, new_avg, new_sq, stats, flags = self._step(
                        layout, w, avg, sq, batch, idx, norm, aux_inputs, cm,
                        (scalars, (beta1, beta2, eps)))
                    loss_ok, grad_ok = flags.tolist()
                    if not (loss_ok and grad_ok):
                        self._raise(stats, aux_inputs, loss_ok)
                    w, avg, sq = new_w, new_avg, new_sq
                    count += 1
                    records.append((stats, measured, aux_inputs is None))
                    if hp.target_kl is not None and float(stats[3]) > hp.target_kl:
                        stop = True
                        break
                if stop:
                    break
        finally:  # the steps taken so far, as the eager update leaves them
            self._write_back(layout, params, state, w, avg, sq, step_count + count)
        out = self._averages(records)
        out["explained_variance"] = explained_variance(batch["values"], batch["returns"])
        out["minibatch_updates"] = float(count)
        return out

    def _names(self, aux_in_graph: bool) -> list[str]:
        names = list(STAT_KEYS) + (["cost_value_loss"] if self.cost_critic else [])
        if aux_in_graph:
            names += list(self._aux_names) + ["aux_actor_loss"]
        return names

    def _averages(self, records: list) -> dict[str, float]:
        """Means over the steps as ppo_update forms them (float64 sums, in step order)."""
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        values = torch.stack([r[0] for r in records]).tolist() if records else []
        for row, (_, measured, eager_aux) in zip(values, records):
            names = self._names(not eager_aux)
            stats = dict(zip(names, row))
            if self.aux is not None and eager_aux:  # lam = 0: measured (or not), zero loss
                stats.update(measured)
                stats["aux_actor_loss"] = 0.0
            for k, v in stats.items():
                sums[k] = sums.get(k, 0.0) + v
                counts[k] = counts.get(k, 0) + 1
        return {k: v / counts[k] for k, v in sums.items()}

    def _raise(self, stats, aux_inputs, loss_ok) -> None:
        named = dict(zip(self._names(aux_inputs is not None), stats.tolist()))
        if not loss_ok:
            aux = named.get("aux_actor_loss", 0.0 if self.aux is not None else None)
            raise NonFiniteLossError(
                f"non-finite loss (policy_gradient_loss={named['policy_gradient_loss']}, "
                f"value_loss={named['value_loss']}, aux={aux}): stopping; the last good "
                "checkpoint is kept")
        raise NonFiniteLossError("non-finite gradient (the total norm of the gradients "
                                 "is non-finite): stopping; the last good checkpoint is kept")

    @classmethod
    def _write_back(cls, layout, params, state, w, avg, sq, step_count: float) -> None:
        with torch.no_grad():
            for p, new in zip(params, cls._split(layout, w)):
                p.copy_(new)
        for s, a, q in zip(state, cls._split(layout, avg), cls._split(layout, sq)):
            s["exp_avg"], s["exp_avg_sq"] = a.clone(), q.clone()
            s["step"] = torch.tensor(float(step_count), dtype=torch.float32)
