"""The report's figures at print size: what a user puts in a paper.

Each figure function is drawn on small hand-made results; the checks measure the saved PNG
(its width in inches at the saved dpi, read back with Pillow) and the drawn figure (every
text's size in points, every legend's box against every axes' box, every data marker's
disc against its axes) rather than trusting the sizes passed in. A double-column figure is
at most 7 in wide, a single-column one 3.5 in; no text under 8 pt; no legend over an axes;
no marker cut by an axes' edge (the MPC sits at zero violations, i.e. on an axis).
"""

from __future__ import annotations

import csv
import math

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import PathCollection  # noqa: E402
from matplotlib.text import Text  # noqa: E402
from PIL import Image  # noqa: E402

from physafe.reporting import fidelity, pareto, report  # noqa: E402
from physafe.reporting.plotting import PRINT_RC  # noqa: E402

DPI = 200  # save_figure's PNG resolution


@pytest.fixture
def drawn(monkeypatch):
    """Keep every figure the functions close, to inspect it after saving."""
    figures = []
    real_close = plt.close

    def keep(fig=None):
        figures.append(fig)

    monkeypatch.setattr(plt, "close", keep)
    yield figures
    for fig in figures:
        real_close(fig)


def _row(config, rate, rmse, controller=False, integral=None):
    return {"reference": "profile", "reference_controller": controller, "config": config,
            "name": config, "n_seeds": 1 if controller else 3, "lam": 150.0,
            "violation_rate_mean": rate, "violation_rate_std": 0.0 if controller else 0.02,
            "violation_integral_deg_s_mean": rate * 100 if integral is None else integral,
            "violation_integral_deg_s_std": 0.0 if controller else 2.0,
            "rmse_safe_deg_mean": rmse, "rmse_safe_deg_std": 0.0 if controller else 0.1}


PARETO_ROWS = [
    _row("naive", 0.39, 10.3), _row("balanced", 0.28, 7.13), _row("overpenalised", 0.06, 8.96),
    _row("balanced__safety.lam=30__safety.horizon=6", 0.05, 7.2),
    _row("ppo_lagrangian", 0.014, 7.58), _row("mpc", 0.0, 6.76, controller=True),
    _row("lqi", 0.386, 14.08, controller=True),
]


def _results(tmp_path, n_seeds=2):
    """Per-run results as summary.collect_results returns them, with progress.csv files."""
    time = np.arange(0, 30.0, 0.1)
    target = 40 * np.sign(np.sin(time / 8))
    results = []
    for c, (config, lam) in enumerate((("naive", 0.0), ("balanced", 150.0),
                                       ("overpenalised", 1000.0))):
        for seed in range(n_seeds):
            run = tmp_path / config / f"seed_{seed}"
            run.mkdir(parents=True)
            with open(run / "progress.csv", "w", newline="") as f:
                w = csv.DictWriter(f, ["global_step", *(k for k, _ in report.CURVES)])
                w.writeheader()
                for u in range(1, 11):
                    w.writerow({"global_step": 4096 * u,
                                **{k: math.sin(u + c + seed) for k, _ in report.CURVES}})
            theta = np.clip(target, -31 + c, 31 - c) + 0.3 * seed
            profile = {"rmse_deg": 9.0 + c + seed, "violation_rate": 0.3 - 0.1 * c}
            results.append({"config": config, "name": config, "lam": lam, "seed": seed,
                            "run_dir": str(run), "reference_controller": False,
                            "profile": profile, "steps": profile,
                            "profile_trace": {"time": time.tolist(),
                                              "target_deg": target.tolist(),
                                              "theta_deg": theta.tolist()}})
    for config, rate in (("mpc", 0.0), ("lqi", 0.386)):
        results.append({"config": config, "name": config.upper(), "seed": 0,
                        "reference_controller": True,
                        "profile": {"rmse_deg": 10.3, "violation_rate": rate}})
    return results


def _check(fig, png, max_width_in):
    width_in = Image.open(png).size[0] / DPI
    assert width_in <= max_width_in + 0.03, f"{png.name}: {width_in:.2f} in wide"
    assert fig.get_size_inches()[0] <= max_width_in + 1e-9
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for text in fig.findobj(Text):
        if text.get_visible() and text.get_text().strip():
            assert text.get_fontsize() >= 8.0, (png.name, text.get_text(), text.get_fontsize())
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    for legend in legends:
        box = legend.get_window_extent(renderer)
        for ax in fig.axes:
            assert not box.overlaps(ax.bbox), f"{png.name}: a legend lies over an axes"
    for ax in fig.axes:
        _check_markers_inside(ax, fig, png.name)


