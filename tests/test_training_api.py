"""One trainer interface: the registry dispatches ``train`` and ``load_policy`` by name and
by a run directory's files; the old import paths still work, with a deprecation warning."""

from __future__ import annotations

import importlib
import sys
import types
import warnings

import pytest

from physafe.config import load_config
from physafe.training import api


@pytest.fixture
def recording_trainer(monkeypatch):
    """A trainer registered as ``recorder`` in a module that exists only in this test."""
    calls = []

    class Recorder:
        def train(self, cfg, out_dir, *, progress=True, max_updates=None, callback=None):
            calls.append(("train", cfg.seed, str(out_dir), progress, max_updates, callback))
            return {"update": 7}

        def load_policy(self, run_dir, deterministic=True):
            calls.append(("load", str(run_dir), deterministic))
            return "a policy"

    module = types.ModuleType("recording_trainer_module")
    module.TRAINER = Recorder()
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setattr(api, "TRAINERS", dict(api.TRAINERS))
    api.register_trainer("recorder", f"{module.__name__}:TRAINER", ("recorder.bin",))
    return calls


def test_train_dispatches_on_cfg_trainer(recording_trainer, tmp_path):
    cfg = load_config(overrides=["seed=3"])
    object.__setattr__(cfg, "trainer", "recorder")  # the config's choices know only built-ins
    assert api.train(cfg, tmp_path, progress=False, max_updates=2) == {"update": 7}
    assert recording_trainer == [("train", 3, str(tmp_path), False, 2, None)]


def test_load_run_policy_finds_the_trainer_by_its_files(recording_trainer, tmp_path):
    (tmp_path / "recorder.bin").write_bytes(b"")
    assert api.trainer_of_run(tmp_path) == "recorder"
    assert api.load_run_policy(tmp_path, deterministic=False) == "a policy"
    assert recording_trainer == [("load", str(tmp_path), False)]


def test_builtin_trainers_recognise_their_run_directories(tmp_path):
    physafe_run, sb3_run, sb3_ckpt = (tmp_path / n for n in ("p", "s", "c"))
    for d, f in ((physafe_run, "checkpoint.pt"), (sb3_run, "policy.zip"),
                 (sb3_ckpt, "checkpoint_sb3.pt")):
        d.mkdir()
        (d / f).write_bytes(b"")
    assert api.trainer_of_run(physafe_run) == "physafe"
    assert api.trainer_of_run(sb3_run) == "sb3"
    assert api.trainer_of_run(sb3_ckpt) == "sb3"
    # both registered objects implement the protocol
    assert isinstance(api.get_trainer("physafe"), api.Trainer)
    assert isinstance(api.get_trainer("sb3"), api.Trainer)


def test_unknown_trainer_and_empty_directory_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"trainer = 'nope'.*physafe, sb3"):
        api.get_trainer("nope")
    with pytest.raises(FileNotFoundError, match="policy.pt"):
        api.trainer_of_run(tmp_path)


@pytest.mark.parametrize("old, name, new", [
    ("physafe.experiments.train", "train", "physafe.training"),
    ("physafe.experiments.config", "load_config", "physafe.config"),
    ("physafe.experiments.policy", "load_policy", "physafe.evaluation.policy"),
    ("physafe.experiments.metrics", "compute_metrics", "physafe.evaluation.metrics"),
])
def test_old_import_paths_work_with_a_deprecation_warning(old, name, new):
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f"{old} is deprecated.*import {new}"):
        module = importlib.import_module(old)
    assert getattr(module, name) is getattr(importlib.import_module(new), name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.import_module(new)  # the new path itself warns of nothing
