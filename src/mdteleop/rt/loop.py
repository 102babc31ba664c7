"""Periodic real-time loop: monotonic deadlines, sleep-then-spin, skip-ahead on overrun.

Tick ``k`` is due at ``t0 + k * period`` on ``time.perf_counter_ns`` (CLOCK_MONOTONIC on
Linux). The loop sleeps until a margin before a deadline and busy-waits the rest, which
removes most of the sleep's wake-up latency. A fixed ``spin_s`` sets the margin; by default
it adapts to the measured sleep overshoot (:class:`SpinMargin`): the 90th percentile of how
late the sleeps woke up, plus 10 µs, between 0 and a bound of 200 µs or a fifth of the
period, whichever is less (50 µs at 4 kHz), where it starts. A bound of 0.4 period (100 µs
at 4 kHz) missed fewer ticks of a lone loop, but in the three-process run under SCHED_FIFO
the longer busy-waits starved the log writers (messages dropped, the final statistics
record lost) and tripped the kernel's real-time throttling (stalls of 50 ms). While it runs, the loop sets its thread's timer slack to 1 µs
(:func:`set_timer_slack`; the kernel's default of 50 µs lets every sleep overrun by that
much). A sleep on a shared or virtual machine still overshoots by tens of µs (for a 150 µs
sleep on the two-core benchmark machine p50 42 / p90 57 µs; 92 / 108 µs with the default
slack), so with the default slack a 50 µs margin woke the loop after its deadline and every
overshoot past half a period was a missed tick; on a quiet machine the adapted margin
busy-waits less than the bound. The bound keeps the loop sleeping most of each period: with a margin of
200 µs at 4 kHz a tick of 50 µs leaves less than the margin, the loop never sleeps and
busy-waits its core to the full, which on a two-core machine shared by OP, TOP and relay
starves the relay (under SCHED_FIFO entirely). If a deadline has passed by more
than ``late_tolerance`` (half a period) when the loop gets to it, the loop skips to the
next deadline still in the future and counts the skipped ticks as missed: it never runs
a burst of ticks to catch up. The callback receives the nominal time of its deadline
(``k * period`` [s] since the start, jitter-free) and ``k``; after a skip, ``k`` jumps.

Statistics (:class:`LoopStats`): *lateness* = start of the callback - its deadline;
*period jitter* = |interval between consecutive callback starts - interval between
their deadlines| (one period unless ticks were skipped); *step cost* =
duration of the callback; *shortest interval* between two callback starts and *longest
burst*, the longest run of consecutive callbacks started less than half a period after the
previous one. A catch-up burst after a stall would make it as long as the stall in ticks;
without one it stays at most 1 (a tick preempted between its deadline check and its start
runs late, and the next one then runs on time, closer to it). Percentiles cover the last ``stats_window`` ticks; counts and
maxima cover the whole run.

Real-time scheduling: with ``realtime=True`` the loop asks for ``SCHED_FIFO`` (priority
``priority``) for the calling thread and restores the previous policy afterwards; when the
system refuses, a ``RuntimeWarning`` is issued once per process and the loop runs anyway.
A SCHED_FIFO thread that busy-waits can starve other work on its core; use it on a
machine with more cores than real-time threads.
"""

from __future__ import annotations

import gc
import os
import sys
import threading
import time
import warnings
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

RATE_1KHZ = 1000.0
RATE_4KHZ = 4000.0
STATION_PRIORITY = 50  # SCHED_FIFO priority of the stations' loops (the relay's is below: net.relay.RELAY_PRIORITY)
RUNTIME_RATES_HZ = (RATE_1KHZ, RATE_4KHZ)  # the rates the real-time runtime is built and measured for [Hz]


def is_runtime_rate(rate_hz: float) -> bool:
    """Whether ``rate_hz`` [Hz] is one of :data:`RUNTIME_RATES_HZ` (the stations' ``--rate``)."""
    return any(abs(rate_hz - r) < 1e-9 for r in RUNTIME_RATES_HZ)

