"""The DATA row encoder and decoder of :mod:`mdteleop.net.protocol`, compiled (numba).

A station seals and opens rows every control tick (250 µs at 4 kHz); in Python each cost
about 1-1.2 µs per row (the checks, the trailing-zero cut, packing), compiled it is one call
of about 0.2-0.6 µs for all rows. :func:`encode_rows_kernel` is the one DATA encoder
(``protocol._encode_rows_into`` calls it and turns its error code into the one-line
``ValueError``), :func:`decode_rows_kernel` the one decoder (``protocol.decode_rows``,
which turns its code into the :class:`~mdteleop.net.protocol.DecodeError`). The wire
format is ``docs/protocol.md`` section 3: a row count byte, then per row
``type (u8) | n (u8) | n float64`` (fields 1..n, little-endian; trailing fields that are
exactly +0.0 left out, at least ``seq`` and ``t_send``).

Every signature (the encoder's two: contiguous writable rows, and rows of any layout; the
decoder's one) is compiled when the module is imported (from the on-disk cache,
:mod:`mdteleop._jitcache`), never inside a loop.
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


@njit(cache=True, inline="always")
def _known_type(t) -> bool:
    """``t`` (a row's field 0, or its wire byte) is one of :data:`ROW_TYPES`."""
    for k in ROW_TYPES:
        if t == k:
            return True
    return False


@njit(cache=True, inline="always")
def _valid_seq(seq: float) -> bool:
    """``seq`` is a sequence number: an integer in 0..2^53."""
    return 0.0 <= seq < SEQ_LIMIT and seq == math.floor(seq)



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
        if not _known_type(t):
            return -(ERR_TYPE + 4 * MSG_LEN * i)
        if not _valid_seq(rows[i, 1]):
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


# decode_rows_kernel's error codes (what protocol._decode_error names)
DEC_HEAD_TRUNCATED, DEC_TYPE, DEC_COUNT, DEC_FIELDS_TRUNCATED, DEC_NON_FINITE, DEC_SEQ, DEC_TRAILING = 1, 2, 3, 4, 5, 6, 7
_DEC_SIGNATURE = types.int64(types.Array(types.uint8, 1, "C", readonly=True), types.Array(types.float64, 2, "C"))


@njit(_DEC_SIGNATURE, cache=True)
def decode_rows_kernel(payload, out):
    """Decode the rows of the DATA ``payload`` (uint8, the whole payload, its row count byte
    already checked) into ``out`` (float64, zeroed, shape (row count, MSG_LEN)); returns 0.

    A malformed payload returns ``-(code + 8 * (row + 16 * (field + 16 * offset)))`` instead,
    ``code`` one of the ``DEC_*`` constants, ``offset`` the byte where the bad row head or
    field starts (the end of the rows for DEC_TRAILING); ``out`` holds garbage then. The
    checks, in order per row: head complete, known type, field count in 2..MSG_LEN-1, fields
    complete, every field finite, sequence number an integer in 0..2^53; then no trailing
    bytes. Values are copied bit for bit (dropped trailing fields stay +0.0)."""
    size = payload.shape[0]
    off = 1
    for i in range(out.shape[0]):
        if off + 2 > size:
            return -(DEC_HEAD_TRUNCATED + 8 * (i + 16 * 16 * off))
        t = payload[off]
        n = payload[off + 1]
        if not _known_type(t):
            return -(DEC_TYPE + 8 * (i + 16 * 16 * off))
        if n < F_T_SEND or n > MSG_LEN - 1:
            return -(DEC_COUNT + 8 * (i + 16 * 16 * off))
        start = off + 2
        if start + 8 * n > size:
            return -(DEC_FIELDS_TRUNCATED + 8 * (i + 16 * 16 * off))
        vals = np.empty(n, np.float64)
        raw = vals.view(np.uint8)
        for b in range(8 * n):
            raw[b if _LITTLE else (b & ~7) + 7 - (b & 7)] = payload[start + b]
        for j in range(n):
            if not math.isfinite(vals[j]):
                return -(DEC_NON_FINITE + 8 * (i + 16 * (j + 1 + 16 * (start + 8 * j))))
        if not _valid_seq(vals[0]):
            return -(DEC_SEQ + 8 * (i + 16 * (1 + 16 * start)))
        out[i, 0] = t
        out[i, 1 : n + 1] = vals
        off = start + 8 * n
    if off != size:
        return -(DEC_TRAILING + 8 * 16 * 16 * off)
    return 0
