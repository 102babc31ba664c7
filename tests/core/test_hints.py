import math

import numpy as np
from numba import njit

from mdteleop.core.hints import scale_to_limit


@njit(error_model="numpy")
def _compiled(f, m, f_max):
    out = np.empty_like(f)
    for i in range(f.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = scale_to_limit(f[i, 0], f[i, 1], f[i, 2], m[i], f_max[i])
    return out


def test_scale_to_limit_is_the_plain_limit_bit_for_bit():
    """The compiled branch gives what ``if m > f_max: f *= f_max / m`` gives, bit for bit, at,
    below and above the limit and for non-finite values."""
    rng = np.random.default_rng(0)
    f = rng.normal(size=(2000, 3)) * 10.0 ** rng.integers(-3, 4, size=(2000, 1))
    m = np.sqrt((f * f).sum(axis=1))
    f_max = m * rng.choice([0.5, 1.0, 2.0, np.nextafter(1.0, 0.0)], size=2000)
    f_max[:5] = [math.inf, math.nan, 0.0, -1.0, 1e-300]
    m[5:8] = [math.nan, math.inf, 0.0]
    got = _compiled(f, m, f_max)
    for i in range(f.shape[0]):
        want = f[i].copy()
        if m[i] > f_max[i]:
            s = f_max[i] / m[i]
            want = want * s
        assert got[i].tobytes() == want.tobytes(), (f[i], m[i], f_max[i])
        assert scale_to_limit(*f[i], m[i], f_max[i]) == tuple(want) or np.isnan(want).any()
    assert np.any(got != f) and np.any(got == f)  # both branches ran
