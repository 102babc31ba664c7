"""Simulated network channel for one stream in one direction (SPEC §4).

Delay, jitter (Gaussian, with or without reordering), loss (independent Bernoulli or
bursty Gilbert-Elliott), duplication; all draws from the channel's own seeded random
stream (a ``numpy.random.Generator`` or a ``sim.rng`` stream state), so the same seed
gives the same run.

Implementation: a timing wheel of ``W`` slots (one per tick, ``W`` a power of two larger
than the longest delay in ticks, so a tick's slot is ``tick & (W - 1)``) with up to ``B``
packets per slot; sending and delivering are O(1) per packet. A packet is delivered one tick after it is sent at the earliest: the
runner delivers a tick's packets before that tick's sends, so a delay below one tick
(``delay_s = 0``, or a large negative jitter draw) is one tick.

Without reordering the link is FIFO: a packet is never delivered before one sent earlier
(its delivery tick is at least the previous one's). The delivered delays are then the
running maximum of the jittered ones, so their mean lies above the configured delay and
their spread below the configured std (e.g. about +4.6 ms and 3.2 ms for 5 ms of jitter
on a 1 kHz stream): a FIFO link cannot deliver Gaussian jitter. ``reorder=True`` gives
the configured Gaussian delays, with overtaking.

A packet due in a full slot goes to the next slot with room (later, never earlier, so
the FIFO order holds); only when no slot of the wheel has room is it dropped, counted as
``overflow``. Counters: ``sent`` (packets handed to the channel), ``lost`` (random loss),
``duplicated`` (extra copies made), ``delivered`` (copies delivered, duplicates
included), ``overflow`` (dropped for want of room, in the wheel or the inbox).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mdteleop.core.messages import MSG_LEN
from mdteleop.core.records import copy_record, make_record
from mdteleop.sim.rng import draw_normal, draw_random

CHANNEL_PARAMS = np.dtype([
    ("delay_ticks", "f8"),  # base one-way delay [ticks]
    ("jitter_ticks", "f8"),  # std of the Gaussian jitter [ticks]
    ("reorder", "i8"),  # 1: jittered packets may overtake, 0: FIFO
    ("loss", "f8"),  # independent loss probability (good state of the burst model)
    ("burst", "i8"),  # 1: Gilbert-Elliott bursty loss
    ("p_good_bad", "f8"), ("p_bad_good", "f8"), ("loss_bad", "f8"),
    ("duplicate", "f8"),  # duplication probability
])

CHANNEL_STATE = np.dtype([
    ("last_deliver", "i8"), ("bad", "i8"),
    ("sent", "i8"), ("delivered", "i8"), ("lost", "i8"), ("duplicated", "i8"), ("overflow", "i8"),
])


_CHANNEL_STATE0 = make_record(CHANNEL_STATE, last_deliver=-1)  # a new channel's state, copied per channel


def wheel_size(params: np.ndarray) -> int:
    """Slots needed for the delay and 8 sigma of jitter, as a power of two."""
    q = params[0]
    need = int(math.ceil(q["delay_ticks"] + 8.0 * q["jitter_ticks"])) + 4
    w = 16
    while w < need:
        w *= 2
    return w


class ChannelBuffers:
    """The arrays of one channel: params, state, wheel (W, B, MSG_LEN), counts (W,);
    ``W`` from :func:`wheel_size`, a power of two."""

    def __init__(self, params: np.ndarray, slot_capacity: int = 8):
        self.p = params
        self.st = copy_record(_CHANNEL_STATE0)
        w = wheel_size(params)
        # not zeroed: a slot's rows are read only below its count, after they were written
        # (zeroing 16-128 KB per channel was ~5 µs of each trial's set-up per channel)
        self.wheel = np.empty((w, slot_capacity, MSG_LEN))
        self.count = np.zeros(w, dtype=np.int64)


def channel_params(delay_s: float, dt_s: float, jitter_s: float = 0.0, reorder: bool = False,
                   loss: float = 0.0, duplicate: float = 0.0, burst: bool = False,
                   burst_len: float = 5.0) -> np.ndarray:
    """Parameters in SI; a bursty channel keeps the mean loss ``loss`` with mean burst
    length ``burst_len`` packets (Gilbert-Elliott with loss 1 in the bad state)."""
    p = make_record(CHANNEL_PARAMS, delay_ticks=delay_s / dt_s, jitter_ticks=jitter_s / dt_s,
                    reorder=int(reorder), loss=loss, duplicate=duplicate, burst=int(burst))
    if burst and loss > 0.0:
        p_bg = 1.0 / max(burst_len, 1.0)
        # stationary P(bad) = p_gb / (p_gb + p_bg) = loss
        p_gb = loss * p_bg / max(1.0 - loss, 1e-9)
        p[0]["p_good_bad"] = min(p_gb, 1.0)
        p[0]["p_bad_good"] = p_bg
        p[0]["loss_bad"] = 1.0
        p[0]["loss"] = 0.0
    return p


@njit(cache=True, error_model="numpy", inline="always")
def _place(st, wheel, count, at_tick: int, last_tick: int) -> tuple[int, int, int]:
    """A place for one packet in the slot of ``at_tick``, or of the first later tick up to
    ``last_tick`` with room: returns (tick used, slot, row), the slot's count taken (the row is
    the caller's to write); row -1 when no slot has room (``overflow`` counted)."""
    mask = wheel.shape[0] - 1  # ticks are >= 0 and the wheel a power of two: tick % W
    for k in range(last_tick - at_tick + 1):  # a full slot spills into the next one (later: FIFO holds)
        slot = (at_tick + k) & mask
        c = count[slot]
        if c < wheel.shape[1]:
            count[slot] = c + 1
            return at_tick + k, slot, c
    st[0].overflow += 1
    return at_tick, 0, -1


