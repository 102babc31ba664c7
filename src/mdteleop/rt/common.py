"""Pieces shared by the OP and TOP processes: events, signals, limits, loop bookkeeping."""

from __future__ import annotations

import gc
import math
import signal
import sys
import threading
import time
import warnings
from collections import Counter
from typing import Any, Callable, TextIO

import numpy as np
from numba import njit

from mdteleop.net.mcaplog import (
    FILL_DROPPED,
    FILL_ENTRIES,
    FILL_USED,
    LOG_BLOCK_HEAD,
    LOG_BLOCK_SLOTS,
    LogBlock,
    McapLogger,
    write_block,
)
from mdteleop.rt.loop import LoopStats, RtLoop
from mdteleop.signals import SignalExit

Vec3 = tuple[float, float, float]

TOPIC_PROGRESS = "/rt/progress"

PROGRESS_SCHEMA = {
    "title": "mdteleop.LoopProgress",
    "type": "object",
    "description": "Real-time loop counters written once a second (cheap, no percentiles): ticks run, deadlines "
    "missed (skipped, never run in a burst), callbacks longer than a period, largest period jitter so far [us].",
    "properties": {
        "station": {"type": "string"},
        "t_s": {"type": "number"},
        "ticks": {"type": "integer"},
        "missed": {"type": "integer"},
        "overruns": {"type": "integer"},
        "jitter_max_us": {"type": ["number", "null"]},
    },
}
TRIAL_SCHEMA = {
    "title": "mdteleop.TrialResult",
    "type": "object",
    "description": "The OP's --json result: config (the scenario), metrics (SPEC section 6, SI units) and runtime "
    "(loop statistics, link and endpoint counters).",
}


@njit(cache=True, error_model="numpy", inline="always")
def keep_finite_rows(rows, n: int) -> int:
    """Move the first ``n`` rows of ``rows`` (n, MSG_LEN) that hold only finite values to its
    front, in their order, and return how many they are: the wire protocol refuses NaN/Inf, so
    such a row is never sent. Compiled; the OP's and the TOP's ticks inline it."""
    kept = 0
    for i in range(n):
        ok = True
        for j in range(rows.shape[1]):
            if not math.isfinite(rows[i, j]):
                ok = False
                break
        if ok:
            if kept != i:
                for j in range(rows.shape[1]):
                    rows[kept, j] = rows[i, j]
            kept += 1
    return kept


LOG_HANDOFF_TICKS = 16  # a runtime hands its log block to the log every this many ticks (a power of two)


def open_block(log, slots: int = LOG_BLOCK_SLOTS) -> LogBlock:
    """A :class:`~mdteleop.net.mcaplog.LogBlock` of ``slots`` for a runtime's compiled tick,
    adopted by ``log`` where it can (its entries are written when the log is closed, whatever
    the runtime did). The bound: at the default size and :data:`LOG_HANDOFF_TICKS` a tick
    may write ~500 slots (a trace record is 31, a message row 19) before the block is half full,
    which the tick reports, and then it is handed over at once."""
    block = LogBlock(slots)
    adopt = getattr(log, "adopt_block", None)
    if adopt is not None:
        adopt(block)
    return block


def block_arrays(block: LogBlock | None) -> tuple:
    """(slots, their int64 view, fill) of ``block`` for a compiled tick's handle; for None (no
    log) those of a scratch block that is never written, so that the handle's field types, and
    the compiled tick, are the same with and without a log."""
    if block is None:
        buf = np.zeros(1)
        return buf, buf.view(np.int64), np.zeros(3, dtype=np.int64)
    return block.buf, block.ibuf, block.fill


def flush_block(log, block: LogBlock | None) -> None:
    """Hand the entries a runtime's ticks gathered in ``block`` to ``log`` (at the loop's end; the
    ticks do it every :data:`LOG_HANDOFF_TICKS`)."""
    if block is not None and not log.closed:
        write_block(log, block)


