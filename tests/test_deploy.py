"""physafe deploy: the real-time loop, its safe stops, its log and eval.json.

Most tests use ``PlantRig``, an in-process :class:`physafe.rig.Rig` that steps a plant with
the simulator's own integrator (``rk4_components``) and never sleeps (its clock is the
sample count), with injectable faults. With a measured pitch rate and no noise, the deploy
loop is the simulator's closed loop, so its metrics must equal ``physafe evaluate``'s.
The last tests run the same deployment against the process-based ``SimulatedRig``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import time

import numpy as np
import pytest

from physafe.dynamics import CONTROL_DT, SUBSTEPS, Aero2Params, rk4_components
from physafe.dynamics.model import SCALAR_OPS
from physafe.identification.data import read_csv
from physafe.rig.base import Rig, RigError, RigSample
from physafe.rig.deploy import deploy
from physafe.rig.loop import PHASES

pytest.importorskip("casadi")


class PlantRig(Rig):
    """A rig stepping ``params`` in process; ``faults``: {read index: kind}."""

    period = CONTROL_DT

    def __init__(self, params: Aero2Params | None = None, max_voltage: float = 24.0,
                 measure_rate: bool = False, quantise: bool = False, faults=None,
                 fail_open: bool = False, x0=(0.0, 0.0, 0.0, 0.0), pace: float = 0.0):
        self.params = params or Aero2Params()
        self.max_voltage = max_voltage
        self.measure_rate, self.quantise = measure_rate, quantise
        self.faults = dict(faults or {})
        self.fail_open = fail_open
        self.pace = pace  # wall seconds per sample (0: as fast as the loop reads)
        self.x = tuple(float(v) for v in x0)
        self.v = (0.0, 0.0)
        self.k = 0
        self.writes: list[tuple[int, tuple]] = []  # (read index, volts)
        self.stops: list[int] = []  # read index at each safe_stop
        self.opened = self.closed = False
        self.last: RigSample | None = None

    def open(self):
        if self.fail_open:
            raise RigError("HIL open failed: -1073 (board 'usb0' not found)")
        self.opened = True

    def read(self) -> RigSample:
        if self.pace:
            time.sleep(self.pace)
        if self.k > 0:  # the held command acts over the period before this sample
            self.x = rk4_components(self.x, self.v, self.params, CONTROL_DT, SUBSTEPS,
                                    SCALAR_OPS)
        fault = self.faults.get(self.k)
        if fault == "frozen":  # a frozen encoder stays frozen
            self.faults[self.k + 1] = "frozen"
        k, self.k = self.k, self.k + 1
        theta = self.x[0]
        if self.quantise:
            q = 2 * math.pi / 2880
            theta = round(theta / q) * q
        s = RigSample(k * CONTROL_DT, theta, self.x[2], self.x[3],
                      self.x[1] if self.measure_rate else None)
        if fault == "nan":
            s = RigSample(s.t, float("nan"), s.omega0, s.omega1, s.theta_dot)
        elif fault == "spike":
            s = RigSample(s.t, s.theta + math.radians(20), s.omega0, s.omega1, s.theta_dot)
        elif fault == "stale":
            s = self.last
        elif fault == "frozen":
            s = RigSample(s.t, self.last.theta, s.omega0, s.omega1, s.theta_dot)
        elif fault == "dropout":
            raise RigError("HIL read timed out (no sample)")
        self.last = s
        return s

    def _write(self, voltages):
        self.v = (float(voltages[0]), float(voltages[1]))
        self.writes.append((self.k, self.v))

    def safe_stop(self):
        self.v = (0.0, 0.0)
        self.stops.append(self.k)

    def close(self):
        self.safe_stop()
        self.closed = True


def _steps_csv(path, degrees, seconds):
    n = round(seconds / CONTROL_DT)
    lines = ["time_s,target_deg"] + [f"{k * CONTROL_DT:.1f},{degrees}" for k in range(n)]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_noise_free_deploy_equals_physafe_evaluate(tmp_path):
    """Measured rate, no noise: the loop is the simulator's closed loop, so eval.json holds
    evaluate's numbers (LQI on the profile, 760 steps)."""
    from physafe.evaluation.evaluate_run import evaluate_target

    rig = PlantRig(measure_rate=True)
    result = deploy("lqi", rig, tmp_path / "d", reference="profile", estimator="diff",
                    max_missed=None, hard_margin_deg=30.0)
    ref = evaluate_target("lqi", reference="profile", out=tmp_path / "e")
    assert result["stop"]["reason"] == "completed"
    assert result["steps"] == 760
    for key in ("rmse_deg", "rmse_safe_deg", "violation_rate", "max_abs_theta_deg",
                "return_mean", "max_exceedance_deg"):
        assert result[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-9), key
    assert result["violation_rate"] > 0  # the LQI follows 40 deg past the limit
    on_disk = json.loads((tmp_path / "d" / "eval.json").read_text())
    assert on_disk["rmse_deg"] == result["rmse_deg"]
    # the log: every sample, the command held after it, identify's reader accepts it
    (e,) = read_csv(tmp_path / "d" / "log.csv")
    assert e.samples == 10 + 760 + 1  # preflight, steps, the last step's outcome
    assert e.dt == pytest.approx(CONTROL_DT)
    run_v = [v for _, v in rig.writes[11:]]  # the preflight: 1 + 10 zero commands
    np.testing.assert_allclose(e.voltage[10:770], run_v, rtol=0, atol=0)
    assert e.voltage[-1].tolist() == [0.0, 0.0]
    assert rig.v == (0.0, 0.0) and rig.closed


