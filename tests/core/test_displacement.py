import math

from hypothesis import given
from hypothesis import strategies as st

from mdteleop.core.displacement import (
    apply_contact_rules,
    history_at,
    history_lookup,
    history_push,
    new_history,
    shift_formula,
    tangential_offset,
)


def test_history_at_interpolates_and_clamps():
    h = new_history(8)
    head, count = -1, 0
    assert history_at(h, head, count, 0.0) == (0.0, 0.0, 0.0)  # empty
    for i in range(5):  # x = 10 t, one sample per 0.1 s
        head, count = history_push(h, head, count, 0.1 * i, float(i), 0.0, 0.0)
    assert history_at(h, head, count, 0.4)[0] == 4.0
    assert history_at(h, head, count, 9.0)[0] == 4.0  # clamped to the newest
    assert math.isclose(history_at(h, head, count, 0.3)[0], 3.0)
    assert math.isclose(history_at(h, head, count, 0.25)[0], 2.5)
    assert history_at(h, head, count, -5.0)[0] == 0.0  # clamped to the oldest sample
    for i in range(5, 20):  # wrap around
        head, count = history_push(h, head, count, 0.1 * i, float(i), 0.0, 0.0)
    assert count == 8 and history_at(h, head, count, 0.0)[0] == 12.0


@given(st.lists(st.booleans(), min_size=30, max_size=300), st.floats(0.0, 0.25))
def test_history_at_is_indexed_by_time_whatever_the_missed_samples(missed, lag_s):
    """Samples of a motion x = 2 t at 1 kHz with arbitrary ticks missed: the position T seconds
    back is 2 (t - T) as long as that time lies inside the samples held."""
    h = new_history(400)
    head, count, t = -1, 0, 0.0
    times = []
    for k, miss in enumerate(missed):
        t = 0.001 * k
        if miss and k not in (0, len(missed) - 1):
            continue
        head, count = history_push(h, head, count, t, 2.0 * t, 0.0, -t)
        times.append(t)
    target = max(t - lag_s, times[0])
    x, _, z = history_at(h, head, count, target)
    assert math.isclose(x, 2.0 * target, abs_tol=1e-12) and math.isclose(z, -target, abs_tol=1e-12)


@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 0.2))
def test_shift_formula_is_clipped_normal_motion(sx, sy, sz, limit):
    sig = shift_formula(sx, sy, sz, 0.0, 0.0, 1.0, limit)
    assert 0.0 <= sig <= limit
    assert math.isclose(sig, min(max(-sz, 0.0), limit))


def test_constant_velocity_shift_is_v_times_delay():
    # Eq. (4) for constant velocity: x_shift = v * Td
    v, td = 0.2, 0.2
    assert math.isclose(shift_formula(0, 0, -v * td, 0, 0, 1, 1.0), 0.04)
    assert shift_formula(0, 0, -v * td, 0, 0, 1, 0.03) == 0.03
    assert shift_formula(0, 0, -v * td, 0, 0, 1, 0.0) == 0.0  # x_limit = 0 is MMT
    assert shift_formula(0, 0, math.nan, 0, 0, 1, 0.05) == 0.0


def test_tangential_offset_is_the_tangential_motion():
    # the map is read under the slave: the whole tangential part, beyond the shift limit too
    assert tangential_offset(0.3, 0.4, -0.1, 0, 0, 1, 0.05) == (0.3, 0.4, 0.0)
    assert tangential_offset(0.01, 0.0, -0.1, 0, 0, 1, 0.05) == (0.01, 0.0, 0.0)
    assert tangential_offset(0.3, 0.4, -0.1, 0, 0, 1, 0.0) == (0.0, 0.0, 0.0)  # MMT: at the master
    assert tangential_offset(math.nan, 0.0, 0.0, 0, 0, 1, 0.05) == (0.0, 0.0, 0.0)