@njit(cache=True, error_model="numpy", inline="always")
def log_entry(buf, ibuf, fill, ch: int, t_ns: int, n: int) -> int:
    """Reserve an entry of ``n`` values on block channel ``ch`` at log time ``t_ns`` [ns] in a
    ``net.mcaplog.LogBlock`` (``buf`` its float64 slots, ``ibuf`` their int64 view, ``fill``);
    returns the slot of its first value, or -1 when the block is full (the entry is counted as
    dropped: the tick never waits for the log). Compiled; the ticks inline it."""
    p = fill[FILL_USED]
    if p + LOG_BLOCK_HEAD + n > buf.shape[0]:
        fill[FILL_DROPPED] += 1
        return -1
    ibuf[p] = ch
    ibuf[p + 1] = t_ns
    ibuf[p + 2] = n
    fill[FILL_USED] = p + LOG_BLOCK_HEAD + n
    fill[FILL_ENTRIES] += 1
    return p + LOG_BLOCK_HEAD


@njit(cache=True, error_model="numpy", inline="always")
def log_row(buf, ibuf, fill, ch: int, t_ns: int, row) -> int:
    """The values of ``row`` (a message row, a trace record) as an entry of a log block
    (:func:`log_entry`); returns the slot of its first value (-1: the block was full)."""
    i = log_entry(buf, ibuf, fill, ch, t_ns, row.shape[0])
    if i >= 0:
        for j in range(row.shape[0]):
            buf[i + j] = row[j]
    return i


@njit(cache=True, error_model="numpy", inline="always")
def log_half_full(buf, fill) -> bool:
    """The log block is more than half full: the tick asks the runtime to hand it over now."""
    return fill[FILL_USED] * 2 > buf.shape[0]


class Reporter:
    """Events of one station: one line ``"<station>: <text>"`` on ``stream`` (stderr) and a
    record on the log's ``/events`` topic; :attr:`counts` counts them by kind.

    ``quiet`` suppresses the stderr lines of kinds not in ``always`` (warnings and safety
    events are always printed).
    """

    always = frozenset({"warning", "hold", "safe_stop", "link_stale", "rejected", "refused", "error", "top_stopped",
                        "sensor_fault", "device_fault", "log_overflow", "log_writer_failed"})

    def __init__(self, station: str, log: McapLogger | None = None, stream: TextIO | None = None, quiet: bool = False) -> None:
        self.station = station
        self.log = log
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = quiet
        self.counts: Counter[str] = Counter()

    def line(self, text: str) -> None:
        """Print one line (not logged)."""
        print(f"{self.station}: {text}", file=self.stream, flush=True)

    def event(self, kind: str, text: str, **extra: Any) -> None:
        """Record an event (log + stderr line)."""
        self.counts[kind] += 1
        if not self.quiet or kind in self.always:
            self.line(text)
        if self.log is not None and not self.log.closed:
            self.log.write_event(kind, text, **extra)


class ConsoleReporter(Reporter):
    """A :class:`Reporter` that also forwards every event to the operator console's feed
    (``console.feed.OpConsoleFeed``: non-blocking, like everything on the feed)."""

    def __init__(self, station: str, log, feed, *, quiet: bool = False, stream: TextIO | None = None) -> None:
        super().__init__(station, log, stream=stream, quiet=quiet)
        self.feed = feed

    def event(self, kind: str, text: str, **extra: Any) -> None:
        super().event(kind, text, **extra)
        self.feed.event(kind, text, extra.get("t_s"))


def log_status(log) -> dict | None:
    """The log's account of its messages (:meth:`~mdteleop.net.mcaplog.ProcessLogger.status`:
    queued, dropped, writer state), for a run's result; None without a log."""
    if log is None:
        return None
    status = getattr(log, "status", None)
    if status is not None:
        return status()
    return {"messages": getattr(log, "messages", 0), "dropped": getattr(log, "dropped", 0),
            "writer": "closed" if log.closed else "in-process"}


