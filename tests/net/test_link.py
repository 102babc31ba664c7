from __future__ import annotations

import socket
import time

import numba
import numpy as np
import pytest

from mdteleop.core.messages import MSG_LEN, Command, Telemetry
from mdteleop.net import protocol as P
from mdteleop.net.link import Link, LinkConfig, LinkState, compatibility
from mdteleop.net.udp import UdpEndpoint

from .helpers import KEY, LOOPBACK, wait_until

SESSION = P.pack_session({"op": {"method": "mdt", "limit_m": 0.03}})
CFG = LinkConfig(session=SESSION, info=b'{"f_max_n": 40}')  # the OP sends the session, the TOP the info
FAST = dict(handshake_interval_s=0.02, heartbeat_interval_s=0.01, peer_timeout_s=0.15)


def cmd(i: int) -> np.ndarray:
    return Command(i, i * 0.001, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).to_row()


class Pump:
    """Services links and collects what they deliver."""

    def __init__(self, *links: Link) -> None:
        self.links = list(links)
        self.rows = {id(lk): [] for lk in links}
        self.events = {id(lk): [] for lk in links}
        self.frames = {id(lk): [] for lk in links}
        self.arms = {id(lk): [] for lk in links}

    def add(self, link: Link) -> None:
        self.links.append(link)
        for d in (self.rows, self.events, self.frames, self.arms):
            d[id(link)] = []

    def step(self) -> None:
        for lk in self.links:
            ib = lk.service()
            if len(ib.rows):
                self.rows[id(lk)].append(ib.rows)
            self.events[id(lk)].extend(ib.events)
            self.frames[id(lk)].extend(ib.frames)
            self.arms[id(lk)].extend(ib.arms)

    def kinds(self, link: Link) -> list[str]:
        return [e.kind for e in self.events[id(link)]]

    def n_rows(self, link: Link) -> int:
        return sum(len(r) for r in self.rows[id(link)])

    def run(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.step()
            time.sleep(0.001)


@pytest.fixture
def endpoints():
    made = []

    def make(role: str, peer=None) -> UdpEndpoint:
        ep = UdpEndpoint(f"{LOOPBACK}:0", KEY, role, peer=peer)
        made.append(ep)
        return ep

    yield make
    for ep in made:
        ep.close()


def connect(endpoints, op_cfg=CFG, top_cfg=CFG, accept=None):
    top = Link(endpoints("top"), top_cfg, accept_session=accept, **FAST)
    op = Link(endpoints("op", peer=top.endpoint.address), op_cfg, **FAST)
    pump = Pump(op, top)
    return op, top, pump


def test_handshake_data_heartbeat_rtt(endpoints):
    op, top, pump = connect(endpoints)
    assert op.send_rows(cmd(0)) == 0 and op.counters.not_connected == 1  # nothing before the handshake
    assert wait_until(lambda: op.established and top.established, 2.0, pump.step)
    assert pump.kinds(op) == ["established"] and pump.kinds(top) == ["established"]
    assert top.peer_address == op.endpoint.address
    assert op.peer_config.info == CFG.info and op.capabilities == P.CAP_ALL
    assert top.peer_config.session == SESSION and top.peer_config.digest == op.peer_config.digest
    for i in range(20):
        op.send_rows(cmd(i))
    assert wait_until(lambda: pump.n_rows(top) == 20, 2.0, pump.step)
    got = np.concatenate(pump.rows[id(top)])
    assert np.array_equal(got[:, 1], np.arange(20))
    tel = Telemetry(1, 0.1, (0.0, 0.0, 0.1), (0.0, 0.0, 0.5), 19, 0.019, 0.0, 1).to_row()
    assert top.send_rows(tel) == 1
    assert wait_until(lambda: pump.n_rows(op) == 1, 2.0, pump.step)
    assert wait_until(lambda: op.rtt_s is not None and top.rtt_s is not None, 2.0, pump.step)
    assert 0.0 <= op.rtt_s < 0.1  # loopback: well under 100 ms
    assert top.counters.unknown_session == 0


def _refuse_mmt(h):
    op = P.unpack_session(h.session)["op"]
    return None if op["method"] == "mmt" else (P.REASON_METHOD, f"method mismatch: op {op['method']}, top mmt")


@pytest.mark.parametrize(
    "other,accept,reason",
    [
        (CFG, _refuse_mmt, "method mismatch: op mdt, top mmt"),  # the responder's judgement of the proposal
        (LinkConfig(rate_hz=4000.0), None, "rate_hz mismatch: op 1000, top 4000"),
    ],
)
def test_mismatched_config_is_refused_with_clear_reason(endpoints, other, accept, reason):
    op, top, pump = connect(endpoints, op_cfg=CFG, top_cfg=other, accept=accept)
    assert wait_until(lambda: op.state is LinkState.REJECTED, 2.0, pump.step)
    assert op.reject_reason == f"peer refused the connection: {reason}"
    assert "rejected" in pump.kinds(op)
    refused = [e for e in pump.events[id(top)] if e.kind == "refused"]
    assert len(refused) == 1 and reason in refused[0].text
    pump.run(0.1)
    assert not top.established and top.peer_session is None
    assert op.send_rows(cmd(1)) == 0


def test_compatibility_tolerates_rounding_only():
    h = CFG.hello(b"n" * 16)
    assert compatibility(LinkConfig(rate_hz=float(np.nextafter(1000.0, 2000.0))), h) is None  # last-bit difference
    assert compatibility(LinkConfig(rate_hz=1000.1), h) is not None
    code, text = compatibility(CFG, P.Handshake(1000.0, b"n" * 16, version=3))
    assert code == P.REASON_VERSION and "peer 3, local 2" in text


class _WrongDigest(LinkConfig):
    def ack(self, nonce, echo, digest):
        return super().ack(nonce, echo, bytes(32))


def test_an_answer_accepting_another_configuration_is_refused(endpoints):
    """The ACK echoes the digest of what the responder accepted; the initiator checks it is its proposal."""
    op, top, pump = connect(endpoints, top_cfg=_WrongDigest(info=b""))
    assert wait_until(lambda: op.state is LinkState.REJECTED, 2.0, pump.step)
    assert "accepted another session configuration" in op.reject_reason
    assert not op.established and op.send_rows(cmd(1)) == 0


def test_data_without_handshake_is_ignored(endpoints):
    top = Link(endpoints("top"), CFG, **FAST)
    rogue = endpoints("op", peer=top.endpoint.address)  # has the key but never handshakes
    rogue.send_rows(cmd(1))
    rogue.send(P.Arm(1, 0.0))
    pump = Pump(top)
    assert wait_until(lambda: top.counters.unknown_session == 2, 2.0, pump.step)
    assert pump.n_rows(top) == 0 and pump.arms[id(top)] == [] and not top.established


class Tap:
    """A two-way UDP forwarder on one socket that records what the OP sends."""

    def __init__(self, top_addr) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.setblocking(False)
        self.top = top_addr
        self.op = None
        self.recorded: list[bytes] = []

    @property
    def address(self):
        return self.sock.getsockname()

    def step(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                return
            if addr == self.top:
                if self.op is not None:
                    self.sock.sendto(data, self.op)
            else:
                self.op = addr
                self.recorded.append(data)
                self.sock.sendto(data, self.top)


def test_replayed_session_of_an_old_process_is_never_accepted(endpoints):
    top1 = Link(endpoints("top"), CFG, **FAST)
    tap = Tap(top1.endpoint.address)
    op1 = Link(endpoints("op", peer=tap.address), CFG, **FAST)
    pump = Pump(op1, top1)

    def step():
        tap.step()
        pump.step()

    assert wait_until(lambda: op1.established and top1.established, 2.0, step)
    for i in range(10):
        op1.send_rows(cmd(i))
    assert wait_until(lambda: pump.n_rows(top1) == 10, 2.0, step)
    kinds = {P.Opener(KEY, "top").open(d).kind for d in tap.recorded}
    assert {P.HANDSHAKE, P.CONFIRM, P.DATA} <= kinds

    # a restarted TOP (fresh state, same key) receives the whole recorded OP session again
    top2 = Link(endpoints("top"), CFG, **FAST)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for d in tap.recorded:
            attacker.sendto(d, top2.endpoint.address)
        pump2 = Pump(top2)
        pump2.run(0.2)
    finally:
        attacker.close()
    assert not top2.established
    assert pump2.n_rows(top2) == 0
    assert top2.counters.stale_handshake >= 1  # the old CONFIRM echoes a nonce top2 never sent
    assert top2.counters.unknown_session >= 10


def test_peer_restart_is_a_new_session(endpoints):
    op, top, pump = connect(endpoints)
    assert wait_until(lambda: op.established and top.established, 2.0, pump.step)
    old = top.peer_session
    pump.links.remove(op)  # the OP process dies without BYE
    op.endpoint.close()
    op2 = Link(endpoints("op", peer=top.endpoint.address), CFG, **FAST)
    pump.add(op2)
    assert wait_until(lambda: op2.established and top.peer_session != old, 2.0, pump.step)
    assert "peer_restarted" in pump.kinds(top)
    op2.send_rows(cmd(5))
    assert wait_until(lambda: pump.n_rows(top) == 1, 2.0, pump.step)
    assert top.endpoint.opener.window_state()[top.peer_session][2] is True  # pinned
    assert top.endpoint.opener.window_state()[old][2] is False


def test_peer_lost_and_back(endpoints):
    op, top, pump = connect(endpoints)
    assert wait_until(lambda: op.established and top.established, 2.0, pump.step)
    pump.links.remove(op)  # OP stalls (not serviced)
    assert wait_until(lambda: top.state is LinkState.PEER_LOST, 2.0, pump.step)
    assert "peer_lost" in pump.kinds(top)
    sent = top.counters.handshakes_sent
    pump.run(0.1)  # 5 handshake intervals
    assert top.counters.handshakes_sent == sent  # the listener waits; the OP is the one that calls
    pump.links.append(op)
    assert wait_until(lambda: top.established and op.established, 2.0, pump.step)
    assert "peer_back" in pump.kinds(top)
    assert top.peer_session == op.endpoint.sealer.session_id


def test_bye_video_and_arm(endpoints):
    op, top, pump = connect(endpoints)
    assert wait_until(lambda: op.established and top.established, 2.0, pump.step)
    frame = bytes(range(256)) * 20  # 5120 bytes: 4 chunks
    assert top.send_frame(3, frame) == 4
    assert wait_until(lambda: len(pump.frames[id(op)]) == 1, 2.0, pump.step)
    assert pump.frames[id(op)][0] == (3, frame)
    assert op.send_arm(7)
    assert wait_until(lambda: len(pump.arms[id(top)]) == 1, 2.0, pump.step)
    assert pump.arms[id(top)][0].request_id == 7
    op.close("operator quit")
    assert op.state is LinkState.CLOSED
    assert wait_until(lambda: "bye" in pump.kinds(top), 2.0, pump.step)
    assert top.state is LinkState.CONNECTING and top.peer_session is None
    assert "operator quit" in [e for e in pump.events[id(top)] if e.kind == "bye"][0].text


class TwoPaths:
    """OP <-> TOP through a forwarder (the genuine path: ``delay_s`` towards the TOP, from its
    ``upstream`` socket) and a racer socket that copies every OP datagram straight to the TOP
    (``race``, a faster path without the key). ``genuine`` False cuts the genuine path;
    :meth:`rebind` moves the genuine path to a new upstream port (a NAT rebinding)."""

    def __init__(self, top_addr, delay_s: float = 0.03) -> None:
        self.top = top_addr
        self.client = self._sock()
        self.upstream = self._sock()
        self.racer = self._sock()
        self.delay_s = delay_s
        self.race = True
        self.genuine = True
        self.op = None
        self.queue: list[tuple[float, bytes]] = []
        self.to_racer: list[tuple[float, int]] = []  # (time, kind) of what the racer received

    @staticmethod
    def _sock() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOPBACK, 0))
        s.setblocking(False)
        return s

    @property
    def address(self):
        return self.client.getsockname()

    def rebind(self) -> None:
        self.upstream.close()
        self.upstream = self._sock()

    @staticmethod
    def _recv(sock):
        out = []
        while True:
            try:
                out.append(sock.recvfrom(65536))
            except BlockingIOError:
                return out
            except OSError:
                continue

    def step(self) -> None:
        now = time.monotonic()
        for data, addr in self._recv(self.client):
            self.op = addr
            if self.race:
                self.racer.sendto(data, self.top)
            if self.genuine:
                self.queue.append((now + self.delay_s, data))
        while self.queue and self.queue[0][0] <= now:
            self.upstream.sendto(self.queue.pop(0)[1], self.top)
        for data, _ in self._recv(self.upstream):
            if self.genuine and self.op is not None:
                self.client.sendto(data, self.op)
        for data, _ in self._recv(self.racer):
            self.to_racer.append((now, data[3]))

    def close(self) -> None:
        for s in (self.client, self.upstream, self.racer):
            s.close()


