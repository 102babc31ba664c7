"""Link layer over :class:`~mdteleop.net.udp.UdpEndpoint`: handshake, liveness, peer sessions, paths.

A :class:`Link` is what a station talks to. It

* runs the three-way handshake (HANDSHAKE -> HANDSHAKE_ACK -> CONFIRM) with fresh nonces.
  The initiator (the OP) proposes the session configuration (an opaque blob in the
  HANDSHAKE); the responder (the TOP) checks the protocol version and the control rate
  (:func:`compatibility`) and hands the proposal to its ``accept_session`` callback, and
  either accepts it (its HANDSHAKE_ACK echoes the SHA-256 digest of what it accepted,
  which the initiator checks) or refuses it with a REJECT naming the reason;
* accepts DATA / VIDEO / HEARTBEAT / ARM / BYE only from the one peer session that
  completed a handshake with a nonce of this attempt (so replayed traffic of an earlier
  peer process is never acted on), and only from that session's **validated address**;
* validates a new address before using it (RFC 9000 §8.2, §9): datagrams of the peer
  session from another address are verified but not acted on, not answered and not
  recorded in the replay window (so a copy raced ahead by a faster path neither steals the
  peer address nor turns the genuine copy into a replay); only when the validated path has
  been silent for ``path_idle_s`` does the link send a PATH_CHALLENGE to such an address,
  and it moves there only when the PATH_RESPONSE comes back from it;
* sends heartbeats, estimates the round trip from them, reports the peer lost after
  ``peer_timeout_s`` of silence on the validated path and handshakes again (a restarted
  peer is a new session);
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
    MAX_INFO_BLOB,
    MAX_SESSION_BLOB,
    NONCE_BYTES,
    PATH_CHALLENGE,
    PATH_RESPONSE,
    PROTOCOL_VERSION,
    REASON_DIGEST,
    REASON_RATE,
    REASON_SHUTDOWN,
    REASON_VERSION,
    ROLE_NAMES,
    TOKEN_BYTES,
    VIDEO,
    Arm,
    Bye,
    Confirm,
    Data,
    Handshake,
    HandshakeAck,
    Heartbeat,
    PathChallenge,
    PathResponse,
    Reassembler,
    Reject,
    VideoChunk,
    constant_time_equal,
    session_digest,
)
from mdteleop.net.udp import Address, Received, UdpEndpoint


@dataclass(frozen=True)
class LinkConfig:
    """What this station brings to the handshake.

    ``rate_hz`` the control rate [Hz] (both stations must run at the same rate: the TOP's
    watchdog and the scenario's time step assume it); ``capabilities`` CAP_* bits (the link
    uses the intersection); ``session`` the session configuration the initiator proposes
    (:func:`~mdteleop.net.protocol.pack_session` blob; empty: none); ``info`` what the
    responder tells the initiator about itself (opaque bytes, e.g. its limits as JSON).
    """

    rate_hz: float = 1000.0
    capabilities: int = CAP_ALL
    session: bytes = b""
    info: bytes = b""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz={self.rate_hz} must be finite and > 0")
        if len(self.session) > MAX_SESSION_BLOB:
            raise ValueError(f"session configuration of {len(self.session)} bytes exceeds {MAX_SESSION_BLOB}")
        if len(self.info) > MAX_INFO_BLOB:
            raise ValueError(f"responder info of {len(self.info)} bytes exceeds {MAX_INFO_BLOB}")

    @property
    def digest(self) -> bytes:
        return session_digest(self.session)

    def hello(self, nonce: bytes) -> Handshake:
        return Handshake(self.rate_hz, nonce, self.session, self.capabilities)

    def ack(self, nonce: bytes, echo: bytes, digest: bytes) -> HandshakeAck:
        return HandshakeAck(self.rate_hz, nonce, echo, digest, self.info, self.capabilities)


def _one_line(text: str) -> str:
    """Peer-supplied text made safe for one-line messages (control characters and newlines collapsed)."""
    return " ".join("".join(c if c.isprintable() else " " for c in text).split())


def _differs(a: float, b: float) -> bool:
    return abs(a - b) > 1e-9 * max(abs(a), abs(b), 1e-12)


def compatibility(local: LinkConfig, peer: Handshake | HandshakeAck, local_name: str = "local",
                  peer_name: str = "peer") -> tuple[int, str] | None:
    """None when ``peer`` may connect at the link level, else (REASON_* code, one-line reason naming
    both values): the protocol version and the control rate. The session configuration itself
    is the responder's ``accept_session`` callback's to judge.

    The values are labelled with the stations' names (``op``/``top`` from the link), so the
    reason reads the same on both sides: the refusing station's text is shown by the other."""
    def say(what: str, p, l) -> str:  # noqa: E741
        return f"{what} mismatch: {peer_name} {p}, {local_name} {l}"

    if peer.version != PROTOCOL_VERSION:
        return REASON_VERSION, say("protocol version", peer.version, PROTOCOL_VERSION)
    if _differs(peer.rate_hz, local.rate_hz):
        return REASON_RATE, say("rate_hz", f"{peer.rate_hz:g}", f"{local.rate_hz:g}")
    return None