def test_contact_rules():
    # rule 3: in contact the shift is frozen whatever the formula says
    assert apply_contact_rules(0.0, 0.04, True, 0.0, -0.05) == 0.04
    # rule 1: free motion, master far above: the formula
    assert apply_contact_rules(0.03, 0.01, False, 0.0, 0.05) == 0.03
    # rule 2: the plane may not rise above the master's previous position (h = -2 cm)
    assert apply_contact_rules(0.0, 0.04, False, 0.0, -0.02) == 0.02
    # a new plane estimate 3 cm up, master 1 cm above the old plane: the shift does not grow
    # to hide it (the model changed, not the shift), so x_limit = 0 stays MMT
    assert apply_contact_rules(0.0, 0.0, False, 0.03, 0.01) == 0.0
    assert apply_contact_rules(0.01, 0.015, False, 0.03, 0.01) == 0.015  # neither grows nor falls


def _history_at_bisect(hist, head, count, t_s):
    """The plain binary search over the whole ring (the reference for ``history_at``)."""
    n = hist.shape[0]
    if count == 0:
        return 0.0, 0.0, 0.0
    if t_s >= hist[head, 3]:
        return tuple(hist[head, :3])
    old = (head - count + 1) % n
    if t_s <= hist[old, 3]:
        return tuple(hist[old, :3])
    lo, hi = 0, count - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if hist[(head - mid) % n, 3] > t_s:
            lo = mid
        else:
            hi = mid
    a, b = (head - lo) % n, (head - hi) % n
    ta, tb = hist[a, 3], hist[b, 3]
    if not (ta > tb):
        return tuple(hist[b, :3])
    f = (ta - t_s) / (ta - tb)
    return tuple(hist[a, :3] + f * (hist[b, :3] - hist[a, :3]))


@given(st.integers(2, 40), st.integers(1, 120), st.lists(st.sampled_from([0.0, 0.001, 0.001, 0.001, 0.003, 0.05]),
                                                          min_size=120, max_size=120),
       st.lists(st.floats(-0.2, 0.3), min_size=1, max_size=20))
def test_history_at_equals_a_plain_binary_search(n, pushes, steps, queries):
    """Regular, irregular (missed ticks) and repeated sample times, wrapped rings: the search
    started from the predicted age finds the same pair as a plain bisection, bit for bit."""
    h = new_history(n)
    head, count, t = -1, 0, 0.0
    for i in range(pushes):
        t += steps[i]
        head, count = history_push(h, head, count, t, math.sin(i), float(i), -0.5 * i)
    for q in queries:
        t_s = t - q
        assert history_at(h, head, count, t_s) == _history_at_bisect(h, head, count, t_s)


@given(st.integers(2, 40), st.integers(1, 120), st.lists(st.sampled_from([0.0, 0.001, 0.001, 0.001, 0.003, 0.05]),
                                                          min_size=120, max_size=120),
       st.lists(st.tuples(st.floats(-0.2, 0.3), st.integers(-3, 45)), min_size=1, max_size=20))
def test_history_lookup_finds_the_same_pair_from_any_hint(n, pushes, steps, queries):
    """Started from any hint (right, off by some samples, out of the ring), the lookup gives the
    plain bisection's position bit for bit, and the age of the pair's newer sample: the hint
    for the next lookup."""
    h = new_history(n)
    head, count, t = -1, 0, 0.0
    for i in range(pushes):
        t += steps[i]
        head, count = history_push(h, head, count, t, math.sin(i), float(i), -0.5 * i)
    for q, hint in queries:
        t_s = t - q
        x, y, z, age = history_lookup(h, head, count, t_s, hint)
        assert (x, y, z) == _history_at_bisect(h, head, count, t_s)
        if age >= 0:  # not clamped: the sample at ``age`` is newer than t_s, the next one not
            assert h[(head - age) % n, 3] > t_s >= h[(head - age - 1) % n, 3]
            assert history_lookup(h, head, count, t_s, age) == (x, y, z, age)
