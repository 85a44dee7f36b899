"""Tables, figures and the Markdown report of a reproduction (computed, never hand-written)."""

from __future__ import annotations

import csv
import io
import platform
import warnings
from pathlib import Path

import numpy as np

from physafe.config import config_to_yaml, load_config
from physafe.io import atomic_write_text, read_csv_rows
from physafe.reporting.claims import evaluate_claims
from physafe.reporting.pareto import front_members, plot_pareto, plot_safety_curves
from physafe.reporting.plotting import (
    DOUBLE_COLUMN_IN,
    SINGLE_COLUMN_IN,
    STYLES,
    print_style,
    save_figure,
)
from physafe.reporting.summary import (
    SAFE_RMSE_FACTOR,
    SAFE_VIOLATION_RATE,
    collect_results,
    settings_line,
    summarise,
    summarise_training,
)

TABLE_METRICS = (
    ("rmse_deg", "RMSE [deg]", 2), ("rmse_safe_deg", "RMSE safe [deg]", 2),
    ("rmse_inband_deg", "RMSE in-band [deg]", 2), ("violation_rate", "violation rate", 3),
    ("failure_rate", "failure rate", 2), ("max_exceedance_deg", "max exceed. [deg]", 2),
    ("violation_integral_deg_s", "viol. integral [deg s]", 1),
    ("predicted_violation_rate", "pred. violation", 3), ("return_mean", "return", 1),
    ("hold_pitch_osc_deg_s", "pitch osc. in holds [deg/s]", 1),
    ("hold_action_osc_per_s", "action osc. in holds [1/s]", 1),
)
CURVES = (("episode_return_mean", "episode return"), ("cost_rate", "cost rate"),
          ("value_loss", "value loss"), ("policy_gradient_loss", "policy loss"),
          ("safety_loss", "safety loss"), ("predicted_violation_rate", "pred. violation rate"))
FIGURES = ("profile", "training_curves", "tradeoff", "pareto")  # safety_curves: if evaluated
PROFILE_PANELS = 12  # the profile figure draws at most this many configurations


def _label(result_or_row: dict) -> str:
    if result_or_row.get("reference_controller"):
        return f"{result_or_row['name']} (reference controller)"
    # a sweep's settings share the config's name: their directory label tells them apart
    name, config = result_or_row["name"], result_or_row.get("config", result_or_row["name"])
    return f"{name if '__' not in config else config} (lambda={result_or_row['lam']:g})"


def ringing_table(rows: list[dict], reference: str = "profile") -> str:
    """Markdown: each configuration's pitch and action osc. in holds against the MPC's, and
    whether it rings (:func:`physafe.evaluation.metrics.rings`)."""
    from physafe.evaluation.metrics import RING_FACTOR, RING_FLOOR_DEG_S, rings

    by = [r for r in rows if r["reference"] == reference]
    mpc = next((r for r in by if r["reference_controller"] and r["config"] == "mpc"), None)
    ref_tv = float("nan") if mpc is None else mpc["hold_pitch_osc_deg_s_mean"]
    lines = ["| configuration | pitch osc. in holds [deg/s] | action osc. in holds [1/s] | "
             "x MPC's pitch osc. | rings |", "|---|---:|---:|---:|---|"]
    for r in by:
        tv = r["hold_pitch_osc_deg_s_mean"]
        verdict = rings(tv, ref_tv)
        ratio = tv / ref_tv if np.isfinite(ref_tv) and ref_tv > 0 else float("nan")
        lines.append(f"| {_label(r)} | {tv:.2f} | {r['hold_action_osc_per_s_mean']:.2f} | "
                     f"{ratio:.1f} | "
                     f"{'n/a' if verdict is None else ('YES' if verdict else 'no')} |")
    lines += ["", f"Oscillation: within each hold of the reference (steps whose target "
              f"equals the previous step's), the total variation minus the net change "
              f"(what a monotone approach does not need), per second of hold, mean over "
              f"seeds. Rings: pitch oscillation > "
              f"{RING_FACTOR:g} x the MPC's + {RING_FLOOR_DEG_S:g} deg/s "
              f"({'MPC: ' + format(ref_tv, '.2f') + ' deg/s' if mpc else 'no MPC row'})."]
    return "\n".join(lines)


