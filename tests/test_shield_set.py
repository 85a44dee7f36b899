"""The shield study's goal check (physafe.studies.shield_set.goal_lines) by value, on plants
written out by hand."""

import pytest

from physafe.studies.shield_set import IDENTIFIED, IDENTIFIED_EKF, goal_lines


def _row(controller, shield, viol, rmse, seed):
    return {"controller": controller, "shield": shield, "violation_rate": viol,
            "rmse_safe_deg": rmse, "seed": seed}


def test_goal_lines_by_value():
    plants = [
        {"level": "moderate", "seed": 100, "truth_inside_all": True,
         "terminal_covers_noise": True, "rows": [
            _row("policy naive", IDENTIFIED, 0.0, 8.4, 100),
            _row("lqi", IDENTIFIED, 0.0, 12.0, 100),
            _row("mpc (identified)", "none", 0.0, 8.0, 100)]},
        {"level": "moderate", "seed": 101, "truth_inside_all": True, "rows": [
            _row("policy naive", IDENTIFIED, 0.0, 8.8, 101),
            _row("lqi", IDENTIFIED, 0.01, 12.0, 101),
            _row("lqi", "nominal + margin", 0.2, 12.0, 101),  # not the identified shield
            _row("mpc (identified)", "none", 0.0, 8.0, 101)]},
        {"level": "severe", "seed": 100, "truth_inside_all": False, "rows": [
            _row("policy naive", IDENTIFIED, 0.05, 12.0, 100),
            _row("mpc (identified)", "none", 0.0, 10.0, 100)]},
    ]
    lines = goal_lines(plants)
    moderate = next(x for x in lines if x.startswith("- moderate"))
    severe = next(x for x in lines if x.startswith("- severe"))
    # (8.4 / 8 + 8.8 / 8) / 2 = 1.075 (1.0750000000000002 in floats) <= 1.1;
    # plant 101 violates (the LQI at 0.01)
    assert moderate == ("- moderate: 2 plants; plants with a violation under any controller: "
                        "1 [101]; truth inside the identified set on 2/2 (violating among "
                        "those: 1); policy naive shielded RMSE / MPC 1.08 (met at 1.1x); "
                        "terminal set invariant over the state box on 1/2")
    # 12 / 10 = 1.2; the violating plant's truth lies outside the set
    assert severe == ("- severe: 1 plants; plants with a violation under any controller: 1 "
                      "[100]; truth inside the identified set on 0/1 (violating among those: "
                      "0); policy naive shielded RMSE / MPC 1.20 (not met at 1.1x); terminal "
                      "set invariant over the state box on 0/1")
    assert "Goals (identified + EKF):" not in lines  # no rows of it


def test_goal_lines_of_the_ekf_shield_by_value():
    def ekf(viol, rmse, seed, inside):
        return {**_row("policy naive", IDENTIFIED_EKF, viol, rmse, seed),
                "estimate_inside_rate": inside}

    plants = [
        {"level": "severe", "seed": 100, "truth_inside_all": True,
         "terminal_covers_noise": False, "terminal_covers_noise_ekf": True, "rows": [
             _row("policy naive", IDENTIFIED, 0.0, 20.0, 100), ekf(0.0, 11.0, 100, 1.0),
             _row("mpc (identified)", "none", 0.0, 10.0, 100)]},
        {"level": "severe", "seed": 101, "truth_inside_all": True,
         "terminal_covers_noise": False, "terminal_covers_noise_ekf": False, "rows": [
             _row("policy naive", IDENTIFIED, 0.0, 10.0, 101), ekf(0.0, 10.0, 101, 0.9975),
             _row("mpc (identified)", "none", 0.0, 10.0, 101)]}]
    lines = goal_lines(plants)
    at = lines.index("Goals (identified + EKF):")
    assert lines.index("Goals (identified + uncertainty):") < at
    # (11 / 10 + 10 / 10) / 2 = 1.05; the box held on 0.9975 of plant 101's steps
    assert lines[at + 2] == (
        "- severe: 2 plants; plants with a violation under any controller: 0 ; truth inside "
        "the identified set on 2/2 (violating among those: 0); policy naive shielded RMSE / "
        "MPC 1.05 (met at 1.1x); true state inside the certified box around the estimate on "
        "at least 0.9975 of the steps (every row); terminal set invariant over the state box "
        "on 1/2")
    assert lines[lines.index("Goals (identified + uncertainty):") + 2].endswith(
        "MPC 1.50 (not met at 1.1x); terminal set invariant over the state box on 0/2")


