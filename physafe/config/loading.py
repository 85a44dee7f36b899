"""Configuration files: YAML parsing, ``--set`` overrides, loading, saving, built-in configs.

Precedence: defaults < YAML file (may set only some keys) < ``--set key=value`` items. The
typed sections and their validation live in :mod:`physafe.config.schema`.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from physafe.config.schema import (
    CONFIG_DIR,
    PRESET_DIR,
    PRESET_NAMES,
    ConfigError,
    TrainConfig,
    config_from_dict,
    config_to_dict,
)
from physafe.io import atomic_write_text


class _Loader(yaml.SafeLoader):
    """SafeLoader with YAML 1.2 floats (``1e-3``, ``2e6``) and duplicate keys refused."""


_FLOAT_TAG = "tag:yaml.org,2002:float"
_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag != _FLOAT_TAG]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    _FLOAT_TAG,
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


def _construct_mapping(loader: _Loader, node: yaml.MappingNode, deep: bool = False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def yaml_load(text: str) -> Any:
    """Parse YAML as config files are parsed (safe; ``1e-3`` is a float)."""
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader


def _deep_merge(base: dict[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in update.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def apply_overrides(d: Mapping[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """A copy of ``d`` with ``key=value`` items applied (command-line ``--set``).

    Keys are dotted (``ppo.learning_rate``); values are YAML (``1e-3``, ``true``, ``null``,
    ``[64, 64]``); a mapping value is merged into a mapping. Unknown keys are left for
    validation to report; an item without ``=`` raises :class:`ConfigError`.
    """
    if isinstance(overrides, str):
        overrides = [overrides]
    out = copy.deepcopy(dict(d))
    for item in overrides:
        key, sep, text = str(item).partition("=")
        key = key.strip()
        parts = key.split(".")
        if not sep or not key or any(not p for p in parts):
            raise ConfigError(f"override {item!r}: expected key=value with a dotted key, "
                              "e.g. ppo.learning_rate=1e-3")
        try:
            value = yaml_load(text) if text.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: value is not valid YAML ({exc})") from None
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"override {item!r}: '{'.'.join(parts[:i + 1])}' is not a "
                                  "section")
            node = child
        leaf = parts[-1]
        if isinstance(value, Mapping) and isinstance(node.get(leaf), dict):
            node[leaf] = _deep_merge(node[leaf], value)
        else:
            node[leaf] = value
    return out


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The mapping in a YAML config file (not validated); an empty file is ``{}``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc})") from None
    try:
        data = yaml_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML ({exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must be a mapping of keys, got "
                          f"{type(data).__name__}")
    return data


def read_preset(name: Any) -> dict[str, Any]:
    """The partial config of a named preset (:data:`PRESET_NAMES`)."""
    if name not in PRESET_NAMES:
        raise ConfigError(f"preset = {name!r}: allowed choices "
                          f"{', '.join(repr(n) for n in PRESET_NAMES)}")
    return read_config_file(PRESET_DIR / f"{name}.yaml")


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> TrainConfig:
    """Defaults, the preset the file or ``overrides`` name (``preset``), the YAML file at
    ``path`` (if any), then ``overrides``, each deep-merged over the one before.

    Raises :class:`ConfigError`; an error in the file is prefixed with its path.
    """
    base = config_to_dict(TrainConfig())
    file_data = {} if path is None else read_config_file(path)
    overrides = list(overrides) if not isinstance(overrides, str) else [overrides]
    preset = apply_overrides(_deep_merge(base, file_data), overrides).get("preset")
    if preset is not None:
        base = _deep_merge(base, read_preset(preset))
    from_file = _deep_merge(base, file_data)
    merged = apply_overrides(from_file, overrides)
    try:
        return config_from_dict(merged)
    except ConfigError as exc:
        if path is not None:
            try:
                config_from_dict(from_file)
            except ConfigError as file_exc:
                raise ConfigError(f"{path}: {file_exc}") from None
        if overrides:
            raise ConfigError(f"--set {' '.join(overrides)}: {exc}") from None
        raise


def config_to_yaml(cfg: TrainConfig) -> str:
    """The full config as YAML text (loads back to an equal config)."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None)


def save_config(cfg: TrainConfig, path: str | Path) -> Path:
    """Write the full config as YAML, atomically; returns the path."""
    return atomic_write_text(path, config_to_yaml(cfg))


def builtin_config_names() -> list[str]:
    """Names of the configurations shipped in :data:`CONFIG_DIR`."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def builtin_config_path(name: str) -> Path:
    """Path of a shipped configuration (``"balanced"`` or ``"balanced.yaml"``)."""
    stem = name[:-5] if name.endswith(".yaml") else name
    path = CONFIG_DIR / f"{stem}.yaml"
    if "/" in stem or "\\" in stem or not path.is_file():
        raise ConfigError(f"no built-in config {name!r}; available: "
                          f"{', '.join(builtin_config_names())}")
    return path




__all__ = ["apply_overrides", "read_preset", "load_config", "save_config", "config_to_yaml",
           "read_config_file", "yaml_load", "builtin_config_path", "builtin_config_names"]
