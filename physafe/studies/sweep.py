"""``physafe sweep``: configurations x a grid of config values x seeds, on the runner.

``--grid safety.lam=0,10,30 --grid safety.horizon=3,6`` crosses every value of every key
(3 x 2 settings) with every configuration and seed. A setting's runs live in
``runs/<config>__<key>=<value>__.../seed_<k>/`` (the configuration's own name when the grid
is empty, as in ``physafe reproduce``, which is this sweep over the paper's
configurations). Every key and value is checked on every configuration before any run
starts; the output directory's summary, report and figures (the Pareto front among them)
describe every run in it.
"""

from __future__ import annotations

import itertools
import json
import os
import time
from pathlib import Path

from physafe.config import (
    ConfigError,
    config_to_dict,
    load_config,
    to_task_kwargs,
)
from physafe.envs import make_task
from physafe.studies.jobs import config_key, resolve_config_path, run_job
from physafe.studies.runner import is_finished, run_jobs

REFERENCE_CONTROLLERS = ("mpc", "lqi")
RESERVED_KEYS = ("seed", "name")  # seeds come from --seeds; the name labels the config


def _split_values(text: str) -> list[str]:
    """``0,10,[64, 64]`` -> ['0', '10', '[64, 64]'] (commas inside brackets kept)."""
    values, depth, current = [], 0, ""
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            values.append(current.strip())
            current = ""
        else:
            current += ch
    values.append(current.strip())
    return values


def parse_grid(items) -> dict[str, list[str]]:
    """``["safety.lam=0,10", ...]`` -> {"safety.lam": ["0", "10"], ...} (values as text).

    Raises :class:`ConfigError` on a malformed item, an empty value, a repeated key or
    value, or a reserved key (``seed``: use ``--seeds``).
    """
    grid: dict[str, list[str]] = {}
    for item in items or ():
        key, sep, text = str(item).partition("=")
        key = key.strip()
        if not sep or not key or not text.strip():
            raise ConfigError(f"--grid {item!r}: expected KEY=V1,V2,... with a dotted config "
                              "key, e.g. safety.lam=0,10,150")
        if key in RESERVED_KEYS:
            raise ConfigError(f"--grid {key}: not a grid key (seeds: --seeds; the name "
                              "labels the configuration)")
        if key in grid:
            raise ConfigError(f"--grid {key}: given twice")
        values = _split_values(text)
        if any(not v for v in values) or len(set(values)) != len(values):
            raise ConfigError(f"--grid {item!r}: values must be non-empty and distinct")
        grid[key] = values
    return grid


def grid_settings(grid: dict[str, list[str]]) -> list[dict[str, str]]:
    """Every combination of the grid's values ([{}] for an empty grid)."""
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*grid.values())]


def setting_label(config: str, setting: dict[str, str]) -> str:
    """Directory name of a setting: ``balanced__safety.lam=10__safety.horizon=3``."""
    parts = [config] + [f"{k}={v}" for k, v in setting.items()]
    label = "__".join(parts)
    bad = sorted(set(label) & set('/\\:*?"<>| '))
    if bad:
        raise ConfigError(f"setting {label!r}: characters {bad} cannot be used in a "
                          "directory name; give the value another way")
    return label


def _check_existing_run(run_dir: Path, cfg) -> None:
    """Refuse to reuse (or resume) a run trained with another configuration.

    Without this, a completed run (``result.json``) would be skipped whatever the
    configuration asked for now, e.g. after a change of ``--set`` or ``--quick``.
    """
    path = run_dir / "config.yaml"
    if path.exists() and config_to_dict(load_config(path)) != config_to_dict(cfg):
        raise ConfigError(f"{run_dir} holds a run with a different configuration than the "
                          "one asked for now; rerun with the same configurations and --set "
                          "items, or choose another --out")


