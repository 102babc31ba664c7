from __future__ import annotations

import time

import numpy as np
import pytest

from mdteleop.core.messages import Command, Telemetry
from mdteleop.net import protocol as P
from mdteleop.net.udp import UdpEndpoint, parse_hostport

from .helpers import KEY, LOOPBACK, wait_until


def cmd(i: int) -> np.ndarray:
    return Command(i, i * 0.001, (0.0, 0.0, 0.1), (0.0, 0.0, -0.2), (0.0, 0.0, 0.0)).to_row()


@pytest.fixture
def pair():
    top = UdpEndpoint(f"{LOOPBACK}:0", KEY, "top")
    op = UdpEndpoint(f"{LOOPBACK}:0", KEY, "op", peer=top.address)
    yield op, top
    op.close()
    top.close()


def test_rows_both_directions_and_counters(pair):
    op, top = pair
    rows = np.stack([cmd(i) for i in range(40)])
    n = op.send_rows(rows)
    assert n >= 3  # 40 rows need several datagrams
    got = []
    assert wait_until(lambda: sum(len(r.packet.body.rows) for r in got) == 40, 2.0, lambda: got.extend(top.poll()))
    back = np.concatenate([r.packet.body.rows for r in got])
    assert np.array_equal(back, rows)
    assert top.counters.received == n and op.counters.sent == n
    assert got[0].addr == op.address
    tel = Telemetry(1, 0.5, (0.0, 0.0, 0.1), (0.0, 0.0, 1.0), 39, 0.039, 0.0005, 1).to_row()
    assert top.send_rows(tel, got[0].addr) == 1
    recv = []
    assert wait_until(lambda: len(recv) == 1, 2.0, lambda: recv.extend(op.poll()))
    assert np.array_equal(recv[0].packet.body.rows[0], tel)


def test_poll_is_non_blocking(pair):
    _, top = pair
    t = time.perf_counter()
    for _ in range(100):
        assert top.poll() == []
    assert time.perf_counter() - t < 0.1


def test_rejections_counted_by_reason_and_never_raised(pair, raw_peer):
    op, top = pair
    good = op.sealer.seal_rows(cmd(1))[0]
    raw_peer.send(good, top.address)
    bad_tag = bytearray(op.sealer.seal_rows(cmd(2))[0])
    bad_tag[-3] ^= 1
    raw_peer.send(bytes(bad_tag), top.address)
    raw_peer.send(good, top.address)  # replay
    raw_peer.send(b"\x00" * 10, top.address)  # malformed
    raw_peer.send(b"\x00" * (P.MAX_DATAGRAM + 100), top.address)  # too big
    v = bytearray(op.sealer.seal_rows(cmd(3))[0])
    v[2] = 9
    raw_peer.send(bytes(v), top.address)  # unsupported version
    got = []
    assert wait_until(lambda: top.counters.received + top.counters.rejected_total == 6, 2.0, lambda: got.extend(top.poll()))
    assert len(got) == 1 and got[0].packet.body.rows[0][1] == 1
    assert top.counters.rejected == {"too_big": 1, "malformed": 1, "version": 1, "bad_tag": 1, "replay": 1, "bad_source": 0}
    assert len(top.last_errors) == 5 and all("\n" not in e for e in top.last_errors)
    d = top.counters.as_dict()
    assert d["rejected_replay"] == 1 and d["received"] == 1


def test_restarted_endpoint_nonces_unique_and_accepted(pair):
    op, top = pair
    nonces = []
    for _ in range(300):
        nonces.append(P.nonce_of(op.sealer.seal_rows(cmd(1))[0]))
    op2 = UdpEndpoint(f"{LOOPBACK}:0", KEY, "op", peer=top.address)  # restarted OP, same key
    try:
        for i in range(300):
            d = op2.sealer.seal_rows(cmd(i))[0]
            nonces.append(P.nonce_of(d))
            op2.send_datagram(d)
        assert len(set(nonces)) == 600
        got = []
        assert wait_until(lambda: len(got) == 300, 2.0, lambda: got.extend(top.poll()))
        assert top.counters.rejected_total == 0
    finally:
        op2.close()


def test_send_errors_counted_without_destination_raises(pair):
    op, _ = pair
    lone = UdpEndpoint(f"{LOOPBACK}:0", KEY, "op")
    try:
        with pytest.raises(ValueError, match="no destination"):
            lone.send(P.Heartbeat(0.0))
    finally:
        lone.close()


