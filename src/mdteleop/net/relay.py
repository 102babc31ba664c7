"""User-space network emulator between the OP and the TOP (the kernel here has no netem).

The relay listens on ``listen``; the first address that sends to it becomes the client
(normally the OP). Datagrams from the client are forwarded to ``to`` (the TOP) through the
*forward* channel; datagrams from ``to`` go back to the client through the *backward*
channel. Each channel applies, per datagram, in this order and from its own seeded random
streams: loss (independent Bernoulli or bursty Gilbert-Elliott), duplication, and a delay
``delay_s + jitter_s * N(0, 1)`` clipped at 0. Without ``reorder`` a datagram is never
released before one that arrived earlier on the same channel (its release time is raised
to the previous one's); with it, jitter may reorder. The relay does not need the key: it
forwards opaque ciphertext.

Single thread: ``select`` over two non-blocking sockets and, per channel, a queue of release
times (``time.perf_counter_ns``): a FIFO in order, a heap with ``reorder``. Arrivals are stamped
by the kernel (``SO_TIMESTAMPNS``), so the relay need not wake up for each of them: it sleeps
until the next release is due (within ``release_slack_s``) and drains what arrived meanwhile in
one batch, watching a socket for arrivals only while one could be due before that (see
:class:`Relay`). Queues are bounded (``max_queue`` datagrams per channel; overflow is dropped
and counted). Seeds: the same seed gives the same loss, duplication and delay decisions for the
same sequence of arriving datagrams, independent of timing.
"""

from __future__ import annotations

import heapq
import math
import random
import select
import socket
import struct
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable, TextIO

from mdteleop.net.address import Address, parse_hostport

MAX_UDP = 65535
RELEASE_SLACK_S = 250e-6  # [s] default lateness allowed to a release (one 4 kHz period), see Relay
MAX_RELEASE_SLACK_S = 1e-3  # [s] its bound: small against any delay worth emulating, one 1 kHz tick
# SCHED_FIFO priority ``mdteleop relay`` asks for: below the stations' (``rt.loop.STATION_PRIORITY``,
# 50). Equal FIFO priorities never preempt each other, so with OP, TOP and relay on one two-core
# machine a station whose deadline came waited for the relay's wake-up (or the other station's tick)
# to end; one step lower, a station's wake-up preempts the relay, which still preempts everything
# not real-time (the log writers, other jobs) and so keeps its release times under load.
RELAY_PRIORITY = 40
# Kernel receive timestamps: SO_TIMESTAMPNS (Linux; Python's socket module does not name it, 35 in
# asm-generic), an SCM_TIMESTAMPNS control message holding a struct timespec on CLOCK_REALTIME.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = struct.Struct("@ll")
_ANC_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
# [ns] longest a socket goes undrained while the relay waits for a release instead of arrivals: the
# datagrams it queues meanwhile (8 at 4 kHz) stay far below a default receive buffer (~200 datagrams)
MAX_UNDRAINED_NS = 2_000_000
_realtime_ns = time.time_ns  # CLOCK_REALTIME, the kernel timestamps' clock (a name, so a test can step it)


