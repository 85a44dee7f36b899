"""The Pareto front of tracking against safety, and safety over the course of training.

A setting is one configuration label of an output directory (a grid point of a sweep, or
a plain configuration such as a baseline). Both objectives are minimised: the safe-target
RMSE on the profile and a violation measure (rate, or integral). A setting is on the front
when no other setting is at least as good in both and better in one (on the seed means).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from physafe.reporting.plotting import DOUBLE_COLUMN_IN, STYLES, print_style, save_figure
from physafe.reporting.summary import eval_curve

PARETO_AXES = (("violation_rate", "profile violation rate (fraction of steps)"),
               ("violation_integral_deg_s", "profile violation integral [deg s]"))
BASELINE_MARKERS = ("s", "D", "^", "v", "X", "h", "<", ">", "p")  # "*", "P": MPC, LQI


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the non-dominated points (minimising both coordinates), by ascending x.

    NaN points are never on the front.
    """
    finite = [i for i, (x, y) in enumerate(points) if math.isfinite(x) and math.isfinite(y)]
    front = []
    for i in finite:
        xi, yi = points[i]
        dominated = any(points[j][0] <= xi and points[j][1] <= yi
                        and (points[j][0] < xi or points[j][1] < yi) for j in finite)
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: points[i])


def _profile_rows(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r["reference"] == "profile"]


def front_members(rows: list[dict], x_key: str = "violation_rate") -> list[str]:
    """Configuration labels on the front (trained settings only, controllers excluded)."""
    trained = [r for r in _profile_rows(rows) if not r["reference_controller"]]
    points = [(r[f"{x_key}_mean"], r["rmse_safe_deg_mean"]) for r in trained]
    return [trained[i]["config"] for i in pareto_front(points)]


def _short(label: str) -> str:
    """``balanced__safety.lam=10__safety.horizon=3`` -> ``balanced lam=10 horizon=3``."""
    parts = label.split("__")
    return " ".join([parts[0]] + [p.split("=")[0].rsplit(".", 1)[-1] + "=" + p.split("=", 1)[1]
                                  for p in parts[1:]])


@print_style
def plot_pareto(out: Path, rows: list[dict], grid_configs: set[str]) -> list[str]:
    """Safe-target RMSE against violation rate and integral, one point per setting.

    Error bars: std over seeds; grid settings as grey circles labelled by their values,
    every other configuration (the baselines) with its own marker, the reference
    controllers as stars/plus; the front over all trained settings drawn as a step line.
    Double-column width; the legend below both panels, so it covers no data, and margins
    on every side, so a point on an axis (the MPC at zero violations) is drawn whole.
    """
    import matplotlib.pyplot as plt

    prof = _profile_rows(rows)
    trained = [r for r in prof if not r["reference_controller"]]
    fig, axes = plt.subplots(1, 2, figsize=(DOUBLE_COLUMN_IN, 3.4), layout="constrained")
    for ax, (x_key, x_title) in zip(axes, PARETO_AXES):
        baseline_i = 0
        xs = [r[f"{x_key}_mean"] for r in prof if math.isfinite(r[f"{x_key}_mean"])]
        mid = (min(xs) + max(xs)) / 2 if xs else 0.0  # labels point inwards, inside the figure
        for r in trained:
            x, y = r[f"{x_key}_mean"], r["rmse_safe_deg_mean"]
            xe, ye = r[f"{x_key}_std"], r["rmse_safe_deg_std"]
            if r["config"] in grid_configs:
                ax.errorbar(x, y, xerr=xe, yerr=ye, fmt="o", ms=4, color="0.45",
                            mfc="white", capsize=2, lw=0.8)
                right = x > mid
                ax.annotate(_short(r["config"]), (x, y), color="0.3",
                            xytext=(-3 if right else 3, 3), textcoords="offset points",
                            ha="right" if right else "left")
            else:
                marker = BASELINE_MARKERS[baseline_i % len(BASELINE_MARKERS)]
                baseline_i += 1
                ax.errorbar(x, y, xerr=xe, yerr=ye, fmt=marker, ms=5, color="0.0",
                            capsize=2, lw=0.8, label=f"{r['config']} (n={r['n_seeds']})")
        for r in prof:
            if r["reference_controller"]:
                ax.scatter(r[f"{x_key}_mean"], r["rmse_safe_deg_mean"], s=70, color="0.0",
                           marker="*" if r["config"] == "mpc" else "P", zorder=4,
                           label=f"{r['name']} (reference)")
        points = [(r[f"{x_key}_mean"], r["rmse_safe_deg_mean"]) for r in trained]
        front = pareto_front(points)
        if front:
            fx = [points[i][0] for i in front]
            fy = [points[i][1] for i in front]
            ax.step(fx, fy, where="post", color="0.0", ls="--", lw=1.0, label="Pareto front")
        if any(r["config"] in grid_configs for r in trained):
            ax.plot([], [], "o", color="0.45", mfc="white", label="grid setting")
        ax.set_xlabel(x_title)
        ax.set_ylabel("safe-target RMSE on the profile [deg]")
        ax.margins(0.08)  # no xlim(left=0): it cut the MPC's marker (x = 0) in half
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3)
    paths = save_figure(fig, out, "pareto")
    plt.close(fig)
    return paths


@print_style
def plot_safety_curves(out: Path, results: list[dict], rmse_limit: float,
                       safe_rate: float) -> list[str]:
    """Profile violation rate and safe-target RMSE against training steps, per
    configuration (mean line, min-max band over seeds); only runs with an eval curve."""
    import matplotlib.pyplot as plt

    curves: dict[str, list[list[dict]]] = {}
    for r in results:
        if not r.get("reference_controller"):
            curve = eval_curve(r["run_dir"])
            if curve:
                curves.setdefault(r["config"], []).append(curve)
    if not curves:
        return []
    fig, axes = plt.subplots(1, 2, figsize=(DOUBLE_COLUMN_IN, 3.0), layout="constrained")
    for i, (config, runs) in enumerate(curves.items()):
        length = min(len(c) for c in runs)
        steps = np.array([row["global_step"] for row in runs[0][:length]])
        style = STYLES[i % len(STYLES)]
        for ax, key in zip(axes, ("violation_rate", "rmse_safe_deg")):
            values = np.array([[row[key] for row in c[:length]] for c in runs])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                ax.plot(steps, values.mean(0), color=style["color"], ls=style["ls"], lw=1.3,
                        label=f"{config} ({len(runs)} seeds)")
                ax.fill_between(steps, values.min(0), values.max(0), color=style["color"],
                                alpha=0.1, lw=0)
    axes[0].axhline(safe_rate, color="0.5", lw=0.8, ls=":", label=f"safe: <= {safe_rate}")
    if math.isfinite(rmse_limit):
        axes[1].axhline(rmse_limit, color="0.5", lw=0.8, ls=":",
                        label=f"safe: <= {rmse_limit:.2f} deg (1.2 x MPC)")
    axes[0].set_ylabel("profile violation rate")
    axes[1].set_ylabel("profile safe-target RMSE [deg]")
    axes[1].set_yscale("log")
    handles, labels = [], []
    for ax in axes:
        ax.set_xlabel("environment steps")
        for h, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels:
                handles.append(h)
                labels.append(label)
    fig.legend(handles, labels, loc="outside lower center", ncol=3)
    paths = save_figure(fig, out, "safety_curves")
    plt.close(fig)
    return paths


__all__ = ["pareto_front", "front_members", "plot_pareto", "plot_safety_curves"]
