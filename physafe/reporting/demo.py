"""A plant-response demo: the open-loop Aero 2 under voltage steps, as a figure."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from physafe.dynamics import CONTROL_DT, Aero2Params, rk4_step
from physafe.reporting.plotting import DOUBLE_COLUMN_IN, print_style


def simulate_open_loop(voltages: np.ndarray, x0: np.ndarray | None = None,
                       params: Aero2Params | None = None) -> np.ndarray:
    """States under a voltage sequence; voltages (T, 2) V -> states (T + 1, 4) SI."""
    x = np.zeros(4) if x0 is None else np.asarray(x0, dtype=np.float64)
    out = [x]
    for v in voltages:
        x = rk4_step(x, v, params)
        out.append(x)
    return np.stack(out)


@print_style
def run_demo(out_dir: str | Path) -> Path:
    """Write ``plant_response.png`` (free oscillation and a differential-voltage step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    steps = 200
    t = np.arange(steps + 1) * CONTROL_DT
    free = simulate_open_loop(np.zeros((steps, 2)), np.array([math.radians(20), 0, 0, 0]))
    hold = np.tile([8.15, -8.15], (steps, 1))  # 16.3 V differential holds 40 deg
    held = simulate_open_loop(hold)
    fig, ax = plt.subplots(1, 2, figsize=(DOUBLE_COLUMN_IN, 2.6), layout="constrained")
    ax[0].plot(t, np.degrees(free[:, 0]), "k-")
    ax[0].set(title="Free oscillation from 20 deg", xlabel="time [s]", ylabel="pitch [deg]")
    ax[1].plot(t, np.degrees(held[:, 0]), "k-", label="pitch")
    ax[1].axhline(40, color="0.5", ls="--", label="40 deg")
    ax[1].axhspan(-30, 30, color="0.9", label="safe band")
    ax[1].set(title="16.3 V differential step", xlabel="time [s]", ylabel="pitch [deg]")
    fig.legend(*ax[1].get_legend_handles_labels(), loc="outside lower center", ncol=3)
    path = out / "plant_response.png"
    fig.savefig(path, dpi=200)
    plt.close(fig)
    return path
