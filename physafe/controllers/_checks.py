"""Option checks shared by the reference controllers (messages name option, value, range)."""

from __future__ import annotations

import math

import numpy as np


def check_int(name: str, value, lo: int, hi: int | None = None) -> int:
    """An integer in [lo, hi] (hi None: unbounded); bools are refused."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= lo \
        and (hi is None or value <= hi)
    if not ok:
        top = "inf)" if hi is None else f"{hi}]"
        raise ValueError(f"{name} = {value!r}: must be an integer in [{lo}, {top}")
    return int(value)


def check_float(name: str, value, lo: float = 0.0, hi: float = math.inf, *,
                lo_open: bool = False, hi_open: bool = False) -> float:
    """A finite real number in the interval given (open or closed at each end)."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) \
        and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (lo < value if lo_open else lo <= value) and (value < hi if hi_open else value <= hi)
    if not ok:
        left = "(" if lo_open else "["
        right = ")" if hi_open or hi == math.inf else "]"
        raise ValueError(f"{name} = {value!r}: allowed range {left}{lo}, {hi}{right}")
    return float(value)


def check_bool(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} = {value!r}: must be True or False")
    return bool(value)


def check_weight_matrix(name: str, value, n: int, *, definite: bool) -> np.ndarray:
    """A weight given as a length-n diagonal or an (n, n) matrix; returns (n, n) float64.

    ``definite`` asks for a positive definite matrix, else positive semidefinite.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r}: must be a length-{n} diagonal or an "
                         f"({n}, {n}) matrix of finite numbers") from None
    if arr.shape == (n,):
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"{name} has shape {arr.shape}: expected ({n},) diagonal or "
                         f"({n}, {n}) matrix")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} = {value!r}: entries must be finite")
    if not np.allclose(arr, arr.T):
        raise ValueError(f"{name} must be symmetric")
    smallest = float(np.linalg.eigvalsh(arr).min())
    tol = 1e-12 * max(1.0, float(np.abs(arr).max()))
    if definite and smallest <= 0.0:
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue "
                         f"{smallest:.3g}, allowed range (0, inf))")
    if not definite and smallest < -tol:
        raise ValueError(f"{name} must be positive semidefinite (smallest eigenvalue "
                         f"{smallest:.3g}, allowed range [0, inf))")
    return arr


def controller_inputs(state, window, num_envs: int) -> tuple[np.ndarray, np.ndarray]:
    """``act``'s state (N, 4) and window (N, preview + 1) as checked float64 arrays."""
    import torch

    x = np.asarray(torch.as_tensor(state).detach().cpu(), dtype=np.float64)
    w = np.asarray(torch.as_tensor(window).detach().cpu(), dtype=np.float64)
    if x.ndim != 2 or x.shape != (num_envs, 4):
        raise ValueError(f"state has shape {tuple(x.shape)}: expected ({num_envs}, 4)"
                         " (call reset(num_envs) first)")
    if w.ndim != 2 or w.shape[0] != num_envs or w.shape[1] < 1:
        raise ValueError(f"window has shape {tuple(w.shape)}: expected "
                         f"({num_envs}, preview + 1)")
    if not (np.isfinite(x).all() and np.isfinite(w).all()):
        raise ValueError("state or window contains NaN or infinite values")
    return x, w
