"""Benchmark of the link layer of one real-time tick: ``Link.service()`` + ``Link.send_rows()``.

Two :class:`~mdteleop.net.link.Link` objects (an OP and a TOP) talk over real UDP loopback:
after the handshake, every tick the OP sends one COMMAND row, the TOP services its link (one
DATA datagram pending) and sends one TELEMETRY plus one STIFFNESS row, and the OP services
its link. Each call is timed on its own (``time.perf_counter_ns``); printed per process are
the p50/p99 of ``service()`` and of ``send_rows()`` and of their sum per tick, the link's
share of a tick (issue 10's budget: 12 us median per process). Heartbeats run as in a real
session (every ``heartbeat_interval_s``), so a few ticks receive two datagrams.

``--rate`` paces the ticks (default 4000 Hz: sleep, then busy-wait the last ``--spin-us`` (60 us), as the
runtimes' loop does; the caches cool between ticks as in the real loop; 0: a tight loop).
The cyclic garbage collector is off during the measurement, as in the runtimes' loops.

    python benchmarks/bench_link.py [--ticks 20000] [--rate 4000] [--spin-us 60] [--repeat 3]
"""

from __future__ import annotations

import argparse
import gc
import sys
import time

import numpy as np

from mdteleop.core.messages import Command, StiffnessUpdate, Telemetry
from mdteleop.net.link import Link, LinkConfig
from mdteleop.net.udp import UdpEndpoint

KEY = bytes(range(32))
MAX_TICKS = 10_000_000  # bound of --ticks (four int64 timing arrays of this length: 320 MB)
MAX_RATE_HZ = 100_000.0  # bound of --rate
MAX_SPIN_US = 1e6  # bound of --spin-us (a whole second: a tick of at least 1 Hz)


def connect(rate_hz: float) -> tuple[Link, Link]:
    """An established (OP, TOP) pair of links on 127.0.0.1."""
    top_ep = UdpEndpoint("127.0.0.1:0", KEY, "top")
    op_ep = UdpEndpoint("127.0.0.1:0", KEY, "op", peer=top_ep.address)
    op, top = Link(op_ep, LinkConfig(rate_hz=rate_hz)), Link(top_ep, LinkConfig(rate_hz=rate_hz))
    end = time.monotonic() + 5.0
    while not (op.established and top.established):
        if time.monotonic() > end:
            raise SystemExit("bench_link: the links did not establish within 5 s")
        op.service()
        top.service()
        time.sleep(0.001)
    for _ in range(20):  # the CONFIRM and first heartbeats: out of the measurement
        op.service()
        top.service()
        time.sleep(0.001)
    return op, top


def run(ticks: int, rate_hz: float, spin_s: float = 60e-6) -> dict[str, np.ndarray]:
    """Per-call times [ns] of ``ticks`` ticks: op_send, top_service, top_send, op_service."""
    op, top = connect(rate_hz if rate_hz > 0 else 4000.0)
    cmd = Command(1, 0.5, (0.01, 0.02, 0.1), (0.0, 0.0, -0.2), (0.0, 0.0, 1.0)).to_row()[None, :]
    tele = np.stack([Telemetry(2, 0.5, (0.01, 0.02, 0.099), (0.0, 0.0, 1.2), 1, 0.499, 0.0004, 1).to_row(),
                     StiffnessUpdate(3, 0.5, 17, 2500.0, 0.05, True, 0.45).to_row()])
    t = {k: np.empty(ticks, dtype=np.int64) for k in ("op_send", "top_service", "top_send", "op_service")}
    op_send, top_svc, top_send, op_svc = t["op_send"], t["top_service"], t["top_send"], t["op_service"]
    pc, clock = time.perf_counter_ns, time.monotonic
    period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
    got_top = got_op = 0
    gc.collect()
    gc.disable()
    try:
        next_s = clock()
        for i in range(ticks):
            cmd[0, 1] = i  # a new sequence number per tick, as the stations send
            tele[:, 1] = i
            t0 = pc()
            op.send_rows(cmd)
            t1 = pc()
            ib = top.service(clock())
            t2 = pc()
            got_top += len(ib.rows)
            t3 = pc()
            top.send_rows(tele)
            t4 = pc()
            ib = op.service(clock())
            t5 = pc()
            got_op += len(ib.rows)
            op_send[i], top_svc[i], top_send[i], op_svc[i] = t1 - t0, t2 - t1, t4 - t3, t5 - t4
            if period_s:
                # sleep, then busy-wait the last spin_s as the runtimes' loop does (rt.loop):
                # a CPU woken from idle right at the tick would charge its wake-up to the link
                next_s += period_s
                wait = next_s - clock() - spin_s
                if wait > 0:
                    time.sleep(wait)
                while clock() < next_s:
                    pass
    finally:
        gc.enable()
        op.close(close_endpoint=True)
        top.close(close_endpoint=True)
    # loopback may drop under load; far fewer rows than sent means the figures are not of the usual tick
    if got_top < 0.99 * ticks or got_op < 0.99 * 2 * ticks:
        raise SystemExit(f"bench_link: rows received TOP {got_top} of {ticks}, OP {got_op} of {2 * ticks}")
    return t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=20000, help=f"ticks per run (1..{MAX_TICKS})")
    ap.add_argument("--rate", type=float, default=4000.0, help=f"tick rate [Hz] (0: tight loop; at most {MAX_RATE_HZ:g})")
    ap.add_argument("--spin-us", type=float, default=60.0,
                    help=f"busy-wait before each paced tick [us] (the loop's sleep overshoot; 0..{MAX_SPIN_US:g})")
    ap.add_argument("--repeat", type=int, default=3, help="runs; the one with the lowest per-tick median is printed (1..20)")
    a = ap.parse_args(argv)
    if not 1 <= a.ticks <= MAX_TICKS:
        ap.error(f"--ticks {a.ticks} not in 1..{MAX_TICKS}")
    if not (0.0 <= a.rate <= MAX_RATE_HZ):
        ap.error(f"--rate {a.rate} not in 0..{MAX_RATE_HZ:g}")
    if not 0.0 <= a.spin_us <= MAX_SPIN_US:
        ap.error(f"--spin-us {a.spin_us} not in 0..{MAX_SPIN_US:g}")
    if not 1 <= a.repeat <= 20:
        ap.error(f"--repeat {a.repeat} not in 1..20")
    best = None
    for _ in range(a.repeat):
        t = run(a.ticks, a.rate, a.spin_us * 1e-6)
        score = np.median(t["op_send"] + t["op_service"]) + np.median(t["top_send"] + t["top_service"])
        if best is None or score < best[0]:
            best = (score, t)
    t = best[1]
    us = 1e-3

    def line(name: str, v: np.ndarray) -> str:
        return f"{name:22s} p50 {np.median(v) * us:6.2f} us   p99 {np.percentile(v, 99) * us:6.2f} us"

    rate = f"{a.rate:g} Hz" if a.rate else "tight loop"
    print(f"link per tick over UDP loopback, {a.ticks} ticks at {rate} (best of {a.repeat} runs by median)")
    print(line("OP  service (1 DATA)", t["op_service"]))
    print(line("OP  send_rows (1 row)", t["op_send"]))
    print(line("OP  service + send", t["op_service"] + t["op_send"]))
    print(line("TOP service (1 DATA)", t["top_service"]))
    print(line("TOP send_rows (2 rows)", t["top_send"]))
    print(line("TOP service + send", t["top_service"] + t["top_send"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
