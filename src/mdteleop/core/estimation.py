"""Online stiffness estimation at the TOP: recursive least squares (SPEC §3.3).

Contact model (Kelvin-Voigt with an offset): ``F = k * delta + b * delta_dot + c`` where
``delta`` [m] is the penetration below the *estimated* plane, ``delta_dot`` [m/s] its
rate and ``F`` [N] the measured normal contact force. The offset ``c`` absorbs the error
of the plane estimate (a plane offset error ``e`` shows up as ``c = k e``), so the slope
``k`` is unbiased by it. Parameters ``theta = (k, b, c)``.

The estimator state is a float64 array of ``RLS_LEN`` values (layout below) so it can
live inside compiled station state. The release policy (measuring time ``Δt``,
confidence) and the deadband policy are in ``release_due`` and ``deadband_exceeded``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

RLS_THETA = 0  # 0..2: k [N/m], b [N s/m], c [N]
RLS_P = 3  # 3..11: covariance, 3x3 row-major
RLS_N = 12  # samples used
RLS_VAR = 13  # residual variance estimate [N^2]
RLS_LEN = 16

# Initial covariance: a diffuse prior scaled to each regressor's range (penetrations of
# mm, rates of cm/s, forces of N), so no prior value of k biases the first estimates.
P0_K = 1e10
P0_B = 1e6
P0_C = 1e2


def new_rls() -> np.ndarray:
    r = np.zeros(RLS_LEN)
    rls_reset(r)
    return r


@njit(cache=True, error_model="numpy")
def rls_reset(r: np.ndarray) -> None:
    """Forget everything: theta = 0, diffuse covariance."""
    for i in range(RLS_LEN):
        r[i] = 0.0
    r[RLS_P + 0] = P0_K
    r[RLS_P + 4] = P0_B
    r[RLS_P + 8] = P0_C


# inlined: called every in-contact tick of the TOP's compiled step (see history_at)
@njit(cache=True, error_model="numpy", inline="always")
def rls_update(r: np.ndarray, delta_m: float, delta_rate_m_per_s: float, one: float, force_n: float,
               lam: float) -> None:
    """One RLS step with forgetting factor ``lam`` (0 < lam <= 1) on one sample.

    Regressors ``(delta_m, delta_rate_m_per_s, one)``: ``one`` multiplies the offset ``c``; it
    is 1 for raw data, and the contact indicator through the same low-pass as the other two
    when the force reading is filtered (matched filtering, see ``stations.top``).
    """
    if not (math.isfinite(delta_m) and math.isfinite(delta_rate_m_per_s) and math.isfinite(one)
            and math.isfinite(force_n)):
        return
    p0 = delta_m
    p1 = delta_rate_m_per_s
    p2 = one
    P = r[RLS_P:RLS_P + 9]
    # P phi
    q0 = P[0] * p0 + P[1] * p1 + P[2] * p2
    q1 = P[3] * p0 + P[4] * p1 + P[5] * p2
    q2 = P[6] * p0 + P[7] * p1 + P[8] * p2
    den = lam + p0 * q0 + p1 * q1 + p2 * q2
    if not (den > 0.0):
        return
    g0 = q0 / den
    g1 = q1 / den
    g2 = q2 / den
    err = force_n - (r[RLS_THETA] * p0 + r[RLS_THETA + 1] * p1 + r[RLS_THETA + 2] * p2)
    r[RLS_THETA] += g0 * err
    r[RLS_THETA + 1] += g1 * err
    r[RLS_THETA + 2] += g2 * err
    # P = (P - g q^T) / lam  (P symmetric, so phi^T P = q^T)
    inv = 1.0 / lam
    P[0] = (P[0] - g0 * q0) * inv
    P[1] = (P[1] - g0 * q1) * inv
    P[2] = (P[2] - g0 * q2) * inv
    P[3] = (P[3] - g1 * q0) * inv
    P[4] = (P[4] - g1 * q1) * inv
    P[5] = (P[5] - g1 * q2) * inv
    P[6] = (P[6] - g2 * q0) * inv
    P[7] = (P[7] - g2 * q1) * inv
    P[8] = (P[8] - g2 * q2) * inv
    post = force_n - (r[RLS_THETA] * p0 + r[RLS_THETA + 1] * p1 + r[RLS_THETA + 2] * p2)
    n = r[RLS_N] + 1.0
    r[RLS_N] = n
    # running mean of squared a-posteriori residuals (noise level for the confidence)
    w = 1.0 / n if n < 50.0 else 0.02
    r[RLS_VAR] += w * (post * post - r[RLS_VAR])


@njit(cache=True, error_model="numpy")
def rls_k(r: np.ndarray) -> float:
    """Current stiffness estimate [N/m]."""
    return r[RLS_THETA]


@njit(cache=True, error_model="numpy")
def rls_rel_std(r: np.ndarray) -> float:
    """Relative standard deviation of the stiffness estimate (inf when undefined)."""
    k = r[RLS_THETA]
    v = r[RLS_P] * r[RLS_VAR]
    if r[RLS_N] < 3.0 or not (abs(k) > 0.0) or not (v >= 0.0):
        return math.inf
    return math.sqrt(v) / abs(k)


@njit(cache=True, error_model="numpy")
def release_due(
    elapsed_s: float, n_samples: float, rel_std: float,
    measuring_time_s: float, min_samples: float, release_rel_std: float,
) -> bool:
    """Whether a first estimate may be released to the OP.

    After the measuring time ``Δt`` (with at least ``min_samples``), or earlier when the
    relative std is at or below ``release_rel_std`` (0 disables the early release).
    """
    if n_samples < min_samples:
        return False
    if elapsed_s >= measuring_time_s:
        return True
    return release_rel_std > 0.0 and rel_std <= release_rel_std


@njit(cache=True, error_model="numpy")
def deadband_exceeded(k_new: float, k_sent: float, deadband_rel: float) -> bool:
    """True when ``k_new`` differs from the last sent value by more than the deadband.

    The deadband is relative (default 10 %, near the stiffness JND).
    """
    if not (k_sent > 0.0):
        return True
    return abs(k_new - k_sent) > deadband_rel * k_sent