def test_log_feeds_physafe_identify_unchanged(tmp_path):
    from physafe.cli import main

    p = Aero2Params().replace(Ksp=Aero2Params().Ksp * 1.2)
    deploy("lqi", PlantRig(p, quantise=True), tmp_path / "d", reference="steps",
           seconds=25, max_missed=None)
    assert main(["identify", "--data", str(tmp_path / "d" / "log.csv"), "--out",
                 str(tmp_path / "id"), "--fit", "Ksp,Dp"]) == 0
    fit = json.loads((tmp_path / "id" / "fit.json").read_text())
    ksp = next(r for r in fit["parameters"] if r["name"] == "Ksp")
    assert ksp["estimate"] == pytest.approx(p.Ksp, rel=0.03)


@pytest.mark.parametrize("fault, reason", [("nan", "nan"), ("spike", "jump"),
                                           ("stale", "stale"), ("dropout", "rig_error"),
                                           ("frozen", "frozen")])
def test_each_fault_stops_in_its_period_with_the_log_intact(tmp_path, fault, reason):
    at = 10 + 12  # read index of the faulty sample (after 10 preflight samples), mid-rise
    rig = PlantRig(faults={at: fault}, quantise=True)
    ref = _steps_csv(tmp_path / "r.csv", 20.0, 10)
    result = deploy("lqi", rig, tmp_path / "d", reference=ref, max_missed=None)
    assert result["stop"]["reason"] == reason
    # stopped right after reading the faulty sample; a frozen encoder once the model's
    # shadow has moved 3 deg away (within its 5-sample window)
    late = rig.stops[0] - (at + 1)
    assert late == 0 if fault != "frozen" else 0 <= late < 5  # FROZEN_WINDOW
    assert all(k <= at + late for k, _ in rig.writes)  # nothing written after the stop
    (e,) = read_csv(tmp_path / "d" / "log.csv")  # intact: identify reads it
    assert e.samples == at + late  # every period before the stopping sample
    assert rig.v == (0.0, 0.0)
    assert result["steps"] == 12 - 1 + late


def test_hard_limit_stop(tmp_path):
    ref = _steps_csv(tmp_path / "r.csv", 40.0, 30)
    rig = PlantRig()
    result = deploy("lqi", rig, tmp_path / "d", reference=ref, hard_margin_deg=3.0,
                    max_missed=None)
    assert result["stop"]["reason"] == "hard_limit"
    theta = read_csv(tmp_path / "d" / "log.csv")[0].theta
    assert np.abs(theta).max() <= math.radians(33.0)  # the crossing sample is not logged
    assert rig.v == (0.0, 0.0)


