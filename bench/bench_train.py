"""Benchmark of training: wall-clock to a fixed tracking quality, and the safety term's cost.

A. Time to threshold. The evaluation RMSE on the fixed evaluation profile
   (:func:`physafe.evaluation.rollout.evaluate`, ``reference="profile"``, deterministic
   policy) must drop below ``--threshold`` degrees (12: an untrained policy gets ~28 deg, a
   converged Naive policy ~9.3 deg). Checked after every update for physafe (a
   ``train(..., callback=...)`` hook) and after every 2,048-step ``.learn`` chunk for SB3;
   evaluation time is excluded from both clocks.

   * physafe's PPO, one ``train(cfg, run_dir)`` call per run; its clock is the whole call
     minus the evaluations: environment/model construction, torch.compile, the rollouts,
     updates, progress files, TensorBoard, checkpoints. Configs: the shipped ``fast``
     config (compile off) and the paper's ``naive`` config (lambda = 0) with compile off,
     and on (cold: an empty Inductor cache; warm: the cache the cold run filled). The
     "compile-free" figure subtracts the first update's excess over the steady per-update
     time.
   * Stable-Baselines3 PPO with its defaults (``PPO("MlpPolicy", gym.make(...), seed=s)``:
     n_steps 2048, batch 64, lr 3e-4, 10 epochs), ``.learn`` in 2,048-step chunks with
     ``reset_num_timesteps=False``, evaluated through the same ``evaluate`` call; its clock
     includes ``gym.make`` and the model's construction.
   * Both workers import ``torch._dynamo`` before their clock starts: ``torch.optim``
     pulls it in on the first optimiser (~1.3 s here, once per process, for either
     library), and it is no more training time than ``import torch`` is.

B. Update-time overhead of the safety term, for the ``naive`` config (compile on, as
   shipped, and off) and the ``fast`` config (compile off, as shipped):
   * directly: :func:`physafe.ppo.ppo_update` on one fixed rollout batch (built as
     ``train.py`` builds it) without the safety module, with ``SafetyLookahead(lam=0)``,
     ``lam=150`` (every sample of every minibatch, the paper's), and ``lam=150`` on a random
     subsample of 256 and of 128 samples per minibatch (``safety.batch_size``); median of
     interleaved repeats (policy and optimiser reset before each);
   * from ``progress.csv`` of real training runs (lambda 0 vs 150, first updates skipped):
     median ``update_seconds`` and ``rollout_seconds``.

Every measurement runs in its own subprocess (``torch.set_num_threads(1)``), one after
another, so nothing (compiled code, caches, threads) carries over between them.

Run: ``python bench/bench_train.py [--out bench/results]`` (about 17 minutes on 2 CPU
cores). ``--quick`` is a minutes-long smoke test with tiny budgets (it does not write into
``bench/results`` unless ``--out`` says so). Writes ``train.json`` and ``train.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _train_workers import (  # noqa: E402  bench/ is on sys.path when run as a script
    BENCH,
    REPO,
    SAFETY_SUBSAMPLES,
    _median,
    steady_sps,
)

WORKER_SCRIPT = BENCH.parent / "_train_workers.py"



def run_worker(kind: str, args: dict, work: Path, cache: Path | None = None) -> dict:
    """Run one worker in a fresh process with torch.compile caches in ``cache``.

    Without ``cache`` the process gets its own empty cache (a cold compile), removed after;
    a given ``cache`` folder is kept (a later worker with the same folder compiles warm).
    """
    keep = cache is not None
    cache = Path(tempfile.mkdtemp(prefix=f"inductor_{kind}_", dir=work)) if cache is None \
        else cache
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(cache / "inductor"),
               TRITON_CACHE_DIR=str(cache / "triton"), OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    busy0, children0 = _busy_cpu_seconds(), _children_cpu_seconds()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(WORKER_SCRIPT), kind, json.dumps(args)],
                          cwd=REPO, env=env, stdout=subprocess.PIPE, text=True,
                          check=False)
    if not keep:
        shutil.rmtree(cache, ignore_errors=True)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {kind} {args} failed with exit code {proc.returncode}")
    wall = time.perf_counter() - t0
    busy, own = _busy_cpu_seconds() - busy0, _children_cpu_seconds() - children0
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = wall
    # contention: CPU the rest of the machine used meanwhile, in cores (0 = quiet machine)
    out["worker_cpu_cores"] = own / wall
    out["other_cpu_cores"] = max(0.0, (busy - own) / wall)
    return out


# --------------------------------------------------------------------------- orchestration


def _busy_cpu_seconds() -> float:
    """Machine-wide non-idle CPU seconds so far (all cores), from /proc/stat."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except OSError:  # pragma: no cover - not Linux
        return float("nan")
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    busy = sum(fields[:8]) - idle  # user nice system idle iowait irq softirq steal
    return busy / os.sysconf("SC_CLK_TCK")


