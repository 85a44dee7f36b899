"""``physafe reproduce``: the paper's experiment, end to end.

A sweep (:mod:`physafe.studies.sweep`, on the one runner) over the paper's
configurations (YAML, built-in names or paths) x seeds: each run is trained as a
single-threaded Ray task, evaluated deterministically on the fixed profile and on
random-step episodes with seeds disjoint from training; the output directory's runs are
aggregated (mean +/- std over seeds) into ``summary.csv`` and ``table.md``, drawn as
figures and written up in ``report.md``. Completed runs are skipped and interrupted ones
resume, so rerunning the same command after a kill continues where it stopped.
"""

from __future__ import annotations

from pathlib import Path

from physafe.config import load_config
from physafe.reporting.summary import PAPER_CONFIGS, REFERENCES, SUMMARY_METRICS, summarise
from physafe.studies.jobs import config_key, resolve_config_path, run_controller, run_one
from physafe.studies.sweep import REFERENCE_CONTROLLERS, sweep

PAPER_SEEDS = 10
EVAL_EPISODES = 10
# --quick: 2 seeds, 3 evaluation episodes. At the paper's settings (preset sb3) every
# configuration is shortened to QUICK_PAPER_STEPS: there the penalty does not destabilise
# PPO, and the violation ordering shows within ~100k steps (training cost rate over 10
# seeds at update 20-40, 40-80k steps: naive 0.19-0.21, balanced 0.010-0.013). Under other
# settings (large_batch) the lam = 0 configurations are shortened to 400k steps and those
# with the safety term keep their full budget: there the penalty first destabilises the
# policy and PPO needs ~300-400k steps to recover, so a shortened run shows the wrong picture
QUICK = {"seeds": 2, "eval_episodes": 3, "overrides": ["total_steps=409600"]}
QUICK_PAPER_STEPS = 204_800


def quick_overrides(configs, overrides, quick: bool) -> dict[str, list[str]]:
    """The ``--set`` items of each configuration: the user's, and with ``quick`` the
    shortened budget first (all configurations at the paper's settings; elsewhere those
    whose safety term is off, lam = 0)."""
    out = {}
    for name in configs:
        cfg = load_config(resolve_config_path(name), overrides)
        if not quick:
            out[name] = list(overrides)
        elif cfg.preset == "sb3":
            out[name] = [f"total_steps={QUICK_PAPER_STEPS}", *overrides]
        elif cfg.safety.lam > 0:
            out[name] = list(overrides)
        else:
            out[name] = [*QUICK["overrides"], *overrides]
    return out


def reproduce(out: str | Path, *, configs=PAPER_CONFIGS, seeds: int | None = None,
              quick: bool = False, overrides=(), workers: int | None = None,
              controllers=REFERENCE_CONTROLLERS, progress: bool = True,
              address: str | None = None, eval_every: int | None = None,
              group_size: int | None = None, mix: bool = True) -> dict:
    """Run the whole protocol into ``out``; returns the summary of every run there.

    ``controllers`` (default MPC and LQI) are evaluated on the same episodes and appear as
    reference rows in the tables and the trade-off figure. ``workers``/``address``: where
    the runs go (:func:`physafe.studies.runner.run_jobs`); ``group_size``/``mix``: runs
    trained in one process, the configurations that differ only in lambda together
    (:func:`physafe.studies.sweep.group_jobs`).
    """
    seeds = seeds if seeds is not None else (QUICK["seeds"] if quick else PAPER_SEEDS)
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds = {seeds!r}: must be >= 1")
    per_config = quick_overrides(configs, overrides, quick)
    full_length = [config_key(c) for c in configs if quick and per_config[c] == list(overrides)]
    quick_steps = {config_key(c): load_config(resolve_config_path(c), per_config[c]).total_steps
                   for c in configs} if quick else {}
    episodes = QUICK["eval_episodes"] if quick else EVAL_EPISODES
    return sweep(out, configs=configs, seeds=seeds,
                 overrides=[*(QUICK["overrides"] if quick else []), *overrides],
                 config_overrides=per_config, eval_episodes=episodes, eval_every=eval_every,
                 controllers=controllers, address=address, workers=workers,
                 progress=progress, meta={"quick": quick, "quick_full_length": full_length,
                                          "quick_steps": quick_steps},
                 group_size=group_size, mix=mix)


__all__ = ["reproduce", "quick_overrides", "run_one", "run_controller", "summarise",
           "PAPER_CONFIGS", "REFERENCES", "SUMMARY_METRICS", "resolve_config_path", "config_key"]