def test_shield_keeps_the_limit_where_the_bare_controller_violates(tmp_path):
    ref = _steps_csv(tmp_path / "r.csv", 40.0, 8)
    bare = deploy("lqi", PlantRig(), tmp_path / "a", reference=ref, max_missed=None)
    shielded = deploy("lqi", PlantRig(), tmp_path / "b", reference=ref, shield=True,
                      max_missed=None)
    assert bare["violation_rate"] > 0.2
    assert shielded["violation_rate"] == 0.0
    assert shielded["shield_intervention_rate"] > 0
    assert shielded["max_abs_theta_deg"] <= 30.0
    log = (tmp_path / "b" / "log.csv").read_text().splitlines()
    cols = log[0].split(",")
    flags = [int(r.split(",")[cols.index("loop_shield_intervened")]) for r in log[1:]]
    assert sum(flags) == round(shielded["shield_intervention_rate"] * 80)


@pytest.mark.parametrize("sig, reason", [(signal.SIGINT, "sigint"),
                                         (signal.SIGTERM, "sigterm")])
def test_signals_stop_within_one_period(tmp_path, sig, reason):
    rig = PlantRig()

    def hook(k):
        if k == 5:
            os.kill(os.getpid(), sig)

    old = signal.getsignal(sig)
    result = deploy("lqi", rig, tmp_path / "d", reference="steps", seconds=5,
                    act_hook=hook, max_missed=None)
    assert result["stop"]["reason"] == reason
    assert rig.stops[0] == 10 + 6 + 1  # the next sample's read, before its command
    assert rig.v == (0.0, 0.0)
    assert signal.getsignal(sig) is old  # handlers restored


def test_missed_deadline_is_logged_and_two_in_a_row_stop(tmp_path):
    rig = PlantRig()

    def hook(k):
        if k in (3, 7, 8):
            time.sleep(0.3)

    result = deploy("lqi", rig, tmp_path / "d", reference="steps", seconds=5,
                    act_hook=hook, deadline_s=0.25, max_lag_periods=None)
    assert result["stop"]["reason"] == "deadline"
    assert result["loop"]["deadline_misses"] == 3
    log = (tmp_path / "d" / "log.csv").read_text().splitlines()
    cols = log[0].split(",")
    miss = [int(r.split(",")[cols.index("loop_deadline_miss")]) for r in log[11:]]
    assert miss == [0, 0, 0, 1, 0, 0, 0, 1, 1]  # the late commands were still written
    assert len(rig.writes) == 11 + 9 and rig.v == (0.0, 0.0)


def test_a_loop_behind_the_rig_clock_stops(tmp_path):
    """A stall of 0.3 s on a real-time rig clock: the next samples arrive late -> stale."""
    class RealTimeRig(PlantRig):
        def open(self):
            super().open()
            self.t_wall = time.perf_counter()

        def read(self):
            s = super().read()
            delay = self.t_wall + s.t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            return s

    def hook(k):
        if k == 3:
            time.sleep(0.3)

    rig = RealTimeRig()
    result = deploy("lqi", rig, tmp_path / "d", reference="steps", seconds=2,
                    act_hook=hook, max_missed=None)
    assert result["stop"]["reason"] == "stale" and "behind" in result["stop"]["detail"]
    assert rig.v == (0.0, 0.0)


def test_a_raising_controller_leaves_the_rig_at_zero(tmp_path):
    rig = PlantRig()

    def hook(k):
        if k == 4:
            raise RuntimeError("boom")

    result = deploy("lqi", rig, tmp_path / "d", reference="steps", seconds=5,
                    act_hook=hook, max_missed=None)
    assert result["stop"]["reason"] == "error" and "boom" in result["stop"]["detail"]
    assert rig.v == (0.0, 0.0) and rig.closed


def test_action_range_refused_or_rescaled_never_clipped(tmp_path):
    with pytest.raises(ValueError, match=r"24 V.*15 V.*--rescale-actions"):
        deploy("lqi", PlantRig(max_voltage=15.0), tmp_path / "a", seconds=5)
    rig = PlantRig(max_voltage=15.0)
    ref = _steps_csv(tmp_path / "r.csv", 25.0, 5)
    result = deploy("lqi", rig, tmp_path / "b", reference=ref, rescale_actions=True,
                    max_missed=None)
    volts = np.array([v for _, v in rig.writes])
    assert result["action"] == {"v_scale": 15.0, "rescaled": True, "rig_max_voltage": 15.0}
    assert np.abs(volts).max() == pytest.approx(15.0)  # a = +/-1 is the rig's 15 V


