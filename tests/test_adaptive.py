"""The adaptive safety weight (physafe.safety.adaptive): its update by hand-worked values,
its refusals by field name, its wiring into the trainer and its bit-exact resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from physafe.config import ConfigError, builtin_config_path, load_config
from physafe.io import read_csv_rows
from physafe.safety import AdaptiveSafetyWeight
from physafe.training import train

# small and fast (as tests/test_train.py): 512 samples and 4 minibatch steps per update,
# 2 s episodes; eager
SMALL = ["ppo.num_envs=16", "ppo.num_steps=32", "ppo.num_minibatches=2",
         "ppo.update_epochs=2", "task.episode_seconds=2.0", "safety.lam=150",
         "adaptive.enabled=true"]


def test_update_by_hand_worked_values():
    # lam <- clip(lam + lr * (p - target), lam_min, lam_max), written out by hand with
    # binary-exact numbers: target 0.25, lr 100, bounds [20, 300], from 150
    w = AdaptiveSafetyWeight(target_rate=0.25, lr=100.0, init=150.0, lam_min=20.0,
                             lam_max=300.0)
    assert w.update(0.5) == 175.0    # 150 + 100 * (0.5 - 0.25)
    assert w.update(0.25) == 175.0   # on target: unchanged
    assert w.update(0.0) == 150.0    # 175 - 25
    assert w.update(1.0) == 225.0    # 150 + 75
    assert w.update(1.0) == 300.0    # 300 = min(300, 225 + 75)
    assert w.update(1.0) == 300.0    # held at the upper bound
    for _ in range(10):
        w.update(0.0)                # -25 per update ...
    assert w.value == 50.0
    assert w.update(0.0) == 25.0
    assert w.update(0.0) == 20.0     # ... projected onto the lower bound
    assert w.update(float("nan")) == 20.0  # nothing measured: unchanged


def test_state_round_trip():
    a = AdaptiveSafetyWeight(0.01, 1000.0, 150.0)
    a.update(0.0375)
    b = AdaptiveSafetyWeight(0.01, 1000.0, 3.0)
    b.load_state_dict(a.state_dict())
    assert b.value == a.value and b.update(0.02) == a.update(0.02)


@pytest.mark.parametrize("kwargs, field", [
    ({"lr": -1.0}, "lr"), ({"target_rate": 1.5}, "target_rate"),
    ({"target_rate": -0.1}, "target_rate"), ({"lam_min": -1.0}, "lam_min"),
    ({"lam_max": 5.0, "lam_min": 10.0, "init": 10.0}, "lam_max"),
    ({"init": 2000.0}, "init"), ({"lr": float("inf")}, "lr")])
def test_object_refuses_bad_values_by_name(kwargs, field):
    args = {"target_rate": 0.01, "lr": 1000.0, "init": 150.0, **kwargs}
    with pytest.raises(ValueError, match=rf"^{field} = "):
        AdaptiveSafetyWeight(**args)
    with pytest.raises(ValueError, match="predicted_rate"):
        AdaptiveSafetyWeight(0.01, 1.0, 1.0).update(1.5)


@pytest.mark.parametrize("item, key", [
    ("adaptive.lr=-1", "adaptive.lr"), ("adaptive.target_rate=1.5", "adaptive.target_rate"),
    ("adaptive.target_rate=-0.5", "adaptive.target_rate"),
    ("adaptive.lam_min=-2", "adaptive.lam_min"),
    ("adaptive.lam_max=-1", "adaptive.lam_max"),
    ("adaptive.init=5000", "adaptive.init"), ("safety.lam=5000", "safety.lam"),
    ("trainer=sb3", "adaptive.enabled")])
def test_config_refuses_bad_values_by_key(item, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(builtin_config_path("adaptive"), [item])


def test_shipped_config():
    cfg = load_config(builtin_config_path("adaptive"))
    assert cfg.adaptive.enabled and cfg.adaptive_init == cfg.safety.lam == 150.0
    assert cfg.preset == "sb3"
    plain = load_config(builtin_config_path("balanced"))
    assert cfg.ppo == plain.ppo and cfg.task == plain.task  # balanced's settings


def _column(run: Path, key: str) -> np.ndarray:
    return np.array([float(r[key]) for r in read_csv_rows(run / "progress.csv")])


def test_trainer_steps_the_weight_and_resumes_bit_for_bit(tmp_path):
    # target 0 and lr 400: lambda moves every update the prediction is nonzero
    cfg = load_config(None, [*SMALL, "total_steps=1536", "checkpoint_every=1",
                             "adaptive.target_rate=0.0", "adaptive.lr=400",
                             "adaptive.lam_max=200"])
    full, parts = tmp_path / "full", tmp_path / "parts"
    train(cfg, full, progress=False)
    lam = _column(full, "safety_lambda")
    rate = _column(full, "predicted_violation_rate")
    assert lam[0] == 150.0 and rate.max() > 0  # the first update uses init
    expected = np.minimum(200.0, np.maximum(0.0, lam[:-1] + 400.0 * rate[:-1]))
    np.testing.assert_allclose(lam[1:], expected, rtol=1e-12, atol=0)
    assert len(set(lam)) > 1  # it moved
    ck = torch.load(full / "checkpoint.pt", weights_only=False)
    assert ck["adaptive"]["value"] == pytest.approx(
        min(200.0, lam[-1] + 400.0 * rate[-1]), rel=1e-12)
    # interrupted after 2 updates and resumed: the same numbers
    train(cfg, parts, progress=False, max_updates=2)
    train(cfg, parts, progress=False)
    for key in ("safety_lambda", "safety_loss", "value_loss", "predicted_violation_rate"):
        np.testing.assert_array_equal(_column(full, key), _column(parts, key))
    a = torch.load(full / "policy.pt", weights_only=False)["state_dict"]
    b = torch.load(parts / "policy.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_fixed_lambda_is_logged_and_untouched(tmp_path):
    cfg = load_config(None, [*SMALL[:-1], "total_steps=1024"])
    train(cfg, tmp_path, progress=False)
    assert (_column(tmp_path, "safety_lambda") == 150.0).all()