def _children_cpu_seconds() -> float:
    t = os.times()
    return t.children_user + t.children_system


def machine_info() -> dict:
    import torch

    info = {"python": sys.version.split()[0], "platform": platform.platform(),
            "processor": _cpu_name(), "nproc": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": 1, "load_average_at_start": list(os.getloadavg()),
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    try:
        import gymnasium
        import stable_baselines3

        info["gymnasium"], info["sb3"] = gymnasium.__version__, stable_baselines3.__version__
    except ImportError:  # pragma: no cover
        pass
    others = subprocess.run(["pgrep", "-af", "physafe reproduce"], capture_output=True,
                            text=True, check=False).stdout.strip()
    info["physafe_reproduce_running_at_start"] = bool(others)
    return info


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:  # pragma: no cover
        pass
    return platform.processor() or platform.machine()


# --------------------------------------------------------------------------- summaries

PHYSAFE_VARIANTS = (  # (key, label, config, compile, warm cache)
    ("fast", "physafe `fast` config (compile off)", "fast", False, False),
    ("naive", "physafe `naive` config, compile off", "naive", False, False),
    ("naive_compiled_cold", "physafe `naive` config, compile on, cold cache", "naive", True,
     False),
    ("naive_compiled_warm", "physafe `naive` config, compile on, warm cache", "naive", True,
     True),
)
LABELS = {key: label for key, label, *_ in PHYSAFE_VARIANTS}


def _variant(run: dict) -> str:
    for key, _, config, compile_, warm in PHYSAFE_VARIANTS:
        if (run["config"], run["compile"], run["warm_cache"]) == (config, compile_, warm):
            return key
    raise KeyError(run)


def summarise_a(physafe_runs: list[dict], sb3_runs: list[dict], threshold: float) -> dict:
    keys = ("time_to_threshold_s", "compile_free_time_s", "steps_to_threshold",
            "sustained_time_s", "sustained_compile_free_time_s", "sustained_steps")
    out: dict = {"threshold_deg": threshold, "physafe": {}}
    for key, *_ in PHYSAFE_VARIANTS:
        runs = [r for r in physafe_runs if _variant(r) == key]
        if runs:
            out["physafe"][key] = {"seeds": [r["seed"] for r in runs],
                                   "all_reached": all(r["reached"] for r in runs),
                                   **{k: _median([r[k] for r in runs]) for k in keys}}
    sb = {"seeds": [r["seed"] for r in sb3_runs],
          "all_reached": bool(sb3_runs) and all(r["reached"] for r in sb3_runs),
          "sps": _median([r["sps"] for r in sb3_runs]),
          **{k: _median([r.get(k) for r in sb3_runs]) for k in keys
             if k in ("time_to_threshold_s", "steps_to_threshold", "sustained_time_s",
                      "sustained_steps")}}
    out["sb3"] = sb
    ratios = {}
    for key, ph in out["physafe"].items():
        def ratio(sb_key, ph_key, ph=ph):
            a, b = sb.get(sb_key), ph.get(ph_key)
            return None if a is None or not b else a / b
        ratios[key] = {
            "time": ratio("time_to_threshold_s", "time_to_threshold_s"),
            "time_compile_free": ratio("time_to_threshold_s", "compile_free_time_s"),
            "steps": ratio("steps_to_threshold", "steps_to_threshold"),
            "sustained_time": ratio("sustained_time_s", "sustained_time_s"),
            "sustained_time_compile_free": ratio("sustained_time_s",
                                                 "sustained_compile_free_time_s"),
        }
    out["ratios"] = ratios
    return out


def summarise_b(progress_runs: list[dict], direct_runs: list[dict]) -> dict:
    real = {}
    for r in progress_runs:
        real.setdefault(f"{r['config']}_compile_{str(r['compile']).lower()}", {})[r["lam"]] = r
    progress = {}
    for key, by_lam in real.items():
        if 0.0 in by_lam and 150.0 in by_lam:
            a, b = by_lam[0.0], by_lam[150.0]
            progress[key] = {
                "lam0_update_s": a["median_update_seconds"],
                "lam150_update_s": b["median_update_seconds"],
                "lam0_rollout_s": a["median_rollout_seconds"],
                "lam150_rollout_s": b["median_rollout_seconds"],
                "update_overhead_pct": 100.0 * (b["median_update_seconds"]
                                                / a["median_update_seconds"] - 1.0),
                "total_overhead_pct": 100.0 * (b["median_total_seconds"]
                                               / a["median_total_seconds"] - 1.0)}
    direct = {f"{r['config']}_compile_{str(r['compile']).lower()}": r for r in direct_runs}
    return {"progress_csv": progress, "direct_ppo_update": direct}


def _fmt(x, spec=".1f", none="-"):
    return none if x is None else format(x, spec)


def _x(x) -> str:
    return "-" if x is None else f"{x:.1f}x"


def _cores(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def markdown(r: dict) -> str:
    m, p = r["machine"], r["parameters"]
    lines = [
        "# Training benchmark (bench/bench_train.py)", "",
        f"Machine: {m['processor']}, nproc {m['nproc']}, torch {m['torch']} "
        f"(torch.set_num_threads(1)), gymnasium {m.get('gymnasium', '-')}, SB3 "
        f"{m.get('sb3', '-')}, Python {m['python']}; {m['date']}. Load average at start / "
        f"end: {', '.join(f'{x:.2f}' for x in m['load_average_at_start'])} / "
        f"{', '.join(f'{x:.2f}' for x in m['load_average_at_end'])}. Total "
        f"{r['total_wall_s'] / 60:.1f} min.", "",
        "Every measurement ran in its own fresh process, one after another, one torch "
        "thread. \"other cores\": CPU the rest of the machine used meanwhile (of 2; 0 = "
        "quiet). Method: the docstring of bench/bench_train.py.", "",
        f"Command: `{r['command'].strip()}`", ""]
    a = r.get("summary_a")
    if a:
        thr = a["threshold_deg"]
        lines += [
            f"## A. Wall-clock to evaluation RMSE < {thr:g} deg on the profile", "",
            "physafe is evaluated after every update (2,048 steps for `fast`, 4,096 for "
            "`naive`), SB3 after every 2,048 steps; evaluation time excluded from both clocks. "
            f"\"Sustained\": the first crossing followed by {p['confirm']} more evaluations "
            "below the threshold.", "",
            "| run | seed | time s | compile-free s | steps | sustained s | sustained steps "
            "| best RMSE deg | untrained RMSE deg | steady steps/s | other cores |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for x in r["physafe_runs"]:
            lines.append(
                f"| {LABELS[_variant(x)]} | {x['seed']} | {_fmt(x['time_to_threshold_s'])} | "
                f"{_fmt(x['compile_free_time_s'])} | {_fmt(x['steps_to_threshold'], ',.0f')} "
                f"| {_fmt(x['sustained_time_s'])} | {_fmt(x['sustained_steps'], ',.0f')} | "
                f"{x['best_rmse_deg']:.2f} | {x['untrained_rmse_deg']:.2f} | "
                f"{_fmt(x['steady_sps'], ',.0f')} | {_cores(x.get('other_cpu_cores'))} |")
        for x in r["sb3_runs"]:
            lines.append(
                f"| SB3 PPO defaults | {x['seed']} | {_fmt(x['time_to_threshold_s'])} | - | "
                f"{_fmt(x['steps_to_threshold'], ',.0f')} | {_fmt(x['sustained_time_s'])} | "
                f"{_fmt(x['sustained_steps'], ',.0f')} | {x['best_rmse_deg']:.2f} | "
                f"{x['untrained_rmse_deg']:.2f} | {_fmt(x.get('steady_sps'), ',.0f')} | "
                f"{_cores(x.get('other_cpu_cores'))} |")
        sb = a["sb3"]
        lines += ["", "Medians over seeds, and SB3 / physafe ratios of the medians (> 1: "
                  "physafe faster; target: >= 10x in time):", "",
                  "| run | seeds | time s | steps | sustained s | time ratio | compile-free "
                  "ratio | steps ratio | sustained ratio | 10x target |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
        for key, ph in a["physafe"].items():
            ra = a["ratios"][key]
            met = ra["time"] is not None and ra["time"] >= 10.0
            lines.append(
                f"| {LABELS[key]} | {len(ph['seeds'])} | {_fmt(ph['time_to_threshold_s'])} | "
                f"{_fmt(ph['steps_to_threshold'], ',.0f')} | "
                f"{_fmt(ph['sustained_time_s'])} | {_x(ra['time'])} | "
                f"{_x(ra['time_compile_free'])} | {_x(ra['steps'])} | "
                f"{_x(ra['sustained_time'])} | {'met' if met else 'NOT met'} |")
        lines += [f"| SB3 PPO defaults | {len(sb['seeds'])} | "
                  f"{_fmt(sb['time_to_threshold_s'])} | "
                  f"{_fmt(sb['steps_to_threshold'], ',.0f')} | "
                  f"{_fmt(sb['sustained_time_s'])} | 1x | - | 1x | 1x | |", "",
                  f"SB3 trains at {sb['sps']:,.0f} steps/s (median; whole clock, "
                  "construction included). \"steady steps/s\" is defined the same for both "
                  "libraries: median steps / second between consecutive evaluations after the "
                  "first (bench_train.steady_sps).", ""]
        kept_b = sorted({f"{x['config']} compile={str(x['compile']).lower()}"
                         for x in r.get("direct_runs", []) if x.get("kept_from")})
        if kept_b:
            lines += [f"Part B rows kept from the run of {r['part_a_from']} (not rerun): "
                      f"{', '.join(kept_b)}; their lam 0 cell is n/a (that run never "
                      "called new_update(), so it timed no lookahead after the first call).",
                      ""]
        if r.get("part_a_from"):
            lines += [f"Part A is the run of {r['part_a_from']} (not rerun); its steady "
                      "steps/s were recomputed from the stored checkpoints.", ""]
    b = r.get("summary_b")
    if b:
        lines += ["## B. Update-time overhead of the safety term (lambda = 150 vs none)", "",
                  "Directly: `ppo_update` on one fixed rollout batch, median of "
                  f"{p['direct_repeats']} interleaved repeats; milliseconds per update and "
                  "overhead against the update without a safety module. `m`: "
                  "`safety.batch_size`, the samples of each minibatch the lookahead unrolls "
                  "(an unbiased estimate of the same mean); full = every sample (the paper's "
                  "and the default). Target: <= +30 %.", "",
                  "| config | compile | minibatch x steps | none ms | lam 0 | lam 150 full | "
                  + " | ".join(f"lam 150, m = {m}" for m in SAFETY_SUBSAMPLES)
                  + " | other cores |",
                  "|---|---|---|---:|---:|---:|" + "---:|" * len(SAFETY_SUBSAMPLES) + "---:|"]
        for x in b["direct_ppo_update"].values():
            med, ov, kept_row = x["median_seconds"], x["overhead_pct"], bool(x.get("kept_from"))

            def cell(k, med=med, ov=ov, old=kept_row):
                if old and k == "lam0":  # measured before new_update() was called per update
                    return "n/a"
                return f"{1e3 * med[k]:.1f} ({ov[k]:+.0f} %)"
            lines.append(
                f"| {x['config']} | {str(x['compile']).lower()} | {x['minibatch_size']} x "
                f"{x['minibatch_steps']} | {1e3 * med['none']:.1f} | {cell('lam0')} | "
                f"{cell('lam150')} | "
                + " | ".join(cell(f"lam150_m{m}") for m in SAFETY_SUBSAMPLES)
                + f" | {_cores(x.get('other_cpu_cores'))} |")
        lines += ["", f"From `progress.csv` of real runs ({p['b_updates']} updates, first "
                  f"{p['b_skip']} skipped, medians; lambda = 0 measures the lookahead on one "
                  "minibatch per update, without a graph):", "",
                  "| run | update s, lam 0 | update s, lam 150 | update overhead | rollout "
                  "s | rollout+update overhead |", "|---|---:|---:|---:|---:|---:|"]
        for key, x in b["progress_csv"].items():
            lines.append(
                f"| {key.replace('_compile_', ', compile ')} | {x['lam0_update_s']:.4f} | "
                f"{x['lam150_update_s']:.4f} | {x['update_overhead_pct']:+.0f} % | "
                f"{x['lam0_rollout_s']:.4f} | {x['total_overhead_pct']:+.0f} % |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="results folder (default bench/results; "
                    "with --quick a temporary folder)")
    ap.add_argument("--threshold", type=float, default=12.0, help="RMSE threshold, deg")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                    help="seeds of the physafe runs without compile, and of SB3")
    ap.add_argument("--confirm", type=int, default=3,
                    help="evaluations in a row below the threshold after the first crossing "
                    "(the 'sustained' time)")
    ap.add_argument("--budget-steps", type=int, default=1_000_000,
                    help="step budget of each physafe run and of each SB3 run")
    ap.add_argument("--sb3-minutes", type=float, default=12.0)
    ap.add_argument("--no-compiled", dest="compiled", action="store_false",
                    help="skip the compile-on runs of parts A and B (a cold compile takes "
                    "minutes)")
    ap.add_argument("--b-updates", type=int, default=40)
    ap.add_argument("--b-skip", type=int, default=2)
    ap.add_argument("--direct-repeats", type=int, default=15)
    ap.add_argument("--direct-warmup", type=int, default=3)
    ap.add_argument("--parts", default="A,B")
    ap.add_argument("--quick", action="store_true", help="tiny budgets (smoke test)")
    ap.add_argument("--keep-a", metavar="JSON", default=None,
                    help="with --parts B: take part A's runs from an earlier train.json "
                    "(derived figures such as steady steps/s recomputed from its checkpoints)")
    ap.add_argument("--render", metavar="JSON", default=None,
                    help="only rewrite train.md (next to JSON) from an existing train.json")
    args = ap.parse_args(argv)
    if args.render:
        path = Path(args.render)
        result = json.loads(path.read_text())
        (path.parent / "train.md").write_text(markdown(result))
        return result
    if args.quick:
        args.seeds, args.budget_steps, args.compiled = args.seeds[:1], 8192, False
        args.b_updates, args.b_skip, args.direct_repeats, args.direct_warmup = 4, 1, 2, 1
    out_dir = Path(args.out) if args.out else (
        Path(tempfile.mkdtemp(prefix="bench_train_quick_")) if args.quick
        else REPO / "bench" / "results")
    parts = {x.strip().upper() for x in args.parts.split(",")}

    machine = machine_info()
    work = Path(tempfile.mkdtemp(prefix="bench_train_"))
    physafe_runs, sb3_runs, progress_runs, direct_runs = [], [], [], []
    kept = None
    if args.keep_a:
        if "A" in parts:
            raise SystemExit("--keep-a replaces part A: use it with --parts B")
        kept = json.loads(Path(args.keep_a).read_text())
        physafe_runs, sb3_runs = kept["physafe_runs"], kept["sb3_runs"]
        for run in physafe_runs + sb3_runs:
            run["steady_sps"] = steady_sps(run["checkpoints"])
        parts.add("A")
    t_start = time.perf_counter()
    common = {"threshold": args.threshold, "confirm": args.confirm,
              "budget_steps": args.budget_steps}
    try:
        if "A" in parts and kept is None:
            plan = [("fast", False, False, s) for s in args.seeds]
            plan += [("naive", False, False, s) for s in args.seeds]
            if args.compiled:
                plan += [("naive", True, False, args.seeds[0]),
                         ("naive", True, True, args.seeds[0])]
            cache = work / "inductor_a"
            for config, compile_, warm, seed in plan:
                run_dir = work / f"{config}_c{int(compile_)}_w{int(warm)}_s{seed}"
                res = run_worker("physafe", {**common, "config": config, "seed": seed,
                                             "compile": compile_, "warm_cache": warm,
                                             "run_dir": str(run_dir)},
                                 work, cache if compile_ else None)
                shutil.rmtree(run_dir, ignore_errors=True)
                physafe_runs.append(res)
                print(f"physafe {config} compile={compile_} warm={warm} seed={seed}: "
                      f"time={_fmt(res['time_to_threshold_s'], '.2f')} s steps="
                      f"{res['steps_to_threshold']}", flush=True)
            for seed in args.seeds:
                res = run_worker("sb3", {**common, "seed": seed, "chunk_steps": 2048,
                                         "budget_seconds": 60 * args.sb3_minutes}, work)
                sb3_runs.append(res)
                print(f"sb3 seed={seed}: time={_fmt(res['time_to_threshold_s'], '.2f')} s "
                      f"steps={res['steps_to_threshold']}", flush=True)
        if "B" in parts:
            cache = work / "inductor_b"
            b_plan = [("naive", True)] if args.compiled else []
            for config, compile_ in b_plan + [("naive", False), ("fast", False)]:
                res = run_worker("direct", {"config": config, "compile": compile_,
                                            "repeats": args.direct_repeats,
                                            "warmup": args.direct_warmup}, work,
                                 cache if compile_ else None)
                direct_runs.append(res)
                print(f"direct {config} compile={compile_}: "
                      f"{ {k: round(v, 1) for k, v in res['overhead_pct'].items()} }",
                      flush=True)
                for lam in (0.0, 150.0):
                    run_dir = work / f"progress_{config}_c{int(compile_)}_l{int(lam)}"
                    res = run_worker("progress", {
                        "config": config, "compile": compile_, "lam": lam,
                        "run_dir": str(run_dir), "updates": args.b_updates,
                        "skip": args.b_skip}, work, cache if compile_ else None)
                    shutil.rmtree(run_dir, ignore_errors=True)
                    progress_runs.append(res)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if kept is not None and "B" in parts:  # part-B runs skipped here: the earlier run's
        done = {(r["config"], r["compile"]) for r in direct_runs}
        for new, old in ((direct_runs, kept["direct_runs"]),
                         (progress_runs, kept["progress_runs"])):
            new += [{**r, "kept_from": kept["machine"]["date"]} for r in old
                    if (r["config"], r["compile"]) not in done]
    machine["load_average_at_end"] = list(os.getloadavg())
    result = {
        "machine": machine,
        "command": "python bench/bench_train.py " + " ".join(sys.argv[1:] if argv is None
                                                             else argv),
        "total_wall_s": time.perf_counter() - t_start,
        "part_a_from": None if kept is None else kept["machine"]["date"],
        "parameters": {**common, "seeds": args.seeds, "compiled": args.compiled,
                       "sb3_minutes": args.sb3_minutes, "b_updates": args.b_updates,
                       "b_skip": args.b_skip, "direct_repeats": args.direct_repeats,
                       "direct_warmup": args.direct_warmup, "quick": args.quick},
        "summary_a": summarise_a(physafe_runs, sb3_runs, args.threshold) if "A" in parts
        else None,
        "summary_b": summarise_b(progress_runs, direct_runs) if "B" in parts else None,
        "physafe_runs": physafe_runs, "sb3_runs": sb3_runs,
        "progress_runs": progress_runs, "direct_runs": direct_runs,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "train.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / "train.md").write_text(markdown(result))
    print(f"wrote {out_dir / 'train.json'} and train.md", flush=True)
    return result


if __name__ == "__main__":
    main()
