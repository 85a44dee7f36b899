"""``physafe sweep`` and the runner: grids, validation before any run, the Pareto front, the
training-time statistics by hand, and one end-to-end sweep on a local Ray whose driver is
killed and rerun (the only Ray start-up in this file)."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import physafe.training as train_mod
from physafe import cli
from physafe.config import ConfigError, load_config, save_config
from physafe.io import append_csv_row, atomic_write_json
from physafe.reporting.pareto import front_members, pareto_front
from physafe.reporting.summary import summarise_training, training_stats
from physafe.studies import jobs as jobs_mod
from physafe.studies.runner import run_jobs
from physafe.studies.sweep import grid_settings, parse_grid, plan_jobs, setting_label, sweep

REPO = Path(__file__).resolve().parents[1]
TINY = ["compile=false", "ppo.num_envs=16", "ppo.num_steps=64", "ppo.update_epochs=1",
        "ppo.num_minibatches=4",  # the paper configs' preset has 32: too many for a test
        "task.episode_seconds=10", "checkpoint_every=1"]


def forbid_training(monkeypatch) -> None:
    def boom(*args, **kwargs):
        raise AssertionError("a run was started")

    monkeypatch.setattr(jobs_mod, "run_one", boom)
    monkeypatch.setattr(train_mod, "train", boom)


# --------------------------------------------------------------------------- grids


def test_grid_parsing_and_settings():
    grid = parse_grid(["safety.lam=0,10,150", "ppo.hidden_sizes=[64, 64],[32]",
                       "safety.horizon=3"])
    assert grid == {"safety.lam": ["0", "10", "150"], "ppo.hidden_sizes": ["[64, 64]", "[32]"],
                    "safety.horizon": ["3"]}
    settings = grid_settings(grid)
    assert len(settings) == 6
    assert settings[0] == {"safety.lam": "0", "ppo.hidden_sizes": "[64, 64]",
                           "safety.horizon": "3"}
    assert settings[-1]["safety.lam"] == "150" and settings[-1]["ppo.hidden_sizes"] == "[32]"
    assert grid_settings({}) == [{}]
    assert setting_label("balanced", {"safety.lam": "10", "safety.horizon": "3"}) == \
        "balanced__safety.lam=10__safety.horizon=3"
    for bad, message in (("safety.lam", "expected KEY=V1,V2"), ("safety.lam=", "KEY=V1"),
                         ("safety.lam=1,,2", "non-empty and distinct"),
                         ("safety.lam=1,1", "non-empty and distinct"),
                         ("seed=1,2", "--seeds")):
        with pytest.raises(ConfigError, match=message):
            parse_grid([bad])
    with pytest.raises(ConfigError, match="given twice"):
        parse_grid(["safety.lam=1", "safety.lam=2"])


def test_bad_grid_key_or_value_is_refused_before_any_run(tmp_path, monkeypatch):
    forbid_training(monkeypatch)
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=r"unknown config key 'safety\.lamb'") as err:
        sweep(out, configs=["naive", "balanced"], grid=["safety.lamb=0,10"], seeds=1,
              progress=False)
    assert "did you mean 'safety.lam'" in str(err.value)
    # the bad value is the last of the grid, for the second configuration: nothing starts
    with pytest.raises(ConfigError, match=r"safety\.horizon = 0: allowed range \[1, inf\)") \
            as err:
        sweep(out, configs=["naive", "balanced"], grid=["safety.horizon=3,0"], seeds=1,
              progress=False)
    assert "naive (grid setting {'safety.horizon': '0'})" in str(err.value)
    with pytest.raises(ConfigError, match=r"safety\.lam = -1"):
        sweep(out, configs=["naive"], grid=["safety.lam=10,-1"], seeds=1, progress=False)
    with pytest.raises(ConfigError, match="--seeds"):
        sweep(out, configs=["naive"], grid=["seed=0,1"], seeds=1, progress=False)
    assert not out.exists()


def test_results_are_ordered_paper_first_then_by_name_with_numbers_by_value(tmp_path):
    from physafe.reporting.summary import collect_results

    names = ["x__lam=300", "balanced", "x__lam=30", "naive", "x__lam=4.5", "a"]
    for name in names:
        for seed in (1, 0):
            atomic_write_json(tmp_path / "runs" / name / f"seed_{seed}" / "result.json",
                              {"config": name, "seed": seed})
    atomic_write_json(tmp_path / "controllers" / "lqi" / "result.json", {"config": "lqi"})
    atomic_write_json(tmp_path / "controllers" / "mpc" / "result.json", {"config": "mpc"})
    got = [(r["config"], r.get("seed")) for r in collect_results(tmp_path)]
    order = ["naive", "balanced", "a", "x__lam=4.5", "x__lam=30", "x__lam=300"]
    assert got == [(c, s) for c in order for s in (0, 1)] + [("mpc", None), ("lqi", None)]


def test_report_of_an_empty_directory_is_refused(tmp_path, capsys):
    assert cli.main(["report", "--out", str(tmp_path)]) == 2
    assert "no finished run" in capsys.readouterr().err


def test_plan_jobs_layout(tmp_path):
    jobs = plan_jobs(tmp_path, ["naive"], 2, ["compile=false"], 3,
                     {"safety.lam": ["0", "10"]}, eval_every=4)
    assert [Path(j["run_dir"]).relative_to(tmp_path).as_posix() for j in jobs] == [
        "runs/naive__safety.lam=0/seed_0", "runs/naive__safety.lam=0/seed_1",
        "runs/naive__safety.lam=10/seed_0", "runs/naive__safety.lam=10/seed_1"]
    assert jobs[2]["overrides"] == ["compile=false", "safety.lam=10"]
    assert jobs[2]["grid"] == {"safety.lam": "10"} and jobs[2]["eval_every"] == 4
    with pytest.raises(ValueError, match="eval_every = 0"):
        plan_jobs(tmp_path, ["naive"], 1, eval_every=0)


def _double(job: dict) -> dict:  # a job function for the inline runner
    return {"value": 2 * job["x"]}


def test_inline_runner_writes_results_skips_finished_and_reports_failures(tmp_path):
    jobs = [{"run_dir": str(tmp_path / f"r{i}"), "x": i} for i in range(3)]
    assert run_jobs(jobs, _double, workers=1, progress=False) == [
        {"value": 0}, {"value": 2}, {"value": 4}]
    assert json.loads((tmp_path / "r2" / "result.json").read_text()) == {"value": 4}
    atomic_write_json(tmp_path / "r1" / "result.json", {"value": "kept"})
    jobs.append({"run_dir": str(tmp_path / "r3"), "x": None})  # 2 * None fails
    with pytest.raises(RuntimeError, match=r"1 of 1 run\(s\) failed:\n  .*r3: TypeError"):
        run_jobs(jobs, _double, workers=1, progress=False)
    assert run_jobs(jobs[:3], _double, workers=1, progress=False)[1] == {"value": "kept"}
    with pytest.raises(ValueError, match="share a run_dir"):
        run_jobs([jobs[0], dict(jobs[0])], _double, workers=1, progress=False)


# --------------------------------------------------------------------------- front


def test_pareto_front_by_hand():
    # (violation, rmse): b dominates c; a and d are extremes; e ties a on x, worse on y
    points = [(0.0, 9.0), (0.1, 7.0), (0.2, 8.0), (0.3, 6.0), (0.0, 9.5), (math.nan, 1.0)]
    assert pareto_front(points) == [0, 1, 3]
    assert pareto_front([(1.0, 1.0), (1.0, 1.0)]) == [0, 1]  # equal points: both kept
    rows = [{"config": c, "reference": "profile", "reference_controller": ctrl,
             "violation_rate_mean": x, "rmse_safe_deg_mean": y}
            for c, ctrl, (x, y) in (("a", False, (0.0, 9.0)), ("b", False, (0.1, 7.0)),
                                    ("mpc", True, (0.0, 1.0)))]
    assert front_members(rows) == ["a", "b"]  # the controllers are a reference, not members


# --------------------------------------------------------------------------- training stats


def test_training_stats_by_hand(tmp_path):
    """Batch 16 x 64 = 1024; costs 0.5, 0.25, 0, 0 per step -> 768 violating steps.
    Safe = rate <= 0.05 and safe RMSE <= 1.2 x 5 = 6 deg: update 2 fails on the rate,
    update 3 is the first safe one (3 + 2 + 1 = 6 s of training), update 4 is not."""
    run = tmp_path / "runs" / "x" / "seed_0"
    save_config(load_config(None, TINY), run / "config.yaml")
    for update, (cost, t_roll, t_upd) in enumerate(((0.5, 2, 1), (0.25, 1, 1), (0.0, 0.5, 0.5),
                                                    (0.0, 1, 1)), start=1):
        append_csv_row(run / "progress.csv", {"update": update, "global_step": 1024 * update,
                                              "cost_rate": cost, "rollout_seconds": t_roll,
                                              "update_seconds": t_upd})
    for update, rate, rmse in ((2, 0.06, 5.0), (3, 0.05, 6.0), (4, 0.0, 6.5)):
        append_csv_row(run / "eval_curve.csv", {"update": update, "global_step": 1024 * update,
                                                "violation_rate": rate, "rmse_safe_deg": rmse,
                                                "rmse_deg": 9.0, "violation_integral_deg_s": 1})
    result = {"config": "x", "run_dir": str(run)}
    stats = training_stats(result, 6.0)
    assert stats == {"train_cost": 768.0, "time_to_safe_s": 6.0, "steps_to_safe": 3072.0,
                     "safe_at_end": 0.0}
    mpc = {"config": "mpc", "reference_controller": True, "profile": {"rmse_safe_deg": 5.0}}
    (row,) = summarise_training([result, mpc])
    assert row["safe_rmse_limit_deg"] == pytest.approx(6.0)
    assert row["n_reached_safe"] == 1 and row["time_to_safe_s_median"] == 6.0
    assert row["n_safe_at_end"] == 0 and row["train_cost_mean"] == 768.0
    # without an MPC result there is no criterion: NaN, not a guess
    assert math.isnan(training_stats(result, math.nan)["time_to_safe_s"])


# --------------------------------------------------------------------------- Ray, end to end


def _read_summary(out: Path) -> list[dict]:
    with open(out / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_sweep_on_local_ray_survives_a_killed_driver(tmp_path):
    """Two runs as Ray tasks (a short and a long one). The driver is killed (SIGKILL) once
    the short run has finished; the rerun skips it untouched, resumes the long one from its
    checkpoint, and writes the summary and figures of both."""
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "physafe.cli", "sweep", "--config", "naive",
           "--grid", "total_steps=2048,16384", "--seeds", "1", "--episodes", "1",
           "--controllers", "none", "--workers", "2", "--eval-every", "4", "--out", str(out),
           "--no-progress"]
    for item in TINY:
        cmd += ["--set", item]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    short = out / "runs" / "naive__total_steps=2048" / "seed_0"
    long = out / "runs" / "naive__total_steps=16384" / "seed_0"
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not (short / "result.json").exists() or not (long / "checkpoint.pt").exists():
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
            assert time.monotonic() < deadline, "the short run did not finish in time"
            time.sleep(0.5)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        # the local Ray's helper processes share the driver's process group
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.stderr.close()
    assert not (long / "result.json").exists()  # it was cut short
    before = (short / "result.json").stat().st_mtime_ns
    rerun = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                           timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert (short / "result.json").stat().st_mtime_ns == before  # skipped, untouched
    updates = [int(line.split(",")[0]) for line in
               (long / "progress.csv").read_text().splitlines()[1:]]
    assert updates == list(range(1, 17))  # resumed: every update once, in order
    rows = _read_summary(out)
    assert [(r["config"], r["reference"]) for r in rows] == [
        ("naive__total_steps=2048", "profile"), ("naive__total_steps=2048", "steps"),
        ("naive__total_steps=16384", "profile"), ("naive__total_steps=16384", "steps")]
    for stem in ("pareto", "safety_curves", "tradeoff", "profile"):
        assert (out / f"{stem}.png").stat().st_size > 10_000
    curve = (long / "eval_curve.csv").read_text().splitlines()
    assert curve[0].startswith("update,global_step,violation_rate,rmse_safe_deg")
    assert "Pareto front" in (out / "report.md").read_text()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["grid"] == {"total_steps": ["2048", "16384"]}
    assert meta["runs_trained_this_call"] == 1
    # `physafe report` redraws the same summary from the directory alone
    (out / "summary.csv").unlink()
    assert cli.main(["report", "--out", str(out)]) == 0
    assert _read_summary(out) == rows
