"""Copy a study's small summary files into docs/results/NAME, for the results page.

    python docs/results/publish.py --from results/reproduce --to docs/results/reproduce --readme

copies ``summary.csv``, ``training.csv``, ``table.md`` and the PNG figures that
``physafe reproduce`` / ``physafe report`` wrote (never the runs' checkpoints or
policies; with ``--runs`` each finished run's record: ``config.yaml``, ``plant.json``,
``progress.csv``, ``result.json``, all a report reads, so that a study too costly to
repeat for every report, e.g. SB3's runs, is data in the repository), writes
``SOURCE.md`` with the command that made them and ``figures.md`` (the figures as Markdown
images, included by docs/results.md), and with ``--readme`` puts the evaluation
profile table into README.md between its ``results-table`` markers. ``make docs-results``
runs it on the main job's directory.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FILES = ("summary.csv", "training.csv", "table.md")
RUN_FILES = ("config.yaml", "plant.json", "progress.csv", "result.json")  # a run's record
BEGIN, END = "<!-- results-table: begin -->", "<!-- results-table: end -->"


def profile_table(table_md: str) -> str:
    """The first table of table.md (the evaluation profile)."""
    lines, table = table_md.splitlines(), []
    for line in lines:
        if line.startswith("|"):
            table.append(line)
        elif table:
            break
    if not table:
        raise SystemExit("table.md holds no table")
    return "\n".join(table)


def copy_run_records(src: Path, dst: Path) -> list[Path]:
    """Each finished run's record (:data:`RUN_FILES`, those present) from
    ``src/runs/*/seed_*`` to the same place under ``dst``; returns the runs copied."""
    copied = []
    for result in sorted(src.glob("runs/*/seed_*/result.json")):
        run = result.parent
        target = dst / run.relative_to(src)
        target.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            if (run / name).is_file():
                shutil.copyfile(run / name, target / name)
        copied.append(target)
    return copied


def _shown(path: Path) -> str:
    """Relative to the repository when inside it: committed files name no machine's paths."""
    try:
        return path.relative_to(REPO).as_posix()
    except ValueError:
        return path.name


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--from", dest="src", type=Path, required=True)
    ap.add_argument("--to", dest="dst", type=Path, required=True)
    ap.add_argument("--command", default="make reproduce",
                    help="the repository command that wrote --from (recorded in SOURCE.md)")
    ap.add_argument("--readme", nargs="?", const=REPO / "README.md", type=Path, default=None,
                    help="also put the profile table into this README (default README.md)")
    ap.add_argument("--docs", type=Path, default=REPO / "docs",
                    help="the site's docs_dir: figures.md links are relative to it")
    ap.add_argument("--runs", action="store_true",
                    help="also copy each finished run's record (runs/CONFIG/seed_K/: "
                         + ", ".join(RUN_FILES) + ")")
    args = ap.parse_args(argv)
    args.dst = (args.dst if args.dst.is_absolute() else REPO / args.dst).resolve()
    if args.runs:
        records = copy_run_records(args.src, args.dst)
        if not records:
            raise SystemExit(f"--from {args.src}: no finished run (runs/*/seed_*/result.json)")
        print(f"{args.dst}: {len(records)} run records", file=sys.stderr)
    if args.runs and not (args.src / "table.md").is_file():
        return  # the records only (a study without its own report)
    if not (args.src / "table.md").is_file():
        raise SystemExit(f"--from {args.src}: no table.md (run `{args.command}` first)")
    try:
        rel = args.dst.relative_to(args.docs.resolve()).as_posix()  # links from docs/*.md
    except ValueError:
        raise SystemExit(f"--to {args.dst} is not inside the docs directory "
                         f"{args.docs}") from None
    args.dst.mkdir(parents=True, exist_ok=True)
    copied = []
    for name in FILES:
        if (args.src / name).is_file():
            shutil.copyfile(args.src / name, args.dst / name)
            copied.append(name)
    for png in sorted(args.src.glob("*.png")):
        shutil.copyfile(png, args.dst / png.name)
        copied.append(png.name)
    pngs = [c for c in copied if c.endswith(".png")]
    (args.dst / "figures.md").write_text(
        "\n\n".join(f"![{Path(c).stem}]({rel}/{c})" for c in pngs) + "\n" if pngs
        else "No figures in the study's directory.\n")
    (args.dst / "SOURCE.md").write_text(
        f"Written by `{args.command}`, copied here by `python docs/results/publish.py "
        f"--from {args.src.as_posix()} --to {_shown(args.dst)}`: "
        + ", ".join(f"`{c}`" for c in copied) + ".\n")
    if args.readme:
        readme = args.readme
        text = readme.read_text()
        if BEGIN not in text or END not in text:
            raise SystemExit(f"README.md has no {BEGIN} ... {END} block")
        table = profile_table((args.dst / "table.md").read_text())
        block = f"{BEGIN}\n{table}\n{END}"
        readme.write_text(re.sub(re.escape(BEGIN) + ".*?" + re.escape(END),
                                 lambda _: block, text, flags=re.S))
    print(f"{args.dst}: " + ", ".join(copied), file=sys.stderr)


if __name__ == "__main__":
    main()
