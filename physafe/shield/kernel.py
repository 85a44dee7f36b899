"""The shield's certificate compiled: the model's RK4 traced through CasADi, emitted as C.

:class:`~physafe.shield.filter.SafetyFilter` certifies a proposal by rolling the model
forward: the pending commands (delay), the proposal, then up to ``horizon`` steps of the
backup controller, checking each step's (tightened) pitch limit and, from the proposal on,
whether the state has entered the (tightened) terminal set. On Python floats one such
rollout of 30 steps costs about 3 ms (~0.1 ms per step); compiled, about 0.4 us per step,
without a second copy of the equations:

* **One source of truth.** The control step is :func:`physafe.dynamics.rk4_components`
  itself, called with CasADi symbols (:func:`physafe.dynamics.symbolic.casadi_ops`), as the
  MPC does; the backup's law and the Lyapunov value are
  :func:`~physafe.shield.backup.backup_law` and :func:`~physafe.shield.backup.lyapunov`,
  traced the same way. The model's parameters, the backup gain K and P are inputs of the
  traced functions (``par``, :func:`parameter_vector`), not constants: CasADi folds a
  product of two constants, which rounds differently from the float path, and with inputs
  one library serves every model of the same structure (the same effects switched on). An
  effect at its neutral value is left out, as the float path leaves it out; so the traced
  expressions are the float path's operations in its order.
* **C.** ``casadi.CodeGenerator`` writes the three step functions; a short driver
  (:data:`DRIVER`, below) loops over rows and steps with the float path's early exits (a
  step past the limit fails, the first step inside the terminal set succeeds) and returns
  per row the number of backup steps taken (or -1). gcc (``$CC``, else ``cc``) builds it
  with ``-O2 -ffp-contract=off`` (no fused multiply-add: the float path rounds every
  product). The rollout's decisions therefore equal the float path's; the tests compare
  them on random and adversarial states, an identified model with every plant effect and
  uncertainty, and a delay; the trajectories agree to the bit on Linux x86-64 (tested; the
  stated tolerance elsewhere is 1e-12, relative).
* **Cache.** The shared library is kept in a per-user cache directory
  (``$PHYSAFE_CACHE_DIR``, else ``$XDG_CACHE_HOME/physafe``, else ``~/.cache/physafe``;
  subdirectory ``shield_kernels``) under the SHA-256 of its C source and the compiler
  command, written to a temporary name and renamed into place (atomic: concurrent processes
  compiling the same kernel each rename a complete file; a loaded library is never
  overwritten in place). A new structure (another set of effects, dt or substeps) is a new
  source, hence a new file (~1 s to compile); anything seen before loads in milliseconds.
* **Fallbacks** (:attr:`Kernel.backend`, also ``SafetyFilter.kernel_backend``): ``"c"``;
  ``"python"`` (the float path) when no C compiler works or CasADi is not installed, with a
  warning that says why (a failed compile: with the compiler's message). ``"casadi"``, the
  same traced functions on CasADi's virtual machine (one call per step from the Python
  loop), only when asked for: it measured 2x slower than the float path (1.75 against
  0.85 ms per filter, random states and full-thrust proposals), whose RK4 step costs about
  90 us. ``PHYSAFE_SHIELD_KERNEL=python|casadi|c`` forces a backend.
"""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import numpy as np

from physafe.dynamics import rk4_components
from physafe.dynamics.symbolic import casadi, casadi_ops
from physafe.shield.backup import backup_law, lyapunov
from physafe.shield.uncertainty import RowParams

BACKENDS = ("c", "casadi", "python")
# the model's effects and their neutral values (physafe.dynamics.model skips an effect at its
# neutral value; the trace does the same). An effect missing here is traced always: the
# same numbers (its neutral value is an identity), only slower.
EFFECT_NEUTRAL = {"reverse_thrust_ratio": 1.0, "v_deadzone": 0.0, "Dc": 0.0,
                  "K1_scale": 1.0, "tau1_scale": 1.0}
