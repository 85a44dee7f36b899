"""Stand-in for Quanser's ``quanser.hardware`` (tests only): an Aero 2 USB board whose plant
is physafe's simulation (:func:`physafe.dynamics.rk4_components` on a
:class:`physafe.envs.plant.Plant`).

Implemented: ``HIL()``, ``open``, ``close``, ``is_valid``, ``set_encoder_counts``,
``write_analog``, ``write_digital``, ``task_create_reader``, ``task_set_buffer_overflow_mode``,
``task_start``, ``task_read``, ``task_stop``, ``task_delete``, ``HIL.INFINITE``;
``HILError.get_error_message``; the watchdog: ``watchdog_set_analog_expiration_state``,
``watchdog_set_digital_expiration_state`` (``DigitalState``), ``watchdog_start(timeout)``,
``watchdog_reload() -> bool``, ``watchdog_is_expired``, ``watchdog_clear``,
``watchdog_stop``. The watchdog runs on ``CLOCK()`` (wall time, ``time.monotonic``; tests
may replace it): past its timeout since the last reload it expires, puts the outputs into
their expiration states and refuses writes until ``watchdog_clear``.
Channel numbers as Quanser's Aero 2 driver uses them:
analog out 0/1 (motor voltages), digital out 0/1 (amplifier enables), encoder in 0-3 (motor
0, motor 1, pitch 2880 counts/rev, yaw), other in 14000/14001 (motor speeds, counts/s of
the 2048-count motor encoders) and 14002 (pitch rate, counts/s of the pitch encoder).

The board's clock is simulated: each ``task_read`` of one sample advances the plant by
1/frequency s with the volts last written (0 V on a motor whose amplifier is disabled).

Test controls (module level): ``BOARDS`` (identifiers that open), ``FAIL`` (method name ->
error text: that call raises HILError), ``PLANT`` (the :class:`Plant` a new card gets),
``FORCE`` (raw readings to return: ``{"encoder": counts, "other": [c0, c1, c2]}``),
``CARDS`` (every card made, for inspection).
"""

from __future__ import annotations

import math
import time

import numpy as np

from quanser.hardware.enumerations import BufferOverflowMode, Clock, DigitalState  # noqa: F401

BOARD_TYPE = "quanser_aero2_usb"
BOARDS = {"0", "0@tcpip://localhost:18950"}
FAIL: dict[str, str] = {}
FORCE: dict = {}
PLANT = None
CARDS: list = []
CLOCK = time.monotonic  # the board watchdog's time source, s

ANALOG_OUT = (0, 1)
DIGITAL_OUT = (0, 1)
ENCODER_IN = (0, 1, 2, 3)
OTHER_IN = (3000, 3001, 3002, 4000, 4001, 4002, 14000, 14001, 14002, 14003)
COUNTS = {0: 2048, 1: 2048, 2: 2880, 3: 4096}

# stand-in error codes (negative, as HIL's are); the texts are the stand-in's own
ERR_INVALID_CARD = -1001
ERR_NOT_OPEN = -1002
ERR_BAD_CHANNEL = -1003
ERR_BUFFER = -1004
ERR_TASK = -1005
ERR_WATCHDOG = -1006
ERR_INJECTED = -1099
MESSAGES = {
    ERR_INVALID_CARD: "stand-in: the board could not be found (card type or identifier)",
    ERR_NOT_OPEN: "stand-in: the card is not open",
    ERR_BAD_CHANNEL: "stand-in: a channel number is not valid for this board",
    ERR_BUFFER: "stand-in: the buffer does not hold num_channels values",
    ERR_TASK: "stand-in: invalid task",
    ERR_WATCHDOG: "stand-in: the watchdog has expired; outputs are protected until "
                  "watchdog_clear",
}


def reset() -> None:
    """Back to a fresh board (tests call it between cases)."""
    global PLANT, CLOCK
    CLOCK = time.monotonic
    BOARDS.clear()
    BOARDS.update({"0", "0@tcpip://localhost:18950"})
    FAIL.clear()
    FORCE.clear()
    CARDS.clear()
    PLANT = None


class HILError(Exception):
    """An HIL error: ``error_code`` (negative) and Quanser-style text."""

    def __init__(self, error_code: int, text: str | None = None):
        super().__init__(error_code)
        self.error_code = error_code
        self._text = text

    def get_error_message(self) -> str:
        return self._text or MESSAGES.get(self.error_code, f"HIL error {self.error_code}")


def _channels(channels, num, allowed, what):
    if channels is None:
        if num:
            raise HILError(ERR_BUFFER)
        return []
    ch = [int(c) for c in np.asarray(channels).ravel()]
    if len(ch) != num:
        raise HILError(ERR_BUFFER)
    if any(c not in allowed for c in ch):
        raise HILError(ERR_BAD_CHANNEL, f"stand-in: {what} channel(s) {ch} not among "
                       f"{list(allowed)}")
    return ch


