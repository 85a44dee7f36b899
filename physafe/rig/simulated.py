"""A simulated rig in its own process, reached over a local TCP socket (127.0.0.1).

:class:`SimulatedRig` starts its rig in a process of its own: a launcher (``python -m
physafe.rig.sim_server``, a fresh interpreter started as a subprocess once per client
process, which imports the physics once) forks one clean child per rig, so a rig starts in
milliseconds after the first (where there is no ``os.fork``, one subprocess per rig). It may
also attach to a rig started elsewhere (``connect=(host, port)``, see :func:`start_server`).
What a real control loop sees, it sees: a clock it does not own
(``read`` blocks until the rig sends the next sample), read latency and jitter, the plant's
noise and the pitch encoder's 0.125 deg quantisation, injected faults, and an amplifier
that zeroes its voltages by itself when no command arrived within ``watchdog_periods``
periods (two by default), or when the client is gone (the server then exits).

Every server serves one client and exits when the link ends; a server nobody connects to
exits after ``accept_timeout`` s or when its starter dies. The client never imports the
physics (a loop process attaching with ``connect=`` stays light).
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

from physafe.rig.base import SIM_LEVELS, Rig, RigError, RigSample
from physafe.rig.sim_server import (
    CMD,
    FLAG_ENABLED,
    FLAG_RATE,
    FLAG_WATCHDOG,
    HELLO,
    OP_BYE,
    OP_CLOSING,
    OP_ENABLE,
    OP_HELLO,
    OP_SAMPLE,
    OP_STOP,
    OP_WRITE,
    SAMPLE,
    parse_faults,
)

COMMAND_TIMINGS = ("arrival", "sample")
PLANT_V_MAX = 24.0  # V, the model's saturation (Aero 2 user manual, Table 2)


CAN_FORK = hasattr(os, "fork")


def _readline(stream, timeout: float) -> str | None:
    """One line of a pipe, "" at its end, None if none came within ``timeout`` s."""
    if os.name == "posix":
        ready, _, _ = select.select([stream], [], [], timeout)
        return stream.readline() if ready else None
    box: list[str] = []  # elsewhere select() does not take pipes: a helper thread reads
    reader = threading.Thread(target=lambda: box.append(stream.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    return box[0] if box else None


class _Launcher:
    """The process that starts rig processes for this process (see sim_server.launcher)."""

    def __init__(self):
        self.proc = None
        self.owner = None
        self.lock = threading.Lock()

    def request(self, config: dict, timeout: float) -> dict:
        with self.lock:
            if self.proc is None or self.proc.poll() is not None or self.owner != os.getpid():
                # a fresh interpreter (never a fork of this one, which may hold threads);
                # its stdin is our pipe: when this process dies, it ends and so does it
                env = dict(os.environ)
                root = str(Path(__file__).resolve().parents[2])
                env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
                self.proc = subprocess.Popen(
                    [sys.executable, "-m", "physafe.rig.sim_server"], stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE, text=True, bufsize=1, env=env,
                    close_fds=True)
                self.owner = os.getpid()
            proc = self.proc
            try:
                proc.stdin.write(json.dumps(config) + "\n")
                proc.stdin.flush()
            except OSError as exc:
                raise RigError(f"simulated rig launcher is gone ({exc})") from None
            line = _readline(proc.stdout, timeout)
            if line is None:
                proc.kill()
                proc.wait(5.0)
                self.proc = None
                raise RigError(f"simulated rig process did not start within {timeout:g} s")
            if not line:
                code = proc.wait(5.0)
                self.proc = None
                raise RigError(f"simulated rig launcher died while starting (exit code "
                               f"{code})")
            if not CAN_FORK:  # that process now serves this rig; the next gets its own
                self.proc = None
            return json.loads(line)

    def shutdown(self, timeout: float = 5.0) -> None:
        """End the launcher (rigs already started keep running until their client leaves)."""
        with self.lock:
            proc, self.proc = self.proc, None
            if proc is None or self.owner != os.getpid():
                return
            proc.stdin.close()
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout)
            proc.stdout.close()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else None


_LAUNCHER = _Launcher()


def shutdown_launcher() -> None:
    """End this process's rig launcher now (it also ends by itself with this process)."""
    _LAUNCHER.shutdown()