def test_shield_training_table_by_value():
    from physafe.studies.shield_training import summary_markdown

    def row(variant, seed, viol_steps, secs, **kw):
        base = {"plant": "nominal", "variant": variant, "seed": seed,
                "violating_steps": viol_steps, "train_seconds": secs,
                "bare_violation_rate": 0.1, "bare_rmse_safe_deg": 9.0,
                "shield_violation_rate": 0.0, "shield_max_abs_theta_deg": 29.9,
                "shield_rmse_safe_deg": 9.5, "shield_intervention_rate": 0.2}
        return base | kw

    rows = [row("unshielded", 0, 100.0, 10.0), row("unshielded", 1, 300.0, 20.0),
            row("shielded", 0, 0.0, 12.0), row("shielded", 1, 0.0, 30.0),
            row("shielded (EKF)", 0, 0.0, 15.0)]
    lines = summary_markdown(rows, "fast", 4096).splitlines()
    unshielded = next(x for x in lines if "| unshielded |" in x)
    shielded = next(x for x in lines if "| shielded |" in x)
    # violating steps 200 ± 100; per-seed time ratios 1.2 and 1.5: 1.35 ± 0.15
    assert unshielded.startswith("| nominal | unshielded | 2 | 200 ± 1e+02 | 15 ± 5 | 1 ± 0 |")
    assert shielded.startswith("| nominal | shielded | 2 | 0 ± 0 | 21 ± 9 | 1.35 ± 0.15 |")
    ekf = next(x for x in lines if "| shielded (EKF) |" in x)  # seed 0 alone: 15 / 10
    assert ekf.startswith("| nominal | shielded (EKF) | 1 | 0 ± 0 | 15 ± 0 | 1.5 ± 0 |")


TINY = ("ppo.num_envs=1", "ppo.num_steps=64", "ppo.num_minibatches=2", "ppo.update_epochs=1",
        "compile=false", "task.episode_seconds=3.0")


def test_shield_training_study_in_seed_groups(tmp_path):
    import json

    import torch
    import yaml

    from physafe.io import read_csv_rows
    from physafe.studies.shield_training import run_study

    out = tmp_path / "study"
    result = run_study(out, "naive", seeds=2, steps=128, extra=TINY, group=True,
                       only="nominal")
    rows = {(r["variant"], r["seed"]): r for r in result["rows"]}
    assert sorted(rows) == [("shielded", 0), ("shielded", 1), ("unshielded", 0),
                            ("unshielded", 1)]
    assert not (out / "identified").exists()  # the mismatched plant was not asked for
    for variant in ("unshielded", "shielded"):
        ck = torch.load(out / "groups" / "nominal" / variant / "checkpoint.pt",
                        weights_only=False)
        assert ck["seeds"] == [0, 1]
        # the group's time, shared equally (its progress rows' rollout + update seconds)
        progress = [read_csv_rows(out / "runs" / "nominal" / variant / f"seed_{seed}"
                                  / "progress.csv") for seed in (0, 1)]
        assert progress[0][0]["update_seconds"] == progress[1][0]["update_seconds"]
        assert rows[(variant, 0)]["train_seconds"] == pytest.approx(
            sum(r["rollout_seconds"] + r["update_seconds"] for r in progress[0]), rel=1e-12)
        assert rows[(variant, 0)]["wall_seconds"] == rows[(variant, 1)]["wall_seconds"] > 0
        for seed in (0, 1):
            meta = yaml.safe_load((out / "runs" / "nominal" / variant / f"seed_{seed}"
                               / "config.yaml").read_text())
            assert meta["seed"] == seed and meta["shield"]["enabled"] == (variant == "shielded")
    assert not (out / "shield_training.md").exists()  # --only writes no table
    stamp = (out / "groups" / "nominal" / "shielded" / "checkpoint.pt").stat().st_mtime_ns
    again = run_study(out, "naive", seeds=2, steps=128, extra=TINY, group=True, only="nominal")
    assert json.dumps(again["rows"]) == json.dumps(result["rows"])  # read back (NaN-equal)
    assert (out / "groups" / "nominal" / "shielded" / "checkpoint.pt").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="only = 'both'"):
        run_study(out, "naive", seeds=2, only="both")


def test_truth_inside_uses_the_certified_ranges(tmp_path):
    import json

    from physafe.studies.shield_set import truth_inside

    rows = [
        # |0.0110 - 0.0100| = 1e-3 <= 3 * 4e-4 = 1.2e-3: inside
        {"name": "Ksp", "estimate": 0.0110, "stderr": 4e-4, "true": 0.0100},
        # |2.0e-4 - 3.5e-4| = 1.5e-4 > 3 * 4e-5 = 1.2e-4: outside
        {"name": "Kpp", "estimate": 2.0e-4, "stderr": 4e-5, "true": 3.5e-4},
        # found absent: no standard error; the truth (0) lies in [0, 1e-3]
        {"name": "v_deadzone", "estimate": 0.0, "stderr": float("nan"), "true": 0.0,
         "at_bound": True, "absent_range": [0.0, 1e-3]},
        # found absent, but the truth (0.98) lies outside [0.999, 1]
        {"name": "reverse_thrust_ratio", "estimate": 1.0, "stderr": float("nan"),
         "true": 0.98, "at_bound": True, "absent_range": [0.999, 1.0]},
        {"name": "K", "estimate": 20.0, "stderr": 0.1},  # no truth (recorded data): left out
    ]
    path = tmp_path / "fit.json"
    path.write_text(json.dumps({"parameters": rows}))
    assert truth_inside(path) == {"Ksp": True, "Kpp": False, "v_deadzone": True,
                                  "reverse_thrust_ratio": False}


