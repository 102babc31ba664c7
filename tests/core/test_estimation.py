import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mdteleop.config import TopConfig
from mdteleop.core.estimation import (
    P0_B,
    P0_C,
    P0_K,
    deadband_exceeded,
    new_rls,
    release_due,
    rls_k,
    rls_rel_std,
    rls_update,
)


def _press(k, b, c, noise, seed, n=200, dt=0.001):
    rng = np.random.default_rng(seed)
    r = new_rls()
    t = np.arange(n) * dt
    delta = 0.004 * (1 - np.cos(2 * np.pi * 2.0 * t)) / 2 + 0.002 * t  # a press, mm scale
    rate = np.gradient(delta, dt)
    f = k * delta + b * rate + c + noise * rng.standard_normal(n)
    for i in range(n):
        rls_update(r, delta[i], rate[i], 1.0, f[i], 1.0)
    return r


@given(st.floats(50.0, 5000.0), st.floats(0.0, 20.0), st.floats(-0.5, 0.5), st.integers(0, 10_000))
def test_rls_converges_on_noisy_data(k, b, c, seed):
    r = _press(k, b, c, noise=0.01, seed=seed)
    assert abs(rls_k(r) - k) / k < 0.05
    assert rls_rel_std(r) < 0.05


def test_offset_from_plane_error_does_not_bias_stiffness():
    r = _press(2500.0, 2.0, 2500.0 * 0.0005, noise=0.0, seed=0)  # 0.5 mm plane error
    assert abs(rls_k(r) - 2500.0) < 0.25  # 1e-4 relative: only the finite prior remains


def test_release_policy():
    assert not release_due(0.049, 50, 0.5, 0.05, 10, 0.0)
    assert release_due(0.05, 50, 0.5, 0.05, 10, 0.0)
    assert not release_due(0.1, 5, 0.01, 0.05, 10, 0.0)  # too few samples
    assert release_due(0.01, 20, 0.01, 0.05, 10, 0.02)  # confident early
    assert not release_due(0.01, 20, 0.01, 0.05, 10, 0.0)  # early release disabled


def test_deadband():
    assert not deadband_exceeded(1050.0, 1000.0, 0.1)
    assert deadband_exceeded(1150.0, 1000.0, 0.1)
    assert deadband_exceeded(800.0, 1000.0, 0.1)
    assert deadband_exceeded(5.0, 0.0, 0.1)  # nothing sent yet


LAMBDA = TopConfig().rls_lambda  # the TOP's default forgetting factor, 0.999


def test_forgetting_tracks_a_stiffness_step_at_the_rate_lambda_implies():
    """Exponential forgetting weighs a sample m steps old by lambda^m. With stationary excitation
    (whole periods of a 5 Hz press, 200 samples) and n1 samples of k1 before a step to k2, the
    old data keep the share f = lambda^m (1 - lambda^n1) / (lambda^m (1 - lambda^n1) + 1 - lambda^m)
    of the weight m samples after the step, so the estimate is k2 - (k2 - k1) f, while b and c,
    unchanged, stay put. (lambda^m alone once the old data reach steady state.)"""
    n1, n2, dt = 2000, 2000, 0.001
    t = np.arange(n1 + n2) * dt
    delta = 0.002 + 0.001 * np.sin(2 * np.pi * 5.0 * t)
    rate = 0.001 * 2 * np.pi * 5.0 * np.cos(2 * np.pi * 5.0 * t)
    k1, k2, b, c = 1000.0, 2000.0, 2.0, 0.1
    force = np.where(np.arange(n1 + n2) < n1, k1, k2) * delta + b * rate + c
    r = new_rls()
    for i in range(n1):
        rls_update(r, delta[i], rate[i], 1.0, force[i], LAMBDA)
    assert rls_k(r) == pytest.approx(k1, rel=1e-6)
    for m in range(1, n2 + 1):
        i = n1 + m - 1
        rls_update(r, delta[i], rate[i], 1.0, force[i], LAMBDA)
        if m % 200 == 0:  # whole periods after the step
            old = LAMBDA**m * (1.0 - LAMBDA**n1)
            share = old / (old + 1.0 - LAMBDA**m)
            assert rls_k(r) == pytest.approx(k2 - (k2 - k1) * share, abs=1e-3 * (k2 - k1))
            assert r[1] == pytest.approx(b, rel=1e-4) and r[2] == pytest.approx(c, rel=1e-4)
    assert 0.11 < share < 0.13  # two time constants on (1 / (1 - lambda) = 1000 samples): e^-2 / (1 + e^-2)


def test_rel_std_is_the_standard_deviation_of_the_estimate():
    """rel_std = sigma sqrt(P_kk) / k with P the RLS covariance (the inverse of the forgetting-
    weighted information matrix plus the decayed prior) and sigma the residual noise: for a
    200-sample press with 0.01 N noise about 2.9e-4, checked against that analytic value seed by
    seed (the noise level is estimated from the residuals, so within about +-25 %) and against the
    spread of the estimate over 200 presses."""
    n, dt, k, b, c, sigma = 200, 0.001, 2500.0, 2.0, 0.3, 0.01
    t = np.arange(n) * dt
    delta = 0.004 * (1 - np.cos(2 * np.pi * 2.0 * t)) / 2 + 0.002 * t
    rate = np.gradient(delta, dt)
    phi = np.stack([delta, rate, np.ones(n)], axis=1)
    w = LAMBDA ** (n - 1 - np.arange(n))
    info = (phi * w[:, None]).T @ phi + LAMBDA**n * np.diag(1.0 / np.array([P0_K, P0_B, P0_C]))
    analytic = sigma * math.sqrt(np.linalg.inv(info)[0, 0]) / k
    assert 2.5e-4 < analytic < 3.2e-4
    ks, ratios = [], []
    for seed in range(200):
        f = k * delta + b * rate + c + sigma * np.random.default_rng(seed).standard_normal(n)
        r = new_rls()
        for i in range(n):
            rls_update(r, delta[i], rate[i], 1.0, f[i], LAMBDA)
        ks.append(rls_k(r))
        ratios.append(rls_rel_std(r) / analytic)
    assert 0.75 < min(ratios) and max(ratios) < 1.3
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.08)
    assert np.std(ks, ddof=1) / k == pytest.approx(analytic, rel=0.15)  # it is the estimate's spread