class LogWatch:
    """Tells the operator when the log loses messages: a ``log_overflow`` event when its queue
    overflowed (the writer cannot keep up; at most every ``every_s``), a ``log_writer_failed``
    event once when its writer process ended. The control loop is never held for the log:
    what does not fit is dropped and counted (:func:`log_status`)."""

    def __init__(self, reporter: Reporter, log, every_s: float = 5.0) -> None:
        self.reporter = reporter
        self.log = log
        self.every_s = every_s
        self._dropped = 0
        self._next_s = -math.inf
        self._failed = False

    def check(self, t_s: float) -> None:
        """Call now and then (the runtimes do at their 10 Hz state record); cheap."""
        log = self.log
        err = getattr(log, "pipe_error", None)
        if err is not None and not self._failed:
            self._failed = True
            self.reporter.event("log_writer_failed", f"LOG WRITER FAILED: {err}; the control loop goes on without a log",
                                t_s=t_s)
        dropped = getattr(log, "dropped", 0)
        if dropped > self._dropped and t_s >= self._next_s and not self._failed:
            self.reporter.event("log_overflow", f"log queue full: {dropped - self._dropped} message(s) dropped "
                                f"({dropped} in all); the writer does not keep up", t_s=t_s, dropped=dropped)
            self._dropped = dropped
            self._next_s = t_s + self.every_s


class StopSignals:
    """Context manager: SIGTERM, SIGINT and SIGHUP request a graceful stop.

    The first signal calls ``on_stop`` (the runtime finishes its tick, stops the robot or
    device, says BYE and finishes the MCAP log); a second one raises
    :class:`~mdteleop.signals.SignalExit` (``SystemExit(128 + signum)``), which unwinds
    through the same ``finally`` blocks. Handlers are installed
    only in the main thread (elsewhere the context does nothing).
    """

    SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGTERM", "SIGINT", "SIGHUP")) if s is not None)

    def __init__(self, on_stop: Callable[[], None]) -> None:
        self.on_stop = on_stop
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            raise SignalExit(signum, "(second signal: stopping at once)")
        self.signum = signum
        self.on_stop()

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()


class LoopDriver:
    """Runs a station's ``tick`` in an :class:`~mdteleop.rt.loop.RtLoop` with the runtime's conventions.

    * reports the real-time scheduling refusal (``RuntimeWarning`` of the loop) as a
      ``warning`` event at the first tick;
    * moves every object allocated during set-up out of the garbage collector's reach
      (``gc.freeze``) so collections during the run stay short, without turning the
      collector off for a long-running process;
    * writes ``/rt/progress`` (ticks, missed, overruns, largest jitter) once a second and
      ``/rt/stats`` (full percentiles) at the end.
    """

    def __init__(self, station: str, rate_hz: float, reporter: Reporter, log: McapLogger | None, *,
                 realtime: bool = True) -> None:
        self.station = station
        self.reporter = reporter
        self.log = log
        self.realtime = realtime
        self.loop = RtLoop(self._tick, rate_hz, realtime=realtime)
        self._user_tick: Callable[[float, int], bool | None] | None = None
        self._caught: list = []
        self._next_progress_s = 1.0
        self.stop_requested = False

    def stop(self) -> None:
        """Request a stop after the current tick (thread- and signal-safe)."""
        self.stop_requested = True
        self.loop.stop()

    def _tick(self, t_s: float, k: int) -> bool | None:
        if self.loop.ticks == 0:
            self._report_scheduling()
        if self.stop_requested:
            return False
        keep = self._user_tick(t_s, k)  # type: ignore[misc]
        if t_s >= self._next_progress_s:
            self._next_progress_s = t_s + 1.0
            if self.log is not None:
                lp = self.loop
                self.log.write_json(TOPIC_PROGRESS, {"station": self.station, "t_s": t_s, "ticks": lp.ticks, "missed": lp.missed,
                                                     "overruns": lp.overruns, "jitter_max_us": lp.max_jitter_us})
        return keep

    def _report_scheduling(self) -> None:
        for w in self._caught:
            self.reporter.event("warning", f"warning: {w.message}")
        if self.realtime and not self._caught and not self.loop.stats().realtime:
            self.reporter.event("warning", "warning: real-time scheduling (SCHED_FIFO) unavailable; running with normal priority")
        self._caught = []

    def run(self, tick: Callable[[float, int], bool | None], duration_s: float | None = None, *,
            on_end: Callable[[], None] | None = None) -> LoopStats:
        """Run ``tick(t_s, k)`` until it returns False, ``duration_s`` [s] passed or :meth:`stop`;
        ``on_end()`` after the loop, before the statistics record (the runtime's last log entries)."""
        self._user_tick = tick
        if self.log is not None:
            self.log.register_topic(TOPIC_PROGRESS, PROGRESS_SCHEMA)
        gc.collect()
        gc.freeze()
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                self._caught = caught
                stats = self.loop.run(duration_s)
        finally:
            gc.unfreeze()
            if on_end is not None:
                on_end()
        if self.log is not None and not self.log.closed:
            self.log.write_stats(stats)
        return stats


