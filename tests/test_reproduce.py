"""``physafe reproduce`` end to end on tiny budgets: outputs (summary, table, figures,
report), resuming without redoing finished runs, a user's extra configuration, the command
line, refusal of bad input, and the claim checks on hand-built summaries."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import physafe.training as train_mod
from physafe import cli
from physafe.config import CONFIG_DIR, ConfigError
from physafe.reporting.report import FIGURES, evaluate_claims
from physafe.studies import jobs as rep
from physafe.studies.reproduce import PAPER_CONFIGS, REFERENCES, SUMMARY_METRICS, reproduce

REPO = Path(__file__).resolve().parents[1]
# 8 updates of 16 x 64 transitions, one epoch each, eager RK4; 10 s episodes, so that
# episodes end from the 2nd update on and the random-step evaluation is short: a few
# seconds per run (the 76 s profile evaluation dominates)
TINY = ["total_steps=8192", "compile=false", "ppo.num_envs=16", "ppo.num_steps=64",
        "ppo.num_minibatches=4",  # the paper configs' preset has 32: too many for a test
        "ppo.update_epochs=1", "task.episode_seconds=10"]
# in-process (workers=1, so that run_one and train can be counted); the reference
# controllers (MPC: ~20 s) are left out here and run in the command-line test
QUICK = {"quick": True, "seeds": 2, "workers": 1, "progress": False, "controllers": ()}
CLAIM_VERDICT = ("- **HOLDS**: ", "- **DOES NOT HOLD**: ")


class Counter:
    """Wraps a function and records the run directory of every call."""

    def __init__(self, fn, key):
        self.fn, self.key, self.calls = fn, key, []

    def __call__(self, *args, **kwargs):
        self.calls.append(str(self.key(*args, **kwargs)))
        return self.fn(*args, **kwargs)


def count_calls(monkeypatch) -> tuple[Counter, Counter]:
    """Count run_one and train calls (in-process, i.e. with workers=1)."""
    run_one = Counter(rep.run_one, lambda job: Path(job["run_dir"]))
    train = Counter(train_mod.train, lambda cfg, out, **kw: Path(out))
    monkeypatch.setattr(rep, "run_one", run_one)
    monkeypatch.setattr(train_mod, "train", train)
    return run_one, train


def forbid_training(monkeypatch) -> None:
    def boom(*args, **kwargs):
        raise AssertionError("a run was started")

    monkeypatch.setattr(rep, "run_one", boom)
    monkeypatch.setattr(train_mod, "train", boom)


def run_files(out: Path) -> dict[str, dict]:
    """mtime_ns and bytes of every run's result.json and checkpoint.pt."""
    files = {}
    for path in sorted(out.glob("runs/*/seed_*/*")):
        if path.name in ("result.json", "checkpoint.pt", "progress.csv"):
            stat = path.stat()
            files[str(path.relative_to(out))] = {"mtime_ns": stat.st_mtime_ns,
                                                 "bytes": path.read_bytes()}
    return files


