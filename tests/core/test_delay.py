import numpy as np
import pytest

from mdteleop.core.delay import delay_update, rtt_sample


def _run(samples, alpha=0.02, rate=0.5, dt=0.001):
    est, n = 0.0, 0
    out = []
    for s in samples:
        est = delay_update(est, n, s, alpha, rate, dt if n else 0.0)
        n += 1
        out.append(est)
    return np.array(out)


def test_rtt_sample_subtracts_hold_and_clips():
    assert abs(rtt_sample(1.3, 1.0, 0.1) - 0.2) < 1e-12
    assert rtt_sample(1.0, 1.0, 0.5) == 0.0


def test_first_sample_initialises_and_estimate_tracks_mean_under_jitter():
    rng = np.random.default_rng(0)
    samples = 0.2 + 0.01 * rng.standard_normal(5000)
    est = _run(samples)
    assert est[0] == samples[0]
    tail = est[1000:]
    assert abs(tail.mean() - 0.2) < 1e-3
    # smoothing: the estimate moves far less than the samples
    assert tail.std() < 0.2 * samples.std()


def test_rate_limit_bounds_jumps():
    est = _run([0.1] * 10 + [1.0] * 100, alpha=1.0, rate=0.5)
    steps = np.diff(est)
    assert steps.max() <= 0.5 * 0.001 + 1e-15
    assert est[-1] < 0.2  # 100 ms at 0.5 s/s moves it by at most 50 ms


def test_rate_limit_bounds_decreases_too():
    """A sudden drop of the delay (a route change, the end of a queue) moves the estimate down at
    most max_rate per second as well: the plane must not jump back toward the master."""
    est = _run([1.0] * 10 + [0.1] * 100, alpha=1.0, rate=0.5)
    steps = np.diff(est)
    assert steps.min() >= -0.5 * 0.001 - 1e-15
    assert est[-1] == pytest.approx(1.0 - 0.5 * 0.001 * 100, abs=1e-12)  # exactly at the limit all the way down
    # and without a rate limit in the way the EWMA alone decides: alpha = 1 follows the sample at once
    free = _run([1.0] * 10 + [0.1] * 10, alpha=1.0, rate=1e6)
    assert free[-1] == pytest.approx(0.1, abs=1e-12)
