"""How wrong the shield's model and its state estimate may be: the set the shield certifies.

``ShieldUncertainty`` holds (a) ``state_radius``: half-widths (4,) SI of the box around the
measured state in which the true state lies (sensor noise times a factor, plus the pitch
encoder's quantisation), and (b) ``param_ranges``: an interval ``[lo, hi]`` per uncertain
:class:`~physafe.dynamics.Aero2Params` field (the identified estimate plus/minus a factor
times its standard error from ``fit.json``, or ranges the user gives). The plant is assumed
to be the model's equations with parameters somewhere in the box (the identification's own
assumption: every effect of the plant is a field of the model).

Model files. :func:`load_shield_model` reads a ``params.yaml`` (``physafe identify``'s
format: Aero2Params fields, plus an optional ``delay_steps``: the actuation delay in control
steps) and :func:`load_fit_uncertainty` a ``fit.json`` (``parameters``: name, estimate,
stderr; ``noise``: per-channel noise std). Both refuse unknown fields, non-finite or negative
values, standard errors that are not positive and a delay that is not a non-negative integer,
naming the field, the value and the allowed range. An effect the fit found absent
(``at_bound``: a dead zone, Coulomb friction or reverse-thrust loss below identify's
detection threshold) has no standard error; its interval is the one the fit places it in
(``absent_range``, e.g. a dead zone in [0, 1 mV]: :data:`physafe.identification.fit.ABSENT`).

The tube (:func:`tube_radii`) turns the set into per-step radii around the centre trajectory
(the measured state, the centre model); :mod:`physafe.shield.filter` says what it guarantees.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physafe.dynamics import Aero2Params, rk4_components
from physafe.identification.fit import ABSENT
from physafe.identification.params_io import check_delay

STATE_NAMES = ("theta", "theta_dot", "omega0", "omega1")
QUANTISATION_DEG = 0.125  # pitch encoder, 2880 counts/rev (physafe.identification.excite)
DEFAULT_SE_FACTOR = 3.0  # standard errors on each side of the estimate
DEFAULT_NOISE_FACTOR = 3.0  # noise std on each side of the measurement
RATE_PER_PITCH_NOISE = 5.0  # 1/s: the presets' rate noise per pitch noise
# parameters with a physical upper bound (Aero2Params' own ranges)
UPPER = {"reverse_thrust_ratio": 1.0}
NONNEGATIVE = ("Dp", "Ksp", "v_deadzone", "Dc")  # may be 0; every other real field is > 0


def _real(where: str, name: str, value, lo: float = -math.inf, lo_open: bool = False,
          hi: float = math.inf) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and \
        not isinstance(value, bool) and math.isfinite(float(value)) and \
        (float(value) > lo if lo_open else float(value) >= lo) and float(value) <= hi
    if not ok:
        rng = f"{'(' if lo_open else '['}{lo}, {hi}]"
        raise ValueError(f"{where}: {name} = {value!r}: allowed range {rng}")
    return float(value)


def load_shield_model(path: str | Path) -> tuple[Aero2Params, int]:
    """(params, delay_steps) of a ``params.yaml`` (a directory means its params.yaml).

    Fields: Aero2Params names (left-out fields nominal) and optionally ``delay_steps``; a
    top-level ``params:`` mapping is read the same way (with ``delay_steps`` beside it)."""
    import yaml

    from physafe.identification.params_io import params_from_mapping

    path = Path(path)
    if path.is_dir():
        path = path / "params.yaml"
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"shield model file {path} not found") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"shield model file {path}: invalid YAML ({exc})") from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ValueError(f"shield model file {path}: expected a mapping of Aero2Params "
                         f"fields, got {type(data).__name__}")
    data = dict(data)
    delay = check_delay(data.pop("delay_steps", 0), f"shield model file {path}: delay_steps")
    if isinstance(data.get("params"), dict):  # as before issue 20: the params mapping
        data = data["params"]
    return params_from_mapping(data, f"shield model file {path}"), delay


@dataclass(frozen=True)
class ShieldUncertainty:
    """The certified set around the model and the measurement (module docstring).

    state_radius: (4,) half-widths [theta rad, theta_dot rad/s, omega0 rad/s, omega1 rad/s];
    param_ranges: {Aero2Params field: (lo, hi)}, each containing the centre model's value.
    """

    state_radius: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    param_ranges: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        r = tuple(self.state_radius)
        if len(r) != 4:
            raise ValueError(f"state_radius = {self.state_radius!r}: need 4 values "
                             f"{STATE_NAMES}")
        r = tuple(_real("state_radius", n, v, 0.0) for n, v in zip(STATE_NAMES, r))
        object.__setattr__(self, "state_radius", r)
        known = {f.name: f for f in dataclasses.fields(Aero2Params)}
        ranges = {}
        for name, pair in dict(self.param_ranges).items():
            if name not in known or isinstance(known[name].default, bool):
                allowed = [n for n, f in known.items() if not isinstance(f.default, bool)]
                raise ValueError(f"param_ranges: unknown or non-numeric Aero2Params field "
                                 f"{name!r}; allowed: {allowed}")
            try:
                lo, hi = pair
            except (TypeError, ValueError):
                raise ValueError(f"param_ranges: {name} = {pair!r}: need (lo, hi)") from None
            lo = _real("param_ranges", f"{name} lo", lo, 0.0, lo_open=name not in NONNEGATIVE,
                       hi=UPPER.get(name, math.inf))
            hi = _real("param_ranges", f"{name} hi", hi, lo, hi=UPPER.get(name, math.inf))
            ranges[name] = (lo, hi)
        object.__setattr__(self, "param_ranges", ranges)

    def check_centre(self, params: Aero2Params) -> None:
        """Every range must contain the centre model's value."""
        for name, (lo, hi) in self.param_ranges.items():
            v = getattr(params, name)
            if not lo <= v <= hi:
                raise ValueError(f"param_ranges: {name} = ({lo}, {hi}) does not contain the "
                                 f"model's value {v}")

    @property
    def empty(self) -> bool:
        return not self.param_ranges and not any(self.state_radius)

    def to_dict(self) -> dict:
        return {"state_radius": list(self.state_radius),
                "param_ranges": {k: list(v) for k, v in self.param_ranges.items()}}


