from __future__ import annotations

import io
import random
import select
import struct
import time

import numpy as np
import pytest

from mdteleop.core.messages import Command
from mdteleop.net import relay as relay_mod
from mdteleop.net.relay import GilbertElliottLoss, Impairment, Relay, relay_main
from mdteleop.net.udp import UdpEndpoint

from .helpers import KEY, LOOPBACK, RawPeer, wait_until

PKT = struct.Struct("<Qq")  # sequence number, send time [perf_counter_ns]


@pytest.fixture
def net():
    """client (OP side) -> relay -> server (TOP side), all on loopback; yields a factory for the relay."""
    client, server = RawPeer(), RawPeer()
    relays = []

    def make(forward=None, backward=None, seed=0, **kw) -> Relay:
        r = Relay(f"{LOOPBACK}:0", server.address, forward, backward, seed=seed, **kw)
        r.start()
        relays.append(r)
        return r

    yield client, server, make
    for r in relays:
        r.stop()
    client.close()
    server.close()


def send_numbered(client: RawPeer, server: RawPeer, dest, n: int, spacing_s: float, inbox: list) -> None:
    """Send n numbered packets, draining the server meanwhile (so no socket buffer overflows)."""
    for i in range(n):
        client.send(PKT.pack(i, time.perf_counter_ns()) + b"p" * 48, dest)
        inbox.extend(server.recv_all())
        if spacing_s:
            t = time.perf_counter() + spacing_s
            while time.perf_counter() < t:
                pass


def ids(inbox) -> list[int]:
    return [PKT.unpack_from(d)[0] for d, _ in inbox]


def test_delay_forward_and_backward(net):
    client, server, make = net
    relay = make(Impairment(delay_s=0.040), Impairment(delay_s=0.020))
    fwd, rtt = [], []
    for i in range(15):
        client.send(PKT.pack(i, time.perf_counter_ns()), relay.listen_address)
        end = time.monotonic() + 1.0
        got = None
        while time.monotonic() < end and got is None:
            # block in select (releases the GIL for the relay thread) instead of spinning
            select.select([server.sock, client.sock], [], [], 0.1)
            for d, addr in server.recv_all():
                t_now = time.perf_counter_ns()
                fwd.append((t_now - PKT.unpack_from(d)[1]) * 1e-9)
                server.send(d, addr)  # echo back through the relay
            for d, _ in client.recv_all():
                got = (time.perf_counter_ns() - PKT.unpack_from(d)[1]) * 1e-9
        assert got is not None, f"packet {i} did not come back"
        rtt.append(got)
    fwd, rtt = np.array(fwd), np.array(rtt)
    assert fwd.min() >= 0.040 and rtt.min() >= 0.060  # never early
    assert np.median(fwd) < 0.040 + 0.004
    assert np.median(rtt) < 0.060 + 0.006
    # the counter is bumped after the send returns, so the relay thread may still be on it
    assert wait_until(lambda: relay.stats.forward.sent == 15 and relay.stats.backward.sent == 15, 1.0)
    assert relay.stats.forward.mean_delay_s == pytest.approx(0.040, abs=1e-6)


def test_loss_rate_near_configured(net):
    client, server, make = net
    relay = make(Impairment(loss=0.2), seed=3)
    inbox: list = []
    send_numbered(client, server, relay.listen_address, 2000, 20e-6, inbox)
    st = relay.stats.forward
    assert wait_until(lambda: st.lost + st.sent == 2000 and len(inbox) == st.sent, 2.0, lambda: inbox.extend(server.recv_all()))
    assert st.lost + st.sent == 2000
    assert st.lost / 2000 == pytest.approx(0.2, abs=0.04)  # binomial sd 0.009
    assert len(set(ids(inbox))) == len(inbox) == st.sent


def drop_pattern(net, seed: int, **imp) -> set[int]:
    client, server, make = net
    relay = make(Impairment(**imp), seed=seed)
    inbox: list = []
    send_numbered(client, server, relay.listen_address, 300, 20e-6, inbox)
    st = relay.stats.forward
    assert wait_until(lambda: st.lost + st.sent == 300 and len(inbox) == st.sent, 2.0, lambda: inbox.extend(server.recv_all()))
    relay.stop()
    return set(range(300)) - set(ids(inbox))