@njit(cache=True, error_model="numpy", inline="always")
def channel_reserve(p, st, wheel, count, rng, tick: int) -> tuple[int, int, int, int]:
    """Send a packet at ``tick`` whose row is written afterwards: the channel's draws (loss,
    duplication, jitter) and counters as :func:`channel_send`, and returns where its copies
    go, (slot, row, slot of the duplicate, its row), the packet being ``wheel[slot, row]``;
    row -1: no copy (lost, or no room). The rows reserved are delivered only at a later tick
    (at least ``tick + 1``), so the caller writes them in place before any delivery, and a
    station writes its message straight into the wheel, with no copy through an outbox.
    """
    q = p[0]
    s = st[0]
    s.sent += 1
    # loss
    if q.burst != 0:
        u = draw_random(rng)
        if s.bad != 0:
            if u < q.p_bad_good:
                s.bad = 0
        elif u < q.p_good_bad:
            s.bad = 1
        pl = q.loss_bad if s.bad != 0 else q.loss
    else:
        pl = q.loss
    if pl > 0.0 and draw_random(rng) < pl:
        s.lost += 1
        return 0, -1, 0, -1
    copies = 1
    if q.duplicate > 0.0 and draw_random(rng) < q.duplicate:
        copies = 2
        s.duplicated += 1
    w = wheel.shape[0]
    slot0, row0, slot1, row1 = 0, -1, 0, -1
    for n in range(copies):
        dl = q.delay_ticks
        if q.jitter_ticks > 0.0:
            dl += q.jitter_ticks * draw_normal(rng)
        d_int = int(math.floor(dl + 0.5))
        if d_int < 1:
            d_int = 1  # this tick's slot was delivered already: the next tick at the earliest
        if d_int > w - 2:
            d_int = w - 2
        at = tick + d_int
        if q.reorder == 0 and at < s.last_deliver:
            at = s.last_deliver
        # tick + w - 1 is the last tick whose slot is not delivered before it comes round
        at, slot, row = _place(st, wheel, count, at, tick + w - 1)
        if n == 0:
            slot0, row0 = slot, row
        else:
            slot1, row1 = slot, row
        if at > s.last_deliver:
            s.last_deliver = at
    return slot0, row0, slot1, row1


@njit(cache=True, error_model="numpy", inline="always")
def channel_send(p, st, wheel, count, rng, tick: int, src: np.ndarray, i: int) -> None:
    """Send row ``src[i]`` at ``tick``; it is delivered at tick + delay (+ jitter) unless lost
    (:func:`channel_reserve`, then the row copied into its places)."""
    slot0, row0, slot1, row1 = channel_reserve(p, st, wheel, count, rng, tick)
    # rows are addressed as (array, index), never as views: a view costs a reference count
    # increment and decrement per packet in compiled code
    if row0 >= 0:
        for j in range(wheel.shape[2]):
            wheel[slot0, row0, j] = src[i, j]
    if row1 >= 0:
        for j in range(wheel.shape[2]):
            wheel[slot1, row1, j] = src[i, j]


@njit(cache=True, error_model="numpy", inline="always")
def channel_take(st, wheel, count, tick: int) -> tuple[int, int]:
    """The packets due at ``tick``, read in place: returns (slot, n), the packets being rows
    ``wheel[slot, :n]``, counted as delivered and their slot emptied.

    The rows stay valid until the end of ``tick``: a send at ``tick`` or later enqueues at
    ``tick + 1`` to ``tick + W - 1`` at the latest (:func:`channel_send`), never in this slot,
    so a station may read them where they lie, with no copy into an inbox.
    """
    slot = tick & (wheel.shape[0] - 1)  # tick % W (see _place)
    c = count[slot]
    count[slot] = 0
    st[0].delivered += c
    return slot, c


@njit(cache=True, error_model="numpy", inline="always")
def channel_deliver(st, wheel, count, tick: int, inbox: np.ndarray, n_in: int) -> int:
    """Move the packets due at ``tick`` to ``inbox`` from row ``n_in``; returns the new count
    (a packet beyond the inbox's capacity is counted as ``overflow``)."""
    slot, c = channel_take(st, wheel, count, tick)
    for i in range(c):
        if n_in >= inbox.shape[0]:
            st[0].overflow += 1
            continue
        for j in range(wheel.shape[2]):
            inbox[n_in, j] = wheel[slot, i, j]
        n_in += 1
    return n_in
