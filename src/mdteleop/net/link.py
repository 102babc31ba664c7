"""Link layer over :class:`~mdteleop.net.udp.UdpEndpoint`: handshake, liveness, peer sessions.

A :class:`Link` is what a station talks to. It

* runs the three-way handshake (HANDSHAKE -> HANDSHAKE_ACK -> CONFIRM) with fresh nonces,
  refusing a peer whose configuration differs (:func:`compatibility`) with a REJECT that
  names the mismatch;
* accepts DATA / VIDEO / HEARTBEAT / ARM / BYE only from the one peer session that
  completed a handshake with a nonce of this attempt (so replayed traffic of an earlier
  peer process is never acted on), pins that session's replay window, and follows the
  peer's address when it changes;
* sends heartbeats, estimates the round trip from them, reports the peer lost after
  ``peer_timeout_s`` of silence and handshakes again (a restarted peer is a new session);
* reassembles video frames.

All of it happens inside :meth:`Link.service`, which never blocks; call it once per tick.
Times [s] on the link's clock (``time.monotonic`` unless given).
"""

from __future__ import annotations

import enum
import secrets
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mdteleop.core.messages import MSG_LEN
from mdteleop.net.protocol import (
    CAP_ALL,
    METHOD_CODES,
    NONCE_BYTES,
    PROTOCOL_VERSION,
    REASON_MAX_FORCE,
    REASON_METHOD,
    REASON_RATE,
    REASON_SHIFT_LIMIT,
    REASON_SHUTDOWN,
    REASON_VERSION,
    ROLE_NAMES,
    VIDEO,
    Arm,
    Bye,
    Confirm,
    Data,
    Handshake,
    HandshakeAck,
    Heartbeat,
    Reassembler,
    Reject,
    VideoChunk,
    constant_time_equal,
)
from mdteleop.net.udp import Address, UdpEndpoint


@dataclass(frozen=True)
class LinkConfig:
    """What both stations must agree on; compared in the handshake.

    ``method`` "mmt" or "mdt"; rates [Hz]; ``shift_limit_m`` the MDT shift limit [m];
    ``max_force_n`` the master device's maximum force [N]; ``capabilities`` CAP_* bits.
    """

    method: str
    shift_limit_m: float
    max_force_n: float
    op_rate_hz: float = 1000.0
    top_rate_hz: float = 1000.0
    video_fps: float = 30.0
    capabilities: int = CAP_ALL

    def __post_init__(self) -> None:
        if self.method not in METHOD_CODES:
            raise ValueError(f"method {self.method!r} is not one of {sorted(METHOD_CODES)}")
        for name in ("op_rate_hz", "top_rate_hz", "video_fps", "max_force_n"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v} must be finite and > 0")
        if not (np.isfinite(self.shift_limit_m) and self.shift_limit_m >= 0):
            raise ValueError(f"shift_limit_m={self.shift_limit_m} must be finite and >= 0")

    def hello(self, nonce: bytes) -> Handshake:
        return Handshake(self.method, self.op_rate_hz, self.top_rate_hz, self.video_fps, self.shift_limit_m,
                         self.max_force_n, nonce, self.capabilities)

    def ack(self, nonce: bytes, echo: bytes) -> HandshakeAck:
        return HandshakeAck(
            self.method, self.op_rate_hz, self.top_rate_hz, self.video_fps, self.shift_limit_m, self.max_force_n, nonce,
            self.capabilities, echo=echo
        )


def _one_line(text: str) -> str:
    """Peer-supplied text made safe for one-line messages (control characters and newlines collapsed)."""
    return " ".join("".join(c if c.isprintable() else " " for c in text).split())


def _differs(a: float, b: float) -> bool:
    return abs(a - b) > 1e-9 * max(abs(a), abs(b), 1e-12)


