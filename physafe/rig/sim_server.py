"""The simulated rig's own process: a plant paced by a clock, served over TCP on 127.0.0.1.

One process serves exactly one connection and then exits. It keeps the rig's clock: sample
k is taken at rig time ``t_k = k * period`` (wall time ``t_k / speedup`` after the start) and
reaches the client ``latency + U(0, jitter)`` (rig seconds) later. Commands take effect when
they arrive (stamped with the rig time of arrival), after the plant's actuation delay of
``delay_steps`` periods; between events the plant is integrated with
:func:`physafe.dynamics.rk4_components` (the one integrator), at most 0.02 s per RK4
micro-step as the environments do. Like a real amplifier the process zeroes the voltages by
itself when no command arrived within ``watchdog_periods`` periods of the last one (latched:
later commands are ignored until the client enables again), when the client asks (stop), and
when the connection ends (the client closed, crashed or was killed); then it exits.

Measurements are those of :func:`physafe.identification.excite.measure` (2880 counts/rev
pitch quantisation on the plant's pitch noise; rotor-speed noise), or exact with
``noise=False``. Faults (see :func:`parse_faults`) act on what is sent.

Command timing (``command_timing``): ``"arrival"`` (default, what hardware does) applies a
command when it arrives; ``"sample"`` back-dates a command that answers sample k to t_k, so
a loop that meets its deadlines sees exactly the environments' zero-order hold
(x_{k+1} = RK4(x_k, u_k)), reproducibly; a command that arrives after tick k+1 is late: it
applies on arrival and the event log says so (``late``, in both modes).

Wire format (little-endian structs below): client -> rig ``CMD`` (op, v0, v1, k); rig -> client
``HELLO`` once, then ``SAMPLE`` per period, ``BYE`` before the rig closes by itself.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import struct
import time

import numpy as np

CMD = struct.Struct("<BddI")  # op, v0 V, v1 V, index of the sample the command answers
HELLO = struct.Struct("<Bdddd")  # op, period s, speedup, max_voltage V, plant v_max V
SAMPLE = struct.Struct("<BBIdddddddd")
# op, flags, seq, t s, theta rad, theta_dot rad/s (NaN: not measured), omega0, omega1 rad/s,
# applied v0, v1 V (what the amplifier drives now), rig time of the watchdog trip (NaN: none)
OP_WRITE, OP_STOP, OP_ENABLE, OP_BYE = 1, 2, 3, 4
OP_HELLO, OP_SAMPLE, OP_CLOSING = 16, 17, 18
FLAG_WATCHDOG, FLAG_ENABLED, FLAG_RATE = 1, 2, 4  # bits 4-7: enable count mod 16

FAULT_KINDS = ("dropout", "stale", "nan", "freeze", "spike", "disconnect")
DEFAULT_SPIKE = 0.5  # rad, a spike's default size (28.6 deg: far beyond one period's motion)


def parse_faults(faults, period: float) -> list[tuple[str, float, float, float]]:
    """Faults as ``[(kind, t_s, duration_s, magnitude)]``, validated.

    Accepted: a list of tuples ``(kind, t_s[, duration_s[, magnitude]])`` or a string
    ``"kind@t[+duration][:magnitude];..."``, e.g. ``"nan@2;spike@3:0.3;freeze@4+1.5"``.
    Kinds: ``dropout`` (samples not delivered), ``stale`` (the previous sample delivered
    again, same time stamp), ``nan`` (pitch NaN), ``freeze`` (pitch held at its last value:
    a frozen encoder; default duration: to the end), ``spike`` (pitch + magnitude rad,
    default 0.5), ``disconnect`` (the rig zeroes, says so and closes the link at t_s).
    Default duration: one period (one sample). Times are rig seconds.
    """
    if faults is None:
        return []
    items = []
    if isinstance(faults, str):
        for part in filter(None, (p.strip() for p in faults.split(";"))):
            kind, at, rest = part.partition("@")
            if not at:
                raise ValueError(f"faults: {part!r} needs kind@t (allowed kinds "
                                 f"{FAULT_KINDS})")
            rest, _, mag = rest.partition(":")
            start, _, dur = rest.partition("+")
            try:
                item = [kind.strip(), float(start)]
                if dur:
                    item.append(float(dur))
                if mag:
                    item += [None] * (3 - len(item)) + [float(mag)]
            except ValueError:
                raise ValueError(f"faults: {part!r}: times and magnitude must be numbers "
                                 "(kind@t[+duration][:magnitude])") from None
            items.append(tuple(item))
    else:
        items = list(faults)
    out = []
    for item in items:
        if not isinstance(item, (tuple, list)) or not 2 <= len(item) <= 4:
            raise ValueError(f"faults: {item!r}: expected (kind, t_s[, duration_s[, "
                             "magnitude]])")
        kind, t_s = item[0], item[1]
        duration = item[2] if len(item) > 2 else None
        magnitude = item[3] if len(item) > 3 else None
        if kind not in FAULT_KINDS:
            raise ValueError(f"faults: kind {kind!r} unknown; allowed {FAULT_KINDS}")
        if not isinstance(t_s, (int, float)) or not math.isfinite(t_s) or t_s < 0:
            raise ValueError(f"faults: {kind} at t = {t_s!r}: need a time >= 0 s")
        if duration is None:
            duration = math.inf if kind == "freeze" else period
        if not duration > 0:
            raise ValueError(f"faults: {kind} duration {duration!r}: must be > 0 s")
        if magnitude is None:
            magnitude = DEFAULT_SPIKE if kind == "spike" else 0.0
        if not math.isfinite(magnitude):
            raise ValueError(f"faults: {kind} magnitude {magnitude!r}: must be finite")
        out.append((kind, float(t_s), float(duration), float(magnitude)))
    return out


def build_plant(config: dict):
    """The plant a config names (a preset and seed, or a params file), and its parameters."""
    from physafe.envs.plant import make_plant

    if config.get("params_path"):
        from physafe.identification.params_io import load_params_yaml

        params = load_params_yaml(config["params_path"])
        plant = make_plant(params, "none", 0, config.get("obs_noise_std"),
                           config.get("delay_steps"))
    else:
        from physafe.dynamics import Aero2Params

        plant = make_plant(Aero2Params(), config["level"], int(config["seed"]),
                           config.get("obs_noise_std"), config.get("delay_steps"))
    return plant


class _Plant:
    """The plant's state in rig time, with the voltage schedule that drives it."""

    def __init__(self, plant, x0, period: float):
        self.params = plant.params
        self.delay = plant.delay_steps * period
        self.x = tuple(float(v) for v in x0)
        self.t = 0.0  # rig time of self.x
        self.v = (0.0, 0.0)  # volts the motors get now
        self.schedule: list[tuple[float, tuple[float, float]]] = []  # (t, volts), sorted

    def _integrate(self, t_b: float) -> None:
        from physafe.dynamics.model import CONTROL_DT, SUBSTEPS, rk4_components

        dt = t_b - self.t
        if dt > 1e-12:
            n = max(1, math.ceil(SUBSTEPS * dt / CONTROL_DT - 1e-9))  # <= 0.02 s each
            self.x = tuple(float(v) for v in rk4_components(self.x, self.v, self.params,
                                                            dt, n))
            self.t = t_b

    def advance(self, t_target: float) -> None:
        while self.schedule and self.schedule[0][0] <= t_target:
            t_ev, v = self.schedule.pop(0)
            self._integrate(max(t_ev, self.t))
            self.v = v
        self._integrate(t_target)

    def command(self, t: float, v) -> None:
        self.schedule.append((t + self.delay, (float(v[0]), float(v[1]))))

    def zero_now(self, t: float) -> None:
        """Amplifier output to zero at rig time t (no actuation delay: it is the output)."""
        if self.v == (0.0, 0.0) and not self.schedule:
            return  # already zero: nothing changes, the plant need not be integrated to t
        self.advance(t)
        self.schedule.clear()
        self.v = (0.0, 0.0)