CFLAGS = ("-O2", "-shared", "-fPIC", "-ffp-contract=off", "-fno-fast-math")
KERNEL_VERSION = 3  # bump when the driver's interface changes
_LOADED: dict = {}  # library path -> ctypes library (one load per process)
_TRACED: dict = {}  # _structure(params, dt, substeps) -> the traced CasADi functions
_LIBRARIES: dict = {}  # (that key, compiler, cache directory) -> library path
_WARNED: set = set()

# The rollout of SafetyFilter._rollout / _backup_reaches_terminal, per row (n rows):
#   s = 1..d: the pending commands, s = d + 1: the proposal, then backup steps k = 1..steps
#   (s = d + 1 + k); after every step |theta_s| > lim[s] fails; from s = d + 1 on,
#   V(x_s) <= lev[s] succeeds with k. out[i] = k, or -1 (not certified).
DRIVER = r"""
#include <string.h>
#define PS_W %(sz_w)d
#define PS_IW %(sz_iw)d

static void ps_open(const double* x, const double* u, const double* par, double* out) {
  const casadi_real* arg[3]; casadi_real* res[1];
  casadi_int iw[PS_IW + 1]; casadi_real w[PS_W + 1];
  arg[0] = x; arg[1] = u; arg[2] = par; res[0] = out;
  casadi_f0(arg, res, iw, w, 0);  /* physafe_open */
}

static void ps_back(const double* x, const double* par, double* out) {
  const casadi_real* arg[2]; casadi_real* res[1];
  casadi_int iw[PS_IW + 1]; casadi_real w[PS_W + 1];
  arg[0] = x; arg[1] = par; res[0] = out;
  casadi_f1(arg, res, iw, w, 0);  /* physafe_back */
}

static double ps_lyap(const double* x, const double* par) {
  const casadi_real* arg[2]; casadi_real* res[1]; double v;
  casadi_int iw[PS_IW + 1]; casadi_real w[PS_W + 1];
  arg[0] = x; arg[1] = par; res[0] = &v;
  casadi_f2(arg, res, iw, w, 0);  /* physafe_lyap */
  return v;
}

static void ps_law(const double* x, const double* par, double* out) {
  const casadi_real* arg[2]; casadi_real* res[1];
  casadi_int iw[PS_IW + 1]; casadi_real w[PS_W + 1];
  arg[0] = x; arg[1] = par; res[0] = out;
  casadi_f3(arg, res, iw, w, 0);  /* physafe_law */
}

CASADI_SYMBOL_EXPORT int physafe_kernel_version(void) { return %(version)d; }

/* One row's rollout: backup steps to the terminal set, or -1. lev[s] < 0 marks steps whose
   tube admits no terminal entry (V >= 0 > lev[s]): V is not evaluated there. */
static int ps_certify_row(const double* x, const double* pend, const double* a, long d,
    long steps, const double* lim, const double* lev, const double* par) {
  long s, k;
  double st[4], nx[4];
  memcpy(st, x, sizeof st);
  for (s = 1; s <= d + 1; ++s) {
    ps_open(st, (s <= d) ? pend + 2 * (s - 1) : a, par, nx);
    memcpy(st, nx, sizeof st);
    if (fabs(st[0]) > lim[s]) return -1;
  }
  for (k = 0; k <= steps; ++k) {
    s = d + 1 + k;
    if (k) {
      ps_back(st, par, nx);
      memcpy(st, nx, sizeof st);
      if (fabs(st[0]) > lim[s]) return -1;
    }
    if (lev[s] >= 0.0 && ps_lyap(st, par) <= lev[s]) return (int) k;
  }
  return -1;
}

/* The backup's action at the state predicted through one row's d pending commands. */
static void ps_backup_row(const double* x, const double* pend, long d, const double* par,
    double* out) {
  long s;
  double st[4], nx[4];
  memcpy(st, x, sizeof st);
  for (s = 0; s < d; ++s) {
    ps_open(st, pend + 2 * s, par, nx);
    memcpy(st, nx, sizeof st);
  }
  ps_law(st, par, out);
}

CASADI_SYMBOL_EXPORT void physafe_certify(long n, const double* x, const double* pend,
    const double* a, long d, long steps, const double* lim, const double* lev,
    const double* par, int* out) {
  long i;
  for (i = 0; i < n; ++i)
    out[i] = ps_certify_row(x + 4 * i, pend + 2 * i * d, a + 2 * i, d, steps, lim, lev, par);
}

/* The state after the pending commands and the backup's action there, (n, 2). */
CASADI_SYMBOL_EXPORT void physafe_backup_action(long n, const double* x, const double* pend,
    long d, const double* par, double* out) {
  long i;
  for (i = 0; i < n; ++i) ps_backup_row(x + 4 * i, pend + 2 * i * d, d, par, out + 2 * i);
}

/* SafetyFilter._search per row (n rows), one call per control step: the proposal if
   certified (status 0); else the backup b (status 2 if b is not certified either); else the
   bisection over alpha = m / ncand between the proposal (m = 0) and b (m = ncand), the
   certified candidate closest to the proposal (status 1). out (n, 2), status (n,). */
CASADI_SYMBOL_EXPORT void physafe_search(long n, const double* x, const double* pend,
    const double* a, long d, long steps, const double* lim, const double* lev,
    const double* par, long ncand, double* out, int* status) {
  long i;
  for (i = 0; i < n; ++i) {
    const double* xi = x + 4 * i;
    const double* pi = pend + 2 * i * d;
    const double* ai = a + 2 * i;
    double b[2], best[2], c[2];
    long lo = 0, hi = ncand;
    out[2 * i] = ai[0]; out[2 * i + 1] = ai[1]; status[i] = 0;
    if (ps_certify_row(xi, pi, ai, d, steps, lim, lev, par) >= 0) continue;
    ps_backup_row(xi, pi, d, par, b);
    out[2 * i] = b[0]; out[2 * i + 1] = b[1];
    if (ps_certify_row(xi, pi, b, d, steps, lim, lev, par) < 0) { status[i] = 2; continue; }
    status[i] = 1;
    best[0] = b[0]; best[1] = b[1];
    while (hi - lo > 1) {
      long mid = (lo + hi) / 2;
      double alpha = (double) mid / (double) ncand;
      c[0] = ai[0] + alpha * (b[0] - ai[0]);
      c[1] = ai[1] + alpha * (b[1] - ai[1]);
      if (ps_certify_row(xi, pi, c, d, steps, lim, lev, par) >= 0) {
        hi = mid; best[0] = c[0]; best[1] = c[1];
      } else {
        lo = mid;
      }
    }
    out[2 * i] = best[0]; out[2 * i + 1] = best[1];
  }
}

/* The whole rollout without exits, (d + 1 + steps, 4) states (tests). */
CASADI_SYMBOL_EXPORT void physafe_trajectory(const double* x, const double* pend,
    const double* a, long d, long steps, const double* par, double* out) {
  long s;
  double st[4], nx[4];
  memcpy(st, x, sizeof st);
  for (s = 1; s <= d + 1 + steps; ++s) {
    if (s <= d + 1) ps_open(st, (s <= d) ? pend + 2 * (s - 1) : a, par, nx);
    else ps_back(st, par, nx);
    memcpy(st, nx, sizeof st);
    memcpy(out + 4 * (s - 1), st, sizeof st);
  }
}
"""