@dataclass
class ServerHandle:
    """A started rig process: its address, pid and true plant (``Plant.to_dict()``)."""

    address: tuple[str, int]
    pid: int | None
    plant: dict

    def stop(self, timeout: float = 2.0) -> None:
        """Wait for the process to end (it does once its client left); kill it if not."""
        pid, self.pid = self.pid, None
        if pid is None:
            return
        deadline = time.monotonic() + timeout
        while pid_alive(pid) and time.monotonic() < deadline:
            time.sleep(0.005)
        if pid_alive(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _check_number(name: str, value, lo: float, hi: float, lo_open=False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) \
        and math.isfinite(value) and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        bound = "(" if lo_open else "["
        raise ValueError(f"{name} = {value!r}: allowed range {bound}{lo:g}, {hi:g}]")
    return float(value)


def sim_config(level: str = "none", seed: int = 0, speedup: float = 1.0, *,
               params_path: str | os.PathLike | None = None, period: float = 0.1,
               max_voltage: float = 15.0, latency: float = 5e-4, jitter: float = 2e-4,
               faults=(), noise: bool = True, rate_channel: bool = False,
               noise_seed: int | None = None, initial_state=None,
               obs_noise_std=None, delay_steps: int | None = None,
               watchdog_periods: float = 2.0, event_log: str | os.PathLike | None = None,
               accept_timeout: float = 30.0, command_timing: str = "arrival") -> dict:
    """The validated configuration of a simulated rig (arguments as :class:`SimulatedRig`)."""
    if params_path is None:
        if level not in SIM_LEVELS:
            raise ValueError(f"level = {level!r}: allowed {SIM_LEVELS} (or params_path)")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed = {seed!r}: must be an integer >= 0")
    else:
        path = Path(params_path)
        if not (path.is_file() or (path.is_dir() and (path / "params.yaml").is_file())):
            raise ValueError(f"params_path = {str(path)!r}: no such params file")
        params_path = str(path.resolve())
    period = _check_number("period", period, 0.0, 10.0, lo_open=True)
    speedup = _check_number("speedup", speedup, 0.0, 1000.0, lo_open=True)
    max_voltage = _check_number("max_voltage", max_voltage, 0.0, PLANT_V_MAX, lo_open=True)
    latency = _check_number("latency", latency, 0.0, period)
    jitter = _check_number("jitter", jitter, 0.0, period)
    if latency + jitter >= period:
        raise ValueError(f"latency + jitter = {latency + jitter:g} s: must be below the "
                         f"period {period:g} s")
    watchdog_periods = _check_number("watchdog_periods", watchdog_periods, 1.0, 100.0)
    if initial_state is not None:
        initial_state = [float(v) for v in initial_state]
        if len(initial_state) != 4 or not all(math.isfinite(v) for v in initial_state):
            raise ValueError(f"initial_state = {initial_state!r}: need 4 finite values "
                             "[theta rad, theta_dot rad/s, omega0 rad/s, omega1 rad/s]")
    if command_timing not in COMMAND_TIMINGS:
        raise ValueError(f"command_timing = {command_timing!r}: allowed {COMMAND_TIMINGS}")
    cfg = {
        "command_timing": command_timing,
        "level": level, "seed": int(seed), "params_path": params_path, "period": period,
        "speedup": speedup, "max_voltage": max_voltage, "latency": latency, "jitter": jitter,
        "faults": parse_faults(faults, period), "noise": bool(noise),
        "rate_channel": bool(rate_channel),
        "noise_seed": int(seed if noise_seed is None else noise_seed),
        "initial_state": initial_state,
        "obs_noise_std": None if obs_noise_std is None else [float(s) for s in obs_noise_std],
        "delay_steps": delay_steps, "watchdog_periods": watchdog_periods,
        "event_log": None if event_log is None else str(Path(event_log).resolve()),
        "accept_timeout": _check_number("accept_timeout", accept_timeout, 0.0, 3600.0,
                                        lo_open=True),
    }
    return cfg


def start_server(config: dict | None = None, start_timeout: float = 120.0,
                 **kwargs) -> ServerHandle:
    """Start a rig process (``config`` from :func:`sim_config`, or its keyword arguments)
    and return its handle once it listens; RigError when it cannot start (the message
    names the cause, e.g. a params file that does not parse)."""
    cfg = config if config is not None else sim_config(**kwargs)
    reply = _LAUNCHER.request(cfg, start_timeout)
    if not reply.get("ok"):
        raise RigError(f"simulated rig failed to start: {reply.get('error')}")
    return ServerHandle(("127.0.0.1", int(reply["port"])), int(reply["pid"]), reply["plant"])


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (a zombie counts as gone where /proc tells)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def _finalize(sock, handle) -> None:
    # the object was dropped while open: close the link (the server zeroes and exits)
    try:
        sock.close()
    except OSError:
        pass
    if handle is not None:
        handle.stop(1.0)


class SimulatedRig(Rig):
    """A plant in its own process behind :class:`~physafe.rig.base.Rig`.

    level, seed: the mismatch preset and its seed (:func:`physafe.envs.plant.draw_plant`),
    or ``params_path``: a params file (no noise, no delay unless ``obs_noise_std`` /
    ``delay_steps`` say). speedup: rig seconds per wall second (1 = real time).
    period (s), max_voltage (V, default 15 as Quanser's driver clips; at most the plant's
    24). latency, jitter: rig seconds from a sample's clock tick to its arrival
    (``latency + U(0, jitter)``). faults: see :func:`physafe.rig.sim_server.parse_faults`.
    noise: True measures as :func:`physafe.identification.excite.measure` does (the
    preset's noise, the pitch encoder's 2880 counts/rev, 1 rad/s rotor-speed noise on a
    noise-free preset); False gives the exact state. rate_channel: the rig
    also reports a (noisy) pitch rate, as the Aero 2's encoder velocity channel does.
    watchdog_periods: the amplifier's watchdog (zero volts when no command came within
    that many periods; latched until :meth:`open` again). event_log: a JSON-lines file
    the rig process appends its events to (start, enable, stop, watchdog, client_gone...).
    connect: ``(host, port)`` of a server from :func:`start_server` instead of starting one.
    command_timing: ``"arrival"`` (a command acts when it arrives, as on hardware) or
    ``"sample"`` (a command answering sample k acts from t_k: the environments' exact
    zero-order hold while the loop meets its deadlines; reproducible). Noise and jitter
    draws are seeded; with ``"arrival"`` the trajectory also depends on when commands arrive.
    read_timeout: wall seconds ``read`` waits before a RigError (default: 20 periods of
    wall time, at least 2 s).

    Diagnostics after each read: ``applied`` (the volts the amplifier drives, (2,)),
    ``watchdog_tripped_at`` (rig time, or None), ``seq`` (sample index), ``plant`` (the
    true plant, ``Plant.to_dict()``; None when attached with ``connect``).
    """

    def __init__(self, level: str = "none", seed: int = 0, speedup: float = 1.0, *,
                 connect: tuple[str, int] | None = None, start_timeout: float = 120.0,
                 read_timeout: float | None = None, **options):
        self._connect = connect
        if connect is None:
            self.config = sim_config(level, seed, speedup, **options)
            self.period = self.config["period"]
            self.speedup = self.config["speedup"]
            self.max_voltage = self.config["max_voltage"]
        else:
            if options:
                raise ValueError(f"connect= attaches to a running rig; options "
                                 f"{sorted(options)} belong to start_server")
            self.config = None
        self.start_timeout = start_timeout
        self.read_timeout = read_timeout
        self.plant: dict | None = None
        self._handle: ServerHandle | None = None
        self._sock: socket.socket | None = None
        self._buf = b""
        self._stopped = True
        self._finalizer = None
        self.applied = (0.0, 0.0)
        self.watchdog_tripped_at: float | None = None
        self.amplifier_enabled = False
        self._epoch = 0
        self.seq = -1

    # -- life cycle -----------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def open(self) -> None:
        """Start (or attach to) the rig process and enable the amplifier at 0 V.

        On an open but stopped rig: enable again (clears a tripped watchdog)."""
        if self._sock is None:
            if self._connect is None:
                self._handle = start_server(self.config, self.start_timeout)
                self.plant = self._handle.plant
                address = self._handle.address
            else:
                address = tuple(self._connect)
            try:
                sock = socket.create_connection(address, timeout=10.0)
            except OSError as exc:
                if self._handle is not None:
                    self._handle.stop(1.0)
                    self._handle = None
                raise RigError(f"simulated rig at {address}: cannot connect ({exc})") from None
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock, self._buf = sock, b""
            self._finalizer = weakref.finalize(self, _finalize, sock, self._handle)
            try:
                hello = self._recv(HELLO.size, 10.0)
            except RigError:
                self.close()
                raise
            op, period, speedup, max_voltage, _v_max = HELLO.unpack(hello)
            if op != OP_HELLO:
                self.close()
                raise RigError(f"simulated rig at {address}: unexpected greeting {op}")
            self.period, self.speedup, self.max_voltage = period, speedup, max_voltage
        self._send(OP_ENABLE)
        self._epoch += 1
        self._stopped = False
        self.watchdog_tripped_at = None

    def _wall_timeout(self) -> float:
        if self.read_timeout is not None:
            return self.read_timeout
        return max(2.0, 20.0 * self.period / self.speedup)

    def _recv(self, n: int, timeout: float) -> bytes:
        sock = self._sock
        if sock is None:
            raise RigError("simulated rig is not open (call open() first)")
        sock.settimeout(timeout)
        while len(self._buf) < n:
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                raise RigError(f"simulated rig: no sample within {timeout:g} s (wall); "
                               "the rig process stalled or died") from None
            except OSError as exc:
                raise RigError(f"simulated rig: link failed ({exc})") from None
            if not chunk:
                raise RigError("simulated rig: the rig closed the link (process ended)")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send(self, op: int, v0: float = 0.0, v1: float = 0.0, seq: int = 0) -> None:
        if self._sock is None:
            raise RigError("simulated rig is not open (call open() first)")
        try:
            self._sock.sendall(CMD.pack(op, v0, v1, seq))
        except OSError as exc:
            raise RigError(f"simulated rig: link failed while sending ({exc})") from None

    # -- I/O ------------------------------------------------------------------------------
    def read(self) -> RigSample:
        """Block until the next sample arrives (samples come in order; none is skipped
        unless a dropout fault drops it)."""
        msg = self._recv(SAMPLE.size, self._wall_timeout())
        (op, flags, seq, t, theta, theta_dot, w0, w1, a0, a1,
         tripped) = SAMPLE.unpack(msg)
        if op == OP_CLOSING:
            self._stopped = True
            raise RigError(f"simulated rig: the rig disconnected at t = {t:.3f} s "
                           "(voltages zeroed)")
        if op != OP_SAMPLE:
            raise RigError(f"simulated rig: unexpected message {op}")
        self.seq, self.applied = seq, (a0, a1)
        if flags >> 4 == self._epoch & 15:  # status of our latest open(), not an older one
            self.watchdog_tripped_at = tripped if flags & FLAG_WATCHDOG else None
            self.amplifier_enabled = bool(flags & FLAG_ENABLED)
        return RigSample(t, theta, w0, w1, theta_dot if flags & FLAG_RATE else None)

    def _write(self, voltages) -> None:
        if self._sock is None:
            raise RigError("simulated rig is not open (call open() first)")
        if self._stopped:
            raise RigError("simulated rig is stopped (safe_stop): open() again to drive it")
        if self.watchdog_tripped_at is not None:
            raise RigError(f"simulated rig: the watchdog zeroed the voltages at t = "
                           f"{self.watchdog_tripped_at:.3f} s (no command within "
                           "its window); safe_stop, then open() again")
        # the sample this command answers: the rig knows a late command when it sees one
        self._send(OP_WRITE, float(voltages[0]), float(voltages[1]), max(self.seq, 0))

    def safe_stop(self) -> None:
        """Zero volts, amplifier disabled; never raises (a gone rig is at zero anyway)."""
        if self._sock is not None and not self._stopped:
            try:
                self._send(OP_STOP)
            except RigError:
                pass
        self._stopped = True

    def close(self) -> None:
        """safe_stop, say goodbye, close the link, wait for the process to end."""
        self.safe_stop()
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.sendall(CMD.pack(OP_BYE, 0.0, 0.0, 0))
            except OSError:
                pass
            try:
                sock.close()
            except OSError:
                pass
        if self._finalizer is not None:
            self._finalizer.detach()
            self._finalizer = None
        if self._handle is not None:
            self._handle.stop(2.0)
            self._handle = None


__all__ = ["SimulatedRig", "ServerHandle", "start_server", "sim_config", "shutdown_launcher",
           "pid_alive"]
