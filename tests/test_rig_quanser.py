"""QuanserAero2Rig against the quanser.hardware stand-in (tests/quanser_standin)."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from physafe.rig import RigError, make_rig

STANDIN = Path(__file__).parent / "quanser_standin"


@pytest.fixture
def hil(monkeypatch):
    """The stand-in put into sys.modules as quanser / quanser.hardware, fresh per test."""
    for name in [m for m in sys.modules if m == "quanser" or m.startswith("quanser.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.syspath_prepend(str(STANDIN))
    import quanser.hardware as hw

    assert Path(hw.__file__).is_relative_to(STANDIN)  # never Quanser's real SDK here
    hw.reset()
    yield hw
    hw.reset()


def test_unit_conversions_by_value_from_a_hand_case(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    # pitch 720 counts = a quarter turn of the 2880-count encoder; tach 2048 counts/s = one
    # motor turn per second; pitch rate 2880 counts/s = one pitch turn per second
    hil.FORCE.update(encoder=720, other=[2048.0, -1024.0, 2880.0])
    with QuanserAero2Rig("0") as rig:
        s = rig.read()
    assert s.theta == pytest.approx(math.pi / 2, abs=1e-12)
    assert s.omega0 == pytest.approx(2 * math.pi, abs=1e-12)
    assert s.omega1 == pytest.approx(-math.pi, abs=1e-12)
    assert s.theta_dot == pytest.approx(2 * math.pi, abs=1e-12)
    assert math.degrees(2 * math.pi / 2880) == pytest.approx(0.125)  # one count
    hil.FORCE.update(encoder=-1, other=[0.0, 0.0, 0.0])
    with QuanserAero2Rig("0", pitch_sign=-1) as rig:
        assert rig.read().theta == pytest.approx(math.radians(0.125), abs=1e-12)


def test_channel_map_and_the_clocked_reader(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    with QuanserAero2Rig("0") as rig:
        card = hil.CARDS[-1]
        task = card.tasks[0]
        assert task.encoder == [2] and task.other == [14000, 14001, 14002]
        assert task.frequency == 10.0 and task.running
        assert task.overflow == hil.BufferOverflowMode.OVERWRITE_ON_OVERFLOW
        start = [c for c in card.calls if c[0] == "task_start"][0]
        assert start[1] == hil.Clock.HARDWARE_CLOCK_0 and start[3] == hil.HIL.INFINITE
        rig.read()
        rig.write([6.0, 0.0])
        assert card.analog == [6.0, 0.0]
        samples = [rig.read() for _ in range(10)]
        # motor 0's voltage drives rotor 0 (a swapped map would spin rotor 1)
        assert card.x[2] > 50.0 and card.x[3] == 0.0
        assert samples[-1].omega0 == pytest.approx(card.x[2], rel=1e-12)
        assert samples[-1].omega1 == 0.0
        # the reading is the true pitch quantised to one count (0.125 deg)
        assert abs(samples[-1].theta - card.x[0]) <= math.pi / 2880 + 1e-12
        assert samples[-1].theta > 0.0  # rotor 0 raises the pitch
        assert [s.t for s in samples] == pytest.approx([0.1 * k for k in range(1, 11)])
        rig.write([0.0, 6.0])
        assert card.analog == [0.0, 6.0]


def test_virtual_board_waits_on_overflow(hil):
    with make_rig("quanser:virtual") as rig:
        assert rig.board == "0@tcpip://localhost:18950"
        card = hil.CARDS[-1]
        assert card.calls[0] == ("open", "quanser_aero2_usb", "0@tcpip://localhost:18950")
        assert card.tasks[0].overflow == hil.BufferOverflowMode.WAIT_ON_OVERFLOW


def test_enable_on_open_disable_on_stop_and_close(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    rig = QuanserAero2Rig("0")
    rig.open()
    card = hil.CARDS[-1]
    names = [c[0] for c in card.calls]
    # outputs zeroed and the encoder reset before the amplifiers are enabled
    assert names.index("write_analog") < names.index("write_digital")
    assert names.index("set_encoder_counts") < names.index("write_digital")
    assert card.digital == [1, 1] and card.analog == [0.0, 0.0]
    rig.write([3.0, -2.0])
    assert card.applied == (3.0, -2.0)
    rig.safe_stop()
    assert card.analog == [0.0, 0.0] and card.digital == [0, 0]
    rig.safe_stop()  # idempotent
    with pytest.raises(RigError, match="stopped"):
        rig.write([1.0, 1.0])
    assert card.analog == [0.0, 0.0]
    rig.open()  # enables again
    assert card.digital == [1, 1]
    rig.write([1.0, 1.0])
    rig.close()
    assert card.analog == [0.0, 0.0] and card.digital == [0, 0]
    assert not card.is_valid() and card.tasks[0].deleted and not card.tasks[0].running
    rig.close()  # idempotent
    rig.safe_stop()  # a closed rig: no error


def test_exit_stops_even_when_the_loop_raises(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    with pytest.raises(ZeroDivisionError):
        with QuanserAero2Rig("0") as rig:
            rig.write([5.0, 5.0])
            raise ZeroDivisionError("the loop failed")
    card = hil.CARDS[-1]
    assert card.analog == [0.0, 0.0] and card.digital == [0, 0] and not card.is_valid()


def test_voltages_refused_never_clipped(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    with QuanserAero2Rig("0") as rig:
        card = hil.CARDS[-1]
        rig.write([15.0, -15.0])
        for bad, match in (([15.5, 0.0], r"\+/-15 V"), ([0.0, -15.01], r"\+/-15 V"),
                           ([math.nan, 0.0], "NaN"),
                           ([math.inf, 0.0], "NaN/inf"), ([1.0, 2.0, 3.0], r"shape \(3,\)"),
                           ("x", "not numbers")):
            with pytest.raises(RigError, match=match):
                rig.write(bad)
            assert card.analog == [15.0, -15.0]  # the last good command stands, untouched
    with QuanserAero2Rig("0", max_voltage=24.0) as rig:
        rig.write([24.0, 0.0])
        with pytest.raises(RigError, match="24 V"):
            rig.write([24.01, 0.0])


def test_rotor0_mode_drives_motor_0_only(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    with QuanserAero2Rig("0", motors="rotor0") as rig:
        card = hil.CARDS[-1]
        rig.write([4.0, 0.0])
        assert card.analog == [4.0, 0.0]
        with pytest.raises(RigError, match="motor 0 only"):
            rig.write([4.0, 1.0])
        assert card.analog == [4.0, 0.0]


def test_hil_errors_become_rig_errors_with_quanser_text(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    with QuanserAero2Rig("0") as rig:
        rig.read()
        hil.FAIL["task_read"] = "USB transfer failed (stand-in text)"
        with pytest.raises(RigError, match=r"reading failed: USB transfer failed \(stand-in"):
            rig.read()
        hil.FAIL.clear()
        hil.FAIL["write_analog"] = "amplifier fault (stand-in text)"
        with pytest.raises(RigError, match="writing the voltages failed: amplifier fault"):
            rig.write([1.0, 0.0])
        # a board that refuses to stop: every step tried, the error says so
        with pytest.raises(RigError, match="safe stop incomplete.*amplifier fault"):
            rig.safe_stop()
        hil.FAIL.clear()
        card = hil.CARDS[-1]
        assert card.digital == [0, 0]  # the enable still went off
    assert not card.is_valid()
    # a failure while starting leaves the board closed and at zero volts
    hil.FAIL["task_start"] = "clock in use (stand-in text)"
    with pytest.raises(RigError, match="starting the clocked reader failed: clock in use"):
        QuanserAero2Rig("0").open()
    card = hil.CARDS[-1]
    assert not card.is_valid() and card.analog == [0.0, 0.0] and card.digital == [0, 0]


def test_board_that_fails_to_open(hil):
    rig = make_rig("quanser:3")
    with pytest.raises(RigError, match=r"board '3' \(card quanser_aero2_usb\) failed to "
                                       "open: stand-in: the board could not be found"):
        rig.open()
    assert not rig.is_open
    rig.safe_stop()
    rig.close()  # nothing to stop or close: no error
    with pytest.raises(RigError, match="not open"):
        rig.read()
    with pytest.raises(RigError, match="not open"):
        rig.write([0.0, 0.0])


def test_missing_sdk_says_what_to_install(monkeypatch):
    from physafe.rig.quanser import QuanserAero2Rig, QuanserSDKMissing

    monkeypatch.setitem(sys.modules, "quanser", None)
    monkeypatch.setitem(sys.modules, "quanser.hardware", None)
    with pytest.raises(QuanserSDKMissing, match="not on PyPI.*Quanser SDK.*quanser_api"):
        QuanserAero2Rig("0")
    with pytest.raises(ImportError):  # also an ImportError for code that expects one
        make_rig("quanser")
    with pytest.raises(RigError):
        make_rig("quanser:virtual")


def test_bad_arguments_named(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    with pytest.raises(ValueError, match="motors = 'rotor1'"):
        QuanserAero2Rig("0", motors="rotor1")
    with pytest.raises(ValueError, match=r"max_voltage = 30.*\(0, 24\]"):
        QuanserAero2Rig("0", max_voltage=30)
    with pytest.raises(ValueError, match="pitch_sign"):
        QuanserAero2Rig("0", pitch_sign=0)
    with pytest.raises(ValueError, match="whole number of Hz"):
        QuanserAero2Rig("0", period=0.03)


def test_stand_in_plant_follows_the_model_integrator(hil):
    # the stand-in is backed by physafe's integrator: its pitch after a step of volts
    # matches SciPy integrating physafe.dynamics.f (an independent integrator)
    from scipy.integrate import solve_ivp

    from physafe.dynamics import Aero2Params, f
    from physafe.rig.quanser import QuanserAero2Rig

    with QuanserAero2Rig("0") as rig:
        rig.write([8.0, 2.0])
        for _ in range(15):
            s = rig.read()
    ref = solve_ivp(lambda t, x: f(np.asarray(x), np.array([8.0, 2.0]), Aero2Params()),
                    (0.0, 1.5), np.zeros(4), rtol=1e-10, atol=1e-12).y[:, -1]
    assert abs(s.theta - ref[0]) <= math.pi / 2880 + 1e-5
    assert s.omega0 == pytest.approx(ref[2], rel=1e-5)
    assert s.omega1 == pytest.approx(ref[3], rel=1e-5)


class _FakeClock:
    """The stand-in board's watchdog time, advanced by hand (no sleeping in tests)."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_watchdog_armed_before_the_amplifiers_with_zero_volt_expiration(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    rig = QuanserAero2Rig("0", period=0.05)
    rig.open()
    card = hil.CARDS[-1]
    names = [c[0] for c in card.calls]
    # the expiration states first, then the timer, then the enables (Quanser's docstring)
    assert names.index("watchdog_set_analog_expiration_state") < names.index("watchdog_start")
    assert names.index("watchdog_set_digital_expiration_state") < names.index("watchdog_start")
    assert names.index("watchdog_start") < names.index("write_digital")
    assert card.wd_analog == {0: 0.0, 1: 0.0}
    assert card.wd_digital == {0: hil.DigitalState.LOW, 1: hil.DigitalState.LOW}
    assert card.wd_timeout == pytest.approx(2 * 0.05)  # two sample periods
    for _ in range(3):
        rig.read()
    assert [c[0] for c in card.calls].count("watchdog_reload") == 3  # once per sample
    rig.close()
    assert card.wd_timeout is None  # stopped before the board closed