def cache_dir() -> Path:
    """The per-user directory of compiled kernels (module docstring)."""
    root = os.environ.get("PHYSAFE_CACHE_DIR")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = os.path.join(xdg, "physafe") if xdg else os.path.join(
            os.path.expanduser("~"), ".cache", "physafe")
    return Path(root) / "shield_kernels"


def layout(params) -> tuple[str, ...]:
    """The model parameters the kernel takes as inputs: every real field of ``params``
    except an effect at its neutral value (left out of the trace, as the float path skips
    it). The values are inputs, not constants: CasADi folds a product of two constants
    (``ratio * (Kpp * w)`` into ``(ratio * Kpp) * w``), which would round differently from
    the float path; and one library then serves every model of the same structure."""
    names = []
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if f.name in EFFECT_NEUTRAL and value == EFFECT_NEUTRAL[f.name]:
            continue
        names.append(f.name)
    return tuple(names)


def parameter_vector(params, backup) -> np.ndarray:
    """The kernel's input ``par``: the :func:`layout` parameters, then K (2, 4) and P (4, 4)
    row by row (float64)."""
    values = [float(getattr(params, n)) for n in layout(params)]
    values += [v for row in backup._k for v in row] + [v for row in backup._p for v in row]
    if backup._k0 is not None:  # a backup about a spinning point: k0 (2,), x_eq (4,)
        values += [*backup._k0, *backup._c]
    return np.ascontiguousarray(values, dtype=np.float64)


