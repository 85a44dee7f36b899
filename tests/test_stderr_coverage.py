"""The standard-error coverage study: z-scores by value, and the repeated experiments."""

import json
import math

import pytest

from physafe.studies.stderr_coverage import coverage, coverage_markdown, run_study

FIT = ("K", "tau")  # two parameters: a fast fit


def test_coverage_by_value():
    fits = {
        0: [{"name": "K", "estimate": 1.2, "stderr": 0.1, "true": 1.0},
            {"name": "r", "estimate": 1.0, "stderr": float("nan"), "true": 0.978,
             "at_bound": True, "absent_range": [0.94, 1.0]}],
        1: [{"name": "K", "estimate": 0.6, "stderr": 0.1, "true": 1.0},
            {"name": "r", "estimate": 0.9, "stderr": 0.01, "true": 0.978}],
    }
    k, r = coverage(fits)
    # K: z = (1.2 - 1) / 0.1 = 2 and (0.6 - 1) / 0.1 = -4: RMS sqrt((4 + 16) / 2)
    assert k["z"] == {0: pytest.approx(2.0), 1: pytest.approx(-4.0)}
    assert k["rms_z"] == pytest.approx(math.sqrt(10.0)) and k["max_abs_z"] == pytest.approx(4)
    assert (k["n"], k["absent"], k["inside"]) == (2, 0, 1)
    # r: absent on seed 0 (0.978 in [0.94, 1]: inside), fitted on seed 1 (z = -7.8: outside)
    assert r["z"] == {1: pytest.approx(-7.8)} and (r["n"], r["absent"], r["inside"]) == (2, 1, 1)
    lines = coverage_markdown([k, r], "moderate", 102).splitlines()
    assert lines[4] == "| K | 2 | 0 | 3.16 | 4.00 | 1 / 2 |"
    assert lines[5] == "| r | 2 | 1 | 7.80 | 7.80 | 1 / 2 |"


@pytest.mark.filterwarnings("ignore::physafe.identification.fit.IdentificationWarning")
def test_repeated_experiments_differ_and_are_read_back(tmp_path):
    from physafe.identification.run import run_identify

    out = tmp_path / "cov"
    result = run_study(out, "moderate", 102, seeds=(102, 5), seconds=10.0, fit=FIT)
    fits = {s: json.loads((out / "fits" / f"seed_{s}" / "fit.json").read_text())["parameters"]
            for s in (102, 5)}
    estimates = {s: {r["name"]: r["estimate"] for r in rows} for s, rows in fits.items()}
    assert estimates[102]["K"] != estimates[5]["K"]  # another excitation, other noise
    # the default excitation seed is the plant's: seed 102 is identify's own experiment
    plain = run_identify(tmp_path / "plain", plant="moderate", mismatch_seed=102, seconds=10.0,
                         figure=False, fit=FIT)
    assert plain.estimate["K"] == estimates[102]["K"]
    k = next(r for r in result["rows"] if r["name"] == "K")
    row = next(r for r in fits[5] if r["name"] == "K")
    assert k["z"][5] == pytest.approx((row["estimate"] - row["true"]) / row["stderr"])
    assert (out / "coverage.md").read_text() == result["table"]
    stamp = (out / "fits" / "seed_5" / "fit.json").stat().st_mtime_ns
    assert run_study(out, "moderate", 102, seeds=(102, 5), seconds=10.0, fit=FIT)["table"] == \
        result["table"]
    assert (out / "fits" / "seed_5" / "fit.json").stat().st_mtime_ns == stamp


def test_bad_input_is_refused(tmp_path):
    from physafe.identification.run import run_identify

    with pytest.raises(ValueError, match="level = 'none'"):
        run_study(tmp_path, "none")
    with pytest.raises(ValueError, match=r"seeds = \[1, 1\]"):
        run_study(tmp_path, seeds=(1, 1))
    with pytest.raises(ValueError, match="excitation_seed = -1: allowed a non-negative"):
        run_identify(tmp_path, plant="moderate", excitation_seed=-1, figure=False)
