"""Structured records for state and parameters of compiled code.

Station and simulator state and parameters are numpy structured arrays of length 1
(``rec[0].field`` in compiled code): named fields, one contiguous block of memory, no
per-tick allocation, and cheap to pass into numba-compiled functions (about 0.3 µs per
call from Python). ``make_record`` fills one from keyword values with a clear error for
unknown names.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping

import numpy as np

_PACKERS: dict[np.dtype, struct.Struct | None] = {}


def _packer(dtype: np.dtype) -> struct.Struct | None:
    """A ``struct`` layout equal to ``dtype``'s bytes (packed little-endian f8/i8 fields), or None."""
    if dtype not in _PACKERS:
        codes = {"<f8": "d", "<i8": "q"}
        f = dtype.fields
        ok = (dtype.names is not None and all(f[n][0].str in codes for n in dtype.names)
              and all(f[n][1] == 8 * i for i, n in enumerate(dtype.names)) and dtype.itemsize == 8 * len(dtype.names))
        _PACKERS[dtype] = struct.Struct("<" + "".join(codes[f[n][0].str] for n in dtype.names)) if ok else None
    return _PACKERS[dtype]


def make_dtype(spec: list[tuple[str, str]]) -> np.dtype:
    """A packed structured dtype from (name, 'f8' | 'i8') pairs."""
    return np.dtype(spec)


def make_record(dtype: np.dtype, values: Mapping[str, float] | None = None, **kw: float) -> np.ndarray:
    """A length-1 structured array of ``dtype``, zeroed, with the given fields set."""
    # a zeroed bytearray viewed as the record: ~0.4 µs, where np.zeros of a structured dtype
    # takes ~3 µs (it inspects every field), and a simulated trial builds sixteen records;
    # the array is writeable and typed by numba exactly as np.zeros' would be
    merged = {**values, **kw} if values else kw
    if merged and not merged.keys() <= dtype.fields.keys():
        name = next(n for n in merged if n not in dtype.fields)
        raise KeyError(f"unknown field {name!r} for record with fields {', '.join(dtype.names)}")
    many = len(merged) * 4 >= len(dtype.names)  # a quarter of the fields or more
    packer = _packer(dtype) if many else None
    if packer is not None:
        # many fields: packed by struct into the record's bytes (~2 µs for 41 fields, half of
        # numpy's tuple assignment); a value struct does not take as the field's type (a float
        # for an integer field, which numpy casts) takes numpy's path below, so the bytes are
        # always those numpy's assignment gives (tests/core/test_records.py)
        try:
            return np.frombuffer(bytearray(packer.pack(*[merged.get(n, 0) for n in dtype.names])), dtype=dtype)
        except (struct.error, TypeError, OverflowError, ValueError):
            pass
    rec = np.frombuffer(bytearray(dtype.itemsize), dtype=dtype)
    if merged:
        if not many:  # a few fields (state records): one by one, ~0.25 µs each
            for name, value in merged.items():
                rec[name] = value
        else:  # one assignment of all fields (in field order), each cast as its own assignment would
            rec[0] = tuple(merged.get(name, 0) for name in dtype.names)
    return rec


def copy_record(template: np.ndarray) -> np.ndarray:
    """A new record holding ``template``'s bytes (~0.5 µs): for a record that is the same for
    many trials, built once by ``make_record`` (4-7 µs for 20-47 fields) and copied after."""
    # through bytes: ``bytearray(template)`` itself would go through the buffer protocol, which
    # spells out the structured format field by field (~4 µs), and ``template.copy()`` copies
    # field by field (~14 µs)
    return np.frombuffer(bytearray(template.tobytes()), dtype=template.dtype)


def record_to_dict(rec: np.ndarray) -> dict[str, float | int]:
    """Plain dict of a length-1 record (Python scalars)."""
    r = rec[0]
    return {n: r[n].item() for n in rec.dtype.names}
