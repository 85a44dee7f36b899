"""Stand-in for ``quanser.hardware.enumerations``: the names the adapter uses. The numeric
values are the stand-in's own (the adapter passes the members through, never numbers)."""

import enum


class BufferOverflowMode(enum.IntEnum):
    ERROR_ON_OVERFLOW = 0
    OVERWRITE_ON_OVERFLOW = 1
    DISCARD_ON_OVERFLOW = 2
    WAIT_ON_OVERFLOW = 3
    SYNCHRONIZED = 4


class Clock(enum.IntEnum):
    SYSTEM_CLOCK_1 = -1
    HARDWARE_CLOCK_0 = 0
    HARDWARE_CLOCK_1 = 1


class DigitalState(enum.IntEnum):
    LOW = 0
    HIGH = 1
    TRISTATE = 2
    NO_CHANGE = 3
