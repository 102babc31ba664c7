"""make_record: the bytes numpy's own assignment gives, for any mix of field types and values."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mdteleop.core.records import make_dtype, make_record

VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.booleans(),
    st.floats(-1e6, 1e6).map(np.float64),
    st.integers(-1000, 1000).map(np.int64),
)


def reference(dtype: np.dtype, values: dict) -> bytes:
    rec = np.zeros(1, dtype=dtype)
    rec[0] = tuple(values.get(n, 0) for n in dtype.names)
    return rec.tobytes()


@given(st.lists(st.sampled_from(["f8", "i8"]), min_size=1, max_size=12), st.data())
def test_the_record_holds_the_bytes_numpy_assigns(kinds, data):
    dtype = make_dtype([(f"f{i}", k) for i, k in enumerate(kinds)])
    names = data.draw(st.lists(st.sampled_from(dtype.names), unique=True))
    values = {}
    for n in names:
        v = data.draw(VALUES)
        if dtype[n].kind == "i" and isinstance(v, float) and not (math.isfinite(v) and abs(v) < 2**62):
            v = 0.5  # numpy's cast of a non-finite or huge float to int64 is undefined
        values[n] = v
    rec = make_record(dtype, values)
    assert rec.shape == (1,) and rec.dtype == dtype and rec.flags.writeable
    assert rec.tobytes() == reference(dtype, values)


def test_a_float_for_an_integer_field_is_cast_as_numpy_casts():
    dtype = make_dtype([("a", "f8"), ("n", "i8")])
    rec = make_record(dtype, a=1, n=2.7)
    assert rec[0]["a"] == 1.0 and rec[0]["n"] == 2


def test_an_unknown_field_is_named():
    with pytest.raises(KeyError, match="'nope'"):
        make_record(make_dtype([("a", "f8")]), nope=1.0)