def test_bad_input_is_refused_with_the_rig_at_zero(tmp_path):
    from physafe.cli import main

    with pytest.raises(ValueError, match="rig spec 'usb:3'"):
        deploy("lqi", "usb:3", tmp_path / "a")
    ref = _steps_csv(tmp_path / "far.csv", 50.0, 5)
    rig = PlantRig()
    with pytest.raises(ValueError, match=r"50.00 deg beyond the target range.*40"):
        deploy("lqi", rig, tmp_path / "b", reference=ref)
    assert not rig.opened and not rig.writes
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "log.csv").write_text("x\n")
    with pytest.raises(ValueError, match="already holds a log"):
        deploy("lqi", PlantRig(), tmp_path / "c")
    rig = PlantRig(fail_open=True)
    with pytest.raises(RigError, match="-1073"):
        deploy("lqi", rig, tmp_path / "d", seconds=5)
    assert rig.stops and not rig.writes and rig.closed
    assert main(["deploy", "lqi", "--rig", "bogus:1", "--out", str(tmp_path / "e")]) == 2


def test_policy_for_another_limit_is_refused(tmp_path):
    from physafe.config import load_config, save_config
    from physafe.training import build_policy, save_policy

    cfg = load_config(None, ["task.theta_max_deg=25"])
    run = tmp_path / "run"
    run.mkdir()
    save_config(cfg, run / "config.yaml")
    save_policy(build_policy(cfg, 10, 2), cfg, 10, run / "policy.pt")
    with pytest.raises(ValueError, match=r"theta_max_deg = 25.*--theta-max 30"):
        deploy(str(run), PlantRig(), tmp_path / "d", theta_max_deg=30.0)
    result = deploy(str(run), PlantRig(), tmp_path / "e", seconds=3, max_missed=None)
    assert result["stop"]["reason"] == "completed"
    assert math.isfinite(result["predicted_violation_rate"])


def _untrained_run(tmp_path, overrides=()):
    from physafe.config import load_config, save_config
    from physafe.training import build_policy, save_policy

    cfg = load_config(None, list(overrides))
    run = tmp_path / "run"
    run.mkdir()
    save_config(cfg, run / "config.yaml")
    save_policy(build_policy(cfg, 10, 2), cfg, 10, run / "policy.pt")
    return run


@pytest.mark.slow  # ~10 s CPU: real PPO updates and identifications while the rig holds
def test_rig_finetune_updates_policy_and_model_and_resumes(tmp_path):
    """5 s episodes, a model update once 10 s of data exist: the policy changes,
    models.csv holds the fit with standard errors (Ksp of the rig's plant, +20 %), the
    rig ends at zero; a second call resumes (episode count, log appended)."""
    import csv

    import torch

    from physafe.rig.online import rig_finetune

    run = _untrained_run(tmp_path, ["safety.lam=0"])
    p = Aero2Params().replace(Ksp=Aero2Params().Ksp * 1.2)
    before = torch.load(run / "policy.pt", weights_only=False)["state_dict"]
    rig = PlantRig(p, quantise=True, pace=0.005)  # 20x real time while it holds
    out = tmp_path / "ft"
    summ = rig_finetune(str(run), rig, out, minutes=0.25, episode_seconds=5.0,
                        reidentify_every=1, identify_seconds=30, fit=("Ksp",))
    # rig time also passes while the rig holds during updates (this rig never sleeps)
    assert summ["stop"] == "completed" and summ["episodes"] >= 2
    assert rig.v == (0.0, 0.0)
    after = torch.load(out / "policy.pt", weights_only=False)["state_dict"]
    assert not torch.equal(before["actor.0.weight"], after["actor.0.weight"])
    rows = list(csv.DictReader((out / "models.csv").open()))
    assert len(rows) >= 1 and float(rows[-1]["Ksp_stderr"]) > 0
    assert float(rows[-1]["Ksp"]) == pytest.approx(p.Ksp, rel=0.1)
    log = (out / "log.csv").read_text().splitlines()
    cols = log[0].split(",")
    phases = {r.split(",")[cols.index("loop_phase")] for r in log[1:]}
    assert phases == {"0", "1", "2"}  # preflight, episodes, holds
    more = summ["rig_seconds"] / 60 + 0.05  # one more episode
    summ2 = rig_finetune(str(run), PlantRig(p, quantise=True, pace=0.005), out, minutes=more,
                         episode_seconds=5.0, reidentify_every=1, identify_seconds=30,
                         fit=("Ksp",))
    assert summ2["episodes"] > summ["episodes"]
    exps = read_csv(out / "log.csv")
    assert [e.name.split(":")[1] for e in exps] == ["session0", "session1"]