def _check_markers_inside(ax, fig, name):
    """Every data marker's disc (radius from its size in points) lies inside the axes."""
    box = ax.bbox
    px_per_pt = fig.dpi / 72
    discs = []
    for coll in ax.collections:
        if isinstance(coll, PathCollection) and len(coll.get_offsets()):
            sizes = coll.get_sizes()
            for k, xy in enumerate(coll.get_offsets()):
                s = sizes[k % len(sizes)]
                discs.append((ax.transData.transform(xy), math.sqrt(s) / 2 * px_per_pt))
    for line in ax.get_lines():
        if line.get_marker() not in (None, "None", "", " ") and line.get_visible():
            xy = line.get_xydata()
            for p in line.get_transform().transform(xy[np.isfinite(xy).all(1)]):
                discs.append((p, line.get_markersize() / 2 * px_per_pt))
    for (x, y), r in discs:
        assert (box.x0 <= x - r and x + r <= box.x1 and box.y0 <= y - r
                and y + r <= box.y1), f"{name}: a marker at {x:.0f},{y:.0f} px is cut"


def test_pareto_figure_at_print_size_keeps_the_mpc_whole_and_the_legend_off_the_data(
        tmp_path, drawn):
    pareto.plot_pareto(tmp_path, PARETO_ROWS, {"balanced__safety.lam=30__safety.horizon=6"})
    _check(drawn[-1], tmp_path / "pareto.png", 7.0)


def test_the_marker_check_sees_a_marker_cut_at_the_axes_corner(tmp_path):
    """The check above fails on the old layout: xlim(left=0) with the MPC at x = 0."""
    fig, ax = plt.subplots(figsize=(3.5, 3))
    ax.scatter([0.0, 0.3], [6.76, 10.0], s=70)
    ax.set_xlim(left=0)
    fig.canvas.draw()
    with pytest.raises(AssertionError, match="is cut"):
        _check_markers_inside(ax, fig, "old")
    plt.close(fig)


def test_report_figures_at_print_size(tmp_path, drawn):
    results = _results(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    report.plot_profile(out, results, 30.0)
    _check(drawn[-1], out / "profile.png", 7.0)
    report.plot_training_curves(out, results)
    _check(drawn[-1], out / "training_curves.png", 7.0)
    report.plot_tradeoff(out, results)
    _check(drawn[-1], out / "tradeoff.png", 3.5)


def test_safety_curves_at_print_size(tmp_path, drawn):
    results = _results(tmp_path)
    for r in results:
        if not r["reference_controller"]:
            with open(f"{r['run_dir']}/eval_curve.csv", "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["update", "global_step", "violation_rate", "rmse_safe_deg"])
                for u in range(1, 6):
                    w.writerow([u, 4096 * u, 0.3 / u, 8 + 4 / u])
    pareto.plot_safety_curves(tmp_path, results, 8.1, 0.05)
    _check(drawn[-1], tmp_path / "safety_curves.png", 7.0)


def test_fidelity_figure_at_print_size(tmp_path, drawn):
    step = np.arange(0, 500_001, 50_000, dtype=float)
    rows = []
    for config, lam in (("naive", 0.0), ("balanced", 150.0), ("overpenalised", 1000.0)):
        for trainer in ("physafe", "sb3"):
            curve = {"episode_return_mean": -30 + step / 1e5, "cost_rate": 0.3 - step / 2e6}
            rows.append({"config": config, "lam": lam, "trainer": trainer, "n": 3,
                         "curve": {"step": step, **curve},
                         "curve_min": {k: v - 1 for k, v in curve.items()},
                         "curve_max": {k: v + 1 for k, v in curve.items()}})
    fidelity.plot_fidelity(tmp_path, rows)
    _check(drawn[-1], tmp_path / "fidelity_curves.png", 7.0)


def test_print_style_is_restored_after_drawing(tmp_path, drawn):
    before = matplotlib.rcParams["font.size"]
    pareto.plot_pareto(tmp_path, PARETO_ROWS, set())
    assert matplotlib.rcParams["font.size"] == before
    assert PRINT_RC["font.size"] >= 8


def test_robustness_figure_at_print_size(tmp_path, drawn):
    from physafe.studies import robustness

    levels = ["none", "mild", "moderate", "severe"]
    rows = []
    for c, controller in enumerate(("naive", "balanced", "mpc_identified")):
        for k, level in enumerate(levels):
            row = {"controller": controller, "level": level}
            for m, base in (("violation_rate", 0.3 - 0.1 * c), ("rmse_safe_deg", 7 + k)):
                row.update({f"{m}_mean": base, f"{m}_min": base * 0.9, f"{m}_max": base * 1.1})
            rows.append(row)
    robustness.plot(tmp_path, rows, levels)
    _check(drawn[-1], tmp_path / "robustness.png", 7.0)


def test_demo_figure_at_print_size(tmp_path, drawn):
    from physafe.reporting.demo import run_demo

    path = run_demo(tmp_path)
    _check(drawn[-1], path, 7.0)
