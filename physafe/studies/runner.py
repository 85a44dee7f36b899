"""The one runner of multi-run jobs (reproduce, sweep, robustness): Ray tasks.

A job is a plain dict with at least ``run_dir``; the work is a plain top-level function
``fn(job) -> dict`` (importable, so Ray can ship it by reference). :func:`run_jobs` runs
``fn`` once per unfinished job, each as one Ray task with one CPU and one torch thread.
The task itself writes ``run_dir/result.json`` (atomically) from what ``fn`` returns, so
a killed driver or a lost worker loses nothing finished, and a rerun skips every job
whose ``result.json`` exists (a training run cut short resumes from its checkpoint).

Where: ``address=None`` starts a local Ray on this machine (``ray.init()``, no set-up);
``"auto"`` or ``"HOST:PORT"`` joins a running cluster (``ray start --head`` on one machine,
``ray start --address HOST:PORT`` on the others; physafe must be installed on each, and
the output directory must be on a file system every node sees). ``workers=1`` without an
address runs the jobs one after another in this process, the same function and the same
files without Ray (for debugging and for tests that patch the job function).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from physafe.io import atomic_write_json

RESULT_NAME = "result.json"

JobFunction = Callable[[dict], dict]


def result_path(job: dict) -> Path:
    return Path(job["run_dir"]) / RESULT_NAME


def is_finished(job: dict) -> bool:
    """True once the job's ``result.json`` exists (written last, atomically)."""
    return result_path(job).exists()


def execute(fn: JobFunction, job: dict) -> dict:
    """Run one job where it is (a Ray worker or this process); returns its result.

    One torch thread; the result is written atomically to ``run_dir/result.json``.
    """
    import torch

    torch.set_num_threads(1)
    path = result_path(job)
    if path.exists():
        return json.loads(path.read_text())
    result = fn(job)
    atomic_write_json(path, result)
    return result


def _check_jobs(jobs: list[dict]) -> None:
    dirs = [str(Path(j["run_dir"]).resolve()) for j in jobs]
    if len(set(dirs)) != len(dirs):
        dup = sorted({d for d in dirs if dirs.count(d) > 1})
        raise ValueError(f"two jobs share a run_dir: {dup[:3]}")


def run_jobs(jobs: list[dict], fn: JobFunction, *, address: str | None = None,
             workers: int | None = None, progress: bool = True,
             desc: str = "runs") -> list[dict]:
    """Run ``fn`` on every unfinished job; returns all results in job order.

    ``workers``: CPUs of a local Ray (default: all of this machine's); ignored with an
    ``address`` (the cluster has its own). A failing job does not stop the others: once
    all have ended, a :class:`RuntimeError` names every failed run directory.
    """
    from tqdm import tqdm

    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers = {workers!r}: must be an integer >= 1")
    _check_jobs(jobs)
    todo = [i for i, job in enumerate(jobs) if not is_finished(job)]
    results: list[dict | None] = [None] * len(jobs)
    for i, job in enumerate(jobs):
        if i not in todo:
            results[i] = json.loads(result_path(job).read_text())
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), unit="run", desc=desc,
               disable=not progress, dynamic_ncols=True)
    failures: list[str] = []
    try:
        if not todo:
            pass
        elif address is None and workers == 1:
            for i in todo:
                try:
                    results[i] = execute(fn, jobs[i])
                except Exception as err:  # noqa: BLE001 - reported below, with its run
                    failures.append(f"{jobs[i]['run_dir']}: {type(err).__name__}: {err}")
                bar.update(1)
        else:
            _run_on_ray(jobs, todo, fn, results, failures, address, workers, bar)
    finally:
        bar.close()
    if failures:
        raise RuntimeError(f"{len(failures)} of {len(todo)} run(s) failed:\n  "
                           + "\n  ".join(failures))
    return results  # type: ignore[return-value]


def _run_on_ray(jobs, todo, fn, results, failures, address, workers, bar) -> None:
    import ray

    started = not ray.is_initialized()
    if started:
        kwargs = {"include_dashboard": False, "log_to_driver": False,
                  "configure_logging": False}
        if address is None:
            ray.init(num_cpus=workers, **kwargs)
        else:
            try:
                ray.init(address=address, **kwargs)
            except ConnectionError as err:
                raise ValueError(f"address = {address!r}: no Ray cluster reachable there "
                                 f"({err}); start one with `ray start --head`, or leave "
                                 "--address out for a local Ray") from None
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(execute)
        pending = {task.remote(fn, jobs[i]): i for i in todo}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(done[0])
            try:
                results[i] = ray.get(done[0])
            except Exception as err:  # noqa: BLE001 - a RayTaskError wraps the job's error
                failures.append(f"{jobs[i]['run_dir']}: {err}")
            bar.update(1)
    finally:
        if started:
            ray.shutdown()


__all__ = ["run_jobs", "execute", "is_finished", "result_path", "RESULT_NAME"]