@pytest.mark.slow  # ~15 s CPU: PPO updates, identifications and EKF shields rebuilt
def test_rig_finetune_with_the_ekf_shield(tmp_path):
    """The shield certifies from the loop's EKF from the start (the identified model given)
    and after each model update (the new fit's filter); no violation, the rig at zero."""
    import csv

    from test_rig_shield_model import _identified_nominal

    from physafe.rig.online import rig_finetune

    run = _untrained_run(tmp_path, ["safety.lam=0"])
    (tmp_path / "id").mkdir()
    p = Aero2Params().replace(Ksp=Aero2Params().Ksp * 1.2)
    rig = PlantRig(p, quantise=True, pace=0.005)
    summ = rig_finetune(str(run), rig, tmp_path / "ft", minutes=0.25, episode_seconds=5.0,
                        reidentify_every=1, identify_seconds=30, fit=("Ksp",),
                        model_params=str(_identified_nominal(tmp_path / "id")),
                        shield_estimator="ekf")
    assert summ["stop"] == "completed" and summ["violating_samples"] == 0
    assert rig.v == (0.0, 0.0)
    rows = list(csv.DictReader((tmp_path / "ft" / "models.csv").open()))
    assert len(rows) >= 1


@pytest.mark.slow  # ~15 s CPU: PPO updates and identifications while the rig holds
def test_rig_finetune_keeps_the_starting_models_delay(tmp_path, monkeypatch):
    """A starting model identified with a 1-step delay and quadratic thrust (as identify
    writes for severe plants): the loop predicts through the delay, every model update is
    written with it (the next shield certifies through it), and the default fit takes kf
    for the thrust (Kpp is not a parameter of quadratic thrust)."""
    import csv
    import json

    from physafe.identification.fit import FitResult
    from physafe.identification.params_io import load_delay_steps, save_params_yaml
    from physafe.identification.run import fit_summary
    from physafe.rig import online

    delays = []
    loop_class = online.RigLoop

    def spy(*args, **kwargs):
        delays.append(kwargs.get("delay_steps", 0))
        return loop_class(*args, **kwargs)

    monkeypatch.setattr(online, "RigLoop", spy)
    run = _untrained_run(tmp_path, ["safety.lam=0"])
    model = Aero2Params(thrust_quadratic=True, kf=8.4e-7)
    stderr = {"kf": 1e-8}
    start = tmp_path / "id" / "params.yaml"
    save_params_yaml(model, start, "test", 1)
    fit = FitResult(params=model, start=Aero2Params(), fitted=tuple(stderr),
                    estimate={"kf": model.kf}, stderr=stderr, noise={"theta": 0.003},
                    condition_number=1.0, warnings=[], iterations=1, windows=1)
    (start.parent / "fit.json").write_text(json.dumps(fit_summary(fit)))
    summ = online.rig_finetune(str(run), PlantRig(quantise=True, pace=0.005), tmp_path / "ft",
                               minutes=0.25, episode_seconds=5.0, reidentify_every=1,
                               identify_seconds=30, model_params=str(start))
    assert summ["stop"] == "completed" and summ["model_updates"] >= 1
    assert delays == [1]
    updates = sorted((tmp_path / "ft" / "models").glob("update_*/params.yaml"))
    assert updates and all(load_delay_steps(u) == 1 for u in updates)
    rows = list(csv.DictReader((tmp_path / "ft" / "models.csv").open()))
    assert "kf" in rows[0] and "Kpp" not in rows[0]


# the shared test machine stalls processes for tenths of a second: a longer amplifier
# watchdog than the real rig's two periods, so that a stall is not a test failure
RIG = {"max_voltage": 24.0, "watchdog_periods": 20}


