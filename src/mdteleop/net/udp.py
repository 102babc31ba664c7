"""A small non-blocking UDP endpoint that sends and receives sealed datagrams.

:class:`UdpEndpoint` owns one socket, one :class:`~mdteleop.net.protocol.Sealer` (its
outgoing session) and one :class:`~mdteleop.net.protocol.Opener` (the peer's sessions and
replay windows). :meth:`UdpEndpoint.poll` drains every pending datagram without blocking
and returns the accepted ones; refused ones are only counted (by reason), never raised,
so a forged or replayed datagram cannot disturb a real-time loop.
"""

from __future__ import annotations

import errno
import select
import selectors
import socket
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

# re-exported: the address parsing lives in a module that needs neither numpy nor the cipher
from mdteleop.net.address import Address, parse_hostport
from mdteleop.net.protocol import (
    MAX_DATAGRAM,
    REJECT_REASONS,
    Body,
    DecodeError,
    Opener,
    Packet,
    Sealer,
)


def _family(host: str) -> int:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def open_udp_socket(bind: Address, *, rcvbuf_bytes: int | None = 1 << 20, sndbuf_bytes: int | None = 1 << 20) -> socket.socket:
    """A non-blocking UDP socket bound to ``bind`` (port 0: any free port), with the given buffer sizes [bytes]."""
    sock = socket.socket(_family(bind[0]), socket.SOCK_DGRAM)
    try:
        if rcvbuf_bytes:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        if sndbuf_bytes:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf_bytes)
        sock.bind(bind)
        sock.setblocking(False)
    except OSError as e:
        sock.close()
        raise OSError(e.errno, f"cannot bind UDP socket to {bind[0]}:{bind[1]}: {e.strerror}") from None
    return sock


@dataclass
class EndpointCounters:
    """Datagram counters of one endpoint; ``rejected`` is keyed by :data:`~mdteleop.net.protocol.REJECT_REASONS`."""

    sent: int = 0
    sent_bytes: int = 0
    send_errors: int = 0  # sendto failed (buffer full, no route, ICMP port unreachable)
    received: int = 0  # accepted datagrams
    received_bytes: int = 0
    recv_errors: int = 0  # recvfrom reported an error (e.g. ICMP port unreachable)
    rejected: dict[str, int] = field(default_factory=lambda: {r: 0 for r in REJECT_REASONS})

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, int]:
        """Flat dict (``rejected_<reason>`` keys) for logs and metrics."""
        d = {
            "sent": self.sent,
            "sent_bytes": self.sent_bytes,
            "send_errors": self.send_errors,
            "received": self.received,
            "received_bytes": self.received_bytes,
            "recv_errors": self.recv_errors,
        }
        d.update({f"rejected_{k}": v for k, v in self.rejected.items()})
        return d


class Received(NamedTuple):
    """An accepted datagram, where it came from and when it was read (``time.perf_counter_ns``);
    a tuple, cheap to make for each datagram of a control tick."""

    packet: Packet
    addr: Address
    t_recv_ns: int