def test_a_stalled_host_is_stopped_by_the_board_itself(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    clock = _FakeClock()
    hil.CLOCK = clock
    rig = QuanserAero2Rig("0", period=0.1)
    rig.open()
    card = hil.CARDS[-1]
    rig.write([6.0, -4.0])
    rig.read()
    clock.now += 0.15  # within two periods of the last reload: still driving
    assert card.applied == (6.0, -4.0)
    clock.now += 0.1  # 0.25 s > 0.2 s: the board's timer expires with no host call at all
    assert card.applied == (0.0, 0.0) and card.analog == [0.0, 0.0] and card.digital == [0, 0]
    with pytest.raises(RigError, match="watchdog expired"):
        rig.read()
    with pytest.raises(RigError, match="stopped"):
        rig.write([1.0, 1.0])
    rig.safe_stop()  # the board refuses access, but it is at 0 V already: no error
    rig.open()  # clears the expired watchdog and arms it again
    assert not card.wd_expired and card.digital == [1, 1]
    rig.write([2.0, 2.0])
    assert card.applied == (2.0, 2.0)
    rig.close()
    assert card.applied == (0.0, 0.0)


def test_watchdog_off_and_bad_timeouts(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    with QuanserAero2Rig("0", watchdog_periods=0) as rig:
        rig.read()
    assert not any(c[0].startswith("watchdog") for c in hil.CARDS[-1].calls)
    for bad in (1.0, -2, 51, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="watchdog_periods"):
            QuanserAero2Rig("0", watchdog_periods=bad)


def test_a_board_that_refuses_the_watchdog_is_closed_at_zero_volts(hil):
    from physafe.rig.quanser import QuanserAero2Rig

    hil.FAIL["watchdog_start"] = "stand-in: this board has no watchdog timer"
    rig = QuanserAero2Rig("0")
    with pytest.raises(RigError, match="arming the board's watchdog.*no watchdog timer"):
        rig.open()
    card = hil.CARDS[-1]
    assert not rig.is_open and not card.is_valid() and card.applied == (0.0, 0.0)
    # the amplifiers were never enabled
    assert not [c for c in card.calls if c[0] == "write_digital" and c[-1] == [1, 1]]
