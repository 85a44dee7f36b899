"""Benchmark of ``physafe identify`` (issue 9): 60 s of data identified on one core.

* Wall time of :func:`physafe.identification.identify` on 60 s (600 samples, 10 Hz) of a
  noisy safe excitation of ``moderate`` plants (three plants, seeds 1-3; all ten fitted
  parameters of ``physafe identify --plant``), medians, against the 10 s target;
* the Jacobian the fit needs, timed two ways on the same 16 windows x 30 samples: the
  shipped batched central differences (one pass of the torch RK4 with every perturbation
  in the batch) against forward-mode autodiff (``torch.func.vmap`` over ``torch.func.jvp``,
  the same tangents), and their largest relative difference.

Run: ``python bench/bench_identify.py [--out bench/results]``; writes ``identify.json`` and
``identify.md``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from physafe.dynamics import Aero2Params
from physafe.envs.task import make_task
from physafe.identification.excite import record_excitation
from physafe.identification.fit import _View as View  # noqa: PLC2701 - the fit's own view
from physafe.identification.fit import identifiable_values, identify, simulate
from physafe.identification.run import PLANT_FIT


def time_fits(seeds=(1, 2, 3), seconds=60.0) -> list[dict]:
    rows = []
    for seed in seeds:
        task = make_task(mismatch="moderate", mismatch_seed=seed)
        record, _ = record_excitation(task, seconds, seed=seed, noise=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            result = identify([record], PLANT_FIT)
            elapsed = time.perf_counter() - t0
        truth = identifiable_values(task.plant.params)
        errors = {n: 100.0 * (result.estimate[n] / truth[n] - 1.0) for n in PLANT_FIT}
        rows.append({"seed": seed, "seconds": elapsed, "iterations": result.iterations,
                     "error_percent": errors, "warnings": result.warnings})
    return rows


def time_jacobians(repeats: int = 3) -> dict:
    names = ("Kpp", "Dp", "Ksp", "K", "tau", "K1_scale", "tau1_scale")
    p = Aero2Params()
    gen = torch.Generator().manual_seed(0)
    w, length, n_g = 16, 30, len(names)
    volts = torch.randn(w, length, 2, generator=gen, dtype=torch.float64) * 6
    x0 = torch.zeros(w, 4, dtype=torch.float64)
    scale = torch.tensor([getattr(p, n) for n in names], dtype=torch.float64)

    def states(z, x):
        reps = x.shape[0] // w
        view = View(p, {n: scale[i] * torch.exp(z[..., i]) for i, n in enumerate(names)})
        return simulate(view, x, volts.repeat(reps, 1, 1), 0.1)

    z = torch.zeros(n_g, dtype=torch.float64)
    d, h = n_g + 4, 1e-6

    def central():
        dz = torch.zeros(2 * d, n_g, dtype=torch.float64)
        dx = torch.zeros(2 * d, 4, dtype=torch.float64)
        for j in range(d):
            (dz if j < n_g else dx)[2 * j, j % n_g if j < n_g else j - n_g] = h
            (dz if j < n_g else dx)[2 * j + 1, j % n_g if j < n_g else j - n_g] = -h
        out = states((z[None] + dz).repeat_interleave(w, 0), (x0[None] + dx[:, None])
                     .reshape(-1, 4)).reshape(2 * d, w, length, 4)
        return (out[0::2] - out[1::2]) / (2 * h)

    def forward_mode():
        tz = torch.eye(d, n_g, dtype=torch.float64)
        tx = torch.zeros(d, w, 4, dtype=torch.float64)
        for j in range(4):
            tx[n_g + j, :, j] = 1.0
        return torch.func.vmap(lambda a, b: torch.func.jvp(states, (z, x0), (a, b))[1])(tz, tx)

    timings = {}
    results = {}
    for name, fn in (("central_differences", central), ("forward_mode_jvp", forward_mode)):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            with torch.no_grad():
                results[name] = fn()
            times.append(time.perf_counter() - t0)
        timings[name] = float(np.median(times))
    a, b = results["central_differences"], results["forward_mode_jvp"]
    rel = float((a - b).abs().max() / b.abs().max())
    return {**timings, "speedup": timings["forward_mode_jvp"] / timings["central_differences"],
            "max_relative_difference": rel}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="bench/results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    fits = time_fits()
    jac = time_jacobians()
    median = float(np.median([r["seconds"] for r in fits]))
    result = {"python": sys.version.split()[0], "torch": torch.__version__,
              "machine": platform.machine(), "threads": 1, "fits": fits,
              "median_fit_seconds": median, "target_seconds": 10.0, "jacobian": jac}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "identify.json").write_text(json.dumps(result, indent=1))
    lines = ["# Identification benchmark", "",
             "60 s of noisy data (10 Hz) from a safe excitation of `moderate` plants; all "
             f"ten parameters of `physafe identify --plant`; one core. Median fit time "
             f"**{median:.2f} s** (target < 10 s: {10.0 / median:.1f}x margin).", "",
             "| plant seed | fit [s] | LM iterations | largest |error| (excluding Dp, "
             "v_deadzone, Dc) | Dp error |", "|---|---|---|---|---|"]
    for r in fits:
        strong = max(abs(v) for k, v in r["error_percent"].items()
                     if k not in ("Dp", "v_deadzone", "Dc"))
        lines.append(f"| {r['seed']} | {r['seconds']:.2f} | {r['iterations']} | "
                     f"{strong:.2f} % | {r['error_percent']['Dp']:+.1f} % |")
    lines += ["", "Jacobian of 16 windows x 30 samples, 7 parameters + 4 state directions "
              "(median of 3):", "",
              f"- batched central differences: {jac['central_differences'] * 1e3:.0f} ms",
              f"- forward-mode autodiff (vmap of jvp): {jac['forward_mode_jvp'] * 1e3:.0f} ms",
              f"- ratio: {jac['speedup']:.1f}x; largest relative difference "
              f"{jac['max_relative_difference']:.1e}", ""]
    (out / "identify.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
