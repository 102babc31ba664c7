"""The sweep's memory in the parent process stays flat in the number of trials.

With a bounded submission window (``run_sweep(max_pending=...)``) the parent holds at most
``max_pending`` batches of conditions and results in flight; what does grow with the
number of trials is only the input (the conditions), their validated copy and the table
returned at the end. The test runs the same sweep at 1x and 10x trials on a process pool
and compares the peak of the parent's Python allocations (tracemalloc: numpy and pandas
buffers included) above what the conditions themselves take.
"""

from __future__ import annotations

import threading
import time
import tracemalloc
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

import pytest
from synthetic_trial import WIDE_METRICS, wide_trial

from mdteleop.experiments.sweep import run_sweep

BASE = 200  # trials of the 1x sweep
# Allowed growth of the peak from 1x to 10x trials, per added trial, in rows of the
# returned table (its bytes per row, ~1.1 kB here): the table itself, the copies that
# consolidation makes of it (parts concatenated, sorted) and the validated copy of the
# conditions. A result kept per trial until the end (the parent's futures: a dict of
# WIDE_METRICS floats, ~12 kB) takes more than ten rows.
ROWS_PER_TRIAL = 5.0


def _conditions(n: int) -> list[dict]:
    return [{"experiment": "M", "repetition": i, "seed": 1000 + i} for i in range(n)]


def _peak_bytes(tmp_path, n: int, pool) -> tuple[int, float]:
    """Peak of the parent's traced allocations during a sweep of ``n`` trials [bytes], and
    the returned table's bytes per row."""
    conditions = _conditions(n)
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        table = run_sweep(conditions, wide_trial, tmp_path / f"n{n}", pool, progress=False,
                          batch_size=10, flush_s=0.2, max_pending=8)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(table) == n and table.shape[1] >= WIDE_METRICS
    return peak - base, table.memory_usage(deep=True).sum() / n


def test_parent_memory_is_flat_in_the_number_of_trials(tmp_path):
    with ProcessPoolExecutor(2) as pool:
        _peak_bytes(tmp_path / "warm", 20, pool)  # imports and caches of the first sweep
        small, _ = _peak_bytes(tmp_path, BASE, pool)
        large, row_bytes = _peak_bytes(tmp_path, 10 * BASE, pool)
    growth = (large - small) / (9 * BASE)
    assert growth <= ROWS_PER_TRIAL * row_bytes, (
        f"peak of the parent grew by {growth:.0f} bytes per trial ({growth / row_bytes:.1f} rows of "
        f"{row_bytes:.0f} bytes) from {BASE} to {10 * BASE} trials ({small / 1e6:.1f} MB -> "
        f"{large / 1e6:.1f} MB), allowed {ROWS_PER_TRIAL} rows")


class _CountingPool(ThreadPoolExecutor):
    """A thread pool that records how many of its tasks were submitted and not yet done;
    its first tasks wait until ``start_after`` tasks were submitted (or 10 s), so a window
    smaller than that would show as a 10 s stall and a larger one as ``most`` above it."""

    def __init__(self, workers: int, start_after: int):
        super().__init__(workers)
        self.lock = threading.Lock()
        self.gate = threading.Event()
        self.start_after = start_after
        self.outstanding = self.most = self.submitted = 0

    def submit(self, fn, /, *args, **kwargs):
        with self.lock:
            self.outstanding += 1
            self.submitted += 1
            self.most = max(self.most, self.outstanding)
            if self.submitted >= self.start_after:
                self.gate.set()
        future = super().submit(self._gated, fn, *args, **kwargs)
        future.add_done_callback(self._done)
        return future

    def _gated(self, fn, *args, **kwargs):
        self.gate.wait(10.0)
        return fn(*args, **kwargs)

    def _done(self, _future) -> None:
        with self.lock:
            self.outstanding -= 1


@pytest.mark.serial  # times the submission of the first batches
def test_at_most_max_pending_batches_are_in_flight(tmp_path):
    started = time.monotonic()
    with _CountingPool(2, start_after=5) as pool:
        table = run_sweep(_conditions(120), wide_trial, tmp_path, pool, progress=False,
                          batch_size=2, max_pending=5)
    assert len(table) == 120 and pool.submitted == 60
    assert pool.most == 5  # the window is filled, never exceeded
    assert time.monotonic() - started < 8.0  # the first five were submitted without waiting


@pytest.mark.parametrize("bad", [0, -1, 65_537, 2.0, True, None])
def test_bad_max_pending_is_refused(tmp_path, bad):
    with pytest.raises(ValueError, match="max_pending"):
        run_sweep(_conditions(3), wide_trial, tmp_path, None, progress=False, max_pending=bad)
    assert not (tmp_path / "parts").exists()
