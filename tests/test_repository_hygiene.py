"""The repository names no file of a development machine.

A user has the repository, not the machine it was written on: an absolute path of a home,
work or temporary directory in a tracked text file (a README result directory, a benchmark's
default input, a comment citing a note) points at nothing they can open or regenerate.
Results and inputs are named relative to the repository root, with the command that makes
them. The one allowed mention is documented behaviour of a tool (torch's default compile
cache directory), listed in ALLOWED with the reason.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# Top-level directories of a development machine; a path starting with one of them, at the
# start of a word (not "results/tmp/", not "https://host/home/"), is a machine's path.
MACHINE_ROOTS = ("work", "home", "Users", "tmp", "root", "mnt", "scratch", "private/var")
ABSOLUTE = re.compile(r"(?<![\w.:/~-])/(?:" + "|".join(MACHINE_ROOTS) + r")/[\w.*~-]")
WINDOWS = re.compile(r"\b[A-Z]:\\\\?(?:Users|home)\\", re.IGNORECASE)
# (file, exact text) pairs that may appear: documented defaults of tools, not our files.
ALLOWED = {
    ("DEVELOPERS.md", "/" + "tmp/torchinductor_"),  # torch.compile's default cache dir
}
BINARY_SUFFIXES = {".png", ".pdf", ".pt", ".zip", ".gz", ".npz", ".npy", ".jpg", ".svg"}


def tracked_files() -> list[str]:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: the tracked files are unknown")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, check=True,
                         stdout=subprocess.PIPE).stdout.decode()
    return [f for f in out.split("\0") if f and Path(f).suffix.lower() not in BINARY_SUFFIXES]


def machine_paths(name: str, text: str) -> list[str]:
    """``file:line: text`` for every machine path in ``text`` not allowed for ``name``."""
    found = []
    for lineno, line in enumerate(text.splitlines(), 1):
        for match in list(ABSOLUTE.finditer(line)) + list(WINDOWS.finditer(line)):
            if not any(name == f and line.find(a) == match.start() for f, a in ALLOWED):
                found.append(f"{name}:{lineno}: {line.strip()[:120]}")
    return found


def test_no_tracked_text_file_names_a_path_of_a_development_machine():
    found = []
    for name in tracked_files():
        path = REPO / name
        if not path.is_file():  # deleted in the work tree, not yet in the index
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # binary
        found += machine_paths(name, text)
    assert not found, ("absolute paths of a development machine (name results and inputs "
                       "relative to the repository, with the command that makes them):\n"
                       + "\n".join(found))


@pytest.mark.parametrize("line", [
    "see " + "/" + "work/results/issue9/table.md",
    "DEFAULT_RUNS = Path('" + "/" + "work/results/reproduce/runs')",
    "--keep-a " + "/" + "tmp/issue14_train_before.json",
    "(" + "/" + "home/alice/notes.md)",
    "`" + "/" + "Users/bob/results`",
    "C:" + r"\Users\carol\physafe",
])
def test_the_check_finds_machine_paths(line):
    assert machine_paths("README.md", line)


@pytest.mark.parametrize("line", [
    "results/reproduce/runs/balanced/seed_0/policy.pt",
    "python bench/bench_safety.py --out bench/results",
    "https://example.org/home/page",
    "a ratio 3/tmp/",  # not at the start of a word
    "TORCHINDUCTOR_CACHE_DIR=$PWD/.cache/inductor",
])
def test_the_check_leaves_repository_paths_alone(line):
    assert not machine_paths("README.md", line)


def test_the_allowance_is_per_file_and_per_text():
    line = "kernels on disk (`" + "/" + "tmp/torchinductor_*`)"
    assert not machine_paths("DEVELOPERS.md", line)
    assert machine_paths("README.md", line)
    assert machine_paths("DEVELOPERS.md", "see " + "/" + "tmp/other")