def test_deploy_on_the_simulated_rig_process_and_its_faults(tmp_path):
    """The same loop against the rig in its own process (speed-up 4): a shielded LQI run
    completes inside the limit and feeds identify's reader; a NaN injected at 2 s ends in a
    safe stop in the period that read it, the log intact."""
    res = deploy("lqi", "sim:moderate:11:4", tmp_path / "a", reference="steps", seconds=4,
                 shield=True, rig_options=RIG, max_missed=None)
    assert res["stop"]["reason"] == "completed" and res["violation_rate"] == 0.0
    assert read_csv(tmp_path / "a" / "log.csv")[0].samples == 10 + 40 + 1
    res = deploy("lqi", "sim:moderate:11:4", tmp_path / "b", reference="steps", seconds=4,
                 rig_options={**RIG, "faults": "nan@2"}, max_missed=None)
    assert res["stop"]["reason"] == "nan"
    (e,) = read_csv(tmp_path / "b" / "log.csv")
    assert e.samples == 20  # samples at t = 0 .. 1.9 s; the NaN at 2.0 s stopped the rig
    with pytest.raises(ValueError, match=r"24 V.*15 V"):  # the simulated rig's default 15 V
        deploy("lqi", "sim:moderate:11:4", tmp_path / "c", seconds=2)


def test_lockstep_rig_is_the_evaluated_plant(tmp_path):
    """lockstep:LEVEL:SEED steps the plant of physafe evaluate --mismatch LEVEL
    --mismatch-seed SEED: zero volts from rest leave it at rest; a command moves it as the
    env's step does (same preset, same seed)."""
    from physafe.envs import make_task
    from physafe.rig.deploy import open_spec

    rig = open_spec("lockstep:moderate:3")
    assert rig.task.plant == make_task(mismatch="moderate", mismatch_seed=3).plant
    res = deploy("lqi", rig, tmp_path / "d", reference="steps", seconds=5, shield=True,
                 max_missed=None)
    assert res["stop"]["reason"] == "completed" and res["violation_rate"] == 0.0
    assert read_csv(tmp_path / "d" / "log.csv")[0].samples == 10 + 50 + 1
    with pytest.raises(ValueError, match="lockstep:LEVEL:SEED"):
        open_spec("lockstep:moderate")


@pytest.mark.slow  # two identifications (~13 s on a loaded 2-core machine)
def test_rig_finetune_fit_realigns_for_the_plants_delay():
    """rig-finetune's online fit on a record of a plant with a 1-step actuation delay (the
    sample and the command written after it, as the loop logs them): re-aligned for the
    delay it recovers the rotor gain and lag exactly; without, the lag comes out biased."""
    import torch

    from physafe.envs import BatchedAero2Env, make_task
    from physafe.rig.online import _identify

    task = make_task(delay_steps=1, episode_seconds=100.0)
    env = BatchedAero2Env(1, task, dtype=torch.float64)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    rows, a = [], np.zeros(2)
    for k in range(200):
        if k % 5 == 0:
            a = rng.uniform(-0.6, 0.6, 2)
        x = env.physical_state[0].numpy().copy()
        rows.append((x[0], x[2], x[3], *(a * task.params.v_max)))
        env.step(torch.as_tensor(a[None]))
    start = Aero2Params(K=25.0, tau=0.25)
    aligned = _identify(np.array(rows), task.dt, start, ("K", "tau"), 20.0, delay_steps=1)
    assert aligned.estimate["K"] == pytest.approx(task.params.K, rel=1e-3)
    assert aligned.estimate["tau"] == pytest.approx(task.params.tau, rel=1e-3)
    naive = _identify(np.array(rows), task.dt, start, ("K", "tau"), 20.0)
    assert abs(naive.estimate["tau"] / task.params.tau - 1) > 0.2


def _record_mpc_limits(monkeypatch):
    """Spy: the hard problem's constraint limit (rad) at each MPC solve."""
    from physafe.controllers import mpc

    limits = []
    original = mpc._Problem.solve

    def solve(self, guess, params, limit=None):
        if not self.soft:
            limits.append(limit)
        return original(self, guess, params, limit)

    monkeypatch.setattr(mpc._Problem, "solve", solve)
    return limits