def _two_paths(endpoints, **link):
    top = Link(endpoints("top"), CFG, **{**FAST, **link})
    paths = TwoPaths(top.endpoint.address)
    op = Link(endpoints("op", peer=paths.address), CFG, **{**FAST, **link})
    pump = Pump(op, top)

    def step():
        paths.step()
        pump.step()

    return op, top, paths, pump, step


def test_raced_copies_from_another_address_are_ignored_and_never_answered(endpoints):
    """A faster path copying the OP's datagrams ahead of the genuine one: the TOP establishes with
    the genuine address (the CONFIRM must echo the nonce sent to its own address), acts on every
    command once, in order, from the genuine path only, and sends nothing to the racer once the
    session is established (before, only HANDSHAKE_ACKs to the copied HANDSHAKEs, with a nonce of
    the racer's address that no CONFIRM can echo)."""
    op, top, paths, pump, step = _two_paths(endpoints)
    try:
        assert wait_until(lambda: op.established and top.established, 3.0, step)
        t_est = time.monotonic()
        assert top.peer_address == paths.upstream.getsockname()
        for i in range(50):
            op.send_rows(cmd(i))
        assert wait_until(lambda: pump.n_rows(top) == 50, 3.0, step)
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            step()
        got = np.concatenate(pump.rows[id(top)])
        assert np.array_equal(got[:, 1], np.arange(50))  # each once, in order: the copies made nothing stale
        assert top.peer_address == paths.upstream.getsockname()
        assert top.counters.off_path >= 50 and top.counters.path_challenges == 0 and top.counters.path_migrations == 0
        assert [k for t, k in paths.to_racer if t > t_est] == []
        assert {k for _, k in paths.to_racer} <= {P.HANDSHAKE_ACK}
        assert top.endpoint.counters.rejected["replay"] == 0  # the genuine copies were not turned into replays
    finally:
        paths.close()


