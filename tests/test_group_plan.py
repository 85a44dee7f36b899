"""The seed-group planner (physafe.studies.sweep.group_jobs with workers): costs, the
makespan of the runner's first-free-worker dispatch, and the cuts, pinned by hand."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from physafe.config import ConfigError, builtin_config_path, load_config, to_task_kwargs
from physafe.envs import make_task
from physafe.studies.sweep import (
    balance,
    controller_cost,
    controller_jobs,
    group_cost,
    group_jobs,
    job_cost,
    makespan,
    plan_jobs,
    run_cost,
)


def test_makespan_first_free_worker_by_hand():
    # [5, 3, 3, 2] on 2 workers: A 5 | B 3 | B 3+3 = 6 | A 5+2 = 7
    assert makespan([5, 3, 3, 2], 2) == 7
    assert makespan([5, 3, 3, 2], 1) == 13
    assert makespan([2, 3, 3, 5], 2) == 8  # A 2 | B 3 | A 5 | B 8: the order counts


def test_job_cost_by_hand():
    naive = load_config(builtin_config_path("naive"))
    balanced = load_config(builtin_config_path("balanced"))
    assert naive.total_steps == balanced.total_steps == 1_000_000
    assert run_cost(naive) == 1.0
    assert run_cost(balanced) == pytest.approx(3.4)  # 1 + 0.8 * H, H = 3
    # naive, 10 seeds: 1M * (11 + 1 * 10) + a 1.6M compile + 10 evaluations of 130k
    assert job_cost(naive, 10) == pytest.approx(21e6 + 1.6e6 + 1.3e6)
    # balanced: 1M * (11 + 3.4 * 10) + 1.6M * 3.4 + 1.3M
    assert job_cost(balanced, 10) == pytest.approx(45e6 + 5.44e6 + 1.3e6)
    assert job_cost(balanced, 1) == pytest.approx(14.4e6 + 5.44e6 + 0.13e6)
    # the MPC: the 76 s profile once and 10 episodes of 300 steps, 450 per step
    task = make_task(**to_task_kwargs(naive.task))
    assert task.episode_steps == 300
    assert controller_cost("mpc", task, 10) == pytest.approx(450 * (760 + 3000))
    assert controller_cost("lqi", task, 3) == pytest.approx(30 * (760 + 900))


def test_balance_cuts_only_while_the_makespan_shrinks():
    naive = load_config(builtin_config_path("naive"))

    def piece(n, cost=None):
        return {"members": list(range(n)), "cfgs": [naive] * n, "label": "x",
                "cost": cost, "splittable": cost is None}

    # one group of 10 on 2 workers: 23.9M alone; cut at k seeds: (11 + k) + 1.6 + 0.13 k
    # and (21 - k) + 1.6 + 0.13 (10 - k) M side by side, shortest at k = 5: 18.25M each
    out = balance([piece(10)], 2)
    assert [len(p["members"]) for p in out] == [5, 5]
    assert out[0]["members"] == [0, 1, 2, 3, 4]
    # an unsplittable 30M job beside it decides the makespan whatever the cut: no cut
    out = balance([piece(1, 30e6), piece(10)], 2)
    assert [len(p["members"]) for p in out] == [1, 10]
    # a 10M job beside it on 3 workers: 23.9 -> 18.25 | 18.25 | 10 (a 4 | 6 cut: 19.38),
    # longest first
    out = balance([piece(10), piece(1, 10e6)], 3)
    assert [len(p["members"]) for p in out] == [5, 5, 1]
    # one worker: cutting only adds fixed cost
    assert [len(p["members"]) for p in balance([piece(10)], 1)] == [10]


def test_the_paper_protocol_plan_on_two_workers(tmp_path):
    """naive / balanced / overpenalised x 10 seeds, groups of 10, 2 workers; costs in M
    (job_cost): balanced 51.74, overpenalised 51.74, naive 23.9. Uncut: 51.74 | 51.74 |
    +23.9 = 75.64. Naive cut at k: 51.74 + (11 + k + 1.6 + 0.13 k) on one worker, the
    rest on the other: 69.99 at k = 5. Cutting further or cutting balanced lengthens it.
    Longest first, equal ones in plan order."""
    jobs = plan_jobs(tmp_path, ["naive", "balanced", "overpenalised"], 10)
    planned = group_jobs(tmp_path, jobs, 10, workers=2, mix=False)
    assert [Path(j["run_dir"]).name for j in planned] == [
        "balanced_seeds_0-9", "overpenalised_seeds_0-9", "naive_seeds_0-4", "naive_seeds_5-9"]
    # one worker, or no worker count (a cluster): no cut, plan order
    for workers in (1, None):
        assert [Path(j["run_dir"]).name
                for j in group_jobs(tmp_path, jobs, 10, workers, mix=False)] == [
            "naive_seeds_0-9", "balanced_seeds_0-9", "overpenalised_seeds_0-9"]
    with pytest.raises(ValueError, match="workers = 0"):
        group_jobs(tmp_path, jobs, 10, workers=0)


def test_the_plan_with_the_reference_controllers(tmp_path):
    """With the MPC (1.692M) and the LQI (0.1128M) planned beside them: at k = 5 the MPC
    lands on one worker after 69.99: 71.68. At k = 4 (naive 0-3: 17.12, naive 4-9: 19.38):
    51.74 + 19.38 = 71.12 | 51.74 + 17.12 + 1.692 + 0.1128 = 70.66: 71.12, the shortest
    (k = 6 ties with it, the earlier cut wins; k = 3: 72.24). The controllers start last,
    on the first free worker."""
    jobs = plan_jobs(tmp_path, ["naive", "balanced", "overpenalised"], 10)
    task_kwargs = to_task_kwargs(load_config(builtin_config_path("naive")).task)
    task = make_task(**task_kwargs)
    refs = [(job, controller_cost(job["controller"], task, 10))
            for job in controller_jobs(tmp_path, ("mpc", "lqi"), task_kwargs, 10)]
    planned = group_jobs(tmp_path, jobs, 10, workers=2, others=refs, mix=False)
    assert [Path(j["run_dir"]).name for j in planned] == [
        "balanced_seeds_0-9", "overpenalised_seeds_0-9", "naive_seeds_4-9", "naive_seeds_0-3",
        "mpc", "lqi"]
    # no balancing: the controllers after the groups, as given
    assert [Path(j["run_dir"]).name
            for j in group_jobs(tmp_path, jobs, 10, None, refs, mix=False)][-2:] \
        == ["mpc", "lqi"]


def test_the_mixed_protocol_plan_on_two_workers(tmp_path):
    """The paper's three differ only in lambda: with ``mix`` they share groups, seed-major
    (naive 0, balanced 0, overpenalised 0, naive 1, ...). Costs in M (group_cost: 11 +
    naive runs + 3.4 per lookahead run, a 5.44 compile with the lookahead in the graph,
    0.13 per evaluation): all 30 in one group 98.34; cut after 15 (5 naive, 10 lookahead):
    57.39 | 57.39, the MPC (1.692) after one of them: 59.08; after 16 (6 naive, 10
    lookahead: 58.52 | 4 naive, 10 lookahead: 56.26, + MPC + LQI: 58.07): 58.52, the
    shortest (after 14: 53.86 | 60.92; after 17: 62.05 | ...); a third group adds 11."""
    jobs = plan_jobs(tmp_path, ["naive", "balanced", "overpenalised"], 10)
    task_kwargs = to_task_kwargs(load_config(builtin_config_path("naive")).task)
    task = make_task(**task_kwargs)
    refs = [(job, controller_cost(job["controller"], task, 10))
            for job in controller_jobs(tmp_path, ("mpc", "lqi"), task_kwargs, 10)]
    cfgs = {name: load_config(builtin_config_path(name))
            for name in ("naive", "balanced", "overpenalised")}
    assert group_cost([cfgs["naive"]] * 6 + [cfgs["balanced"]] * 5
                      + [cfgs["overpenalised"]] * 5) == pytest.approx(58.52e6)
    assert group_cost([cfgs["naive"]] * 3) == pytest.approx(job_cost(cfgs["naive"], 3))
    planned = group_jobs(tmp_path, jobs, 30, workers=2, others=refs)
    assert [Path(j["run_dir"]).name for j in planned] == [
        "naive+balanced+overpenalised_seeds_0-5", "naive+balanced+overpenalised_seeds_5-9",
        "mpc", "lqi"]
    # cut seed-major, each group then listed configuration by configuration
    first, second = planned[0]["members"], planned[1]["members"]
    assert [(m["config"][0], m["seed"]) for m in first] == [("n", s) for s in range(6)] + [
        (c, s) for c in "bo" for s in range(5)]
    assert [(m["config"][0], m["seed"]) for m in second] == [("n", s) for s in range(6, 10)] \
        + [(c, s) for c in "bo" for s in range(5, 10)]
    # more runs than group_size: even groups in seed-major order, then balanced
    sizes = [len(j["members"]) for j in group_jobs(tmp_path, jobs, 10, workers=None)]
    assert sizes == [10, 10, 10]
    # configurations that differ in more than lambda keep their own groups
    jobs = plan_jobs(tmp_path / "h", ["balanced", "balanced_h6"], 2)
    assert sorted(Path(j["run_dir"]).name for j in group_jobs(tmp_path / "h", jobs, 30)) \
        == ["balanced_h6_seeds_0-1", "balanced_seeds_0-1"]


def test_a_started_group_keeps_its_seeds_whatever_the_plan(tmp_path):
    jobs = plan_jobs(tmp_path, ["naive"], 10)
    for job in jobs[:3]:  # seeds 0-2 were started in one group (an earlier plan)
        Path(job["run_dir"]).mkdir(parents=True)
        (Path(job["run_dir"]) / "group.json").write_text(json.dumps({"seeds": [0, 1, 2]}))
    planned = group_jobs(tmp_path, jobs, 10, workers=2)
    names = sorted(Path(j["run_dir"]).name for j in planned)
    assert "naive_seeds_0-2" in names
    assert all(m["seed"] > 2 for j in planned if j["run_dir"].endswith(("3-6", "7-9",
                                                                         "3-9"))
               for m in j["members"])
    assert sum(len(j["members"]) for j in planned if "members" in j) + sum(
        "members" not in j for j in planned) == 10
    # the plan holds only seeds 0-1 of that group: refused, naming the group
    with pytest.raises(ConfigError, match=r"group \[naive:0, naive:1, naive:2\]"):
        group_jobs(tmp_path, jobs[:2], 10, workers=2)