@dataclass(frozen=True)
class Impairment:
    """What one direction of the emulated network does to each datagram.

    ``delay_s`` mean one-way delay [s]; ``jitter_s`` standard deviation of the Gaussian
    delay noise [s] (delay clipped at 0); ``loss`` long-run loss probability (0..1);
    ``burst_len`` mean length of a loss burst [datagrams] (None: independent Bernoulli
    loss; otherwise a Gilbert-Elliott chain with loss 1 in the bad state, 0 in the good);
    ``duplicate`` probability (0..1) that a datagram is sent twice (the copy gets its own
    delay sample); ``reorder`` lets jitter reorder datagrams.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    burst_len: float | None = None
    duplicate: float = 0.0
    reorder: bool = False

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}={v} must be a finite value >= 0 s")
        for name in ("loss", "duplicate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v} must be in 0..1")
        if self.loss >= 1.0 and self.burst_len is not None:
            raise ValueError(f"loss={self.loss} with burst_len needs loss < 1")
        if self.burst_len is not None and not (math.isfinite(self.burst_len) and self.burst_len >= 1.0):
            raise ValueError(f"burst_len={self.burst_len} must be >= 1 datagram")


class BernoulliLoss:
    """Independent loss with probability ``p``; ``rng`` a ``random.Random``."""

    def __init__(self, p: float, rng: random.Random) -> None:
        self.p = p
        self.rng = rng

    def lost(self) -> bool:
        return self.p > 0.0 and self.rng.random() < self.p


class GilbertElliottLoss:
    """Two-state Markov loss (Gilbert-Elliott).

    ``p_gb`` good->bad and ``p_bg`` bad->good transition probabilities per datagram,
    ``loss_good``/``loss_bad`` the loss probabilities in each state. The long-run loss is
    ``(p_gb*loss_bad + p_bg*loss_good)/(p_gb + p_bg)``; with ``loss_bad=1, loss_good=0`` the
    mean burst length is ``1/p_bg`` datagrams.
    """

    def __init__(self, p_gb: float, p_bg: float, rng: random.Random, loss_good: float = 0.0, loss_bad: float = 1.0) -> None:
        for name, v in (("p_gb", p_gb), ("p_bg", p_bg), ("loss_good", loss_good), ("loss_bad", loss_bad)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v} must be in 0..1")
        if p_bg <= 0.0:
            raise ValueError(f"p_bg={p_bg} must be > 0 (else the chain never leaves the bad state)")
        self.p_gb, self.p_bg = p_gb, p_bg
        self.loss_good, self.loss_bad = loss_good, loss_bad
        self.rng = rng
        self.bad = False

    @classmethod
    def from_mean(cls, loss: float, burst_len: float, rng: random.Random) -> GilbertElliottLoss:
        """Chain with long-run loss ``loss`` and mean burst length ``burst_len`` [datagrams]."""
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss={loss} must be in 0..1 (exclusive of 1)")
        if burst_len < 1.0:
            raise ValueError(f"burst_len={burst_len} must be >= 1")
        p_bg = 1.0 / burst_len
        p_gb = loss * p_bg / (1.0 - loss)
        if p_gb > 1.0:
            raise ValueError(f"loss={loss} with burst_len={burst_len} needs a good->bad probability {p_gb:.3f} > 1")
        return cls(p_gb, p_bg, rng)

    def lost(self) -> bool:
        r = self.rng.random()
        self.bad = (r >= self.p_bg) if self.bad else (r < self.p_gb)
        p = self.loss_bad if self.bad else self.loss_good
        if p <= 0.0:
            return False
        if p >= 1.0:
            return True
        return self.rng.random() < p


@dataclass
class ChannelStats:
    """Counters of one direction [datagrams]."""

    received: int = 0
    lost: int = 0
    duplicated: int = 0
    overflow: int = 0  # dropped because the queue was full
    sent: int = 0
    send_errors: int = 0
    bytes_sent: int = 0
    max_queue: int = 0  # largest number of datagrams in flight
    delay_sum_s: float = 0.0  # sum of applied delays of released datagrams [s]

    @property
    def mean_delay_s(self) -> float:
        return self.delay_sum_s / self.sent if self.sent else float("nan")


@dataclass
class RelayStats:
    forward: ChannelStats = field(default_factory=ChannelStats)
    backward: ChannelStats = field(default_factory=ChannelStats)
    foreign: int = 0  # datagrams on the listen socket from someone other than the client
    recv_errors: int = 0
    wakeups: int = 0  # returns from the relay's wait (an arrival or a release due): its main cost
    client: Address | None = None

    def as_dict(self) -> dict:
        d = {"forward": asdict(self.forward), "backward": asdict(self.backward)}
        d.update(foreign=self.foreign, recv_errors=self.recv_errors, wakeups=self.wakeups)
        return d

    def summary(self) -> str:
        """Multi-line human-readable counters."""
        lines = []
        for name, c in (("forward", self.forward), ("backward", self.backward)):
            md = c.mean_delay_s
            lines.append(
                f"{name:8s} received {c.received} lost {c.lost} duplicated {c.duplicated} overflow {c.overflow} "
                f"sent {c.sent} send_errors {c.send_errors} max_in_flight {c.max_queue} "
                f"mean_delay {'-' if md != md else f'{md * 1e3:.2f} ms'}"
            )
        lines.append(f"foreign {self.foreign} recv_errors {self.recv_errors} wakeups {self.wakeups}")
        return "\n".join(lines)


class _Channel:
    def __init__(self, imp: Impairment, seed: int, name: str, max_queue: int) -> None:
        self.imp = imp
        self.stats = ChannelStats()
        rl = random.Random(f"mdteleop-relay:{seed}:{name}:loss")
        self.loss = GilbertElliottLoss.from_mean(imp.loss, imp.burst_len, rl) if imp.burst_len is not None else BernoulliLoss(imp.loss, rl)
        self.rng_dup = random.Random(f"mdteleop-relay:{seed}:{name}:duplicate")
        self.rng_delay = random.Random(f"mdteleop-relay:{seed}:{name}:delay")
        self._lossy = imp.loss > 0.0
        self.last_release_ns = 0
        self.max_queue = max_queue
        # the datagrams in flight as (release ns, arrival ns, data): in order their release times never
        # decrease, so a FIFO holds them; with reordering a heap (an order number breaks ties)
        self.queue: deque | list = [] if imp.reorder else deque()
        self._order = 0
        # the earliest a datagram arriving now can be due, after now [ns] (the jitter may take it to 0)
        self.min_delay_ns = 0 if imp.jitter_s > 0.0 else int(round(imp.delay_s * 1e9))

    def next_release_ns(self) -> int | None:
        return self.queue[0][0] if self.queue else None

    def last_due_by_ns(self, limit_ns: int) -> int:
        """The latest release time [ns] in the queue that is at most ``limit_ns`` (0: none).

        In order the queue is sorted and only its first few are looked at; a heap is not, and
        only its first (the earliest) counts.
        """
        q = self.queue
        if not q or q[0][0] > limit_ns:
            return 0
        if self.imp.reorder:
            return q[0][0]
        last = 0
        for item in q:  # type: ignore[union-attr]
            if item[0] > limit_ns:
                break
            last = item[0]
        return last

    def earliest_due_ns(self, now_ns: int) -> int:
        """The earliest release time [ns] a datagram arriving after ``now_ns`` can get."""
        t = now_ns + self.min_delay_ns
        return t if self.imp.reorder or t > self.last_release_ns else self.last_release_ns

    def delay_ns(self) -> int:
        """One delay sample [ns]: ``delay_s + jitter_s * N(0, 1)``, clipped at 0."""
        if self.imp.jitter_s <= 0.0:
            return self.min_delay_ns
        d = self.imp.delay_s + self.imp.jitter_s * self.rng_delay.gauss(0.0, 1.0)
        return int(round(max(0.0, d) * 1e9))

    def admit(self, arrived_ns: int, data: bytes | bytearray) -> None:
        """Queue the copies of a datagram that arrived at ``arrived_ns`` [ns] (none: dropped).

        Loss first, then duplication, then each copy's delay, each from its own stream; a
        random stream is not drawn from where its probability is 0 (the outcome is the same).
        """
        st = self.stats
        st.received += 1
        if self._lossy and self.loss.lost():
            st.lost += 1
            return
        copies = 1
        if self.imp.duplicate > 0.0 and self.rng_dup.random() < self.imp.duplicate:
            copies = 2
            st.duplicated += 1
        q = self.queue
        for _ in range(copies):
            t = arrived_ns + self.delay_ns()
            if self.imp.reorder:
                if len(q) >= self.max_queue:
                    st.overflow += 1
                    continue
                self._order += 1
                heapq.heappush(q, (t, self._order, arrived_ns, data))  # type: ignore[arg-type]
            else:
                if t < self.last_release_ns:
                    t = self.last_release_ns
                self.last_release_ns = t
                if len(q) >= self.max_queue:
                    st.overflow += 1
                    continue
                q.append((t, arrived_ns, data))
            if len(q) > st.max_queue:
                st.max_queue = len(q)

    def pop(self) -> tuple:
        """The next datagram in flight: (release ns, arrival ns, data)."""
        if self.imp.reorder:
            t, _, arrived, data = heapq.heappop(self.queue)  # type: ignore[arg-type]
            return t, arrived, data
        return self.queue.popleft()  # type: ignore[union-attr]


class Relay:
    """Network emulator between one client and ``to``; see the module docstring.

    ``listen``/``to`` are ``"HOST:PORT"`` strings or tuples (``listen`` port 0: a free port,
    see :attr:`listen_address`). ``client_idle_s`` [s]: another address may take over as
    the client after the current one has been silent this long (a restarted OP gets a new
    port). ``max_queue``: datagrams in flight per direction.

    ``release_slack_s`` [s] (0..:data:`MAX_RELEASE_SLACK_S`, default
    :data:`RELEASE_SLACK_S`): a datagram is released at most this long after its due time
    instead of on a wake-up of its own, so that releases ride on the wake-ups arrivals cause
    (every wake-up releases all that is due). Two stations sending at 4 kHz each make 8,000
    arrivals and 8,000 releases a second; with the slack at one 4 kHz period most releases
    share an arrival's wake-up (nearly half the wake-ups, the relay's main cost, go). The
    kernel's timer slack and the wake-up latency already make a release tens of µs late; 0
    wakes up for every release. Datagrams are still never released early, and the mean
    delay in :class:`ChannelStats` is the configured (scheduled) one.

    Arrivals do not need a wake-up of their own: the kernel stamps each datagram when it
    arrives (``SO_TIMESTAMPNS``) and the release time is that stamp + the delay, however late
    the relay reads it. So the relay sleeps until the next release is due (+ the slack) and
    reads a socket's arrivals in one batch then; it wakes up for an arrival only while one on
    that socket could be due before (no datagram in flight, a jitter or a delay shorter than
    the wait) and reads every socket at least every :data:`MAX_UNDRAINED_NS`. With OP and TOP
    at 4 kHz and a constant delay that leaves about one wake-up per slack instead of one per
    arrival. The stamp is on ``CLOCK_REALTIME``; it is mapped to ``perf_counter_ns`` at each
    read, and a mapped stamp before the socket was last found empty (or began to be watched)
    or after the read is a step of the wall clock and is replaced by the read time: a step
    moves a release early by at most the time between two reads of the socket (2 ms while it
    is not watched, 50 ms idle). Where the kernel gives no timestamps (not Linux) arrivals are
    stamped when read and every one wakes the relay.
    """

    def __init__(
        self,
        listen: str | Address,
        to: str | Address,
        forward: Impairment | None = None,
        backward: Impairment | None = None,
        *,
        seed: int = 0,
        max_queue: int = 20000,
        client_idle_s: float = 1.0,
        release_slack_s: float = RELEASE_SLACK_S,
    ) -> None:
        if max_queue < 1:
            raise ValueError(f"max_queue={max_queue} must be >= 1")
        if not (math.isfinite(release_slack_s) and 0.0 <= release_slack_s <= MAX_RELEASE_SLACK_S):
            raise ValueError(f"release_slack_s={release_slack_s} not in 0..{MAX_RELEASE_SLACK_S:g} s")
        self._slack_ns = int(round(release_slack_s * 1e9))
        self.forward_imp = forward or Impairment()
        self.backward_imp = backward or Impairment()
        self.seed = int(seed)
        lhost, lport = parse_hostport(listen, what="listen address")
        thost, tport = parse_hostport(to, what="--to address")
        fam_l = socket.AF_INET6 if ":" in lhost else socket.AF_INET
        try:
            info = socket.getaddrinfo(thost, tport, 0, socket.SOCK_DGRAM)
        except socket.gaierror as e:
            raise ValueError(f"--to address {thost}:{tport} does not resolve ({e.strerror})") from None
        fam_t, _, _, _, to_addr = info[0]
        self.to_address: Address = (to_addr[0], to_addr[1])
        self._client_sock = socket.socket(fam_l, socket.SOCK_DGRAM)
        self._server_sock = socket.socket(fam_t, socket.SOCK_DGRAM)
        try:
            for s in (self._client_sock, self._server_sock):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 21)
            try:
                self._client_sock.bind((lhost, lport))
            except OSError as e:
                raise OSError(e.errno, f"cannot listen on {lhost}:{lport}: {e.strerror}") from None
            self._server_sock.connect(self.to_address)  # only datagrams from `to` are read here
            for s in (self._client_sock, self._server_sock):
                s.setblocking(False)
        except OSError:
            self._client_sock.close()
            self._server_sock.close()
            raise
        self.client: Address | None = None
        self._client_raw: tuple | None = None  # the client's address as recvfrom gives it
        self._client_last_ns = 0
        self._client_idle_ns = int(client_idle_s * 1e9)
        self._fwd = _Channel(self.forward_imp, self.seed, "forward", max_queue)
        self._bwd = _Channel(self.backward_imp, self.seed, "backward", max_queue)
        self.stats = RelayStats(self._fwd.stats, self._bwd.stats)
        self._kernel_ts = SO_TIMESTAMPNS is not None and _ANC_SPACE > 0
        if self._kernel_ts:
            try:
                for s in (self._client_sock, self._server_sock):
                    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            except OSError:
                self._kernel_ts = False
        # per socket [perf_counter_ns]: when it was last found empty, or began to be watched for the
        # current wait: no datagram read later arrived before (the lower bound of a mapped stamp)
        self._floor_ns = [0, 0]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._buf = bytearray(MAX_UDP)
        self._closed = False

    @property
    def wakeups(self) -> int:
        """Returns from the relay's wait so far (:attr:`RelayStats.wakeups`)."""
        return self.stats.wakeups

    @property
    def listen_address(self) -> Address:
        a = self._client_sock.getsockname()
        return a[0], a[1]

    # ---- event handling

    def _drain(self, sock: socket.socket, direction: int, now_ns: int) -> None:
        """Read what ``sock`` queued (at most 4,096 datagrams) and schedule it; ``now_ns`` [ns] the wake-up."""
        buf = self._buf
        ch = self._fwd if direction == 0 else self._bwd
        kernel = self._kernel_ts
        client_raw = self._client_raw
        if kernel:
            # wall clock -> perf_counter_ns, sampled once per read (two clock reads, ~0.1 µs apart)
            offset = _realtime_ns() - time.perf_counter_ns()
            floor = self._floor_ns[direction]
        for _ in range(4096):
            try:
                if kernel:
                    n, anc, _, addr = sock.recvmsg_into((buf,), _ANC_SPACE)
                else:
                    n, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                self._floor_ns[direction] = now_ns
                return
            except OSError:
                self.stats.recv_errors += 1
                continue
            arrived = now_ns
            if kernel and anc:
                sec, nsec = _TIMESPEC.unpack_from(anc[0][2])
                arrived = sec * 1_000_000_000 + nsec - offset
                if arrived < floor:  # before the socket was last found empty: the wall clock stepped
                    arrived = now_ns  # read time: never early, late by its wait in the socket
                elif arrived > now_ns:  # it came during this read, or the wall clock stepped back
                    arrived = min(arrived, time.perf_counter_ns())
            if direction == 0:
                if addr == client_raw:  # the client again (as the socket gives it: no new tuple)
                    self._client_last_ns = arrived
                    ch.admit(arrived, buf[:n])
                    continue
                a = (addr[0], addr[1])
                if self.client is None or (a != self.client and arrived - self._client_last_ns > self._client_idle_ns):
                    self.client = a
                    self.stats.client = a
                if a != self.client:
                    self.stats.foreign += 1
                    continue
                self._client_last_ns = arrived
                client_raw = self._client_raw = addr
            elif self.client is None:
                self.stats.foreign += 1  # nobody to deliver to yet
                continue
            ch.admit(arrived, buf[:n])  # the slice is the datagram's own copy

    def _release(self, now_ns: int) -> None:
        for direction, ch in ((0, self._fwd), (1, self._bwd)):
            q = ch.queue
            pop = q.popleft if isinstance(q, deque) else ch.pop
            while q and q[0][0] <= now_ns:
                t, arrived, data = pop()
                try:
                    if direction == 0:
                        self._server_sock.send(data)
                    else:
                        self._client_sock.sendto(data, self.client)
                except OSError:
                    ch.stats.send_errors += 1
                    continue
                ch.stats.sent += 1
                ch.stats.bytes_sent += len(data)
                ch.stats.delay_sum_s += (t - arrived) * 1e-9

    def run(self, duration_s: float | None = None) -> RelayStats:
        """Relay until ``duration_s`` [s] elapsed (None: until :meth:`stop`); returns the counters.

        Datagrams still queued at the end are discarded (not counted as sent).
        """
        end_ns = None if duration_s is None else time.perf_counter_ns() + int(duration_s * 1e9)
        clock = time.perf_counter_ns
        slack = self._slack_ns
        socks = ((self._client_sock, 0, self._fwd), (self._server_sock, 1, self._bwd))
        stats = self.stats
        # select() takes a timeout in microseconds; epoll/poll round up to milliseconds
        while not self._stop.is_set():
            now = clock()
            if end_ns is not None and now >= end_ns:
                break
            self._release(now)
            wait_ns = 50_000_000  # re-check the stop flag at least every 50 ms
            nf, nb = self._fwd.next_release_ns(), self._bwd.next_release_ns()
            if nf is not None or nb is not None:
                # wake up when the last release due within the slack after the next one is due: all of
                # them go in one wake-up, none early, the first late by at most the slack
                limit = (nf if nb is None else (nb if nf is None or nb < nf else nf)) + slack
                wake = max(self._fwd.last_due_by_ns(limit), self._bwd.last_due_by_ns(limit))
                wait_ns = min(wait_ns, wake - now)
            if end_ns is not None:
                wait_ns = min(wait_ns, end_ns - now)
            if not self._kernel_ts or (nf is None and nb is None):
                watch = [s for s, _, _ in socks]  # nothing in flight: an arrival is the next event
            else:
                # an arrival needs a wake-up of its own only if it could be due before this one
                wake_at = now + wait_ns
                watch = [s for s, _, ch in socks if ch.earliest_due_ns(now) + slack < wake_at]
                if len(watch) < 2:
                    wait_ns = min(wait_ns, MAX_UNDRAINED_NS)
            for s, direction, _ in socks:
                if s in watch:  # what it reads after this wait came after this instant (or is late)
                    self._floor_ns[direction] = now
            if watch:
                ready = select.select(watch, [], [], max(0, wait_ns) * 1e-9)[0]
            else:
                time.sleep(max(0, wait_ns) * 1e-9)
                ready = []
            stats.wakeups += 1
            now = clock()
            for s, direction, _ in socks:
                if s in ready or s not in watch:  # an unwatched socket is read at every wake-up
                    self._drain(s, direction, now)
        return self.stats

    def start(self) -> threading.Thread:
        """Run in a daemon thread until :meth:`stop`; returns the thread.

        The thread shares the GIL with the rest of the process: a busy Python thread
        there can hold it for the switch interval (5 ms by default) and so add up to that
        much delay. For experiments run the relay as its own process (``mdteleop relay``).
        """
        if self._thread is not None:
            raise RuntimeError("relay already started")
        self._thread = threading.Thread(target=self.run, name="mdteleop-relay", daemon=True)
        self._thread.start()
        return self._thread

    def stop(self, timeout_s: float = 2.0) -> RelayStats:
        """Stop the loop (thread-safe), join the thread if :meth:`start` made one, close the sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self.close()
        return self.stats

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._client_sock.close()
            self._server_sock.close()

    def __enter__(self) -> Relay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def relay_main(
    listen: str,
    to: str,
    delay_forward_s: float = 0.0,
    delay_backward_s: float = 0.0,
    jitter_s: float = 0.0,
    loss: float = 0.0,
    duplicate: float = 0.0,
    reorder: bool = False,
    seed: int = 0,
    duration_s: float | None = None,
    *,
    burst_len: float | None = None,
    max_queue: int = 20000,
    out: TextIO | None = None,
    on_start: Callable[[Relay], None] | None = None,
) -> RelayStats:
    """Entry point of ``mdteleop relay``: run a :class:`Relay` and print its counters at exit.

    Delays and jitter [s]; ``loss`` and ``duplicate`` are probabilities (0..1) applied to
    both directions; ``burst_len`` [datagrams] switches loss to Gilbert-Elliott;
    ``duration_s`` None runs until Ctrl-C. Raises ``ValueError`` (one line, naming the value)
    for bad parameters. Counters go to ``out`` (default stderr).
    """
    out = out if out is not None else sys.stderr
    fwd = Impairment(delay_forward_s, jitter_s, loss, burst_len, duplicate, reorder)
    bwd = Impairment(delay_backward_s, jitter_s, loss, burst_len, duplicate, reorder)
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s={duration_s} must be > 0")
    relay = Relay(listen, to, fwd, bwd, seed=seed, max_queue=max_queue)
    lh, lp = relay.listen_address
    print(
        f"relay {lh}:{lp} <-> {relay.to_address[0]}:{relay.to_address[1]}  forward {delay_forward_s * 1e3:g} ms  "
        f"backward {delay_backward_s * 1e3:g} ms  jitter {jitter_s * 1e3:g} ms  loss {loss:g}"
        f"{'' if burst_len is None else f' (bursts of {burst_len:g})'}  duplicate {duplicate:g}  "
        f"reorder {'on' if reorder else 'off'}  seed {seed}",
        file=out,
        flush=True,
    )
    if on_start is not None:
        on_start(relay)
    try:
        relay.run(duration_s)
    except KeyboardInterrupt:
        pass
    finally:
        relay.close()
        print(relay.stats.summary(), file=out, flush=True)
    return relay.stats
