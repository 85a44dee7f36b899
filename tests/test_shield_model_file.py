"""shield.model_file: training rollouts shielded by an identified model and its uncertainty."""

from __future__ import annotations

import json

import pytest

from physafe.config import ConfigError, builtin_config_path, load_config
from physafe.dynamics import Aero2Params
from physafe.identification.fit import FitResult
from physafe.identification.params_io import save_params_yaml
from physafe.identification.run import _summary
from physafe.training import build_env, build_shield

MODEL = Aero2Params(Kpp=2.3e-4, v_deadzone=0.2, reverse_thrust_ratio=0.9)
STDERR = {"Kpp": 2e-6, "v_deadzone": 0.005, "reverse_thrust_ratio": 0.01}


def _identified(tmp_path, delay=0):
    save_params_yaml(MODEL, tmp_path / "params.yaml", "test", delay)
    fit = FitResult(params=MODEL, start=Aero2Params(), fitted=tuple(STDERR),
                    estimate={k: getattr(MODEL, k) for k in STDERR}, stderr=dict(STDERR),
                    noise={"theta": 0.003}, condition_number=1.0, warnings=[], iterations=1,
                    windows=1)
    (tmp_path / "fit.json").write_text(json.dumps(_summary(fit, None)))
    return tmp_path / "params.yaml"


def _cfg(*items):
    return load_config(builtin_config_path("fast"), ["shield.enabled=true", *items])


def test_model_file_gives_the_identified_set(tmp_path):
    cfg = _cfg(f"shield.model_file={_identified(tmp_path)}", "shield.margin_deg=0.2")
    sh = build_shield(cfg, build_env(cfg))
    assert sh.params == MODEL and sh.margin_deg == 0.2 and sh.delay_steps == 0
    ranges = sh.uncertainty.param_ranges
    assert ranges["Kpp"] == pytest.approx((2.3e-4 - 6e-6, 2.3e-4 + 6e-6))  # 3 s.e.
    assert sh.uncertainty.state_radius[0] > 0  # the fit's pitch noise (and the encoder)


def test_model_file_refusals_name_the_field(tmp_path):
    cfg = _cfg(f"shield.model_file={tmp_path / 'missing.yaml'}")
    with pytest.raises(ConfigError, match="shield.model_file = .*missing.yaml.*not found"):
        build_shield(cfg, build_env(cfg))
    path = _identified(tmp_path)
    cfg = _cfg(f"shield.model_file={path}", "shield.model_params.Kpp=3e-4")
    with pytest.raises(ConfigError, match="either overrides of the nominal model or "
                                          "shield.model_file"):
        build_shield(cfg, build_env(cfg))
    delayed = tmp_path / "delayed"
    delayed.mkdir()
    cfg = _cfg(f"shield.model_file={_identified(delayed, delay=1)}")
    with pytest.raises(ConfigError, match="delay_steps = 1.*delay-free"):
        build_shield(cfg, build_env(cfg))
