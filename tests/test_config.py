"""Typed run configuration: defaults, YAML, overrides and every kind of error."""

from __future__ import annotations

import dataclasses

import pytest

from physafe.config import (
    CONFIG_DIR,
    ConfigError,
    PPOConfig,
    SafetyConfig,
    TaskConfig,
    TrainConfig,
    apply_overrides,
    builtin_config_names,
    builtin_config_path,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
    to_task_kwargs,
    yaml_load,
)
from physafe.envs.task import Aero2Task, make_task


def _from(**sections) -> TrainConfig:
    return config_from_dict(sections)


# --------------------------------------------------------------------------- defaults


def test_defaults_validate_and_match_the_spec():
    cfg = TrainConfig()
    assert config_from_dict({}) == cfg
    assert cfg.name == "run" and cfg.seed == 0 and cfg.total_steps == 1_000_000
    assert cfg.env is None and cfg.device == "cpu" and cfg.torch_threads == 1
    assert cfg.task == TaskConfig() and cfg.task.theta_max_deg == 30.0
    assert cfg.task.target_max_deg == 40.0 and cfg.task.hold_seconds == (3.0, 8.0)
    assert cfg.ppo.num_envs == 64 and cfg.ppo.learning_rate == 3e-4
    assert cfg.ppo.hidden_sizes == (64, 64) and cfg.ppo.target_kl is None
    assert cfg.safety == SafetyConfig(lam=0.0, horizon=3)
    assert cfg.batch_size == 64 * 64 and cfg.minibatch_size == 64 * 64 // 4
    assert cfg.num_updates == 1_000_000 // 4096
    assert cfg.safety_theta_max_deg == 30.0 and cfg.safety_substeps == 5


def test_every_field_has_a_default():
    for cls in (TaskConfig, PPOConfig, SafetyConfig, TrainConfig):
        for f in dataclasses.fields(cls):
            assert (f.default is not dataclasses.MISSING
                    or f.default_factory is not dataclasses.MISSING), (cls, f.name)


def test_safety_resolution_of_none():
    cfg = _from(task={"theta_max_deg": 25}, safety={"theta_max_deg": None, "substeps": 10})
    assert cfg.safety_theta_max_deg == 25.0 and cfg.safety_substeps == 10
    cfg = _from(safety={"theta_max_deg": 28.0})
    assert cfg.safety_theta_max_deg == 28.0


def test_configs_are_frozen():
    cfg = TrainConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]
    assert dataclasses.replace(cfg, seed=3).seed == 3


# --------------------------------------------------------------------------- round trip


def test_round_trip_through_dict():
    cfg = _from(name="x", seed=7, env="Pendulum-v1",
                task={"params": {"Jp": 0.03, "thrust_quadratic": True}, "episode_seconds": 20},
                ppo={"hidden_sizes": [32, 16, 8], "target_kl": 0.02, "activation": "relu"},
                safety={"lam": 150, "horizon": 5, "theta_max_deg": 29.5})
    d = config_to_dict(cfg)
    assert d["ppo"]["hidden_sizes"] == [32, 16, 8]  # lists, not tuples
    assert d["task"]["hold_seconds"] == [3.0, 8.0]
    assert config_from_dict(d) == cfg
    assert config_from_dict(config_to_dict(TrainConfig())) == TrainConfig()


def test_round_trip_through_yaml(tmp_path):
    cfg = _from(name="yaml", ppo={"learning_rate": 1e-10, "hidden_sizes": [128]},
                task={"params": {"Ksp": 0.0}}, safety={"lam": 1000})
    path = save_config(cfg, tmp_path / "sub" / "config.yaml")
    assert path.is_file()
    assert load_config(path) == cfg
    assert not [p for p in path.parent.iterdir() if p.name != "config.yaml"]


def test_types_are_normalised():
    cfg = _from(total_steps=1e6, task={"hold_seconds": [2, 5], "theta_max_deg": 30},
                safety={"lam": 150})
    assert cfg.total_steps == 1_000_000 and type(cfg.total_steps) is int
    assert cfg.task.hold_seconds == (2.0, 5.0) and type(cfg.task.hold_seconds[0]) is float
    assert type(cfg.safety.lam) is float and type(cfg.task.theta_max_deg) is float


