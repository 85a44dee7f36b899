"""``params.yaml``: a model's parameters as a file, the one way to choose a model.

Format: a YAML mapping of :class:`~physafe.dynamics.Aero2Params` field names to values
(SI units, as in ``physafe/dynamics/params.py``); fields left out take their nominal value.
``delay_steps`` (optional, an integer in [0, 10]): the actuation delay identify found, in
control steps; validated here, used by the shield
(:func:`physafe.shield.uncertainty.load_shield_model`).
``physafe identify`` writes every field; ``safety.model_params``, ``physafe evaluate mpc
--model-params`` and the shield read it with :func:`load_params_yaml`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import yaml

from physafe.dynamics import Aero2Params
from physafe.io import atomic_write_text

MAX_DELAY = 10  # control steps (the plants' own limit)


def check_delay(value, where: str = "delay_steps") -> int:
    """A delay in control steps: an integer in [0, MAX_DELAY] (else ValueError)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
            or not 0 <= int(value) <= MAX_DELAY:
        raise ValueError(f"{where} = {value!r}: must be an integer in [0, {MAX_DELAY}] "
                         "(control steps)")
    return int(value)


def params_from_mapping(data, where: str = "params") -> Aero2Params:
    """Nominal parameters with the mapping's fields replaced; errors name ``where``."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping of Aero2Params fields, got "
                         f"{type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(Aero2Params)}
    if "delay_steps" in data:  # the actuation delay (identify --delays): not a parameter
        data = dict(data)
        check_delay(data.pop("delay_steps"), f"{where}: delay_steps")
    unknown = sorted(str(k) for k in data if k not in fields)
    if unknown:
        raise ValueError(f"{where}: unknown Aero2Params field(s) {unknown}; allowed: "
                         f"{', '.join(fields)}")
    values = {}
    for name, value in data.items():
        flag = isinstance(fields[name].default, bool)
        if flag and not isinstance(value, bool):
            raise ValueError(f"{where}: {name} = {value!r}: expected true or false")
        if not flag and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(f"{where}: {name} = {value!r}: expected a number")
        values[name] = value if flag else float(value)
    try:
        return Aero2Params().replace(**values)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def load_params_yaml(path: str | Path) -> Aero2Params:
    """The :class:`Aero2Params` of a ``params.yaml`` (a directory means its params.yaml)."""
    path = Path(path)
    if path.is_dir():
        path = path / "params.yaml"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: model parameter file not found") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: invalid YAML ({exc})") from None
    return params_from_mapping(data if data is not None else {}, str(path))


def load_delay_steps(path: str | Path) -> int:
    """The actuation delay (control steps) a ``params.yaml`` records; 0 if it has none."""
    path = Path(path)
    if path.is_dir():
        path = path / "params.yaml"
    load_params_yaml(path)  # the same checks (and errors) as for the parameters
    data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    return check_delay(data.get("delay_steps", 0), f"{path}: delay_steps")


def save_params_yaml(params: Aero2Params, path: str | Path, header: str = "",
                     delay_steps: int | None = None) -> Path:
    """Write every field of ``params`` (atomically), with an optional comment header and,
    if given, the actuation delay ``delay_steps`` (control steps; read by the shield)."""
    values = {k: (v if isinstance(v, bool) else float(v))
              for k, v in dataclasses.asdict(params).items()}
    if delay_steps is not None:
        values["delay_steps"] = int(delay_steps)
    body = yaml.safe_dump(values, sort_keys=False)
    lines = "".join(f"# {line}\n" for line in header.splitlines())
    return atomic_write_text(path, lines + body)


__all__ = ["load_params_yaml", "load_delay_steps", "save_params_yaml", "params_from_mapping"]
