"""The shield's own CPU time inside a training run (benchmarks' helper)."""

from __future__ import annotations

import contextlib
import time

from physafe.shield import SafetyFilter


@contextlib.contextmanager
def timed_filter_batch():
    """While open, every ``SafetyFilter.filter_batch`` call adds its thread CPU seconds to
    the yielded one-element list (the method is restored on exit)."""
    inner, spent = SafetyFilter.filter_batch, [0.0]

    def timed(self, *args, **kwargs):
        t0 = time.thread_time()
        try:
            return inner(self, *args, **kwargs)
        finally:
            spent[0] += time.thread_time() - t0

    SafetyFilter.filter_batch = timed
    try:
        yield spent
    finally:
        SafetyFilter.filter_batch = inner
