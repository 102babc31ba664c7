"""Real-time loop tests. This machine (a VM) shows occasional scheduler stalls of tens of
milliseconds even for a spinning thread, so the assertions check structure (no bursts,
accounting of missed ticks, stopping) with tolerances, not hard latency bounds.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import warnings

import numpy as np
import pytest

from mdteleop.rt import loop as L


def test_runs_at_1khz_for_a_duration():
    starts, idx = [], []

    def tick(t_s, k):
        starts.append(time.perf_counter_ns())
        idx.append(k)
        assert t_s == pytest.approx(k * 1e-3)

    st = L.RtLoop(tick, 1000.0).run(0.3)
    assert st.ticks == len(starts)
    assert st.ticks + st.missed == 300  # every deadline of 0.3 s is either run or counted missed
    assert st.ticks >= 30  # stalls of a shared VM may eat deadlines; they are counted, never burst
    assert idx == sorted(set(idx)) and 0 <= idx[0] and idx[-1] <= 299  # strictly increasing deadline indices
    offset_us = (np.array(starts) - starts[0] - (np.array(idx) - idx[0]) * 1_000_000) * 1e-3
    # locked to the deadline grid (a tick starts at most late_tolerance = 500 us late), not free-running
    assert np.percentile(offset_us - offset_us.min(), 90) < 600.0
    assert st.jitter_p50_us < 250.0  # median tick lands well within its period
    assert st.cost_p50_us < 100.0
    assert st.rate_hz == 1000.0 and not st.realtime


def test_4khz_selectable():
    st = L.RtLoop(lambda t, k: None, L.RATE_4KHZ).run(0.2)
    assert st.ticks + st.missed == 800
    assert st.ticks >= 50


def test_overrun_skips_ahead_without_burst():
    period_ns = 1_000_000
    starts, idx = [], []

    def tick(t_s, k):
        starts.append(time.perf_counter_ns())
        idx.append(k)
        if len(idx) == 50:
            time.sleep(0.0205)  # a 20.5 ms overrun in the 50th callback

    st = L.RtLoop(tick, 1000.0).run(0.3)
    gaps = np.diff(starts)
    # no catching up: a burst would start callbacks microseconds apart; here two starts are
    # never closer than a fraction of a period (timestamps taken inside the callback may be
    # delayed by a preemption, hence the allowance of two)
    assert np.sum(gaps < 0.25 * period_ns) <= 2  # a catch-up burst would give ~20 such gaps
    k50, after = idx[49], idx[50]
    assert after - k50 >= 20  # the deadlines during the overrun were skipped, not run late
    assert st.missed >= 20
    assert st.ticks + st.missed == 300
    assert st.overruns >= 1
    assert st.gap_max_ms >= 20.5 and st.gap_max_ms == pytest.approx(gaps.max() * 1e-6, abs=0.5)  # the stall, in the stats
    assert "longest gap" in st.summary()
    # the loop's own burst statistic says the same: at most one short interval in a row, and
    # the shortest interval is the one measured from inside the callbacks (within a tick's cost)
    assert st.burst_max <= 2 and "longest burst" in st.summary()
    assert st.interval_min_us == pytest.approx(gaps.min() * 1e-3, abs=100.0)
    executed_after = len(idx) - 50
    assert executed_after <= 300 - after  # at most one callback per remaining deadline


def test_slow_callback_runs_at_its_own_pace():
    # every callback takes >= 1.6 periods, so the next deadline is always more than half a
    # period past when it returns: the loop runs at most one tick per two deadlines
    idx = []

    def tick(t_s, k):
        idx.append(k)
        end = time.perf_counter() + 0.0016
        while time.perf_counter() < end:
            pass

    st = L.RtLoop(tick, 1000.0).run(0.2)
    assert st.ticks + st.missed == 200
    assert st.overruns == st.ticks == len(idx)
    gaps = np.diff(idx)
    assert gaps.min() >= 2 and st.ticks <= 100  # deadlines 0, 2, 4, ... 198 at the most
    # a stall of the host shows as a few long gaps; a loop that fell behind its own pace (waited a
    # period too many after an overrun) would lengthen every gap
    long_gaps = gaps[gaps > 2]
    assert long_gaps.size <= 5, f"{long_gaps.size} gaps longer than two periods: {long_gaps.tolist()}"
    stalled = int(idx[0] + (long_gaps - 2).sum() + max(0, 198 - idx[-1]))  # deadlines lost to stalls
    if stalled > 50:
        pytest.skip(f"the host stalled the loop for {stalled} of its 200 deadlines")
    assert st.ticks >= 100 - (stalled + 1) // 2  # 100 on a quiet machine: every second deadline


def test_stop_by_return_false_max_ticks_and_flag():
    calls = []
    st = L.RtLoop(lambda t, k: calls.append(k) or len(calls) < 10).run(5.0)
    assert st.ticks == 10 == len(calls)
    st = L.RtLoop(lambda t, k: None).run(max_ticks=25)
    assert st.ticks == 25
    lp = L.RtLoop(lambda t, k: None)
    threading.Timer(0.1, lp.stop).start()
    t = time.monotonic()
    st = lp.run(5.0)
    assert time.monotonic() - t < 1.0 and st.ticks >= 1


def test_realtime_refused_warns_once(monkeypatch):
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(L, "_rt_warned", False)
    with pytest.warns(RuntimeWarning, match="SCHED_FIFO"):
        st = L.RtLoop(lambda t, k: None, realtime=True).run(max_ticks=5)
    assert st.ticks == 5 and not st.realtime
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        st = L.RtLoop(lambda t, k: None, realtime=True).run(max_ticks=5)  # no second warning
    assert st.ticks == 5


def test_realtime_granted_is_restored(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, pol, param: calls.append((pid, pol, param.sched_priority)))
    st = L.RtLoop(lambda t, k: None, realtime=True, priority=42).run(max_ticks=3)
    assert st.realtime
    assert calls[0] == (0, os.SCHED_FIFO, 42)
    assert calls[-1][1] == os.sched_getscheduler(0)  # previous policy put back


def test_stats_percentiles_and_window():
    lp = L.RtLoop(lambda t, k: None, stats_window=16)
    lp.run(max_ticks=100)
    st = lp.stats()
    assert st.ticks == 100
    assert st.jitter_p50_us <= st.jitter_p99_us <= st.jitter_p999_us <= st.jitter_max_us + 1e-9
    assert st.lateness_max_us >= st.lateness_p99_us >= 0.0
    assert "100 ticks" in st.summary()
    d = st.as_dict()
    assert d["ticks"] == 100 and set(d) >= {"jitter_p999_us", "cost_p99_us", "missed"}


def test_gc_disabled_while_running_and_restored():
    seen = []
    L.RtLoop(lambda t, k: seen.append(__import__("gc").isenabled()), disable_gc=True).run(max_ticks=3)
    assert seen == [False, False, False]
    assert __import__("gc").isenabled()


@pytest.mark.parametrize(
    "kwargs,match",
    [(dict(rate_hz=0.0), "rate_hz=0.0"), (dict(rate_hz=1e6), "rate_hz=1000000.0"), (dict(spin_s=-1.0), "spin_s=-1.0"),
     (dict(late_tolerance=1.5), "late_tolerance=1.5")],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        L.RtLoop(lambda t, k: None, **kwargs)


def test_spin_margin_settles_at_the_overshoot_quantile_plus_the_guard():
    rng = np.random.default_rng(1)
    m = L.SpinMargin(50_000, 200_000, guard_ns=10_000, quantile=0.9, step_ns=200.0)
    samples = rng.uniform(20_000, 80_000, 40_000)  # overshoot uniform in 20..80 µs: p90 = 74 µs
    margins = [m.update(int(x)) for x in samples]
    late = np.asarray(margins[20_000:])
    assert abs(np.median(late) - (74_000 + 10_000)) < 3_000
    # the fraction of sleeps that overshoot the quantile tracked before them is the one asked for
    before = np.asarray(margins[19_999:-1]) - 10_000
    assert abs(np.mean(samples[20_000:] > before) - 0.1) < 0.02


def test_spin_margin_stays_within_its_bounds():
    m = L.SpinMargin(50_000, 100_000, guard_ns=10_000)
    assert m.margin_ns == 50_000
    for _ in range(1000):
        got = m.update(5_000_000)  # a stalled machine: 5 ms overshoots
    assert got == m.margin_ns == 100_000  # capped: the loop keeps sleeping most of a period
    for _ in range(2000):
        got = m.update(0)  # an idle machine: the sleeps wake on time
    assert got == 10_000  # down to the guard, not below
    with pytest.raises(ValueError, match="quantile=1.0"):
        L.SpinMargin(0, 100, quantile=1.0)
    with pytest.raises(ValueError, match="initial 300 max 100"):
        L.SpinMargin(300, 100)


def test_default_margin_adapts_and_a_fixed_one_does_not():
    lp = L.RtLoop(lambda t, k: None, 4000.0)
    assert lp.adaptive and lp.max_spin_ns == 50_000 and lp.spin_us == pytest.approx(50.0)
    st = lp.run(0.3)
    assert 10.0 <= st.spin_us <= 50.0  # adapted within its bounds (guard .. a fifth of the period)
    fixed = L.RtLoop(lambda t, k: None, 4000.0, spin_s=30e-6)
    assert not fixed.adaptive and fixed.run(0.05).spin_us == pytest.approx(30.0)
    assert L.RtLoop(lambda t, k: None, 1000.0).max_spin_ns == 200_000  # 1 kHz: the 200 µs bound


def test_timer_slack_is_set_for_the_loop_and_restored():
    if not sys.platform.startswith("linux"):
        assert L.set_timer_slack(1000) is None
        return
    before = L.set_timer_slack(50_000)
    assert before is not None
    seen = []
    L.RtLoop(lambda t, k: seen.append(L.set_timer_slack(L.TIMER_SLACK_NS)) or False, 1000.0).run(0.1)
    assert seen == [L.TIMER_SLACK_NS]  # inside the loop the thread's slack is 1 µs
    assert L.set_timer_slack(before) == 50_000  # and afterwards the one it had before


def test_busy_wait_per_tick_is_measured():
    # no margin: the loop sleeps to the deadline and starts the tick at once
    assert L.RtLoop(lambda t, k: None, 1000.0, spin_s=0.0).run(0.1).busy_wait_us < 20.0
    # a 500 µs margin: it wakes ~500 µs early (less the sleep's overshoot) and spins the rest
    st = L.RtLoop(lambda t, k: None, 1000.0, spin_s=500e-6).run(0.1)
    assert 250.0 < st.busy_wait_us <= 520.0, st.busy_wait_us