class UdpEndpoint:
    """Non-blocking UDP endpoint for one station (``role`` "op" or "top").

    ``bind`` is ``"HOST:PORT"`` or a tuple (port 0 picks a free port, see :attr:`address`);
    ``peer`` the default destination (None: pass ``addr`` to each send, or call
    :meth:`set_peer`). ``window`` is the replay window per sender session [datagrams].
    The last :data:`recent_rejections` one-line reasons are kept in :attr:`last_errors`.
    """

    recent_rejections = 16

    def __init__(
        self,
        bind: str | Address,
        psk: bytes,
        role: str,
        peer: str | Address | None = None,
        *,
        window: int = 1024,
        rcvbuf_bytes: int | None = 1 << 20,
        sndbuf_bytes: int | None = 1 << 20,
    ) -> None:
        self.sealer = Sealer(psk, role)
        self.opener = Opener(psk, role, window=window)
        self.role = role
        self.sock = open_udp_socket(parse_hostport(bind, what="bind address"), rcvbuf_bytes=rcvbuf_bytes, sndbuf_bytes=sndbuf_bytes)
        self.peer: Address | None = None if peer is None else self._resolve(parse_hostport(peer, what="peer address"))
        self.counters = EndpointCounters()
        self.last_errors: list[str] = []
        self._buf = bytearray(65536)
        self._view = memoryview(self._buf)  # the opener reads a datagram through a slice of it (no copy)
        # poll(2) with a zero timeout asks whether another datagram is pending: a failing
        # recvfrom and the BlockingIOError it raises cost about twice as much, once every tick
        self._pending = select.poll()
        self._pending.register(self.sock, select.POLLIN)
        self._closed = False

    @property
    def address(self) -> Address:
        """The (host, port) the socket is bound to."""
        a = self.sock.getsockname()
        return a[0], a[1]

    def _resolve(self, addr: Address) -> Address:
        host, port = addr
        try:
            info = socket.getaddrinfo(host, port, self.sock.family, socket.SOCK_DGRAM)
        except socket.gaierror as e:
            raise ValueError(f"peer address {host}:{port} does not resolve ({e.strerror})") from None
        a = info[0][4]
        return a[0], a[1]

    def set_peer(self, peer: str | Address | None) -> None:
        """Change the default destination (None: none)."""
        self.peer = None if peer is None else self._resolve(parse_hostport(peer, what="peer address"))

    def fileno(self) -> int:
        return self.sock.fileno()

    # ---- sending

    def send_datagram(self, datagram: bytes | memoryview, addr: Address | None = None) -> bool:
        """Send one already sealed datagram (bytes, or a view of a sealer's buffer); False (and counted) when the socket refused it."""
        dest = addr if addr is not None else self.peer
        if dest is None:
            raise ValueError("no destination: give addr or set a peer")
        try:
            self.sock.sendto(datagram, dest)
        except OSError as e:
            # Every refusal is counted, none raised: the destination is the address an
            # authenticated datagram came from, and a peer (or a replayed datagram with a
            # forged source) must not be able to stop the control loop with an address the
            # kernel refuses (port 0: EINVAL, broadcast: EACCES, ...).
            self.counters.send_errors += 1
            self._note(f"send to {dest[0]}:{dest[1]} failed: {errno.errorcode.get(e.errno, e.errno)}")
            return False
        self.counters.sent += 1
        self.counters.sent_bytes += len(datagram)
        return True

    def send(self, body: Body, addr: Address | None = None, flags: int = 0) -> bool:
        """Seal and send one body (:class:`~mdteleop.net.protocol.Heartbeat`, ...)."""
        return self.send_datagram(self.sealer.seal_body(body, flags), addr)

    def send_rows(self, rows: np.ndarray, addr: Address | None = None, flags: int = 0) -> int:
        """Send message rows (shape (n, MSG_LEN) or (MSG_LEN,)) in as few DATA datagrams as the limits allow; returns datagrams sent."""
        one = self.sealer.seal_rows_view(rows, flags)
        if one is not None:  # the usual tick: one datagram, sealed in the sealer's buffer and sent from there
            return int(self.send_datagram(one, addr))
        return sum(self.send_datagram(d, addr) for d in self.sealer.seal_rows(rows, flags))

    def send_frame(self, frame_id: int, frame: bytes, addr: Address | None = None) -> int:
        """Send one video frame payload as VIDEO chunks; returns datagrams sent."""
        return sum(self.send_datagram(d, addr) for d in self.sealer.seal_frame(frame_id, frame))

    # ---- receiving

    def poll(self, max_datagrams: int = 1024, *, commit: bool = True, session: int | None = None,
             addr: Address | None = None) -> list:
        """Read every pending datagram (at most ``max_datagrams``) without blocking; returns the accepted ones.

        ``commit=False``: the datagrams are verified but neither recorded in the replay window
        nor counted as received; the caller passes each one it acts on to :meth:`accept`.

        ``session`` and ``addr`` (the link's established peer session and its validated
        address): a DATA datagram of that session from that address is opened by
        :meth:`~mdteleop.net.protocol.Opener.open_data` (recorded in the window and counted
        at once, whatever ``commit``) and returned as its rows, a new (n, MSG_LEN) float64
        array, with no :class:`Received` made: the control stream, a datagram or more every
        tick. Everything else is returned as :class:`Received`, in arrival order; after the
        first such, the rest of the call takes that general path too, since acting on it may
        change the peer (a BYE, a new session, a path migration)."""
        out: list = []
        buf, view = self._buf, self._view
        recv = self.sock.recvfrom_into
        open_ = self.opener.open
        open_data = self.opener.open_data
        pending = self._pending.poll
        counters = self.counters
        more, left = True, max_datagrams
        while more and left > 0:
            left -= 1
            try:
                n, src = recv(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # ICMP errors for earlier sends (port unreachable) surface here on some systems
                counters.recv_errors += 1
                continue
            more = bool(pending(0))  # False: this was the last one, the next recvfrom would fail (the usual tick)
            if len(src) != 2:
                src = (src[0], src[1])  # IPv6: (host, port, flowinfo, scope id)
            if src == addr and n <= MAX_DATAGRAM:
                try:
                    rows = open_data(view, n, session)
                except DecodeError as e:
                    self._reject(e, src)
                    continue
                if rows is not None:
                    counters.received += 1
                    counters.received_bytes += n
                    out.append(rows)
                    continue
            session = addr = None  # from here on, the general path (see above)
            t = time.perf_counter_ns()
            if src[1] == 0:  # no reply can go to port 0: never a peer, whatever it carries
                self._reject(DecodeError("bad_source", f"datagram from {src[0]} port 0"))
                continue
            if n > MAX_DATAGRAM:
                self._reject(DecodeError("too_big", f"datagram of {n} bytes exceeds {MAX_DATAGRAM}"), src)
                continue
            try:
                pkt = open_(view[:n], commit=commit)  # parsed into new objects: the buffer is reused
            except DecodeError as e:
                self._reject(e, src)
                continue
            if commit:
                counters.received += 1
                counters.received_bytes += n
            out.append(Received(pkt, src, t))
        return out

    def accept(self, r: Received, *, commit: bool = True) -> bool:
        """Act on a datagram :meth:`poll` returned uncommitted: record it in the replay window
        (``commit``) and count it received; False (counted ``rejected_replay``) when another
        copy was committed since it was verified."""
        if commit:
            why = self.opener.commit(r.packet)
            if why is not None:
                self._reject(DecodeError("replay", why), r.addr)
                return False
        self.counters.received += 1
        self.counters.received_bytes += r.packet.size
        return True

    def refuse(self, r: Received, reason: str, text: str) -> None:
        """Count a verified datagram the caller refuses (e.g. ``replay`` of a handshake) like a decoder refusal."""
        self._reject(DecodeError(reason, text), r.addr)

    def _reject(self, e: DecodeError, addr: tuple | None = None) -> None:
        self.counters.rejected[e.reason] = self.counters.rejected.get(e.reason, 0) + 1
        self._note(f"{e.reason}: {e}" if addr is None else f"{e.reason} from {addr[0]}:{addr[1]}: {e}")

    def _note(self, text: str) -> None:
        self.last_errors.append(text)
        if len(self.last_errors) > self.recent_rejections:
            del self.last_errors[0]

    def wait(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` [s] until a datagram is pending; True if one is (for tools and tests, not the RT loop)."""
        with selectors.SelectSelector() as sel:
            sel.register(self.sock, selectors.EVENT_READ)
            return bool(sel.select(max(0.0, timeout_s)))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.sock.close()

    def __enter__(self) -> UdpEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