def clean_json(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats -> None, numpy scalars -> Python, tuples -> lists."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item") and not hasattr(obj, "__len__"):
        return clean_json(obj.item())
    if isinstance(obj, dict):
        return {str(k): clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    if hasattr(obj, "tolist"):
        return clean_json(obj.tolist())
    raise TypeError(f"value {obj!r} of type {type(obj).__name__} is not JSON-serialisable")


def wall_ns() -> int:
    """Wall-clock time [ns] (the MCAP log time axis, shared by the two stations' files)."""
    return time.time_ns()


def warm_up_stations(sc, *, op: bool, top: bool, sensor_geometry=None) -> float:
    """Compile (or load from numba's disk cache) every compiled function a station tick calls,
    on scratch copies, before the real-time loop starts; returns the time it took [s].

    The first run after an install or an upgrade compiles for tens of seconds; doing it
    here keeps that out of the control loop (a tick must never take seconds). ``op``:
    OP station and simulated operator side, and the OP runtime's compiled tick; ``top``: TOP station (with
    ``sensor_geometry``, default the simulated robot's) and simulated world.
    """
    import numpy as np

    from mdteleop.core import messages as M
    from mdteleop.sim import runner as R
    from mdteleop.sim.sides import OperatorSide, RemoteWorld
    from mdteleop.stations.op import OpStation
    from mdteleop.stations.top import TopStation

    t0 = time.perf_counter()
    pr = R.build_params(sc)
    rows = np.zeros((2, M.MSG_LEN))
    rows[0, M.F_TYPE] = M.MSG_TELEMETRY
    rows[1, M.F_TYPE] = M.MSG_COMMAND
    if op:
        st = OpStation(pr["op"].copy(), np.asarray(sc.op.k_init_n_per_m, dtype=np.float64))
        side = OperatorSide(sc, np.random.default_rng(0))
        for k in range(2):
            x, v = side.reading()
            f, _ = st.step(k * sc.dt_s, x, v, rows[:1])
            side.step(k * sc.dt_s, f, False, x)
        from mdteleop.rt.optick import warm_up_op_tick  # the OP runtime's tick: the same code in one call

        warm_up_op_tick(sc)
    if top:
        world = RemoteWorld(sc, np.random.default_rng(0))
        geom = world.geom if sensor_geometry is None else sensor_geometry
        st = TopStation(pr["top"].copy(), geom)
        for k in range(2):
            xs, vs, fm, ranges, frame = world.sense(k)
            f, _ = st.step(k * sc.dt_s, xs, vs, fm, rows[1:], ranges=ranges if sensor_geometry is None else None, frame=frame)
            world.actuate(f)
        from mdteleop.rt.toptick import warm_up as warm_up_top_tick

        warm_up_top_tick(sc, sensor_geometry)  # the TOP runtime's tick kernels
    return time.perf_counter() - t0