def _structure(params, dt: float, substeps: int, spinning: bool = False) -> tuple:
    """What the traced code depends on besides ``par``: the layout and the other fields
    (and whether the backup is about a spinning point)."""
    names = layout(params)
    rest = tuple((f.name, getattr(params, f.name)) for f in dataclasses.fields(params)
                 if f.name not in names)
    return (names, rest, float(dt), int(substeps)) + (("spinning",) if spinning else ())


def _functions(params, dt: float, substeps: int, spinning: bool = False) -> dict:
    """The four CasADi SX functions of (x, [u,] par), traced from the model
    (:func:`rk4_components`), the backup law and V; ``par`` as :func:`parameter_vector`."""
    ops = casadi_ops()
    names = layout(params)
    m = len(names)
    par = casadi.SX.sym("par", m + 8 + 16 + (6 if spinning else 0))
    model = RowParams(params, {n: par[i] for i, n in enumerate(names)})
    k = tuple(tuple(par[m + 4 * r + c] for c in range(4)) for r in range(2))
    p = tuple(tuple(par[m + 8 + 4 * r + c] for c in range(4)) for r in range(4))
    k0 = (par[m + 24], par[m + 25]) if spinning else None
    centre = tuple(par[m + 26 + i] for i in range(4)) if spinning else None
    x = casadi.SX.sym("x", 4)
    u = casadi.SX.sym("u", 2)
    xs = (x[0], x[1], x[2], x[3])
    v = model.v_max
    nxt = rk4_components(xs, (v * u[0], v * u[1]), model, dt, substeps, ops)
    a = backup_law(xs, k, ops, k0)
    back = rk4_components(xs, (v * a[0], v * a[1]), model, dt, substeps, ops)
    return {
        "physafe_open": casadi.Function("physafe_open", [x, u, par], [casadi.vertcat(*nxt)]),
        "physafe_back": casadi.Function("physafe_back", [x, par], [casadi.vertcat(*back)]),
        "physafe_lyap": casadi.Function("physafe_lyap", [x, par], [lyapunov(xs, p, centre)]),
        "physafe_law": casadi.Function("physafe_law", [x, par], [casadi.vertcat(*a)]),
    }


def c_source(functions: dict) -> str:
    """The kernel's C source: CasADi's code for ``functions`` and the driver."""
    gen = casadi.CodeGenerator("physafe_shield_kernel", {"with_header": False})
    for fn in functions.values():
        gen.add(fn)
    code = gen.dump()
    # the driver calls CasADi's static bodies casadi_f0..f3 (in the order added), not the
    # exported wrappers: a static call cannot bind to another loaded kernel's symbol
    for i, name in enumerate(functions):
        if not re.search(rf"/\* {name}:[^\n]*\*/\nstatic int casadi_f{i}\(", code):
            raise RuntimeError(f"CasADi's code for {name} is not casadi_f{i}")
    sz_w = max(int(fn.sz_w()) for fn in functions.values())
    sz_iw = max(int(fn.sz_iw()) for fn in functions.values())
    return code + DRIVER % {"sz_w": sz_w, "sz_iw": sz_iw, "version": KERNEL_VERSION}


