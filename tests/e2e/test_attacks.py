"""Forged, modified, truncated, replayed, reflected and random datagrams sent to both running
stations change no state: every genuine datagram is accepted, every injected one refused and
counted, and the stations' logs hold only the genuine commands. Copies raced ahead of the
delayed path from another address, and random replays of captured datagrams, change neither
the peer address nor the session: nothing is sent to the attacker (path validation).

A man-in-the-middle forwarder on loopback sits between the OP and the TOP (so it sees every
genuine datagram and can send from the addresses the stations trust) and injects the attacks
while the trial runs; a foreign socket adds some more straight to the TOP's port.
"""

from __future__ import annotations

import random
import selectors
import socket
import threading
import time
import warnings

import numpy as np
import pytest

from mdteleop.core.messages import Command, StiffnessUpdate, Telemetry
from mdteleop.net import protocol as P
from mdteleop.net.mcaplog import read_mcap, read_rows
from mdteleop.rt.loop import try_realtime

from .harness import LOOPBACK

FORGED_X = (0.3, -0.3, 0.25)  # a command position no genuine trial ever sends
FORGED_K = 99999.0


class Mitm:
    """Forwards OP <-> TOP, records the genuine datagrams and injects attacks from its thread."""

    def __init__(self, top_port: int, seed: int = 1) -> None:
        self.client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client.bind((LOOPBACK, 0))
        self.upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.upstream.bind((LOOPBACK, 0))
        self.upstream.connect((LOOPBACK, top_port))
        self.foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.foreign.bind((LOOPBACK, 0))
        self.top_addr = (LOOPBACK, top_port)
        for s in (self.client, self.upstream, self.foreign):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
            s.setblocking(False)
        self.op_addr = None
        self.fwd: list[bytes] = []  # genuine OP -> TOP
        self.bwd: list[bytes] = []  # genuine TOP -> OP
        self.to_top = 0  # injected datagrams sent to the TOP
        self.to_op = 0
        self.kinds: dict[str, int] = {}
        self.inject = threading.Event()
        self.stop = threading.Event()
        self.rng = random.Random(seed)
        other = bytes(range(100, 132))  # not the stations' key
        self.forge_op = P.Sealer(other, "op")
        self.forge_top = P.Sealer(other, "top")
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def port(self) -> int:
        return self.client.getsockname()[1]

    def _run(self) -> None:
        # the forwarder is part of the link: at normal priority a busy machine can starve it past
        # the TOP's watchdog (hold, then safe stop), as it could not starve a real network
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try_realtime(20)
        sel = selectors.DefaultSelector()
        sel.register(self.client, selectors.EVENT_READ, 0)
        sel.register(self.upstream, selectors.EVENT_READ, 1)
        next_attack = 0.0
        while not self.stop.is_set():
            for key, _ in sel.select(0.001):
                sock = key.fileobj
                while True:
                    try:
                        data, addr = sock.recvfrom(65536)
                    except BlockingIOError:
                        break
                    if key.data == 0:
                        self.op_addr = addr
                        self.fwd.append(data)
                        self.upstream.send(data)
                    elif self.op_addr is not None:
                        self.bwd.append(data)
                        self.client.sendto(data, self.op_addr)
            now = time.monotonic()
            if self.inject.is_set() and now >= next_attack and self.fwd and self.bwd:
                next_attack = now + 0.004
                self._attack_batch()

    def _send_top(self, kind: str, data: bytes) -> None:
        self.upstream.send(data)
        self.to_top += 1
        self.kinds[kind] = self.kinds.get(kind, 0) + 1

    def _send_op(self, kind: str, data: bytes) -> None:
        self.client.sendto(data, self.op_addr)
        self.to_op += 1
        self.kinds[kind] = self.kinds.get(kind, 0) + 1

    def _mutants(self, genuine: list[bytes]) -> list[tuple[str, bytes]]:
        r = self.rng
        d = bytearray(r.choice(genuine[-200:]))
        out = []
        # modified: one ciphertext bit flipped, the counter moved to a fresh (huge) value so the
        # replay check passes and the tag check is what refuses it (and must not advance the window)
        m = bytearray(d)
        m[r.randrange(P.HEADER_LEN, len(m))] ^= 1 << r.randrange(8)
        m[12:20] = (2**63 + r.randrange(2**32)).to_bytes(8, "little")
        out.append(("modified", bytes(m)))
        m2 = bytearray(d)
        m2[r.randrange(P.HEADER_LEN, len(m2))] ^= 0x80  # same counter: a modified replay
        out.append(("modified_replay", bytes(m2)))
        out.append(("truncated", bytes(d[: r.randrange(0, len(d))])))
        out.append(("replayed_recent", bytes(d)))
        out.append(("replayed_old", r.choice(genuine[:50])))  # handshake, confirm, ARM, first commands
        head = bytearray(d[: P.HEADER_LEN])
        head[12:20] = (int.from_bytes(d[12:20], "little") + 100_000 + r.randrange(1000)).to_bytes(8, "little")
        out.append(("forged_header", bytes(head) + r.randbytes(r.randrange(16, 200))))
        out.append(("random", r.randbytes(r.randrange(0, 1500))))
        return out

    def _attack_batch(self) -> None:
        for kind, data in self._mutants(self.fwd):
            self._send_top(kind, data)
        for kind, data in self._mutants(self.bwd):
            self._send_op(kind, data)
        r = self.rng
        cmd = Command(10**9 + r.randrange(1000), 0.0, FORGED_X, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), arm=True).to_row()
        self._send_top("forged_key", self.forge_op.seal_rows(cmd)[0])
        self._send_top("forged_arm", self.forge_op.seal_body(P.Arm(777, 0.0)))
        self._send_top("reflected", r.choice(self.bwd[-100:]))  # the TOP's own datagram back to it
        tele = Telemetry(10**9, 0.0, FORGED_X, (0.0, 0.0, 50.0), 1, 0.0, 0.0, 0).to_row()
        k = StiffnessUpdate(10**9, 0.0, 0, FORGED_K, 0.01, True, 0.0).to_row()
        self._send_op("forged_key", self.forge_top.seal_rows(np.stack([tele, k]))[0])
        self._send_op("reflected", r.choice(self.fwd[-100:]))
        # straight to the TOP's port from an address it has never talked to
        self.foreign.sendto(r.choice([r.randbytes(r.randrange(0, 300)), self.fwd[0], r.choice(self.fwd[-100:])]), self.top_addr)
        self.to_top += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for s in (self.client, self.upstream, self.foreign):
            s.close()


