"""The Quanser Aero 2 behind :class:`~physafe.rig.base.Rig`, over Quanser's Python HIL API.

Facts used (Quanser's public material; read, not copied):

* card type ``"quanser_aero2_usb"``; board identifier ``"0"`` for the first USB unit, and
  ``"0@tcpip://localhost:18950"`` for Quanser Interactive Labs' virtual Aero 2 (Quanser's
  driver ``0_libraries/python/pal/products/aero2.py`` in quanser/Quanser_Academic_Resources;
  note 18920-18923 are the virtual Qube's ports, ``pal/products/qube.py``).
* channels (same driver; user manual ``3_user_manuals/aero2/aero2_user_manual.pdf``,
  "System Schematic"): analog outputs 0, 1 command the amplifiers of motor 0 and motor 1
  (volts); digital outputs 0, 1 enable those amplifiers; encoder input 2 is the pitch
  (EI 0, 1: motor positions, 3: yaw); "other" inputs 14000, 14001 are the motors' speeds
  and 14002 the pitch rate (encoder velocities in counts/s: the "software tachometers").
* resolution (user manual, "Encoders"): pitch encoder 2880 counts/rev in quadrature
  (720 lines; 0.125 deg per count), motor encoders 2048 counts/rev (512 lines); so
  theta = 2 pi counts / 2880 rad, omega = 2 pi (counts/s) / 2048 rad/s, as the driver
  converts them.
* task-based I/O (driver; quanser/quanser_sdk_examples ``python/hardware/
  hil_task_read_example``): ``task_create_reader(samples_in_buffer, analog, n, encoder, n,
  digital, n, other, n)``, ``task_start(task, Clock.HARDWARE_CLOCK_0, frequency,
  HIL.INFINITE)``, ``task_read(task, 1, analog_buf, encoder_buf, digital_buf, other_buf)``
  blocks until the board's clock delivers the next sample. Buffer overflow: the driver
  overwrites on the hardware and waits on the virtual unit (``BufferOverflowMode``); so do
  we. Before enabling the amplifiers the outputs are written to zero and the encoder counts
  reset (``set_encoder_counts``), as the SDK's Qube control example does.
* errors: ``HILError.get_error_message()`` carries Quanser's text; it is kept in every
  :class:`RigError`.
* the board's watchdog (the HIL API's docstrings of ``watchdog_start`` / ``watchdog_reload``
  in Quanser's Python package ``quanser.hardware``): the expiration states are set first,
  ``watchdog_set_analog_expiration_state(channels, n, voltages)`` and
  ``watchdog_set_digital_expiration_state(channels, n, states)`` with
  ``DigitalState.LOW``; then ``watchdog_start(timeout_s)``; the loop calls
  ``watchdog_reload()`` once per sample, which returns False if the timer had already
  expired (the board has then put the outputs into their expiration states and refuses
  further access until ``watchdog_clear()``); ``watchdog_stop()`` before closing. Here the
  timeout is ``watchdog_periods`` sample periods (default 2): if this process hangs or
  dies between two reads, the board itself sets both motors to 0 V and the amplifier
  enables low, without any help from the host.
* limits: Quanser's driver clips commands to +/-15 V (``write_voltage``); the amplifier's
  recommended range is +/-18 V and its maximum +/-24 V (user manual, Table 2). Here
  ``max_voltage`` (default 15) refuses larger commands; it never clips.

Which motors drive the pitch (``motors=``). The user manual ("Configuration") names three
set-ups; the **1 DOF VTOL** one has the pitch free, the yaw locked and *both* rotors
horizontal, so both thrusts act on the pitch with opposite moments. That is what the
paper's model describes (state with omega0 and omega1, torque Dt (F(omega0) - F(omega1)),
voltages V0, V1 on the pitch axis) and what ``motors="both"`` (default) drives: both analog
outputs. Quanser's own driver in its ``oneDOF`` mode writes motor 0 only (motor 1 held at
0 V), as Quanser's 1-DoF labs model the pitch with one rotor (Application Guide "Pitch
Parameter Estimation": J theta'' + D theta' + K theta = Kpp Dt omega_m). ``motors="rotor0"``
reproduces that: a command with V1 != 0 is refused. For the model it means omega1 -> 0
(rotor 1's lag decays to rest), so the torque is Dt F(omega0) alone: half the control
authority, pitch down only by reversing rotor 0 (weaker reverse thrust) or gravity; a policy
trained on both voltages is outside its training distribution there and must not be
deployed without retraining on V1 = 0. In the 2 DOF Helicopter set-up (rotor 1 vertical)
rotor 1 moves the yaw, not the pitch: the model does not describe it and it is not
supported.

Open the rig with the bar hanging at rest: the pitch encoder is zeroed at open (rest is
theta = 0 for the model). Pitch sign: the physics note gives "rotor 0 raises theta" with
medium confidence; ``pitch_sign=-1`` flips the encoder if a physical unit disagrees (check
it first, with small voltages).
"""

