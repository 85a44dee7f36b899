"""Do the identified standard errors cover the truth? Repeated experiments on one plant.

    python -m physafe.studies.stderr_coverage --out DIR [--level moderate] [--plant-seed 102]
        [--seeds 0,1,2,...] [--seconds 60]

On one simulated plant (``--level``, ``--plant-seed``), ``physafe identify``'s 60 s safe
experiment is run once per excitation seed (each a new excitation and new sensor noise;
``run_identify(..., excitation_seed=s)``, with ``--delays 0,1`` at ``severe`` as the shield
study does) and each fit's estimate is compared with the plant's identifiable value (fit.json
``true``): per parameter, the z-score ``(estimate - true) / stderr`` of every experiment, its
root mean square (1 when the standard errors are right), the largest ``|z|`` and the number
of experiments whose truth lies within 3 standard errors (the shield certifies over that
range: :func:`physafe.studies.shield_set.row_truth_inside`). An effect found absent has no
standard error and is counted by its ``absent_range``. Fits are kept in ``DIR/fits/seed_<s>``
and read back when the study runs again; the table is ``DIR/coverage.md``, the numbers
``DIR/coverage.json``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from physafe.io import atomic_write_json, atomic_write_text
from physafe.studies.shield_set import row_truth_inside

SE_FACTOR = 3.0  # the width of the range the shield certifies over, in standard errors


def _fit_rows(out: Path, level: str, plant_seed: int, seed: int, seconds: float,
              fit: tuple[str, ...] | None) -> list[dict]:
    """fit.json's parameter rows of one experiment (identified now, or read back)."""
    from physafe.identification.run import run_identify
    from physafe.studies.shield_set import identify_delays

    path = out / "fits" / f"seed_{seed}" / "fit.json"
    if not path.exists():
        run_identify(path.parent, plant=level, mismatch_seed=plant_seed, seconds=seconds,
                     figure=False, delays=identify_delays(level), excitation_seed=seed,
                     fit=fit)
    return json.loads(path.read_text())["parameters"]


def coverage(fits: dict[int, list[dict]], se_factor: float = SE_FACTOR) -> list[dict]:
    """Per parameter, over the experiments ``fits`` (seed -> fit.json rows): ``z`` (seed ->
    z-score, fitted experiments only), ``rms_z``, ``max_abs_z``, ``inside`` (experiments
    whose truth lies in the certified range), ``n``, and ``absent`` (experiments that found
    the effect absent)."""
    names = list(dict.fromkeys(r["name"] for rows in fits.values() for r in rows
                               if "true" in r))
    out = []
    for name in names:
        z, inside, n, absent = {}, 0, 0, 0
        for seed, rows in fits.items():
            r = next((r for r in rows if r["name"] == name), None)
            if r is None:
                continue
            n += 1
            inside += row_truth_inside(r, se_factor)
            if r.get("at_bound"):
                absent += 1
            else:
                z[seed] = (r["estimate"] - r["true"]) / r["stderr"]
        values = list(z.values())
        out.append({"name": name, "z": z, "n": n, "absent": absent, "inside": inside,
                    "rms_z": math.sqrt(sum(v * v for v in values) / len(values))
                    if values else math.nan,
                    "max_abs_z": max((abs(v) for v in values), default=math.nan)})
    return out


def coverage_markdown(rows: list[dict], level: str, plant_seed: int,
                      se_factor: float = SE_FACTOR) -> str:
    """The table: one line per parameter."""
    lines = [f"Plant `{level}` {plant_seed}; z = (estimate - truth) / standard error per "
             f"experiment; inside: truth within {se_factor:g} standard errors (absent "
             "effects: within their absent range).", "",
             "| parameter | experiments | found absent | RMS z | max abs z | inside |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        rms = "-" if math.isnan(r["rms_z"]) else f"{r['rms_z']:.2f}"
        top = "-" if math.isnan(r["max_abs_z"]) else f"{r['max_abs_z']:.2f}"
        lines.append(f"| {r['name']} | {r['n']} | {r['absent']} | {rms} | {top} | "
                     f"{r['inside']} / {r['n']} |")
    return "\n".join(lines) + "\n"


def run_study(out: Path, level: str = "moderate", plant_seed: int = 102,
              seeds=tuple(range(8)), seconds: float = 60.0,
              fit: tuple[str, ...] | None = None) -> dict:
    """The study (module docstring); returns {"rows": [...], "table": markdown}. ``fit``:
    the parameters fitted (default identify's for a simulated plant)."""
    if level not in ("mild", "moderate", "severe"):
        raise ValueError(f"level = {level!r}: allowed 'mild', 'moderate', 'severe'")
    seeds = [int(s) for s in seeds]
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds = {seeds!r}: allowed distinct non-negative integers")
    fits = {s: _fit_rows(out, level, plant_seed, s, seconds, fit) for s in seeds}
    rows = coverage(fits)
    table = coverage_markdown(rows, level, plant_seed)
    atomic_write_json(out / "coverage.json", {"level": level, "plant_seed": plant_seed,
                                              "seeds": seeds, "seconds": seconds,
                                              "rows": rows})
    atomic_write_text(out / "coverage.md", table)
    return {"rows": rows, "table": table}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--level", default="moderate", choices=("mild", "moderate", "severe"))
    ap.add_argument("--plant-seed", type=int, default=102)
    ap.add_argument("--seeds", default="0,1,2,3,4,5,6,7",
                    help="excitation seeds, comma-separated")
    ap.add_argument("--seconds", type=float, default=60.0, help="experiment length")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    print(run_study(args.out, args.level, args.plant_seed, seeds, args.seconds)["table"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