@pytest.mark.parametrize("dest", [(LOOPBACK, 0), ("255.255.255.255", 5555)])
def test_refused_destinations_are_counted_never_raised(pair, dest):
    """A reply goes to the source address of an authenticated datagram; an address the kernel
    refuses (port 0: EINVAL, broadcast without SO_BROADCAST: EACCES) must not stop the loop."""
    op, _ = pair
    before = op.counters.send_errors
    assert op.send(P.Heartbeat(0.0), dest) is False
    assert op.counters.send_errors == before + 1 and op.counters.sent == 0
    assert "failed" in op.last_errors[-1]


@pytest.mark.parametrize(
    "text,expected",
    [("127.0.0.1:9000", ("127.0.0.1", 9000)), ("[::1]:5", ("::1", 5)), (":7000", ("0.0.0.0", 7000)), (("localhost", 1), ("localhost", 1))],
)
def test_parse_hostport(text, expected):
    assert parse_hostport(text) == expected


@pytest.mark.parametrize("text,match", [("9000", "HOST:PORT"), ("host:x", "not a number"), ("h:70000", "not in 0..65535"),
                                        ("[::1]5", r"\[HOST\]:PORT")])
def test_parse_hostport_errors_name_the_value(text, match):
    with pytest.raises(ValueError, match=match) as e:
        parse_hostport(text)
    assert repr(text) in str(e.value)


def test_bind_conflict_names_the_address(pair):
    _, top = pair
    host, port = top.address
    with pytest.raises(OSError, match=f"cannot bind UDP socket to {host}:{port}"):
        UdpEndpoint(f"{host}:{port}", KEY, "op")


def test_peer_data_path_refuses_and_counts_like_the_general_path(pair, raw_peer):
    """``poll(session=, addr=)``: DATA of the peer session from its address comes back as rows,
    recorded and counted at once; a replay or a forged tag on that path is refused with the
    general path's reason; other kinds, other sessions and other addresses come back as
    Received, uncommitted, and after the first of them the rest of the batch too."""
    op, top = pair
    raw_peer.send(op.sealer.seal_rows(cmd(0))[0], top.address)  # the session's first datagram opens its window
    assert wait_until(lambda: top.counters.received == 1, 2.0, lambda: top.poll())
    sid, src = op.sealer.session_id, raw_peer.address
    d1, d2 = op.sealer.seal_rows(np.stack([cmd(1), cmd(2)]))[0], op.sealer.seal_rows(cmd(3), flags=P.FLAG_REPEAT)[0]
    forged = bytearray(op.sealer.seal_rows(cmd(4))[0])
    forged[-1] ^= 0x80
    hb, d5 = op.sealer.seal_body(P.Heartbeat(1.0)), op.sealer.seal_rows(cmd(5))[0]
    for d in (d1, d2, d1, bytes(forged), hb, d5):
        raw_peer.send(d, top.address)
    got: list = []
    assert wait_until(lambda: top.counters.rejected_total == 2 and len(got) == 4, 2.0,
                      lambda: got.extend(top.poll(commit=False, session=sid, addr=src)))
    assert [type(g) for g in got] == [np.ndarray, np.ndarray, type(got[2]), type(got[2])]
    assert np.array_equal(got[0], np.stack([cmd(1), cmd(2)])) and np.array_equal(got[1], cmd(3)[None])
    assert got[0].flags.writeable and got[0].dtype == np.float64
    assert top.counters.rejected["replay"] == 1 and top.counters.rejected["bad_tag"] == 1
    assert "already received" in top.last_errors[-2] and "does not verify" in top.last_errors[-1]
    assert isinstance(got[2].packet.body, P.Heartbeat) and np.array_equal(got[3].packet.body.rows, cmd(5)[None])
    assert top.counters.received == 3  # the two accepted on the peer's path, not the two returned uncommitted
    assert top.opener.highest(sid) == op.sealer.counter - 4  # d2's: the heartbeat and d5 are not recorded
    # the same session from another address, and another session: the general path
    raw_peer.send(op.sealer.seal_rows(cmd(6))[0], top.address)
    assert wait_until(lambda: len(got) == 5, 2.0, lambda: got.extend(top.poll(commit=False, session=sid, addr=("127.0.0.1", 9))))
    assert not isinstance(got[4], np.ndarray) and top.counters.received == 3
