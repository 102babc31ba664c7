"""The DATA row encoder of :mod:`mdteleop.net.protocol`, compiled (numba).

A station seals its rows every control tick (250 µs at 4 kHz); the encoding in Python cost
about 1.2 µs per row (the checks and the trailing-zero cut per row), compiled it is one call
of about 0.2 µs for all rows. :func:`encode_rows_kernel` is the one DATA encoder
(``protocol._encode_rows_into`` calls it and turns its error code into the one-line
``ValueError``). The wire format is ``docs/protocol.md`` section 3: a row count byte, then
per row ``type (u8) | n (u8) | n float64`` (fields 1..n, little-endian; trailing fields
that are exactly +0.0 left out, at least ``seq`` and ``t_send``).

Both signatures (contiguous writable rows, and rows of any layout) are compiled when the
module is imported (from the on-disk cache, :mod:`mdteleop._jitcache`), never inside a loop.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from numba import njit, types

from mdteleop.core.messages import F_T_SEND, MESSAGE_CLASSES, MSG_LEN

ROW_TYPES = tuple(sorted(MESSAGE_CLASSES))  # the message types a row may carry
ERR_NON_FINITE, ERR_TYPE, ERR_SEQ = 1, 2, 3  # error codes, see encode_rows_kernel
SEQ_LIMIT = 2.0**53  # sequence numbers are integers below this (exact in float64)
_LITTLE = sys.byteorder == "little"  # a float64's bytes in memory are the wire's ("<d")

_BUF = types.Array(types.uint8, 1, "C")
# the stations' rows (contiguous, writable: an exact match), and any other float64 rows (numba
# converts every layout and a writable array to read-only any-layout; two any-layout versions
# would be ambiguous for a writable strided array)
_SIGNATURES = [types.int64(_BUF, types.Array(types.float64, 2, "C")),
               types.int64(_BUF, types.Array(types.float64, 2, "A", readonly=True))]


@njit(_SIGNATURES, cache=True)
def encode_rows_kernel(buf, rows):
    """Write the DATA payload of ``rows`` (float64, shape (n, MSG_LEN), n >= 1) to ``buf``
    (uint8, at least ``1 + n * (2 + 8 * (MSG_LEN - 1))`` bytes); returns its length [bytes].

    A row that cannot be sent returns ``-(code + 4 * (field + MSG_LEN * row))`` instead, with
    ``code`` ERR_NON_FINITE (NaN/Inf in that field), ERR_TYPE (field 0 not one of
    :data:`ROW_TYPES`) or ERR_SEQ (field 1 not an integer in 0..2^53); ``buf`` holds garbage
    then. Fields are checked and written as they are: the bytes sent are the row's bits."""
    n_rows = rows.shape[0]
    buf[0] = n_rows
    off = 1
    for i in range(n_rows):
        for j in range(MSG_LEN):
            if not math.isfinite(rows[i, j]):
                return -(ERR_NON_FINITE + 4 * (j + MSG_LEN * i))
        t = rows[i, 0]
        known = False
        for k in ROW_TYPES:
            if t == k:
                known = True
        if not known:
            return -(ERR_TYPE + 4 * MSG_LEN * i)
        seq = rows[i, 1]
        if seq < 0.0 or seq >= SEQ_LIMIT or seq != math.floor(seq):
            return -(ERR_SEQ + 4 * (1 + MSG_LEN * i))
        # the last field that is not +0.0 (the all-zero bit pattern; -0.0 has its sign bit set
        # and is kept); fields 1..n are sent, seq and t_send always
        n = F_T_SEND
        for j in range(MSG_LEN - 1, F_T_SEND, -1):
            v = rows[i, j]
            if v != 0.0 or math.copysign(1.0, v) < 0.0:
                n = j
                break
        buf[off] = np.uint8(t)
        buf[off + 1] = n
        raw = rows[i, 1 : n + 1].copy().view(np.uint8)  # a contiguous copy: its bytes, aligned
        off += 2
        for b in range(8 * n):
            buf[off + b] = raw[b if _LITTLE else (b & ~7) + 7 - (b & 7)]
        off += 8 * n
    return off
