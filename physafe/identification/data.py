"""Recorded Aero 2 data: the CSV format ``physafe identify`` reads, validated line by line.

One row per sample, a header naming the columns (order free, extra columns refused)::

    time_s, theta_rad, omega0_rad_s, omega1_rad_s, voltage0_V, voltage1_V
    [, theta_dot_rad_s] [, experiment]

``voltageN_V`` is the command sent at ``time_s`` and held until the next sample (zero-order
hold, as a rig's control loop applies it). The sample period must be constant (within 1 %)
and at most 0.1 s (10 Hz or faster); ``|voltage| <= 24 V``; every value finite. Several
experiments: an ``experiment`` column (any label; each experiment's rows contiguous, its
time increasing; time may restart between experiments) or several files. Everything here
is what a real Aero 2 logs: pitch encoder, rotor tachometers, commanded voltages.

Columns whose names start with ``loop_`` (:data:`ANNOTATION_PREFIX`) are annotations a
control loop adds to its log (``physafe deploy``: proposed action, shield flag, timing):
carried in the file, never read here, so such a log is identification data unchanged.
"""

from __future__ import annotations

import csv
import difflib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physafe.io import atomic_write_text

REQUIRED = ("time_s", "theta_rad", "omega0_rad_s", "omega1_rad_s", "voltage0_V", "voltage1_V")
OPTIONAL = ("theta_dot_rad_s", "experiment")
MAX_PERIOD = 0.1  # s: 10 Hz or faster
MIN_SAMPLES = 20  # per experiment
V_LIMIT = 24.0  # V
ANNOTATION_PREFIX = "loop_"  # a control loop's own columns: carried, not read


class DataError(ValueError):
    """Bad recorded data; the message names the file, line and column."""


@dataclass
class Experiment:
    """One contiguous recording; arrays (T,), voltages (T, 2), SI units."""

    name: str
    dt: float  # s, the sample period
    theta: np.ndarray
    omega: np.ndarray  # (T, 2)
    voltage: np.ndarray  # (T, 2) command held over [t_k, t_k+1)
    theta_dot: np.ndarray | None = None

    @property
    def samples(self) -> int:
        return int(self.theta.size)

    def slice(self, start: int, stop: int) -> Experiment:
        td = None if self.theta_dot is None else self.theta_dot[start:stop]
        return Experiment(self.name, self.dt, self.theta[start:stop], self.omega[start:stop],
                          self.voltage[start:stop], td)


def read_csv(path: str | Path) -> list[Experiment]:
    """The experiments of one CSV file; :class:`DataError` names file, line and column."""
    path = Path(path)
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc})") from None
    with handle:
        reader = csv.reader(handle)
        header = [h.strip() for h in next(reader, [])]
        _check_header(path, header)
        col = {name: i for i, name in enumerate(header)}
        numeric = [h for h in header if h != "experiment"
                   and not h.startswith(ANNOTATION_PREFIX)]
        rows, labels, lines = [], [], []
        for line, fields in enumerate(reader, start=2):
            if not fields or all(not f.strip() for f in fields):
                continue
            if len(fields) != len(header):
                raise DataError(f"{path}:{line}: {len(fields)} fields, the header has "
                                f"{len(header)}")
            values = []
            for name in numeric:
                text = fields[col[name]].strip()
                try:
                    value = float(text)
                except ValueError:
                    raise DataError(f"{path}:{line}: column '{name}': {text!r} is not a "
                                    "number") from None
                if not math.isfinite(value):
                    raise DataError(f"{path}:{line}: column '{name}': {text!r} is not finite")
                if name.startswith("voltage") and abs(value) > V_LIMIT:
                    raise DataError(f"{path}:{line}: column '{name}': {value} V is beyond "
                                    f"the motor limit; allowed range [-{V_LIMIT}, {V_LIMIT}]")
                values.append(value)
            rows.append(values)
            labels.append(fields[col["experiment"]].strip() if "experiment" in col else "")
            lines.append(line)
    if not rows:
        raise DataError(f"{path}: no data rows (need at least {MIN_SAMPLES} per experiment)")
    data = np.array(rows)
    by_name = {name: data[:, i] for i, name in enumerate(numeric)}
    experiments, start = [], 0
    seen: set[str] = set()
    for stop in range(1, len(rows) + 1):
        if stop < len(rows) and labels[stop] == labels[start]:
            continue
        label = labels[start]
        if label in seen:
            raise DataError(f"{path}:{lines[start]}: column 'experiment': {label!r} appears "
                            "again after other experiments (its rows must be contiguous)")
        seen.add(label)
        name = f"{path.stem}:{label}" if label else path.stem
        experiments.append(_experiment(path, name, by_name, lines, start, stop))
        start = stop
    return experiments


