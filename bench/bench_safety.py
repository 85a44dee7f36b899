"""Benchmark of the safety term's cost in the PPO update, on the states trained policies visit.

For each paper configuration (naive, balanced, overpenalised; balanced_h6 optional) a
trained policy of that configuration (``--runs DIR/<config>/seed_0/policy.pt``, by default
``results/reproduce/runs`` of the repository, which ``make reproduce`` writes) rolls out
the training environment as ``train.py`` does (64 x 64 steps, compile as shipped), after
some warm-up rollouts so the states are mid-episode.
On one such batch :func:`physafe.ppo.ppo_update` (16 minibatch steps of 1024) is timed

* without a safety module (``none``), with ``SafetyLookahead(lam=0)`` (what the naive
  config runs: one measurement per update),
* with ``lam = 150`` as now shipped (the physics screen computed once per update, inside
  the clock, and PPO's h = 0 mean reused), and the same with ``screen=False``,
* with ``lam = 150`` of the implementation before this change (the ``lookahead.py`` of git
  commit ``OLD_COMMIT``, loaded from git): every sample unrolled.

Interleaved repeats, policy and optimiser reset before each; medians of wall-clock and of
the process's CPU time (``time.thread_time``: robust to other jobs on a shared machine).
It also reports the fraction of samples the screen skips, over ``--rollouts`` batches,
and checks that the shipped and the old lookahead give the same safety loss.

Run: ``python bench/bench_safety.py [--out bench/results]``; writes ``safety.json`` and
``safety.md``. One worker process per configuration, one torch thread.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from _git_source import module_at_commit  # bench/ is on sys.path when run as a script

BENCH = Path(__file__).resolve()
REPO = BENCH.parent.parent
OLD_COMMIT = "5731dbd"  # the lookahead before the screen (issue 12)
DEFAULT_RUNS = REPO / "results" / "reproduce" / "runs"  # what `make reproduce` writes


def _shown(path: Path) -> str:
    """``path`` relative to the repository when inside it (results name no machine's paths)."""
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def _old_lookahead_class():
    old = module_at_commit(OLD_COMMIT, "physafe/safety/lookahead.py", "old_lookahead")
    return old.SafetyLookahead


def worker(args: dict) -> dict:
    import torch
    import torch._dynamo  # noqa: F401  (imported before any clock starts)

    torch.set_num_threads(1)
    from physafe.config import builtin_config_path, load_config
    from physafe.ppo import RolloutBuffer, ppo_update
    from physafe.safety import SafetyLookahead
    from physafe.safety.screen import make_screen
    from physafe.training.trainer import (
        _hyperparameters,
        build_env,
        build_policy,
        build_safety,
        collect_rollout,
    )

    cfg = load_config(builtin_config_path(args["config"]), ["seed=0"])
    p = cfg.ppo
    torch.manual_seed(0)
    env = build_env(cfg)
    policy = build_policy(cfg, env.obs_dim, 2)
    trained = torch.load(args["policy"], weights_only=False)
    policy.load_state_dict(trained["state_dict"])
    probe = build_safety(cfg, env)
    length = probe.window_length
    buffer = RolloutBuffer(p.num_steps, p.num_envs, env.obs_dim, 2,
                           {"physical_state": (4,), "reference_window": (length,)})
    obs, start = env.reset(seed=0), torch.ones(p.num_envs)
    skipped = []
    for i in range(args["warmup_rollouts"] + args["rollouts"]):
        obs, start = collect_rollout(env, policy, buffer, obs, start, p.gamma, length)
        if i >= args["warmup_rollouts"]:
            x = buffer.extras["physical_state"].reshape(-1, 4)
            skipped.append(1.0 - probe.screen(x).float().mean().item())
    with torch.no_grad():
        last_value = policy.value(obs)
    adv, targets = buffer.compute_advantages(last_value, start, p.gamma, p.gae_lambda)
    batch = buffer.flatten(adv, targets)
    hp = _hyperparameters(cfg)
    h, lam = cfg.safety.horizon, 150.0
    old_cls = _old_lookahead_class()

    def new(lam_, screen=True):
        return SafetyLookahead(env.task, lam_, h, seed=7919, compile=cfg.compile,
                               screen=screen)

    rk4_only = new(lam)
    rk4_only._compiled_unroll = None  # the unroll as on main before it was compiled whole
    eager_screen = new(lam)  # the screen as on main before it was compiled (53cd351)
    eager_screen._screen = make_screen(eager_screen.params, env.task.dt, eager_screen.substeps,
                                       h, eager_screen.theta_max)
    variants = {"none": None, "lam0": new(0.0), "lam150": new(lam),
                "lam150_eagerscreen": eager_screen,
                "lam150_noscreen": new(lam, screen=False), "lam150_rk4only": rk4_only,
                "lam150_old": old_cls(env.task, lam, h, seed=7919, compile=cfg.compile)}
    policy0 = copy.deepcopy(policy.state_dict())
    wall = {k: [] for k in variants}
    cpu = {k: [] for k in variants}
    losses = {}
    for rep in range(args["warmup"] + args["repeats"]):
        for name, aux in variants.items():
            policy.load_state_dict(policy0)
            optimizer = torch.optim.Adam(policy.parameters(), lr=p.learning_rate, eps=1e-5,
                                         foreach=True)  # as train.py
            shuffle = torch.Generator().manual_seed(104729)
            if aux is not None:
                aux.generator.manual_seed(7919)
                if hasattr(aux, "new_update"):
                    aux.new_update()
            t0, c0 = time.perf_counter(), time.thread_time()
            mb_batch = batch
            if isinstance(aux, SafetyLookahead) and aux.lam > 0:  # as train.py does
                mb_batch = dict(batch, **aux.rollout_keys(batch))
            stats = ppo_update(policy, optimizer, mb_batch, hp, shuffle, aux)
            c1, t1 = time.thread_time(), time.perf_counter()
            if rep >= args["warmup"]:
                wall[name].append(t1 - t0)
                cpu[name].append(c1 - c0)
            losses[name] = stats.get("safety_loss")
    med_wall = {k: statistics.median(v) for k, v in wall.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    return {"config": args["config"], "compile": cfg.compile, "horizon": h,
            "minibatch_size": cfg.minibatch_size,
            "minibatch_steps": hp.num_minibatches * hp.update_epochs,
            "repeats": args["repeats"], "skipped_fraction": statistics.mean(skipped),
            "skipped_min": min(skipped), "skipped_max": max(skipped),
            "median_wall_s": med_wall, "median_cpu_s": med_cpu,
            "safety_loss": losses, "policy": str(args["policy"])}


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = ["# Safety-term benchmark (bench/bench_safety.py)", "",
             f"Machine: nproc {m['nproc']}, torch {m['torch']}, one torch thread; "
             f"{m['date']}. Load average at start / end: {m['load_start']} / "
             f"{m['load_end']} (this benchmark keeps one core busy, so ~1 means nothing "
             "else ran; more means other jobs shared the machine: wall-clock inflated, CPU "
             f"time much less so). Command: "
             f"`{result.get('command', 'python bench/bench_safety.py')}`.",
             "",
             "`ppo_update` on one rollout batch (4096 samples, 16 minibatch steps of 1024) "
             "of a trained policy of each configuration; medians of "
             f"{result['runs'][0]['repeats']} interleaved repeats, milliseconds per update "
             "(CPU time; wall-clock in brackets). Overheads are against `lam 0` in the same "
             "run (`none`: no safety module at all). `old`: the lookahead before this "
             f"change (git {OLD_COMMIT}). `RK4 only`: today's lookahead with only its RK4 "
             "compiled (as on main at 7608e6f; `lam 150` compiles the whole unroll, policy "
             "included, forward and backward). `eager screen`: `lam 150` with the physics "
             "screen run eagerly (as on main at 53cd351; `lam 150` compiles its RK4 "
             "micro-step). Adam as in training (foreach). Skipped: the fraction of samples "
             "the screen proves unable to violate within H steps (mean over the rollouts; "
             "min-max).", "",
             "| config (policy) | H | skipped | none | lam 0 | lam 150 | lam 150, eager screen "
             "| lam 150, screen off | lam 150, RK4 only | lam 150, old | RK4 only / new "
             "| old / new | loss new vs old |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in result["runs"]:
        c, w = r["median_cpu_s"], r["median_wall_s"]
        base = c["lam0"]

        def cell(k, c=c, w=w, base=base):
            over = "" if k in ("none", "lam0") else f" ({100 * (c[k] / base - 1):+.0f} %)"
            return f"{1e3 * c[k]:.1f}{over} [{1e3 * w[k]:.1f}]"

        loss = r["safety_loss"]
        rel = abs(loss["lam150"] - loss["lam150_old"]) / max(abs(loss["lam150_old"]), 1e-30)
        same = "identical" if rel == 0 else f"rel. diff {rel:.1e}"
        lines.append(
            f"| {r['config']} | {r['horizon']} | {100 * r['skipped_fraction']:.0f} % "
            f"({100 * r['skipped_min']:.0f}-{100 * r['skipped_max']:.0f}) | {cell('none')} | "
            f"{cell('lam0')} | {cell('lam150')} | {cell('lam150_eagerscreen')} | "
            f"{cell('lam150_noscreen')} | "
            f"{cell('lam150_rk4only')} | {cell('lam150_old')} | "
            f"{c['lam150_rk4only'] / c['lam150']:.2f}x | "
            f"{c['lam150_old'] / c['lam150']:.2f}x | {same} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(REPO / "bench" / "results"))
    ap.add_argument("--runs", default=str(DEFAULT_RUNS))
    ap.add_argument("--configs", nargs="+", default=["naive", "balanced", "overpenalised"])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--rollouts", type=int, default=8)
    args = ap.parse_args(argv)
    import torch

    result = {"machine": {"nproc": os.cpu_count(), "torch": torch.__version__,
                          "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                          "load_start": [round(x, 2) for x in os.getloadavg()]},
              "command": " ".join(["python", "bench/bench_safety.py", *(argv or sys.argv[1:])]),
              "runs": []}
    for config in args.configs:
        policy = Path(args.runs) / config / "seed_0" / "policy.pt"
        if not policy.is_file():
            raise SystemExit(f"--runs {args.runs}: no trained policy {policy} for config "
                             f"{config!r}; run `make reproduce` first (it writes "
                             f"results/reproduce/runs) or pass --runs DIR/runs")
        job = {"config": config, "policy": _shown(policy), "warmup": 2,
               "repeats": args.repeats, "warmup_rollouts": 4, "rollouts": args.rollouts}
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
        proc = subprocess.run([sys.executable, str(BENCH), "_worker", json.dumps(job)],
                              cwd=REPO, env=env, stdout=subprocess.PIPE, text=True,
                              check=True)
        result["runs"].append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(result["runs"][-1]), flush=True)
    result["machine"]["load_end"] = [round(x, 2) for x in os.getloadavg()]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(REPO))
    from physafe.io import atomic_write_text

    atomic_write_text(out / "safety.json", json.dumps(result, indent=2) + "\n")
    atomic_write_text(out / "safety.md", markdown(result))
    return result


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "_worker":
        print(json.dumps(worker(json.loads(sys.argv[2]))))
    else:
        main()
