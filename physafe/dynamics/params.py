"""Physical parameters of the Quanser Aero 2 in its 1-DoF pitch configuration.

Parameters are data: a mismatched "real" plant is the same model with other values
(see :func:`Aero2Params.replace`), never a second model.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field


def _p(value: float, unit: str, source: str):
    return field(default=value, metadata={"unit": unit, "source": source})


@dataclass(frozen=True)
class Aero2Params:
    """Nominal parameters from Quanser's hardware identification (SI units).

    Sources are in each field's metadata (``dataclasses.fields(Aero2Params)``).
    """

    Jp: float = _p(0.0232, "kg m^2", "Aero 2 user manual, Table 2 (CAD value 0.02319)")
    Dt: float = _p(0.168, "m", "Aero 2 user manual, Table 2 (thrust moment arm)")
    Kpp: float = _p(2.52e-4, "N/(rad/s)", "Quanser lab aero2_pitch_1dof_control (identified)")
    Dp: float = _p(1.04e-3, "N m s/rad", "Quanser lab aero2_pitch_1dof_control (identified)")
    Ksp: float = _p(0.0204, "N m/rad", "Quanser lab aero2_pitch_1dof_control (identified)")
    K: float = _p(19.0, "rad/s/V", "Quanser lab aero2_rotor_speed_control (identified)")
    tau: float = _p(0.165, "s", "Quanser lab aero2_rotor_speed_control (identified)")
    v_max: float = _p(24.0, "V", "Aero 2 user manual, Table 2 (maximum motor voltage)")
    theta_stop: float = _p(
        math.radians(70.0),
        "rad",
        "ASSUMPTION: no public source gives the mechanical pitch stop; 70 deg keeps the "
        "+/-40 deg task and its overshoots clear of it",
    )
    # Optional effects for deliberately mismatched plants; the nominal model is linear thrust.
    thrust_quadratic: bool = _p(
        False, "-", "Physics note: F = kf w|w| as a mismatch candidate (not nominal)"
    )
    kf: float = _p(8.4e-7, "N s^2/rad^2", "Physics note: matches Kpp at 300 rad/s")
    reverse_thrust_ratio: float = _p(
        1.0, "-", "Quanser notes reverse thrust is weaker than forward; 1.0 = symmetric"
    )
    # Plant effects a real rig shows and the nominal model leaves out (all neutral here, so
    # the nominal model takes exactly the code path it always took).
    K1_scale: float = _p(
        1.0, "-", "rotor 1 (back) gain = K * K1_scale; two real rotors are not identical"
    )
    tau1_scale: float = _p(1.0, "-", "rotor 1 (back) time constant = tau * tau1_scale")
    v_deadzone: float = _p(
        0.0, "V", "motor voltage dead zone: |V| <= v_deadzone drives nothing, beyond it "
        "V - sign(V) v_deadzone (static friction of the motors; 0 = none)"
    )
    Dc: float = _p(
        0.0, "N m", "Coulomb friction on the pitch axis, Dc tanh(q / coulomb_rate) "
        "(smoothed sign; 0 = none)"
    )
    coulomb_rate: float = _p(
        0.01, "rad/s", "smoothing rate of the Coulomb friction's sign (0.57 deg/s): keeps "
        "the RK4 free of chattering at q = 0 and the model differentiable"
    )

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                continue
            if not math.isfinite(value):
                raise ValueError(f"Aero2Params.{f.name} = {value!r}: must be finite")
        for name in ("Jp", "Dt", "Kpp", "K", "tau", "v_max", "theta_stop", "kf", "K1_scale",
                     "tau1_scale", "coulomb_rate"):
            if getattr(self, name) <= 0:
                raise ValueError(
                    f"Aero2Params.{name} = {getattr(self, name)!r}: must be > 0"
                )
        for name in ("Dp", "Ksp", "v_deadzone", "Dc"):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"Aero2Params.{name} = {getattr(self, name)!r}: must be >= 0"
                )
        if not 0.0 <= self.reverse_thrust_ratio <= 1.0:
            raise ValueError(
                f"Aero2Params.reverse_thrust_ratio = {self.reverse_thrust_ratio!r}: "
                "allowed range [0, 1]"
            )

    def replace(self, **changes) -> Aero2Params:
        """A copy with some fields changed; unknown names raise ``ValueError``."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(
                f"unknown Aero2Params field(s) {unknown}; allowed: {sorted(known)}"
            )
        return dataclasses.replace(self, **changes)

    @property
    def K1(self) -> float:
        """Rotor 1's gain, rad/s/V (K * K1_scale)."""
        return self.K * self.K1_scale

    @property
    def tau1(self) -> float:
        """Rotor 1's time constant, s (tau * tau1_scale)."""
        return self.tau * self.tau1_scale

    @property
    def omega_max(self) -> float:
        """Steady-state rotor speed at full voltage, rad/s (K * v_max = 456)."""
        return self.K * self.v_max

    @property
    def natural_frequency(self) -> float:
        """Small-angle undamped natural frequency sqrt(Ksp/Jp), rad/s."""
        return math.sqrt(self.Ksp / self.Jp)

    @property
    def damping_ratio(self) -> float:
        """Small-angle damping ratio Dp / (2 sqrt(Ksp Jp))."""
        return self.Dp / (2.0 * math.sqrt(self.Ksp * self.Jp))


def as_params(value: Aero2Params | dict | None) -> Aero2Params:
    """Accept ``None`` (nominal), a dict of overrides, or an :class:`Aero2Params`."""
    if value is None:
        return Aero2Params()
    if isinstance(value, Aero2Params):
        return value
    if isinstance(value, dict):
        return Aero2Params().replace(**value)
    raise TypeError(f"params must be Aero2Params, dict or None, got {type(value).__name__}")
