"""SimulatedRig: the rig process's logic (in-process, no clock), then the real processes
over their sockets (sped up), faults, the watchdog, a SIGKILLed client, and no leftovers."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import physafe.rig.simulated as simulated
from physafe.rig import RigError, make_rig
from physafe.rig.base import parse_spec
from physafe.rig.sim_server import OP_ENABLE, OP_STOP, OP_WRITE, Server, build_plant
from physafe.rig.simulated import SimulatedRig, pid_alive, shutdown_launcher, sim_config

ROOT = Path(__file__).resolve().parents[1]
Q = 2 * math.pi / 2880  # one pitch encoder count, rad


@pytest.fixture(scope="module", autouse=True)
def no_leftover_processes():
    """Every rig process this module starts is gone at its end; the launcher too."""
    pids = []
    original = simulated.start_server

    def tracking(*args, **kwargs):
        handle = original(*args, **kwargs)
        pids.append(handle.pid)
        return handle

    simulated.start_server = tracking  # SimulatedRig.open and the tests below go through it
    try:
        yield pids
    finally:
        simulated.start_server = original
        deadline = time.monotonic() + 5.0
        while any(pid_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.01)
        left = [p for p in pids if pid_alive(p)]
        for p in left:
            os.kill(p, signal.SIGKILL)
        launcher = simulated._LAUNCHER.pid
        shutdown_launcher()
        assert not left, f"rig processes left running: {left}"
        assert launcher is None or not pid_alive(launcher)


def events(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


# -- the rig process's logic, driven by hand (no clock, no socket) -------------------------

def server(**kw):
    cfg = sim_config(**kw)
    return Server(cfg, build_plant(cfg))


def test_watchdog_zeroes_two_periods_after_the_last_command_and_latches():
    s = server(noise=False)
    s.on_command(OP_ENABLE, 0, 0, 0.0)
    s.on_command(OP_WRITE, 5.0, -3.0, 0.13)
    s.check_watchdog(0.3)
    s.plant.advance(0.3)
    assert s.plant.v == (5.0, -3.0) and math.isnan(s.tripped)
    s.check_watchdog(0.4)  # 0.13 + 2 x 0.1 = 0.33 has passed
    assert s.tripped == pytest.approx(0.33) and s.plant.v == (0.0, 0.0)
    assert s.plant.t == pytest.approx(0.33)  # integrated with 5/-3 V up to the trip, no further
    s.on_command(OP_WRITE, 5.0, 5.0, 0.45)  # latched: ignored
    s.plant.advance(0.6)
    assert s.plant.v == (0.0, 0.0)
    s.on_command(OP_ENABLE, 0, 0, 0.6)  # a new open clears it
    s.on_command(OP_WRITE, 2.0, 2.0, 0.61)
    s.plant.advance(0.7)
    assert math.isnan(s.tripped) and s.plant.v == (2.0, 2.0)
    # a command arriving late trips first (at its deadline), then is ignored
    s.on_command(OP_WRITE, 9.0, 9.0, 0.95)
    assert s.tripped == pytest.approx(0.81) and s.plant.v == (0.0, 0.0)


def test_client_gone_zeroes_at_once_or_at_an_overdue_watchdog(tmp_path):
    log = tmp_path / "events.jsonl"
    s = server(noise=False, event_log=log)
    s.on_command(OP_ENABLE, 0, 0, 0.0)
    s.on_command(OP_WRITE, 5.0, 5.0, 0.1)
    s.client_gone(0.15)
    assert s.plant.v == (0.0, 0.0) and s.plant.t == pytest.approx(0.15)
    s.log_file.close()
    s = server(noise=False, event_log=log)
    s.on_command(OP_ENABLE, 0, 0, 0.0)
    s.on_command(OP_WRITE, 5.0, 5.0, 0.1)
    s.client_gone(0.9)  # noticed late (the rig process stalled): zero at 0.1 + 0.2
    assert s.tripped == pytest.approx(0.3) and s.plant.v == (0.0, 0.0)
    s.log_file.close()
    gone = [e for e in events(log) if e["event"] in ("watchdog", "client_gone")]
    assert [e["t"] for e in gone] == pytest.approx([0.15, 0.3, 0.9])


def test_watchdog_periods_and_stop():
    s = server(noise=False, watchdog_periods=3)
    s.on_command(OP_ENABLE, 0, 0, 0.0)
    s.on_command(OP_WRITE, 1.0, 1.0, 0.0)
    s.check_watchdog(0.29)
    assert math.isnan(s.tripped)
    s.check_watchdog(0.3 + 1e-9)
    assert s.tripped == pytest.approx(0.3)
    s = server(noise=False)
    s.on_command(OP_ENABLE, 0, 0, 0.0)
    s.on_command(OP_WRITE, 4.0, 4.0, 0.05)
    s.on_command(OP_STOP, 0, 0, 0.08)
    assert s.plant.v == (0.0, 0.0) and not s.enabled
    s.on_command(OP_WRITE, 4.0, 4.0, 0.1)  # disabled amplifier: nothing driven
    s.plant.advance(0.5)
    assert s.plant.v == (0.0, 0.0) and math.isnan(s.tripped)  # no watchdog once stopped
    s = server(noise=False)
    s.on_command(OP_WRITE, 4.0, 4.0, 0.05)  # before enable: nothing driven
    s.plant.advance(0.2)
    assert s.plant.v == (0.0, 0.0)


def test_piecewise_voltages_integrate_as_the_model_does():
    from physafe.dynamics import Aero2Params, rk4_components

    s = server(noise=False)
    s.on_command(OP_ENABLE, 0, 0, 0.0)
    s.on_command(OP_WRITE, 10.0, 0.0, 0.03)
    s.plant.advance(0.1)
    s.on_command(OP_WRITE, 10.0, -4.0, 0.13)
    s.plant.advance(0.2)
    p = Aero2Params()
    x = (0.0,) * 4  # zero volts until 0.03 leaves the rest state as it is
    x = rk4_components(x, (10.0, 0.0), p, 0.07, 4)
    x = rk4_components(x, (10.0, 0.0), p, 0.03, 2)
    x = rk4_components(x, (10.0, -4.0), p, 0.07, 4)
    assert s.plant.x == pytest.approx(x, rel=1e-12, abs=1e-15)
    # the rotor lag by value: omega0 = K V (1 - exp(-(t - t_on)/tau)), t_on = 0.03
    assert s.plant.x[2] == pytest.approx(19.0 * 10 * (1 - math.exp(-0.17 / 0.165)), rel=1e-5)


def test_actuation_delay_of_the_severe_plant():
    s = server(level="severe", seed=4, noise=False)
    assert s.plant.delay == pytest.approx(0.1)  # one period (the preset's delay_steps = 1)
    s.on_command(OP_ENABLE, 0, 0, 0.0)
    s.on_command(OP_WRITE, 6.0, 0.0, 0.02)
    s.plant.advance(0.119)
    assert s.plant.v == (0.0, 0.0)
    s.plant.advance(0.121)
    assert s.plant.v == (6.0, 0.0)


def test_server_refuses_what_an_amplifier_would_not_drive():
    s = server(noise=False)
    s.on_command(OP_ENABLE, 0, 0, 0.0)
    s.on_command(OP_WRITE, 5.0, 5.0, 0.01)
    s.on_command(OP_WRITE, 16.0, 0.0, 0.05)  # beyond +/-15 V: zero, not clipped
    s.plant.advance(0.1)
    assert s.plant.v == (0.0, 0.0)
    s.on_command(OP_WRITE, math.nan, 0.0, 0.11)
    s.plant.advance(0.2)
    assert s.plant.v == (0.0, 0.0)


def test_faults_shape_what_is_sent():
    from physafe.rig.sim_server import SAMPLE

    s = server(noise=False, faults="dropout@0.2;stale@0.3;freeze@0.5+0.2;nan@0.8;"
                                   "spike@0.9:0.25")
    sent, raw = {}, {}
    for k in range(11):
        s.plant.x = (0.01 * k, 0.0, 0.0, 0.0)  # a known true pitch for sample k
        raw[k] = msg = s.sample(k)
        sent[k] = None if msg is None else SAMPLE.unpack(msg)
    theta = {k: (m[4] if m else None) for k, m in sent.items()}
    assert sent[2] is None  # dropout
    assert raw[3] == raw[1]  # stale: sample 1 again, time stamp and all
    assert theta[4] == pytest.approx(0.04)
    assert theta[5] == theta[6] == theta[4]  # frozen encoder: the last value read
    assert theta[7] == pytest.approx(0.07)  # thawed
    assert math.isnan(theta[8])  # NaN
    assert theta[9] == pytest.approx(0.09 + 0.25)  # spike on the true pitch
    assert theta[10] == pytest.approx(0.10)
    assert [m[3] for m in (sent[0], sent[1], sent[9])] == pytest.approx([0.0, 0.1, 0.9])
    assert [m[2] for m in (sent[0], sent[9])] == [0, 9]


# -- specs and bad input -------------------------------------------------------------------

def test_specs_and_their_errors(tmp_path):
    assert parse_spec("sim:moderate:3") == ("sim", {"level": "moderate", "seed": 3,
                                                    "speedup": 1.0})
    assert parse_spec("sim:severe:0:50")[1]["speedup"] == 50.0
    assert parse_spec("quanser") == ("quanser", {"board": "0"})
    assert parse_spec("quanser:0@tcpip://localhost:18950")[1]["board"] == \
        "0@tcpip://localhost:18950"
    assert parse_spec("sim:runs/a/params.yaml:20") == (
        "sim", {"params_path": "runs/a/params.yaml", "speedup": 20.0})
    for spec, match in (("mujoco:1", "unknown kind 'mujoco'"),
                        ("sim:extreme:1", "neither a LEVEL"),
                        ("sim:mild:x", "SEED 'x'"), ("sim:mild", "needs :SEED"),
                        ("sim:mild:1:0", r"SPEEDUP 0 outside"), ("", "empty")):
        with pytest.raises(ValueError, match=match) as err:
            make_rig(spec)
        assert "allowed forms: sim:LEVEL:SEED" in str(err.value)
    with pytest.raises(ValueError, match="params_path = .*no such params file"):
        make_rig(f"sim:{tmp_path}/missing.yaml")
    with pytest.raises(ValueError, match=r"latency \+ jitter = 0.1 s"):
        SimulatedRig(latency=0.05, jitter=0.05)
    with pytest.raises(ValueError, match=r"max_voltage = 30: allowed range \(0, 24\]"):
        SimulatedRig(max_voltage=30)
    with pytest.raises(ValueError, match="kind 'glitch' unknown"):
        SimulatedRig(faults="glitch@1")
    with pytest.raises(ValueError, match="watchdog_periods = 0.5"):
        SimulatedRig(watchdog_periods=0.5)
    rig = SimulatedRig()
    with pytest.raises(RigError, match="not open"):
        rig.read()
    with pytest.raises(RigError, match="not open"):
        rig.write([0, 0])
    rig.safe_stop()
    rig.close()


def test_a_params_file_names_the_plant(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("Jp: -1\n")
    with pytest.raises(RigError, match="failed to start: .*Jp = -1.0: must be > 0"):
        make_rig(f"sim:{bad}:20").open()
    good = tmp_path / "params.yaml"
    good.write_text("Jp: 0.03\nKsp: 0.025\n")
    with make_rig(f"sim:{good}:50", obs_noise_std=[0.0, 0.0, 0.5, 0.5]) as rig:
        rig.read()
        plant = rig.plant
    assert plant["params"]["Jp"] == 0.03 and plant["params"]["Ksp"] == 0.025
    assert plant["params"]["Kpp"] == 2.52e-4  # the rest nominal
    assert plant["obs_noise_std"] == [0.0, 0.0, 0.5, 0.5] and plant["delay_steps"] == 0


# -- the real processes --------------------------------------------------------------------

def test_rig_keeps_its_clock_and_drives_the_plant(tmp_path):
    from scipy.integrate import solve_ivp

    from physafe.dynamics import Aero2Params, f

    log = tmp_path / "events.jsonl"
    speedup = 20.0
    rig = make_rig(f"sim:none:0:{speedup:g}", noise=False, watchdog_periods=100,
                   event_log=log)
    before_open = time.monotonic()
    with rig:
        first = rig.read()
        rig.write([10.0, -4.0])
        samples, driven = [], 0
        while driven < 10 and len(samples) < 500:
            samples.append(rig.read())
            driven += rig.applied == (10.0, -4.0)
        received = time.monotonic()
        assert rig.plant["mismatch"] == "none"
    assert first.t == 0.0 and first.theta == 0.0 and first.theta_dot is None
    assert [s.t for s in samples] == pytest.approx([0.1 * k for k in range(1, len(samples) + 1)])
    # read blocks on the rig's clock: sample k can not arrive before k periods have run
    assert received - before_open >= samples[-1].t / speedup
    t_on = [e for e in events(log) if e["event"] == "command"][0]["t"]
    last = samples[-1]
    assert first.t < t_on < last.t - 0.9  # it took effect on arrival, after sample 0
    assert last.omega0 == pytest.approx(19.0 * 10 * (1 - math.exp(-(last.t - t_on) / 0.165)),
                                        rel=1e-5)
    ref = solve_ivp(lambda t, x: f(np.asarray(x), np.array([10.0, -4.0]), Aero2Params()),
                    (t_on, last.t), np.zeros(4), rtol=1e-10, atol=1e-12).y[:, -1]
    assert last.theta == pytest.approx(ref[0], rel=1e-4)
    assert last.omega1 == pytest.approx(ref[3], rel=1e-5)
    kinds = [e["event"] for e in events(log)]
    assert kinds[:2] == ["start", "enable"] and kinds[-2:] == ["bye", "exit"]


def test_sample_timing_is_the_environments_zero_order_hold(tmp_path):
    from physafe.dynamics import Aero2Params, rk4_components

    log = tmp_path / "events.jsonl"
    commands = [(6.0 + k % 3, 2.0 - k % 2) for k in range(10)]
    got = []
    with SimulatedRig(speedup=2.0, noise=False, command_timing="sample", event_log=log,
                      watchdog_periods=100) as rig:
        for u in commands:
            got.append(rig.read())
            rig.write(u)
        got.append(rig.read())
    late = [e["seq"] for e in events(log) if e["event"] == "late"]
    on_time = min(late) if late else len(commands)  # a loaded machine may miss a deadline
    assert on_time >= 5, f"the loop missed its deadline at sample {on_time}"
    x, p = (0.0,) * 4, Aero2Params()
    for k in range(on_time + 1):
        s = got[k]
        assert (s.theta, s.omega0, s.omega1) == pytest.approx((x[0], x[2], x[3]), rel=1e-12,
                                                              abs=1e-15)
        if k < len(commands):
            x = rk4_components(x, commands[k], p, 0.1, 5)


def test_measurements_are_quantised_and_noisy_as_the_preset_says():
    with SimulatedRig("moderate", 2, 50.0, watchdog_periods=100, rate_channel=True) as rig:
        rig.write([8.0, 0.0])
        samples = [rig.read() for _ in range(15)]
        plant = rig.plant
    assert plant["mismatch"] == "moderate" and plant["mismatch_seed"] == 2
    counts = np.array([s.theta for s in samples]) / Q
    assert np.allclose(counts, np.round(counts), atol=1e-9)  # whole encoder counts
    assert all(s.theta_dot is not None for s in samples)
    rest = np.array([s.omega1 for s in samples])
    assert 0.2 < rest.std() < 10.0  # rotor 1 at rest, seen through 2 rad/s noise


def test_watchdog_over_the_socket_and_reopen(tmp_path):
    log = tmp_path / "events.jsonl"
    with SimulatedRig(speedup=20.0, noise=False, event_log=log) as rig:
        rig.read()
        rig.write([6.0, 6.0])
        for _ in range(200):  # and then no command any more
            s = rig.read()
            if rig.watchdog_tripped_at is not None:
                break
        assert rig.applied == (0.0, 0.0)
        assert s.t >= rig.watchdog_tripped_at
        with pytest.raises(RigError, match="watchdog zeroed the voltages"):
            rig.write([1.0, 1.0])
        rig.safe_stop()
        rig.open()  # enable again: the latch is cleared
        rig.read()
        assert rig.watchdog_tripped_at is None
        rig.write([1.0, 1.0])
    ev = events(log)
    cmd = [e for e in ev if e["event"] == "command"][0]
    trip = [e for e in ev if e["event"] == "watchdog"][0]
    assert trip["t"] == pytest.approx(cmd["t"] + 0.2, abs=1e-9)
    assert trip["last_command_t"] == pytest.approx(cmd["t"], abs=1e-9)


def test_dropout_and_nan_over_the_socket_then_a_disconnect():
    with SimulatedRig(speedup=20.0, noise=False, faults=[("dropout", 0.2), ("nan", 0.4),
                                                         ("disconnect", 0.6)]) as rig:
        got = [rig.read() for _ in range(4)]
        assert [round(s.t, 6) for s in got] == [0.0, 0.1, 0.3, 0.4]
        assert math.isnan(got[3].theta)
        rig.read()
        with pytest.raises(RigError, match="disconnected at t = 0.600"):
            rig.read()
        rig.safe_stop()  # the rig is gone: no error


def test_a_sigkilled_client_leaves_the_rig_at_zero_within_two_periods(tmp_path):
    log = tmp_path / "events.jsonl"
    handle = simulated.start_server(sim_config("mild", 1, 10.0, event_log=log))
    client = textwrap.dedent(f"""
        from physafe.rig.simulated import SimulatedRig
        rig = SimulatedRig(connect={handle.address!r})
        rig.open()
        while True:
            s = rig.read()
            rig.write([7.0, 2.0])
            if s.t >= 0.5:
                print("driving", flush=True)
    """)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", client], stdout=subprocess.PIPE,
                            env=env, text=True)
    try:
        assert proc.stdout.readline().strip() == "driving"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()
    deadline = time.monotonic() + 10.0
    while pid_alive(handle.pid) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not pid_alive(handle.pid)  # no orphan: the rig process ended with its client
    ev = events(log)
    zero = [e for e in ev if e["event"] in ("client_gone", "watchdog")][0]
    assert zero["t"] <= zero["last_command_t"] + 0.2 + 1e-9
    assert ev[-1]["event"] == "exit"
    assert [e["event"] for e in ev if e["event"] == "command"]  # it was driving


def test_rig_process_ends_when_nobody_connects(tmp_path):
    log = tmp_path / "events.jsonl"
    handle = simulated.start_server(sim_config(event_log=log, accept_timeout=0.3))
    deadline = time.monotonic() + 10.0
    while pid_alive(handle.pid) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not pid_alive(handle.pid)
    assert events(log)[-1]["event"] == "no_client"


def test_close_is_idempotent_and_the_process_ends():
    rig = make_rig("sim:none:0:50")
    rig.open()
    pid = rig._handle.pid
    rig.read()
    rig.close()
    rig.close()
    rig.safe_stop()
    assert not pid_alive(pid)
    with pytest.raises(RigError, match="not open"):
        rig.read()
