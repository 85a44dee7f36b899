"""The shield certifying from an EKF's estimate (physafe.shield.estimate): the steady-state
covariance against a hand case and SciPy's Riccati solver, the model's one-step error
against direct simulation, the delay's bookkeeping against the delayed environment, and the
box on severe sensors."""

import math
import warnings

import numpy as np
import pytest
import torch

from physafe.dynamics import Aero2Params, rk4_components
from physafe.envs.plant import MISMATCH_PRESETS
from physafe.evaluation.rollout import evaluate
from physafe.shield import SafetyFilter, ShieldedController
from physafe.shield.estimate import (
    estimate_spec,
    model_step_error,
    operating_samples,
    riccati_steady_state,
)
from physafe.shield.uncertainty import state_radius_from_noise
from physafe.studies.shield_set import estimate_inside_rate

SEVERE_NOISE = MISMATCH_PRESETS["severe"].noise_std
MODERATE_NOISE = MISMATCH_PRESETS["moderate"].noise_std


def test_riccati_scalar_by_hand():
    # x+ = x + w, y = x + e, q = 1, r = 2: P- = P + 1 and P = 2 P- / (P- + 2), so
    # P (P + 3) = 2 P + 2, P^2 + P - 2 = 0: P = 1 (and P- = 2)
    p = riccati_steady_state(np.eye(1), [1.0], [math.sqrt(2.0)])
    assert p[0, 0] == pytest.approx(1.0, rel=1e-12)


def test_riccati_matches_scipy_and_batches():
    from scipy.linalg import solve_discrete_are

    a = np.array([[1.0, 0.1], [-0.2, 0.9]])
    q_std, r_std = np.array([0.01, 0.1]), np.array([0.05, 0.3])
    q, r = np.diag(q_std ** 2), np.diag(r_std ** 2)
    prior = solve_discrete_are(a.T, np.eye(2), q, r)  # the filter's prior covariance
    posterior = prior - prior @ np.linalg.solve(prior + r, prior)
    batch = riccati_steady_state(np.stack([a, 0.5 * a]), q_std, r_std)
    np.testing.assert_allclose(batch[0], posterior, rtol=1e-9)
    other = solve_discrete_are((0.5 * a).T, np.eye(2), q, r)
    np.testing.assert_allclose(batch[1], other - other @ np.linalg.solve(other + r, other),
                               rtol=1e-9)


def test_model_step_error_by_direct_simulation():
    p = Aero2Params()
    ranges = {"Jp": (0.9 * p.Jp, 1.05 * p.Jp), "K": (0.97 * p.K, 1.02 * p.K)}
    states, cmds = operating_samples(p, math.radians(29.9), samples=12, seed=3)
    got = model_step_error(p, ranges, states, cmds, 0.1, 5)

    def step(params, x, a):
        return np.array(rk4_components(tuple(x), tuple(params.v_max * a), params, 0.1, 5))

    per_sample = []
    for x, a in zip(states, cmds):
        centre = step(p, x, a)
        devs = [np.maximum(np.abs(step(p.replace(**{n: lo}), x, a) - centre),
                           np.abs(step(p.replace(**{n: hi}), x, a) - centre))
                for n, (lo, hi) in ranges.items()]
        per_sample.append(np.sqrt(devs[0] ** 2 + devs[1] ** 2))  # independent errors
    np.testing.assert_allclose(got, np.max(per_sample, axis=0), rtol=1e-9, atol=1e-15)
    assert got[0] > 0 and got[2] > 0  # Jp moves the pitch, K the rotor speeds
    assert not model_step_error(p, {}, states, cmds, 0.1, 5).any()


def _params_file(tmp_path, **fields):
    import yaml

    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({k: float(v) for k, v in fields.items()}))
    return path


