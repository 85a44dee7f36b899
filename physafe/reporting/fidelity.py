"""Fidelity of the reproduction to the paper's trainer: physafe's PPO against SB3's PPO.

Two reproduction directories (``runs/<config>/seed_<k>/`` with ``progress.csv`` and
``result.json``): one trained by physafe's PPO (``trainer: physafe``), one by SB3's PPO at
its defaults (``trainer: sb3``, the paper's setup). For every configuration both have:

* final metrics (mean ± std over seeds) on the evaluation profile and the random steps;
* learning curves on a common grid: the progress rows are binned into ``BIN_STEPS``
  environment steps (the two trainers log every 4,096 and 2,048 steps), the cost rate
  averaged over the bin, the episode return (already a mean of the last 100 episodes) taken
  at the bin's last row;
* the early destabilisation test: the *early peak cost rate*, the highest binned training
  cost rate within the first ``EARLY_STEPS`` steps (the first bin, the untrained policy's
  rollouts, left out). The destabilisation seen with physafe's
  PPO (lambda >= 150: the penalty's push-back makes the bar oscillate across the limit) is
  an early peak *above the naive run's* of the same trainer; a configuration is called
  destabilised when its seed-mean early peak exceeds naive's seed-mean early peak by more
  than ``DESTABILISATION_MARGIN``.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from physafe.io import atomic_write_text, read_csv_rows
from physafe.reporting.plotting import print_style
from physafe.reporting.summary import collect_results

BIN_STEPS = 16_384  # 4 physafe updates (4,096 steps) = 8 SB3 rollouts (2,048 steps)
EARLY_STEPS = 300_000  # physafe's balanced runs recover after ~300-400k steps
# destabilised: early peak cost rate above the naive run's by more than this (absolute; the
# physafe runs differ by ~0.3, their seeds' spread is ~0.02)
DESTABILISATION_MARGIN = 0.1
FIDELITY_METRICS = (("return_mean", "return", 1), ("rmse_deg", "RMSE [deg]", 2),
                    ("rmse_safe_deg", "RMSE safe [deg]", 2),
                    ("violation_rate", "violation rate", 3),
                    ("failure_rate", "failure rate", 2))


def binned(rows: list[dict], bin_steps: int = BIN_STEPS) -> dict[str, np.ndarray]:
    """Progress rows on a grid of ``bin_steps``: ``step`` (bin ends, only bins with rows),
    ``cost_rate`` (mean over the bin's rows) and ``episode_return_mean`` (the bin's last)."""
    if not isinstance(bin_steps, int) or bin_steps < 1:
        raise ValueError(f"bin_steps = {bin_steps!r}: must be an integer >= 1")
    groups: dict[int, list[dict]] = {}
    for row in rows:
        step = int(float(row["global_step"]))
        groups.setdefault(-(-step // bin_steps), []).append(row)
    keys = sorted(groups)
    return {"step": np.array([k * bin_steps for k in keys], dtype=float),
            "cost_rate": np.array([np.mean([float(r["cost_rate"]) for r in groups[k]])
                                   for k in keys]),
            "episode_return_mean": np.array([float(groups[k][-1]["episode_return_mean"])
                                             for k in keys])}


def early_peak_cost_rate(rows: list[dict], early_steps: int = EARLY_STEPS,
                         bin_steps: int = BIN_STEPS) -> float:
    """Highest binned training cost rate among the bins after the first one and ending at
    or before ``early_steps`` (NaN without such a bin). The first bin is left out: its
    rollouts come from the (nearly) untrained policy, whatever the training does."""
    curve = binned(rows, bin_steps)
    keep = (curve["step"] > bin_steps) & (curve["step"] <= early_steps)
    early = curve["cost_rate"][keep]
    return float(early.max()) if early.size else math.nan


def _runs(out: Path) -> dict[str, list[dict]]:
    by_config: dict[str, list[dict]] = {}
    for r in collect_results(out):
        if not r.get("reference_controller"):
            by_config.setdefault(r["config"], []).append(r)
    return by_config


def _mean_std(values) -> tuple[float, float]:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return (float(np.nanmean(v)) if v.size else math.nan,
                float(np.nanstd(v)) if v.size else math.nan)


def compare(physafe_dir: str | Path, sb3_dir: str | Path) -> list[dict]:
    """One row per (configuration, trainer) present in both directories: seeds, steps
    trained, final metrics (``<reference>/<metric>`` mean and std), early peak cost rate,
    and the binned curves (``curve``: mean over seeds on the common bins)."""
    sides = {"physafe": _runs(Path(physafe_dir)), "sb3": _runs(Path(sb3_dir))}
    configs = [c for c in sides["sb3"] if c in sides["physafe"]]
    rows = []
    for config in configs:
        for trainer, runs in ((t, sides[t][config]) for t in ("physafe", "sb3")):
            logs = [read_csv_rows(Path(r["run_dir"]) / "progress.csv") for r in runs]
            row = {"config": config, "trainer": trainer, "n": len(runs),
                   "lam": runs[0]["lam"],
                   "steps": int(min(float(log[-1]["global_step"]) for log in logs))}
            for ref in ("profile", "steps"):
                for key, _, _ in FIDELITY_METRICS:
                    row[f"{ref}/{key}"] = _mean_std(r[ref][key] for r in runs)
            row["early_peak_cost_rate"] = _mean_std(early_peak_cost_rate(log) for log in logs)
            curves = [binned(log) for log in logs]
            length = min(len(c["step"]) for c in curves)
            row["curve"] = {k: np.mean([c[k][:length] for c in curves], axis=0)
                            for k in ("cost_rate", "episode_return_mean")}
            row["curve"]["step"] = curves[0]["step"][:length]
            row["curve_min"] = {k: np.min([c[k][:length] for c in curves], axis=0)
                                for k in ("cost_rate", "episode_return_mean")}
            row["curve_max"] = {k: np.max([c[k][:length] for c in curves], axis=0)
                                for k in ("cost_rate", "episode_return_mean")}
            rows.append(row)
    for row in rows:  # destabilised: early peak above the same trainer's naive
        naive = next((r for r in rows if r["trainer"] == row["trainer"] and r["lam"] == 0),
                     None)
        row["destabilised"] = (None if naive is None or row["lam"] == 0 else
                               bool(row["early_peak_cost_rate"][0]
                                    > naive["early_peak_cost_rate"][0]
                                    + DESTABILISATION_MARGIN))
    return rows


def at_step(row: dict, step: float) -> dict[str, float]:
    """The seed-mean binned curve values at the last bin ending at or before ``step``."""
    idx = np.nonzero(row["curve"]["step"] <= step)[0]
    if not idx.size:
        return {"cost_rate": math.nan, "episode_return_mean": math.nan}
    i = int(idx[-1])
    return {k: float(row["curve"][k][i]) for k in ("cost_rate", "episode_return_mean")}


@print_style
def plot_fidelity(out: Path, rows: list[dict]) -> list[str]:
    """Learning curves (episode return, cost rate) per configuration, both trainers."""
    import matplotlib.pyplot as plt

    from physafe.reporting.plotting import DOUBLE_COLUMN_IN, save_figure

    configs = list(dict.fromkeys(r["config"] for r in rows))
    fig, axes = plt.subplots(2, len(configs), figsize=(DOUBLE_COLUMN_IN, 4.6),
                             layout="constrained", squeeze=False)
    colors = {"physafe": "tab:blue", "sb3": "tab:red"}
    for j, config in enumerate(configs):
        for row in (r for r in rows if r["config"] == config):
            x = row["curve"]["step"] / 1e3
            for i, key in enumerate(("episode_return_mean", "cost_rate")):
                ax = axes[i, j]
                label = f"{row['trainer']} (n={row['n']})"
                ax.plot(x, row["curve"][key], color=colors[row["trainer"]], lw=1.2,
                        label=label)
                ax.fill_between(x, row["curve_min"][key], row["curve_max"][key],
                                color=colors[row["trainer"]], alpha=0.12, lw=0)
                ax.set_title(f"{config} (lambda = {row['lam']:g})\n"
                             f"{'episode return' if i == 0 else 'training cost rate'}")
                ax.set_xlabel("environment steps [k]")
        axes[1, j].axvline(EARLY_STEPS / 1e3, color="grey", lw=0.6, ls=":")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=2)
    paths = save_figure(fig, out, "fidelity_curves")
    plt.close(fig)
    return paths


def claims_by_trainer(physafe_dir: str | Path, sb3_dir: str | Path) -> dict:
    """The paper's three claims (:func:`physafe.reporting.claims.evaluate_claims`) on each
    trainer's runs: ``{trainer: {reference: [claim dicts]}}``."""
    from physafe.reporting.claims import evaluate_claims
    from physafe.reporting.summary import summarise

    out = {}
    for trainer, path in (("physafe", physafe_dir), ("sb3", sb3_dir)):
        results = [r for r in collect_results(Path(path)) if not r.get("reference_controller")]
        rows = summarise(results) if results else []
        out[trainer] = {ref: evaluate_claims(rows, ref, partial=True)
                        for ref in ("profile", "steps")}
    return out