def test_same_seed_same_drop_pattern(net):
    a = drop_pattern(net, 7, loss=0.3)
    b = drop_pattern(net, 7, loss=0.3)
    c = drop_pattern(net, 8, loss=0.3)
    assert a == b
    assert a != c
    assert 40 < len(a) < 140
    # the delay/jitter settings draw from their own stream: the drop pattern does not change
    assert drop_pattern(net, 7, loss=0.3, jitter_s=0.002) == a


def test_same_seed_same_bursty_pattern(net):
    a = drop_pattern(net, 11, loss=0.2, burst_len=5.0)
    b = drop_pattern(net, 11, loss=0.2, burst_len=5.0)
    assert a == b and len(a) > 10
    runs, prev = [], None
    for i in sorted(a):
        if prev is not None and i == prev + 1:
            runs[-1] += 1
        else:
            runs.append(1)
        prev = i
    assert np.mean(runs) > 2.0  # bursts, not isolated drops (Bernoulli 0.2 gives about 1.25)


@pytest.mark.parametrize("reorder", [False, True])
def test_jitter_with_and_without_reordering(net, reorder):
    client, server, make = net
    relay = make(Impairment(delay_s=0.010, jitter_s=0.004, reorder=reorder), seed=5)
    inbox: list = []
    send_numbered(client, server, relay.listen_address, 400, 200e-6, inbox)
    assert wait_until(lambda: len(inbox) == 400, 2.0, lambda: inbox.extend(server.recv_all()))
    got = ids(inbox)
    assert sorted(got) == list(range(400))
    inversions = sum(1 for x, y in zip(got, got[1:]) if y < x)
    if reorder:
        assert inversions > 10
    else:
        assert inversions == 0


def test_duplication_and_sealed_replay_detection(net):
    """Sealed datagrams through a duplicating relay: every duplicate is refused as a replay."""
    _, server_raw, make = net
    server_raw.close()
    top = UdpEndpoint(f"{LOOPBACK}:0", KEY, "top")
    relay = Relay(f"{LOOPBACK}:0", top.address, Impairment(duplicate=0.5), seed=2)
    relay.start()
    op = UdpEndpoint(f"{LOOPBACK}:0", KEY, "op", peer=relay.listen_address)
    try:
        got = []
        for i in range(300):
            op.send_rows(Command(i, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).to_row())
            got.extend(top.poll())
        st = relay.stats.forward
        assert wait_until(lambda: len(got) + top.counters.rejected["replay"] == 300 + st.duplicated, 2.0, lambda: got.extend(top.poll()))
        assert len(got) == 300
        assert top.counters.rejected["replay"] == st.duplicated
        assert st.duplicated / 300 == pytest.approx(0.5, abs=0.1)
        assert [int(r.packet.body.rows[0, 1]) for r in got] == list(range(300))  # no reordering by default
    finally:
        relay.stop()
        op.close()
        top.close()


def test_second_client_is_foreign_while_first_is_active(net):
    client, server, make = net
    relay = make()
    other = RawPeer()
    try:
        client.send(b"first", relay.listen_address)
        assert wait_until(lambda: relay.stats.forward.sent == 1, 1.0)
        other.send(b"intruder", relay.listen_address)
        assert wait_until(lambda: relay.stats.foreign == 1, 1.0)
        inbox = []
        assert wait_until(lambda: len(inbox) == 1, 1.0, lambda: inbox.extend(server.recv_all()))
        assert inbox[0][0] == b"first"
        server.send(b"reply", inbox[0][1])
        back: list = []
        assert wait_until(lambda: len(back) == 1, 1.0, lambda: back.extend(client.recv_all()))
        assert back[0][0] == b"reply" and back[0][1] == relay.listen_address
        assert other.recv_all() == []
        assert relay.stats.client == client.address
    finally:
        other.close()


