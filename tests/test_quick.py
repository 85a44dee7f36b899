"""--quick's per-configuration budget: at the paper's settings every configuration
shortened; under large_batch the lam = 0 configurations shortened, the ones with the safety
term at their full budget (they first destabilise, then recover); user --set last."""

from __future__ import annotations

from physafe.config import load_config
from physafe.reporting.report import _quick_note
from physafe.studies import reproduce as rep


def test_quick_keeps_the_full_budget_where_the_safety_term_is_on(tmp_path, monkeypatch):
    planned = {}

    def record(out, *, configs, seeds, overrides, config_overrides, eval_episodes, meta,
               **kwargs):
        for c in configs:
            planned[c] = (seeds, list(config_overrides[c]), eval_episodes)
        planned["meta"] = meta
        return {}

    monkeypatch.setattr(rep, "sweep", record)  # reproduce is a sweep: record its plan
    # at the paper's settings (the configs' own preset sb3) every configuration is shortened
    rep.reproduce(tmp_path, quick=True, overrides=["ppo.learning_rate=1e-3"], progress=False)
    for name in ("naive", "balanced", "overpenalised"):
        assert planned[name] == (2, ["total_steps=204800", "ppo.learning_rate=1e-3"], 3)
    assert planned["meta"]["quick_full_length"] == []
    assert planned["meta"]["quick_steps"] == {c: 204_800 for c in rep.PAPER_CONFIGS}
    planned.clear()
    # under the large-batch settings the lam = 0 configurations only
    rep.reproduce(tmp_path, quick=True, overrides=["ppo.learning_rate=1e-3",
                                                   "preset=large_batch"], progress=False)
    assert planned["naive"] == (2, ["total_steps=409600", "ppo.learning_rate=1e-3",
                                    "preset=large_batch"], 3)
    for name in ("balanced", "overpenalised"):
        assert planned[name] == (2, ["ppo.learning_rate=1e-3", "preset=large_batch"], 3)
        cfg = load_config(rep.resolve_config_path(name), planned[name][1])
        assert cfg.total_steps == 1_000_000  # the paper configuration's own budget
    assert planned["meta"]["quick_full_length"] == ["balanced", "overpenalised"]
    planned.clear()
    rep.reproduce(tmp_path, progress=False)  # without --quick nothing is shortened
    assert all(planned[c] == (10, [], 10) for c in rep.PAPER_CONFIGS) and len(planned) == 4


def test_quick_report_says_what_it_cannot_show():
    meta = {"quick": True, "seeds": 2, "eval_episodes": 3,
            "quick_full_length": ["balanced", "overpenalised"]}
    (line,) = _quick_note(meta)
    assert "balanced, overpenalised kept the full training budget" in line
    assert "cannot show" in line and "10 seeds" in line
    assert _quick_note({"quick": False}) == []
