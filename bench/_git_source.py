"""Load one module of physafe as it was at an earlier git commit (a benchmark's "before")."""

from __future__ import annotations

import importlib.util
import subprocess
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def module_at_commit(commit: str, path: str, name: str):
    """The module in file ``path`` (relative to the repo) at ``commit``, imported as
    ``name``; its own imports resolve against today's package."""
    src = subprocess.run(["git", "show", f"{commit}:{path}"], cwd=REPO,
                         capture_output=True, text=True, check=True).stdout
    file = Path(tempfile.mkdtemp()) / f"{name}.py"
    file.write_text(src)
    spec = importlib.util.spec_from_file_location(name, file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
