"""Run a benchmark's worker in a fresh process: ``python SCRIPT _worker ARGS...`` with one
OpenMP thread and warnings off, its last stdout line parsed as the JSON result. Shared by
the benchmarks that time each variant in its own process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def run_worker(script: Path, *args: str, env: dict | None = None) -> dict:
    """The worker's JSON result; ``env``: variables added to the inherited environment.
    A failed worker raises RuntimeError with the end of its stderr."""
    full = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore", **(env or {}))
    proc = subprocess.run([sys.executable, str(script), "_worker", *args],
                          capture_output=True, text=True, check=False, env=full)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])