_NO_EVENTS: tuple = ()  # what most ticks' Inbox.events is (read-only, shared)
_NO_FRAMES: tuple = ()  # ... and Inbox.frames
_NO_ARMS: tuple = ()  # ... and Inbox.arms
# ... and Inbox.rows. Writable like the decoded rows (being empty, nothing can be written to it):
# the runtimes pass rows to compiled ticks, and a read-only array is another numba type, which
# would compile a second version of the tick inside the loop (seconds) at the first empty tick.
_NO_ROWS = np.zeros((0, MSG_LEN))
_NDARRAY = np.ndarray


class LinkState(enum.Enum):
    CONNECTING = "connecting"  # no peer yet
    ESTABLISHED = "established"  # peer heard within peer_timeout_s
    PEER_LOST = "peer_lost"  # had a peer, silent too long; handshaking again
    REJECTED = "rejected"  # the configuration was refused (see reject_reason)
    ACCEPTED = "accepted"  # a probe's proposal was accepted (``confirm=False``): no session was established
    CLOSED = "closed"


# the states the per-tick code compares with, bound once (reading an Enum member from its
# class costs ~0.1 us in CPython 3.11, several times per tick)
_CONNECTING, _ESTABLISHED, _PEER_LOST, _CLOSED = LinkState.CONNECTING, LinkState.ESTABLISHED, LinkState.PEER_LOST, LinkState.CLOSED


@dataclass(frozen=True)
class LinkEvent:
    """``kind``: established, peer_restarted, peer_lost, peer_back, rejected, refused, bye,
    path_probe, path_migrated."""

    kind: str
    text: str
    t_s: float


@dataclass(slots=True)
class Inbox:
    """What one :meth:`Link.service` call received from the peer.

    A link returns the same Inbox object from every call, its fields replaced (not changed
    in place) by each: the values taken from it (``rows``, ``frames``, ...) stay what they
    were, the object itself holds only the newest call's. ``rows`` is a new array whenever
    rows arrived (the caller may change it); ``frames``, ``arms`` and ``events`` are new
    lists when there is something, else shared empty tuples, like ``rows`` then a shared
    (0, MSG_LEN) array (of the same array type as decoded rows, so compiled code taking rows
    never compiles again for it)."""

    rows: np.ndarray  # (n, MSG_LEN) message rows in arrival order
    frames: list[tuple[int, bytes]] | tuple  # completed video frames (frame id, payload)
    arms: list[Arm] | tuple
    events: list[LinkEvent] | tuple
    rtt_s: float | None = None  # newest heartbeat round-trip sample [s]