def test_take_earlier_writes_only_the_missing_plants(tmp_path):
    import json

    from physafe.studies.shield_set import take_earlier

    out = tmp_path / "set"
    (out / "plants").mkdir(parents=True)
    mine = {"level": "severe", "seed": 108, "rows": ["measured now"]}
    (out / "plants" / "severe_108.json").write_text(json.dumps(mine))
    earlier = tmp_path / "shield_set.json"
    plants = [{"level": "mild", "seed": 100, "rows": ["a"]},
              {"level": "severe", "seed": 108, "rows": ["refused"]}]
    earlier.write_text(json.dumps({"margin_deg": 0.1, "plants": plants}))
    assert take_earlier(out, earlier) == ["mild_100"]
    assert json.loads((out / "plants" / "mild_100.json").read_text()) == \
        {"level": "mild", "seed": 100, "rows": ["a"], "from": "shield_set.json"}
    # the plant measured now is kept
    assert json.loads((out / "plants" / "severe_108.json").read_text()) == mine
    assert take_earlier(out, earlier) == []  # a second call adds nothing
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="--earlier .*bad.json: expected a shield_set.json"):
        take_earlier(out, bad)


def test_per_plant_table_rows_by_value():
    from physafe.studies.shield_set import summary_markdown

    mpc = dict(_row("mpc (identified)", "none", 0.0, 8.0, 100), max_abs_theta_deg=29.0)
    plants = [
        {"level": "severe", "seed": 100, "rows": [mpc], "truth_inside_all": True,
         "truth_inside": {"kf": True}, "delay_steps": 1, "tube_theta_deg_max": 9.4705,
         "thrust": "quadratic", "common_mode_seconds": 30.0, "experiment_peak_deg": 23.24,
         "terminal_covers_noise": False, "terminal_covers_noise_ekf": True},
        {"level": "mild", "seed": 100, "rows": [dict(mpc, seed=100)],
         "truth_inside_all": False, "truth_inside": {"Kpp": True, "Dc": False},
         "delay_steps": 0, "tube_theta_deg_max": 3.87, "thrust": "linear",
         "from": "shield_set.json", "recheck": {"same_shield": True}},
    ]
    lines = summary_markdown(plants, 0.1).splitlines()
    assert "| severe | 100 | 23.2 | quadratic (+30 s common mode) | True | - | 1 | 9.47 | " \
        "no / yes | this run |" in lines
    # a plant measured before the EKF shield (neither field stored)
    assert "| mild | 100 | - | linear | False | Dc | 0 | 3.87 | - / - | shield_set.json; " \
        "same shield now: yes |" in lines


def test_a_stale_plant_is_named_and_left_out_of_means_and_goals():
    from physafe.studies.shield_set import summary_markdown

    def plant(seed, violation, same):
        mpc = dict(_row("mpc (identified)", "none", 0.0, 8.0, seed), max_abs_theta_deg=29.0)
        shielded = dict(_row("lqi", IDENTIFIED, violation, 9.0, seed), max_abs_theta_deg=29.0,
                        intervention_rate=0.1)
        return {"level": "mild", "seed": seed, "rows": [mpc, shielded],
                "truth_inside_all": True, "truth_inside": {"Kpp": True}, "delay_steps": 0,
                "tube_theta_deg_max": 3.0, "from": "shield_set.json",
                "recheck": {"same_shield": same}}

    lines = summary_markdown([plant(100, 0.0, True), plant(101, 0.5, False)], 0.1)
    lines = lines.splitlines()
    assert any(line.startswith("Left out of the means and the goals: 1 plants") and
               line.endswith(": mild 101.") for line in lines)
    # the mean is plant 100's alone (violation 0.0, not 0.25); the goals see no violation
    assert f"| mild | lqi | {IDENTIFIED} | 1 | 0.0000 (0.0000) | 29.00 (29.00) | 0.100 | " \
        "9.00 | 1.12 |" in lines
    assert any("mild: 1 plants; plants with a violation under any controller: 0" in line
               for line in lines)
    # both plants stay in the per-plant table
    assert sum(line.startswith("| mild | 10") for line in lines) == 2


def test_an_undetermined_parameter_is_a_recorded_refusal(tmp_path):
    import json

    from physafe.dynamics import Aero2Params
    from physafe.envs import make_task
    from physafe.identification.params_io import save_params_yaml
    from physafe.studies.shield_set import TASK, make_shields_or_refusal

    model = Aero2Params(Kpp=2.4e-4)
    save_params_yaml(model, tmp_path / "params.yaml", "test", 0)
    rows = [{"name": "Kpp", "estimate": model.Kpp, "stderr": float("inf")}]
    (tmp_path / "fit.json").write_text(json.dumps({"parameters": rows, "noise": {}}))
    shields, refusal = make_shields_or_refusal(tmp_path, make_task(**TASK), (0.0,) * 4, 0.1)
    assert list(shields) == ["nominal + margin"]
    assert "Kpp.stderr = inf" in refusal