def compatibility(local: LinkConfig, peer: Handshake, local_name: str = "local",
                  peer_name: str = "peer") -> tuple[int, str] | None:
    """None when ``peer`` may connect, else (REASON_* code, one-line reason naming both values).

    The values are labelled with the stations' names (``op``/``top`` from the link), so the
    reason reads the same on both sides: the refusing station's text is shown by the other."""
    def say(what: str, p, l) -> str:  # noqa: E741
        return f"{what} mismatch: {peer_name} {p}, {local_name} {l}"

    if peer.version != PROTOCOL_VERSION:
        return REASON_VERSION, say("protocol version", peer.version, PROTOCOL_VERSION)
    if peer.method != local.method:
        return REASON_METHOD, say("method", peer.method, local.method)
    for name in ("op_rate_hz", "top_rate_hz", "video_fps"):
        if _differs(getattr(peer, name), getattr(local, name)):
            return REASON_RATE, say(name, f"{getattr(peer, name):g}", f"{getattr(local, name):g}")
    if _differs(peer.shift_limit_m, local.shift_limit_m):
        return REASON_SHIFT_LIMIT, say("shift_limit_m", f"{peer.shift_limit_m:g}", f"{local.shift_limit_m:g}")
    if _differs(peer.max_force_n, local.max_force_n):
        return REASON_MAX_FORCE, say("max_force_n", f"{peer.max_force_n:g}", f"{local.max_force_n:g}")
    return None


class LinkState(enum.Enum):
    CONNECTING = "connecting"  # no peer yet
    ESTABLISHED = "established"  # peer heard within peer_timeout_s
    PEER_LOST = "peer_lost"  # had a peer, silent too long; handshaking again
    REJECTED = "rejected"  # the peer refused our configuration (see reject_reason)
    CLOSED = "closed"


@dataclass(frozen=True)
class LinkEvent:
    """``kind``: established, peer_restarted, peer_lost, peer_back, rejected, refused, bye."""

    kind: str
    text: str
    t_s: float


@dataclass
class Inbox:
    """What one :meth:`Link.service` call received from the peer."""

    rows: np.ndarray  # (n, MSG_LEN) message rows in arrival order
    frames: list[tuple[int, bytes]]  # completed video frames (frame id, payload)
    arms: list[Arm]
    events: list[LinkEvent]
    rtt_s: float | None = None  # newest heartbeat round-trip sample [s]


@dataclass
class LinkCounters:
    unknown_session: int = 0  # datagrams from a session that has not completed a handshake
    stale_handshake: int = 0  # ACK/CONFIRM/REJECT echoing a nonce that is not current
    refused: int = 0  # REJECTs we sent
    not_connected: int = 0  # sends dropped because no peer is established
    handshakes_sent: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class _Pending:
    addr: Address
    hello: Handshake
    nonce: bytes  # our nonce in the ACK to this session; its CONFIRM must echo it


@dataclass
class _Peer:
    session: int
    addr: Address
    hello: Handshake
    last_heard_s: float
    confirmed: bool = False  # we heard non-handshake traffic from it (it has established us too)
    confirm_echo: bytes = field(default=bytes(NONCE_BYTES))  # nonce to echo in CONFIRM until confirmed
    hb_t_s: float = -1.0  # t_send_s of its newest heartbeat
    hb_recv_s: float = 0.0  # when we received that heartbeat [our clock]