@dataclass
class LinkCounters:
    unknown_session: int = 0  # datagrams from a session that has not completed a handshake
    stale_handshake: int = 0  # ACK/CONFIRM/REJECT echoing a nonce that is not current
    refused: int = 0  # REJECTs we sent
    not_connected: int = 0  # sends dropped because no peer is established
    handshakes_sent: int = 0
    handshakes_answered: int = 0  # HANDSHAKE_ACKs and REJECTs sent in answer to a HANDSHAKE
    handshakes_ignored: int = 0  # HANDSHAKEs not answered: more often from one address than a peer repeats them
    off_path: int = 0  # authenticated datagrams of the peer from an unvalidated address (ignored)
    path_challenges: int = 0  # PATH_CHALLENGEs sent to a new address
    path_responses: int = 0  # PATH_RESPONSEs sent
    path_migrations: int = 0  # moves to a validated new address

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class _Pending:
    """A responder's memory of one initiator session's handshake (not yet confirmed)."""

    hello: Handshake
    answered: dict = field(default_factory=dict)  # (datagram counter, address) -> when answered (the last 64)
    last_answer: dict = field(default_factory=dict)  # address -> when last answered
    nonces: dict = field(default_factory=dict)  # our ACK nonce per address; its CONFIRM must echo it
    verdict: tuple[int, str] | None = None  # the proposal's refusal (None: accepted)

    MEMORY = 64


@dataclass
class _Probe:
    """A new source address of the peer session, and its path validation."""

    seen_s: float  # last datagram from it [our clock]
    token: bytes | None = None
    tries: int = 0
    next_s: float = float("-inf")


@dataclass
class _Peer:
    session: int
    addr: Address  # the validated address: the only one acted on and sent to
    hello: Handshake | HandshakeAck
    last_heard_s: float  # newest datagram from the validated address
    confirmed: bool = False  # we heard non-handshake traffic from it (it has established us too)
    confirm_echo: bytes = field(default=bytes(NONCE_BYTES))  # nonce to echo in CONFIRM until confirmed
    hb_t_s: float = -1.0  # t_send_s of its newest heartbeat
    hb_recv_s: float = 0.0  # when we received that heartbeat [our clock]
    probes: dict = field(default_factory=dict)  # Address -> _Probe