_rt_warned = False


def _warn_once(message: str) -> None:
    global _rt_warned
    if not _rt_warned:
        _rt_warned = True
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def try_realtime(priority: int = STATION_PRIORITY) -> tuple[int, int] | None:
    """Switch the calling thread to SCHED_FIFO at ``priority``; returns the previous (policy, priority) or None.

    None means the request was refused or is unsupported; a ``RuntimeWarning`` says why
    (once per process).
    """
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        _warn_once("real-time scheduling (SCHED_FIFO) is not available on this platform; running with normal priority")
        return None
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(max(int(priority), lo), hi)
        prev = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (OSError, AttributeError) as e:
        _warn_once(f"real-time scheduling (SCHED_FIFO priority {priority}) refused ({e}); running with normal priority")
        return None
    return prev


PR_SET_TIMERSLACK, PR_GET_TIMERSLACK = 29, 30  # prctl(2) options (Linux)
TIMER_SLACK_NS = 1000  # [ns] the loop thread's timer slack while it runs (the kernel's default is 50 µs)


def set_timer_slack(slack_ns: int) -> int | None:
    """Set the calling thread's timer slack [ns] (Linux ``prctl(PR_SET_TIMERSLACK)``); returns
    the previous one, or None where it is not available (then nothing changed).

    The kernel may let a sleep overrun by the timer slack (50 µs by default) to batch
    wake-ups; a 4 kHz loop sleeps 4,000 times a second and each overrun either busy-waits
    the margin or lands after the deadline. Measured for a 150 µs sleep on the benchmark
    machine: overshoot p50 92 / p90 108 µs with the default, 42 / 57 µs with 1 µs.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        prev = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
        if prev < 0 or libc.prctl(PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0) != 0:
            return None
    except (OSError, AttributeError):
        return None
    return int(prev)


def restore_scheduler(prev: tuple[int, int]) -> None:
    """Put the calling thread back to a (policy, priority) returned by :func:`try_realtime`."""
    try:
        os.sched_setscheduler(0, prev[0], os.sched_param(prev[1]))
    except OSError:
        pass


@dataclass(frozen=True)
class LoopStats:
    """Deadline statistics of a loop run. Times in µs unless the name says otherwise."""

    rate_hz: float
    ticks: int  # callbacks run
    missed: int  # deadlines skipped (never run)
    overruns: int  # callbacks that took longer than one period
    elapsed_s: float  # from the first deadline to the end of the last callback [s]
    jitter_p50_us: float
    jitter_p99_us: float
    jitter_p999_us: float
    jitter_max_us: float
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_p999_us: float
    lateness_max_us: float
    cost_p50_us: float
    cost_p99_us: float
    cost_max_us: float
    realtime: bool  # SCHED_FIFO was granted
    gap_max_ms: float = float("nan")  # longest time between two callbacks that ran [ms]: the worst stall
    interval_min_us: float = float("nan")  # shortest time between two callback starts [us]
    burst_max: int = 0  # longest run of consecutive callbacks started < half a period apart: no burst after a stall
    spin_us: float = float("nan")  # the busy-wait margin at the end [us] (fixed, or adapted to the sleep overshoot)
    busy_wait_us: float = float("nan")  # mean busy-wait per tick [us] (from the wake-up to the deadline): its CPU

    def as_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        """One line for logs and benchmarks."""
        return (
            f"{self.rate_hz:g} Hz: {self.ticks} ticks, {self.missed} missed, {self.overruns} overruns; "
            f"period jitter p50 {self.jitter_p50_us:.1f} p99 {self.jitter_p99_us:.1f} p99.9 {self.jitter_p999_us:.1f} "
            f"max {self.jitter_max_us:.1f} us; lateness p99 {self.lateness_p99_us:.1f} max {self.lateness_max_us:.1f} us; "
            f"step cost p50 {self.cost_p50_us:.1f} p99 {self.cost_p99_us:.1f} us; "
            f"longest gap {self.gap_max_ms:.1f} ms, shortest interval {self.interval_min_us:.1f} us, "
            f"longest burst {self.burst_max}"
            f"{'; SCHED_FIFO' if self.realtime else ''}"
        )


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


class SpinMargin:
    """The busy-wait margin [ns] before a deadline, adapted to how late the sleeps wake up.

    :meth:`update` takes one sleep's overshoot [ns] (wake-up time - requested wake-up time)
    and returns the new margin: a running estimate of the overshoot's ``quantile`` (a
    step-wise quantile tracker: up by ``step_ns * quantile / (1 - quantile)`` when a sample
    lies above it, down by ``step_ns`` otherwise, so it settles where that fraction of the
    samples lies below) plus ``guard_ns``, within 0..``max_ns``. O(1) per tick, no history.
    """

    __slots__ = ("q_ns", "max_ns", "guard_ns", "up_ns", "down_ns")

    def __init__(self, initial_ns: int, max_ns: int, *, guard_ns: int = 10_000, quantile: float = 0.9,
                 step_ns: float = 500.0) -> None:
        if not 0.5 <= quantile < 1.0:
            raise ValueError(f"quantile={quantile} not in 0.5..1")
        if not (max_ns >= 0 and 0 <= initial_ns <= max_ns and guard_ns >= 0 and step_ns > 0):
            raise ValueError(f"margin bounds initial {initial_ns} max {max_ns} guard {guard_ns} step {step_ns} ns invalid")
        self.max_ns = int(max_ns)
        self.guard_ns = int(guard_ns)
        self.q_ns = float(max(0, initial_ns - guard_ns))
        self.down_ns = float(step_ns)
        self.up_ns = float(step_ns) * quantile / (1.0 - quantile)

    @property
    def margin_ns(self) -> int:
        return min(self.max_ns, int(self.q_ns) + self.guard_ns)

    def update(self, overshoot_ns: int) -> int:
        """Account for one sleep that woke ``overshoot_ns`` [ns] late; returns the margin [ns]."""
        q = self.q_ns
        if overshoot_ns > q:
            q += self.up_ns
            if q > self.max_ns:
                q = float(self.max_ns)  # beyond the bound it could only grow: no faster return
        else:
            q -= self.down_ns
            if q < 0.0:
                q = 0.0
        self.q_ns = q
        m = int(q) + self.guard_ns
        return m if m < self.max_ns else self.max_ns


class RtLoop:
    """Periodic loop calling ``tick(t_s, tick_index)`` at ``rate_hz`` (1 kHz default; 4 kHz: ``RATE_4KHZ``).

    The callback returns False to stop (None or True continue). ``spin_s`` [s] is a fixed
    busy-wait margin before each deadline (None: adapted to the sleep overshoot, see the
    module docstring; :attr:`spin_us` the margin now); ``late_tolerance`` (fraction of a period) how
    late a deadline may be run before it is skipped; ``stats_window`` the number of recent
    ticks kept for percentiles; ``disable_gc`` turns the cyclic garbage collector off while
    running (it is the main source of multi-millisecond pauses in Python).
    """

    def __init__(
        self,
        tick: Callable[[float, int], bool | None],
        rate_hz: float = RATE_1KHZ,
        *,
        spin_s: float | None = None,
        late_tolerance: float = 0.5,
        realtime: bool = False,
        priority: int = STATION_PRIORITY,
        stats_window: int = 1 << 20,
        disable_gc: bool = False,
    ) -> None:
        if not (np.isfinite(rate_hz) and 1.0 <= rate_hz <= 20000.0):
            raise ValueError(f"rate_hz={rate_hz} not in 1..20000 Hz")
        self.adaptive = spin_s is None
        if spin_s is None:
            spin_s = min(200e-6, 0.2 / rate_hz)  # rate_hz was checked above
        if not 0.0 <= spin_s <= 0.1:
            raise ValueError(f"spin_s={spin_s} not in 0..0.1 s")
        # adaptive: never above the fixed default (a longer busy-wait under SCHED_FIFO on a shared
        # two-core machine starves the log writers and trips the kernel's RT throttling: 50 ms stalls)
        self.max_spin_ns = int(spin_s * 1e9)
        if not 0.0 <= late_tolerance < 1.0:
            raise ValueError(f"late_tolerance={late_tolerance} not in 0..1 (fraction of a period)")
        if stats_window < 16:
            raise ValueError(f"stats_window={stats_window} is below 16")
        self.tick = tick
        self.rate_hz = float(rate_hz)
        self.period_ns = int(round(1e9 / rate_hz))
        self.spin_ns = int(spin_s * 1e9)
        self.late_ns = int(late_tolerance * self.period_ns)
        self.realtime = realtime
        self.priority = priority
        self.disable_gc = disable_gc
        self._n = int(stats_window)
        self._lat = np.zeros(self._n)
        self._jit = np.zeros(self._n)
        self._cost = np.zeros(self._n)
        self._stop = threading.Event()
        self._reset()

    def _reset(self) -> None:
        self.ticks = 0
        self.missed = 0
        self.overruns = 0
        self._max_lat = 0
        self._max_jit = 0
        self._max_cost = 0
        self._max_gap = 0
        self._min_interval = 1 << 62
        self._burst = 0
        self._burst_max = 0
        self._margin = SpinMargin(self.spin_ns, self.max_spin_ns) if self.adaptive else None
        self._spin_now_ns = self.spin_ns
        self._spun_ns = 0  # time spent busy-waiting [ns], all ticks
        self._njit = 0
        self._elapsed_ns = 0
        self._rt_granted = False

    def stop(self) -> None:
        """Ask the loop to stop after the current tick (thread-safe)."""
        self._stop.set()

    @property
    def spin_us(self) -> float:
        """The busy-wait margin [µs] in use now (fixed, or adapted so far)."""
        return self._spin_now_ns * 1e-3

    @property
    def max_jitter_us(self) -> float:
        """Largest period jitter so far [µs] (O(1), unlike :meth:`stats`)."""
        return self._max_jit * 1e-3

    def run(self, duration_s: float | None = None, max_ticks: int | None = None) -> LoopStats:
        """Run until ``duration_s`` [s] of deadlines have passed, ``max_ticks`` callbacks ran, the
        callback returned False or :meth:`stop` was called; returns the statistics.
        """
        if duration_s is not None and not duration_s > 0:
            raise ValueError(f"duration_s={duration_s} must be > 0")
        self._reset()
        self._stop.clear()
        prev_sched = try_realtime(self.priority) if self.realtime else None
        self._rt_granted = prev_sched is not None
        prev_slack = set_timer_slack(TIMER_SLACK_NS)
        gc_was = gc.isenabled()
        if self.disable_gc:
            gc.disable()
        clock = time.perf_counter_ns
        sleep = time.sleep
        period = self.period_ns
        spin = self.spin_ns
        margin = self._margin
        late = self.late_ns
        half_period = period // 2
        n = self._n
        lat_a, jit_a, cost_a = self._lat, self._jit, self._cost
        tick = self.tick
        stop = self._stop
        end_k = None if duration_s is None else int(round(duration_s * 1e9 / period))
        t0 = clock() + period  # first deadline one period from now
        k = 0
        prev_start = None
        prev_deadline = 0
        try:
            while True:
                deadline = t0 + k * period
                now = clock()
                if now - deadline > late:  # missed: skip to the next future deadline
                    k_next = (now - t0) // period + 1
                    self.missed += (k_next if end_k is None else min(k_next, end_k)) - k
                    k = k_next
                    deadline = t0 + k * period
                if end_k is not None and k >= end_k:
                    break
                remaining = deadline - now
                woke = now
                if remaining > spin:
                    sleep((remaining - spin) * 1e-9)
                    woke = clock()
                    if margin is not None:
                        spin = self._spin_now_ns = margin.update(woke - (deadline - spin))
                    if woke - deadline > late:
                        continue  # overslept past the tolerance: re-evaluate (skips ahead)
                while clock() < deadline:
                    pass
                start = clock()
                self._spun_ns += start - woke
                keep = tick((deadline - t0) * 1e-9, k)
                end = clock()
                i = self.ticks % n
                lateness = start - deadline
                cost = end - start
                lat_a[i] = lateness
                cost_a[i] = cost
                if lateness > self._max_lat:
                    self._max_lat = lateness
                if cost > self._max_cost:
                    self._max_cost = cost
                if cost > period:
                    self.overruns += 1
                if prev_start is not None:
                    # jitter compares consecutive callbacks that ran (skipped deadlines are counted as
                    # missed); the gap says how long the station did not run at all
                    interval = start - prev_start
                    if interval > self._max_gap:
                        self._max_gap = interval
                    if interval < self._min_interval:
                        self._min_interval = interval
                    if interval < half_period:
                        self._burst += 1
                        if self._burst > self._burst_max:
                            self._burst_max = self._burst
                    else:
                        self._burst = 0
                    j = abs(interval - (deadline - prev_deadline))
                    jit_a[self._njit % n] = j
                    self._njit += 1
                    if j > self._max_jit:
                        self._max_jit = j
                prev_start = start
                prev_deadline = deadline
                self.ticks += 1
                self._elapsed_ns = end - t0
                k += 1
                if keep is False or stop.is_set():
                    break
                if max_ticks is not None and self.ticks >= max_ticks:
                    break
        finally:
            if prev_slack is not None:
                set_timer_slack(prev_slack)
            if self.disable_gc and gc_was:
                gc.enable()
            if prev_sched is not None:
                restore_scheduler(prev_sched)
        return self.stats()

    def stats(self) -> LoopStats:
        """Statistics so far (also valid while running from another thread, approximately)."""
        m = min(self.ticks, self._n)
        mj = min(self._njit, self._n)
        lat = self._lat[:m] * 1e-3
        jit = self._jit[:mj] * 1e-3
        cost = self._cost[:m] * 1e-3
        return LoopStats(
            rate_hz=self.rate_hz,
            ticks=self.ticks,
            missed=self.missed,
            overruns=self.overruns,
            elapsed_s=self._elapsed_ns * 1e-9,
            jitter_p50_us=_pct(jit, 50),
            jitter_p99_us=_pct(jit, 99),
            jitter_p999_us=_pct(jit, 99.9),
            jitter_max_us=self._max_jit * 1e-3 if mj else float("nan"),
            lateness_p50_us=_pct(lat, 50),
            lateness_p99_us=_pct(lat, 99),
            lateness_p999_us=_pct(lat, 99.9),
            lateness_max_us=self._max_lat * 1e-3 if m else float("nan"),
            cost_p50_us=_pct(cost, 50),
            cost_p99_us=_pct(cost, 99),
            cost_max_us=self._max_cost * 1e-3 if m else float("nan"),
            realtime=self._rt_granted,
            gap_max_ms=self._max_gap * 1e-6 if mj else float("nan"),
            interval_min_us=self._min_interval * 1e-3 if mj else float("nan"),
            burst_max=self._burst_max,
            spin_us=self.spin_us,
            busy_wait_us=self._spun_ns * 1e-3 / self.ticks if self.ticks else float("nan"),
        )


def run_loop(
    tick: Callable[[float, int], bool | None],
    rate_hz: float = RATE_1KHZ,
    duration_s: float | None = None,
    **options,
) -> LoopStats:
    """Convenience: ``RtLoop(tick, rate_hz, **options).run(duration_s)``."""
    return RtLoop(tick, rate_hz, **options).run(duration_s)
