"""Model vs plant in the experiments: safety.model_params, --init-from, plant records,
physafe evaluate --model-params/--mismatch and the robustness job (tiny budgets).

Independent checks: the lookahead's model read back against the params.yaml written by
hand; a fine-tuned run's starting weights compared tensor by tensor with the source run;
the robustness summary's mean/std recomputed from the per-plant results by hand.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from physafe.cli import main
from physafe.config import ConfigError, load_config
from physafe.dynamics import Aero2Params
from physafe.identification import save_params_yaml
from physafe.training import build_env, build_policy, build_safety, train

SMALL = ["ppo.num_envs=16", "ppo.num_steps=32", "ppo.num_minibatches=2",
         "ppo.update_epochs=2", "task.episode_seconds=2.0", "safety.lam=150",
         "total_steps=1024"]


@pytest.fixture(scope="module")
def source_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("src") / "run"
    train(load_config(None, SMALL + ["ppo.normalize_obs=true"]), run, progress=False)
    return run


def test_model_params_choose_the_lookahead_model_not_the_plant(tmp_path):
    model = Aero2Params().replace(Kpp=3e-4, Dp=2e-3)
    save_params_yaml(model, tmp_path / "params.yaml")
    cfg = load_config(None, SMALL + [f"safety.model_params={tmp_path / 'params.yaml'}",
                                     "task.mismatch=mild", "task.mismatch_seed=4"])
    env = build_env(cfg)
    look = build_safety(cfg, env)
    assert look.params == model
    assert env.params != model and env.params != Aero2Params()  # the drawn plant
    bad = load_config(None, SMALL + [f"safety.model_params={tmp_path / 'nope.yaml'}"])
    with pytest.raises(ConfigError, match="safety.model_params.*not found"):
        build_safety(bad, env)


def test_run_directory_records_plant_and_model(tmp_path):
    save_params_yaml(Aero2Params().replace(K=18.0), tmp_path / "m.yaml")
    cfg = load_config(None, SMALL + ["task.mismatch=moderate", "task.mismatch_seed=2",
                                     f"safety.model_params={tmp_path / 'm.yaml'}"])
    train(cfg, tmp_path / "run", progress=False)
    record = json.loads((tmp_path / "run" / "plant.json").read_text())
    assert record["plant"]["mismatch"] == "moderate"
    assert record["plant"]["params"] == dataclasses.asdict(build_env(cfg).plant.params)
    assert record["model_params"]["K"] == 18.0


def test_init_from_starts_from_the_source_policy(tmp_path, source_run):
    cfg = load_config(None, SMALL + ["ppo.normalize_obs=true", f"init_from={source_run}",
                                     "seed=3"])
    from physafe.training import init_policy_from

    policy = build_policy(cfg, 10, 2)
    init_policy_from(policy, source_run)
    saved = torch.load(source_run / "policy.pt", weights_only=False)["state_dict"]
    for k, v in policy.state_dict().items():
        assert torch.equal(v, saved[k]), k
    assert main(["train", "--out", str(tmp_path / "ft"), "--no-progress", "--init-from",
                 str(source_run)] + sum((["--set", s] for s in SMALL + [
                     "ppo.normalize_obs=true"]), [])) == 0
    assert load_config(tmp_path / "ft" / "config.yaml").init_from == str(source_run)
    wrong = load_config(None, SMALL + ["ppo.hidden_sizes=[8]", f"init_from={source_run}"])
    with pytest.raises(ConfigError, match="init_from.*does not fit"):
        train(wrong, tmp_path / "wrong", progress=False)
    with pytest.raises(ConfigError, match="no policy.pt"):
        train(load_config(None, SMALL + [f"init_from={tmp_path}"]), tmp_path / "x",
              progress=False)


def test_evaluate_lqi_with_model_params_on_a_plant(tmp_path):
    save_params_yaml(Aero2Params(), tmp_path / "params.yaml")
    out = tmp_path / "ev"
    assert main(["evaluate", "lqi", "--reference", "steps", "--episodes", "1", "--out",
                 str(out), "--model-params", str(tmp_path / "params.yaml"), "--mismatch",
                 "mild", "--mismatch-seed", "1"]) == 0
    result = json.loads((out / "eval.json").read_text())
    assert result["plant"]["mismatch"] == "mild" and result["plant"]["mismatch_seed"] == 1
    assert result["model_params"].endswith("params.yaml")


def test_robustness_job_and_summary(tmp_path, source_run):
    from physafe.studies.robustness import robustness, robustness_job, summarise

    runs = tmp_path / "reproduction"
    (runs / "runs" / "small").mkdir(parents=True)
    (runs / "runs" / "small" / "seed_0").symlink_to(source_run)
    out = tmp_path / "robustness"
    # through the one runner, in this process (workers=1: no Ray start-up in the suite)
    summary = robustness(out, runs=runs, levels=("mild",), plants=1, configs=("small",),
                         seeds=1, mpc=False, workers=1, identify_seconds=20.0,
                         progress=False)
    job_dir = out / "jobs" / "mild_plant0"
    results = [json.loads((job_dir / "result.json").read_text())]
    assert (job_dir / "identified" / "params.yaml").exists()
    assert summary["jobs"] == 1 and (out / "table.md").exists()
    job = {"level": "mild", "plant_seed": 0, "policies": [], "mpc": False,
           "identify_seconds": 20.0, "out": str(job_dir), "run_dir": str(job_dir)}
    again = robustness_job(job)
    assert again == results[0]  # finished jobs are skipped
    fake = json.loads(json.dumps(results[0]))  # a second plant, by hand
    fake["rows"][0]["violation_rate"] = results[0]["rows"][0]["violation_rate"] + 0.2
    (row,) = summarise([results[0], fake])
    v = results[0]["rows"][0]["violation_rate"]
    assert row["violation_rate_mean"] == pytest.approx(v + 0.1)
    assert row["violation_rate_std"] == pytest.approx(0.1) and row["n"] == 2
    assert row["violation_rate_max"] == pytest.approx(v + 0.2)
    assert 0.0 <= results[0]["rows"][0]["predicted_violation_rate"] <= 1.0
    assert results[0]["plant"]["mismatch"] == "mild"


def test_screen_skips_nothing_for_effects_it_does_not_cover():
    from physafe.safety.screen import could_violate

    x0 = torch.zeros(3, 4, dtype=torch.float64)  # at rest: the nominal screen skips these
    p = Aero2Params()
    assert not could_violate(x0, p, 0.1, 5, 3, 0.5).any()
    for change in ({"K1_scale": 1.1}, {"tau1_scale": 0.9}, {"Dc": 1e-4}):
        assert could_violate(x0, p.replace(**change), 0.1, 5, 3, 0.5).all()


@pytest.mark.slow
def test_robustness_plans_one_none_plant_and_mpc_plants(tmp_path, source_run):
    from physafe.studies.robustness import robustness

    runs = tmp_path / "reproduction"
    (runs / "runs" / "small").mkdir(parents=True)
    (runs / "runs" / "small" / "seed_0").symlink_to(source_run)
    out = tmp_path / "rob"
    summary = robustness(out, runs=runs, levels=("none", "mild"), plants=2,
                         configs=("small",), seeds=1, mpc=False, mpc_plants=0, workers=1,
                         progress=False)
    # none is the model itself: one plant; mpc_plants=0: no identification anywhere
    assert summary["jobs"] == 3
    assert sorted(p.name for p in (out / "jobs").iterdir()) == [
        "mild_plant0", "mild_plant1", "none_plant0"]
    assert not any((out / "jobs").glob("*/identified"))
    with pytest.raises(ValueError, match="mpc_plants = -1"):
        robustness(out, runs=runs, levels=("mild",), plants=1, configs=("small",),
                   mpc_plants=-1, workers=1, progress=False)
    with pytest.raises(ValueError, match="identify_seconds = 0"):
        robustness(out, runs=runs, levels=("mild",), plants=1, configs=("small",),
                   identify_seconds=0, workers=1, progress=False)
    # the CLI hands --identify-seconds to the plant's identification experiment (10 Hz)
    cli_out = tmp_path / "rob_cli"
    assert main(["robustness", "--runs", str(runs), "--out", str(cli_out), "--levels", "mild",
                 "--plants", "1", "--configs", "small", "--seeds", "1", "--no-mpc",
                 "--identify-seconds", "15", "--workers", "1", "--no-progress"]) == 0
    record = (cli_out / "jobs" / "mild_plant0" / "identified" / "experiment.csv").read_text()
    assert record.splitlines()[-1].startswith("14.900000,")


@pytest.mark.slow
def test_finetune_cli_identified_vs_nominal(tmp_path, source_run):
    from physafe.evaluation.policy import load_policy
    from physafe.evaluation.rollout import evaluate
    from physafe.studies.finetune import finetune_study

    out = tmp_path / "ft"
    small = [s for s in SMALL if not s.startswith("total_steps")] + ["ppo.normalize_obs=true"]
    assert main(["finetune", "--init-from", str(source_run), "--out", str(out), "--level",
                 "mild", "--plant-seed", "2", "--steps", "512", "--identify-seconds", "20",
                 "--workers", "1", "--no-progress"]
                + sum((["--set", s] for s in small), [])) == 0
    job = out / f"{source_run.parent.name}_{source_run.name}"
    ident = load_config(job / "identified" / "run" / "config.yaml")
    nominal = load_config(job / "nominal" / "run" / "config.yaml")
    assert ident.safety.model_params == str((out / "identified" / "params.yaml").resolve())
    assert nominal.safety.model_params is None
    for cfg in (ident, nominal):  # same plant, same budget, from the same policy
        assert (cfg.task.mismatch, cfg.task.mismatch_seed) == ("mild", 2)
        assert cfg.total_steps == 512 and cfg.init_from == str(source_run)
    before = json.loads((job / "before" / "result.json").read_text())
    # the 'before' row is the source policy evaluated directly on the nominal plant
    metrics, _ = evaluate(load_policy(source_run),
                          {"episode_seconds": 2.0}, reference="profile")
    assert before["nominal_plant"]["violation_rate"] == pytest.approx(
        metrics["violation_rate"])
    table = (out / "table.md").read_text()
    assert "fine-tuned, identified model | 1 |" in table
    assert "fine-tuned, nominal model | 1 |" in table
    with pytest.raises(ValueError, match="steps = 0: must be an integer >= 1"):
        finetune_study(out, [str(source_run)], steps=0)
    with pytest.raises(ValueError, match="level = 'none'"):
        finetune_study(out, [str(source_run)], level="none")
    assert main(["finetune", "--out", str(out)]) == 2  # neither --runs nor --init-from


def test_robustness_shield_rows_keep_the_nominal_plant_inside_the_limit(tmp_path, source_run):
    from physafe.identification.fit import FitResult
    from physafe.identification.run import _summary
    from physafe.studies.robustness import markdown_table, shield_rows, summarise

    # an identified model as identify writes it (params.yaml + fit.json), small errors
    model = Aero2Params().replace(Kpp=2.2e-4, v_deadzone=0.2)
    ident = tmp_path / "identified"
    ident.mkdir()
    save_params_yaml(model, ident / "params.yaml", "test")
    stderr = {"Kpp": 2e-6, "v_deadzone": 0.005}
    fit = FitResult(params=model, start=Aero2Params(), fitted=tuple(stderr),
                    estimate={k: getattr(model, k) for k in stderr}, stderr=stderr,
                    noise={}, condition_number=1.0, warnings=[], iterations=1, windows=1)
    (ident / "fit.json").write_text(json.dumps(_summary(fit, None)))
    job = {"policies": [{"config": "small", "seed": 0, "run_dir": str(source_run)}],
           "shield_margin_deg": 0.5}
    plant = {"mismatch": "none", "mismatch_seed": 0}
    rows = shield_rows(job, plant, ident, (0.0, 0.0, 0.0, 0.0))
    assert [r["controller"] for r in rows] == ["small + shield (nominal)",
                                               "small + shield (identified)"]
    for r in rows:
        # the nominal plant is the nominal shield's model: never beyond the limit
        assert r["violation_rate"] == 0.0 and 0.0 <= r["intervention_rate"] <= 1.0
        assert r["max_abs_theta_deg"] <= 30.0
    # noisy sensors: the EKF shield's rows join, labelled
    noisy = shield_rows(job, plant, ident, (0.003, 0.017, 2.0, 2.0))
    assert [r["controller"] for r in noisy] == ["small + shield (nominal)",
                                                "small + shield (identified)",
                                                "small + shield (identified, EKF)"]
    assert noisy[2]["violation_rate"] == 0.0
    nominal_only = shield_rows(job, plant, None, None)  # no identification on this plant
    assert [r["controller"] for r in nominal_only] == ["small + shield (nominal)"]
    assert nominal_only[0] == rows[0]  # the same shield, the same numbers
    table = markdown_table(summarise([{"level": "none", "rows": rows}]))
    assert "intervention rate" in table.splitlines()[0]
    assert f"{rows[0]['intervention_rate']:.3f} ± 0.000" in table