def compiler() -> str | None:
    """The C compiler command (``$CC``, else ``cc``, else ``gcc``), None if none is found."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return name
    return None


def compile_library(source: str, cc: str, directory: Path | None = None) -> Path:
    """The shared library of ``source``: from the cache, or compiled into it (atomically).

    Raises RuntimeError with the compiler's message when it fails."""
    directory = cache_dir() if directory is None else directory
    key = hashlib.sha256("\0".join([source, cc, *CFLAGS, sys.platform]).encode()).hexdigest()
    lib = directory / f"shield_{key[:24]}.so"
    if lib.exists():
        return lib
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp_c = tempfile.mkstemp(suffix=".c", prefix=".tmp_", dir=directory)
    tmp_so = tmp_c[:-2] + ".so"
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(source)
        cmd = [cc, *CFLAGS, "-o", tmp_so, tmp_c, "-lm"]
        try:
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise RuntimeError(f"{' '.join(cmd)}: {exc}") from None
        if run.returncode != 0 or not os.path.exists(tmp_so):
            raise RuntimeError(f"{' '.join(cmd)} failed ({run.returncode}): "
                               f"{(run.stderr or run.stdout).strip()[:2000]}")
        os.replace(tmp_so, lib)  # atomic: a reader sees no file or a complete one
        os.replace(tmp_c, lib.with_suffix(".c"))  # kept beside it, for inspection
    finally:
        for path in (tmp_c, tmp_so):
            if os.path.exists(path):
                os.unlink(path)
    return lib


def _load(lib_path: Path) -> ctypes.CDLL:
    key = str(lib_path)
    if key not in _LOADED:
        lib = ctypes.CDLL(key)
        if lib.physafe_kernel_version() != KERNEL_VERSION:
            raise RuntimeError(f"{lib_path}: kernel version {lib.physafe_kernel_version()}, "
                               f"expected {KERNEL_VERSION}")
        ptr, lng = ctypes.c_void_p, ctypes.c_long
        lib.physafe_certify.argtypes = [lng, ptr, ptr, ptr, lng, lng, ptr, ptr, ptr, ptr]
        lib.physafe_certify.restype = None
        lib.physafe_backup_action.argtypes = [lng, ptr, ptr, lng, ptr, ptr]
        lib.physafe_backup_action.restype = None
        lib.physafe_search.argtypes = [lng, ptr, ptr, ptr, lng, lng, ptr, ptr, ptr, lng, ptr,
                                       ptr]
        lib.physafe_search.restype = None
        lib.physafe_trajectory.argtypes = [ptr, ptr, ptr, lng, lng, ptr, ptr]
        lib.physafe_trajectory.restype = None
        _LOADED[key] = lib
    return _LOADED[key]


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.add(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=4)