def plan_jobs(out: Path, configs, seeds: int, overrides=(), eval_episodes: int = 10,
              grid: dict[str, list[str]] | None = None, eval_every: int | None = None,
              config_overrides: dict[str, list[str]] | None = None) -> list[dict]:
    """One job per (configuration, grid setting, seed); every config is validated first.

    ``config_overrides`` maps a configuration to the ``--set`` items used for it instead of
    ``overrides`` (``reproduce --quick`` shortens some configurations only).

    Raises :class:`ConfigError` (naming the key) before anything is written if any
    combination is invalid.
    """
    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
        raise ValueError(f"seeds = {seeds!r}: must be an integer >= 1")
    if eval_every is not None and (not isinstance(eval_every, int) or eval_every < 1):
        raise ValueError(f"eval_every = {eval_every!r}: must be an integer >= 1 (updates)")
    settings = grid_settings(grid or {})
    jobs = []
    for name in configs:
        path = resolve_config_path(name)
        base = (config_overrides or {}).get(name, overrides)
        for setting in settings:
            items = [*base, *(f"{k}={v}" for k, v in setting.items())]
            try:
                load_config(path, items)
            except ConfigError as err:
                where = f" (grid setting {setting})" if setting else ""
                raise ConfigError(f"{config_key(name)}{where}: {err}") from None
            label = setting_label(config_key(name), setting)
            for seed in range(seeds):
                run_dir = out / "runs" / label / f"seed_{seed}"
                _check_existing_run(run_dir, load_config(path, [*items, f"seed={seed}"]))
                job = {"config": label, "config_path": str(path), "seed": seed,
                       "overrides": items, "eval_episodes": eval_episodes,
                       "run_dir": str(run_dir)}
                if setting:
                    job["grid"] = dict(setting)
                if eval_every:
                    job["eval_every"] = eval_every
                jobs.append(job)
    return jobs


# Planning constants of group_jobs (relative costs, not timings: they only decide how the
# seeds are cut into groups and in which order the jobs start). The unit is one step of
# one naive run in a seed group (~26 us on the 2-core development machine). Measured in
# the paper's protocol from a fresh clone (`make reproduce`, cold compile cache; the
# progress rows' timings): an update (2,048 steps) of a group of m seeds costs about
# a + b * m, the rollout's ~0.5 s being most of a (a = GROUP_FIXED_RUNS runs' worth of b;
# naive b ~0.053 s); the lookahead adds about LOOKAHEAD_COST_PER_STEP per unrolled step to
# a run's b (balanced: ~0.18 s); compiling a group (the env step with the policy, the
# minibatch step) costs about COMPILE_RUN_STEPS run-steps (~40 s naive, ~140 s with the
# lookahead, scaled by its run cost), evaluating a trained run EVAL_RUN_STEPS (~3.5 s), a
# reference controller CONTROLLER_STEP_COST per evaluation step (the MPC ~12 ms).
GROUP_FIXED_RUNS = 11.0
LOOKAHEAD_COST_PER_STEP = 0.8
COMPILE_RUN_STEPS = 1_600_000
EVAL_RUN_STEPS = 130_000
CONTROLLER_STEP_COST = {"mpc": 450.0, "lqi": 30.0}


def run_cost(cfg) -> float:
    """Relative cost of one step of one run of ``cfg`` in a seed group (naive = 1)."""
    lookahead = cfg.safety.lam > 0 or cfg.adaptive.enabled
    steps = cfg.safety.horizon + (cfg.safety.brake_steps if cfg.safety.terminal == "braking"
                                  else 0)  # the braking terminal unrolls brake_steps more
    return 1.0 + (LOOKAHEAD_COST_PER_STEP * steps if lookahead else 0.0)


def job_cost(cfg, size: int) -> float:
    """Relative cost of training and evaluating ``size`` seeds of ``cfg`` in one job
    (alone: size 1)."""
    return group_cost([cfg] * size)


def group_cost(cfgs) -> float:
    """Relative cost of training and evaluating one seed group whose members have the
    configurations ``cfgs`` (they share the budget; a mixed group compiles the graph of
    its costliest member)."""
    per_run = [run_cost(c) for c in cfgs]
    first = cfgs[0]
    compile_steps = COMPILE_RUN_STEPS * max(per_run) if first.compile else 0.0
    # the fixed part (the rollout's per-step calls) does not grow with the lookahead
    return (first.total_steps * (GROUP_FIXED_RUNS + sum(per_run)) + compile_steps
            + EVAL_RUN_STEPS * len(cfgs))