def test_rig_mpc_backs_off_by_the_loops_estimate(tmp_path, monkeypatch):
    """`deploy mpc` acts on the loop's estimate and tightens its constraint by 3 x that
    estimate's pitch std: with the difference estimator on a quantised encoder at rest the
    preflight's std is the count's floor, 0.125 deg / sqrt 12, so every solve's limit is
    30 - 0.05 (the MPC's margin) - 3 x 0.036084 deg; the loop's EKF gives its posterior std,
    below the sensor's."""
    limits = _record_mpc_limits(monkeypatch)
    deploy("mpc", PlantRig(quantise=True), tmp_path / "diff", reference="steps", seconds=3,
           estimator="diff", max_missed=None)
    expected = math.radians(30.0 - 0.05 - 3 * 0.125 / math.sqrt(12))
    assert len(limits) == 30 and limits == pytest.approx([expected] * 30, rel=0, abs=1e-12)
    limits.clear()
    deploy("mpc", PlantRig(quantise=True), tmp_path / "ekf", reference="steps", seconds=3,
           max_missed=None)
    backoff = math.radians(29.95) - np.array(limits)
    assert len(limits) == 30
    sensor = 3 * math.radians(0.125 / math.sqrt(12))
    # the filter's covariance shrinks from the sensor's as it converges (~0.73 x here)
    assert np.all(backoff > 0) and backoff[0] > backoff[-1] and backoff[-1] < 0.8 * sensor


def test_outside_estimate_backoff_by_value_and_no_double_filter():
    from physafe.controllers.mpc import MPCController

    mpc = MPCController(backoff_sigmas=2.0)
    assert mpc.backoff(0) == 0.0
    mpc.use_outside_estimate(lambda row: 0.01 * (row + 1))
    assert mpc.backoff(0) == pytest.approx(0.02) and mpc.backoff(1) == pytest.approx(0.04)
    filtered = MPCController(noise_std=(0.001, 0.01, 1.0, 1.0))
    with pytest.raises(ValueError, match="filtered twice"):
        filtered.use_outside_estimate(lambda row: 0.01)


def test_rig_mpc_behind_the_shield_is_handed_the_commands_sent(tmp_path, monkeypatch):
    """`deploy mpc --shield` on 40 deg steps: the shield brakes, and after each period the
    MPC is handed the command the rig was sent (log.csv's executed), not its own plan."""
    from physafe.controllers import mpc

    handed = []
    original = mpc.MPCController.sent

    def spy(self, actions):
        handed.append(np.array(actions, dtype=np.float64).reshape(2))
        return original(self, actions)

    monkeypatch.setattr(mpc.MPCController, "sent", spy)
    ref = _steps_csv(tmp_path / "r.csv", 40.0, 4)
    res = deploy("mpc", PlantRig(), tmp_path / "d", reference=ref, shield=True,
                 max_missed=None)
    assert res["shield_intervention_rate"] > 0
    with (tmp_path / "d" / "log.csv").open() as handle:
        run = [r for r in csv.DictReader(handle) if r["loop_phase"] == str(PHASES["run"])]
    run = run[:-1]  # the last row: the final outcome sample, after the last command
    executed = np.array([[float(r["loop_executed0"]), float(r["loop_executed1"])]
                         for r in run])
    proposed = np.array([[float(r["loop_proposed0"]), float(r["loop_proposed1"])]
                         for r in run])
    assert len(handed) == len(run) and np.any(executed != proposed)
    np.testing.assert_allclose(np.array(handed), executed, rtol=0, atol=1e-12)


def test_rig_reports_the_shield_fields_of_the_evaluation(tmp_path):
    """eval.json of a shielded deploy has every shield field the simulated evaluation's has
    (one definition, physafe.shield.wrappers.shield_report), by value where fixed."""
    from physafe.controllers import make_controller
    from physafe.envs import make_task
    from physafe.shield import SafetyFilter, ShieldedController

    res = deploy("lqi", PlantRig(), tmp_path / "d", reference="steps", seconds=3,
                 shield=True, max_missed=None)
    simulated = ShieldedController(make_controller("lqi", make_task()), SafetyFilter())
    simulated.reset(1)
    assert {k for k in simulated.report() if k.startswith("shield_")} <= set(res)
    assert res["shield_delay_steps"] == 0 and res["shield_uncertainty"] is None
    assert res["shield_estimator"] is None and res["shield_horizon"] == SafetyFilter().horizon
    assert res["shield_terminal_covers_noise"] == SafetyFilter().terminal_covers_noise
    assert 0 <= res["shield_intervention_rate"] <= 1
