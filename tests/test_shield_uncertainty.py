"""The shield on an identified model with its uncertainty, a delay and a noisy measurement."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from physafe.dynamics import Aero2Params, rk4_step
from physafe.envs import Aero2TrackingEnv
from physafe.identification.fit import FitResult
from physafe.identification.params_io import load_params_yaml, save_params_yaml
from physafe.identification.run import _summary
from physafe.shield import SafetyFilter, SafetyShield
from physafe.shield.uncertainty import (
    QUANTISATION_DEG,
    ShieldUncertainty,
    load_fit_uncertainty,
    load_shield_model,
    state_radius_from_noise,
)

LIMIT_DEG = 30.0
# an identified model as identify writes it for a 'moderate' plant: weaker reverse thrust,
# dead zone, friction, per-rotor gain and time constant
MODEL = Aero2Params(Kpp=2.15e-4, Dp=7.7e-4, Ksp=0.0156, K=21.3, tau=0.192, K1_scale=1.02,
                    tau1_scale=1.046, v_deadzone=0.25, Dc=4.6e-4, reverse_thrust_ratio=0.857)
STDERR = {"Kpp": 2.5e-6, "K": 0.03, "reverse_thrust_ratio": 0.02, "v_deadzone": 0.008}
NOISE = {"theta": 0.0032, "omega0": 2.0, "omega1": 2.0}


def _write_identified(tmp_path, delay=0, stderr=STDERR):
    """params.yaml and fit.json written by identify's own writers."""
    save_params_yaml(MODEL, tmp_path / "params.yaml", "test", delay)
    result = FitResult(params=MODEL, start=Aero2Params(), fitted=tuple(stderr),
                       estimate={k: getattr(MODEL, k) for k in stderr}, stderr=dict(stderr),
                       noise=dict(NOISE), condition_number=10.0, warnings=[], iterations=1,
                       windows=1)
    (tmp_path / "fit.json").write_text(json.dumps(_summary(result, None)))
    return tmp_path / "params.yaml"


@pytest.fixture(scope="module")
def robust(tmp_path_factory) -> SafetyFilter:
    path = _write_identified(tmp_path_factory.mktemp("id"))
    return SafetyFilter.from_identified(path, theta_max_deg=LIMIT_DEG, margin_deg=0.1)


def test_identified_model_with_every_effect_is_accepted(tmp_path):
    # issue 20: this model was refused (reverse thrust), then crashed (dead zone: zero gain)
    sh = SafetyFilter(LIMIT_DEG, model=_write_identified(tmp_path))
    assert np.isfinite(sh.backup.K).all() and abs(sh.backup.K[0, 0]) > 1.0
    assert sh.backup.level > 0 and sh.uncertainty is None and sh.delay_steps == 0
    assert sh.certify(np.zeros(4), np.zeros(2))
    # quadratic thrust: the gain is designed on the secant slope at half the rotor speed
    quad = SafetyFilter(LIMIT_DEG, model={"thrust_quadratic": True})
    design = quad.backup.design
    assert design.Kpp == pytest.approx(8.4e-7 * 0.5 * 19.0 * 24.0) and not design.thrust_quadratic
    assert load_params_yaml(tmp_path / "params.yaml") == MODEL  # others still read it


def test_uncertainty_from_fit_json_by_value(tmp_path, robust):
    ranges, noise = load_fit_uncertainty(_write_identified(tmp_path).parent / "fit.json",
                                         MODEL, 3.0)
    assert ranges["Kpp"] == pytest.approx((2.15e-4 - 7.5e-6, 2.15e-4 + 7.5e-6))
    assert ranges["reverse_thrust_ratio"] == pytest.approx((0.797, 0.917))
    assert noise == NOISE
    # 3 std + the encoder's count on theta; the unmeasured rate at 5 rad/s per rad
    assert robust.uncertainty.state_radius == pytest.approx(
        (3 * 0.0032 + math.radians(QUANTISATION_DEG), 3 * 5 * 0.0032, 6.0, 6.0))
    near = load_fit_uncertainty(tmp_path / "fit.json",
                                MODEL, 10.0)[0]["reverse_thrust_ratio"]
    assert near[1] == 1.0  # clipped to the parameter's own range
    assert state_radius_from_noise((0, 0, 1, 1), 2.0, 0.0) == (0, 0, 2.0, 2.0)


