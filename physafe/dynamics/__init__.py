"""Aero 2 physics: parameters, f(x, u), RK4. Nothing about RL lives here."""

from physafe.dynamics.model import CONTROL_DT, SUBSTEPS, f, rk4_components, rk4_step
from physafe.dynamics.params import Aero2Params, as_params

__all__ = ["Aero2Params", "as_params", "f", "rk4_step", "rk4_components", "CONTROL_DT",
           "SUBSTEPS"]