def test_gilbert_elliott_statistics():
    ge = GilbertElliottLoss.from_mean(0.1, 5.0, random.Random(1))
    draws = np.array([ge.lost() for _ in range(200_000)])
    assert draws.mean() == pytest.approx(0.1, abs=0.01)
    edges = np.flatnonzero(np.diff(np.r_[0, draws.astype(int), 0]))
    bursts = edges[1::2] - edges[::2]
    assert bursts.mean() == pytest.approx(5.0, rel=0.1)
    with pytest.raises(ValueError, match="burst_len"):
        GilbertElliottLoss.from_mean(0.1, 0.5, random.Random(1))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(delay_s=-0.1), "delay_s=-0.1"),
        (dict(jitter_s=float("nan")), "jitter_s=nan"),
        (dict(loss=1.5), "loss=1.5"),
        (dict(duplicate=-0.1), "duplicate=-0.1"),
        (dict(loss=0.1, burst_len=0.5), "burst_len=0.5"),
    ],
)
def test_impairment_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Impairment(**kwargs)


def test_relay_main_runs_for_duration_and_prints_counters(net):
    client, server, _ = net
    out = io.StringIO()
    started = []

    def on_start(relay):
        started.append(relay.listen_address)
        client.send(b"x" * 20, relay.listen_address)

    t = time.monotonic()
    stats = relay_main(f"{LOOPBACK}:0", f"{server.address[0]}:{server.address[1]}", 0.01, 0.02, 0.0, 0.0, 0.0, False, 1, 0.3,
                       out=out, on_start=on_start)
    assert 0.25 < time.monotonic() - t < 1.5
    text = out.getvalue()
    assert "forward 10 ms" in text and "backward 20 ms" in text
    assert "forward  received 1" in text and "backward received 0" in text
    assert stats.forward.received == 1 and stats.forward.sent == 1
    assert server.recv_all()[0][0] == b"x" * 20
    with pytest.raises(ValueError, match="loss=2"):
        relay_main(f"{LOOPBACK}:0", "127.0.0.1:9", loss=2.0, duration_s=0.1, out=out)
    with pytest.raises(ValueError, match="listen address"):
        relay_main("nonsense", "127.0.0.1:9", duration_s=0.1, out=out)


def test_restarted_client_takes_over_after_idle(net):
    client, server, make = net
    relay = make(client_idle_s=0.1)
    restarted = RawPeer()  # a restarted OP: same host, new port
    try:
        client.send(b"old", relay.listen_address)
        assert wait_until(lambda: relay.stats.client == client.address, 1.0)
        time.sleep(0.2)
        restarted.send(b"new", relay.listen_address)
        assert wait_until(lambda: relay.stats.client == restarted.address, 1.0)
        inbox: list = []
        assert wait_until(lambda: len(inbox) == 2, 1.0, lambda: inbox.extend(server.recv_all()))
        server.send(b"reply", inbox[-1][1])
        back: list = []
        assert wait_until(lambda: len(back) == 1, 1.0, lambda: back.extend(restarted.recv_all()))
        assert back[0][0] == b"reply" and client.recv_all() == []
        assert relay.stats.foreign == 0
    finally:
        restarted.close()


def test_listen_port_in_use_is_a_clear_error(net):
    client, server, _ = net
    with pytest.raises(OSError, match=f"cannot listen on {LOOPBACK}:{server.address[1]}"):
        Relay(server.address, client.address)
    with pytest.raises(ValueError, match="does not resolve"):
        Relay(f"{LOOPBACK}:0", "no-such-host.invalid:9")


def test_release_slack_is_bounded():
    for bad in (-1e-6, 2e-3, float("nan")):
        with pytest.raises(ValueError, match="release_slack_s="):
            Relay(f"{LOOPBACK}:0", f"{LOOPBACK}:9", release_slack_s=bad)


