"""The one-environment rollout (the paper's setup) with the env stepped in Python floats.

:func:`~physafe.training.trainer.collect_rollout` costs ~0.5 ms per step with one
environment, almost all of it per-call overhead of small tensor operations (the env's
compiled step, two MLPs on one row, the sample, the state and reference window the safety
loss stores, the done checks). :func:`collect_rollout_scalar` fills the same buffer with:

* the environment stepped by :class:`~physafe.envs.scalar.ScalarStepper` (the one
  integrator and task functions, on floats);
* per step only what the next step needs from the policy: the action mean and the sample,
  through :class:`~physafe.ppo.sampler.RolloutSampler` (the same operations and the same
  draws from torch's global generator, so the random stream is that of the tensor path);
* everything else once per rollout on the whole (T, obs_dim) batch: values, cost values,
  the truncation bootstraps, log-probabilities, and the buffer writes.

Numbers: the env's arithmetic is float64 (the batched env's float32 in training), and a
batched matrix product rounds differently from T one-row products (the values), so a
rollout equals the tensor path's within float rounding, not bit for bit
(``tests/test_rollout_fast.py`` states and checks the tolerance); the RNG streams (torch's
global generator, the env's reset generator) are consumed exactly as there.
"""

from __future__ import annotations

import numpy as np
import torch

from physafe.envs.scalar import ScalarStepper
from physafe.ppo import ActorCritic, RolloutBuffer
from physafe.ppo.sampler import RolloutSampler


def collect_rollout_scalar(env, policy: ActorCritic, buffer: RolloutBuffer,
                           obs: torch.Tensor, start: torch.Tensor, gamma: float,
                           window_length: int | None = None, returns: list | None = None,
                           costs: list | None = None, shield=None,
                           shield_counts: dict | None = None, store_executed: bool = True):
    """:func:`~physafe.training.trainer.collect_rollout` for an ``env`` that
    :func:`~physafe.envs.scalar.scalar_supported` accepts; the same arguments, buffer
    fields, episode lists and returned ``(obs, start)`` (obs (1, obs_dim), start (1,)).
    With a ``shield`` (no delay: the plant has none here) each proposal passes
    ``shield.filter`` from the float state the env steps from (noise-free: what the sensors
    report), as the tensor path's ``filter_batch`` does."""
    sim = ScalarStepper(env)
    sampler = RolloutSampler(policy, 1)
    steps = buffer.num_steps
    observations, means, actions = [], [], []
    rewards, step_costs = np.empty(steps), np.empty(steps)
    states = np.empty((steps, 4)) if window_length is not None else None
    windows = np.empty((steps, window_length)) if window_length is not None else None
    ends, final_obs = [], []  # steps where an episode ended (truncation), its last obs
    dones = torch.zeros(steps, 1, device="cpu")  # CPU only (explicit: any default device)
    with torch.no_grad():
        for t in range(steps):
            observations.append(obs)
            if window_length is not None:
                states[t] = sim.x
                windows[t] = sim.window(window_length)
            mean = sampler.mean(sampler.normalize(obs))
            action = sampler.sample(mean)
            means.append(mean)
            a0, a1 = action[0].tolist()
            if shield is not None:
                safe, info = shield.filter(sim.x, (a0, a1))
                if info["intervened"]:
                    shield_counts["interventions"] += 1
                    a0, a1 = float(safe[0]), float(safe[1])
                    if store_executed:
                        action = torch.tensor([[a0, a1]], dtype=action.dtype, device="cpu")
            actions.append(action)
            o, rewards[t], step_costs[t], truncated = sim.step(a0, a1)
            obs = torch.from_numpy(o)[None]
            if truncated:  # a time limit: bootstrapped from the final obs (below)
                ends.append(t)
                final_obs.append(obs)
                dones[t] = 1.0
                if returns is not None:
                    returns.append(float(np.float32(sim.ret)))  # the env's dtype, as there
                if costs is not None:
                    costs.append(float(np.float32(sim.cost)))
                sim.reset()
                obs = torch.from_numpy(sim.observation())[None]
        sim.sync()
        obs_all = torch.stack(observations)  # (T, 1, obs_dim)
        z = sampler.normalize(obs_all[:, 0])
        reward = torch.from_numpy(rewards).to(buffer.rewards.dtype)[:, None]
        if ends:
            idx = torch.tensor(ends, device="cpu")
            final_z = sampler.normalize(torch.cat(final_obs))
            reward[idx, 0] = reward[idx, 0] + gamma * sampler.value(final_z)
        buffer.obs.copy_(obs_all)
        buffer.actions.copy_(torch.stack(actions))
        buffer.values.copy_(sampler.value(z)[:, None])
        buffer.rewards.copy_(reward)
        buffer.costs.copy_(torch.from_numpy(step_costs)[:, None])
        if buffer.cost_values is not None:
            buffer.cost_values.copy_(sampler.cost_value(z)[:, None])
            buffer.cost_bootstrap.zero_()
            if ends:
                buffer.cost_bootstrap[idx, 0] = gamma * sampler.cost_value(final_z)
        if window_length is not None:
            buffer.extras["physical_state"].copy_(torch.from_numpy(states)[:, None])
            buffer.extras["reference_window"].copy_(torch.from_numpy(windows)[:, None])
        buffer.logprobs.copy_(sampler.log_prob(torch.stack(actions), torch.stack(means)))
        buffer.starts[0] = start
        buffer.starts[1:] = dones[:-1]
    return obs, dones[-1].clone()
