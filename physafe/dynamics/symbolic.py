"""The model's array namespace for CasADi symbols (SX/MX), so the one integrator
(:func:`physafe.dynamics.model.rk4_components`) can be traced into a CasADi expression.

Used by the MPC (:mod:`physafe.controllers.mpc`) and the shield's compiled certificate
(:mod:`physafe.shield.kernel`). CasADi is optional (extra "control"): :data:`casadi` is None
without it and :func:`casadi_ops` raises an ImportError that says how to install it.
"""

from __future__ import annotations

from physafe.dynamics.model import Ops

try:  # CasADi is an optional dependency (extra "control")
    import casadi
except ImportError:  # pragma: no cover - exercised only without casadi
    casadi = None


def require_casadi(what: str = "this feature") -> None:
    if casadi is None:
        raise ImportError(f"{what} needs CasADi: pip install 'physafe[control]' "
                          "(or pip install casadi)")


def casadi_ops() -> Ops:
    """The model's array namespace for CasADi SX/MX expressions."""
    require_casadi("casadi_ops")
    return Ops(
        sin=casadi.sin,
        clip=lambda x, lo, hi: casadi.fmin(casadi.fmax(x, lo), hi),
        where=casadi.if_else,
        abs_=casadi.fabs,
        stack=lambda xs: casadi.vertcat(*xs),
        logical_and=casadi.logic_and,
        logical_or=casadi.logic_or,
        tanh=casadi.tanh,
    )


__all__ = ["casadi", "casadi_ops", "require_casadi"]