def state_radius_from_noise(noise_std, factor: float = DEFAULT_NOISE_FACTOR,
                            quantisation_deg: float = QUANTISATION_DEG) -> tuple:
    """``factor`` noise std per component, plus the encoder quantisation on theta, (4,) SI."""
    std = [float(s) for s in noise_std]
    if len(std) != 4:
        raise ValueError(f"noise_std = {noise_std!r}: need 4 values {STATE_NAMES}")
    for n, s in zip(STATE_NAMES, std):
        _real("noise_std", n, s, 0.0)
    factor = _real("noise_std", "factor", factor, 0.0)
    q = math.radians(_real("noise_std", "quantisation_deg", quantisation_deg, 0.0))
    return (factor * std[0] + q, factor * std[1], factor * std[2], factor * std[3])


def load_fit_uncertainty(path: str | Path, params: Aero2Params,
                         se_factor: float = DEFAULT_SE_FACTOR) -> tuple[dict, dict]:
    """(param_ranges, noise) from a ``fit.json``: estimate +/- se_factor * stderr, clipped to
    the parameter's allowed range; noise: the per-channel std it estimated (rad, rad/s)."""
    path = Path(path)
    where = f"fit file {path}"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{where} not found") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: invalid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("parameters"), list):
        raise ValueError(f"{where}: expected a mapping with a 'parameters' list (physafe "
                         "identify's fit.json)")
    se_factor = _real(where, "se_factor", se_factor, 0.0)
    known = {f.name for f in dataclasses.fields(Aero2Params)}
    ranges = {}
    for i, row in enumerate(data["parameters"]):
        if not isinstance(row, dict) or "name" not in row or "stderr" not in row:
            raise ValueError(f"{where}: parameters[{i}] = {row!r}: need name, estimate, "
                             "stderr")
        name = row["name"]
        if name not in known:
            raise ValueError(f"{where}: parameters[{i}].name = {name!r}: unknown Aero2Params "
                             f"field; allowed: {sorted(known)}")
        est = getattr(params, name)
        if "estimate" in row:
            e = _real(where, f"{name}.estimate", row["estimate"])
            if not math.isclose(e, est, rel_tol=1e-9, abs_tol=1e-15):
                raise ValueError(f"{where}: {name}.estimate = {e!r} is not the model's value "
                                 f"{est!r}: fit.json and params.yaml are from different fits")
        absent = _absent_range(where, name, row, est)
        if absent is not None:
            ranges[name] = absent
            continue
        se = _real(where, f"{name}.stderr", row["stderr"], 0.0, lo_open=True)
        lo_bound = 0.0 if name in NONNEGATIVE else 1e-12 * max(abs(est), 1e-300)
        lo = max(est - se_factor * se, lo_bound)
        hi = min(est + se_factor * se, UPPER.get(name, math.inf))
        ranges[name] = (min(lo, est), max(hi, est))
    noise = data.get("noise", {}) or {}
    if not isinstance(noise, dict):
        raise ValueError(f"{where}: noise = {noise!r}: expected a mapping channel -> std")
    clean = {}
    for k, v in noise.items():
        clean[k] = _real(where, f"noise.{k}", v, 0.0)
    return ranges, clean