class Server:
    """One rig session: clock, plant, faults, watchdog; see the module docstring."""

    def __init__(self, config: dict, plant):
        self.cfg = config
        self.period = float(config["period"])
        self.speedup = float(config["speedup"])
        self.max_voltage = float(config["max_voltage"])
        self.latency, self.jitter = float(config["latency"]), float(config["jitter"])
        self.watchdog = float(config["watchdog_periods"]) * self.period
        self.faults = [tuple(f) for f in config.get("faults", [])]
        self.noise = bool(config.get("noise", True))
        self.sample_timing = config.get("command_timing", "arrival") == "sample"
        if self.noise:
            from physafe.identification.excite import measure

            self._measure = measure
        self.rate_channel = bool(config.get("rate_channel", False))
        self.plant_info = plant
        self.plant = _Plant(plant, config.get("initial_state") or (0.0, 0.0, 0.0, 0.0),
                            self.period)
        self.noise_std = plant.obs_noise_std
        seed = int(config.get("noise_seed", 0))
        self.rng = np.random.default_rng(seed)
        self.rng_latency = np.random.default_rng(seed + 1_000_003)
        self.enabled = False
        self.epoch = 0  # enables so far
        self.armed = False  # the watchdog runs from the first command after enable
        self.last_cmd = 0.0
        self.last_value = (0.0, 0.0)
        self.tripped = math.nan
        self.last_sent: bytes | None = None
        self._last_theta = 0.0
        self.frozen: dict[int, float] = {}
        self.log_file = open(config["event_log"], "a", encoding="utf-8") \
            if config.get("event_log") else None

    # -- events ---------------------------------------------------------------------------
    def log(self, t: float, event: str, **extra) -> None:
        if self.log_file is not None:
            self.log_file.write(json.dumps({"t": round(t, 9), "event": event, **extra}) + "\n")
            self.log_file.flush()

    def check_watchdog(self, t: float) -> None:
        """Trip (zero, latch) if the last command is older than the watchdog at time t."""
        if self.enabled and self.armed and t >= self.last_cmd + self.watchdog:
            t_trip = self.last_cmd + self.watchdog
            self.plant.zero_now(max(t_trip, self.plant.t))
            self.armed, self.tripped = False, t_trip
            self.last_value = (0.0, 0.0)
            self.log(t_trip, "watchdog", last_command_t=self.last_cmd)

    def client_gone(self, t: float) -> None:
        """The link ended at rig time t: zero now (a watchdog already overdue, because this
        process stalled, trips at its own time first)."""
        self.check_watchdog(t)
        self.plant.zero_now(max(t, self.plant.t))
        self.log(t, "client_gone", last_command_t=self.last_cmd)

    def on_command(self, op: int, v0: float, v1: float, t: float, seq: int = -1) -> bool:
        """Handle one client message at rig time t (``seq``: the sample a write answers);
        False: the client said goodbye."""
        self.check_watchdog(t)
        if op == OP_WRITE:
            ok = (math.isfinite(v0) and math.isfinite(v1) and abs(v0) <= self.max_voltage
                  and abs(v1) <= self.max_voltage)
            if not ok:  # the client checks too; an amplifier never drives a bad command
                self.plant.zero_now(t)
                self.log(t, "refused", v=[v0, v1])
            elif self.enabled and math.isnan(self.tripped):
                t_for = seq * self.period
                on_time = seq >= 0 and t_for >= self.plant.t - 1e-9 \
                    and t < t_for + self.period
                if seq >= 0 and not on_time:
                    self.log(t, "late", seq=seq)
                t_eff = t_for if (self.sample_timing and on_time) else max(t, self.plant.t)
                self.plant.command(t_eff, (v0, v1))
                self.last_cmd, self.armed = t, True
                if (v0, v1) != self.last_value:  # log changes, not every repetition
                    self.log(t, "command", v=[v0, v1])
                    self.last_value = (v0, v1)
        elif op == OP_STOP:
            self.plant.zero_now(t)
            self.enabled = self.armed = False
            self.last_value = (0.0, 0.0)
            self.log(t, "stop")
        elif op == OP_ENABLE:
            self.plant.zero_now(t)
            self.enabled, self.armed, self.tripped = True, False, math.nan
            self.epoch += 1
            self.log(t, "enable")
        elif op == OP_BYE:
            return False
        return True

    # -- samples --------------------------------------------------------------------------
    def _in(self, kind: str, t: float):
        eps = 1e-9 * max(1.0, t)
        for f in self.faults:
            if f[0] == kind and f[1] - eps <= t < f[1] + f[2] - eps:
                return f
        return None

    def sample(self, k: int) -> bytes | None:
        """The message of sample k (None: dropped by a fault)."""
        t = k * self.period
        x = self.plant.x
        if self.noise:
            m = self._measure(np.array(x), self.rng, self.noise_std)
            rate = x[1] + (self.rng.normal(0.0, self.noise_std[1])
                           if self.noise_std[1] > 0 else 0.0)
        else:
            m, rate = np.array(x), x[1]
        theta = float(m[0])
        if self._in("dropout", t):
            return None
        if self._in("stale", t) and self.last_sent is not None:
            return self.last_sent
        f = self._in("freeze", t)
        if f is not None:
            theta = self.frozen.setdefault(id(f), self._last_theta)
        f = self._in("spike", t)
        if f is not None:
            theta += f[3]
        if self._in("nan", t):
            theta = math.nan
        flags = ((FLAG_WATCHDOG if not math.isnan(self.tripped) else 0)
                 | (FLAG_ENABLED if self.enabled else 0)
                 | (FLAG_RATE if self.rate_channel else 0)
                 | (self.epoch & 15) << 4)  # which enable the status belongs to
        msg = SAMPLE.pack(OP_SAMPLE, flags, k, t, theta,
                          float(rate) if self.rate_channel else math.nan,
                          float(m[2]), float(m[3]), self.plant.v[0], self.plant.v[1],
                          self.tripped)
        self._last_theta = theta
        self.last_sent = msg
        return msg

    # -- the loop -------------------------------------------------------------------------
    def run(self, conn: socket.socket) -> str:
        """Serve until the client leaves; returns why the session ended."""
        wall0 = time.monotonic()
        scale = 1.0 / self.speedup

        def now() -> float:
            return (time.monotonic() - wall0) * self.speedup

        conn.sendall(HELLO.pack(OP_HELLO, self.period, self.speedup, self.max_voltage,
                                float(self.plant.params.v_max)))
        outbox: list[tuple[float, bytes]] = []  # (wall time to send, message)
        last_send = 0.0

        def queue(k: int) -> None:
            nonlocal last_send
            msg = self.sample(k)
            if msg is None:
                return
            delay = self.latency + self.jitter * float(self.rng_latency.uniform())
            at = max(wall0 + (k * self.period + delay) * scale, last_send)
            last_send = at
            outbox.append((at, msg))

        disconnect = [f[1] for f in self.faults if f[0] == "disconnect"]
        t_disconnect = min(disconnect) if disconnect else math.inf
        buf = b""
        k = 0
        queue(0)
        self.log(0.0, "start", plant=self.plant_info.to_dict())
        while True:
            next_tick = wall0 + (k + 1) * self.period * scale
            wake = min(next_tick, outbox[0][0]) if outbox else next_tick
            timeout = max(0.0, wake - time.monotonic())
            readable, _, _ = select.select([conn], [], [], timeout)
            if readable:
                try:
                    data = conn.recv(65536)
                except OSError:
                    data = b""
                if not data:  # the client is gone: zero at once, then leave
                    self.client_gone(now())
                    return "client_gone"
                buf += data
                t = now()
                while len(buf) >= CMD.size:
                    op, v0, v1, seq = CMD.unpack_from(buf)
                    buf = buf[CMD.size:]
                    if not self.on_command(op, v0, v1, max(t, self.plant.t), seq):
                        self.plant.zero_now(max(t, self.plant.t))
                        self.log(t, "bye")
                        return "bye"
            wall = time.monotonic()
            while outbox and outbox[0][0] <= wall:
                try:
                    conn.sendall(outbox.pop(0)[1])
                except OSError:
                    self.client_gone(now())
                    return "client_gone"
            while wall >= wall0 + (k + 1) * self.period * scale:  # catch up, tick by tick
                k += 1
                t_k = k * self.period
                if t_k >= t_disconnect:
                    self.check_watchdog(t_disconnect)
                    self.plant.zero_now(max(t_disconnect, self.plant.t))
                    self.log(t_disconnect, "disconnect")
                    try:  # what was sampled before goes out first, then the goodbye
                        for _, msg in outbox:
                            conn.sendall(msg)
                        conn.sendall(SAMPLE.pack(OP_CLOSING, 0, k, t_disconnect, *[0.0] * 7))
                    except OSError:
                        pass
                    return "disconnect"
                self.check_watchdog(t_k)
                self.plant.advance(t_k)
                queue(k)