def _check_header(path: Path, header: list[str]) -> None:
    allowed = REQUIRED + OPTIONAL
    for name in header:
        if name not in allowed and not name.startswith(ANNOTATION_PREFIX):
            close = difflib.get_close_matches(name, allowed, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise DataError(f"{path}:1: column '{name}' is not part of the format{hint}; "
                            f"allowed: {', '.join(allowed)}")
    missing = [name for name in REQUIRED if name not in header]
    if missing:
        raise DataError(f"{path}:1: missing column(s) {missing}; required: "
                        f"{', '.join(REQUIRED)}")
    duplicated = sorted({h for h in header if header.count(h) > 1})
    if duplicated:
        raise DataError(f"{path}:1: duplicated column(s) {duplicated}")


def _experiment(path, name, cols, lines, start, stop) -> Experiment:
    n = stop - start
    if n < MIN_SAMPLES:
        raise DataError(f"{path}:{lines[start]}: experiment {name!r} has {n} samples; "
                        f"need at least {MIN_SAMPLES}")
    t = cols["time_s"][start:stop]
    steps = np.diff(t)
    bad = np.nonzero(steps <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise DataError(f"{path}:{lines[start + i]}: column 'time_s': {t[i]} does not "
                        f"increase (previous {t[i - 1]})")
    dt = float(np.median(steps))
    off = np.nonzero(np.abs(steps - dt) > 0.01 * dt)[0]
    if off.size:
        i = int(off[0]) + 1
        raise DataError(f"{path}:{lines[start + i]}: column 'time_s': step {steps[i - 1]:.6g} s "
                        f"differs from the sample period {dt:.6g} s by more than 1 % "
                        "(the sample rate must be constant)")
    if dt > MAX_PERIOD * 1.0001:
        raise DataError(f"{path}:{lines[start + 1]}: column 'time_s': sample period {dt:.6g} s; "
                        f"allowed at most {MAX_PERIOD} s (10 Hz or faster)")

    def c(key):
        return cols[key][start:stop].copy()

    return Experiment(name, dt, c("theta_rad"), np.stack([c("omega0_rad_s"),
                                                          c("omega1_rad_s")], 1),
                      np.stack([c("voltage0_V"), c("voltage1_V")], 1),
                      c("theta_dot_rad_s") if "theta_dot_rad_s" in cols else None)


def read_experiments(paths) -> list[Experiment]:
    """Every experiment of every file, in order."""
    out: list[Experiment] = []
    for path in paths:
        out.extend(read_csv(path))
    if not out:
        raise DataError("no data files given")
    return out


def write_csv(path: str | Path, experiments: list[Experiment]) -> Path:
    """Write experiments in the format above (an ``experiment`` column if several)."""
    several = len(experiments) > 1
    cols = list(REQUIRED) + (["theta_dot_rad_s"] if experiments[0].theta_dot is not None
                             else []) + (["experiment"] if several else [])
    lines = [",".join(cols)]
    for e in experiments:
        for k in range(e.samples):
            row = [f"{k * e.dt:.6f}", repr(float(e.theta[k])), repr(float(e.omega[k, 0])),
                   repr(float(e.omega[k, 1])), repr(float(e.voltage[k, 0])),
                   repr(float(e.voltage[k, 1]))]
            if e.theta_dot is not None:
                row.append(repr(float(e.theta_dot[k])))
            if several:
                row.append(e.name)
            lines.append(",".join(row))
    return atomic_write_text(path, "\n".join(lines) + "\n")


__all__ = ["Experiment", "DataError", "read_csv", "read_experiments", "write_csv", "REQUIRED",
           "OPTIONAL", "ANNOTATION_PREFIX"]
