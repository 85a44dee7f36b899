"""System identification (physafe.identification): recovery of a simulated plant's known
parameters, the poor-excitation warning, CSV validation, params.yaml and the command line.

The truth is the drawn plant's own parameters (physafe.envs.plant), compared as the data
can determine them (Kpp, Dp, Ksp, Dc rescaled to the fixed nominal Jp and Dt, which a
hand calculation of the pitch equation's ratios gives).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from physafe.cli import main
from physafe.dynamics import Aero2Params, rk4_step
from physafe.envs.task import make_task
from physafe.identification import (
    DataError,
    Experiment,
    IdentificationWarning,
    identify,
    load_params_yaml,
    read_csv,
    save_params_yaml,
    write_csv,
)
from physafe.identification.excite import record_excitation
from physafe.identification.fit import DEFAULT_FIT, identifiable_values
from physafe.identification.run import PLANT_FIT

P = Aero2Params()


def test_identifiable_values_by_hand():
    p = P.replace(Jp=0.03, Dt=0.2, Kpp=3e-4, Dp=2e-3, Ksp=0.025, Dc=1e-4)
    v = identifiable_values(p)
    # the pitch equation divided by Jp: Dt Kpp / Jp, Dp / Jp, Ksp / Jp must be kept
    assert v["Kpp"] * P.Dt / P.Jp == pytest.approx(0.2 * 3e-4 / 0.03)
    assert v["Dp"] / P.Jp == pytest.approx(2e-3 / 0.03)
    assert v["Ksp"] / P.Jp == pytest.approx(0.025 / 0.03)
    assert v["Dc"] / P.Jp == pytest.approx(1e-4 / 0.03)
    assert v["K"] == p.K and v["Jp"] == P.Jp


def _plant_task(level="moderate", seed=3):
    return make_task(mismatch=level, mismatch_seed=seed)


def test_noise_free_recovery_to_half_a_percent():
    task = _plant_task()
    record, true = record_excitation(task, 40.0, seed=3, noise=False)
    assert math.degrees(np.abs(true[:, 0]).max()) < 30.0  # a safe experiment
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        result = identify([record], PLANT_FIT)
    truth = identifiable_values(task.plant.params)
    for name in PLANT_FIT:
        assert result.estimate[name] == pytest.approx(truth[name], rel=5e-3), name
    assert result.validation["identified"]["theta_rmse_deg"] < 0.2 * \
        result.validation["start"]["theta_rmse_deg"]


def test_realistic_noise_recovery_to_a_few_percent():
    # a rig's noise: encoder quantisation and 1 rad/s tachometer noise (the preset's own,
    # larger observation noise switched off)
    task = make_task(mismatch="moderate", mismatch_seed=5, obs_noise_std=(0, 0, 0, 0))
    record, _ = record_excitation(task, 60.0, seed=5, noise=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        result = identify([record], PLANT_FIT)
    truth = identifiable_values(task.plant.params)
    for name in ("Kpp", "Ksp", "K", "tau", "K1_scale", "tau1_scale", "reverse_thrust_ratio"):
        assert result.estimate[name] == pytest.approx(truth[name], rel=0.03), name
    for name in PLANT_FIT:  # the weak ones (Dp, v_deadzone, Dc): within 3 standard errors
        assert abs(result.estimate[name] - truth[name]) < 3 * result.stderr[name] + \
            0.01 * abs(truth[name]), name
        if result.stderr[name] > 0.1 * result.estimate[name]:
            assert any(name in w for w in result.warnings)  # and said so
    # encoder quantisation 0.125 deg -> std 0.036 deg; tachometer noise 1 rad/s
    assert math.degrees(result.noise["theta"]) == pytest.approx(0.036, rel=0.4)
    assert result.noise["omega0"] == pytest.approx(1.0, rel=0.2)


def _common_mode_record(seconds=30.0):
    """Both rotors get the same voltage: no differential thrust, Kpp has no effect."""
    rng = np.random.default_rng(0)
    n = int(seconds / 0.1)
    v = np.repeat(rng.choice([-6.0, 6.0], size=(n // 5, 1)), 5, axis=0)[:n]
    x = np.array([0.1, 0.0, 0.0, 0.0])
    states = []
    for k in range(n):
        states.append(x)
        x = rk4_step(x, np.array([v[k, 0], v[k, 0]]), P)
    s = np.array(states)
    # measured as a rig measures it (0.125 deg encoder steps, 1 rad/s tachometer noise): on
    # noise-free data the residual, and with it every standard error, is ~0, and whether Kpp
    # is flagged rested on round-off (it was not, on this project's 2026-12 machines)
    q = math.radians(0.125)
    omega = s[:, 2:] + np.random.default_rng(1).normal(0.0, 1.0, (n, 2))
    return Experiment("common", 0.1, np.round(s[:, 0] / q) * q, omega, np.hstack([v, v]))


def test_poor_excitation_warns():
    with pytest.warns(IdentificationWarning, match="Kpp"):
        result = identify([_common_mode_record()], DEFAULT_FIT)
    assert result.warnings


def _write(tmp_path, text, name="d.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


HEADER = "time_s,theta_rad,omega0_rad_s,omega1_rad_s,voltage0_V,voltage1_V"


def _rows(n=25, dt=0.1, change=None):
    lines = [HEADER]
    for k in range(n):
        row = [f"{k * dt:.3f}", "0.01", "1.0", "-1.0", "2.0", "-2.0"]
        for (line, col), value in (change or {}).items():
            if line == k:
                row[col] = value
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("text, match", [
    (_rows().replace("omega1_rad_s", "omega_1"), r"d.csv:1: column 'omega_1'.*did you mean"),
    (_rows().replace(",voltage1_V", "").replace(",-2.0\n", "\n"), r"missing column.*voltage1"),
    (_rows(change={(3, 1): "nan"}), r"d.csv:5: column 'theta_rad'.*not finite"),
    (_rows(change={(3, 1): "abc"}), r"d.csv:5: column 'theta_rad'.*not a number"),
    (_rows(change={(4, 0): "0.2"}), r"d.csv:6: column 'time_s'.*does not increase"),
    (_rows(change={(4, 0): "0.41"}), r"d.csv:6: column 'time_s'.*sample period"),
    (_rows(n=10), r"10 samples; need at least 20"),
    (_rows(change={(7, 4): "24.5"}), r"d.csv:9: column 'voltage0_V'.*\[-24.0, 24.0\]"),
    (_rows(dt=0.2), r"sample period 0.2 s; allowed at most 0.1 s"),
])
def test_bad_data_refused_with_file_line_column(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        read_csv(_write(tmp_path, text))


def test_csv_round_trip_and_experiment_column(tmp_path):
    rng = np.random.default_rng(1)
    exps = [Experiment(f"e{i}", 0.05, rng.normal(size=30), rng.normal(size=(30, 2)),
                       rng.uniform(-24, 24, (30, 2)), rng.normal(size=30)) for i in range(2)]
    path = write_csv(tmp_path / "two.csv", exps)
    back = read_csv(path)
    assert [e.name for e in back] == ["two:e0", "two:e1"]
    for a, b in zip(exps, back):
        assert b.dt == pytest.approx(0.05)
        np.testing.assert_array_equal(a.theta, b.theta)
        np.testing.assert_array_equal(a.voltage, b.voltage)
        np.testing.assert_array_equal(a.theta_dot, b.theta_dot)
    text = path.read_text().splitlines()
    text.append(text[1])  # e0 again after e1: not contiguous
    _write(tmp_path, "\n".join(text) + "\n", "bad.csv")
    with pytest.raises(DataError, match="contiguous"):
        read_csv(tmp_path / "bad.csv")


def test_params_yaml_round_trip_and_errors(tmp_path):
    p = P.replace(Kpp=3e-4, v_deadzone=0.2, thrust_quadratic=True)
    save_params_yaml(p, tmp_path / "params.yaml", "a header")
    assert load_params_yaml(tmp_path / "params.yaml") == p
    assert load_params_yaml(tmp_path) == p  # a directory means its params.yaml
    (tmp_path / "bad.yaml").write_text("Kpp: -1\n")
    with pytest.raises(ValueError, match="bad.yaml.*Kpp"):
        load_params_yaml(tmp_path / "bad.yaml")
    (tmp_path / "bad2.yaml").write_text("kpp: 1\n")
    with pytest.raises(ValueError, match="unknown Aero2Params field.*kpp"):
        load_params_yaml(tmp_path / "bad2.yaml")
    with pytest.raises(FileNotFoundError):
        load_params_yaml(tmp_path / "missing.yaml")


def test_cli_identify_from_csv(tmp_path):
    task = make_task(params={"K": 17.0, "tau": 0.18})
    record, _ = record_excitation(task, 20.0, seed=0, noise=False)
    write_csv(tmp_path / "rig.csv", [record])
    out = tmp_path / "id"
    assert main(["identify", "--data", str(tmp_path / "rig.csv"), "--fit", "K,tau",
                 "--out", str(out)]) == 0
    p = load_params_yaml(out / "params.yaml")
    assert p.K == pytest.approx(17.0, rel=1e-4) and p.tau == pytest.approx(0.18, rel=1e-4)
    report = (out / "report.md").read_text()
    assert "| K |" in report and "Jp" in report and (out / "validation.png").exists()
    assert main(["identify", "--data", str(tmp_path / "rig.csv"), "--fit", "Jp",
                 "--out", str(out)]) == 2  # not identifiable: refused