def test_injected_datagrams_change_no_state_of_either_station(cluster):
    flags = ("--method", "mmt", "--fps", "1000")
    top, port = cluster.top(*flags)
    mitm = Mitm(port)
    try:
        op = cluster.op(mitm.port, *flags)
        top.wait_for(r"armed by operator request 1", 30)
        time.sleep(0.3)
        mitm.inject.set()
        time.sleep(1.5)  # attacks during the idle phase, the approach and the contact
        mitm.inject.clear()
        assert op.wait(60) == 0, op.stderr
        assert top.wait(20) == 0, top.stderr
        time.sleep(0.2)
    finally:
        mitm.close()
    # a batch every 4 ms for 1.5 s (fewer when this process is starved of CPU), each kind in every batch
    assert mitm.to_top > 400 and mitm.to_op > 300
    assert {"modified", "modified_replay", "truncated", "replayed_recent", "replayed_old", "forged_key", "forged_header",
            "random", "reflected", "forged_arm"} <= set(mitm.kinds)
    assert min(mitm.kinds.values()) >= 30

    # TOP: every genuine datagram accepted, every injected one refused, nothing reached the station
    top_final = read_mcap(cluster.tmp / "top.mcap", ["/metrics"])["/metrics"][-1]
    refused_top = sum(v for k, v in top_final.items() if k.startswith("endpoint_rejected_"))
    assert top_final["endpoint_received"] == len(mitm.fwd)
    assert refused_top == mitm.to_top
    assert top_final["endpoint_rejected_bad_tag"] > 0 and top_final["endpoint_rejected_replay"] > 0
    assert top_final["endpoint_rejected_malformed"] > 0
    assert top_final["rx_bad"] == 0 and top_final["rx_stale"] == 0 and top_final["rx_old"] == 0
    assert top_final["link_unknown_session"] == 0 and top_final["rt_sessions"] == 1
    assert top_final["rt_arm_requests"] == 1 and top_final["rt_arms"] == 1
    kinds = [e["kind"] for e in read_mcap(cluster.tmp / "top.mcap", ["/events"])["/events"]]
    assert kinds.count("established") == 1 and kinds.count("armed") == 1 and "disarmed" not in kinds
    cmds = read_rows(cluster.tmp / "top.mcap", "/op/command")
    assert len(cmds) > 1000 and np.all(np.diff(cmds[:, 1]) > 0)  # genuine, in order, no replay
    assert not np.any(np.all(np.isclose(cmds[:, 3:6], FORGED_X), axis=1))

    # OP: the same, and its model holds the measured stiffness, not the forged one
    res = cluster.result()
    ep = res["runtime"]["endpoint"]
    # the TOP sends until the OP's BYE reaches it; what arrives after the OP's last read is not counted
    assert len(mitm.bwd) - 20 <= ep["received"] <= len(mitm.bwd)
    assert sum(v for k, v in ep.items() if k.startswith("rejected_")) == mitm.to_op  # every injected one refused
    assert res["runtime"]["link"]["unknown_session"] == 0 and res["runtime"]["station_counters"]["rx_stale"] == 0
    m = res["metrics"]
    assert res["runtime"]["completed"] is True
    assert "0" in m["stiffness_estimate_n_per_m"], (m, kinds)  # the measured stiffness reached the OP
    assert m["stiffness_estimate_n_per_m"]["0"] == pytest.approx(2500, rel=0.05)
    assert abs(m["asynchrony_s"]) < 0.03  # direct link: felt and seen together
    tele = read_rows(cluster.tmp / "op.mcap", "/top/telemetry")
    assert not np.any(np.all(np.isclose(tele[:, 3:6], FORGED_X), axis=1))


