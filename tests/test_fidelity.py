"""The physafe-vs-SB3 fidelity section: binning, early peak and the verdict, by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from physafe.io import append_csv_row
from physafe.reporting.fidelity import (
    DESTABILISATION_MARGIN,
    binned,
    claims_by_trainer,
    compare,
    early_peak_cost_rate,
    fidelity_markdown,
)


def _rows(steps, costs, returns):
    return [{"global_step": s, "cost_rate": c, "episode_return_mean": r}
            for s, c, r in zip(steps, costs, returns)]


def test_binning_by_hand():
    # bins of 10 steps: (0, 10] holds 5 and 10, (10, 20] holds 15, (30, 40] holds 40
    rows = _rows([5, 10, 15, 40], [0.2, 0.4, 0.1, 0.9], [-5.0, -4.0, -3.0, -1.0])
    b = binned(rows, 10)
    np.testing.assert_array_equal(b["step"], [10, 20, 40])
    np.testing.assert_allclose(b["cost_rate"], [0.3, 0.1, 0.9])
    np.testing.assert_array_equal(b["episode_return_mean"], [-4.0, -3.0, -1.0])
    # the first bin (the untrained policy's rollouts) is left out of the early peak
    assert early_peak_cost_rate(rows, early_steps=20, bin_steps=10) == pytest.approx(0.1)
    assert early_peak_cost_rate(rows, early_steps=40, bin_steps=10) == pytest.approx(0.9)
    assert math.isnan(early_peak_cost_rate(rows, early_steps=10, bin_steps=10))
    with pytest.raises(ValueError, match="bin_steps = 0"):
        binned(rows, 0)


def _write_run(root, config, seed, lam, costs, batch):
    run = root / "runs" / config / f"seed_{seed}"
    run.mkdir(parents=True)
    for k, c in enumerate(costs):
        append_csv_row(run / "progress.csv", {"update": k + 1, "global_step": (k + 1) * batch,
                                              "episode_return_mean": -10.0 + k,
                                              "cost_rate": c})
    from physafe.reporting.summary import SUMMARY_METRICS

    metrics = {**dict.fromkeys(SUMMARY_METRICS, 0.5), "violation_rate": 0.1 * seed}
    (run / "result.json").write_text(json.dumps({
        "config": config, "name": config, "seed": seed, "lam": lam, "train_seconds": 1.0,
        "profile": metrics, "steps": metrics}))


def test_destabilisation_verdict_against_the_same_trainers_naive(tmp_path):
    a, b = tmp_path / "physafe", tmp_path / "sb3"
    peak = 0.2 + DESTABILISATION_MARGIN
    for seed in (0, 1):
        # physafe: naive peaks at 0.2 early, balanced clearly above it (destabilised)
        _write_run(a, "naive", seed, 0.0, [0.2] * 8, 4096)
        _write_run(a, "balanced", seed, 150.0, [peak + 0.05] * 8, 4096)
        # sb3: balanced's peak only within the margin above naive's (not destabilised)
        _write_run(b, "naive", seed, 0.0, [0.2] * 16, 2048)
        _write_run(b, "balanced", seed, 150.0, [peak - 0.05] * 16, 2048)
    rows = compare(a, b)
    verdict = {(r["config"], r["trainer"]): r["destabilised"] for r in rows}
    assert verdict == {("naive", "physafe"): None, ("naive", "sb3"): None,
                       ("balanced", "physafe"): True, ("balanced", "sb3"): False}
    row = next(r for r in rows if r["trainer"] == "sb3" and r["config"] == "balanced")
    assert row["n"] == 2 and row["steps"] == 16 * 2048
    assert row["profile/violation_rate"] == pytest.approx((0.05, 0.05))  # mean, std
    # claims 1 and 2 need naive and balanced (claim 3 overpenalised too): naive's max
    # |theta| 0.5 < 36 deg, balanced's violation rate 0.05 > 0.5 x naive's 0.05
    claims = claims_by_trainer(a, b)
    for t in ("physafe", "sb3"):
        assert [c["holds"] for c in claims[t]["profile"]] == [False, False]
        assert [c["claim"][:9] for c in claims[t]["steps"]] == ["The Naive", "PINN Bala"]
    text = fidelity_markdown(rows, claims=claims)
    assert "| balanced | physafe |" in text and "YES" in text
    assert text.count("does not hold") == 8  # 2 claims x 2 references x 2 trainers
    # a claim one trainer cannot test is left out; none testable: said so
    _write_run(a, "overpenalised", 0, 1000.0, [0.1] * 8, 4096)
    claims = claims_by_trainer(a, b)
    assert len(claims["physafe"]["profile"]) == 3 and len(claims["sb3"]["profile"]) == 2
    assert fidelity_markdown(rows, claims=claims).count("does not hold") == 8
    empty = {t: {"profile": [], "steps": []} for t in ("physafe", "sb3")}
    assert "needs naive in both" in fidelity_markdown(rows, claims=empty)


def test_fidelity_command_writes_the_section_from_two_record_directories(tmp_path):
    from physafe.reporting.fidelity import main

    a, b = tmp_path / "physafe", tmp_path / "sb3"
    for seed in (0, 1):
        _write_run(a, "naive", seed, 0.0, [0.2] * 8, 4096)
        _write_run(b, "naive", seed, 0.0, [0.3] * 16, 2048)
    assert main(["--physafe", str(a), "--sb3", str(b), "--out", str(tmp_path / "f"),
                 "--figure-link", "results/f/fidelity_curves.png"]) == 0
    text = (tmp_path / "f" / "fidelity.md").read_text()
    assert "![fidelity curves](results/f/fidelity_curves.png)" in text
    assert "| naive | physafe |" in text and "| naive | sb3 |" in text
    assert (tmp_path / "f" / "fidelity.csv").read_text().count("\n") == 3  # header + 2
    with pytest.raises(ValueError, match="no configuration has finished runs in both"):
        main(["--physafe", str(a), "--sb3", str(tmp_path / "none"), "--out", str(tmp_path)])