class Link:
    """Connection to the other station over ``endpoint``; see the module docstring.

    The side that knows the peer's address (``endpoint.peer``, normally the OP) initiates;
    the other learns it from the first valid handshake. ``accept_session(handshake)`` (the
    responder's) returns None to accept the proposed session configuration or (REASON_*
    code, one-line reason) to refuse it. Intervals and timeouts [s]; ``path_idle_s`` how long
    the validated path must be silent before another address of the peer is challenged.
    ``confirm=False`` (an initiator that only probes): a valid HANDSHAKE_ACK (its digest that
    of the proposal) ends in state ``ACCEPTED`` without a CONFIRM, so the responder never
    establishes the session (nothing of its state changes; its pending entry ages out), and a
    REJECT in ``REJECTED`` as usual: "would the peer take this configuration?".
    """

    MAX_PENDING = 8  # initiator sessions in handshake remembered at once
    MAX_ADDRESSES = 4  # addresses per pending handshake, and new addresses probed at once
    PROBE_TRIES = 5  # PATH_CHALLENGEs per address, every probe_interval_s

    def __init__(
        self,
        endpoint: UdpEndpoint,
        config: LinkConfig,
        *,
        accept_session: Callable[[Handshake], tuple[int, str] | None] | None = None,
        handshake_interval_s: float = 0.25,
        heartbeat_interval_s: float = 0.1,
        peer_timeout_s: float = 1.0,
        path_idle_s: float = 0.25,
        probe_interval_s: float = 0.1,
        video_timeout_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
        confirm: bool = True,
    ) -> None:
        for name, v in (
            ("handshake_interval_s", handshake_interval_s),
            ("heartbeat_interval_s", heartbeat_interval_s),
            ("peer_timeout_s", peer_timeout_s),
            ("path_idle_s", path_idle_s),
            ("probe_interval_s", probe_interval_s),
        ):
            if not v > 0:
                raise ValueError(f"{name}={v} must be > 0")
        self.endpoint = endpoint
        self.initiator = endpoint.peer is not None  # knows where to call: the connecting side (OP)
        self.config = config
        self.accept_session = accept_session
        self.confirm = confirm
        self.handshake_interval_s = handshake_interval_s
        self.heartbeat_interval_s = heartbeat_interval_s
        self.peer_timeout_s = peer_timeout_s
        self.path_idle_s = path_idle_s
        self.probe_interval_s = probe_interval_s
        self.clock = clock
        self.state = LinkState.CONNECTING
        self.reject_reason: str | None = None
        self.peer_answer: HandshakeAck | None = None  # a probe's accepted answer (``confirm=False``)
        self.counters = LinkCounters()
        self.reassembler = Reassembler(video_timeout_s)
        self.rtt_s: float | None = None
        self._peer: _Peer | None = None
        self._pending: dict[int, _Pending] = {}
        self._refused_sessions: set[int] = set()
        self._nonce = secrets.token_bytes(NONCE_BYTES)  # of the current handshake attempt
        self._hs_dest: Address | None = endpoint.peer  # where our HANDSHAKE goes; its ACK must come from there
        self._next_hs = float("-inf")
        self._next_hb = float("-inf")
        self._wake_s = float("-inf")  # when _timers must run next (see there)
        self._events: list[LinkEvent] = []
        self._inbox = Inbox(_NO_ROWS, _NO_FRAMES, _NO_ARMS, _NO_EVENTS)

    # ---- state

    @property
    def established(self) -> bool:
        return self.state is _ESTABLISHED

    @property
    def peer_session(self) -> int | None:
        return None if self._peer is None else self._peer.session

    @property
    def peer_address(self) -> Address | None:
        """The peer's validated address (None: no peer)."""
        return None if self._peer is None else self._peer.addr

    @property
    def peer_config(self) -> Handshake | HandshakeAck | None:
        """The peer's HANDSHAKE (at the responder: with the accepted session configuration) or
        HANDSHAKE_ACK (at the initiator: with the responder's info)."""
        return None if self._peer is None else self._peer.hello

    @property
    def capabilities(self) -> int:
        """CAP_* bits both sides support (0 before a handshake)."""
        return 0 if self._peer is None else self.config.capabilities & self._peer.hello.capabilities

    def _event(self, kind: str, text: str, now: float) -> None:
        self._events.append(LinkEvent(kind, text, now))
        self._wake_s = float("-inf")  # every state change comes with an event: the timers look again

    def _new_attempt(self) -> None:
        self._nonce = secrets.token_bytes(NONCE_BYTES)
        self._next_hs = float("-inf")
        self._wake_s = float("-inf")

    def _names(self) -> tuple[str, str]:
        """(this station's name, the peer's) for messages: 'op' / 'top'."""
        o = self.endpoint.opener
        return ROLE_NAMES[o.role], ROLE_NAMES[o.peer_role]

    # ---- service

    def service(self, now_s: float | None = None) -> Inbox:
        """Receive everything pending, run the handshake, heartbeat and path timers; never blocks.

        Returns the link's one :class:`Inbox`, its fields replaced by this call's (see there)."""
        now = self.clock() if now_s is None else now_s
        rows = _NO_ROWS
        more: list[np.ndarray] | None = None  # rows of further DATA datagrams in this call
        frames: list[tuple[int, bytes]] | tuple = _NO_FRAMES
        arms: list[Arm] | tuple = _NO_ARMS
        rtt = None
        if self.state is not _CLOSED:
            p = self._peer
            if p is None:
                got_all = self.endpoint.poll(commit=False)
            else:  # its DATA comes back as rows, accepted (recorded and counted) by the endpoint
                got_all = self.endpoint.poll(commit=False, session=p.session, addr=p.addr)
            for got in got_all:
                if type(got) is _NDARRAY:
                    # the control stream: DATA of the peer session from its validated address
                    p.last_heard_s = now
                    if self.state is _PEER_LOST:
                        self._heard(p, now)
                    p.confirmed = True
                else:
                    got = self._handle(got, now)
                    p = self._peer  # a handshake, BYE or path change may have replaced it
                    if got is None:
                        continue
                    if type(got) is Data:
                        got = got.rows
                    elif isinstance(got, tuple):
                        if frames is _NO_FRAMES:
                            frames = []
                        frames.append(got)
                        continue
                    elif isinstance(got, Arm):
                        if arms is _NO_ARMS:
                            arms = []
                        arms.append(got)
                        continue
                    else:  # a round-trip sample
                        rtt = got
                        continue
                if rows is _NO_ROWS:
                    rows = got
                elif more is None:
                    more = [rows, got]
                else:
                    more.append(got)
            if self.reassembler.pending:
                self.reassembler.expire(now)
            if p is not None and p.probes:
                self._probe(now)  # after the whole batch: the validated path may be in it too
            if now >= self._wake_s:
                self._timers(now)
        events = self._events
        if events:
            self._events = []
        else:
            events = _NO_EVENTS
        ib = self._inbox
        ib.rows = rows if more is None else np.concatenate(more)
        ib.frames = frames
        ib.arms = arms
        ib.events = events
        ib.rtt_s = rtt
        return ib

    def _timers(self, now: float) -> None:
        """The peer timeout, the handshake and heartbeat timers; then the time of the earliest
        one that can fire next (:attr:`_wake_s`, so that :meth:`service` calls this only then).

        Every event and every new handshake attempt sets :attr:`_wake_s` back (a state change,
        a new peer); a datagram of the peer only postpones its timeout, so the deadline may come
        early (this then finds nothing due and computes the next), never late."""
        p = self._peer
        state = self.state
        if state is _ESTABLISHED and p is not None and now - p.last_heard_s > self.peer_timeout_s:
            self.state = state = LinkState.PEER_LOST
            self._event("peer_lost", f"no datagram from peer session {p.session:08x} for {now - p.last_heard_s:.3f} s", now)
            self._new_attempt()
        if (state is _CONNECTING or state is _PEER_LOST) and now >= self._next_hs:
            # only the connecting side (its endpoint had a peer address from the start, the OP)
            # initiates; a listener that lost its peer waits instead of calling the last address
            dest = self.endpoint.peer if self._peer is None else self._peer.addr
            if dest is not None and self.initiator:
                self._hs_dest = dest
                self.endpoint.send(self.config.hello(self._nonce), dest)
                self.counters.handshakes_sent += 1
            self._next_hs = now + self.handshake_interval_s
        if state is _ESTABLISHED and p is not None and now >= self._next_hb:
            if not p.confirmed:
                self.endpoint.send(Confirm(p.confirm_echo), p.addr)
            hold = now - p.hb_recv_s if p.hb_t_s >= 0 else 0.0
            self.endpoint.send(Heartbeat(now, p.hb_t_s, hold), p.addr)
            self._next_hb = now + self.heartbeat_interval_s
        if state is _ESTABLISHED and p is not None:
            self._wake_s = min(self._next_hb, p.last_heard_s + self.peer_timeout_s)
        elif state is _CONNECTING or state is _PEER_LOST:
            self._wake_s = self._next_hs
        else:  # rejected, accepted (a probe's end), closed: no timer runs
            self._wake_s = float("inf")

    def _handle(self, r: Received, now: float):
        pkt, addr = r.packet, r.addr
        body = pkt.body
        s = pkt.session_id
        kind = pkt.kind
        p = self._peer
        if isinstance(body, HandshakeAck):
            return self._on_ack(r, body, now)
        if isinstance(body, Handshake):
            return self._on_hello(r, body, now)
        if isinstance(body, Reject):
            return self._on_reject(r, body, now)
        if isinstance(body, Confirm) and (p is None or s != p.session):
            return self._on_confirm(r, body, now)
        if p is None or s != p.session:
            self.counters.unknown_session += 1
            return None
        if kind == PATH_CHALLENGE:
            # answer on the path the challenge came from (RFC 9000 §8.2.2); a challenge is
            # authenticated and answered once (a replay is refused by the window)
            if self.endpoint.accept(r):
                self.endpoint.send(PathResponse(body.token), addr)
                self.counters.path_responses += 1
                if addr == p.addr:
                    self._heard(p, now)
            return None
        if addr != p.addr:
            if self._replayed(r):
                return None
            if kind == PATH_RESPONSE:
                return self._on_path_response(r, p, body, now)
            # verified, but from an address not validated: not acted on, not answered, not recorded
            # in the replay window (the genuine copy on the validated path is still accepted)
            self.counters.off_path += 1
            pr = p.probes.get(addr)
            if pr is None and len(p.probes) < self.MAX_ADDRESSES:
                p.probes[addr] = _Probe(now)
            elif pr is not None:
                pr.seen_s = now
            return None
        if kind == PATH_RESPONSE:  # from the validated address: nothing to validate
            self.endpoint.accept(r)
            return None
        if not self.endpoint.accept(r):
            return None
        self._heard(p, now)
        if isinstance(body, Confirm):
            return None  # a repeated CONFIRM of the current peer
        p.confirmed = True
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

    def _replayed(self, r: Received) -> bool:
        """A copy of a datagram already committed (an earlier copy in the same batch, say) is a
        replay wherever it comes from: refused and counted as one."""
        why = self.endpoint.opener.seen(r.packet)
        if why is not None:
            self.endpoint.refuse(r, "replay", why)
            return True
        return False

    def _heard(self, p: _Peer, now: float) -> None:
        p.last_heard_s = now
        if self.state is _PEER_LOST:
            self.state = LinkState.ESTABLISHED
            self._event("peer_back", f"peer session {p.session:08x} heard again", now)

    # ---- paths (RFC 9000 §8.2, §9)

    def _probe(self, now: float) -> None:
        """Challenge new addresses of the peer once its validated path has gone silent."""
        p = self._peer
        if p is None or not p.probes or now - p.last_heard_s <= self.path_idle_s:
            return
        for addr, pr in list(p.probes.items()):
            if now - pr.seen_s > max(self.path_idle_s, self.PROBE_TRIES * self.probe_interval_s):
                del p.probes[addr]  # not heard from lately: forget it
                continue
            if pr.tries >= self.PROBE_TRIES or now < pr.next_s or now - pr.seen_s > self.path_idle_s:
                continue  # challenge only an address the peer session is heard from now
            if pr.token is None:
                pr.token = secrets.token_bytes(TOKEN_BYTES)
                self._event("path_probe", f"peer session {p.session:08x} silent at {p.addr[0]}:{p.addr[1]} for "
                            f"{now - p.last_heard_s:.3f} s and heard from {addr[0]}:{addr[1]}: validating that address", now)
            self.endpoint.send(PathChallenge(pr.token), addr)
            self.counters.path_challenges += 1
            pr.tries += 1
            pr.next_s = now + self.probe_interval_s

    def _on_path_response(self, r: Received, p: _Peer, body: PathResponse, now: float) -> None:
        pr = p.probes.get(r.addr)
        if pr is None or pr.token is None or not constant_time_equal(body.token, pr.token):
            self.counters.off_path += 1
            return None
        if not self.endpoint.accept(r):
            return None
        old = p.addr
        p.addr = r.addr
        p.probes.clear()
        self.counters.path_migrations += 1
        if not self.initiator:
            self.endpoint.set_peer(r.addr)
        self._event("path_migrated", f"peer session {p.session:08x} moved from {old[0]}:{old[1]} to {r.addr[0]}:{r.addr[1]} "
                    "(it answered a path challenge from there)", now)
        self._heard(p, now)
        return None

    # ---- handshake

    def _refuse(self, session: int, echo: bytes, code: int, text: str, addr: Address, now: float) -> None:
        self.endpoint.send(Reject(echo, code, text), addr)
        self.counters.refused += 1
        if session not in self._refused_sessions:
            self._refused_sessions.add(session)
            if len(self._refused_sessions) > 64:
                self._refused_sessions.clear()
            self._event("refused", f"refused peer session {session:08x}: {text}", now)

    def _judge(self, h: Handshake) -> tuple[int, str] | None:
        why = compatibility(self.config, h, *self._names())
        if why is None and self.accept_session is not None:
            why = self.accept_session(h)
        return why

    def _on_hello(self, r: Received, h: Handshake, now: float) -> None:
        """Responder: answer a HANDSHAKE on the address it came from, with a nonce of that address.

        A HANDSHAKE is answered, not recorded in the replay window: the responder cannot tell a
        raced copy from the genuine one, so each copy gets its own answer (once per datagram and
        address, at most one answer per address every half handshake interval; a HANDSHAKE older
        than what its session already sent is a replay). Only the CONFIRM that echoes the nonce
        sent to an address establishes the session there."""
        if self.initiator or self.state is LinkState.CLOSED:
            self.counters.stale_handshake += 1
            return None
        s, c, addr = r.packet.session_id, r.packet.counter, r.addr
        if c <= self.endpoint.opener.highest(s):
            self.endpoint.refuse(r, "replay", f"HANDSHAKE counter {c} of session {s:08x} is older than its newest datagram")
            return None
        p = self._peer
        if p is not None and p.session == s and addr != p.addr and now - p.last_heard_s <= self.path_idle_s:
            self.counters.off_path += 1  # the established peer handshakes on its validated path
            return None
        pend = self._pending.get(s)
        if pend is not None and (c, addr) in pend.answered:
            self.endpoint.refuse(r, "replay", f"HANDSHAKE counter {c} of session {s:08x} already answered")
            return None
        if pend is not None and now - pend.last_answer.get(addr, float("-inf")) < 0.5 * self.handshake_interval_s:
            self.counters.handshakes_ignored += 1  # more often than a genuine initiator repeats it
            return None
        if pend is None:
            if len(self._pending) >= self.MAX_PENDING:
                del self._pending[next(iter(self._pending))]
            pend = self._pending[s] = _Pending(h, verdict=self._judge(h))
        elif pend.hello.digest != h.digest or pend.hello.rate_hz != h.rate_hz or pend.hello.version != h.version:
            pend.hello, pend.verdict = h, self._judge(h)
        if addr not in pend.last_answer and len(pend.last_answer) >= self.MAX_ADDRESSES:
            del pend.last_answer[next(iter(pend.last_answer))]  # the address answered longest ago
        self.endpoint.accept(r, commit=False)
        pend.answered[(c, addr)] = now
        if len(pend.answered) > pend.MEMORY:
            del pend.answered[next(iter(pend.answered))]
        pend.last_answer[addr] = now
        pend.hello = h
        self.counters.handshakes_answered += 1
        if pend.verdict is not None:
            self._refuse(s, h.nonce, pend.verdict[0], pend.verdict[1], addr, now)
            return None
        nonce = pend.nonces.get(addr)
        if nonce is None:
            if len(pend.nonces) >= self.MAX_ADDRESSES:
                del pend.nonces[next(iter(pend.nonces))]
            nonce = pend.nonces[addr] = secrets.token_bytes(NONCE_BYTES)
        self.endpoint.send(self.config.ack(nonce, h.nonce, h.digest), addr)
        return None

    def _on_ack(self, r: Received, a: HandshakeAck, now: float) -> None:
        """Initiator: an ACK counts only from the address our HANDSHAKE went to (a connected
        UDP socket's rule) and echoing the nonce of the current attempt."""
        if not self.initiator or self.state in (LinkState.CLOSED, LinkState.REJECTED, LinkState.ACCEPTED):
            self.counters.stale_handshake += 1
            return None
        if r.addr != self._hs_dest:
            if not self._replayed(r):
                self.counters.off_path += 1
            return None
        if not constant_time_equal(a.echo, self._nonce):
            self.counters.stale_handshake += 1
            return None
        if not self.endpoint.accept(r):
            return None
        s, addr = r.packet.session_id, r.addr
        why = compatibility(self.config, a, *self._names())
        if why is None and not constant_time_equal(a.digest, self.config.digest):
            why = (REASON_DIGEST, "the TOP accepted another session configuration than the one proposed "
                   f"(digest {a.digest.hex()[:12]}, proposed {self.config.digest.hex()[:12]})")
        if why is not None:
            self._refuse(s, a.nonce, why[0], why[1], addr, now)
            self.state = LinkState.REJECTED
            self.reject_reason = f"refused the peer's answer: {why[1]}"
            self._event("rejected", self.reject_reason, now)
            return None
        if not self.confirm:
            self.state = LinkState.ACCEPTED
            self.peer_answer = a
            self._event("accepted", f"{ROLE_NAMES[self.endpoint.opener.peer_role]} accepts the proposal (probe)", now)
            return None
        self._establish(s, addr, a, now, confirm_echo=a.nonce)
        self.endpoint.send(Confirm(a.nonce), addr)
        return None

    def _on_reject(self, r: Received, body: Reject, now: float) -> None:
        if (self.initiator and r.addr == self._hs_dest and constant_time_equal(body.echo, self._nonce)
                and not self.established and self.state not in (LinkState.CLOSED, LinkState.ACCEPTED)):
            if not self.endpoint.accept(r):
                return None
            self.state = LinkState.REJECTED
            self.reject_reason = f"peer refused the connection: {_one_line(body.text)}"
            self._event("rejected", self.reject_reason, now)
        else:
            self.counters.stale_handshake += 1
        return None

    def _on_confirm(self, r: Received, c: Confirm, now: float) -> None:
        s, addr = r.packet.session_id, r.addr
        pend = self._pending.get(s)
        if pend is None or pend.verdict is not None:
            self.counters.stale_handshake += 1
            return None
        nonce = pend.nonces.get(addr)
        if nonce is None or not constant_time_equal(c.echo, nonce):
            # a copy of a CONFIRM from an address that did not get the nonce it echoes
            if self._replayed(r):
                return None
            if any(constant_time_equal(c.echo, n) for n in pend.nonces.values()):
                self.counters.off_path += 1
            else:
                self.counters.stale_handshake += 1
            return None
        if not self.endpoint.accept(r):
            return None
        del self._pending[s]
        self._establish(s, addr, pend.hello, now, confirm_echo=None)
        return None

    def _establish(self, s: int, addr: Address, hello, now: float, confirm_echo: bytes | None) -> None:
        old = self._peer
        if old is not None and old.session == s:
            old.addr, old.last_heard_s = addr, now
            old.probes.clear()
            if not self.initiator:
                self.endpoint.set_peer(addr)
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
        if not self.initiator:
            self.endpoint.set_peer(addr)
        self.state = LinkState.ESTABLISHED
        self.reject_reason = None
        self._next_hb = float("-inf")
        self._new_attempt()
        peer_role = ROLE_NAMES[self.endpoint.opener.peer_role]
        self._event("established", f"{peer_role} session {s:08x} at {addr[0]}:{addr[1]} ({hello.software})", now)

    # ---- sending

    def _dest(self) -> Address | None:
        if self._peer is None or self.state is not _ESTABLISHED:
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