class FasterPath:
    """Sits between the OP and the relay, forwarding both ways at once, and attacks from sockets of
    its own: every datagram of the OP is copied straight to the TOP (ahead of the relay's 100 ms:
    a faster path without the key), and every 4 ms a random datagram captured so far (either
    direction, old or not yet delivered) is replayed to the TOP or to the OP. Whatever reaches the
    attacking sockets is recorded with its arrival time and kind (the header is in clear)."""

    def __init__(self, relay_port: int, top_port: int, seed: int = 2) -> None:
        self.client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client.bind((LOOPBACK, 0))
        self.upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.upstream.bind((LOOPBACK, 0))
        self.upstream.connect((LOOPBACK, relay_port))
        self.racer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # to the TOP, from an address it never validated
        self.racer.bind((LOOPBACK, 0))
        self.racer.connect((LOOPBACK, top_port))
        self.replayer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # to the OP, likewise
        self.replayer.bind((LOOPBACK, 0))
        for s in (self.client, self.upstream, self.racer, self.replayer):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
            s.setblocking(False)
        self.op_addr = None
        self.fwd: list[bytes] = []
        self.bwd: list[bytes] = []
        self.raced = 0
        self.replayed_top = 0
        self.replayed_op = 0
        self.to_attacker: list[tuple[int, int]] = []  # (time.time_ns(), kind) of what the attacking sockets received
        self.stop = threading.Event()
        self.rng = random.Random(seed)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def port(self) -> int:
        return self.client.getsockname()[1]

    def _run(self) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try_realtime(20)
        sel = selectors.DefaultSelector()
        for i, s in enumerate((self.client, self.upstream, self.racer, self.replayer)):
            sel.register(s, selectors.EVENT_READ, i)
        next_replay = 0.0
        r = self.rng
        while not self.stop.is_set():
            for key, _ in sel.select(0.001):
                while True:
                    try:
                        data, addr = key.fileobj.recvfrom(65536)
                    except BlockingIOError:
                        break
                    except OSError:  # ICMP port unreachable once a station has exited
                        break
                    if key.data == 0:  # the OP: forward, and race a copy straight to the TOP
                        self.op_addr = addr
                        self.fwd.append(data)
                        self.raced += self._send(self.racer, data)
                        self._send(self.upstream, data)
                    elif key.data == 1:
                        self.bwd.append(data)
                        if self.op_addr is not None:
                            self.client.sendto(data, self.op_addr)
                    else:
                        self.to_attacker.append((time.time_ns(), data[3] if len(data) > 3 else -1))
            now = time.monotonic()
            if now >= next_replay and self.fwd and self.bwd and self.op_addr is not None:
                next_replay = now + 0.004
                self.replayed_top += self._send(self.racer, r.choice(self.fwd))
                self.replayed_op += self._send(self.replayer, r.choice(self.bwd), self.op_addr)

    @staticmethod
    def _send(sock: socket.socket, data: bytes, addr=None) -> int:
        try:
            sock.send(data) if addr is None else sock.sendto(data, addr)
        except OSError:  # a station has exited
            return 0
        return 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for s in (self.client, self.upstream, self.racer, self.replayer):
            s.close()


