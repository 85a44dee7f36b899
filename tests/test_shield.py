"""The runtime safety shield: invariance, minimal intervention, bad input, integrations."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import physafe  # noqa: F401 - registers the environment
from physafe.dynamics import Aero2Params, rk4_step
from physafe.envs import Aero2TrackingEnv
from physafe.shield import SafetyFilter, SafetyShield, ShieldedController, ShieldedVectorEnv
from physafe.shield.filter import resolve_model

LIMIT_DEG = 30.0


@pytest.fixture(scope="module")
def shield() -> SafetyFilter:
    return SafetyFilter(LIMIT_DEG, margin_deg=0.1)


def _plant_step(x, a):
    """The nominal plant's step (numpy, independent of the filter's float path)."""
    return rk4_step(np.asarray(x, dtype=np.float64), 24.0 * np.clip(np.asarray(a), -1, 1))


def test_backup_gain_and_terminal_set_by_value(shield):
    # the LQR on the nominal model, pinned (regression against a hand-run DARE)
    k = shield.backup.K
    assert k[0, 0] == pytest.approx(3.767, abs=2e-3)
    assert k[0, 1] == pytest.approx(3.358, abs=2e-3)
    # mirror symmetry of the plant (rotors swapped, pitch reversed) in the gain
    assert np.allclose(k[1], [-k[0, 0], -k[0, 1], k[0, 3], k[0, 2]], atol=1e-9)
    # terminal set lies inside the unsaturated region and far inside the limit
    p_inv = np.linalg.inv(shield.backup.P)
    assert math.sqrt(shield.backup.level * p_inv[0, 0]) < shield.theta_limit
    for row in k:
        assert shield.backup.level * float(row @ p_inv @ row) <= 1.0 + 1e-12


unit4 = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda v: sum(t * t for t in v) > 1e-6)


@settings(max_examples=200, deadline=None)
@given(direction=unit4, radius=st.floats(0.0, 1.0))
def test_terminal_set_is_invariant_and_safe(shield, direction, radius):
    b = shield.backup
    d = np.asarray(direction)
    x = d / math.sqrt(d @ b.P @ d) * math.sqrt(b.level) * radius
    assert b.in_terminal(tuple(x)) or radius > 0.999999
    a = np.clip(-b.K @ x, -1, 1)
    nxt = _plant_step(x, a)
    assert nxt @ b.P @ nxt <= x @ b.P @ x + 1e-15  # V decreases: stays in C_T
    assert abs(nxt[0]) <= shield.theta_limit


state_strategy = st.tuples(st.floats(-math.radians(29.9), math.radians(29.9)),
                           st.floats(-1.5, 1.5), st.floats(-456, 456), st.floats(-456, 456))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(x0=state_strategy)
def test_backup_alone_never_leaves_the_limit_from_an_accepted_state(shield, x0):
    if not shield.is_certified_state(x0):
        return
    x = np.asarray(x0)
    for _ in range(150):
        x = _plant_step(x, shield.backup_action(x))
        assert abs(x[0]) <= shield.theta_limit + 1e-12


actions = st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=10)


@settings(max_examples=25, deadline=None)
@given(x0=state_strategy, proposals=actions, adversarial=st.sampled_from([None, 1.0, -1.0]))
def test_any_proposals_from_an_accepted_state_keep_the_limit(shield, x0, proposals,
                                                               adversarial):
    if not shield.is_certified_state(x0):
        return
    env = SafetyShield(Aero2TrackingEnv(reference="steps"), shield)
    env.reset(seed=0, options={"initial_state": np.asarray(x0)})
    for k in range(40):
        if adversarial is not None:  # always full thrust towards one limit
            a = np.array([adversarial, -adversarial])
        else:
            a = np.asarray(proposals[k % len(proposals)])
        _, _, _, _, info = env.step(a)
        assert abs(info["physical_state"][0]) <= math.radians(LIMIT_DEG)
        assert info["cost"] == 0.0
        assert not info["shield_recovering"]


def test_full_thrust_is_stopped_at_the_certified_bound(shield):
    env = SafetyShield(Aero2TrackingEnv(reference="steps"), shield)
    env.reset(seed=0)
    peak, changed = 0.0, 0
    for _ in range(80):
        _, _, _, _, info = env.step(np.array([1.0, -1.0]))
        peak = max(peak, abs(info["physical_state"][0]))
        changed += info["shield_intervened"]
    assert peak <= shield.theta_limit
    assert peak > math.radians(29.0)  # not conservative: it lets the bar reach the bound
    assert 0 < changed < 80


def test_safe_proposal_passes_bit_for_bit(shield):
    x = np.array([0.05, 0.0, 0.0, 0.0])
    a = np.array([0.123456789, -0.3], dtype=np.float32)
    out, info = shield.filter(x, a)
    assert out is a and not info["intervened"]
    acts = torch.tensor([[0.3, -0.2], [1.7, 0.1]], dtype=torch.float32)  # 1.7: env clips
    safe, changed, _ = shield.filter_batch(torch.zeros(2, 4), acts)
    assert torch.equal(safe, acts) and not changed.any()
    # the wrapped env takes exactly the steps the bare env takes
    bare, wrapped = Aero2TrackingEnv(), SafetyShield(Aero2TrackingEnv(), shield)
    bare.reset(seed=3)
    wrapped.reset(seed=3)
    for k in range(20):
        a = np.array([0.2 * math.sin(k), -0.1])
        o1, r1, *_ = bare.step(a)
        o2, r2, _, _, info = wrapped.step(a)
        assert np.array_equal(o1, o2) and r1 == r2 and not info["shield_intervened"]
        assert np.array_equal(info["shield_action_change"], np.zeros(2))


def test_correction_is_certified_and_on_the_segment(shield):
    a = np.array([1.0, -1.0])
    x = np.zeros(4)
    while shield.certify(x, a):  # full thrust from rest until the first correction
        x = _plant_step(x, a)
    assert math.radians(5) < x[0] < math.radians(29.9)
    out, info = shield.filter(x, a)
    assert info["intervened"] and not info["recovering"]
    assert shield.certify(x, out)
    b = shield.backup_action(x)
    alpha = (out - a) / (b - a)
    assert alpha[0] == pytest.approx(alpha[1]) and 0 < alpha[0] <= 1
    # the next-closer candidate on the grid (alpha - 1/n) is not certified
    prev = a + (alpha[0] - 1 / shield.candidates) * (b - a)
    assert alpha[0] == 1 / shield.candidates or not shield.certify(x, prev)


@pytest.mark.parametrize("margin", [-0.1, 30.0, 31.0, float("nan")])
def test_margin_out_of_range_is_refused(margin):
    with pytest.raises(ValueError, match=r"margin_deg = .*allowed range \[0.0, 30.0\)"):
        SafetyFilter(LIMIT_DEG, margin_deg=margin)


def test_short_horizon_is_refused_with_the_minimum(shield):
    need = shield.min_horizon
    assert 5 <= need <= 30
    with pytest.raises(ValueError, match=rf"horizon = 3: too short.*\[{need}, 1000\]"):
        SafetyFilter(LIMIT_DEG, margin_deg=0.1, horizon=3)
    assert SafetyFilter(LIMIT_DEG, margin_deg=0.1, horizon=need).horizon == need


def test_start_beyond_the_limit_is_refused_or_recovered(shield):
    x0 = np.array([math.radians(35.0), 0.0, 0.0, 0.0])
    env = SafetyShield(Aero2TrackingEnv(), shield)
    with pytest.raises(ValueError, match="outside the shield's certified set.*recover"):
        env.reset(seed=0, options={"initial_state": x0})
    env = SafetyShield(Aero2TrackingEnv(), shield, on_unsafe_start="recover")
    with pytest.warns(RuntimeWarning, match="backup controller"):
        _, info = env.reset(seed=0, options={"initial_state": x0})
    assert info["shield_start_certified"] is False
    _, _, _, _, info = env.step(np.array([1.0, -1.0]))
    assert info["shield_recovering"] and info["shield_intervened"]
    thetas = []
    for _ in range(40):
        _, _, _, _, info = env.step(np.array([1.0, -1.0]))
        thetas.append(info["physical_state"][0])
    assert max(thetas[-20:]) <= math.radians(LIMIT_DEG)  # recovered, then held inside


def test_bad_actions_and_states_are_refused(shield):
    with pytest.raises(ValueError, match="action"):
        shield.filter(np.zeros(4), np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="state"):
        shield.filter(np.array([0.0, np.inf, 0.0, 0.0]), np.zeros(2))


def test_model_from_params_dict_or_yaml(tmp_path):
    assert resolve_model(None) == Aero2Params()
    assert resolve_model({"Jp": 0.03}).Jp == 0.03
    (tmp_path / "a.yaml").write_text("Jp: 0.025\nKsp: 0.019\n")
    (tmp_path / "b.yaml").write_text("params:\n  K: 18.0\n")
    assert resolve_model(tmp_path / "a.yaml") == Aero2Params(Jp=0.025, Ksp=0.019)
    assert resolve_model(str(tmp_path / "b.yaml")).K == 18.0
    (tmp_path / "c.yaml").write_text("Jpp: 1\n")
    with pytest.raises(ValueError, match="unknown Aero2Params field"):
        resolve_model(tmp_path / "c.yaml")
    # issue 20: a model with quadratic thrust is a shield model (the gain is designed on its
    # secant-linear copy), no longer refused
    assert SafetyFilter(model={"thrust_quadratic": True}).backup.level > 0


def test_vector_env_shield(shield):
    vec = gym.make_vec("physafe/Aero2Tracking-v0", num_envs=3)
    env = SafetyShield(vec, shield)
    assert isinstance(env, ShieldedVectorEnv)
    env.reset(seed=1)
    for _ in range(60):
        _, _, _, _, info = env.step(np.tile([[1.0, -1.0]], (3, 1)))
        assert info["shield_intervened"].shape == (3,)
        assert (np.abs(info["physical_state"][:, 0]) <= math.radians(LIMIT_DEG)).all()
    assert info["cost"].sum() == 0


def test_shielded_lqi_evaluation_has_no_violations(tmp_path):
    from physafe.cli import main

    assert main(["evaluate", "lqi", "--reference", "steps", "--episodes", "2", "--shield",
                 "--out", str(tmp_path)]) == 0
    import json

    result = json.loads((tmp_path / "eval_shield.json").read_text())
    assert result["violation_rate"] == 0.0 and result["max_abs_theta_deg"] <= 30.0
    assert 0 < result["shield_intervention_rate"] < 1
    assert result["shield_margin_deg"] == 0.1


def test_shielded_controller_counts(shield):
    class Push:
        def reset(self, n):
            pass

        def act(self, obs, state, window):
            return torch.tensor([[1.0, -1.0]] * state.shape[0], dtype=torch.float64)

    ctrl = ShieldedController(Push(), shield)
    ctrl.reset(2)
    state = torch.tensor([[0.0, 0.0, 0.0, 0.0], [math.radians(29.0), 1.0, 400.0, -400.0]],
                         dtype=torch.float64)
    out = ctrl.act(None, state, None)
    assert torch.equal(out[0], torch.tensor([1.0, -1.0], dtype=torch.float64))
    assert ctrl.steps == 2 and ctrl.interventions == 1
    assert ctrl.intervention_rate == 0.5


def _tiny_cfg(**sets):
    from physafe.config import builtin_config_path, load_config

    items = ["total_steps=512", "ppo.num_envs=8", "ppo.num_steps=64", "task.initial_state=random",
             "ppo.init_log_std=0.5"] + [f"{k}={v}" for k, v in sets.items()]
    return load_config(builtin_config_path("fast"), items)


def test_training_with_shield_has_no_violations_and_stores_executed_actions(tmp_path):
    from physafe.io import read_csv_rows
    from physafe.ppo import RolloutBuffer
    from physafe.training import (
        build_env,
        build_policy,
        build_shield,
        collect_rollout,
        train,
    )

    cfg = _tiny_cfg(**{"shield.enabled": "true"})
    row = train(cfg, tmp_path / "run", progress=False)
    rows = read_csv_rows(tmp_path / "run" / "progress.csv")
    assert row["violating_steps"] == 0 and all(r["violating_steps"] == 0 for r in rows)
    assert all(0 <= r["shield_intervention_rate"] <= 1 for r in rows)

    # the buffer holds the executed actions with their log-probabilities
    env = build_env(cfg)
    torch.manual_seed(0)
    policy = build_policy(cfg, env.obs_dim, 2)
    sh = build_shield(cfg, env)
    buf = RolloutBuffer(40, 8, env.obs_dim, 2)
    counts = {"interventions": 0}
    obs = env.reset(seed=0)
    x_before = []

    class Spy:  # records what reaches the environment
        def __getattr__(self, name):
            return getattr(env, name)

        def step(self, a):
            x_before.append(a.clone())
            return env.step(a)

    collect_rollout(Spy(), policy, buf, obs, torch.ones(8), 0.99, None, None, None, sh, counts)
    executed = torch.stack(x_before)
    assert torch.equal(buf.actions, executed)
    with torch.no_grad():
        lp = policy.distribution(buf.obs.reshape(-1, env.obs_dim)).log_prob(
            buf.actions.reshape(-1, 2)).sum(-1)
    assert torch.allclose(lp, buf.logprobs.reshape(-1))
    assert counts["interventions"] > 0

    # stored_action: proposed keeps the sampled proposals (and their log-probabilities)
    x_before.clear()
    torch.manual_seed(0)
    env.reset(seed=0)
    collect_rollout(Spy(), policy, buf, obs, torch.ones(8), 0.99, None, None, None, sh,
                    counts, store_executed=False)
    executed = torch.stack(x_before)
    changed = (buf.actions != executed).any(-1)
    assert changed.any() and (executed[changed].abs() <= 1).all()
    with torch.no_grad():
        lp = policy.distribution(buf.obs.reshape(-1, env.obs_dim)).log_prob(
            buf.actions.reshape(-1, 2)).sum(-1)
    assert torch.allclose(lp, buf.logprobs.reshape(-1))


def test_unshielded_training_counts_violating_steps(tmp_path):
    from physafe.io import read_csv_rows
    from physafe.training import train

    cfg = _tiny_cfg(**{"task.theta_max_deg": 2.0})  # a tight limit the random policy crosses
    train(cfg, tmp_path / "run", progress=False)
    rows = read_csv_rows(tmp_path / "run" / "progress.csv")
    rates = [r["cost_rate"] * cfg.batch_size for r in rows]
    assert [r["violating_steps"] for r in rows] == pytest.approx(np.cumsum(rates))
    assert rows[-1]["violating_steps"] > 0
    assert math.isnan(rows[-1]["shield_intervention_rate"])


def test_shield_config_is_validated():
    from physafe.config import ConfigError
    from physafe.training import build_env, build_shield

    with pytest.raises(ConfigError, match=r"shield.margin_deg = -1.0"):
        _tiny_cfg(**{"shield.margin_deg": -1})
    cfg = _tiny_cfg(**{"shield.enabled": "true", "shield.margin_deg": 30})
    with pytest.raises(ConfigError, match=r"shield.margin_deg = 30.0: allowed range"):
        build_shield(cfg, build_env(cfg))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = _tiny_cfg(**{"shield.enabled": "true", "env": "Pendulum-v1"})
        with pytest.raises(ConfigError, match="shield needs physafe's Aero 2"):
            build_shield(cfg, build_env(cfg))


def test_certificate_needs_the_terminal_set_within_the_horizon(shield):
    # from rest at 20 deg the backup enters C_T after exactly 10 steps (pinned); a rollout
    # that stays inside the limit but has not reached C_T certifies nothing
    x = (math.radians(20.0), 0.0, 0.0, 0.0)
    assert shield._backup_reaches_terminal(x, 10) == 10
    assert shield._backup_reaches_terminal(x, 9) is None
    assert shield._backup_reaches_terminal((math.radians(29.95), 0.0, 0.0, 0.0), 50) is None