def _wakeups(net, slack_s: float, n: int = 150, spacing_s: float = 0.001, delay_s: float = 0.010) -> int:
    """The relay's wake-ups while n datagrams at a fixed spacing pass through it with ``slack_s``."""
    client, server, make = net
    relay = make(Impairment(delay_s=delay_s), release_slack_s=slack_s)
    got = 0
    for i in range(n):
        client.send(PKT.pack(i, time.perf_counter_ns()), relay.listen_address)
        time.sleep(spacing_s)  # sleeping, not spinning: the relay thread needs the GIL
        got += len(server.recv_all())
    assert wait_until(lambda: (got + len(server.recv_all())) >= n or relay.stats.forward.sent >= n, 2.0)
    assert relay.stats.forward.sent == n
    return relay.wakeups


def _delays(net, relay, n: int = 10) -> list[float]:
    """Send n datagrams one at a time through ``relay``; their delays [s] on arrival at the server."""
    client, server, _ = net
    out = []
    for i in range(n):
        client.send(PKT.pack(i, time.perf_counter_ns()), relay.listen_address)
        got = None
        end = time.monotonic() + 1.0
        while got is None and time.monotonic() < end:
            select.select([server.sock], [], [], 0.05)
            for d, _ in server.recv_all():
                got = (time.perf_counter_ns() - PKT.unpack_from(d)[1]) * 1e-9
        assert got is not None, f"datagram {i} did not arrive"
        out.append(got)
    return out


@pytest.mark.skipif(relay_mod.SO_TIMESTAMPNS is None, reason="no kernel receive timestamps here")
def test_arrivals_wake_nothing_and_releases_share_wakeups_within_the_slack(net):
    n = 150
    # kernel-stamped arrivals wait in the socket for the next release's wake-up: about one per
    # datagram (its release) instead of two (its arrival and its release)
    w0 = _wakeups(net, 0.0, n)
    assert w0 < 1.4 * n, w0
    # a slack of more than two spacings puts two or more releases in one wake-up
    w1 = _wakeups(net, 1e-3, n, spacing_s=0.0003)
    assert w1 < 0.7 * n, w1
    # never early, late by the slack at most (plus the scheduling of a loaded machine)
    _, _, make = net
    for d in _delays(net, make(Impairment(delay_s=0.020), release_slack_s=1e-3)):
        assert 0.020 <= d < 0.020 + 1e-3 + 0.010, d


def test_without_kernel_timestamps_arrivals_are_stamped_when_read(net, monkeypatch):
    monkeypatch.setattr(relay_mod, "SO_TIMESTAMPNS", None)
    n = 100
    w = _wakeups(net, 0.0, n)
    assert w >= 1.5 * n, w  # every arrival woke it up, and every release
    _, _, make = net
    for d in _delays(net, make(Impairment(delay_s=0.020))):
        assert 0.020 <= d < 0.020 + 0.010, d


@pytest.mark.skipif(relay_mod.SO_TIMESTAMPNS is None, reason="no kernel receive timestamps here")
@pytest.mark.parametrize("step_s", [10.0, -10.0])
def test_a_wall_clock_step_does_not_release_early(net, monkeypatch, step_s):
    # the kernel stamped the datagrams on the wall clock before the step, the relay maps them after
    monkeypatch.setattr(relay_mod, "_realtime_ns", lambda: time.time_ns() + int(step_s * 1e9))
    _, _, make = net
    relay = make(Impairment(delay_s=0.020), Impairment(delay_s=0.020))
    for d in _delays(net, relay):
        assert 0.020 <= d < 0.020 + 0.010, d
    assert relay.stats.forward.mean_delay_s == pytest.approx(0.020, abs=1e-6)


def test_the_relay_starts_without_the_wire_protocol():
    """The relay forwards datagrams unopened: importing it (and the CLI's relay command) must not pull
    in numpy, numba's row codec or the cipher, which cost ~0.7 s of CPU at every start."""
    import subprocess
    import sys

    code = ("import sys; import mdteleop.net.relay, mdteleop.cli.net_cmds; "
            "print(sorted(m for m in ('numpy', 'numba', 'cryptography', 'mdteleop.net.protocol') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