def test_a_faster_path_and_random_replays_change_neither_the_peer_nor_the_session(cluster):
    """A process that sees the OP's datagrams and copies them straight to the TOP, ahead of the
    relay, plus random replays of captured datagrams in both directions from the whole session:
    the TOP and the OP keep their validated peer address, no datagram ever goes to the attacker
    once the session is established (during the handshake only answers to the copies of the OP's
    HANDSHAKE, which cannot establish anything), no hold, no stale command, a valid trial."""
    flags = ("--method", "mdt", "--fps", "1000")
    top, port = cluster.top()  # the OP proposes the session
    relay, rport = cluster.relay(port, "--delay", "200ms", "--duration", "120")
    fp = FasterPath(rport, port)
    try:
        op = cluster.op(fp.port, *flags)
        assert op.wait(60) == 0, op.stderr
        assert top.wait(20) == 0, top.stderr
        time.sleep(0.2)
    finally:
        fp.close()
        relay.stop()
    assert fp.raced > 3000 and fp.replayed_top > 500 and fp.replayed_op > 500

    trace = read_mcap(cluster.tmp / "top.mcap", ["/top/trace"])["/top/trace"]
    gaps = np.diff([r["log_time_ns"] for r in trace]) * 1e-9
    events = read_mcap(cluster.tmp / "top.mcap", ["/events"])["/events"]
    established = next(e["log_time_ns"] for e in events if e["kind"] == "established")
    kinds = [e["kind"] for e in events]
    if "hold" in kinds and gaps.max() > 0.02:  # a starved process, not the attack (no hold without one)
        pytest.skip(f"the TOP's loop stalled for {gaps.max():.3f} s (loaded machine) and its watchdog held")
    assert kinds.count("established") == 1 and "hold" not in kinds and "path_probe" not in kinds
    assert "path_migrated" not in kinds and "peer_lost" not in kinds
    # nothing to the attacker after the session was established; before, only answers to copied HANDSHAKEs
    assert [k for t, k in fp.to_attacker if t > established] == []
    assert {k for _, k in fp.to_attacker} <= {P.HANDSHAKE_ACK}

    final = read_mcap(cluster.tmp / "top.mcap", ["/metrics"])["/metrics"][-1]
    assert final["link_off_path"] > 1000  # the raced copies were seen, verified and ignored
    assert final["link_path_migrations"] == 0 and final["link_path_challenges"] == 0
    assert final["rx_stale"] == 0 and final["rx_late"] == 0 and final["rt_holds"] == 0 and final["rt_safe_stops"] == 0
    assert final["rt_stalls"] <= int((gaps > 0.015).sum())  # a stall-hold only where the machine stalled the TOP
    assert final["rt_sessions"] == 1 and final["rt_arms"] == 1
    cmds = read_rows(cluster.tmp / "top.mcap", "/op/command")
    assert len(cmds) > 1000 and np.all(np.diff(cmds[:, 1]) > 0)  # every command once, in order

    res = cluster.result()
    rt = res["runtime"]
    assert rt["valid"] is True and rt["invalid_reason"] is None
    assert rt["link"]["path_migrations"] == 0 and rt["link"]["path_challenges"] == 0
    assert rt["station_counters"]["rx_stale"] == 0
    assert rt["top_status_final"] == "running"
    assert res["metrics"]["stiffness_estimate_n_per_m"]["0"] == pytest.approx(2500, rel=0.05)