def read_summary(out: Path) -> list[dict]:
    with open(out / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


def check_figures(out: Path) -> None:
    for stem in FIGURES:
        png, pdf = out / f"{stem}.png", out / f"{stem}.pdf"
        assert png.stat().st_size > 10_000, png
        assert pdf.stat().st_size > 1_000, pdf
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert pdf.read_bytes()[:5] == b"%PDF-"
    assert not list(out.glob(".*.tmp.*"))  # no temporary figure left behind


def check_outputs(out: Path, summary: dict, configs: list[str], seeds: int) -> None:
    results = {(c, s): json.loads((out / "runs" / c / f"seed_{s}" / "result.json").read_text())
               for c in configs for s in range(seeds)}
    for (config, seed), r in results.items():
        assert r["config"] == config and r["seed"] == seed
        assert r["profile"]["episodes"] == 1 and r["steps"]["episodes"] == 3  # quick: 3
        assert len(r["profile_trace"]["theta_deg"]) == 760

    # summary.csv: one row per (configuration, reference), mean and std over the seeds
    rows = read_summary(out)
    assert [(r["config"], r["reference"]) for r in rows] == [
        (c, ref) for c in configs for ref in REFERENCES]
    for metric in SUMMARY_METRICS:
        assert f"{metric}_mean" in rows[0] and f"{metric}_std" in rows[0]
    for row in rows:
        assert int(row["n_seeds"]) == seeds
        for metric in SUMMARY_METRICS:
            values = [results[row["config"], s][row["reference"]][metric]
                      for s in range(seeds)]
            assert float(row[f"{metric}_mean"]) == pytest.approx(np.mean(values))
            std = np.std(values, ddof=1) if seeds > 1 else 0.0
            assert float(row[f"{metric}_std"]) == pytest.approx(std, abs=1e-12)
        for metric in ("rmse_deg", "violation_rate", "return_mean", "max_abs_theta_deg"):
            assert math.isfinite(float(row[f"{metric}_mean"]))
    assert len(summary["rows"]) == len(rows)
    for returned, written in zip(summary["rows"], rows):  # what the call returns is the file
        assert list(returned) == list(written)
        assert {k: str(v) for k, v in returned.items()} == written

    # table.md: both references, one line per configuration
    table = (out / "table.md").read_text()
    assert "## Evaluation profile" in table and "## Random steps" in table
    for config in configs:
        row = next(r for r in rows if r["config"] == config and r["reference"] == "profile")
        assert table.count(f"{row['name']} (lambda={float(row['lam']):g}) | {seeds} |") == 2
        assert f"{float(row['rmse_deg_mean']):.2f} ± " in table

    check_figures(out)
    assert sorted(summary["figures"]) == sorted(f"{s}.{e}" for s in FIGURES
                                                for e in ("png", "pdf"))

    # report.md: setup, software, results, the three claims with a verdict each
    report = (out / "report.md").read_text()
    for text in ("## Setup", f"{configs[0]} ({seeds})", "QUICK mode", "total_steps=8192",
                 "Software: Python", "torch ", "numpy ", "matplotlib ", "## Results",
                 "![profile](profile.png)", "random-step episodes from seed 1000000"):
        assert text in report, text
    for config in configs:
        assert f"<summary>{config}</summary>" in report
    verdicts = [line for line in report.splitlines() if line.startswith(CLAIM_VERDICT)]
    # the three claims, tested on the profile and again on the random steps
    assert len(verdicts) == 6
    assert len(summary["claims"]) == 3 and len(summary["claims_steps"]) == 3
    for line, claim in zip(verdicts, summary["claims"] + summary["claims_steps"]):
        assert line.startswith(CLAIM_VERDICT[0] if claim["holds"] else CLAIM_VERDICT[1])
        assert claim["claim"] in line
    meta = json.loads((out / "meta.json").read_text())
    assert meta["configs"] == configs and meta["seeds"] == seeds and meta["quick"]


@pytest.mark.slow
def test_quick_reproduction_end_to_end_then_resume(tmp_path, monkeypatch):
    """--quick (tiny budget) writes everything; a rerun after an interruption redoes only
    what is missing, and adding a user configuration trains only that one."""
    out = tmp_path / "rep"
    run_one, train = count_calls(monkeypatch)
    summary = reproduce(out, overrides=TINY, **QUICK)
    jobs = [f"{c}/seed_{s}" for c in PAPER_CONFIGS for s in range(2)]
    assert sorted(Path(p).relative_to(out / "runs").as_posix() for p in run_one.calls) \
        == sorted(jobs)
    assert len(train.calls) == 6
    check_outputs(out, summary, list(PAPER_CONFIGS), 2)
    assert json.loads((out / "meta.json").read_text())["runs_trained_this_call"] == 6

    # --- interrupt: one run lost its result (killed after training, before evaluation),
    # another one never started (its directory is gone)
    before = run_files(out)
    old = {j: json.loads((out / "runs" / j / "result.json").read_text()) for j in jobs}
    (out / "runs/balanced/seed_1/result.json").unlink()
    shutil.rmtree(out / "runs/naive/seed_0")

    # --- and a user configuration: balanced with lambda = 50 under another name
    text = (CONFIG_DIR / "balanced.yaml").read_text()
    assert "name: balanced" in text and "lam: 150.0" in text
    mild = tmp_path / "mild.yaml"
    mild.write_text(text.replace("name: balanced", "name: mild").replace("lam: 150.0",
                                                                         "lam: 50"))
    configs = [*PAPER_CONFIGS, str(mild)]

    run_one.calls.clear()
    train.calls.clear()
    summary = reproduce(out, overrides=TINY, configs=configs, **QUICK)
    redone = ["balanced/seed_1", "naive/seed_0", "mild/seed_0", "mild/seed_1"]
    assert sorted(Path(p).relative_to(out / "runs").as_posix() for p in run_one.calls) \
        == sorted(redone)
    assert sorted(Path(p).relative_to(out / "runs").as_posix() for p in train.calls) \
        == sorted(redone)
    assert json.loads((out / "meta.json").read_text())["runs_trained_this_call"] == 4
    after = run_files(out)
    untouched = [j for j in jobs if j not in redone]
    for job in untouched:  # completed runs: not rewritten, not even touched
        for name in ("result.json", "checkpoint.pt", "progress.csv"):
            key = f"runs/{job}/{name}"
            assert after[key] == before[key], key
    # the run killed after training resumed from its final checkpoint: no update was redone
    key = "runs/balanced/seed_1/checkpoint.pt"
    assert after[key] == before[key]
    key = "runs/balanced/seed_1/progress.csv"
    assert after[key]["bytes"] == before[key]["bytes"]  # (rewritten, identical)
    # both are back, with the results they had (training and evaluation are deterministic)
    for job in ("balanced/seed_1", "naive/seed_0"):
        new = json.loads((out / "runs" / job / "result.json").read_text())
        for reference in REFERENCES:
            metrics = {k: v for k, v in old[job][reference].items() if isinstance(v, float)}
            assert set(metrics) >= set(SUMMARY_METRICS)
            assert {k: new[reference][k] for k in metrics} == pytest.approx(metrics, rel=1e-9)
            assert new[reference].keys() == old[job][reference].keys()
        assert new["profile_trace"] == old[job]["profile_trace"]
    assert after["runs/naive/seed_0/progress.csv"]["bytes"].count(b"\n") == 9  # 8 updates

    config_keys = [*PAPER_CONFIGS, "mild"]
    check_outputs(out, summary, config_keys, 2)
    mild_rows = [r for r in read_summary(out) if r["config"] == "mild"]
    assert [(r["name"], float(r["lam"])) for r in mild_rows] == [("mild", 50.0)] * 2
    assert "mild (lambda=50)" in (out / "table.md").read_text()

    # --- a rerun of a complete reproduction trains nothing; asking for a different
    # configuration of the same runs is refused instead of reusing their results
    forbid_training(monkeypatch)
    done = run_files(out)
    summary = reproduce(out, overrides=TINY, configs=configs, **QUICK)
    assert run_files(out) == done
    assert json.loads((out / "meta.json").read_text())["runs_trained_this_call"] == 0
    with pytest.raises(ConfigError, match="different configuration"):
        reproduce(out, overrides=[*TINY, "safety.horizon=2"], configs=configs, **QUICK)
    assert run_files(out) == done

    # --- a call for one configuration still reports every run of the directory
    summary = reproduce(out, overrides=TINY, configs=["naive"], **QUICK)
    assert [r["config"] for r in read_summary(out)] == [c for c in config_keys
                                                        for _ in REFERENCES]
    assert len(summary["rows"]) == 2 * len(config_keys)
    assert "mild (2)" in (out / "report.md").read_text()
    assert run_files(out) == done


# --------------------------------------------------------------------------- bad input


def test_seeds_must_be_positive(tmp_path, monkeypatch):
    forbid_training(monkeypatch)
    for seeds in (0, -1):
        with pytest.raises(ValueError, match="seeds"):
            reproduce(tmp_path, seeds=seeds, overrides=TINY, progress=False)
    assert not (tmp_path / "runs").exists()


def test_unknown_config_name_lists_the_available_ones(tmp_path, monkeypatch):
    forbid_training(monkeypatch)
    with pytest.raises(ConfigError, match="no built-in config 'balanced2'") as err:
        reproduce(tmp_path, configs=["naive", "balanced2"], seeds=1, progress=False)
    assert ("available: adaptive, balanced, balanced_braking, balanced_h10, balanced_h6, "
            "fast, naive, overpenalised, ppo_lagrangian, reward_shaping") in str(err.value)
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        reproduce(tmp_path, configs=[str(tmp_path / "missing.yaml")], seeds=1,
                  progress=False)
    assert not (tmp_path / "runs").exists()


def test_bad_config_file_is_refused_before_any_training(tmp_path, monkeypatch):
    forbid_training(monkeypatch)
    bad = tmp_path / "typo.yaml"
    bad.write_text("name: typo\nsafety:\n  lamda: 50\n")
    # the bad file comes second: the first configuration must not start either
    with pytest.raises(ConfigError, match=r"unknown config key 'safety\.lamda'") as err:
        reproduce(tmp_path / "out", configs=["naive", str(bad)], seeds=1, overrides=TINY,
                  progress=False)
    assert "typo.yaml" in str(err.value) and "did you mean 'safety.lam'" in str(err.value)
    with pytest.raises(ConfigError, match="ppo.nonsense"):
        reproduce(tmp_path / "out", configs=["naive"], seeds=1,
                  overrides=[*TINY, "ppo.nonsense=1"], progress=False)
    with pytest.raises(ConfigError, match="safety.lam"):
        reproduce(tmp_path / "out", configs=["naive"], seeds=1,
                  overrides=[*TINY, "safety.lam=-1"], progress=False)
    assert not (tmp_path / "out" / "runs").exists()


def test_cli_reports_bad_input_with_exit_code_2(tmp_path, monkeypatch, capsys):
    forbid_training(monkeypatch)
    out = str(tmp_path / "out")
    assert cli.main(["reproduce", "--seeds", "0", "--out", out, "--no-progress"]) == 2
    assert "physafe reproduce: error: seeds = 0" in capsys.readouterr().err
    assert cli.main(["reproduce", "--configs", "nope", "--out", out, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no built-in config 'nope'" in err
    assert ("balanced, balanced_braking, balanced_h10, balanced_h6, fast, naive, "
            "overpenalised, ppo_lagrangian, reward_shaping") in err


# --------------------------------------------------------------------------- claims


def rows_for(naive: dict, balanced: dict, over: dict, reference="profile") -> list[dict]:
    out = []
    for config, values in (("naive", naive), ("balanced", balanced),
                           ("overpenalised", over)):
        row = {"config": config, "name": config, "lam": 0.0, "reference": reference,
               "n_seeds": 3}
        row |= {f"{k}_mean": v for k, v in values.items()}
        out.append(row)
    return out


# naive: tracks to 45 deg, violates a quarter of the time; balanced: half of naive's
# violations exactly, in-band RMSE exactly 1.25 x naive's; over-penalised: an eighth of
# naive's violations (<= 0.25 x), in-band RMSE exactly 1.25 x balanced's. Every inequality
# sits on its threshold (all are inclusive) and the values are exact in binary.
NAIVE = {"max_abs_theta_deg": 36.0, "violation_rate": 0.25, "rmse_inband_deg": 4.0}
BALANCED = {"max_abs_theta_deg": 31.0, "violation_rate": 0.125, "rmse_inband_deg": 5.0}
OVER = {"max_abs_theta_deg": 30.5, "violation_rate": 0.0625, "rmse_inband_deg": 6.25}


def test_claims_all_hold_on_their_thresholds():
    claims = evaluate_claims(rows_for(NAIVE, BALANCED, OVER))
    assert [c["holds"] for c in claims] == [True, True, True]
    assert "0.5 x naive" in claims[1]["test"] and "1.25 x naive" in claims[1]["test"]
    assert "36 deg" in claims[0]["test"] and "0.10" in claims[0]["test"]
    assert "0.25 x naive" in claims[2]["test"] and "1.25 x balanced" in claims[2]["test"]
    assert "violation rate 0.125 vs 0.250" in claims[1]["measured"]
    # other references and extra configurations do not disturb the profile's verdicts
    rows = rows_for(NAIVE, BALANCED, OVER) + rows_for(OVER, NAIVE, NAIVE, reference="steps")
    rows.append({**rows[1], "config": "mild"})
    assert [c["holds"] for c in evaluate_claims(rows)] == [True, True, True]
    assert [c["holds"] for c in evaluate_claims(rows, reference="steps")] == [
        False, False, False]


def test_claim_two_fails_alone():
    # more than half of naive's violations: claim 2 fails (claim 3 still holds: the
    # over-penalised run is below both and sluggish enough)
    balanced = {**BALANCED, "violation_rate": 0.1875}
    claims = evaluate_claims(rows_for(NAIVE, balanced, OVER))
    assert [c["holds"] for c in claims] == [True, False, True]
    # tracking in the band worse than 1.25 x naive's: claim 2 fails as well
    sluggish = {**BALANCED, "rmse_inband_deg": 5.0 + 1e-9}
    over = {**OVER, "rmse_inband_deg": 10.0}
    assert [c["holds"] for c in evaluate_claims(rows_for(NAIVE, sluggish, over))] == [
        True, False, True]


def test_claims_one_and_three_thresholds():
    assert not evaluate_claims(rows_for({**NAIVE, "max_abs_theta_deg": 35.9}, BALANCED,
                                        OVER))[0]["holds"]
    assert not evaluate_claims(rows_for({**NAIVE, "violation_rate": 0.09}, BALANCED,
                                        OVER))[0]["holds"]
    # over-penalised tracking as well as balanced inside the band: claim 3 fails
    claims = evaluate_claims(rows_for(NAIVE, BALANCED, {**OVER, "rmse_inband_deg": 6.0}))
    assert [c["holds"] for c in claims] == [True, True, False]
    # violating more than balanced: claim 3 fails
    claims = evaluate_claims(rows_for(NAIVE, BALANCED, {**OVER, "violation_rate": 0.126}))
    assert [c["holds"] for c in claims] == [True, True, False]
    # a NaN in-band RMSE never makes a claim hold
    nan = {**BALANCED, "rmse_inband_deg": float("nan")}
    assert [c["holds"] for c in evaluate_claims(rows_for(NAIVE, nan, OVER))] == [
        True, False, False]


def test_claims_need_the_three_paper_configurations():
    rows = [r for r in rows_for(NAIVE, BALANCED, OVER) if r["config"] != "overpenalised"]
    assert evaluate_claims(rows) == []
    assert evaluate_claims(rows_for(NAIVE, BALANCED, OVER), reference="steps") == []


# --------------------------------------------------------------------------- command line
# (last in the file, so that pytest-xdist tends to run it beside the end-to-end test)


@pytest.mark.slow
def test_cli_reproduce_with_a_process_pool(tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "physafe.cli", "reproduce", "--quick", "--seeds", "1",
           "--configs", "naive", "balanced", "--workers", "2", "--out", str(out),
           "--no-progress"]
    for item in ["total_steps=4096", *TINY[1:]]:
        cmd += ["--set", item]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=900)  # a hang guard: ~1 min idle, >4 min at load 15
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"wrote {out}/report.md" in proc.stdout
    assert "Traceback" not in proc.stderr
    meta = json.loads((out / "meta.json").read_text())
    controllers = meta["controllers"]  # the reference controllers, evaluated alongside
    assert controllers == ["mpc", "lqi"]  # by default, both
    rows = read_summary(out)
    trained = [r for r in rows if r["config"] not in controllers]
    assert [(r["config"], r["reference"], r["n_seeds"]) for r in trained] == [
        ("naive", "profile", "1"), ("naive", "steps", "1"),
        ("balanced", "profile", "1"), ("balanced", "steps", "1")]
    assert rows[:4] == trained  # the configurations first
    by_key = {(r["config"], r["reference"]): r for r in rows[4:]}
    assert sorted(by_key) == [(c, ref) for c in ("lqi", "mpc") for ref in ("profile", "steps")]
    # the README's MPC row: hard constraint, perfect model -> exactly no violation; the LQI
    # (unaware of the limit) follows the profile's 40 deg holds over it
    assert all(r["reference_controller"] == "True" for r in by_key.values())
    for ref in ("profile", "steps"):
        mpc = by_key["mpc", ref]
        assert float(mpc["violation_rate_mean"]) == 0.0
        assert float(mpc["max_exceedance_deg_mean"]) == 0.0
        assert float(mpc["max_abs_theta_deg_mean"]) <= 30.0 - 0.05 + 1e-6  # the margin
    assert float(by_key["lqi", "profile"]["violation_rate_mean"]) > 0.1
    assert all(float(r["rmse_deg_std"]) == 0.0 for r in rows)  # one seed: no spread
    check_figures(out)
    report = (out / "report.md").read_text()
    assert "the claims need the naive, balanced and overpenalised" in report
    assert not any(line.startswith(CLAIM_VERDICT) for line in report.splitlines())
    assert meta["workers"] == 2 and meta["runs_trained_this_call"] == 2 + len(controllers)
    assert meta["overrides"][0] == "total_steps=409600"  # --quick's, then the user's
    assert meta["overrides"][1:] == ["total_steps=4096", *TINY[1:]]