class _Task:
    def __init__(self, samples_in_buffer, encoder, other):
        self.samples_in_buffer = samples_in_buffer
        self.encoder, self.other = encoder, other
        self.frequency = None
        self.remaining = None
        self.overflow = None
        self.running = False
        self.deleted = False


class HIL:
    """One Aero 2 board; the plant is ``PLANT`` (nominal if None) at rest."""

    INFINITE = -1

    def __init__(self, card_type: str | None = None, card_identifier: str = "0"):
        self.calls: list[tuple] = []
        self._open = False
        self.wd_timeout = None  # s while the watchdog runs
        self.wd_last = None
        self.wd_expired = False
        self.wd_analog: dict[int, float] = {}
        self.wd_digital: dict[int, int] = {}
        self.tasks: list[_Task] = []
        CARDS.append(self)
        if card_type is not None:
            self.open(card_type, card_identifier)

    # -- bookkeeping ----------------------------------------------------------------------
    def _enter(self, name: str, *args, needs_open: bool = True) -> None:
        self.calls.append((name, *args))
        if name in FAIL:
            raise HILError(ERR_INJECTED, FAIL[name])
        if needs_open and not self._open:
            raise HILError(ERR_NOT_OPEN)
        self._check_watchdog()

    def _check_watchdog(self) -> None:
        """Expire the watchdog once its timeout has passed since the last reload."""
        if self.wd_timeout is None or self.wd_expired or not self._open:
            return
        if CLOCK() - self.wd_last > self.wd_timeout:
            self.wd_expired = True
            for c, v in self.wd_analog.items():
                self.analog[c] = v
            for c, state in self.wd_digital.items():
                if state == DigitalState.LOW:
                    self.digital[c] = 0
                elif state == DigitalState.HIGH:
                    self.digital[c] = 1
                elif state == DigitalState.TRISTATE:
                    self.digital[c] = 0  # a floating enable line: amplifier off

    def _protected(self) -> None:
        if self.wd_expired:
            raise HILError(ERR_WATCHDOG)

    # -- the watchdog ---------------------------------------------------------------------
    def watchdog_set_analog_expiration_state(self, channels, num_channels, voltages) -> None:
        self._enter("watchdog_set_analog_expiration_state", list(np.asarray(channels)),
                    num_channels)
        ch = _channels(channels, num_channels, ANALOG_OUT, "analog output")
        values = [float(v) for v in np.asarray(voltages, dtype=np.float64).ravel()]
        if len(values) != num_channels:
            raise HILError(ERR_BUFFER)
        self.wd_analog.update(zip(ch, values))

    def watchdog_set_digital_expiration_state(self, channels, num_channels, states) -> None:
        self._enter("watchdog_set_digital_expiration_state", list(np.asarray(channels)),
                    num_channels)
        ch = _channels(channels, num_channels, DIGITAL_OUT, "digital output")
        values = [DigitalState(int(v)) for v in np.asarray(states).ravel()]
        if len(values) != num_channels:
            raise HILError(ERR_BUFFER)
        self.wd_digital.update(zip(ch, values))

    def watchdog_start(self, timeout) -> None:
        self._enter("watchdog_start", timeout)
        if not float(timeout) > 0:
            raise HILError(ERR_TASK, "stand-in: the watchdog timeout must be > 0 s")
        self.wd_timeout, self.wd_last = float(timeout), CLOCK()

    def watchdog_reload(self) -> bool:
        self._enter("watchdog_reload")
        if self.wd_expired:
            return False
        self.wd_last = CLOCK()
        return True

    def watchdog_is_expired(self) -> bool:
        self._enter("watchdog_is_expired")
        return self.wd_expired

    def watchdog_clear(self) -> None:
        self._enter("watchdog_clear")
        self.wd_expired = False
        if self.wd_timeout is not None:
            self.wd_last = CLOCK()

    def watchdog_stop(self) -> None:
        self._enter("watchdog_stop")
        self.wd_timeout = None

    # -- the API subset -------------------------------------------------------------------
    def open(self, card_type: str, card_identifier: str) -> None:
        self._enter("open", card_type, card_identifier, needs_open=False)
        if card_type != BOARD_TYPE or card_identifier not in BOARDS:
            raise HILError(ERR_INVALID_CARD)
        from physafe.envs.plant import Plant

        self.plant = PLANT if PLANT is not None else Plant()
        self.x = (0.0, 0.0, 0.0, 0.0)  # theta, theta_dot, omega0, omega1 (true)
        self.t = 0.0
        self.analog = [0.0, 0.0]
        self.digital = [0, 0]
        self.offset = {c: 0 for c in ENCODER_IN}
        self._open = True

    def is_valid(self) -> bool:
        return self._open

    def close(self) -> None:
        self._enter("close", needs_open=False)
        self._open = False

    def set_encoder_counts(self, channels, num_channels, buffer) -> None:
        self._enter("set_encoder_counts", list(np.asarray(channels)), num_channels)
        ch = _channels(channels, num_channels, ENCODER_IN, "encoder")
        values = np.asarray(buffer).ravel()
        if len(values) != num_channels:
            raise HILError(ERR_BUFFER)
        for c, v in zip(ch, values):
            self.offset[c] = self._raw_counts(c) - int(v)

    def write_analog(self, channels, num_channels, buffer) -> None:
        values = [float(v) for v in np.asarray(buffer, dtype=np.float64).ravel()]
        self._enter("write_analog", list(np.asarray(channels)), num_channels, values)
        self._protected()
        ch = _channels(channels, num_channels, ANALOG_OUT, "analog output")
        if len(values) != num_channels:
            raise HILError(ERR_BUFFER)
        for c, v in zip(ch, values):
            self.analog[c] = v

    def write_digital(self, channels, num_channels, buffer) -> None:
        values = [int(v) for v in np.asarray(buffer).ravel()]
        self._enter("write_digital", list(np.asarray(channels)), num_channels, values)
        self._protected()
        ch = _channels(channels, num_channels, DIGITAL_OUT, "digital output")
        if len(values) != num_channels:
            raise HILError(ERR_BUFFER)
        for c, v in zip(ch, values):
            self.digital[c] = 1 if v else 0

    def task_create_reader(self, samples_in_buffer, analog_channels, num_analog_channels,
                           encoder_channels, num_encoder_channels, digital_channels,
                           num_digital_channels, other_channels, num_other_channels):
        self._enter("task_create_reader", samples_in_buffer)
        _channels(analog_channels, num_analog_channels, (0, 1), "analog input")
        _channels(digital_channels, num_digital_channels, (), "digital input")
        enc = _channels(encoder_channels, num_encoder_channels, ENCODER_IN, "encoder")
        other = _channels(other_channels, num_other_channels, OTHER_IN, "other")
        if int(samples_in_buffer) < 1:
            raise HILError(ERR_BUFFER)
        task = _Task(int(samples_in_buffer), enc, other)
        self.tasks.append(task)
        return task

    def task_set_buffer_overflow_mode(self, task, mode) -> None:
        self._enter("task_set_buffer_overflow_mode", mode)
        self._task(task).overflow = BufferOverflowMode(mode)

    def task_start(self, task, clock, sample_frequency, number_of_samples) -> None:
        self._enter("task_start", clock, sample_frequency, number_of_samples)
        task = self._task(task)
        Clock(clock)
        if not sample_frequency > 0:
            raise HILError(ERR_TASK, "stand-in: the sample frequency must be > 0")
        task.frequency = float(sample_frequency)
        task.remaining = None if number_of_samples == HIL.INFINITE else int(number_of_samples)
        task.running = True

    def task_read(self, task, num_samples, analog_buffer, encoder_buffer, digital_buffer,
                  other_buffer) -> int:
        self._enter("task_read", num_samples)
        task = self._task(task)
        if not task.running:
            return 0
        for _ in range(int(num_samples)):
            self._advance(1.0 / task.frequency)
        if encoder_buffer is not None:
            for i, c in enumerate(task.encoder):
                encoder_buffer[i] = FORCE.get("encoder", self._raw_counts(c) - self.offset[c])
        if other_buffer is not None:
            for i, c in enumerate(task.other):
                other_buffer[i] = FORCE["other"][i] if "other" in FORCE else self._other(c)
        return int(num_samples)

    def task_stop(self, task) -> None:
        self._enter("task_stop")
        self._task(task).running = False

    def task_delete(self, task) -> None:
        self._enter("task_delete")
        self._task(task).deleted = True

    # -- the plant behind it --------------------------------------------------------------
    def _task(self, task) -> _Task:
        if not isinstance(task, _Task) or task.deleted or task not in self.tasks:
            raise HILError(ERR_TASK)
        return task

    @property
    def applied(self) -> tuple[float, float]:
        """Volts the motors get: the analog command where the amplifier is enabled."""
        self._check_watchdog()  # the board's own timer acts without any call from the host
        return tuple(v if on else 0.0 for v, on in zip(self.analog, self.digital))

    def _advance(self, dt: float) -> None:
        from physafe.dynamics import rk4_components

        self.x = tuple(float(v) for v in rk4_components(self.x, self.applied,
                                                        self.plant.params, dt))
        self.t += dt

    def _raw_counts(self, channel: int) -> int:
        if channel == 2:
            return int(round(self.x[0] * COUNTS[2] / (2.0 * math.pi)))
        return 0  # motor positions and yaw: not simulated (the adapter does not read them)

    def _other(self, channel: int) -> float:
        if channel in (14000, 14001):
            return self.x[2 + channel - 14000] * COUNTS[0] / (2.0 * math.pi)
        if channel == 14002:
            return self.x[1] * COUNTS[2] / (2.0 * math.pi)
        return 0.0