def test_ekf_box_on_severe_sensors(tmp_path):
    path = _params_file(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        raw = SafetyFilter.from_identified(path, noise_std=SEVERE_NOISE)
        ekf = SafetyFilter.from_identified(path, noise_std=SEVERE_NOISE, estimator="ekf")
    # the box is 3 x the filter's steady-state std plus the encoder count, not the sensors'
    assert ekf.uncertainty.state_radius == pytest.approx(
        state_radius_from_noise(ekf.estimate.std, 3.0, 0.125), rel=1e-12)
    assert np.all(np.array(ekf.estimate.std) < 0.5 * np.array(SEVERE_NOISE))
    assert raw.estimate is None
    # on the raw box no terminal set is invariant; on the EKF's box one is
    assert not raw.terminal_covers_noise
    assert ekf.terminal_covers_noise
    assert max(ekf.tube_theta_deg) < max(raw.tube_theta_deg)


def test_estimate_spec_refuses_bad_input(tmp_path):
    path = _params_file(tmp_path)
    with pytest.raises(ValueError, match="estimator = 'kf'"):
        SafetyFilter.from_identified(path, noise_std=SEVERE_NOISE, estimator="kf")
    with pytest.raises(ValueError, match="noise_std"):
        estimate_spec(Aero2Params(), {}, (0.0, 0.01, 1.0, 1.0), 3.0, 0.5, 0.1, 5)
    with pytest.raises(ValueError, match="se_factor"):
        estimate_spec(Aero2Params(), {}, MODERATE_NOISE, 0.0, 0.5, 0.1, 5)


class _Sine:
    """Open-loop differential command, a slow sine: excites the pitch and the rotors."""

    def reset(self, num_envs):
        self.k = 0

    def act(self, obs, state, window):
        self.k += 1
        u = 0.6 * math.sin(0.15 * self.k)
        return torch.tensor([[u, -u]] * state.shape[0], dtype=torch.float64)


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_estimate_on_a_noisy_delayed_plant(tmp_path, delay):
    import yaml

    path = _params_file(tmp_path)
    path.write_text(yaml.safe_dump({"delay_steps": delay}))
    shield = SafetyFilter.from_identified(path, noise_std=MODERATE_NOISE, estimator="ekf")
    assert shield.delay_steps == delay
    plant = {"obs_noise_std": MODERATE_NOISE, "delay_steps": delay}
    shielded = ShieldedController(_Sine(), shield)
    _, traj = evaluate(shielded, plant, reference="profile")
    est = np.stack(shielded.estimates, axis=1)
    assert est.shape == traj.state.shape
    err = np.sqrt(np.mean((est - traj.state)[0, 20:] ** 2, axis=0))
    # the model is the plant: the estimate is far better than the sensors (rate, rotors)
    assert err[1] < 0.3 * MODERATE_NOISE[1]
    assert err[2] < 0.6 * MODERATE_NOISE[2] and err[3] < 0.6 * MODERATE_NOISE[3]
    assert estimate_inside_rate(est, traj.state, shield.uncertainty.state_radius) > 0.99
    report = shielded.report()
    assert report["shield_estimator"]["std"] == list(shield.estimate.std)
    assert report["shield_estimate_fallback_rate"] == 0.0
    # wider than the box only while the covariance converges from the sensors' (~2 s)
    wide = report["shield_estimate_wide_rate"] * est.shape[1]
    assert 5 <= round(wide) <= 30


def test_estimate_inside_rate_by_hand():
    est = np.zeros((1, 3, 4))
    true = np.array([[[0.1, 0, 0, 0], [0.3, 0, 0, 0], [0, 0, 0, 2.5]]])
    # box (0.2, 1, 1, 2): the first step inside, the second off in theta, the third in omega1
    assert estimate_inside_rate(est, true, (0.2, 1.0, 1.0, 2.0)) == pytest.approx(1 / 3)


def test_gym_wrapper_certifies_from_the_estimate(tmp_path):
    import gymnasium as gym

    from physafe.shield import SafetyShield

    shield = SafetyFilter.from_identified(_params_file(tmp_path), noise_std=MODERATE_NOISE,
                                          estimator="ekf")
    handed, estimates = [], []
    certify = shield.filter

    def spy(x, action, pending=None):
        handed.append(np.array(x, dtype=np.float64))
        return certify(x, action, pending)

    shield.filter = spy
    env = SafetyShield(gym.make("physafe/Aero2Tracking-v0", obs_noise_std=MODERATE_NOISE),
                       shield)
    env.reset(seed=3)
    errors = []
    for k in range(150):  # full thrust towards the limit, every step
        _, _, terminated, truncated, info = env.step(np.array([1.0, -1.0]))
        assert abs(info["physical_state"][0]) <= math.radians(30.0)
        estimates.append(info["shield_estimate"])
        if k >= 20:
            errors.append(info["shield_estimate"] - info["physical_state"])
        assert not (terminated or truncated)
    # each step certifies from the estimate the previous step ended with
    np.testing.assert_array_equal(np.stack(handed[1:]), np.stack(estimates[:-1]))
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    assert rms[1] < 0.5 * MODERATE_NOISE[1]  # the rate it brakes on: far below the sensor's


def test_vector_wrapper_restarts_the_estimate_of_a_reset_env(tmp_path):
    import gymnasium as gym

    from physafe.shield import SafetyShield

    shield = SafetyFilter.from_identified(_params_file(tmp_path), noise_std=MODERATE_NOISE,
                                          estimator="ekf")
    vec = gym.make_vec("physafe/Aero2Tracking-v0", num_envs=2, obs_noise_std=MODERATE_NOISE,
                       episode_seconds=3.0)
    env = SafetyShield(vec, shield)
    env.reset(seed=1)
    batched = vec.unwrapped.batched
    restarted = 0
    for _ in range(70):
        _, _, terminated, truncated, info = env.step(np.tile([[1.0, -1.0]], (2, 1)))
        assert (np.abs(info["physical_state"][:, 0]) <= math.radians(30.0)).all()
        done = np.asarray(terminated) | np.asarray(truncated)
        measured = batched.measured_state.numpy()
        # a reset env's first sample initialises its filter: the estimate is that sample;
        # a running env's estimate is the filter's, not the sample
        np.testing.assert_array_equal(info["shield_estimate"][done], measured[done])
        assert not np.any(np.all(info["shield_estimate"][~done] == measured[~done], axis=1))
        restarted += int(done.sum())
    assert restarted >= 2


@pytest.mark.slow  # builds two set certificates and evaluates a closed loop (~30 s CPU)
def test_cli_evaluate_with_the_ekf_shield(tmp_path, capsys):
    import json

    from test_shield_uncertainty import _write_identified

    from physafe.cli import main

    (tmp_path / "id").mkdir()
    path = _write_identified(tmp_path / "id")
    args = ["evaluate", "lqi", "--reference", "steps", "--episodes", "1", "--mismatch",
            "moderate", "--mismatch-seed", "0", "--shield", "--shield-model", str(path)]
    assert main([*args, "--shield-estimator", "ekf", "--out", str(tmp_path / "ev")]) == 0
    result = json.loads((tmp_path / "ev" / "eval_shield.json").read_text())
    assert result["shield_estimator"]["estimator"] == "ekf"
    assert result["shield_estimate_fallback_rate"] == 0.0
    box = result["shield_uncertainty"]["state_radius"]
    assert main([*args, "--out", str(tmp_path / "raw")]) == 0
    raw = json.loads((tmp_path / "raw" / "eval_shield.json").read_text())
    assert raw["shield_estimator"] is None
    assert all(b < r for b, r in zip(box[1:], raw["shield_uncertainty"]["state_radius"][1:]))
    assert main([*args[:-2], "--shield-estimator", "ekf", "--out", str(tmp_path / "no")]) != 0
    assert "shield estimator: needs an identified model" in capsys.readouterr().err


def test_the_shield_certifies_from_the_estimate(tmp_path):
    shield = SafetyFilter.from_identified(_params_file(tmp_path), noise_std=MODERATE_NOISE,
                                          estimator="ekf")
    handed, measured = [], []
    filter_batch = shield.filter_batch

    def spy(states, actions, pending=None):
        handed.append(np.asarray(states, dtype=np.float64).copy())
        return filter_batch(states, actions, pending)

    shield.filter_batch = spy

    class Recording(_Sine):
        def act(self, obs, state, window):
            measured.append(state.numpy().copy())
            return super().act(obs, state, window)

    shielded = ShieldedController(Recording(), shield)
    evaluate(shielded, {"obs_noise_std": MODERATE_NOISE}, reference="profile")
    np.testing.assert_array_equal(np.concatenate(handed), np.concatenate(shielded.estimates))
    # the controller itself still sees the sensors; the estimate differs from them
    assert not np.allclose(np.concatenate(handed)[5:], np.concatenate(measured)[5:])


def _effects_model():
    return Aero2Params(thrust_quadratic=True, kf=8.4e-7, reverse_thrust_ratio=0.8,
                       v_deadzone=0.3, K1_scale=1.05, Dc=2e-4)


def test_compiled_ekf_step_is_the_numpy_filter():
    from physafe.controllers.estimator import KalmanEstimator
    from physafe.controllers.mpc import discrete_step_function
    from physafe.shield.estimate import compiled_ekf_step

    p = _effects_model()
    compiled = compiled_ekf_step(p, 0.1, 5)
    if compiled is None:
        pytest.skip("no C compiler: the NumPy equations run (nothing to compare)")
    noise, process = (0.01, 0.03, 5.0, 5.0), (1e-4, 3e-3, 2.0, 2.0)
    ref = KalmanEstimator(discrete_step_function(p, 0.1, 5), noise, process)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.normal(size=4) * [0.3, 1.0, 100.0, 100.0]
        cov = np.diag(np.square([0.005, 0.01, 2.0, 2.0])) * rng.uniform(0.5, 2.0)
        cov[0, 1] = cov[1, 0] = 0.3 * math.sqrt(cov[0, 0] * cov[1, 1])
        y = x + rng.normal(size=4) * noise
        v = rng.uniform(-24.0, 24.0, 2)
        got = compiled(x, cov, y, v, np.square(process), np.square(noise))
        want = ref.step(x, cov, y, v)
        np.testing.assert_allclose(got[0], want[0], rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-10, atol=1e-14 * np.abs(want[1]).max())
        assert got[2] == pytest.approx(want[2], rel=1e-10)


def test_state_estimator_backends_agree_on_a_closed_loop(tmp_path, monkeypatch):
    import physafe.shield.estimate as estimate

    path = _params_file(tmp_path)
    shield = SafetyFilter.from_identified(path, noise_std=MODERATE_NOISE, estimator="ekf")
    plant = {"obs_noise_std": MODERATE_NOISE}
    runs = {}
    for backend in ("c", "numpy"):
        if backend == "numpy":
            monkeypatch.setattr(estimate, "compiled_ekf_step", lambda *a: None)
        shielded = ShieldedController(_Sine(), shield)
        if backend == "c" and shielded.estimator.backend != "c":
            pytest.skip("no C compiler")
        assert shielded.estimator.backend == backend
        evaluate(shielded, plant, reference="profile")
        runs[backend] = np.stack(shielded.estimates, axis=1)
    np.testing.assert_allclose(runs["c"], runs["numpy"], rtol=1e-9, atol=1e-12)


def test_ekf_shielded_env_passes_sb3s_checker_and_is_reproducible(tmp_path):
    import gymnasium as gym
    from stable_baselines3.common.env_checker import check_env

    from physafe.shield import SafetyShield

    shield = SafetyFilter.from_identified(_params_file(tmp_path), noise_std=MODERATE_NOISE,
                                          estimator="ekf")

    def make():
        return SafetyShield(gym.make("physafe/Aero2Tracking-v0",
                                     obs_noise_std=MODERATE_NOISE), shield)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the checker's advice on the spaces
        check_env(make(), warn=False)
    runs = []
    for _ in range(2):  # same seed, same numbers
        env, rng = make(), np.random.default_rng(0)
        env.reset(seed=5)
        runs.append(np.stack([env.step(rng.uniform(-1, 1, 2))[4]["shield_estimate"]
                              for _ in range(40)]))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_state_estimator_rows_at_once_are_the_per_row_filter(tmp_path, monkeypatch, backend):
    """StateEstimator.update steps all rows at once; each row's numbers are those of
    KalmanEstimator.estimate called row by row (the MPC's filter, its rules): bit for bit,
    through resets, a delay's history and a row whose monitor trips (a measurement 50 deg
    off: the row takes the raw measurement from then on, the others keep filtering)."""
    import copy

    import physafe.shield.estimate as estimate

    if backend == "numpy":
        monkeypatch.setattr(estimate, "compiled_ekf_step", lambda *a: None)
    path = tmp_path / "params.yaml"
    path.write_text("delay_steps: 1\n")
    shield = SafetyFilter.from_identified(path, noise_std=MODERATE_NOISE, estimator="ekf")
    est = estimate.estimator_for(shield)
    if est.backend != backend:
        pytest.skip("no C compiler")
    n = 5
    est.reset(n)
    reference = copy.deepcopy(est.kalman)  # the per-row path, fed the same inputs
    rng = np.random.default_rng(3)
    x = np.zeros((n, 4))
    sent = [np.zeros((n, 2)), np.zeros((n, 2))]  # 1-step delay: the command 2 steps back
    params = shield.params
    for t in range(60):
        volts = params.v_max * sent[-2]  # what acted over the last step
        if t:  # the plant is the model: the filter's monitor stays quiet
            x = np.stack([np.array(rk4_components(tuple(x[i]), tuple(volts[i]), params, 0.1,
                                                  5)) for i in range(n)])
        y = x + rng.normal(size=(n, 4)) * MODERATE_NOISE
        if t == 30:
            y[2, 0] += math.radians(50.0)  # row 2's monitor trips
        if t in (20, 45):  # rows 1 and 4 start a new episode
            est.reset_rows(np.array([False, True, False, False, True]))
            reference.started[[1, 4]] = False
            reference.consistent[[1, 4]] = True
            reference.nis_mean[[1, 4]] = 4.0
            sent = [np.where(np.isin(np.arange(n), [1, 4])[:, None], 0.0, c) for c in sent]
        got = est.update(y)
        want = np.stack([reference.estimate(i, y[i], volts[i]) for i in range(n)])
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(est.kalman.p, reference.p)
        np.testing.assert_array_equal(est.kalman.nis_mean, reference.nis_mean)
        commands = rng.uniform(-0.3, 0.3, (n, 2))
        est.sent(commands)
        sent = [sent[-1], commands]
    assert est.kalman.consistent.tolist() == reference.consistent.tolist() \
        == [True, True, False, True, True]


def test_state_estimator_one_row_is_the_batched_filter(tmp_path):
    """One row takes the row's own call, the batched call's numbers: the same measurements
    through a 1-row and a 2-row estimator (row 0 of each) agree bit for bit, through a
    reset and a tripped monitor."""
    path = tmp_path / "params.yaml"
    path.write_text("delay_steps: 1\n")
    shield = SafetyFilter.from_identified(path, noise_std=MODERATE_NOISE, estimator="ekf")
    from physafe.shield.estimate import estimator_for

    one, two = estimator_for(shield), estimator_for(shield)
    one.reset(1)
    two.reset(2)
    rng = np.random.default_rng(5)
    x = np.zeros(4)
    params = shield.params
    sent = [np.zeros(2), np.zeros(2)]  # 1-step delay: the command 2 steps back acted
    for t in range(40):
        if t:
            x = np.array(rk4_components(tuple(x), tuple(params.v_max * sent[-2]), params,
                                        0.1, 5))
        y = x + rng.normal(size=4) * MODERATE_NOISE
        if t == 25:
            y[0] += math.radians(50.0)  # the monitor trips
        if t == 15:
            one.reset_rows(np.array([True]))
            two.reset_rows(np.array([True, False]))
        got_one = one.update(y[None])
        got_two = two.update(np.stack([y, y * 0.5]))
        np.testing.assert_array_equal(got_one[0], got_two[0])
        np.testing.assert_array_equal(one.kalman.p[0], two.kalman.p[0])
        c = rng.uniform(-0.3, 0.3, 2)
        one.sent(c[None])
        two.sent(np.stack([c, -c]))
        sent = [sent[-1], c]
    assert not one.kalman.consistent[0]