# --------------------------------------------------------------------------- files + overrides


def test_yaml_file_then_overrides_precedence(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("name: mine\nppo:\n  num_envs: 8\n  learning_rate: 1e-3\n"
                    "safety:\n  lam: 150\n")
    cfg = load_config(path)
    assert cfg.name == "mine" and cfg.ppo.num_envs == 8 and cfg.ppo.learning_rate == 1e-3
    assert cfg.ppo.num_steps == 64  # untouched keys keep their defaults
    assert cfg.safety.lam == 150.0 and cfg.safety.horizon == 3

    cfg = load_config(path, ["ppo.learning_rate=5e-4", "safety.horizon=4", "seed=3"])
    assert cfg.ppo.learning_rate == 5e-4 and cfg.ppo.num_envs == 8  # override > file
    assert cfg.safety.horizon == 4 and cfg.safety.lam == 150.0 and cfg.seed == 3
    assert load_config(None, ["ppo.num_envs=2"]).ppo.num_envs == 2  # override > defaults


def test_overrides_parse_yaml_values():
    d = apply_overrides({}, ["ppo.learning_rate=1e-3", "ppo.anneal_lr=false",
                             "ppo.target_kl=null", "ppo.hidden_sizes=[64, 64]",
                             "task.params.Jp=0.025", "env=CartPole-v1", "name=a=b"])
    assert d == {"ppo": {"learning_rate": 1e-3, "anneal_lr": False, "target_kl": None,
                         "hidden_sizes": [64, 64]},
                 "task": {"params": {"Jp": 0.025}}, "env": "CartPole-v1", "name": "a=b"}
    cfg = config_from_dict(d)
    assert cfg.ppo.hidden_sizes == (64, 64) and cfg.task.params == {"Jp": 0.025}


def test_apply_overrides_does_not_mutate_and_merges_mappings():
    base = {"ppo": {"num_envs": 8, "num_steps": 16}}
    out = apply_overrides(base, ["ppo={num_envs: 4}"])
    assert out == {"ppo": {"num_envs": 4, "num_steps": 16}}
    assert base == {"ppo": {"num_envs": 8, "num_steps": 16}}


@pytest.mark.parametrize("item", ["ppo.learning_rate", "", "=3", "ppo..x=1"])
def test_malformed_override_is_named(item):
    with pytest.raises(ConfigError, match="override"):
        apply_overrides({}, [item])


def test_override_into_a_scalar_is_refused():
    with pytest.raises(ConfigError, match="'seed' is not a section"):
        apply_overrides({"seed": 1}, ["seed.x=2"])


def test_yaml_floats_without_a_dot():
    assert yaml_load("[1e-3, 2e6, -1E+2, 0.5, .5, 3]") == [1e-3, 2e6, -100.0, 0.5, 0.5, 3]
    assert type(yaml_load("3")) is int


def test_missing_file_and_non_mapping_yaml(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match="nope.yaml.*not found"):
        load_config(missing)
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="list.yaml.*mapping"):
        load_config(listy)
    broken = tmp_path / "broken.yaml"
    broken.write_text("ppo: [1, 2\n")
    with pytest.raises(ConfigError, match="broken.yaml.*invalid YAML"):
        load_config(broken)
    dup = tmp_path / "dup.yaml"
    dup.write_text("seed: 1\nseed: 2\n")
    with pytest.raises(ConfigError, match="duplicate key 'seed'"):
        load_config(dup)
    empty = tmp_path / "empty.yaml"
    empty.write_text("# nothing\n")
    assert load_config(empty) == TrainConfig()


