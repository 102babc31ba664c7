"""Index arithmetic of ring buffers without integer division.

A ring position steps forward by one, or looks back by less than the ring's length, so
its wrap is one comparison. ``%`` on a signed integer compiles to an integer division
(tens of cycles) plus a sign fix-up, and the simulator's tick ran about twenty of them.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, error_model="numpy", inline="always")
def ring_next(i: int, n: int) -> int:
    """The position after ``i`` (``-1 <= i < n``) in a ring of ``n``: ``(i + 1) % n``."""
    i += 1
    return 0 if i >= n else i


@njit(cache=True, error_model="numpy", inline="always")
def ring_wrap(i: int, n: int) -> int:
    """``i % n`` for ``-n <= i < n``: a position up to one turn behind, wrapped into the ring."""
    return i + n if i < 0 else i
