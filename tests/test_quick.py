"""--quick's per-configuration budget: lam = 0 configurations shortened, the ones with the
safety term at their full budget (they first destabilise, then recover), user --set last."""

from __future__ import annotations

import pytest

from physafe.experiments import reproduce as rep
from physafe.experiments.config import load_config
from physafe.experiments.report import _quick_note


def test_quick_keeps_the_full_budget_where_the_safety_term_is_on(tmp_path, monkeypatch):
    planned = {}

    def record(out, configs, seeds, overrides, episodes):
        for c in configs:
            planned[c] = (seeds, list(overrides), episodes)
        return []

    monkeypatch.setattr(rep, "plan_jobs", record)
    with pytest.raises(IndexError):  # nothing planned: it stops before any work
        rep.reproduce(tmp_path, quick=True, overrides=["ppo.learning_rate=1e-3"],
                      progress=False)
    assert planned["naive"] == (2, ["total_steps=409600", "ppo.learning_rate=1e-3"], 3)
    for name in ("balanced", "overpenalised"):
        assert planned[name] == (2, ["ppo.learning_rate=1e-3"], 3)
        cfg = load_config(rep.resolve_config_path(name), planned[name][1])
        assert cfg.total_steps == 1_000_000  # the paper configuration's own budget
    planned.clear()
    with pytest.raises(IndexError):  # without --quick nothing is shortened
        rep.reproduce(tmp_path, progress=False)
    assert all(v == (10, [], 10) for v in planned.values()) and len(planned) == 3


def test_quick_report_says_what_it_cannot_show():
    meta = {"quick": True, "seeds": 2, "eval_episodes": 3,
            "quick_full_length": ["balanced", "overpenalised"]}
    (line,) = _quick_note(meta)
    assert "balanced, overpenalised kept the full training budget" in line
    assert "cannot show" in line and "10 seeds" in line
    assert _quick_note({"quick": False}) == []