def test_errors_name_their_source(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("safety:\n  lam: -1\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: safety\.lam"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"--set safety\.lam=-2: safety\.lam = -2"):
        load_config(None, ["safety.lam=-2"])
    # an override can repair a file's value; the file is then not blamed
    assert load_config(path, ["safety.lam=1"]).safety.lam == 1.0


# --------------------------------------------------------------------------- errors


def test_unknown_key_with_suggestion():
    with pytest.raises(ConfigError, match=r"'ppo\.lerning_rate'.*did you mean "
                                          r"'ppo\.learning_rate'.*allowed keys.*num_envs"):
        _from(ppo={"lerning_rate": 1e-3})
    with pytest.raises(ConfigError, match=r"'saftey'.*did you mean 'safety'"):
        config_from_dict({"saftey": {"lam": 1}})
    with pytest.raises(ConfigError, match=r"'xyzzy'; allowed keys: name, seed"):
        config_from_dict({"xyzzy": 1})
    with pytest.raises(ConfigError, match=r"'ppo.lerning_rate'"):
        load_config(None, ["ppo.lerning_rate=1e-3"])


@pytest.mark.parametrize("sections, pattern", [
    ({"ppo": {"num_envs": "8"}}, r"ppo\.num_envs = '8': expected an integer, got str"),
    ({"ppo": {"num_envs": True}}, r"ppo\.num_envs = True: expected an integer, got bool"),
    ({"ppo": {"num_envs": 2.5}}, r"ppo\.num_envs = 2\.5: expected an integer"),
    ({"ppo": {"learning_rate": "fast"}}, r"ppo\.learning_rate = 'fast': expected a number"),
    ({"ppo": {"learning_rate": True}}, r"ppo\.learning_rate = True: expected a number"),
    ({"ppo": {"learning_rate": float("nan")}}, r"ppo\.learning_rate = nan: must be finite"),
    ({"ppo": {"anneal_lr": 1}}, r"ppo\.anneal_lr = 1: expected bool"),
    ({"ppo": {"gamma": None}}, r"ppo\.gamma = None: expected float"),
    ({"ppo": {"hidden_sizes": 64}}, r"ppo\.hidden_sizes = 64: expected a list"),
    ({"ppo": {"hidden_sizes": [64, "x"]}}, r"ppo\.hidden_sizes\[1\] = 'x'"),
    ({"task": {"hold_seconds": [1.0]}}, r"task\.hold_seconds = \[1\.0\]: expected a list of 2"),
    ({"task": {"reference": 3}}, r"task\.reference = 3: expected str"),
    ({"task": {"params": [1]}}, r"task\.params = \[1\]: expected a mapping"),
    ({"task": {"params": {"Jp": "big"}}}, r"task\.params\.Jp = 'big': expected a number"),
    ({"task": {"params": {"thrust_quadratic": 1}}},
     r"task\.params\.thrust_quadratic = 1: expected bool"),
    ({"ppo": 3}, r"ppo: expected a mapping, got int"),
    ({"name": None}, r"name = None: expected str"),
])
def test_wrong_types(sections, pattern):
    with pytest.raises(ConfigError, match=pattern):
        config_from_dict(sections)


def test_config_from_dict_needs_a_mapping():
    with pytest.raises(ConfigError, match="config: expected a mapping"):
        config_from_dict([1, 2])  # type: ignore[arg-type]


@pytest.mark.parametrize("sections, pattern", [
    ({"safety": {"lam": -1}}, r"safety\.lam = -1\.0: allowed range \[0, inf\)"),
    ({"safety": {"horizon": 0}}, r"safety\.horizon = 0: allowed range \[1, inf\)"),
    ({"safety": {"theta_max_deg": 0}}, r"safety\.theta_max_deg = 0\.0: allowed range \(0, inf\)"),
    ({"safety": {"theta_max_deg": -5}}, r"safety\.theta_max_deg = -5\.0: allowed range \(0, "),
    ({"safety": {"substeps": 0}}, r"safety\.substeps = 0: allowed range \[1, inf\)"),
    ({"task": {"theta_max_deg": 0}}, r"task\.theta_max_deg = 0\.0: allowed range \(0, inf\)"),
    ({"task": {"theta_max_deg": 80}}, r"task\.theta_max_deg = 80\.0: allowed range \(0\.0, 70"),
    ({"ppo": {"learning_rate": -1e-3}}, r"ppo\.learning_rate = -0\.001: allowed range \(0, inf\)"),
    ({"ppo": {"learning_rate": 0}}, r"ppo\.learning_rate = 0\.0: allowed range \(0, inf\)"),
    ({"ppo": {"gamma": 1.5}}, r"ppo\.gamma = 1\.5: allowed range \[0, 1\]"),
    ({"ppo": {"target_kl": 0}}, r"ppo\.target_kl = 0\.0: allowed range \(0, inf\)"),
    ({"ppo": {"hidden_sizes": []}}, r"ppo\.hidden_sizes = \[\]: needs at least 1 item"),
    ({"ppo": {"hidden_sizes": [64, 0]}},
     r"ppo\.hidden_sizes = \[64, 0\]: each item: allowed range \[1, inf\)"),
    ({"task": {"preview": -1}}, r"task\.preview = -1: allowed range \[0, inf\)"),
    ({"task": {"effort_weight": -0.1}}, r"task\.effort_weight = -0\.1: allowed range \[0, inf"),
    ({"seed": -1}, r"seed = -1: allowed range \[0, inf\)"),
    ({"total_steps": 0}, r"total_steps = 0: allowed range \[1, inf\)"),
    ({"name": ""}, r"name = '': needs at least 1 character"),
    ({"ppo": {"num_envs": 2, "num_steps": 2, "num_minibatches": 5}},
     r"ppo\.num_minibatches = 5: exceeds the batch .* = 4; allowed range \[1, 4\]"),
])
def test_out_of_range(sections, pattern):
    with pytest.raises(ConfigError, match=pattern):
        config_from_dict(sections)


@pytest.mark.parametrize("sections, pattern", [
    ({"ppo": {"activation": "gelu"}}, r"ppo\.activation = 'gelu': allowed choices 'tanh', "
                                      r"'relu'"),
    ({"task": {"reference": "sine"}}, r"task\.reference = 'sine': allowed choices 'steps', "
                                      r"'scurve', 'profile'"),
    ({"task": {"initial_state": "up"}}, r"task\.initial_state = 'up': allowed choices 'rest'"),
    ({"safety": {"action_mode": "max"}}, r"safety\.action_mode = 'max': allowed choices "
                                         r"'sample', 'mean'"),
])
def test_bad_choice(sections, pattern):
    with pytest.raises(ConfigError, match=pattern):
        config_from_dict(sections)


def test_bad_params():
    with pytest.raises(ConfigError, match=r"task\.params: unknown Aero2Params field\(s\) "
                                          r"\['Jpp'\] \(did you mean 'Jp'\?\); allowed: Jp, "):
        _from(task={"params": {"Jpp": 0.02}})
    with pytest.raises(ConfigError, match=r"task\.params: Aero2Params\.Jp = -1\.0: must be > 0"):
        _from(task={"params": {"Jp": -1}})
    with pytest.raises(ConfigError, match=r"reverse_thrust_ratio = 2\.0: allowed range \[0, 1\]"):
        _from(task={"params": {"reverse_thrust_ratio": 2}})


def test_task_cross_checks_come_from_the_task():
    with pytest.raises(ConfigError, match=r"task\.hold_seconds"):
        _from(task={"hold_seconds": [8.0, 3.0]})
    # the end stop moves with the parameters
    task = _from(task={"theta_max_deg": 75, "params": {"theta_stop": 1.4}}).task
    assert task.theta_max_deg == 75.0 and task.params["theta_stop"] == 1.4
    # ... and with the default end stop (~70 deg) the same limit is refused
    with pytest.raises(ConfigError, match=r"theta_max"):
        _from(task={"theta_max_deg": 75})


def test_direct_construction_validates_too():
    with pytest.raises(ConfigError, match=r"safety\.horizon = 0"):
        SafetyConfig(horizon=0)
    with pytest.raises(ConfigError, match=r"ppo\.learning_rate = -1\.0"):
        TrainConfig(ppo=PPOConfig(learning_rate=-1))
    with pytest.raises(ConfigError, match=r"safety\.lam = -1"):
        TrainConfig(safety={"lam": -1})  # type: ignore[arg-type]
    assert PPOConfig(hidden_sizes=[32]).hidden_sizes == (32,)  # type: ignore[arg-type]


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


# --------------------------------------------------------------------------- built-ins, task


@pytest.mark.parametrize("name, lam", [("naive", 0.0), ("balanced", 150.0),
                                       ("overpenalised", 1000.0)])
def test_builtin_configs(name, lam):
    path = builtin_config_path(name)
    assert path == builtin_config_path(f"{name}.yaml") and path.parent == CONFIG_DIR
    cfg = load_config(path)
    assert cfg.name == name and cfg.safety.lam == lam and cfg.safety.horizon == 3
    assert cfg.task.theta_max_deg == 30.0 and cfg.task.target_max_deg == 40.0
    text = path.read_text()
    assert text.startswith("#") and "lambda" in text
    # only the name, the PPO preset, the compile switch and the safety block are set
    assert set(yaml_load(text)) <= {"name", "preset", "compile", "safety"}
    # the three differ only in name and lambda; their PPO settings are the sb3 preset's
    # (issue 22; tests/test_presets.py checks them against SB3's own defaults)
    assert cfg.preset == "sb3" and cfg.ppo == load_config(None, ["preset=sb3"]).ppo
    assert dataclasses.replace(cfg, name="run", compile=False, preset=None, ppo=PPOConfig(),
                               safety=SafetyConfig(lam=0.0)) == TrainConfig()


def test_builtin_config_names_and_unknown_name():
    assert builtin_config_names() == ["adaptive", "balanced", "balanced_braking",
                                      "balanced_h10", "balanced_h6", "fast", "naive",
                                      "overpenalised", "ppo_lagrangian", "reward_shaping"]
    with pytest.raises(ConfigError, match="no built-in config 'nave'; available: adaptive, "
                                          "balanced, balanced_braking, balanced_h10, "
                                          "balanced_h6, fast, naive, overpenalised, "
                                          "ppo_lagrangian, reward_shaping"):
        builtin_config_path("nave")


def test_fast_config_changes_only_the_ppo_schedule():
    fast, naive = load_config(builtin_config_path("fast")), load_config(
        builtin_config_path("naive"))
    assert fast.batch_size == 128 * 16 and fast.minibatch_size == 1024
    assert not fast.compile and fast.safety == naive.safety and fast.task == naive.task
    assert fast.ppo.normalize_obs and fast.ppo.learning_rate == 1e-3
    assert load_config(builtin_config_path("fast"), ["safety.lam=150"]).safety.lam == 150


def test_safety_subsample_size_is_validated():
    assert load_config(None, ["safety.batch_size=256"]).safety.batch_size == 256
    with pytest.raises(ConfigError, match=r"safety\.batch_size = 0"):
        load_config(None, ["safety.batch_size=0"])


@pytest.mark.parametrize("name, horizon", [("balanced_h6", 6), ("balanced_h10", 10)])
def test_extension_config_differs_from_balanced_only_in_horizon(name, horizon):
    base, ext = load_config(builtin_config_path("balanced")), load_config(
        builtin_config_path(name))
    assert ext.safety.horizon == horizon and ext.safety.lam == base.safety.lam == 150.0
    assert dataclasses.replace(ext, name=base.name, safety=base.safety) == base


def test_to_task_kwargs_constructs_the_task():
    task = make_task(**to_task_kwargs(TaskConfig()))
    assert isinstance(task, Aero2Task) and task == Aero2Task()
    cfg = TaskConfig(theta_max_deg=25, preview=3, reference="scurve", episode_seconds=10,
                     initial_state="random", params={"Jp": 0.03})
    task = make_task(**to_task_kwargs(cfg))
    assert task.theta_max_deg == 25.0 and task.preview == 3 and task.reference == "scurve"
    assert task.obs_dim == 8 and task.episode_steps == 100 and task.params.Jp == 0.03
    kwargs = to_task_kwargs(cfg)
    kwargs["params"]["Jp"] = 1.0  # a copy: the config is unchanged
    assert cfg.params == {"Jp": 0.03}