def controller_cost(name: str, task, eval_episodes: int) -> float:
    """Relative cost of evaluating reference controller ``name``: the profile once and
    ``eval_episodes`` episodes of ``task`` (an Aero2Task), at its cost per step."""
    from physafe.envs.reference import profile_seconds

    steps = round(profile_seconds() / task.dt) + eval_episodes * task.episode_steps
    return CONTROLLER_STEP_COST.get(name, 1.0) * steps


def makespan(costs, workers: int) -> float:
    """Longest worker's load when the jobs start in the given order, each on the first
    free worker (what the runner does with ``workers`` slots)."""
    loads = [0.0] * workers
    for cost in costs:
        i = loads.index(min(loads))
        loads[i] += cost
    return max(loads)


def balance(pieces: list[dict], workers: int) -> list[dict]:
    """Cut seed groups in two (at the seed that helps most) while that shortens the
    makespan on ``workers``, then order the jobs longest first (LPT). ``pieces``:
    {"members", "cfgs" (one per member), "cost", "splittable"};
    returns the same kind of dicts."""
    def cost(p):
        return p["cost"] if not p["splittable"] else group_cost(p["cfgs"])

    def ordered(ps):
        return sorted(ps, key=cost, reverse=True)  # stable: equal costs keep plan order

    pieces = list(pieces)
    while True:
        best = makespan([cost(p) for p in ordered(pieces)], workers)
        trials = []
        for i, p in enumerate(pieces):
            if not p["splittable"] or len(p["members"]) < 2:
                continue
            for cut in range(1, len(p["members"])):  # seeds [:cut] and [cut:]
                trial = (pieces[:i] + [{**p, "members": p["members"][:cut],
                                        "cfgs": p["cfgs"][:cut]},
                                       {**p, "members": p["members"][cut:],
                                        "cfgs": p["cfgs"][cut:]}] + pieces[i + 1:])
                trials.append((makespan([cost(q) for q in ordered(trial)], workers),
                               abs(2 * cut - len(p["members"])), i, trial))
        if not trials:
            break
        span, _, _, trial = min(trials, key=lambda t: t[:3])  # ties: the evener cut
        if span >= best * (1 - 1e-9):
            break
        pieces = trial
    return ordered(pieces)


