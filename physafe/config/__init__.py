"""Typed configuration of a training run (:mod:`.schema`) and its files (:mod:`.loading`)."""

from physafe.config.loading import (
    apply_overrides,
    builtin_config_names,
    builtin_config_path,
    config_to_yaml,
    load_config,
    read_config_file,
    read_preset,
    save_config,
    yaml_load,
)
from physafe.config.schema import (
    CONFIG_DIR,
    PRESET_DIR,
    PRESET_NAMES,
    AdaptiveConfig,
    ConfigError,
    LagrangianConfig,
    PPOConfig,
    SafetyConfig,
    SB3Config,
    ShieldConfig,
    TaskConfig,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    to_task_kwargs,
)

__all__ = ["AdaptiveConfig", "PRESET_DIR", "PRESET_NAMES", "read_preset", "ConfigError",
           "TaskConfig", "PPOConfig", "SafetyConfig", "LagrangianConfig",
           "ShieldConfig", "SB3Config", "TrainConfig", "config_from_dict", "config_to_dict",
           "to_task_kwargs", "CONFIG_DIR", "apply_overrides", "load_config", "save_config",
           "config_to_yaml", "read_config_file", "yaml_load", "builtin_config_path",
           "builtin_config_names"]