@pytest.mark.parametrize("text, match", [
    ("Kppp: 1.0\n", r"unknown Aero2Params field.*Kppp"),
    ("Kpp: .nan\n", r"Kpp = nan"),
    ("Dp: -0.001\n", r"Dp = -0.001: must be >= 0"),
    ("K: -3\n", r"K = -3.0: must be > 0"),
    ("delay_steps: 1.5\n", r"delay_steps = 1.5: must be an integer"),
    ("delay_steps: -1\n", r"delay_steps = -1: must be an integer in \[0, 10\]"),
    ("delay_steps: true\n", r"delay_steps = True"),
])
def test_bad_model_files_are_refused_by_field(tmp_path, text, match):
    (tmp_path / "params.yaml").write_text(text)
    with pytest.raises(ValueError, match=match):
        SafetyFilter(model=tmp_path / "params.yaml")


@pytest.mark.parametrize("stderr, match", [
    (0.0, r"Kpp.stderr = 0.0: allowed range \(0.0, inf\]"),
    (-1e-6, r"Kpp.stderr = -1e-06"),
    (float("nan"), r"Kpp.stderr = nan"),
])
def test_bad_standard_errors_are_refused(tmp_path, stderr, match):
    path = _write_identified(tmp_path, stderr={"Kpp": 1e-6})
    fit = json.loads((tmp_path / "fit.json").read_text())
    fit["parameters"][0]["stderr"] = stderr
    (tmp_path / "fit.json").write_text(json.dumps(fit))
    with pytest.raises(ValueError, match=match):
        SafetyFilter.from_identified(path)
    fit["parameters"][0].update(stderr=1e-6, estimate=3e-4)
    (tmp_path / "fit.json").write_text(json.dumps(fit))
    with pytest.raises(ValueError, match="Kpp.estimate = 0.0003 is not the model's value"):
        SafetyFilter.from_identified(path)
    with pytest.raises(ValueError, match=r"param_ranges: unknown.*'Jpp'"):
        ShieldUncertainty(param_ranges={"Jpp": (1, 2)})
    with pytest.raises(ValueError, match=r"state_radius: theta_dot = -1.0"):
        ShieldUncertainty(state_radius=(0, -1.0, 0, 0))


def test_delay_is_read_from_params_yaml(tmp_path):
    path = _write_identified(tmp_path, delay=2)
    assert load_shield_model(path)[1] == 2
    sh = SafetyFilter(LIMIT_DEG, model={"Kpp": 2.52e-4}, delay_steps=2)
    with pytest.raises(ValueError, match="2-step actuation delay"):
        sh.filter(np.zeros(4), np.zeros(2))
    with pytest.raises(ValueError, match=r"pending: shape \(1, 2\), expected \(2, 2\)"):
        sh.filter(np.zeros(4), np.zeros(2), np.zeros((1, 2)))


def test_tube_grows_from_the_state_box(robust):
    # after one step the tube holds at least the state box's pitch half-width (the pitch
    # offset itself is carried over: cos(w dt) ~ 1), and it is finite
    r = robust.tube_theta_deg
    assert r[0] >= math.degrees(robust.uncertainty.state_radius[0]) * 0.99
    assert all(math.isfinite(v) and v >= 0 for v in r)
    assert robust._lim[1] == pytest.approx(robust.theta_limit - math.radians(r[0]))


def _plants(sh: SafetyFilter, rng: np.random.Generator, n: int):
    """Plants of the certified set: interval corners and interior samples."""
    names = list(sh.uncertainty.param_ranges)
    out = []
    for k in range(n):
        pick = {nm: (sh.uncertainty.param_ranges[nm][int(rng.integers(0, 2))] if k % 2 == 0
                     else rng.uniform(*sh.uncertainty.param_ranges[nm])) for nm in names}
        out.append(dataclasses.replace(sh.params, **pick))
    return out


state_strategy = st.tuples(st.floats(-math.radians(28.0), math.radians(28.0)),
                           st.floats(-1.2, 1.2), st.floats(-400, 400), st.floats(-400, 400))