def group_jobs(out: Path, jobs: list[dict], group_size: int | None,
               workers: int | None = None, others=(), mix: bool = True) -> list[dict]:
    """``jobs`` trained in seed groups of up to ``group_size`` runs
    (:mod:`physafe.training.group`); None or 1: every run alone.

    A group holds the seeds of one configuration (and grid setting) or, with ``mix``,
    the runs of every configuration that differs from the others only in lambda
    (:func:`~physafe.training.group.mixable_key`: the paper's three, a lambda grid), cut
    in seed-major order (seed 0 of each configuration, then seed 1, ...), so that a
    cut gives each piece its share of every configuration; a new group's members are
    then listed configuration by configuration (its penalised members contiguous). More
    runs than ``group_size`` are cut into even groups, in that order; so the same plan
    gives the same groups.
    ``workers``: the runner's slots. With more than one, a group is cut in two while that
    shortens the estimated time to the last result (:func:`balance`, with
    :func:`group_cost`), and the jobs are ordered longest first; so the plan, and with it
    a group's random streams, depends on ``workers`` (meta.json records both). None: no
    cut, plan order. A piece of one run is a run alone (the numbers of ``physafe
    train``). Configurations a group cannot train
    (:func:`~physafe.training.group.group_unsupported`) run alone; runs finished alone stay
    alone; a run directory that belongs to a group (its ``group.json``) keeps that group,
    whatever ``group_size``, ``mix`` and ``workers`` say now, so an interrupted group
    resumes with the same members. ``others``: (job, relative cost) pairs planned beside
    them as they are (the reference controllers, :func:`controller_cost`), appended after
    them when the jobs are not balanced.
    """
    from physafe.training.group import (
        GROUP_FILE,
        describe_members,
        group_unsupported,
        mixable_key,
    )

    if group_size is not None and (not isinstance(group_size, int)
                                   or isinstance(group_size, bool) or group_size < 1):
        raise ValueError(f"group_size = {group_size!r}: must be an integer >= 1 or None")
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool)
                                or workers < 1):
        raise ValueError(f"workers = {workers!r}: must be an integer >= 1 or None")
    if not group_size or group_size == 1:
        return [*jobs, *(job for job, _ in others)]
    config_order = {label: i for i, label in
                    enumerate(dict.fromkeys(job["config"] for job in jobs))}

    def group_label(members):  # the members' configurations, in plan order, by '+'
        return "+".join(sorted({m["config"] for m in members}, key=config_order.get))

    cfgs = {}  # label -> its configuration (the members of a label differ only in seed)
    by_key: dict[str, list[dict]] = {}
    pieces: list[dict] = []  # {"members", "cfgs", "cost", "splittable", "label"}
    for job in jobs:
        label = job["config"]
        if label not in cfgs:
            cfgs[label] = load_config(job["config_path"], job["overrides"])
        cfg = cfgs[label]
        if group_unsupported(cfg) is not None:
            pieces.append(_single(job, cfg, label))
            continue
        key = repr(mixable_key(cfg)) if mix else label
        by_key.setdefault(key, []).append(job)
    for members in by_key.values():
        members = sorted(members, key=lambda m: (m["seed"], config_order[m["config"]]))
        locked: dict[tuple, list[dict]] = {}
        free = []
        for m in members:
            record = Path(m["run_dir"]) / GROUP_FILE
            if record.exists():
                saved = json.loads(record.read_text())
                saved_labels = saved.get("labels") or [m["config"]] * len(saved["seeds"])
                locked.setdefault(tuple(zip(saved_labels, saved["seeds"])), []).append(m)
            elif is_finished(m):
                pieces.append(_single(m, cfgs[m["config"]], m["config"]))  # stays alone
            else:
                free.append(m)
        for key, chunk in locked.items():
            chunk_cfgs = [cfgs[m["config"]] for m in chunk]
            if all(is_finished(m) for m in chunk):
                pieces += [_single(m, c, m["config"]) for m, c in zip(chunk, chunk_cfgs)]
                continue  # its results are read back
            order = {member: i for i, member in enumerate(key)}
            chunk = sorted(chunk, key=lambda m: order[(m["config"], m["seed"])])
            if [(m["config"], m["seed"]) for m in chunk] != list(key):
                held = sorted(f"{m['config']}:{m['seed']}" for m in chunk)
                raise ConfigError(
                    f"{group_label(chunk)}: {held} were started in the seed group "
                    f"{describe_members([s for _, s in key], [c for c, _ in key])}, which "
                    "this plan does not hold whole; "
                    "rerun with the members of that group, or choose another --out")
            pieces.append({"members": chunk, "cfgs": [cfgs[m["config"]] for m in chunk],
                           "label": group_label(chunk), "splittable": False,
                           "cost": group_cost([cfgs[m["config"]] for m in chunk])})
        count = -(-len(free) // group_size)  # even groups of at most group_size
        bounds = [round(i * len(free) / count) for i in range(count + 1)] if free else []
        for a, b in zip(bounds, bounds[1:]):
            chunk = free[a:b]
            chunk_cfgs = [cfgs[m["config"]] for m in chunk]
            pieces.append({"members": chunk, "cfgs": chunk_cfgs, "label": group_label(chunk),
                           "cost": group_cost(chunk_cfgs), "splittable": True})
    pieces += [{"members": [job], "cost": 0.0 if is_finished(job) else float(cost),
                "splittable": False, "single": True} for job, cost in others]
    if workers is not None and workers > 1:
        pieces = balance(pieces, workers)
    planned, names = [], set()
    for piece in pieces:
        chunk = piece["members"]
        if len(chunk) == 1 and piece["splittable"]:
            planned.append(chunk[0])  # a group of one is a run alone
        elif "single" in piece:
            planned.append(chunk[0])
        else:
            if piece["splittable"]:  # a new group: configuration-major, so that the
                # penalised members are contiguous (GroupUpdate slices them, no gather)
                chunk = sorted(chunk, key=lambda m: (config_order[m["config"]], m["seed"]))
            label = group_label(chunk)
            seeds = [m["seed"] for m in chunk]
            name = base = f"{label}_seeds_{min(seeds)}-{max(seeds)}"
            k = 2
            while name in names:  # two cuts of one mixed group over the same seeds
                name, k = f"{base}_{k}", k + 1
            names.add(name)
            planned.append({"config": label, "members": chunk,
                            "run_dir": str(out / "groups" / name)})
    return planned


def _single(job: dict, cfg, label: str) -> dict:
    cost = 0.0 if is_finished(job) else job_cost(cfg, 1)
    return {"members": [job], "cfgs": [cfg], "label": label, "cost": cost,
            "splittable": False, "single": True}


def controller_jobs(out: Path, controllers, task_kwargs: dict, eval_episodes: int) -> list:
    unknown = sorted(set(controllers) - set(REFERENCE_CONTROLLERS))
    if unknown:
        raise ValueError(f"controllers {unknown}: allowed {REFERENCE_CONTROLLERS}")
    return [{"controller": name, "task_kwargs": task_kwargs, "eval_episodes": eval_episodes,
             "run_dir": str(out / "controllers" / name)} for name in controllers]


def sweep(out: str | Path, *, configs, grid=None, seeds: int = 1, overrides=(),
          config_overrides: dict[str, list[str]] | None = None,
          eval_episodes: int = 10, eval_every: int | None = None,
          controllers=REFERENCE_CONTROLLERS, address: str | None = None,
          workers: int | None = None, progress: bool = True, meta: dict | None = None,
          group_size: int | None = None, mix: bool = True) -> dict:
    """Plan, run (skipping finished runs) and summarise into ``out``; returns the summary.

    ``grid``: {key: [values as text]} or ``--grid`` items; ``config_overrides``: see
    :func:`plan_jobs` (``overrides`` is what meta.json records); ``controllers`` are evaluated on
    the task of the first configuration; ``address``/``workers``: see
    :func:`physafe.studies.runner.run_jobs`. ``meta`` entries are added to meta.json.
    ``group_size``: train up to that many runs in one process, configurations that
    differ only in lambda together with ``mix`` (:func:`group_jobs`); None: each run
    alone.
    """
    from physafe.reporting.report import write_outputs

    out = Path(out)
    grid = parse_grid(grid) if not isinstance(grid, dict) else grid
    overrides = list(overrides)
    jobs = plan_jobs(out, configs, seeds, overrides, eval_episodes, grid, eval_every,
                     config_overrides)
    task_kwargs = to_task_kwargs(load_config(jobs[0]["config_path"],
                                             jobs[0]["overrides"]).task)
    slots = workers if workers is not None else (os.cpu_count() if address is None else None)
    task = make_task(**task_kwargs)
    references = [(job, controller_cost(job["controller"], task, eval_episodes))
                  for job in controller_jobs(out, controllers, task_kwargs, eval_episodes)]
    jobs_all = group_jobs(out, jobs, group_size, slots, references, mix)
    out.mkdir(parents=True, exist_ok=True)
    todo = sum(not is_finished(j) for j in jobs_all)
    t0 = time.perf_counter()
    run_jobs(jobs_all, run_job, address=address, workers=workers, progress=progress,
             desc=out.name)
    wall = time.perf_counter() - t0
    info = {"configs": list(dict.fromkeys(config_key(c) for c in configs)),
            "controllers": list(controllers), "grid": grid, "seeds": seeds,
            "overrides": overrides, "eval_episodes": eval_episodes, "eval_every": eval_every,
            "address": address, "workers": workers, "wall_seconds_this_call": wall,
            "group_size": group_size, "mix_configs": mix, "plan_workers": slots,
            "seed_groups": [Path(j["run_dir"]).name for j in jobs_all if "members" in j],
            "runs_trained_this_call": todo, **(meta or {})}
    previous = out / "meta.json"
    if previous.exists() and not todo:  # nothing ran: keep the wall-clock of the real run
        info["wall_seconds_this_call"] = json.loads(previous.read_text()).get(
            "wall_seconds_this_call", wall)
    from physafe.io import atomic_write_json

    atomic_write_json(previous, info)
    return write_outputs(out, info)


__all__ = ["sweep", "plan_jobs", "group_jobs", "parse_grid", "grid_settings", "setting_label",
           "balance", "job_cost", "group_cost", "makespan", "run_cost", "controller_cost",
           "REFERENCE_CONTROLLERS"]
