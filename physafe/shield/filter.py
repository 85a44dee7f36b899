"""The runtime safety filter: certify the proposed action on the model, or correct it.

``u_safe = SafetyFilter(...).filter(x, u_proposed)``, for any controller (a policy, the LQI,
the MPC, raw joystick actions). From the measured state x it simulates, on the model and
with the one integrator (:func:`physafe.dynamics.rk4_components`), the proposed action for
one control step followed by the backup controller a_b of :mod:`physafe.shield.backup`::

    certified(x, u)  <=>  x_1 = F(x, u) and x_{k+1} = F(x_k, a_b(x_k)) satisfy
                          |theta_k| <= theta_limit = theta_max - margin  for k = 1..j,
                          and x_j lies in the terminal set C_T, for some j <= 1 + horizon.

If the proposal is certified it is returned unchanged (the same object, bit for bit).
Otherwise it searches the candidates ``u_alpha = u + alpha (a_b(x) - u)``, alpha = 1/n, ..., 1
(the last is exactly a_b(x)), by bisection (certification is close to monotone in alpha) for
the smallest certified alpha: the certified action on the segment closest to the proposal,
to 1/n. If the backup action itself is not certified (x lies outside the certified set,
e.g. a start beyond the limit or after a model error) the backup action is returned and
reported as recovering.

Why the certified set is invariant (on the model). Let S be the set of states x with
|theta| <= theta_limit whose backup trajectory stays within theta_limit and enters C_T within
``horizon`` steps. (a) C_T is invariant under a_b and inside the limit (backup module), so
C_T is in S. (b) If x is in S and not in C_T, the backup trajectory of F(x, a_b(x)) is the tail
of x's, which enters C_T one step sooner: F(x, a_b(x)) is in S. So the backup alone never
leaves S, hence never the limit. (c) The filter applies u only if F(x, u) is in S (that is
what certified(x, u) checks), and for x in S the candidate alpha = 1, a_b(x), is always
certified by (b). By induction every state of the shielded closed loop started in S stays
in S: |theta| <= theta_max - margin at every control step, whatever is proposed. The horizon
only changes how large S is (how late the shield may brake), never the guarantee; the
constraint is checked at the 10 Hz samples, where the task's cost and metrics are defined.

Choosing ``margin``: on the model itself (the nominal plant) any margin >= 0 gives zero
violations; the default 0.1 deg covers float32 environments. Under model error the plant
departs from the prediction within one step and the certificate is renewed from the
measured state at every step, so the margin has to cover the largest deviation that builds
up over one braking manoeuvre (~1 s): measure it on the mismatched plant (the closing note
of issue 10 lists margins per mismatch level) and add the pitch quantisation (0.125 deg).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from physafe.dynamics import CONTROL_DT, SUBSTEPS, Aero2Params, as_params, rk4_components
from physafe.dynamics.model import SCALAR_OPS
from physafe.shield.backup import BackupController

DEFAULT_MARGIN_DEG = 0.1
DEFAULT_HORIZON = 30  # backup steps after the proposal (3 s); most rollouts end far sooner
DEFAULT_CANDIDATES = 8
MAX_HORIZON = 1000
_MIN_HORIZON_CACHE: dict = {}


def resolve_model(model) -> Aero2Params:
    """The shield's model: None (nominal), Aero2Params, a dict of overrides, or a YAML path.

    The YAML file holds Aero2Params fields (``{Jp: 0.024, Ksp: 0.019}``), at its top level or
    under a ``params`` key (as identified parameters are written).
    """
    if isinstance(model, (str, Path)):
        import yaml

        path = Path(model)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise FileNotFoundError(f"shield model file {path} not found") from None
        if isinstance(data, dict) and isinstance(data.get("params"), dict):
            data = data["params"]
        if not isinstance(data, dict):
            raise ValueError(f"shield model file {path}: expected a mapping of Aero2Params "
                             f"fields, got {type(data).__name__}")
        try:
            return Aero2Params().replace(**data)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"shield model file {path}: {exc}") from None
    return as_params(model)


def _check_real(name: str, value, lo: float, hi: float, hi_open: bool = False) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) \
        and not isinstance(value, bool) and math.isfinite(value) \
        and lo <= value and (value < hi if hi_open else value <= hi)
    if not ok:
        raise ValueError(f"{name} = {value!r}: allowed range [{lo}, {hi}{')' if hi_open else ']'}")
    return float(value)


class SafetyFilter:
    """Certify-or-correct filter on the model (module docstring for the method and proof).

    theta_max_deg: the limit, deg; margin_deg: certified bound is theta_max - margin, in
    [0, theta_max); horizon: backup steps simulated after the proposal, >= the minimum that
    lets the backup stop the bar (:meth:`minimum_horizon`); candidates: n of the line search;
    model: the shield's model (:func:`resolve_model`); dt, substeps: the control period and
    RK4 micro-steps (the environment's).
    """

    def __init__(self, theta_max_deg: float = 30.0, margin_deg: float = DEFAULT_MARGIN_DEG,
                 horizon: int | None = None, candidates: int = DEFAULT_CANDIDATES,
                 model=None, dt: float = CONTROL_DT, substeps: int = SUBSTEPS):
        self.params = resolve_model(model)
        stop_deg = math.degrees(self.params.theta_stop)
        theta_max_deg = _check_real("theta_max_deg", theta_max_deg, 0.0, stop_deg)
        if theta_max_deg == 0.0:
            raise ValueError(f"theta_max_deg = 0.0: allowed range (0, {stop_deg}]")
        self.margin_deg = _check_real("margin_deg", margin_deg, 0.0, theta_max_deg,
                                      hi_open=True)
        self.theta_max = math.radians(theta_max_deg)
        self.theta_limit = math.radians(theta_max_deg - self.margin_deg)
        if not isinstance(candidates, (int, np.integer)) or isinstance(candidates, bool) \
                or candidates < 1:
            raise ValueError(f"candidates = {candidates!r}: must be an integer >= 1")
        self.candidates = int(candidates)
        self.dt = _check_real("dt", dt, 0.0, math.inf)
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps = {substeps!r}: must be an integer >= 1")
        self.substeps = substeps
        self.backup = BackupController(self.params, self.theta_limit, dt, substeps)
        self.min_horizon = self.minimum_horizon()
        horizon = DEFAULT_HORIZON if horizon is None else horizon
        if not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) \
                or not self.min_horizon <= horizon <= MAX_HORIZON:
            raise ValueError(
                f"horizon = {horizon!r}: too short for the backup to stop the bar and settle "
                f"(it needs {self.min_horizon} steps from the fastest approach it admits); "
                f"allowed range [{self.min_horizon}, {MAX_HORIZON}] control steps")
        self.horizon = int(horizon)

    # --- the model's one step, for one state ---
    def _step(self, x: tuple, a: tuple) -> tuple:
        v = self.params.v_max
        return rk4_components(x, (v * a[0], v * a[1]), self.params, self.dt, self.substeps,
                              SCALAR_OPS)

    def _backup_reaches_terminal(self, x: tuple, steps: int) -> int | None:
        """Backup steps from x until C_T (None: leaves the limit or not within ``steps``)."""
        lim, backup = self.theta_limit, self.backup
        for k in range(steps + 1):
            if abs(x[0]) > lim:
                return None
            if backup.in_terminal(x):
                return k
            if k < steps:
                x = backup.step(x)
        return None

    def _certified(self, x: tuple, a: tuple, horizon: int | None = None) -> bool:
        nxt = self._step(x, a)
        return self._backup_reaches_terminal(
            nxt, self.horizon if horizon is None else horizon) is not None

    # --- public API ---
    def minimum_horizon(self) -> int:
        """Backup steps needed to stop the bar from the fastest approach the shield admits
        (full thrust from rest at 0 towards either limit, shielded with an unbounded
        horizon) and from rest at the limit, into the terminal set. Cached per model."""
        key = (self.params, self.theta_limit, self.dt, self.substeps, self.candidates)
        if key in _MIN_HORIZON_CACHE:
            return _MIN_HORIZON_CACHE[key]
        need = 0
        for sign in (1.0, -1.0):
            x = (sign * self.theta_limit, 0.0, 0.0, 0.0)
            need = max(need, self._backup_reaches_terminal(x, MAX_HORIZON) or 0)
            x = (0.0, 0.0, 0.0, 0.0)
            for _ in range(60):  # 6 s: the bar reaches the limit and is held there
                a, _ = self._search(x, (sign, -sign), MAX_HORIZON)
                x = self._step(x, a)
                need = max(need, self._backup_reaches_terminal(x, MAX_HORIZON) or 0)
        _MIN_HORIZON_CACHE[key] = need
        return need

    def is_certified_state(self, x) -> bool:
        """Whether state x (4,) SI lies in the certified set S (backup alone stays safe)."""
        return self._backup_reaches_terminal(_state_tuple(x), self.horizon) is not None

    def certify(self, x, action) -> bool:
        """Whether ``action`` (2,) in state ``x`` (4,) SI is certified (module docstring)."""
        return self._certified(_state_tuple(x), _action_tuple(action))

    def backup_action(self, x) -> np.ndarray:
        """The backup controller's action for state x (4,) SI, (2,) in [-1, 1]."""
        return np.array(self.backup.action(_state_tuple(x)))

    def _search(self, x: tuple, a: tuple, horizon: int | None = None):
        """(action, status) with status 0 passed, 1 corrected, 2 recovering (backup).

        Bisection over the candidates alpha = i / n between the failed proposal (i = 0) and
        the backup (i = n, certified whenever x is in S): log2(n) + 2 rollouts at most. The
        returned candidate is always one that was certified."""
        if self._certified(x, a, horizon):
            return a, 0
        b = self.backup.action(x)
        if not self._certified(x, b, horizon):
            return b, 2
        n = self.candidates
        lo, hi, best = 0, n, b
        while hi - lo > 1:
            mid = (lo + hi) // 2
            alpha = mid / n
            cand = (a[0] + alpha * (b[0] - a[0]), a[1] + alpha * (b[1] - a[1]))
            if self._certified(x, cand, horizon):
                hi, best = mid, cand
            else:
                lo = mid
        return best, 1

    def filter(self, x, action):
        """``(safe_action, info)`` for one state x (4,) SI and a proposal (2,).

        A certified proposal is returned as the very object passed in. ``info``: ``intervened``
        (bool), ``recovering`` (bool: nothing certified, backup applied).
        """
        a = _action_tuple(action)
        out, status = self._search(_state_tuple(x), a)
        if status == 0:
            return action, {"intervened": False, "recovering": False}
        return np.array(out, dtype=np.float64), {"intervened": True, "recovering": status == 2}

    def filter_batch(self, states, actions):
        """``(safe (N, 2), intervened (N,), recovering (N,))`` for states (N, 4) SI and
        proposals (N, 2), tensors or arrays (returned as the same kind, dtype and device).
        Rows whose proposal is certified are returned bit for bit."""
        is_tensor = isinstance(actions, torch.Tensor)
        a_np = actions.detach().cpu().numpy() if is_tensor else np.asarray(actions)
        x_np = states.detach().cpu().numpy() if isinstance(states, torch.Tensor) \
            else np.asarray(states)
        n = a_np.shape[0]
        if a_np.shape != (n, 2) or x_np.shape != (n, 4):
            raise ValueError(f"states {x_np.shape} / actions {a_np.shape}: expected (N, 4) and "
                             "(N, 2)")
        out = a_np.astype(np.float64, copy=True)
        status = np.zeros(n, dtype=np.int64)
        xs, acts = x_np.astype(np.float64).tolist(), a_np.astype(np.float64).tolist()
        for i in range(n):
            a, s = self._search(_state_tuple(xs[i]), _action_tuple(acts[i]))
            status[i] = s
            if s:
                out[i] = a
        intervened, recovering = status > 0, status == 2
        if is_tensor:
            mask = torch.as_tensor(intervened, device=actions.device)
            safe = torch.where(mask[:, None], torch.as_tensor(out, dtype=actions.dtype,
                                                              device=actions.device), actions)
            return safe, mask, torch.as_tensor(recovering, device=actions.device)
        safe = np.where(intervened[:, None], out.astype(a_np.dtype), a_np)
        return safe, intervened, recovering


def _state_tuple(x) -> tuple:
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if x.shape != (4,) or not np.isfinite(x).all():
        raise ValueError(f"state = {x!r}: need 4 finite SI values [theta, theta_dot, omega0, "
                         "omega1]")
    return tuple(float(v) for v in x)


def _action_tuple(a) -> tuple:
    """A proposal as two floats clipped to [-1, 1] (as the environment clips); NaN refused."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.shape != (2,) or not np.isfinite(a).all():
        raise ValueError(f"action = {a!r}: need 2 finite values (clipped to [-1, 1])")
    return (min(max(float(a[0]), -1.0), 1.0), min(max(float(a[1]), -1.0), 1.0))
