"""The rig interface: one small surface a real-time loop needs from a plant it does not own.

A rig owns the clock (``read`` blocks until the next hardware-clocked sample) and its limits
(``max_voltage``: a command beyond it is refused, never clipped). Every failure is a
:class:`RigError` whose message names the cause.

Specs for :func:`make_rig`:

* ``sim:LEVEL:SEED[:SPEEDUP]``: a :class:`~physafe.rig.simulated.SimulatedRig` on the plant
  of mismatch preset LEVEL (none|mild|moderate|severe) drawn with SEED, paced SPEEDUP times
  faster than real time (default 1);
* ``sim:PATH[:SPEEDUP]`` with PATH ending in ``.yaml``/``.yml``/``.json``: the plant of a
  params file (as ``physafe identify`` writes);
* ``quanser[:BOARD]``: a :class:`~physafe.rig.quanser.QuanserAero2Rig` on HIL board
  identifier BOARD (default ``"0"``, the first USB Aero 2). Quanser Interactive Labs'
  virtual Aero 2 is ``quanser:virtual``, i.e. ``quanser:0@tcpip://localhost:18950`` (the
  port Quanser's own Aero 2 driver uses; any ``N@tcpip://host:port`` identifier passes).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import numpy as np

SIM_LEVELS = ("none", "mild", "moderate", "severe")
SPEC_FORMS = ("sim:LEVEL:SEED[:SPEEDUP] with LEVEL in none|mild|moderate|severe",
              "sim:PATH.yaml[:SPEEDUP] (a params file)",
              "quanser[:BOARD] (BOARD default '0'; 'virtual' = '0@tcpip://localhost:18950')")


class RigError(RuntimeError):
    """Any rig failure (device, link, refused command); the message names the cause."""


@dataclass(frozen=True)
class RigSample:
    """One hardware-clocked sample, SI units."""

    t: float  # s, rig clock, monotonic
    theta: float  # rad, pitch
    omega0: float  # rad/s, rotor 0
    omega1: float  # rad/s, rotor 1
    theta_dot: float | None = None  # rad/s, when the rig measures it


class Rig(abc.ABC):
    """A real-time plant: open, read, write, safe_stop, close (also as a context manager).

    Subclasses set ``period`` (s, the sample period the rig's clock keeps) and
    ``max_voltage`` (V, the largest |voltage| the rig accepts).
    """

    period: float = 0.1
    max_voltage: float = 15.0

    @abc.abstractmethod
    def open(self) -> None:
        """Connect, configure and start the clock; the amplifiers see zero volts."""

    @abc.abstractmethod
    def read(self) -> RigSample:
        """Block until the next hardware-clocked sample and return it."""

    def write(self, voltages) -> None:
        """Command (2,) volts [motor 0, motor 1]; RigError for NaN/inf, shape, |v| > max."""
        self._write(self.check_voltages(voltages))

    @abc.abstractmethod
    def _write(self, voltages: np.ndarray) -> None:
        """Send checked (2,) float64 volts to the device."""

    @abc.abstractmethod
    def safe_stop(self) -> None:
        """Zero volts, amplifiers disabled; idempotent, never raises for a stopped rig."""

    @abc.abstractmethod
    def close(self) -> None:
        """safe_stop, then release the device; idempotent."""

    def check_voltages(self, voltages) -> np.ndarray:
        """(2,) float64 copy of ``voltages``, or RigError naming what is wrong."""
        try:
            v = np.array(voltages, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise RigError(f"voltages = {voltages!r}: not numbers ({exc})") from None
        if v.shape != (2,):
            raise RigError(f"voltages shape {v.shape}: need (2,) volts [motor 0, motor 1]")
        if not np.all(np.isfinite(v)):
            raise RigError(f"voltages = {v.tolist()}: NaN/inf refused (rig left as it was)")
        if np.any(np.abs(v) > self.max_voltage):
            raise RigError(f"voltages = {v.tolist()}: |v| beyond the rig's limit "
                           f"+/-{self.max_voltage:g} V (refused, not clipped)")
        return v

    def __enter__(self) -> Rig:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.safe_stop()
        finally:
            self.close()


def _spec_error(spec: str, why: str) -> ValueError:
    return ValueError(f"rig spec {spec!r}: {why}; allowed forms: " + "; ".join(SPEC_FORMS))


def parse_spec(spec: str) -> tuple[str, dict]:
    """``spec`` -> (kind, arguments): ("sim", {level|params_path, seed, speedup}) or
    ("quanser", {board}). ValueError naming the spec and the allowed forms."""
    if not isinstance(spec, str) or not spec:
        raise _spec_error(str(spec), "empty or not a string")
    head, _, rest = spec.partition(":")
    if head == "quanser":
        return "quanser", {"board": rest or "0"}
    if head != "sim":
        raise _spec_error(spec, f"unknown kind {head!r}")
    parts = rest.split(":") if rest else []
    if not parts:
        raise _spec_error(spec, "sim needs LEVEL:SEED or a params file")
    if parts[0] in SIM_LEVELS:
        if len(parts) not in (2, 3):
            raise _spec_error(spec, "sim:LEVEL needs :SEED and optionally :SPEEDUP")
        try:
            seed = int(parts[1])
        except ValueError:
            raise _spec_error(spec, f"SEED {parts[1]!r} is not an integer") from None
        if seed < 0:
            raise _spec_error(spec, f"SEED {seed} must be >= 0")
        out = {"level": parts[0], "seed": seed}
        speed_parts = parts[2:]
    else:
        # A params file; its path may itself hold ':' only at the end (the speed-up).
        path, speed_parts = rest, []
        tail = rest.rsplit(":", 1)
        if len(tail) == 2 and tail[0].lower().endswith((".yaml", ".yml", ".json")):
            path, speed_parts = tail[0], [tail[1]]
        if not path.lower().endswith((".yaml", ".yml", ".json")):
            raise _spec_error(spec, f"{parts[0]!r} is neither a LEVEL {SIM_LEVELS} nor a "
                                    "params file (.yaml/.yml/.json)")
        out = {"params_path": path}
    speedup = 1.0
    if speed_parts:
        try:
            speedup = float(speed_parts[0])
        except ValueError:
            raise _spec_error(spec, f"SPEEDUP {speed_parts[0]!r} is not a number") from None
        if not (math.isfinite(speedup) and 0 < speedup <= 1000):
            raise _spec_error(spec, f"SPEEDUP {speedup:g} outside (0, 1000]")
    out["speedup"] = speedup
    return "sim", out


__all__ = ["Rig", "RigError", "RigSample", "parse_spec", "SIM_LEVELS",
           "SPEC_FORMS"]
