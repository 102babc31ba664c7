"""End to end: OP and TOP links through the relay (own process) with delay, jitter, loss and
duplication, the OP driven by the real-time loop at 1 kHz. Slow (about 4 s)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from mdteleop.core.messages import Command, Telemetry
from mdteleop.net.link import Link, LinkConfig
from mdteleop.net.udp import UdpEndpoint
from mdteleop.rt.loop import RtLoop

from .helpers import KEY, LOOPBACK, wait_until


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOPBACK, 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_links_through_impaired_relay_process():
    cfg = LinkConfig(rate_hz=1000.0)  # both ends at the rate the loop below runs
    top_ep = UdpEndpoint(f"{LOOPBACK}:0", KEY, "top")
    port = free_port()
    code = (
        "import sys; from mdteleop.net.relay import relay_main; "
        f"relay_main('{LOOPBACK}:{port}', '{LOOPBACK}:{top_ep.address[1]}', 0.05, 0.05, 0.003, 0.05, 0.05, False, 4, 3.5, out=sys.stdout)"
    )
    relay = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert relay.stdout.readline().startswith("relay ")
        op_ep = UdpEndpoint(f"{LOOPBACK}:0", KEY, "op", peer=(LOOPBACK, port))
        op, top = Link(op_ep, cfg), Link(top_ep, cfg)
        assert wait_until(lambda: op.established and top.established, 2.0, lambda: (op.service(), top.service()))
        received: list[np.ndarray] = []
        sent = [0]

        def tick(t_s: float, k: int) -> None:
            op.send_rows(Command(sent[0], t_s, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).to_row())
            sent[0] += 1
            ib = top.service()
            if len(ib.rows):
                received.append(ib.rows)
                last = ib.rows[-1]
                top.send_rows(Telemetry(k, t_s, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0), int(last[1]), last[2], 0.0, 1).to_row())
            op.service()

        stats = RtLoop(tick, 1000.0).run(2.0)
        deadline = time.monotonic() + 0.3
        while time.monotonic() < deadline:
            ib = top.service()
            if len(ib.rows):
                received.append(ib.rows)
            op.service()
            time.sleep(0.001)
        out, _ = relay.communicate(timeout=10)
    finally:
        if relay.poll() is None:
            relay.kill()
            relay.wait()
    rows = np.concatenate(received)
    seqs = rows[:, 1].astype(int)
    assert np.all(np.diff(seqs) > 0)  # in order, no duplicates delivered
    assert len(seqs) / sent[0] == pytest.approx(0.95, abs=0.04)  # 5 % loss
    assert top_ep.counters.rejected["replay"] > 0  # relay duplicates refused
    assert top_ep.counters.rejected["bad_tag"] == 0 and top_ep.counters.rejected["malformed"] == 0
    assert op.rtt_s is not None and 0.09 < op.rtt_s < 0.2  # 2 x 50 ms plus jitter and service granularity
    assert top.counters.unknown_session == 0
    assert "forward  received" in out and stats.ticks > 0
