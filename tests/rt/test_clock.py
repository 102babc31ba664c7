"""Clock-offset estimation for the TOP's command-age check."""

from __future__ import annotations

import math
import random

import pytest

from mdteleop.rt.clock import ClockOffsetEstimator


def _feed(est: ClockOffsetEstimator, offset: float, t_f: float, t_b: float, jitter: float, seconds: float, seed: int = 0,
          drift: float = 0.0, t0: float = 0.0) -> None:
    """Commands every ms (one-way samples) and heartbeats every 0.1 s (round trips)."""
    rng = random.Random(seed)
    for i in range(int(seconds * 1000)):
        t_op = t0 + i * 1e-3
        off = offset + drift * t_op
        t_local = t_op + off + t_f + rng.expovariate(1.0 / jitter) if jitter else t_op + off + t_f
        est.add_one_way(t_local, t_op)
        if i % 100 == 0:
            est.add_rtt(t_local, t_f + t_b + (rng.expovariate(1.0 / jitter) if jitter else 0.0))


def test_symmetric_path_exact_despite_jitter():
    est = ClockOffsetEstimator()
    assert not est.valid and math.isnan(est.offset_s)
    _feed(est, offset=12.345, t_f=0.1, t_b=0.1, jitter=0.005, seconds=3.0)
    assert est.valid
    assert est.offset_s == pytest.approx(12.345, abs=0.001)  # minima remove the queueing jitter
    assert est.uncertainty_s == pytest.approx(0.1, abs=0.002)


def test_asymmetric_path_error_within_the_stated_bound():
    est = ClockOffsetEstimator()
    _feed(est, offset=-3.0, t_f=0.3, t_b=0.0, jitter=0.0, seconds=2.0)
    err = est.offset_s - (-3.0)
    assert err == pytest.approx(0.15, abs=1e-9)  # (T_f - T_b) / 2
    assert abs(err) <= est.uncertainty_s + 1e-12


def test_window_follows_drift():
    est = ClockOffsetEstimator(window_s=2.0, bucket_s=0.5)
    _feed(est, offset=0.0, t_f=0.01, t_b=0.01, jitter=0.0, seconds=2.0)
    _feed(est, offset=0.5, t_f=0.01, t_b=0.01, jitter=0.0, seconds=3.0, t0=2.0)  # the OP clock stepped
    assert est.offset_s == pytest.approx(0.5, abs=1e-6)


def test_needs_both_kinds_of_samples_and_resets():
    est = ClockOffsetEstimator(min_samples=5)
    for i in range(10):
        est.add_one_way(1.0 + i * 1e-3, i * 1e-3)
    assert not est.valid  # no round trip yet
    est.add_rtt(1.0, 0.002)
    assert est.valid and est.offset_s == pytest.approx(0.999, abs=1e-9)
    est.add_rtt(1.0, math.nan)
    est.add_one_way(math.inf, 0.0)
    assert est.offset_s == pytest.approx(0.999, abs=1e-9)  # non-finite samples ignored
    est.reset()
    assert not est.valid and est.samples == 0


@pytest.mark.parametrize("kw", [dict(window_s=0.5, bucket_s=1.0), dict(bucket_s=0.0), dict(min_samples=0)])
def test_bad_parameters(kw):
    with pytest.raises(ValueError):
        ClockOffsetEstimator(**kw)


def test_the_top_kernels_samples_leave_the_estimator_as_one_call_per_command():
    """The TOP's tick kernel hands the estimator only a tick's new bucket minimum and counts the
    other samples (rt.toptick IO_OW_*): the estimator ends where one add_one_way per command does."""
    import numpy as np

    from mdteleop.config import Scenario
    from mdteleop.core import messages as M
    from mdteleop.core.messages import Command
    from mdteleop.rt import toptick as TT
    from mdteleop.rt.top import TopRuntime

    sc = Scenario()
    top = TopRuntime(sc, bytes(32), "127.0.0.1:0")
    ref = ClockOffsetEstimator()
    rng = np.random.default_rng(3)
    handed = 0
    try:
        for k in range(6000):  # 3 s at 2 ms: three buckets, a new minimum now and then
            t = 1000.0 + k * 2e-3
            n = int(rng.integers(0, 3))
            rows = np.array([Command(k * 3 + i + 1, t - 0.04 - 0.01 * rng.random(), (0.0, 0.0, 0.1), (0.0,) * 3,
                                     (0.0,) * 3).to_row() for i in range(n)]).reshape(-1, M.MSG_LEN)
            if k == 10:
                rows[0, M.F_T_SEND] = np.nan  # not a sample
            for r in rows:
                ref.add_one_way(t, r[M.F_T_SEND])
            _, flags = TT.top_tick_sim(top._tt, rows, True, False, False, t, k, 0)
            if flags & TT.FLAG_CLOCK:
                handed += 1
                top._clock_sample(t)
            if k % 50 == 0:  # the runtime's 10 Hz clock update
                top._update_clock()
        top._update_clock()
        assert top.clock_est._ow == ref._ow and top.clock_est.samples == ref.samples > 5000
        assert handed < 200  # a sample to Python in a few ticks of 6,000
    finally:
        top.close()