class Link:
    """Connection to the other station over ``endpoint``; see the module docstring.

    The side that knows the peer's address (``endpoint.peer``, normally the OP) initiates;
    the other learns it from the first valid handshake. Intervals and timeouts [s].
    """

    MAX_PENDING = 8

    def __init__(
        self,
        endpoint: UdpEndpoint,
        config: LinkConfig,
        *,
        handshake_interval_s: float = 0.25,
        heartbeat_interval_s: float = 0.1,
        peer_timeout_s: float = 1.0,
        video_timeout_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        for name, v in (
            ("handshake_interval_s", handshake_interval_s),
            ("heartbeat_interval_s", heartbeat_interval_s),
            ("peer_timeout_s", peer_timeout_s),
        ):
            if not v > 0:
                raise ValueError(f"{name}={v} must be > 0")
        self.endpoint = endpoint
        self.initiator = endpoint.peer is not None  # knows where to call: the connecting side (OP)
        self.config = config
        self.handshake_interval_s = handshake_interval_s
        self.heartbeat_interval_s = heartbeat_interval_s
        self.peer_timeout_s = peer_timeout_s
        self.clock = clock
        self.state = LinkState.CONNECTING
        self.reject_reason: str | None = None
        self.counters = LinkCounters()
        self.reassembler = Reassembler(video_timeout_s)
        self.rtt_s: float | None = None
        self._peer: _Peer | None = None
        self._pending: dict[int, _Pending] = {}
        self._refused_sessions: set[int] = set()
        self._nonce = secrets.token_bytes(NONCE_BYTES)  # of the current handshake attempt
        self._next_hs = float("-inf")
        self._next_hb = float("-inf")
        self._events: list[LinkEvent] = []

    # ---- state

    @property
    def established(self) -> bool:
        return self.state is LinkState.ESTABLISHED

    @property
    def peer_session(self) -> int | None:
        return None if self._peer is None else self._peer.session

    @property
    def peer_address(self) -> Address | None:
        return None if self._peer is None else self._peer.addr

    @property
    def peer_config(self) -> Handshake | None:
        """The peer's HANDSHAKE / HANDSHAKE_ACK fields (its configuration and software)."""
        return None if self._peer is None else self._peer.hello

    @property
    def capabilities(self) -> int:
        """CAP_* bits both sides support (0 before a handshake)."""
        return 0 if self._peer is None else self.config.capabilities & self._peer.hello.capabilities

    def _event(self, kind: str, text: str, now: float) -> None:
        self._events.append(LinkEvent(kind, text, now))

    def _new_attempt(self) -> None:
        self._nonce = secrets.token_bytes(NONCE_BYTES)
        self._next_hs = float("-inf")

    # ---- service

    def service(self, now_s: float | None = None) -> Inbox:
        """Receive everything pending, run the handshake and heartbeat timers; never blocks."""
        now = self.clock() if now_s is None else now_s
        rows: list[np.ndarray] = []
        frames: list[tuple[int, bytes]] = []
        arms: list[Arm] = []
        rtt = None
        if self.state is not LinkState.CLOSED:
            for r in self.endpoint.poll():
                got = self._handle(r.packet, r.addr, now)
                if got is None:
                    continue
                if isinstance(got, Data):
                    rows.append(got.rows)
                elif isinstance(got, tuple):
                    frames.append(got)
                elif isinstance(got, Arm):
                    arms.append(got)
                elif isinstance(got, float):
                    rtt = got
            self.reassembler.expire(now)
            self._timers(now)
        events, self._events = self._events, []
        out_rows = np.concatenate(rows) if rows else np.zeros((0, MSG_LEN))
        return Inbox(out_rows, frames, arms, events, rtt)

    def _timers(self, now: float) -> None:
        p = self._peer
        if self.state is LinkState.ESTABLISHED and p is not None and now - p.last_heard_s > self.peer_timeout_s:
            self.state = LinkState.PEER_LOST
            self._event("peer_lost", f"no datagram from peer session {p.session:08x} for {now - p.last_heard_s:.3f} s", now)
            self._new_attempt()
        if self.state in (LinkState.CONNECTING, LinkState.PEER_LOST) and now >= self._next_hs:
            # only the connecting side (its endpoint had a peer address from the start, the OP)
            # initiates; a listener that lost its peer waits instead of calling the last address
            dest = self.endpoint.peer if self._peer is None else self._peer.addr
            if dest is not None and self.initiator:
                self.endpoint.send(self.config.hello(self._nonce), dest)
                self.counters.handshakes_sent += 1
            self._next_hs = now + self.handshake_interval_s
        if self.state is LinkState.ESTABLISHED and p is not None and now >= self._next_hb:
            if not p.confirmed:
                self.endpoint.send(Confirm(p.confirm_echo), p.addr)
            hold = now - p.hb_recv_s if p.hb_t_s >= 0 else 0.0
            self.endpoint.send(Heartbeat(now, p.hb_t_s, hold), p.addr)
            self._next_hb = now + self.heartbeat_interval_s

    def _handle(self, pkt, addr: Address, now: float):
        body = pkt.body
        s = pkt.session_id
        if isinstance(body, HandshakeAck):
            return self._on_ack(s, body, addr, now)
        if isinstance(body, Handshake):
            return self._on_hello(s, body, addr, now)
        if isinstance(body, Confirm):
            return self._on_confirm(s, body, addr, now)
        if isinstance(body, Reject):
            if constant_time_equal(body.echo, self._nonce) and not self.established:
                self.state = LinkState.REJECTED
                self.reject_reason = f"peer refused the connection: {_one_line(body.text)}"
                self._event("rejected", self.reject_reason, now)
            else:
                self.counters.stale_handshake += 1
            return None
        p = self._peer
        if p is None or s != p.session:
            self.counters.unknown_session += 1
            return None
        p.last_heard_s = now
        p.addr = addr
        p.confirmed = True
        if self.state is LinkState.PEER_LOST:
            self.state = LinkState.ESTABLISHED
            self._event("peer_back", f"peer session {s:08x} heard again", now)
        if isinstance(body, Data):
            return body
        if isinstance(body, VideoChunk):
            return self.reassembler.add(body, now, s)
        if isinstance(body, Heartbeat):
            p.hb_t_s, p.hb_recv_s = body.t_send_s, now
            if body.echo_t_s >= 0:
                rtt = now - body.echo_t_s - body.hold_s
                if rtt >= 0:
                    self.rtt_s = rtt
                    return float(rtt)
            return None
        if isinstance(body, Arm):
            return body
        if isinstance(body, Bye):
            self._event("bye", f"peer session {s:08x} closed: {_one_line(body.text) or 'shutdown'}", now)
            self.endpoint.opener.unpin(s)
            self._peer = None
            self.state = LinkState.CONNECTING
            self._new_attempt()
            return None
        return None

    def _refuse(self, session: int, echo: bytes, code: int, text: str, addr: Address, now: float) -> None:
        self.endpoint.send(Reject(echo, code, text), addr)
        self.counters.refused += 1
        if session not in self._refused_sessions:
            self._refused_sessions.add(session)
            if len(self._refused_sessions) > 64:
                self._refused_sessions.clear()
            self._event("refused", f"refused peer session {session:08x}: {text}", now)

    def _names(self) -> tuple[str, str]:
        """(this station's name, the peer's) for messages: 'op' / 'top'."""
        o = self.endpoint.opener
        return ROLE_NAMES[o.role], ROLE_NAMES[o.peer_role]

    def _on_hello(self, s: int, h: Handshake, addr: Address, now: float) -> None:
        if self.state is LinkState.CLOSED:
            return None
        why = compatibility(self.config, h, *self._names())
        if why is not None:
            self._refuse(s, h.nonce, why[0], why[1], addr, now)
            return None
        pend = self._pending.get(s)
        if pend is None:
            if len(self._pending) >= self.MAX_PENDING:
                del self._pending[next(iter(self._pending))]
            pend = self._pending[s] = _Pending(addr, h, secrets.token_bytes(NONCE_BYTES))
        pend.addr = addr
        pend.hello = h
        self.endpoint.send(self.config.ack(pend.nonce, h.nonce), addr)
        return None

    def _on_ack(self, s: int, a: HandshakeAck, addr: Address, now: float) -> None:
        if not constant_time_equal(a.echo, self._nonce) or self.state in (LinkState.CLOSED, LinkState.REJECTED):
            self.counters.stale_handshake += 1
            return None
        why = compatibility(self.config, a, *self._names())
        if why is not None:
            self._refuse(s, a.nonce, why[0], why[1], addr, now)
            return None
        self._establish(s, addr, a, now, confirm_echo=a.nonce)
        self.endpoint.send(Confirm(a.nonce), addr)
        return None

    def _on_confirm(self, s: int, c: Confirm, addr: Address, now: float) -> None:
        if self._peer is not None and s == self._peer.session:
            return None  # repeated CONFIRM of the current peer
        pend = self._pending.get(s)
        if pend is None or not constant_time_equal(c.echo, pend.nonce):
            self.counters.stale_handshake += 1
            return None
        del self._pending[s]
        self._establish(s, addr, pend.hello, now, confirm_echo=None)
        return None

    def _establish(self, s: int, addr: Address, hello: Handshake, now: float, confirm_echo: bytes | None) -> None:
        old = self._peer
        if old is not None and old.session == s:
            old.addr, old.last_heard_s = addr, now
            if self.state is not LinkState.ESTABLISHED:
                self.state = LinkState.ESTABLISHED
                self._event("peer_back", f"peer session {s:08x} re-confirmed", now)
            self._new_attempt()
            return
        if old is not None:
            self.endpoint.opener.unpin(old.session)
            self.reassembler.reset()
            self._event("peer_restarted", f"peer session {old.session:08x} replaced by {s:08x}", now)
        self.endpoint.opener.pin(s)
        self._peer = _Peer(s, addr, hello, now, confirmed=confirm_echo is None, confirm_echo=confirm_echo or bytes(NONCE_BYTES))
        self._pending.pop(s, None)
        self.endpoint.set_peer(addr)
        self.state = LinkState.ESTABLISHED
        self.reject_reason = None
        self._next_hb = float("-inf")
        self._new_attempt()
        peer_role = ROLE_NAMES[self.endpoint.opener.peer_role]
        self._event("established", f"{peer_role} session {s:08x} at {addr[0]}:{addr[1]} ({hello.software}, method {hello.method})", now)

    # ---- sending

    def _dest(self) -> Address | None:
        if self._peer is None or self.state is not LinkState.ESTABLISHED:
            self.counters.not_connected += 1
            return None
        return self._peer.addr

    def send_rows(self, rows: np.ndarray, flags: int = 0) -> int:
        """Send message rows to the peer; returns datagrams sent (0 when no peer is established)."""
        dest = self._dest()
        return 0 if dest is None else self.endpoint.send_rows(rows, dest, flags)

    def send_frame(self, frame_id: int, frame: bytes) -> int:
        """Send one video frame payload; returns datagrams sent (0 when no peer is established)."""
        dest = self._dest()
        return 0 if dest is None else self.endpoint.send_frame(frame_id, frame, dest)

    def send_video_chunks(self, chunks) -> int:
        """Send VIDEO chunks of one frame (``protocol.split_frame``), e.g. a few per tick so that a
        large frame never costs one control tick much; returns datagrams sent (0 without a peer)."""
        dest = self._dest()
        if dest is None:
            return 0
        ep = self.endpoint
        return sum(ep.send_datagram(ep.sealer.seal(VIDEO, c.encode()), dest) for c in chunks)

    def send_arm(self, request_id: int, t_send_s: float | None = None) -> bool:
        """Ask the peer (the TOP) to re-arm; False when no peer is established."""
        dest = self._dest()
        if dest is None:
            return False
        return self.endpoint.send(Arm(request_id, self.clock() if t_send_s is None else t_send_s), dest)

    def close(self, text: str = "shutdown", close_endpoint: bool = False) -> None:
        """Tell the peer (BYE) and stop; the endpoint stays open unless ``close_endpoint``."""
        if self.state is not LinkState.CLOSED:
            if self._peer is not None:
                self.endpoint.send(Bye(REASON_SHUTDOWN, text), self._peer.addr)
            self.state = LinkState.CLOSED
        if close_endpoint:
            self.endpoint.close()
