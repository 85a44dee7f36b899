"""docs/results/publish.py: a study's summary files into the docs, its table into the README."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("publish", REPO / "docs" / "results" / "publish.py")
publish = importlib.util.module_from_spec(spec)
spec.loader.exec_module(publish)

TABLE = """## Evaluation profile

| configuration | n | RMSE [deg] |
|---|---|---|
| naive (lambda=0) | 2 | 9.36 ± 0.19 |

## Random steps

| configuration | n | RMSE [deg] |
|---|---|---|
| naive (lambda=0) | 2 | 7.00 ± 0.10 |
"""


def test_publish_copies_the_summary_and_fills_the_readme_block(tmp_path):
    study = tmp_path / "results" / "reproduce"
    (study / "runs").mkdir(parents=True)
    (study / "table.md").write_text(TABLE)
    (study / "summary.csv").write_text("config,n\nnaive,2\n")
    (study / "pareto.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (study / "pareto.pdf").write_bytes(b"%PDF")
    docs = tmp_path / "docs"
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{publish.BEGIN}\nold\n{publish.END}\nafter\n")
    publish.main(["--from", str(study), "--to", str(docs / "results" / "reproduce"),
                  "--docs", str(docs), "--readme", str(readme)])
    out = docs / "results" / "reproduce"
    assert sorted(p.name for p in out.iterdir()) == [
        "SOURCE.md", "figures.md", "pareto.png", "summary.csv", "table.md"]  # no runs, no PDF
    assert (out / "table.md").read_text() == TABLE
    assert (out / "figures.md").read_text() == "![pareto](results/reproduce/pareto.png)\n"
    assert "make reproduce" in (out / "SOURCE.md").read_text()
    text = readme.read_text()
    assert text == (f"intro\n{publish.BEGIN}\n| configuration | n | RMSE [deg] |\n|---|---|---|\n"
                    f"| naive (lambda=0) | 2 | 9.36 ± 0.19 |\n{publish.END}\nafter\n")


def test_publish_refuses_a_directory_without_a_table(tmp_path):
    with pytest.raises(SystemExit, match="no table.md"):
        publish.main(["--from", str(tmp_path), "--to", str(tmp_path / "docs" / "x"),
                      "--docs", str(tmp_path / "docs")])


def test_publish_refuses_a_target_outside_the_docs(tmp_path):
    (tmp_path / "table.md").write_text(TABLE)
    with pytest.raises(SystemExit, match="not inside the docs directory"):
        publish.main(["--from", str(tmp_path), "--to", str(tmp_path / "elsewhere"),
                      "--docs", str(tmp_path / "docs")])


def test_publish_runs_copies_each_finished_runs_record_only(tmp_path):
    """--runs: config, plant, progress and result of every run with a result.json; never
    its checkpoint, policy or TensorBoard files, nor an unfinished run."""
    study = tmp_path / "sb3"
    done = study / "runs" / "naive" / "seed_0"
    unfinished = study / "runs" / "naive" / "seed_1"
    for run in (done, unfinished):
        (run / "tb").mkdir(parents=True)
        for name in ("config.yaml", "plant.json", "progress.csv", "checkpoint_sb3.pt"):
            (run / name).write_text(name)
    (done / "result.json").write_text('{"seed": 0}')
    (done / "policy.pt").write_bytes(b"\x00")
    dst = tmp_path / "data" / "sb3"
    publish.main(["--from", str(study), "--to", str(dst), "--runs"])
    assert [p.relative_to(dst).as_posix() for p in sorted(dst.rglob("*"))] == [
        "runs", "runs/naive", "runs/naive/seed_0", "runs/naive/seed_0/config.yaml",
        "runs/naive/seed_0/plant.json", "runs/naive/seed_0/progress.csv",
        "runs/naive/seed_0/result.json"]
    assert (dst / "runs/naive/seed_0/progress.csv").read_text() == "progress.csv"
    with pytest.raises(SystemExit, match="no finished run"):
        publish.main(["--from", str(unfinished.parent), "--to", str(dst), "--runs"])
