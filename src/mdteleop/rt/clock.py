"""Offset between the two stations' clocks, for the TOP's command-age check.

Each station runs on its own monotonic clock (seconds since its loop started), so a
command's send time ``t_send`` (OP clock) and the TOP's receive time ``t_recv`` (TOP
clock) differ by the clock offset plus the forward delay:
``t_recv - t_send = offset + T_f``. With the round trip ``rtt = T_f + T_b`` measured
independently of the offset (link heartbeats, each side timing its own clock), the
NTP-style estimate is

    offset ≈ min(t_recv - t_send) - min(rtt) / 2

over a sliding window. The minima remove queueing and scheduling jitter; the remaining
error is ``(T_f - T_b) / 2`` of the fastest packets, at most ``min(rtt) / 2``
(:attr:`ClockOffsetEstimator.uncertainty_s`): exact for symmetric paths, and well below
the command-age limit (2.5 s by default) for any path the runtime is meant for. The
window (10 s of 1 s buckets) lets the estimate follow the drift of two crystal clocks
(tens of ppm, i.e. well below 1 ms per 10 s).

With the offset the TOP compares a command's age ``t_recv - (t_send + offset)`` (the
forward delay, plus the estimate's error) with ``max_cmd_age_s``; until the estimate
exists (``valid`` False) the age check is off and only the sequence-number and
watchdog checks apply.
"""

from __future__ import annotations

import math


class ClockOffsetEstimator:
    """Windowed minimum estimator of ``t_peer_to_local = t_local - t_peer`` [s].

    ``window_s`` [s] span of samples kept, in buckets of ``bucket_s`` [s]; the estimate
    is valid after ``min_samples`` one-way samples and at least one round-trip sample.
    Times are the local station clock [s].
    """

    def __init__(self, window_s: float = 10.0, bucket_s: float = 1.0, min_samples: int = 20) -> None:
        if not (bucket_s > 0 and window_s >= bucket_s):
            raise ValueError(f"need window_s={window_s} >= bucket_s={bucket_s} > 0")
        if min_samples < 1:
            raise ValueError(f"min_samples={min_samples} must be >= 1")
        self.window_s = float(window_s)
        self.bucket_s = float(bucket_s)
        self.min_samples = int(min_samples)
        self.reset()

    def reset(self) -> None:
        """Forget every sample (a new peer session has a new clock)."""
        self._ow: dict[int, float] = {}  # bucket -> min one-way difference [s]
        self._rtt: dict[int, float] = {}  # bucket -> min round trip [s]
        self.samples = 0
        self.rtt_samples = 0

    def _bucket(self, t_s: float) -> int:
        return int(math.floor(t_s / self.bucket_s))

    def _expire(self, b: int) -> None:
        keep = int(math.ceil(self.window_s / self.bucket_s))
        for d in (self._ow, self._rtt):
            if len(d) > keep:
                for old in [k for k in d if k <= b - keep]:
                    del d[old]

    def add_one_way(self, t_local_s: float, t_peer_send_s: float) -> None:
        """A datagram sent at peer time ``t_peer_send_s`` was received at local time ``t_local_s``."""
        diff = t_local_s - t_peer_send_s
        if math.isfinite(diff):
            self.add_one_way_min(t_local_s, diff, 1)

    def add_one_way_min(self, t_local_s: float, diff_min_s: float, n: int) -> None:
        """``n`` one-way samples received at the same local time ``t_local_s`` [s], the smallest
        (finite) ``t_local - t_peer_send`` of them ``diff_min_s`` [s]: the same as ``n`` calls of
        :meth:`add_one_way` (one bucket, one minimum), for the TOP's compiled tick, which gathers
        the samples of a tick's commands."""
        b = self._bucket(t_local_s)
        cur = self._ow.get(b)
        if cur is None or diff_min_s < cur:
            self._ow[b] = diff_min_s
            self._expire(b)
        self.samples += n

    def count_one_way(self, n: int) -> None:
        """``n`` one-way samples none of which is below the minimum of its bucket: only counted (what
        :meth:`add_one_way` does with such a sample)."""
        self.samples += n

    def one_way_min(self, t_local_s: float) -> float:
        """The smallest one-way difference [s] of the bucket of ``t_local_s`` [s] (inf: none)."""
        return self._ow.get(self._bucket(t_local_s), math.inf)

    def add_rtt(self, t_local_s: float, rtt_s: float) -> None:
        """A round-trip sample [s] measured at local time ``t_local_s``."""
        if not (math.isfinite(rtt_s) and rtt_s >= 0.0):
            return
        b = self._bucket(t_local_s)
        cur = self._rtt.get(b)
        if cur is None or rtt_s < cur:
            self._rtt[b] = rtt_s
            self._expire(b)
        self.rtt_samples += 1

    @property
    def valid(self) -> bool:
        return self.samples >= self.min_samples and self.rtt_samples >= 1 and bool(self._ow) and bool(self._rtt)

    @property
    def min_rtt_s(self) -> float:
        """Smallest round trip in the window [s] (NaN before any)."""
        return min(self._rtt.values()) if self._rtt else math.nan

    @property
    def offset_s(self) -> float:
        """Estimated ``t_local - t_peer`` [s] (NaN while not :attr:`valid`)."""
        if not self.valid:
            return math.nan
        return min(self._ow.values()) - 0.5 * self.min_rtt_s

    @property
    def uncertainty_s(self) -> float:
        """Bound of the estimate's error [s]: half the smallest round trip."""
        return 0.5 * self.min_rtt_s if self._rtt else math.nan
