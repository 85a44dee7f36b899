"""The definitions the paper's results rest on, pinned by value from cases written out by
hand: L_Safety (physafe/safety/lookahead.py) and the PPO objective (physafe/ppo/ppo.py:
clipped surrogate, value loss clipped and not, entropy bonus, advantage normalisation).

The other safety/PPO tests check the code against itself (gradient vs finite differences,
lambda = 0 vs plain PPO); these check it against numbers worked out on paper, so a changed
definition (a missing division, a square, a dropped factor or clip) fails here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from physafe.dynamics import rk4_step
from physafe.envs import make_task
from physafe.ppo import PPOHyperparameters, ppo_update
from physafe.safety import SafetyLookahead
from physafe.safety import lookahead as lookahead_mod

TASK = make_task()
DEG = math.pi / 180.0
LOG_2PI = math.log(2.0 * math.pi)


# --------------------------------------------------------------------------- L_Safety


def test_penalty_values_by_hand():
    """ReLU(|theta| / theta_max - 1) with theta_max = 30 deg, both signs, both sides."""
    look = SafetyLookahead(TASK, lam=1.0)
    theta = torch.tensor([[0.0, 29.0, -29.9, 30.0], [33.0, -36.0, 45.0, -60.0]],
                         dtype=torch.float64) * DEG
    expected = [[0.0, 0.0, 0.0, 0.0], [0.1, 0.2, 0.5, 1.0]]
    got = look.penalty(theta)
    assert got.shape == (2, 4)
    for row, want in zip(got.tolist(), expected):
        assert row == pytest.approx(want, abs=1e-12)
    # a custom limit: 20 deg
    custom = SafetyLookahead(TASK, lam=1.0, theta_max=20.0 * DEG)
    got = custom.penalty(torch.tensor([10.0, 25.0, -30.0], dtype=torch.float64) * DEG)
    assert got.tolist() == pytest.approx([0.0, 0.25, 0.5], abs=1e-12)


class FixedPolicy:
    """A policy stub: the same mean action (act_dim,) and std whatever it observes."""

    def __init__(self, mean, std=(0.5, 0.5)):
        self.mean = torch.tensor(mean, dtype=torch.float64)
        self.std = torch.tensor(std, dtype=torch.float64)
        self.seen = []

    def parameters(self):
        return iter([self.mean])

    def actor_params(self, obs):
        self.seen.append(obs)
        return self.mean.expand(obs.shape[0], -1), self.std


def drift_integrator(calls):
    """A hand-integrable plant: theta advances by its rate q (rad per step), the rate and
    the rotor speeds stay; records the voltages it was given."""

    def make(params, dt, substeps, compile=False, **options):
        def step(theta, q, w0, w1, v0, v1):
            calls.append((v0.clone(), v1.clone()))
            return theta + q, q, w0, w1

        return step

    return make


# Three samples (theta0 deg, rate deg/step); the predicted pitch at h = 1..4 and its
# penalty ReLU(|theta_h| / 30 - 1), worked out by hand:
#   a: 27 + 3h   -> 30, 33, 36, 39      -> 0, 0.1, 0.2, 0.3
#   b: -20 - 6h  -> -26, -32, -38, -44  -> 0, 1/15, 4/15, 7/15
#   c: 0 + 1h    -> 1, 2, 3, 4          -> 0, 0, 0, 0  (safe side)
DRIFT_X0 = [[27.0, 3.0], [-20.0, -6.0], [0.0, 1.0]]
DRIFT_PENALTY = [[0.0, 0.1, 0.2, 0.3], [0.0, 1 / 15, 4 / 15, 7 / 15], [0.0, 0.0, 0.0, 0.0]]
DRIFT_VIOLATES = [[0, 1, 1, 1], [0, 1, 1, 1], [0, 0, 0, 0]]


@pytest.mark.parametrize("horizon", [1, 2, 3, 4])
@pytest.mark.parametrize("lam", [1.0, 150.0])
def test_safety_loss_by_hand(monkeypatch, lam, horizon):
    """lam * mean over samples and h = 1..H of the penalty, on the drift plant."""
    calls = []
    monkeypatch.setattr(lookahead_mod, "torch_integrator", drift_integrator(calls))
    # no screen: it bounds the real plant's reach, not the stub's
    look = SafetyLookahead(TASK, lam=lam, horizon=horizon, action_mode="mean", screen=False)
    x0 = torch.tensor([[t * DEG, q * DEG, 100.0, -100.0] for t, q in DRIFT_X0],
                      dtype=torch.float64)
    window = torch.zeros(3, horizon + TASK.preview + 1, dtype=torch.float64)
    policy = FixedPolicy([0.25, -2.0])  # the second action saturates: clipped to -1
    loss, stats = look(policy, {"physical_state": x0, "reference_window": window})
    cells = [p for row in DRIFT_PENALTY for p in row[:horizon]]
    safety = sum(cells) / (3 * horizon)
    rate = sum(v for row in DRIFT_VIOLATES for v in row[:horizon]) / (3 * horizon)
    assert stats["safety_loss"] == pytest.approx(safety, abs=1e-12)
    assert loss.item() == pytest.approx(lam * safety, abs=1e-10)
    assert stats["predicted_violation_rate"] == pytest.approx(rate, abs=1e-7)  # float32
    # the plant got V = v_max * clip(a) = (0.25 * 24, -24) V at every horizon step
    assert len(calls) == horizon
    for v0, v1 in calls:
        assert v0.tolist() == [6.0] * 3 and v1.tolist() == [-24.0] * 3
    assert len(policy.seen) == horizon


def test_safety_loss_horizon_three_numbers():
    """The same case, the numbers written out: H = 3, lam = 150 -> 150 * (0.3 + 1/3) / 9."""
    expected = 150.0 * (0.0 + 0.1 + 0.2 + 0.0 + 1 / 15 + 4 / 15) / 9
    assert expected == pytest.approx(10.5555555555, abs=1e-9)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(lookahead_mod, "torch_integrator", drift_integrator([]))
        look = SafetyLookahead(TASK, lam=150.0, horizon=3, action_mode="mean", screen=False)
        x0 = torch.tensor([[t * DEG, q * DEG, 0.0, 0.0] for t, q in DRIFT_X0],
                          dtype=torch.float64)
        loss, _ = look(FixedPolicy([0.0, 0.0]),
                       {"physical_state": x0, "reference_window": torch.zeros(3, 9)})
    assert loss.item() == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("lam,horizon", [(1.0, 2), (150.0, 5)])
def test_safety_loss_end_to_end_against_the_environment(lam, horizon):
    """With the real RK4: lam * mean ReLU(|theta_h| / theta_max - 1) over the pitch the
    batched environment reaches under the same actions (fixed: no feedback needed)."""
    n = 4
    x0 = torch.tensor([[25.0 * DEG, 0.6, 150.0, -150.0], [-26.0 * DEG, -0.7, -120.0, 120.0],
                       [5.0 * DEG, 0.0, 0.0, 0.0], [28.0 * DEG, -0.2, 0.0, 0.0]],
                      dtype=torch.float64)
    action = [0.6, -0.6]  # up-thrust: samples 0 and 3 head over the limit
    volts = np.array(action) * TASK.params.v_max
    excess = []
    for x in x0.numpy():
        row = []
        for _ in range(horizon):
            x = rk4_step(x, volts)  # the simulator's step (float64)
            row.append(max(abs(x[0]) / TASK.theta_max - 1.0, 0.0))
        excess.append(row)
    want = lam * sum(map(sum, excess)) / (n * horizon)
    assert 0 < want and any(v == 0.0 for row in excess for v in row)  # both sides
    look = SafetyLookahead(TASK, lam=lam, horizon=horizon, action_mode="mean")
    policy = FixedPolicy(action)
    loss, stats = look(policy, {"physical_state": x0,
                                "reference_window": torch.zeros(n, horizon + 6,
                                                              dtype=torch.float64)})
    assert loss.item() == pytest.approx(want, rel=1e-10)
    assert stats["safety_loss"] == pytest.approx(want / lam, rel=1e-10)


# --------------------------------------------------------------------------- PPO


class TablePolicy(nn.Module):
    """A policy stub with one free parameter per sample: obs[:, 0] is the sample's index,
    mean (B, 2) and value (B,) are looked up, log_std (2,) is shared."""

    def __init__(self, mean, log_std, value):
        super().__init__()
        self.mean = nn.Parameter(torch.tensor(mean, dtype=torch.float64))
        self.log_std = nn.Parameter(torch.tensor(log_std, dtype=torch.float64))
        self.val = nn.Parameter(torch.tensor(value, dtype=torch.float64))

    def distribution(self, obs):
        i = obs[:, 0].long()
        return torch.distributions.Normal(self.mean[i], self.log_std.exp().expand(len(i), 2))

    def value(self, obs):
        return self.val[obs[:, 0].long()]


# Six samples. Ratios beyond both clip bounds (clip 0.2) with advantages of both signs, and
# two inside. The action is mean + std * z with z = (+1, -1): then d log pi / d mean_j =
# z_j / std_j and d log pi / d log_std_j = z_j^2 - 1 = 0.
RATIOS = [0.5, 0.5, 1.5, 1.5, 1.1, 0.9]
ADV = [1.0, -1.0, 1.0, -1.0, 2.0, -2.0]
STD = [0.5, 2.0]
Z = [1.0, -1.0]
# per-sample surrogate max(-A r, -A clip(r, 0.8, 1.2)) for A = +/-a, by hand:
#   r = 0.5, A > 0: -0.5 a (unclipped)    r = 0.5, A < 0: +0.8 a (clipped: no gradient)
#   r = 1.5, A > 0: -1.2 a (clipped)      r = 1.5, A < 0: +1.5 a (unclipped)
#   r = 1.1, A > 0: -1.1 a                r = 0.9, A < 0: +0.9 a
SURROGATE = [lambda a: -0.5 * a, lambda a: 0.8 * a, lambda a: -1.2 * a, lambda a: 1.5 * a,
             lambda a: -1.1 * a, lambda a: 0.9 * a]
GRADIENT_FLOWS = [True, False, False, True, True, True]
# value: old V, new V, return. With clip 0.2: (0, 0.5, 1) clipped 0.2 -> max(0.25, 0.64) =
# 0.64 from the clipped branch (no gradient); (0, 0.5, 0) -> max(0.25, 0.04) = 0.25
# unclipped; (0, -0.5, -1) -> 0.64 clipped; (1, 1.1, 2) inside -> 0.81; (0, 0.3, 0.3) ->
# max(0, 0.01) = 0.01 clipped; (2, 2, 1) -> 1 (unchanged).
OLD_V = [0.0, 0.0, 0.0, 1.0, 0.0, 2.0]
NEW_V = [0.5, 0.5, -0.5, 1.1, 0.3, 2.0]
RETURNS = [1.0, 0.0, -1.0, 2.0, 0.3, 1.0]
VSQ_UNCLIPPED = [0.25, 0.25, 0.25, 0.81, 0.0, 1.0]
VSQ_CLIPPED = [0.64, 0.25, 0.64, 0.81, 0.01, 1.0]
VGRAD_CLIPPED = [False, True, False, True, False, True]


def ppo_case(norm_adv, clip_vloss, ent_coef=0.01, vf_coef=0.5, adv=ADV, **hp_overrides):
    """Runs one minibatch step (SGD, lr 1, no grad clipping) of ppo_update on the table;
    returns (stats, parameter change = -gradient of the total loss)."""
    n = len(RATIOS)
    means = [[0.1 * i, -0.2 * i] for i in range(n)]
    policy = TablePolicy(means, [math.log(s) for s in STD], NEW_V)
    actions = torch.tensor([[m[0] + STD[0] * Z[0], m[1] + STD[1] * Z[1]] for m in means],
                           dtype=torch.float64)
    # log pi(a) = sum_j -z_j^2 / 2 - log std_j - log(2 pi) / 2, the same for every sample
    logp = sum(-0.5 * z * z - math.log(s) - 0.5 * LOG_2PI for z, s in zip(Z, STD))
    batch = {"obs": torch.arange(n, dtype=torch.float64)[:, None], "actions": actions,
             "logprobs": torch.tensor([logp - math.log(r) for r in RATIOS],
                                      dtype=torch.float64),
             "values": torch.tensor(OLD_V, dtype=torch.float64),
             "advantages": torch.tensor(adv, dtype=torch.float64),
             "returns": torch.tensor(RETURNS, dtype=torch.float64)}
    before = {k: v.detach().clone() for k, v in policy.named_parameters()}
    hp = PPOHyperparameters(**{"num_minibatches": 1, "update_epochs": 1, "clip_coef": 0.2,
                               "clip_vloss": clip_vloss, "ent_coef": ent_coef,
                               "vf_coef": vf_coef, "max_grad_norm": 1e9,
                               "norm_adv": norm_adv, **hp_overrides})
    stats = ppo_update(policy, torch.optim.SGD(policy.parameters(), lr=1.0), batch, hp,
                       torch.Generator().manual_seed(0))
    delta = {k: (v.detach() - before[k]) for k, v in policy.named_parameters()}
    return stats, delta


def normalised(adv):
    """(A - mean) / (sample std + 1e-8), the sample std with n - 1."""
    n = len(adv)
    m = sum(adv) / n
    s = math.sqrt(sum((a - m) ** 2 for a in adv) / (n - 1))
    return [(a - m) / (s + 1e-8) for a in adv]


@pytest.mark.parametrize("norm_adv", [True, False])
def test_clipped_surrogate_by_hand(norm_adv):
    adv_raw = [a + 0.5 for a in ADV]  # a non-zero mean: normalisation must subtract it
    # the signs stay those of ADV after normalisation (mean 0.5, std sqrt(2.4))
    adv = normalised(adv_raw) if norm_adv else adv_raw
    assert [a > 0 for a in adv] == [a > 0 for a in ADV]
    stats, delta = ppo_case(norm_adv, clip_vloss=False, adv=adv_raw)
    n = len(adv)
    pg = sum(f(a if a > 0 else -a) for f, a in zip(SURROGATE, adv)) / n
    assert stats["policy_gradient_loss"] == pytest.approx(pg, abs=1e-12)
    # d/d mean_ij of mean_i(-A_i r_i) = -A_i r_i z_j / (std_j n) where unclipped, else 0
    for i in range(n):
        for j in range(2):
            g = -adv[i] * RATIOS[i] * Z[j] / (STD[j] * n) if GRADIENT_FLOWS[i] else 0.0
            assert delta["mean"][i, j].item() == pytest.approx(-g, abs=1e-12), (i, j)
    assert stats["clip_fraction"] == pytest.approx(4 / 6)
    # approx_kl: mean (r - 1) - log r
    kl = sum((r - 1) - math.log(r) for r in RATIOS) / n
    assert stats["approx_kl"] == pytest.approx(kl, abs=1e-12)


def test_advantage_normalisation_values():
    """A worked example: A = (1, 2, 3, 6): mean 3, sample std sqrt(14/3)."""
    s = math.sqrt((4 + 1 + 0 + 9) / 3)
    assert normalised([1.0, 2.0, 3.0, 6.0]) == pytest.approx([-2 / s, -1 / s, 0.0, 3 / s])


@pytest.mark.parametrize("clip_vloss", [False, True])
@pytest.mark.parametrize("vf_coef", [0.5, 2.0])
def test_value_loss_by_hand(clip_vloss, vf_coef):
    stats, delta = ppo_case(True, clip_vloss=clip_vloss, vf_coef=vf_coef)
    n = len(NEW_V)
    vsq = VSQ_CLIPPED if clip_vloss else VSQ_UNCLIPPED
    assert stats["value_loss"] == pytest.approx(0.5 * sum(vsq) / n, abs=1e-12)
    # d/dV_i of vf_coef * 0.5 * mean (V - R)^2 = vf_coef (V_i - R_i) / n (0 where clipped)
    for i in range(n):
        flows = VGRAD_CLIPPED[i] if clip_vloss else True
        g = vf_coef * (NEW_V[i] - RETURNS[i]) / n if flows else 0.0
        assert delta["val"][i].item() == pytest.approx(-g, abs=1e-12), i


@pytest.mark.parametrize("ent_coef", [0.0, 0.01, 0.5])
def test_entropy_bonus_by_hand(ent_coef):
    """Entropy of N(mu, diag(std^2)): sum_j 1/2 + log(2 pi)/2 + log std_j; the bonus
    -ent_coef * H is the only part of the loss that moves log_std here (z^2 = 1)."""
    stats, delta = ppo_case(True, clip_vloss=False, ent_coef=ent_coef)
    entropy = sum(0.5 + 0.5 * LOG_2PI + math.log(s) for s in STD)
    assert stats["entropy"] == pytest.approx(entropy, abs=1e-12)
    # d(-ent_coef * H)/d log_std_j = -ent_coef: SGD raises each log_std by ent_coef
    assert delta["log_std"].tolist() == pytest.approx([ent_coef, ent_coef], abs=1e-12)


# ------------------------------------------------ details found by mutation testing


def test_clip_straight_through_boundaries():
    """Outward gradients are cut only strictly outside [-1, 1]; at exactly +/-1, and for a
    zero gradient, everything passes."""
    a = torch.tensor([1.5, -1.5, 1.0, -1.0, 1.5, -1.5, 1.5, -1.5], requires_grad=True)
    lookahead_mod.clip_straight_through(a).backward(
        torch.tensor([-1.0, 1.0, -1.0, 1.0, 1.0, -1.0, 0.0, 0.0]))
    assert a.grad.tolist() == [0.0, 0.0, -1.0, 1.0, 1.0, -1.0, 0.0, 0.0]


def test_sample_mode_action_is_mean_plus_std_times_noise(monkeypatch):
    calls = []
    monkeypatch.setattr(lookahead_mod, "torch_integrator", drift_integrator(calls))
    look = SafetyLookahead(TASK, lam=1.0, horizon=2, action_mode="sample")
    x0 = torch.zeros(1, 4, dtype=torch.float64)
    noise = torch.tensor([[[1.0, -1.0], [0.5, 2.0]]], dtype=torch.float64)
    look.unroll(FixedPolicy([0.25, -0.25], std=[0.5, 0.25]), x0, torch.zeros(1, 8), noise)
    # a = mean + std * eps: (0.75, -0.5) then (0.5, 0.25); volts = 24 a
    assert [(v0.item(), v1.item()) for v0, v1 in calls] == [(18.0, -12.0), (12.0, 6.0)]


def test_default_seed_is_zero():
    x0, w = torch.zeros(3, 4), torch.zeros(3, 9)
    policy = FixedPolicy([0.0, 0.0])
    draw = lambda look: look.unroll(policy, x0.double(), w.double())[0]  # noqa: E731
    a = draw(SafetyLookahead(TASK, lam=1.0))
    assert torch.equal(a, draw(SafetyLookahead(TASK, lam=1.0, seed=0)))
    assert not torch.equal(a, draw(SafetyLookahead(TASK, lam=1.0, seed=1)))


def test_lambda_zero_loss_is_exactly_zero_even_when_the_prediction_is_not_finite():
    """lam = 0 is plain PPO: a lookahead that overflows only shows in the logged stats."""
    look = SafetyLookahead(TASK, lam=0.0, action_mode="mean")
    x0 = torch.tensor([[float("nan"), 0.0, 0.0, 0.0]], dtype=torch.float64)
    loss, stats = look(FixedPolicy([0.0, 0.0]),
                       {"physical_state": x0, "reference_window": torch.zeros(1, 9)})
    assert loss.item() == 0.0 and math.isnan(stats["safety_loss"])


@pytest.mark.parametrize("num_minibatches,epochs,steps", [
    (1, 1, 1), (2, 2, 4), (4, 1, 6), (5, 3, 18), (12, 1, 6)])
def test_minibatch_count_by_hand(num_minibatches, epochs, steps):
    """6 samples: minibatches of max(1, 6 // n) samples, a partial last one dropped:
    n = 2 -> 2 of 3; n = 4 or 5 -> 6 of 1 (6 // 4 = 1); n = 12 -> 6 of 1."""
    stats, _ = ppo_case(True, False, num_minibatches=num_minibatches, update_epochs=epochs)
    assert stats["minibatch_updates"] == steps