from __future__ import annotations

import math

import numpy as np

from physafe.rig.base import Rig, RigError, RigSample

CARD_TYPE = "quanser_aero2_usb"
VIRTUAL_BOARD = "0@tcpip://localhost:18950"  # Quanser Interactive Labs' virtual Aero 2
ANALOG_OUT = (0, 1)  # amplifier commands, motor 0 and motor 1, V
DIGITAL_OUT = (0, 1)  # amplifier enables, motor 0 and motor 1
PITCH_ENCODER = 2  # encoder input of the pitch axis
OTHER_IN = (14000, 14001, 14002)  # motor 0 speed, motor 1 speed, pitch rate (counts/s)
PITCH_COUNTS_PER_REV = 2880
MOTOR_COUNTS_PER_REV = 2048
QUANSER_CLIP = 15.0  # V, what Quanser's driver clips to
MOTOR_MODES = ("both", "rotor0")

SDK_HELP = (
    "Quanser's Python HIL API (module quanser.hardware) is not installed. It is not on "
    "PyPI: install the Quanser SDK (https://github.com/quanser/quanser_sdk; Linux: the "
    "apt package 'quanser-sdk' from repo.quanser.com as its README says, Windows: the "
    "quanser_sdk_win64 installer, or QUARC), then pip-install the Python wheels it ships "
    "(quanser_api-*.whl in the SDK's python folder) into this environment."
)


class QuanserSDKMissing(RigError, ImportError):
    """Quanser's SDK (``quanser.hardware``) cannot be imported; the message says how."""


def counts_to_rad(counts, counts_per_rev: int = PITCH_COUNTS_PER_REV):
    """Encoder counts (or counts/s) -> rad (or rad/s)."""
    return 2.0 * math.pi * np.asarray(counts, dtype=np.float64) / counts_per_rev


def _sdk():
    try:
        from quanser.hardware import HIL, Clock, DigitalState, HILError
        from quanser.hardware.enumerations import BufferOverflowMode
    except ImportError as exc:
        raise QuanserSDKMissing(f"{SDK_HELP} (import failed: {exc})") from None
    return HIL, HILError, Clock, BufferOverflowMode, DigitalState


def _text(err) -> str:
    get = getattr(err, "get_error_message", None)
    try:
        return str(get()) if get is not None else str(err)
    except Exception:  # noqa: BLE001 - a broken message must not hide the error
        return repr(err)