def _edge(sh: SafetyFilter, x0) -> np.ndarray:
    """The accepted state farthest out along theta's sign with x0's other components (the
    edge of the certified set, where a missing tube would show), by bisection."""
    x = np.asarray(x0, dtype=np.float64)
    sign = 1.0 if x[0] >= 0 else -1.0
    lo, hi = 0.0, sh.theta_limit
    x[0] = 0.0
    if not sh.is_certified_state(x):
        return np.asarray(x0)
    for _ in range(12):
        x[0] = sign * 0.5 * (lo + hi)
        if sh.is_certified_state(x):
            lo = 0.5 * (lo + hi)
        else:
            hi = 0.5 * (lo + hi)
    x[0] = sign * lo
    return x


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(x0=state_strategy, seed=st.integers(0, 2 ** 16), edge=st.booleans())
def test_backup_alone_keeps_every_plant_of_the_set_inside(robust, x0, seed, edge):
    """From any accepted measurement (random, or on the certified set's edge), every plant
    of the set (corners and samples), started at a corner of the state box, under the backup
    acting on measurements anywhere in the box, never leaves the certified bound."""
    rng = np.random.default_rng(seed)
    x0 = _edge(robust, x0) if edge else np.asarray(x0)
    if not robust.is_certified_state(x0):
        return
    box = np.asarray(robust.uncertainty.state_radius)
    for k, plant in enumerate(_plants(robust, rng, 4)):
        # the true state: the worst corner for the outward direction, then random corners
        sign = 1.0 if x0[0] >= 0 else -1.0
        corner = sign * box if k == 0 else rng.choice([-1.0, 1.0], 4) * box
        x = np.asarray(x0) + corner
        for _ in range(40):
            measured = x + rng.uniform(-1, 1, 4) * box
            a = robust.backup_action(measured)
            x = rk4_step(x, 24.0 * a, plant)
            assert abs(x[0]) <= robust.theta_limit


def test_batched_and_scalar_decisions_agree(robust):
    rng = np.random.default_rng(3)
    n = 24
    x = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-1.0, 1.0, n),
                         rng.uniform(-400, 400, n), rng.uniform(-400, 400, n)])
    a = rng.choice([-1.0, 1.0], (n, 2)) * rng.uniform(0.3, 1.0, (n, 1))
    for sh in (robust, SafetyFilter(LIMIT_DEG)):
        safe, changed, recovering = sh.filter_batch(x, a)
        assert changed.any() and (~changed).any()
        for i in range(n):
            out, info = sh.filter(x[i], a[i])
            assert info["intervened"] == changed[i] and info["recovering"] == recovering[i]
            assert np.array_equal(np.asarray(out), safe[i])
            assert sh.certify(x[i], a[i]) == (not changed[i])


def test_batched_and_scalar_agree_with_a_delay():
    sh = SafetyFilter(LIMIT_DEG, delay_steps=1)
    rng = np.random.default_rng(4)
    n = 16
    x = np.column_stack([rng.uniform(-0.4, 0.4, n), rng.uniform(-0.8, 0.8, n),
                         rng.uniform(-300, 300, n), rng.uniform(-300, 300, n)])
    a, pending = rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, (n, 1, 2))
    safe, changed, _ = sh.filter_batch(x, a, pending)
    assert changed.any()
    for i in range(n):
        out, info = sh.filter(x[i], a[i], pending[i])
        assert info["intervened"] == changed[i] and np.array_equal(np.asarray(out), safe[i])


def test_delayed_plant_is_held_inside_by_full_thrust():
    # a 1-step delay in the plant and in the shield's model: full thrust towards the limit
    env = Aero2TrackingEnv(reference="steps", delay_steps=1)
    shielded = SafetyShield(env, SafetyFilter(LIMIT_DEG, delay_steps=1))
    shielded.reset(seed=0)
    peak = 0.0
    for _ in range(60):
        _, _, _, _, info = shielded.step(np.array([1.0, -1.0]))
        peak = max(peak, abs(info["physical_state"][0]))
    assert math.radians(25.0) < peak <= math.radians(LIMIT_DEG)
    # the same without the delay in the shield's model leaves the limit
    env = Aero2TrackingEnv(reference="steps", delay_steps=1)
    naive = SafetyShield(env, SafetyFilter(LIMIT_DEG))
    naive.reset(seed=0)
    peaks = []
    for _ in range(60):
        _, _, _, _, info = naive.step(np.array([1.0, -1.0]))
        peaks.append(abs(info["physical_state"][0]))
    assert max(peaks) > math.radians(LIMIT_DEG - 0.1)