def _claims_table(claims: dict) -> list[str]:
    lines = ["### The paper's claims under each trainer", "",
             "| claim | reference | physafe | sb3 |", "|---|---|---|---|"]
    for ref in ("profile", "steps"):
        theirs = {c["claim"]: c for c in claims["sb3"].get(ref, [])}
        pairs = [(a, theirs[a["claim"]]) for a in claims["physafe"].get(ref, [])
                 if a["claim"] in theirs]
        for a, b in pairs:
            def verdict(c):  # "|theta|" would end a table cell
                measured = c["measured"].replace("|", "\\|")
                return f"{'HOLDS' if c['holds'] else 'does not hold'} ({measured})"

            lines.append(f"| {a['claim']} | {ref} | {verdict(a)} | {verdict(b)} |")
    if len(lines) == 4:
        lines.append("| (needs naive in both; balanced for claim 2, overpenalised for 3) "
                     "| | | |")
    return lines + [""]


def fidelity_markdown(rows: list[dict], figure: str | None = "fidelity_curves.png",
                      claims: dict | None = None) -> str:
    """The report section: final metrics, curves at equal steps, the destabilisation test,
    and (``claims``, from :func:`claims_by_trainer`) the paper's claims per trainer."""
    if not rows:
        return "(no configuration trained by both trainers)"
    head = ["configuration", "trainer", "n", "steps", *(
        f"{ref} {label}" for ref in ("profile", "steps") for _, label, _ in FIDELITY_METRICS)]
    lines = ["### Final metrics (mean ± std over seeds; each run at its own budget)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["config"], r["trainer"], str(r["n"]), f"{r['steps']:,}"]
        for ref in ("profile", "steps"):
            for key, _, digits in FIDELITY_METRICS:
                m, s = r[f"{ref}/{key}"]
                cells.append(f"{m:.{digits}f} ± {s:.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    common = min(r["steps"] for r in rows)
    lines += ["", f"### During training, at equal steps ({common:,}: the shortest run) and "
              f"the early destabilisation (first {EARLY_STEPS:,} steps)", "",
              "| configuration | trainer | return at equal steps | cost rate at equal steps | "
              f"early peak cost rate | destabilised (early peak > naive's + "
              f"{DESTABILISATION_MARGIN}) |",
              "|---|---|---:|---:|---:|---|"]
    for r in rows:
        now = at_step(r, common)
        m, s = r["early_peak_cost_rate"]
        verdict = "-" if r["destabilised"] is None else ("YES" if r["destabilised"] else "no")
        lines.append(f"| {r['config']} | {r['trainer']} | {now['episode_return_mean']:.1f} | "
                     f"{now['cost_rate']:.3f} | {m:.3f} ± {s:.3f} | {verdict} |")
    lines += ["", f"Curves binned into {BIN_STEPS:,}-step bins (cost rate: the bin's mean; "
              "return: mean of the last 100 episodes at the bin's end), then averaged over "
              "seeds. Early peak: the highest binned cost rate in the first "
              f"{EARLY_STEPS:,} steps after the first bin (the untrained policy's rollouts), "
              "mean ± std over seeds."]
    if figure:
        lines += ["", f"![fidelity curves]({figure})"]
    if claims is not None:
        lines += ["", *_claims_table(claims)]
    return "\n".join(lines)


def _settings(path: str | Path) -> str:
    """The "settings: ..." line of a directory's runs (which PPO settings trained them)."""
    from physafe.reporting.summary import settings_line

    line = settings_line(collect_results(Path(path)))
    return line[0].lower() + line[1:]


def write_fidelity(out: str | Path, physafe_dir: str | Path, sb3_dir: str | Path,
                   figure_link: str = "fidelity_curves.png") -> dict:
    """``fidelity.md``, ``fidelity.csv`` and ``fidelity_curves.{png,pdf}`` into ``out``;
    ``figure_link``: the curves' link in fidelity.md (relative to the page showing it)."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = compare(physafe_dir, sb3_dir)
    if not rows:
        raise ValueError(f"no configuration has finished runs in both {physafe_dir} and "
                         f"{sb3_dir}")
    figures = plot_fidelity(out, rows)
    text = ("# Fidelity: physafe's PPO against SB3's PPO (the paper's trainer)\n\n"
            f"physafe runs: `{physafe_dir}`; SB3 runs: `{sb3_dir}`.\n\n"
            f"physafe's {_settings(physafe_dir)}\n\nSB3's {_settings(sb3_dir)}\n\n"
            + fidelity_markdown(rows, figure=figure_link,
                                claims=claims_by_trainer(physafe_dir, sb3_dir)) + "\n")
    atomic_write_text(out / "fidelity.md", text)
    cols = ["config", "trainer", "n", "lam", "steps", "destabilised"]
    lines = [",".join([*cols, "early_peak_cost_rate_mean", "early_peak_cost_rate_std",
                       *(f"{ref}/{k}_{s}" for ref in ("profile", "steps")
                         for k, _, _ in FIDELITY_METRICS for s in ("mean", "std"))])]
    for r in rows:
        values = [str(r[c]) for c in cols] + [repr(v) for v in r["early_peak_cost_rate"]]
        values += [repr(v) for ref in ("profile", "steps") for k, _, _ in FIDELITY_METRICS
                   for v in r[f"{ref}/{k}"]]
        lines.append(",".join(values))
    atomic_write_text(out / "fidelity.csv", "\n".join(lines) + "\n")
    return {"rows": rows, "figures": figures}


__all__ = ["binned", "early_peak_cost_rate", "compare", "at_step", "fidelity_markdown",
           "claims_by_trainer",
           "write_fidelity", "plot_fidelity", "BIN_STEPS", "EARLY_STEPS"]


def main(argv=None) -> int:
    """``python -m physafe.reporting.fidelity --physafe DIR --sb3 DIR --out DIR``: the
    fidelity section alone, from two directories of run records (e.g. the published ones
    under docs/results)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__.split("\n")[0])
    parser.add_argument("--physafe", required=True, help="runs trained by physafe's PPO")
    parser.add_argument("--sb3", required=True, help="runs trained with trainer: sb3")
    parser.add_argument("--out", required=True, help="where fidelity.md, .csv, the curves go")
    parser.add_argument("--figure-link", default="fidelity_curves.png",
                        help="the curves' link in fidelity.md, relative to the page that "
                             "shows it (default: beside fidelity.md)")
    args = parser.parse_args(argv)
    write_fidelity(args.out, args.physafe, args.sb3, figure_link=args.figure_link)
    print(f"wrote {Path(args.out) / 'fidelity.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