def test_a_new_address_is_used_only_after_it_answers_a_challenge(endpoints):
    op, top, paths, pump, step = _two_paths(endpoints, path_idle_s=0.05)
    paths.race = False
    try:
        assert wait_until(lambda: op.established and top.established, 3.0, step)
        old = top.peer_address
        paths.rebind()  # the genuine path now comes from another port; the old one is silent
        new = paths.upstream.getsockname()
        assert wait_until(lambda: top.peer_address == new, 3.0, step)
        kinds = pump.kinds(top)
        assert "path_probe" in kinds and "path_migrated" in kinds and old != new
        assert top.counters.path_challenges >= 1 and top.counters.path_migrations == 1
        assert op.counters.path_responses >= 1
        n = pump.n_rows(top)
        op.send_rows(cmd(100))
        assert wait_until(lambda: pump.n_rows(top) == n + 1, 2.0, step)
        assert top.established and "peer_lost" not in kinds
    finally:
        paths.close()


def test_a_one_way_forwarder_is_challenged_but_never_becomes_the_peer(endpoints):
    """When the genuine path dies and only a one-way copy of the OP's traffic arrives, the TOP asks
    that address to prove it is a path (a PATH_CHALLENGE, at most PROBE_TRIES times); it cannot
    answer, so the TOP never sends it anything else and reports the peer lost."""
    op, top, paths, pump, step = _two_paths(endpoints, path_idle_s=0.05)
    try:
        assert wait_until(lambda: op.established and top.established, 3.0, step)
        old = top.peer_address
        paths.genuine = False
        assert wait_until(lambda: top.state is LinkState.PEER_LOST, 3.0, step)
        for _ in range(100):
            step()
            time.sleep(0.002)
        assert top.peer_address == old and top.counters.path_migrations == 0
        assert 1 <= top.counters.path_challenges <= Link.PROBE_TRIES
        assert {k for _, k in paths.to_racer} <= {P.HANDSHAKE_ACK, P.PATH_CHALLENGE}
        assert sum(k == P.PATH_CHALLENGE for _, k in paths.to_racer) == top.counters.path_challenges
    finally:
        paths.close()