def test_wrapper_certifies_from_the_measurement():
    env = Aero2TrackingEnv(mismatch="moderate", mismatch_seed=0)
    shielded = SafetyShield(env, SafetyFilter(LIMIT_DEG), on_unsafe_start="recover")
    seen = []
    inner = shielded.shield.filter

    def spy(x, a, pending=None):
        seen.append(np.array(x))
        return inner(x, a, pending)

    shielded.shield.filter = spy
    shielded.reset(seed=0)
    for _ in range(3):
        measured = env.measured_state.copy()
        truth = env.physical_state.copy()
        shielded.step(np.zeros(2))
        assert np.array_equal(seen[-1], measured) and not np.array_equal(seen[-1], truth)


def test_tube_by_value_from_a_hand_worked_case():
    """From rest at 0 with zero volts, a pitch offset r and a rate offset r_q: the linear
    pendulum (w^2 = Ksp/Jp, z w = Dp / (2 Jp)) carries them over one 0.1 s step as
    theta = r e^(-z w t) (cos(wd t) + z w / wd sin(wd t)) + r_q e^(-z w t) sin(wd t) / wd;
    the tube is their sum; a Ksp range adds nothing at theta = 0."""
    from physafe.shield.backup import BackupController
    from physafe.shield.uncertainty import tube

    p = Aero2Params()
    r, r_q = 1e-4, 2e-4
    w = math.sqrt(p.Ksp / p.Jp)
    zw = p.Dp / (2 * p.Jp)
    wd = math.sqrt(w * w - zw * zw)
    t = 0.1
    decay = math.exp(-zw * t)
    expect = r * decay * (math.cos(wd * t) + zw / wd * math.sin(wd * t)) \
        + r_q * decay * math.sin(wd * t) / wd
    unc = ShieldUncertainty((r, r_q, 0.0, 0.0), {"Ksp": (0.9 * p.Ksp, 1.1 * p.Ksp)})
    backup = BackupController(p, math.radians(29.9), 0.1, 5)
    r_theta, r_state = tube(p, unc, backup, np.zeros((1, 4)), np.zeros((1, 1, 2)), 1, 0.1, 5)
    assert r_theta[0] == pytest.approx(expect, rel=1e-6)
    assert r_state[0, 2] == 0.0 and r_state[0, 3] == 0.0  # rotors untouched at zero volts


@pytest.mark.slow  # builds the set certificate (~10 s CPU) and evaluates a closed loop
def test_cli_evaluate_with_an_identified_shield_model(tmp_path):
    from physafe.cli import main

    (tmp_path / "id").mkdir()
    path = _write_identified(tmp_path / "id")
    assert main(["evaluate", "lqi", "--reference", "steps", "--episodes", "1", "--mismatch",
                 "moderate", "--mismatch-seed", "0", "--shield", "--shield-model", str(path),
                 "--out", str(tmp_path / "ev")]) == 0
    result = json.loads((tmp_path / "ev" / "eval_shield.json").read_text())
    assert result["shield_uncertainty"]["param_ranges"]["Kpp"][0] < MODEL.Kpp
    assert result["shield_delay_steps"] == 0
    assert main(["evaluate", "lqi", "--reference", "steps", "--episodes", "1", "--shield",
                 "--shield-model", str(path), "--shield-no-uncertainty",
                 "--out", str(tmp_path / "ev2")]) == 0
    result = json.loads((tmp_path / "ev2" / "eval_shield.json").read_text())
    assert result["shield_uncertainty"] is None


def test_noise_box_too_large_for_the_terminal_set_is_reported():
    # a 0.3 rad/s rate box (~1 normalised volt of backup command): C_T cannot be invariant
    # with the backup acting on such measurements; the filter says so instead of failing
    with pytest.warns(RuntimeWarning, match="terminal set is not invariant"):
        sh = SafetyFilter(LIMIT_DEG, uncertainty=ShieldUncertainty((0.0, 0.3, 0.0, 0.0)))
    assert sh.terminal_covers_noise is False
    assert SafetyFilter(LIMIT_DEG).terminal_covers_noise is False  # no box: nothing to cover