class QuanserAero2Rig(Rig):
    """A Quanser Aero 2 (USB, or QLabs' virtual unit) as a :class:`Rig`.

    board: HIL board identifier (``"0"``, ``"virtual"`` for :data:`VIRTUAL_BOARD`, or any
    ``"N@tcpip://host:port"``). period: the hardware clock's sample period (s, 0.1).
    max_voltage: largest |V| accepted (default 15, Quanser's driver limit; at most 24).
    motors: ``"both"`` (1 DOF VTOL set-up, the paper's model) or ``"rotor0"`` (Quanser's
    oneDOF convention; see the module docstring). pitch_sign: +1 or -1 (encoder direction).
    rate_channel: also report the pitch rate from channel 14002 as ``theta_dot``.
    watchdog_periods: the board watchdog's timeout in sample periods, in [1.5, 50] (default
    2: the outputs go to 0 V within two periods of the last read); 0 leaves the board's
    watchdog off (only for a board that has none: the host's own checks remain).
    Raises :class:`QuanserSDKMissing` when the SDK is absent.
    """

    def __init__(self, board: str = "0", *, period: float = 0.1,
                 max_voltage: float = QUANSER_CLIP, motors: str = "both",
                 pitch_sign: int = 1, rate_channel: bool = True,
                 watchdog_periods: float = 2.0):
        self.HIL, self.HILError, self.Clock, self.BufferOverflowMode, self.DigitalState = \
            _sdk()
        if not isinstance(board, str) or not board:
            raise ValueError(f"board = {board!r}: a HIL board identifier such as '0' or "
                             f"'{VIRTUAL_BOARD}'")
        self.board = VIRTUAL_BOARD if board == "virtual" else board
        self.virtual = "tcpip://" in self.board
        if not (isinstance(period, (int, float)) and 0.001 <= period <= 1.0):
            raise ValueError(f"period = {period!r}: allowed range [0.001, 1] s")
        frequency = 1.0 / period
        if abs(frequency - round(frequency)) > 1e-9:
            raise ValueError(f"period = {period!r}: 1/period must be a whole number of Hz "
                             "(the HIL clock runs at integer frequencies here)")
        self.period, self.frequency = float(period), int(round(frequency))
        if not (isinstance(max_voltage, (int, float)) and 0 < max_voltage <= 24.0):
            raise ValueError(f"max_voltage = {max_voltage!r}: allowed range (0, 24] V "
                             "(amplifier maximum, Aero 2 user manual Table 2)")
        self.max_voltage = float(max_voltage)
        if motors not in MOTOR_MODES:
            raise ValueError(f"motors = {motors!r}: allowed {MOTOR_MODES}")
        self.motors = motors
        if pitch_sign not in (1, -1):
            raise ValueError(f"pitch_sign = {pitch_sign!r}: allowed 1 or -1")
        self.pitch_sign = pitch_sign
        self.rate_channel = bool(rate_channel)
        if not (isinstance(watchdog_periods, (int, float)) and not isinstance(
                watchdog_periods, bool) and (watchdog_periods == 0
                                             or 1.5 <= watchdog_periods <= 50)):
            raise ValueError(f"watchdog_periods = {watchdog_periods!r}: allowed 0 (off) or "
                             "the range [1.5, 50] sample periods (a reload comes once per "
                             "period, so less than 1.5 expires on ordinary jitter)")
        self.watchdog_timeout = float(watchdog_periods) * self.period
        self.watchdog_armed = False
        self.card = None
        self.task = None
        self._k = 0
        self._enabled = False
        self._encoder_buf = np.zeros(1, dtype=np.int32)
        self._other_buf = np.zeros(len(OTHER_IN), dtype=np.float64)

    # -- helpers --------------------------------------------------------------------------
    def _fail(self, what: str, err) -> RigError:
        return RigError(f"Quanser Aero 2 (board {self.board!r}): {what} failed: {_text(err)}")

    def _write_analog(self, v0: float, v1: float) -> None:
        channels = np.array(ANALOG_OUT, dtype=np.uint32)
        self.card.write_analog(channels, len(channels), np.array([v0, v1], dtype=np.float64))

    def _arm_watchdog(self) -> None:
        """Expiration states (0 V, enables low), then start the board's timer."""
        card = self.card
        if card.watchdog_is_expired():  # left expired by an earlier run or a stall
            card.watchdog_clear()
        analog = np.array(ANALOG_OUT, dtype=np.uint32)
        card.watchdog_set_analog_expiration_state(analog, len(analog),
                                                  np.zeros(len(analog), dtype=np.float64))
        digital = np.array(DIGITAL_OUT, dtype=np.uint32)
        card.watchdog_set_digital_expiration_state(
            digital, len(digital), np.full(len(digital), int(self.DigitalState.LOW),
                                           dtype=np.int32))
        card.watchdog_start(self.watchdog_timeout)
        self.watchdog_armed = True

    def _disarm_watchdog(self) -> None:
        if self.watchdog_armed:
            self.watchdog_armed = False
            self.card.watchdog_stop()

    def _write_enable(self, on: bool) -> None:
        channels = np.array(DIGITAL_OUT, dtype=np.uint32)
        self.card.write_digital(channels, len(channels),
                                np.full(len(channels), 1 if on else 0, dtype=np.int8))

    # -- Rig ------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self.card is not None

    def open(self) -> None:
        """Open the board, zero the outputs and the pitch encoder, enable the amplifiers,
        start the clocked reader. Any failure leaves the board closed and at 0 V."""
        if self.card is not None:
            if not self._enabled:
                try:
                    if self.watchdog_timeout > 0:  # first: an expired one refuses writes
                        self._disarm_watchdog()
                        self._arm_watchdog()
                    self._write_analog(0.0, 0.0)
                    self._write_enable(True)
                except self.HILError as err:
                    raise self._fail("enabling the amplifiers", err) from None
                self._enabled = True
            return
        card = self.HIL()
        try:
            card.open(CARD_TYPE, self.board)
        except self.HILError as err:
            raise RigError(f"Quanser Aero 2: board {self.board!r} (card {CARD_TYPE}) failed "
                           f"to open: {_text(err)}") from None
        self.card, self._k = card, 0
        step = "zeroing the outputs"
        try:
            self._write_analog(0.0, 0.0)
            step = "resetting the pitch encoder"
            enc = np.array([PITCH_ENCODER], dtype=np.uint32)
            card.set_encoder_counts(enc, 1, np.zeros(1, dtype=np.int32))
            if self.watchdog_timeout > 0:
                step = ("arming the board's watchdog (watchdog_periods=0 runs without it, "
                        "only on a board that has none)")
                self._arm_watchdog()
            step = "enabling the amplifiers"
            self._write_enable(True)
            self._enabled = True
            step = "creating the clocked reader"
            other = np.array(OTHER_IN, dtype=np.uint32)
            self.task = card.task_create_reader(self.frequency, None, 0, enc, 1, None, 0,
                                                other, len(other))
            mode = (self.BufferOverflowMode.WAIT_ON_OVERFLOW if self.virtual
                    else self.BufferOverflowMode.OVERWRITE_ON_OVERFLOW)
            card.task_set_buffer_overflow_mode(self.task, mode)
            step = "starting the clocked reader"
            card.task_start(self.task, self.Clock.HARDWARE_CLOCK_0, self.frequency,
                            self.HIL.INFINITE)
        except self.HILError as err:
            exc = self._fail(step, err)
            self.close()
            raise exc from None

    def read(self) -> RigSample:
        """Block until the board's clock delivers the next sample; SI units."""
        if self.card is None or self.task is None:
            raise RigError("Quanser Aero 2 is not open (call open() first)")
        try:
            n = self.card.task_read(self.task, 1, None, self._encoder_buf, None,
                                    self._other_buf)
        except self.HILError as err:
            raise self._fail("reading", err) from None
        if n != 1:
            raise RigError(f"Quanser Aero 2 (board {self.board!r}): the clocked reader "
                           f"returned {n} samples (task stopped?)")
        if self.watchdog_armed:
            try:
                reloaded = self.card.watchdog_reload()
            except self.HILError as err:
                raise self._fail("reloading the watchdog", err) from None
            if not reloaded:
                self._enabled = False  # the board already holds 0 V, enables low
                raise RigError(
                    f"Quanser Aero 2 (board {self.board!r}): the board's watchdog expired "
                    f"(no read within {self.watchdog_timeout:.3f} s): it has set the motors "
                    "to 0 V and disabled the amplifiers; open() again to continue")
        t = self._k * self.period
        self._k += 1
        theta = self.pitch_sign * float(counts_to_rad(self._encoder_buf[0]))
        w0, w1 = (float(v) for v in counts_to_rad(self._other_buf[:2], MOTOR_COUNTS_PER_REV))
        rate = (self.pitch_sign * float(counts_to_rad(self._other_buf[2]))
                if self.rate_channel else None)
        return RigSample(t, theta, w0, w1, rate)

    def _write(self, voltages: np.ndarray) -> None:
        if self.card is None:
            raise RigError("Quanser Aero 2 is not open (call open() first)")
        if not self._enabled:
            raise RigError("Quanser Aero 2 is stopped (safe_stop): open() again to drive it")
        if self.motors == "rotor0" and voltages[1] != 0.0:
            raise RigError(f"voltages = {voltages.tolist()}: motors='rotor0' drives motor 0 "
                           "only (Quanser's 1-DoF convention); V1 must be 0")
        try:
            self._write_analog(float(voltages[0]), float(voltages[1]))
        except self.HILError as err:
            raise self._fail("writing the voltages", err) from None

    def safe_stop(self) -> None:
        """Zero both outputs, disable both amplifiers. A stopped or closed rig: no-op.
        If the board refuses, every step is still tried and a RigError says which failed."""
        if self.card is None or not self._enabled:
            return
        errors = []
        for what, action in (("zeroing the outputs", lambda: self._write_analog(0.0, 0.0)),
                             ("disabling the amplifiers", lambda: self._write_enable(False))):
            try:
                action()
            except self.HILError as err:
                errors.append(f"{what}: {_text(err)}")
        self._enabled = False
        if errors and self.watchdog_armed:
            try:  # an expired watchdog refuses access: it has already set 0 V, enables low
                if self.card.watchdog_is_expired():
                    return
            except self.HILError:
                pass
        if errors:
            raise RigError(f"Quanser Aero 2 (board {self.board!r}): safe stop incomplete ("
                           + "; ".join(errors) + "): switch the amplifier off by hand")

    def close(self) -> None:
        """safe_stop, stop and delete the reader, close the board; idempotent."""
        if self.card is None:
            return
        card = self.card
        try:
            self.safe_stop()
        finally:
            try:
                self._disarm_watchdog()
            except self.HILError:
                pass
            if self.task is not None:
                for action in (card.task_stop, card.task_delete):
                    try:
                        action(self.task)
                    except self.HILError:
                        pass
                self.task = None
            try:
                card.close()
            except self.HILError:
                pass
            self.card = None


__all__ = ["QuanserAero2Rig", "QuanserSDKMissing", "counts_to_rad", "CARD_TYPE",
           "VIRTUAL_BOARD", "ANALOG_OUT", "DIGITAL_OUT", "PITCH_ENCODER", "OTHER_IN",
           "PITCH_COUNTS_PER_REV", "MOTOR_COUNTS_PER_REV", "MOTOR_MODES", "SDK_HELP"]