def test_a_later_copy_from_another_address_is_a_replay_even_in_the_same_batch(endpoints):
    """The link verifies a whole batch before committing; a copy that arrives after the genuine
    datagram, from anywhere, is still refused (and counted) as a replay, not as off-path."""
    op, top, pump = connect(endpoints)
    assert wait_until(lambda: op.established and top.established, 2.0, pump.step)
    sent = []
    orig = op.endpoint.send_datagram
    op.endpoint.send_datagram = lambda d, addr=None: (sent.append(bytes(d)), orig(d, addr))[1]
    op.send_rows(cmd(1))
    copier = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        copier.sendto(sent[-1], top.endpoint.address)  # behind the genuine one in the TOP's socket
        time.sleep(0.05)
        before = (top.endpoint.counters.rejected["replay"], top.counters.off_path)
        ib = top.service()
    finally:
        copier.close()
    assert len(ib.rows) == 1
    assert top.endpoint.counters.rejected["replay"] == before[0] + 1 and top.counters.off_path == before[1]


@pytest.mark.parametrize("accept", [None, _refuse_mmt])
def test_a_probe_gets_the_answer_and_the_responder_establishes_nothing(endpoints, accept):
    """``Link(confirm=False)``: the initiator stops at the HANDSHAKE_ACK (state ACCEPTED, no
    CONFIRM) or the REJECT; the responder's established session, if any, stays its peer."""
    op, top, pump = connect(endpoints)
    assert wait_until(lambda: op.established and top.established, 2.0, pump.step)
    peer = top.peer_session
    top.accept_session = accept
    probe = Link(endpoints("op", peer=top.endpoint.address), CFG, confirm=False, **FAST)
    pump.add(probe)
    want = LinkState.ACCEPTED if accept is None else LinkState.REJECTED
    assert wait_until(lambda: probe.state is want, 2.0, pump.step)
    if accept is None:
        assert probe.peer_answer is not None and probe.peer_answer.digest == CFG.digest
        assert pump.kinds(probe) == ["accepted"] and not probe.established
    else:
        assert probe.reject_reason == "peer refused the connection: method mismatch: op mdt, top mmt"
    sent = probe.counters.handshakes_sent
    pump.run(0.2)
    assert probe.counters.handshakes_sent == sent  # asked once: no more HANDSHAKEs after the answer
    assert top.peer_session == peer and top.established  # the established session was not replaced
    assert "peer_restarted" not in pump.kinds(top)
    assert probe.send_rows(cmd(0)) == 0


