"""Model displacement for MDT, paper Eqs. (3)-(4), with the contact rules of SPEC §2.4.

The rendered plane is displaced by ``s(t) = x_m(t) - x_m(t - T)``, the master's motion
over the last ``T`` seconds (Eq. 4; ``T`` is the estimated round-trip delay T̂d, the
paper's MDT; method ``mdt-dt`` adds the stiffness measuring time Δt and a margin). Its normal component ``sigma = -n . s``
(positive when moving toward the surface) moves the plane deeper, limited to
``sigma_act = min(max(sigma, 0), x_limit)``; ``x_limit = 0`` is MMT.

Rules (SPEC §2.4):
1. in free motion the shift follows the formula every tick;
2. a change of the shift alone never pushes the surface into the master: out of contact
   the rendered plane is never above the master's previous position;
3. in contact the shift (normal and tangential) is frozen, so the force depends on the
   current master position only (local, delay-free rendering);
4. after release the formula resumes, still obeying rule 2;
5. ``T`` comes from the delay estimator (``core.delay``), smoothed.

The master history is a ring buffer of positions and their times, sampled every tick,
shape (N, 4): x, y, z [m], t [s]; it is read by time (``history_at``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mdteleop.core.ring import ring_next, ring_wrap


def new_history(n_samples: int) -> np.ndarray:
    """Ring buffer for ``n_samples`` master samples, shape (n_samples, 4): x, y, z [m], t [s]."""
    return np.zeros((n_samples, 4))


@njit(cache=True, error_model="numpy")
def history_push(hist: np.ndarray, head: int, count: int, t_s: float, x: float, y: float, z: float) -> tuple[int, int]:
    """Append the sample of time ``t_s`` (non-decreasing); returns the new (head, count).

    ``head`` indexes the newest row.
    """
    n = hist.shape[0]
    head = ring_next(head, n)
    hist[head, 0] = x
    hist[head, 1] = y
    hist[head, 2] = z
    hist[head, 3] = t_s
    if count < n:
        count += 1
    return head, count


@njit(cache=True, error_model="numpy", inline="always")
def history_at(hist: np.ndarray, head: int, count: int, t_s: float) -> tuple[float, float, float]:
    """Master position at time ``t_s`` [s], linearly interpolated between the samples around it
    (:func:`history_lookup` without a hint)."""
    x, y, z, _ = history_lookup(hist, head, count, t_s, -1)
    return x, y, z


# inlined: called every MDT tick from the compiled loops, where a call passes the ring's array
# struct field by field and spills the caller's live values around it
@njit(cache=True, error_model="numpy", inline="always")
def history_lookup(hist: np.ndarray, head: int, count: int, t_s: float, hint: int
                   ) -> tuple[float, float, float, int]:
    """Master position at time ``t_s`` [s], linearly interpolated between the samples around it,
    and the age of the newer sample of that pair (samples back from the newest; -1 when
    clamped), to pass as ``hint`` + 1 at the next tick after one more sample was pushed.

    Indexed by time, not by sample count: a real-time station that misses ticks holds
    fewer samples per second, and ``x_m(t - T)`` must still be ``T`` seconds back (Eq. 4).
    Clamped to the newest and to the oldest sample held (right after start-up the lag is
    shorter). Binary search over the ring, O(log N), started from the samples around
    ``hint`` (an age, 0 <= hint < count) or, without one, around the age that the mean sample
    spacing predicts: the lag moves little from tick to tick, and at a fixed rate the
    predicted age is right (give or take one for rounding), so the search ends at once.
    The pair found is the same either way: times never decrease, so only one pair of
    neighbours brackets ``t_s``.
    """
    n = hist.shape[0]
    if count == 0:
        return 0.0, 0.0, 0.0, -1
    if t_s >= hist[head, 3]:
        return hist[head, 0], hist[head, 1], hist[head, 2], -1
    old = ring_wrap(head - count + 1, n)
    if t_s <= hist[old, 3]:
        return hist[old, 0], hist[old, 1], hist[old, 2], -1
    # ages (samples back from the newest) lo < hi with t(lo) > t_s >= t(hi)
    lo = 0
    hi = count - 1
    g = -1
    if 0 <= hint < count:
        g = hint  # the previous tick's pair, one sample older now: no division
    else:
        guess = (hist[head, 3] - t_s) / (hist[head, 3] - hist[old, 3]) * (count - 1)
        if 0.0 <= guess < count:  # (False for NaN)
            g = int(guess)
    if g >= 0:
        for age in range(g - 1, g + 2):
            if lo < age < hi:
                if hist[ring_wrap(head - age, n), 3] > t_s:
                    lo = age
                else:
                    hi = age
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if hist[ring_wrap(head - mid, n), 3] > t_s:
            lo = mid
        else:
            hi = mid
    a = ring_wrap(head - lo, n)
    b = ring_wrap(head - hi, n)
    ta = hist[a, 3]
    tb = hist[b, 3]
    if not (ta > tb):
        return hist[b, 0], hist[b, 1], hist[b, 2], lo
    f = (ta - t_s) / (ta - tb)
    return (
        hist[a, 0] + f * (hist[b, 0] - hist[a, 0]),
        hist[a, 1] + f * (hist[b, 1] - hist[a, 1]),
        hist[a, 2] + f * (hist[b, 2] - hist[a, 2]),
        lo,
    )


@njit(cache=True, error_model="numpy")
def shift_formula(sx: float, sy: float, sz: float, nx: float, ny: float, nz: float, limit_m: float) -> float:
    """Eqs. (3)-(4) with the limit: ``min(max(-n . s, 0), x_limit)`` [m].

    ``s`` is the master motion over the compensated delay [m], ``n`` the plane normal.
    """
    sigma = -(nx * sx + ny * sy + nz * sz)
    if not (sigma > 0.0):  # also catches NaN
        return 0.0
    if sigma > limit_m:
        return limit_m
    return sigma


@njit(cache=True, error_model="numpy")
def tangential_offset(
    sx: float, sy: float, sz: float, nx: float, ny: float, nz: float, limit_m: float
) -> tuple[float, float, float]:
    """Tangential part of s [m] (world frame): where the stiffness map is read, relative to
    the master (SPEC §2.4: the area the slave is touching, x_m(t - T) tangentially).

    Not limited by ``limit_m``: the limit bounds the plane shift sigma (how early the
    contact is felt), while the map must be read under the slave whatever the limit, else
    a sideways motion longer than the limit reads an area the slave is not on. MMT
    (``limit_m = 0``) reads the map at the master.
    """
    if limit_m <= 0.0:
        return 0.0, 0.0, 0.0
    sn = nx * sx + ny * sy + nz * sz
    tx, ty, tz = sx - sn * nx, sy - sn * ny, sz - sn * nz
    if not (math.isfinite(tx) and math.isfinite(ty) and math.isfinite(tz)):
        return 0.0, 0.0, 0.0
    return tx, ty, tz


@njit(cache=True, error_model="numpy")
def apply_contact_rules(
    sigma_formula: float, sigma_prev: float, in_contact: bool,
    d_est_m: float, height_prev_m: float,
) -> float:
    """Rules 1-4: the shift to use this tick [m].

    ``height_prev_m`` is ``n . x_m`` at the previous tick; ``d_est_m`` the plane offset
    before displacement. In contact (rule 3) the previous shift is kept. Out of contact a
    decrease of the shift, which raises the rendered plane ``d_est - sigma``, stops at the
    master's previous position (rule 2): ``sigma >= min(sigma_prev, d_est - n . x_m(prev))``.
    Rule 4 is the same bound after release: the plane follows the withdrawing master down
    to the formula.

    Only a change of the shift is bounded: when a new plane estimate alone puts the
    surface above the master, the shift does not grow to hide it. That change is the
    model's (it acts as in MMT and counts as a model jump), and the shift stays within
    [0, x_limit] (``x_limit = 0`` is MMT), given a formula value within it.
    """
    if in_contact:
        return sigma_prev
    floor = d_est_m - height_prev_m
    if floor > sigma_prev:
        floor = sigma_prev
    if sigma_formula < floor:
        return floor
    return sigma_formula