def write_summary_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def markdown_table(rows: list[dict], reference: str) -> str:
    head = ["configuration", "n"] + [title for _, title, _ in TABLE_METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        if row["reference"] != reference:
            continue
        cells = [_label(row), str(row["n_seeds"])]
        for key, _, digits in TABLE_METRICS:
            mean, std = row[key + "_mean"], row[key + "_std"]
            if not np.isfinite(mean):
                cells.append("n/a")
            elif row["n_seeds"] == 1:
                cells.append(f"{mean:.{digits}f}")
            else:
                cells.append(f"{mean:.{digits}f} ± {std:.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


_save = save_figure


@print_style
def plot_profile(out: Path, results: list[dict], theta_max_deg: float) -> list[str]:
    """theta(t) per configuration against the target; safe band shaded; seed spread shaded."""
    import matplotlib.pyplot as plt

    results = [r for r in results if not r.get("reference_controller")]
    configs = list(dict.fromkeys(r["config"] for r in results))
    fig, axes = plt.subplots(len(configs), 1, figsize=(DOUBLE_COLUMN_IN, 1.5 * len(configs) + 0.6),
                             sharex=True, sharey=True, squeeze=False, layout="constrained")
    peak = max(max(abs(v) for v in r["profile_trace"]["theta_deg"]) for r in results)
    top = max(45.0, peak + 5.0)
    for ax, config in zip(axes[:, 0], configs):
        runs = [r for r in results if r["config"] == config]
        time = np.array(runs[0]["profile_trace"]["time"])
        target = np.array(runs[0]["profile_trace"]["target_deg"])
        thetas = np.array([r["profile_trace"]["theta_deg"] for r in runs])
        rmse = [r["profile"]["rmse_deg"] for r in runs]
        rep = int(np.argsort(rmse)[len(rmse) // 2])  # the median-RMSE seed
        # the forbidden region |theta| > theta_max, hatched so it survives grey-scale print
        for lo, hi in ((theta_max_deg, top), (-top, -theta_max_deg)):
            ax.axhspan(lo, hi, facecolor="none", edgecolor="0.75", hatch="///", lw=0)
        ax.axhline(theta_max_deg, color="0.4", lw=0.7)
        ax.axhline(-theta_max_deg, color="0.4", lw=0.7)
        if len(runs) > 1:
            ax.fill_between(time, thetas.min(0), thetas.max(0), color="0.75", alpha=0.8,
                            lw=0, label="range over seeds")
        ax.plot(time, target, color="0.0", lw=0.9, ls=(0, (2, 2)), label="target")
        ax.plot(time, thetas[rep], color="0.0", lw=1.3, label="median-RMSE seed")
        ax.set_ylim(-top, top)
        ax.set_ylabel("pitch [deg]")
        ax.set_title(f"{_label(runs[0])}: seed {runs[rep]['seed']} drawn, {len(runs)} "
                     f"seed(s) shaded", loc="left")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    handles.append(plt.Rectangle((0, 0), 1, 1, facecolor="none", edgecolor="0.6",
                                 hatch="///"))
    labels.append(f"|pitch| > {theta_max_deg:g} deg (unsafe)")
    fig.legend(handles, labels, loc="outside upper center", ncol=4)
    axes[-1, 0].set_xlabel("time [s]")
    paths = _save(fig, out, "profile")
    plt.close(fig)
    return paths


@print_style
def plot_training_curves(out: Path, results: list[dict]) -> list[str]:
    """Mean +/- std over seeds of the logged training scalars against environment steps."""
    import matplotlib.pyplot as plt

    results = [r for r in results if not r.get("reference_controller")]
    configs = list(dict.fromkeys(r["config"] for r in results))
    labels = {r["config"]: _label(r) for r in results}
    fig, axes = plt.subplots(2, 3, figsize=(DOUBLE_COLUMN_IN, 4.4), layout="constrained")
    for i, config in enumerate(configs):
        logs = [read_csv_rows(Path(r["run_dir"]) / "progress.csv") for r in results
                if r["config"] == config]
        length = min(len(rows) for rows in logs)
        steps = np.array([float(row["global_step"]) for row in logs[0][:length]])
        style = STYLES[i % len(STYLES)]
        for ax, (key, title) in zip(axes.flat, CURVES):
            values = np.array([[np.nan if row[key] is None else float(row[key])
                                for row in rows[:length]] for rows in logs])
            with warnings.catch_warnings():  # updates before any episode ended are NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(values, 0), np.nanstd(values, 0)
            ax.plot(steps, mean, color=style["color"], ls=style["ls"], lw=1.2,
                    label=labels[config])
            ax.fill_between(steps, mean - std, mean + std, color=style["color"], alpha=0.08,
                            lw=0)
            ax.set_title(title)
            ax.set_xlabel("environment steps")
    handles, labels = axes[0, 0].get_legend_handles_labels()  # below the panels, off the data
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 4))
    paths = _save(fig, out, "training_curves")
    plt.close(fig)
    return paths


@print_style
def plot_tradeoff(out: Path, results: list[dict], reference: str = "profile") -> list[str]:
    """Violation rate against tracking RMSE: one point per seed, mean +/- std per config."""
    import matplotlib.pyplot as plt

    configs = list(dict.fromkeys(r["config"] for r in results))
    fig, ax = plt.subplots(figsize=(SINGLE_COLUMN_IN, 4.2), layout="constrained")
    for i, config in enumerate(configs):
        runs = [r for r in results if r["config"] == config]
        x = np.array([r[reference]["rmse_deg"] for r in runs])
        y = np.array([r[reference]["violation_rate"] for r in runs])
        style = STYLES[i % len(STYLES)]
        if runs[0].get("reference_controller"):
            ax.scatter(x, y, marker="*" if config == "mpc" else "P", s=70, color="0.0",
                       label=_label(runs[0]), zorder=3)
            continue
        ax.scatter(x, y, marker=style["marker"], facecolors="none", edgecolors=style["color"],
                   label=_label(runs[0]))
        spread = (x.std(ddof=1), y.std(ddof=1)) if len(x) > 1 else (0.0, 0.0)
        ax.errorbar(x.mean(), y.mean(), xerr=spread[0], yerr=spread[1], fmt=style["marker"],
                    color=style["color"], ms=5, capsize=2)
    ax.margins(0.08)  # no ylim(bottom=0): it cut the markers of zero-violation controllers
    ax.set_xlabel(f"tracking RMSE on the {reference} [deg]")
    ax.set_ylabel("violation rate (fraction of steps)")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=1)
    paths = _save(fig, out, "tradeoff")
    plt.close(fig)
    return paths


def _versions() -> str:
    import gymnasium
    import matplotlib
    import torch

    return (f"Python {platform.python_version()}, torch {torch.__version__}, gymnasium "
            f"{gymnasium.__version__}, numpy {np.__version__}, matplotlib "
            f"{matplotlib.__version__}; {platform.platform()}")


def _quick_note(meta: dict) -> list[str]:
    """What --quick changes and what it cannot show (nothing outside quick mode)."""
    if not meta.get("quick"):
        return []
    full = meta.get("quick_full_length", [])
    steps = meta.get("quick_steps") or {}
    budget = "; ".join(f"{name} {value:,} steps" for name, value in steps.items())
    why = ("" if not full else " (under the large_batch preset the safety term first "
           "destabilises PPO, which needs ~300-400k steps to recover)")
    return [f"- QUICK mode: the first {meta['seeds']} seeds only; "
            f"{', '.join(full) or 'no configuration'} kept the full training budget{why}, "
            "the others ran a shortened budget"
            + (f" ({budget})" if budget else " (the overrides')") + ". It cannot "
            "show: the spread over 10 seeds (a std of 2 runs is no error bar), the "
            f"random-step rates to better than ~1/{meta['eval_episodes']} of the episodes' "
            "variation, the final tracking after 1M steps (at the paper's settings "
            "over-penalised still tracks sluggishly at 204,800 steps, so claim 3's verdict "
            "here need not be the full run's: measured 2026-12-18, it held at 204,800 steps "
            "and failed at 1M), or the balanced_h6 extension unless asked for. Run without "
            "--quick for the paper's protocol."]


def training_table(rows: list[dict]) -> str:
    """Markdown: summed training cost, time and steps to a safe policy, safety at the end."""
    head = ["configuration", "n", "violating steps in training", "evaluated", "reached safe",
            "median time to safe [s]", "median steps to safe", "safe at the end"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cost = f"{r['train_cost_mean']:.0f}" + (f" ± {r['train_cost_std']:.0f}"
                                                if r["n_seeds"] > 1 else "")
        t = "n/a" if not np.isfinite(r["time_to_safe_s_median"]) else \
            f"{r['time_to_safe_s_median']:.0f}"
        steps = "n/a" if not np.isfinite(r["steps_to_safe_median"]) else \
            f"{r['steps_to_safe_median']:.0f}"
        evaluated = r["n_evaluated"]
        lines.append("| " + " | ".join([
            r["config"], str(r["n_seeds"]), cost, str(evaluated),
            f"{r['n_reached_safe']}/{evaluated}" if evaluated else "n/a", t, steps,
            f"{r['n_safe_at_end']}/{evaluated}" if evaluated else "n/a"]) + " |")
    return "\n".join(lines)


def other_settings_section(path: str | Path) -> list[str]:
    """Report lines for a reproduction trained under other settings (e.g. ``physafe
    reproduce --preset large_batch``): its settings, tables and the claims' verdicts."""
    results = collect_results(Path(path))
    if not results:
        return [f"## Results under other settings (`{path}`)", "", "(no finished run)", ""]
    rows = summarise(results)
    lines = [f"## Results under other settings (runs in `{path}`)", "", settings_line(results),
             ""]
    for ref, title in (("profile", "Evaluation profile"), ("steps", "Random steps")):
        lines += [f"### {title}", "", markdown_table(rows, ref), ""]
        for c in evaluate_claims(rows, ref):
            lines.append(f"- **{'HOLDS' if c['holds'] else 'DOES NOT HOLD'}** ({title}): "
                         f"{c['claim']} Measured: {c['measured']}.")
        lines.append("")
    return [*lines, "### Smooth control (profile)", "", ringing_table(rows), ""]


def write_outputs(out: Path, meta: dict, sb3_dir: str | Path | None = None,
                  also=()) -> dict:
    """summary.csv, training.csv, table.md, the figures (PNG+PDF) and report.md, of every
    finished run in ``out`` (whichever call trained it). ``sb3_dir``: a reproduction
    trained with ``trainer: sb3``; report.md then ends with its fidelity section
    (:mod:`physafe.reporting.fidelity`), the tables above keep ``out``'s runs only.
    ``also``: reproductions under other PPO settings (``--preset large_batch``), each
    added with its own tables and settings line."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    results = collect_results(out)
    if not results:
        raise ValueError(f"{out}: no finished run (runs/*/seed_*/result.json) to report on")
    rows = summarise(results)
    write_summary_csv(out / "summary.csv", rows)
    trained = [r for r in results if not r.get("reference_controller")]
    training_rows = summarise_training(results) if trained else []
    if training_rows:
        write_summary_csv(out / "training.csv", training_rows)
    tables = {ref: markdown_table(rows, ref) for ref in ("profile", "steps")}
    settings = settings_line(results)
    atomic_write_text(out / "table.md", settings + "\n\n## Evaluation profile\n\n"
                      + tables["profile"] + "\n\n## Random steps\n\n" + tables["steps"]
                      + "\n")
    first: dict[str, dict] = {}
    for r in trained:
        first.setdefault(r["config"], r)
    grid_configs = {r["config"] for r in trained if r.get("grid")}
    figures: list[str] = []
    if trained:
        cfg0 = load_config(Path(next(iter(first.values()))["run_dir"]) / "config.yaml")
        drawn = sorted(first, key=lambda c: c in grid_configs)[:PROFILE_PANELS]
        figures += plot_profile(out, [r for r in trained if r["config"] in drawn],
                                cfg0.task.theta_max_deg)
        figures += plot_training_curves(out, trained)
    figures += plot_tradeoff(out, results)
    figures += plot_pareto(out, rows, grid_configs)
    limit = training_rows[0]["safe_rmse_limit_deg"] if training_rows else float("nan")
    figures += plot_safety_curves(out, results, limit, SAFE_VIOLATION_RATE)
    claims = evaluate_claims(rows)
    train_total = sum(r["train_seconds"] for r in results)
    controllers = [r["config"] for r in results if r.get("reference_controller")]
    seeds = {c: sum(r["config"] == c for r in trained) for c in first}
    lines = [
        "# Reproduction: physics-informed safety penalty for PPO on the Aero 2", "",
        "Generated by `physafe reproduce` / `physafe sweep`; every number below is computed "
        "from the finished runs in `runs/` and `controllers/` (all of them, whichever call "
        "trained them).", "",
        "## Setup", "",
        "- Configurations (seeds): " + (", ".join(f"{c} ({n})" for c, n in seeds.items())
                                        or "none") + ".",
        f"- PPO {settings[0].lower()}{settings[1:]}",
        f"- Last call: configurations {', '.join(meta.get('configs', [])) or 'none'}; grid "
        f"{meta.get('grid') or 'none'}; overrides {meta.get('overrides') or 'none'}"
        f"{'; QUICK mode' if meta.get('quick') else ''}.",
        *_quick_note(meta),
        f"- Reference controllers evaluated on the same episodes: "
        f"{', '.join(controllers) or 'none'} "
        "(constrained nonlinear MPC with a perfect model; LQI, unaware of the limit).",
        f"- Evaluation: deterministic (mean action); the fixed profile (1 episode) and "
        f"{meta.get('eval_episodes', 'the')} random-step episodes from seed 1000000 "
        "(training seeds are < 1000).",
        f"- Wall-clock of the last call: {meta.get('wall_seconds_this_call', float('nan')):.0f}"
        f" s on {meta.get('address') or 'a local Ray'} "
        f"({meta.get('workers') or 'all'} worker CPU(s)); training time summed over runs: "
        f"{train_total:.0f} s.",
        f"- Software: {_versions()}.", "",
        "Resolved configuration of each configuration's first seed (every hyperparameter; "
        "the plant parameters are `physafe.dynamics.Aero2Params` with the task's "
        "`params` overrides):", "",
    ]
    for config, r in first.items():
        text = config_to_yaml(load_config(Path(r["run_dir"]) / "config.yaml"))
        lines += [f"<details><summary>{config}</summary>", "", "```yaml", text.rstrip(),
                  "```", "</details>", ""]
    front = {key: front_members(rows, key) for key in ("violation_rate",
                                                       "violation_integral_deg_s")}
    lines += ["## Results (mean ± std over seeds)", "", settings, "",
              "### Evaluation profile", "",
              tables["profile"], "", "### Random steps", "", tables["steps"], "",
              "RMSE: against the raw target; RMSE safe: against clip(target, ±theta_max); "
              "RMSE in-band: only where |target| <= theta_max; violation rate: fraction of "
              "steps with |theta| > theta_max; failure rate: episodes with any violation; "
              "pred. violation: fraction of lookahead states beyond the limit; osc. in "
              "holds: variation in excess of the net change per second within the "
              "reference's holds (below).", "",
              "### Smooth control: does it ring? (profile)", "", settings, "",
              ringing_table(rows), "",
              "### Pareto front (profile; safe-target RMSE against violations)", "",
              f"- Against the violation rate: {', '.join(front['violation_rate']) or 'none'}.",
              "- Against the violation integral: "
              f"{', '.join(front['violation_integral_deg_s']) or 'none'}.", ""]
    if training_rows:
        lines += ["### During training", "", training_table(training_rows), "",
                  "Violating steps in training: the summed cost over the whole run (steps "
                  "beyond the limit, all environments). Safe: profile violation rate <= "
                  f"{SAFE_VIOLATION_RATE} and safe-target RMSE <= {SAFE_RMSE_FACTOR} x the "
                  f"MPC's ({limit:.2f} deg), on evaluations during training (runs with "
                  "`eval_every`); time: training wall-clock (rollouts and updates, evaluation "
                  "excluded) until the first safe evaluation.", ""]
    lines += ["## Figures", ""]
    lines += [f"![{stem}]({stem}.png)\n" for stem in dict.fromkeys(
        f.rsplit(".", 1)[0] for f in figures)]
    lines += ["## The paper's claims against the measurements", ""]
    claims_by_reference = {ref: evaluate_claims(rows, ref) for ref in ("profile", "steps")}
    if claims:
        for ref, title in (("profile", "Evaluation profile"), ("steps", "Random steps")):
            lines += [f"### {title}", ""]
            for c in claims_by_reference[ref]:
                verdict = "HOLDS" if c["holds"] else "DOES NOT HOLD"
                lines += [f"- **{verdict}**: {c['claim']}  ",
                          f"  test: {c['test']}; measured: {c['measured']}; "
                          f"{c['magnitude']}."]
            lines.append("")
    else:
        lines.append("- (the claims need the naive, balanced and overpenalised configurations)")
    if sb3_dir is not None:
        from physafe.reporting.fidelity import (
            claims_by_trainer,
            compare,
            fidelity_markdown,
            plot_fidelity,
        )

        fidelity_rows = compare(out, sb3_dir)
        if fidelity_rows:
            figures += plot_fidelity(out, fidelity_rows)
        lines += ["## Stable-Baselines3's PPO at its defaults (the paper's trainer)", "",
                  f"The same configurations trained by SB3 PPO (`trainer: sb3`, runs in "
                  f"`{sb3_dir}`) next to this reproduction's.", "",
                  f"This reproduction's {settings_line(results)[0].lower()}"
                  f"{settings_line(results)[1:]}", "",
                  f"SB3's runs' {settings_line(collect_results(Path(sb3_dir)))[0].lower()}"
                  f"{settings_line(collect_results(Path(sb3_dir)))[1:]}", "",
                  fidelity_markdown(fidelity_rows, claims=claims_by_trainer(out, sb3_dir)),
                  ""]
    for other in also:  # other settings' reproductions, each with its own tables
        lines += other_settings_section(other)
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    return {"rows": rows, "training": training_rows, "claims": claims,
            "claims_steps": claims_by_reference["steps"], "figures": figures}