def test_the_inbox_is_reused_but_what_was_taken_from_it_stays(endpoints):
    op, top, pump = connect(endpoints)
    assert wait_until(lambda: op.established and top.established, 2.0, pump.step)
    op.send_rows(cmd(1))
    got = []
    def take() -> None:
        rows = top.service().rows
        if len(rows):
            got.append(rows)

    assert wait_until(lambda: len(got) == 1, 2.0, take)
    first = got[0]
    assert first.flags.writeable and first[0, 1] == 1.0
    op.send_rows(cmd(2))
    assert wait_until(lambda: len(got) == 2, 2.0, take)
    assert first[0, 1] == 1.0 and got[1][0, 1] == 2.0  # the later call replaced the field, not the array's values
    ib = top.service()
    assert top.service() is ib  # one Inbox per link
    empty = ib.rows
    assert empty.shape == (0, MSG_LEN) and ib.frames == () and ib.arms == ()
    # the same numba type as decoded rows: a compiled tick taking rows never compiles again for it
    assert numba.typeof(empty) == numba.typeof(first)


def test_timers_fire_on_time_after_the_deadline_was_computed(endpoints):
    """The heartbeat and peer-timeout timers run from one precomputed deadline: heartbeats go
    out every interval while the peer is heard, and a peer that falls silent is declared lost
    after peer_timeout_s (the deadline computed before its last datagram only came early)."""
    op, top, pump = connect(endpoints)
    assert wait_until(lambda: op.established and top.established, 2.0, pump.step)
    hb = op.endpoint.counters.sent
    pump.run(10 * FAST["heartbeat_interval_s"])
    assert op.endpoint.counters.sent - hb >= 4  # heartbeats every 10 ms (nothing else is sent)
    heard = []
    t0 = time.monotonic()
    assert wait_until(lambda: "peer_lost" in heard, 2.0, lambda: heard.extend(e.kind for e in op.service().events))
    waited = time.monotonic() - t0
    assert FAST["peer_timeout_s"] - 2 * FAST["heartbeat_interval_s"] <= waited < 1.0  # the TOP fell silent at t0
    assert op.state is LinkState.PEER_LOST
