"""Structured records for state and parameters of compiled code.

Station and simulator state and parameters are numpy structured arrays of length 1
(``rec[0].field`` in compiled code): named fields, one contiguous block of memory, no
per-tick allocation, and cheap to pass into numba-compiled functions (about 0.3 µs per
call from Python). ``make_record`` fills one from keyword values with a clear error for
unknown names.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def make_dtype(spec: list[tuple[str, str]]) -> np.dtype:
    """A packed structured dtype from (name, 'f8' | 'i8') pairs."""
    return np.dtype(spec)


def make_record(dtype: np.dtype, values: Mapping[str, float] | None = None, **kw: float) -> np.ndarray:
    """A length-1 structured array of ``dtype``, zeroed, with the given fields set."""
    rec = np.zeros(1, dtype=dtype)
    merged = dict(values or {})
    merged.update(kw)
    for name in merged:
        if name not in dtype.fields:
            raise KeyError(f"unknown field {name!r} for record with fields {', '.join(dtype.names)}")
    if merged:  # one assignment of all fields (in field order), each cast as its own assignment would
        rec[0] = tuple(merged.get(name, 0) for name in dtype.names)
    return rec


def record_to_dict(rec: np.ndarray) -> dict[str, float | int]:
    """Plain dict of a length-1 record (Python scalars)."""
    r = rec[0]
    return {n: r[n].item() for n in rec.dtype.names}