def _absent_range(where: str, name: str, row: dict, est: float):
    """The interval of an effect the fit found absent, or None for a fitted one. fit.json
    marks it ``at_bound`` with its ``absent_range``; a file written before that field has a
    NaN standard error with the estimate at the neutral value, and gets ``ABSENT[name]``."""
    stderr = row.get("stderr")
    # est in ABSENT[name]: the estimate is one of the interval's ends (the neutral value
    # identify fixes an absent effect at: 0, or ratio 1)
    legacy = (name in ABSENT and isinstance(stderr, float) and math.isnan(stderr)
              and est in ABSENT[name])
    if not row.get("at_bound") and not legacy:
        return None
    if name not in ABSENT:
        raise ValueError(f"{where}: {name}.at_bound: only {sorted(ABSENT)} can be found "
                         "absent by identify")
    rng = row.get("absent_range", ABSENT[name])
    if not (isinstance(rng, (list, tuple)) and len(rng) == 2):
        raise ValueError(f"{where}: {name}.absent_range = {rng!r}: expected [lo, hi]")
    lo = _real(where, f"{name}.absent_range[0]", rng[0])
    hi = _real(where, f"{name}.absent_range[1]", rng[1])
    if not lo <= est <= hi:
        raise ValueError(f"{where}: {name}.absent_range = [{lo!r}, {hi!r}] does not hold the "
                         f"model's value {est!r}")
    return (lo, hi)


def noise_std_from_fit(noise: dict, dt: float) -> tuple[float, float, float, float]:
    """(4,) sensor noise std from fit.json's channels. A pitch rate that was not measured
    (identify's experiment records none) gets ``RATE_PER_PITCH_NOISE`` rad/s per rad of pitch
    noise: the ratio of the plant presets' sensors (0.2 deg and 1 deg/s at ``moderate``),
    a rate estimate filtered over ~0.2 s. (A raw difference of two samples, sqrt(2)
    std(theta) / dt, is ~3x noisier; pass ``noise_std`` for a rig's own estimator.)"""
    theta = noise.get("theta", 0.0)
    rate = noise.get("theta_dot", RATE_PER_PITCH_NOISE * theta)
    w = noise.get("omega", 0.0)
    return (theta, rate, noise.get("omega0", w), noise.get("omega1", w))