def _serve(config: dict, plant, listener: socket.socket, parent: int) -> None:
    """Accept one client on ``listener`` (or give up), serve it, return."""
    server = Server(config, plant)
    deadline = time.monotonic() + float(config.get("accept_timeout", 30.0))
    listener.settimeout(0.25)
    conn = None
    try:
        while conn is None:
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                # nobody came: the starter died or gave up; no orphan stays behind
                if time.monotonic() > deadline or os.getppid() != parent:
                    server.log(0.0, "no_client")
                    return
    finally:
        listener.close()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn.settimeout(None)
    try:
        why = server.run(conn)
        server.log(server.plant.t, "exit", why=why)
    finally:
        conn.close()
        if server.log_file is not None:
            server.log_file.close()


def _prepare(config: dict):
    """(plant, listening socket) of a config; raises on a bad config."""
    plant = build_plant(config)
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    return plant, listener


def launcher(stdin, stdout) -> None:
    """Process entry (``python -m physafe.rig.sim_server``): one JSON config per input line;
    for each, a reply line ``{"ok": true, "port", "pid", "plant"}`` (or ``{"ok": false,
    "error"}``) and a rig process serving it. With ``os.fork`` this process imports the
    physics once and forks a clean child per rig (a rig starts in milliseconds); without,
    it serves the first config itself. It exits when its input ends (its client process
    is gone); each rig exits when its own link ends."""
    import gc
    import signal

    import physafe.dynamics.model  # noqa: F401 - imported once, before any fork
    import physafe.identification.excite  # noqa: F401

    # the imports' objects out of the collector's reach: a child's first full collection
    # would otherwise walk (and copy, page by page) the whole inherited heap, a stall of
    # ~0.1 s that the rig's clock does not wait for
    gc.collect()
    gc.freeze()

    can_fork = hasattr(os, "fork")
    if can_fork:
        signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # children are reaped by the kernel
    me = os.getpid()
    for line in iter(stdin.readline, ""):
        if not line.strip():
            continue
        try:
            config = json.loads(line)
            plant, listener = _prepare(config)
        except Exception as exc:  # noqa: BLE001 - every start failure goes back as text
            stdout.write(json.dumps({"ok": False, "error": f"{type(exc).__name__}: {exc}"})
                         + "\n")
            stdout.flush()
            continue
        port = listener.getsockname()[1]
        pid = os.fork() if can_fork else 0
        if pid == 0:
            if can_fork:  # the child: leave the launcher's pipes, serve, vanish
                signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                devnull = os.open(os.devnull, os.O_RDWR)
                os.dup2(devnull, 0)
                os.dup2(devnull, 1)
                code = 0
                try:
                    _serve(config, plant, listener, me)
                except BaseException:  # noqa: BLE001
                    import traceback

                    traceback.print_exc()
                    code = 1
                finally:
                    os._exit(code)
            stdout.write(json.dumps({"ok": True, "port": port, "pid": os.getpid(),
                                     "plant": plant.to_dict()}) + "\n")
            stdout.flush()
            _serve(config, plant, listener, os.getppid())
            return
        listener.close()
        stdout.write(json.dumps({"ok": True, "port": port, "pid": pid,
                                 "plant": plant.to_dict()}) + "\n")
        stdout.flush()


__all__ = ["parse_faults", "build_plant", "Server", "launcher", "FAULT_KINDS", "CMD", "HELLO",
           "SAMPLE"]


if __name__ == "__main__":
    import sys

    launcher(sys.stdin, sys.stdout)
    sys.stdout.flush()
    os._exit(0)  # nothing left to tear down; skip the interpreter's slow exit