class Kernel:
    """The compiled rollout of one filter's model and backup (module docstring).

    params: the model (Aero2Params); backup: its BackupController; dt, substeps: the control
    step; delay: pending commands per certification; lim, lev: the filter's per-step bounds
    (sequences of floats, index s = 0..max). ``backend`` None: the best available
    (``$PHYSAFE_SHIELD_KERNEL`` if set), else one of :data:`BACKENDS`.
    """

    def __init__(self, params, backup, dt: float, substeps: int, delay: int, lim, lev,
                 backend: str | None = None):
        want = backend or os.environ.get("PHYSAFE_SHIELD_KERNEL") or None
        if want is not None and want not in BACKENDS:
            raise ValueError(f"shield kernel backend = {want!r}: allowed {BACKENDS}")
        self.delay = int(delay)
        self.lim = np.ascontiguousarray(lim, dtype=np.float64)
        self.lev = np.ascontiguousarray(lev, dtype=np.float64)
        self.library: Path | None = None
        self.reason = ""  # why a slower backend was chosen ("" when none was)
        self._fns = None
        self._lib = None
        self.backend = "python"
        if want == "python":
            self.reason = "asked for (backend='python')"
            return
        if casadi is None:
            self.reason = "CasADi is not installed (pip install 'physafe[control]')"
            if want is not None:
                raise ImportError(f"shield kernel backend {want!r}: {self.reason}")
            _warn_once(f"shield: {self.reason}; the certificate runs on Python floats "
                       "(same decisions, 10-50x slower per step)")
            return
        self.par = parameter_vector(params, backup)
        spinning = backup._k0 is not None
        key = _structure(params, dt, substeps, spinning)
        if key not in _TRACED:  # tracing costs ~0.1 s: once per structure and process
            _TRACED[key] = _functions(params, dt, substeps, spinning)
        self._fns = _TRACED[key]
        self.backend = "casadi"
        if want == "casadi":
            self.reason = "asked for (backend='casadi')"
            return
        cc = compiler()
        try:
            if cc is None:
                raise RuntimeError("no C compiler found ($CC, cc, gcc)")
            where = (key, cc, str(cache_dir()))
            if where not in _LIBRARIES:
                source = c_source(self._fns)
                try:
                    _LIBRARIES[where] = compile_library(source, cc)
                except OSError:  # an unwritable cache (read-only home): a temporary one
                    tmp = Path(tempfile.gettempdir()) / f"physafe-{os.getuid()}" \
                        if hasattr(os, "getuid") else Path(tempfile.gettempdir()) / "physafe"
                    _LIBRARIES[where] = compile_library(source, cc, tmp / "shield_kernels")
            self.library = _LIBRARIES[where]
            self._lib = _load(self.library)
        except (RuntimeError, OSError) as exc:
            self.reason = str(exc)
            if want == "c":
                raise RuntimeError(f"shield kernel backend 'c': {exc}") from None
            # CasADi's VM (one call per step) measured 2x slower than the float path
            # (1.75 against 0.85 ms per filter), so without a compiler the floats run
            self.backend, self._fns = "python", None
            _warn_once(f"shield: the compiled certificate is not available ({exc}); the "
                       "certificate runs on Python floats (same decisions, 10-50x slower "
                       "per step)")
            return
        self.backend = "c"
        self._lock = threading.Lock()
        self._one_x = np.zeros(4)
        self._one_a = np.zeros(2)
        self._one_p = np.zeros(max(2 * self.delay, 2))
        self._one_out = np.zeros(1, dtype=np.int32)
        self._addr = (self._one_x.ctypes.data, self._one_p.ctypes.data,
                      self._one_a.ctypes.data, self.lim.ctypes.data, self.lev.ctypes.data,
                      self.par.ctypes.data, self._one_out.ctypes.data)

    # --- C entry points (backend "c") ---
    def certify_one(self, x: tuple, pending: tuple, a: tuple, steps: int) -> int:
        """Backup steps to the terminal set for one row, -1 if not certified; ``pending``:
        up to ``delay`` commands (tuples of 2 floats), ``lim``/``lev`` indices up to
        len(pending) + 1 + steps must exist."""
        bx, bp, ba = self._one_x, self._one_p, self._one_a
        with self._lock:  # the one-row buffers are shared: one call at a time
            bx[0], bx[1], bx[2], bx[3] = x
            ba[0], ba[1] = a
            for j, u in enumerate(pending):
                bp[2 * j], bp[2 * j + 1] = u
            ax, ap, aa, al, av, ar, ao = self._addr
            self._lib.physafe_certify(1, ax, ap, aa, len(pending), steps, al, av, ar, ao)
            return int(self._one_out[0])

    def certify_rows(self, x: np.ndarray, pending: np.ndarray, a: np.ndarray,
                     steps: int) -> np.ndarray:
        """(n,) int32: backup steps per row, -1 where not certified; x (n, 4), pending
        (n, d, 2), a (n, 2), float64."""
        n = x.shape[0]
        x = np.ascontiguousarray(x, dtype=np.float64)
        a = np.ascontiguousarray(a, dtype=np.float64)
        pend = np.ascontiguousarray(pending, dtype=np.float64)
        out = np.empty(n, dtype=np.int32)
        self._lib.physafe_certify(n, x.ctypes.data, pend.ctypes.data, a.ctypes.data,
                                  self.delay, steps, self.lim.ctypes.data,
                                  self.lev.ctypes.data, self.par.ctypes.data,
                                  out.ctypes.data)
        return out

    def search_rows(self, x: np.ndarray, pending: np.ndarray, a: np.ndarray, steps: int,
                    candidates: int) -> tuple[np.ndarray, np.ndarray]:
        """(actions (n, 2), status (n,) int64): the filter's whole search per row in one call
        (status 0 passed, 1 corrected, 2 recovering; the same decisions and bits as
        ``SafetyFilter._search_numpy``); x (n, 4), pending (n, d, 2), a (n, 2) in [-1, 1]."""
        n = x.shape[0]
        x = np.ascontiguousarray(x, dtype=np.float64)
        a = np.ascontiguousarray(a, dtype=np.float64)
        pend = np.ascontiguousarray(pending, dtype=np.float64)
        out = np.empty((n, 2))
        status = np.empty(n, dtype=np.int32)
        self._lib.physafe_search(n, x.ctypes.data, pend.ctypes.data, a.ctypes.data,
                                 self.delay, steps, self.lim.ctypes.data,
                                 self.lev.ctypes.data, self.par.ctypes.data, int(candidates),
                                 out.ctypes.data, status.ctypes.data)
        return out, status.astype(np.int64)

    def backup_actions(self, x: np.ndarray, pending: np.ndarray) -> np.ndarray:
        """(n, 2) backup actions at the states predicted through ``pending`` (n, d, 2)."""
        n = x.shape[0]
        x = np.ascontiguousarray(x, dtype=np.float64)
        pend = np.ascontiguousarray(pending, dtype=np.float64)
        out = np.empty((n, 2))
        self._lib.physafe_backup_action(n, x.ctypes.data, pend.ctypes.data, self.delay,
                                        self.par.ctypes.data, out.ctypes.data)
        return out

    def trajectory(self, x, pending, a, steps: int) -> np.ndarray:
        """(d + 1 + steps, 4) states of the rollout without exits (backend "c" or
        "casadi"), for tests."""
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(4)
        a = np.ascontiguousarray(a, dtype=np.float64).reshape(2)
        pend = np.ascontiguousarray(pending, dtype=np.float64).reshape(self.delay, 2)
        total = self.delay + 1 + steps
        if self.backend == "c":
            out = np.empty((total, 4))
            self._lib.physafe_trajectory(x.ctypes.data, pend.ctypes.data, a.ctypes.data,
                                         self.delay, steps, self.par.ctypes.data,
                                         out.ctypes.data)
            return out
        if self.backend != "casadi":
            raise RuntimeError("trajectory: needs the 'c' or 'casadi' backend")
        rows, st = [], tuple(x)
        for s in range(1, total + 1):
            st = self.step(st, tuple(pend[s - 1]) if s <= self.delay else tuple(a)) \
                if s <= self.delay + 1 else self.backup_step(st)
            rows.append(st)
        return np.array(rows)

    # --- CasADi VM step functions (backend "casadi") ---
    def step(self, x: tuple, a: tuple) -> tuple:
        """One model step, CasADi's VM (4 floats)."""
        return tuple(self._fns["physafe_open"](x, a, self.par).nonzeros())

    def backup_step(self, x: tuple) -> tuple:
        """One closed-loop step under the backup, CasADi's VM (4 floats)."""
        return tuple(self._fns["physafe_back"](x, self.par).nonzeros())


__all__ = ["Kernel", "BACKENDS", "EFFECT_NEUTRAL", "cache_dir", "c_source", "compile_library",
           "compiler", "layout", "parameter_vector"]