class RowParams:
    """Aero2Params with some fields replaced by (n,) arrays: one model per row.

    The model's equations (:func:`~physafe.dynamics.model.rk4_components`) take array
    parameters on their general path, as the identification does."""

    def __init__(self, base: Aero2Params, values: dict):
        self.__dict__.update({f.name: getattr(base, f.name)
                              for f in dataclasses.fields(base)})
        self.__dict__.update(values)


def perturbations(params: Aero2Params, unc: ShieldUncertainty):
    """The axis points of the box: list of (state offset (4,), param changes dict), the
    centre first, then each uncertain coordinate at its low and at its high end."""
    out = [(np.zeros(4), {})]
    for i, r in enumerate(unc.state_radius):
        if r > 0:
            for sign in (-1.0, 1.0):
                d = np.zeros(4)
                d[i] = sign * r
                out.append((d, {}))
    for name, (lo, hi) in unc.param_ranges.items():
        if (lo, hi) != (getattr(params, name),) * 2:
            out += [(np.zeros(4), {name: lo}), (np.zeros(4), {name: hi})]  # a pair, always
    return out


def tube(params: Aero2Params, unc: ShieldUncertainty, backup, starts: np.ndarray,
         commands: np.ndarray, steps: int, dt: float, substeps: int
         ) -> tuple[np.ndarray, np.ndarray]:
    """Per-step tube around the centre trajectory, first-order over the box.

    starts: (S, 4) representative states; commands: (S, m, 2) open-loop normalised actions
    of the first m steps (pending commands, then the proposal), after which the backup acts
    on each row's own state, for ``steps`` steps in all. Every axis point of the box
    (:func:`perturbations`) is simulated from every start with the model's own RK4; per start
    the deviations from its centre row are summed over the axes (the exact worst case over
    the box if the response were affine in the uncertainties), then the maximum over starts
    is taken. Returns (theta radius (steps,), per-component radius (steps, 4)) after steps
    1..steps.
    """
    pert = perturbations(params, unc)
    n_p, n_s = len(pert), starts.shape[0]
    x = np.repeat(np.asarray(starts, dtype=np.float64), n_p, axis=0)  # (S * P, 4)
    x = x + np.tile(np.stack([d for d, _ in pert]), (n_s, 1))
    values = {}
    for name in unc.param_ranges:
        col = np.array([ch.get(name, getattr(params, name)) for _, ch in pert])
        values[name] = np.tile(col, n_s)
    rows = RowParams(params, values) if values else params
    state = tuple(x[:, i].copy() for i in range(4))
    m = commands.shape[1]
    dev = np.zeros((steps, 4))
    v_max = params.v_max
    for s in range(steps):
        if s < m:
            a = np.repeat(commands[:, s, :], n_p, axis=0)
        else:
            a = np.clip(backup.k0 - np.stack(state, axis=-1) @ backup.K.T, -1.0, 1.0)
        state = rk4_components(state, (v_max * a[:, 0], v_max * a[:, 1]), rows, dt, substeps)
        xs = np.stack(state, axis=-1).reshape(n_s, n_p, 4)
        d = np.abs(xs[:, 1:, :] - xs[:, :1, :])  # (S, P - 1, 4): the axis points' deviation
        # per axis the larger of its two ends (pairs: consecutive), summed over the axes
        dev[s] = np.maximum(d[:, 0::2], d[:, 1::2]).sum(axis=1).max(axis=0) if n_p > 1 \
            else 0.0
    return dev[:, 0].copy(), dev


__all__ = ["ShieldUncertainty", "load_shield_model", "load_fit_uncertainty",
           "state_radius_from_noise", "noise_std_from_fit", "check_delay", "tube",
           "perturbations", "RowParams"]
