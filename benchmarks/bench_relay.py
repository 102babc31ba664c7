"""Benchmark of the relay (``mdteleop relay``) at the stations' traffic: its CPU and its release error.

Runs ``mdteleop relay`` as a process (SCHED_FIFO 40 when granted, as in the three-process run)
between two UDP sockets of this process that play OP and TOP: a loop at ``--rate`` (default
4 kHz) sends one datagram each way per tick, as the stations do (8,000 datagrams a second
through the relay at 4 kHz). Each datagram carries its send time (``CLOCK_REALTIME``); the
receiving socket takes the kernel's receive time (``SO_TIMESTAMPNS``), so the figure does not
depend on when this process gets to read it. Prints

* the relay's CPU during the run (user + system from ``/proc``, % of one core) and its wake-ups;
* per direction the *release error* = receive time - send time - configured delay [µs]
  (p50/p99/p99.9/max and the smallest: a datagram is never released early, so the smallest is
  the loopback's own latency, a few µs), the datagrams that did not arrive and those that came
  early (the send and receive times are on ``CLOCK_REALTIME``, which a clock daemon may step by
  some 100 µs now and then: a single early datagram is such a step, not the relay).

    python benchmarks/bench_relay.py [--seconds 20] [--rate 4000] [--delay 100ms] [--realtime]

``--delay`` is the round trip (half each way, as ``mdteleop relay --delay``). ``--realtime``
runs the OP/TOP loop of this process under SCHED_FIFO 50 too. Run it on an otherwise idle
machine: another job's load shows up in the error and the CPU.
"""

from __future__ import annotations

import argparse
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mdteleop.rt.loop import RATE_4KHZ, RtLoop
from mdteleop.units import parse_quantity

PKT = struct.Struct("<Iq")  # sequence number, send time [ns, CLOCK_REALTIME]
PAD = b"\0" * 120  # a DATA datagram of the stations is ~130 bytes
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux (asm-generic); Python does not name it
TS = struct.Struct("@ll")  # struct timespec
ANC = socket.CMSG_SPACE(TS.size)


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _drain(sock: socket.socket, out: list, delay_ns: int) -> tuple | None:
    """Read all queued datagrams; appends (sequence, error [ns]) to ``out``; returns the last sender."""
    addr = None
    while True:
        try:
            data, anc, _, addr_now = sock.recvmsg(256, ANC)
        except BlockingIOError:
            return addr
        addr = addr_now
        seq, sent = PKT.unpack_from(data)
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                s, ns = TS.unpack(raw)
                out.append((seq, s * 1_000_000_000 + ns - sent - delay_ns))


def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="length of the measured run [s], 1..600")
    ap.add_argument("--rate", type=float, default=RATE_4KHZ, help="datagrams per second each way [Hz], 100..8000")
    ap.add_argument("--delay", default="100ms", help="round-trip delay of the relay (half each way)")
    ap.add_argument("--realtime", action="store_true", help="run this process's OP/TOP loop under SCHED_FIFO")
    a = ap.parse_args()
    if not 1.0 <= a.seconds <= 600.0:
        ap.error(f"--seconds {a.seconds:g} not in 1..600")
    if not 100.0 <= a.rate <= 8000.0:
        ap.error(f"--rate {a.rate:g} not in 100..8000 Hz")
    try:
        rtt = parse_quantity(a.delay, "time")
    except ValueError as e:
        ap.error(f"--delay {a.delay!r}: {e}")
    if not 0.0 <= rtt <= 10.0:
        ap.error(f"--delay {a.delay!r} not in 0..10 s")
    delay_ns = int(round(rtt / 2 * 1e9))

    op, top = _socket(), _socket()
    with tempfile.TemporaryDirectory() as tmp:
        err = Path(tmp) / "relay.err"
        relay = subprocess.Popen(
            [sys.executable, "-m", "mdteleop.cli.main", "relay", "--listen", "127.0.0.1:0",
             "--to", f"127.0.0.1:{top.getsockname()[1]}", "--delay", a.delay],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(err, "wb"),  # noqa: SIM115
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            port = None
            end = time.monotonic() + 60.0
            while port is None and time.monotonic() < end:
                for line in err.read_text(errors="replace").splitlines():
                    if line.startswith("relay 127.0.0.1:"):
                        port = int(line.split(":", 1)[1].split()[0])
                time.sleep(0.05)
            if port is None:
                raise SystemExit(f"the relay did not start:\n{err.read_text()}")
            dest = ("127.0.0.1", port)
            fwd: list = []
            bwd: list = []
            back = [None]  # the relay's address towards the TOP, learnt from the first forward datagram
            seq = [0]
            sent_back = [0]
            n_ticks = int(round(a.seconds * a.rate))
            cpu0 = [0.0, 0.0]

            def tick(t_s: float, k: int) -> None:
                if k == int(a.rate):  # one second of warm-up before the CPU is counted
                    cpu0[:] = [_cpu_s(relay.pid), time.monotonic()]
                i = seq[0] = seq[0] + 1
                op.sendto(PKT.pack(i, time.time_ns()) + PAD, dest)
                addr = _drain(top, fwd, delay_ns)
                if addr is not None:
                    back[0] = addr
                if back[0] is not None:
                    top.sendto(PKT.pack(i, time.time_ns()) + PAD, back[0])
                    sent_back[0] += 1
                _drain(op, bwd, delay_ns)

            loop = RtLoop(tick, a.rate, realtime=a.realtime)
            st = loop.run(max_ticks=n_ticks + int(a.rate))
            cpu1 = [_cpu_s(relay.pid), time.monotonic()]
            t_end = time.monotonic() + rtt + 0.2  # what is still in flight
            while time.monotonic() < t_end:
                _drain(top, fwd, delay_ns)
                _drain(op, bwd, delay_ns)
                time.sleep(0.001)
        finally:
            relay.terminate()
            relay.wait(10.0)
        summary = err.read_text(errors="replace").strip().splitlines()
    share = (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1])
    print(f"relay at {a.rate:g} datagrams/s each way, delay {a.delay} round trip, {a.seconds:g} s: "
          f"relay CPU {100.0 * share:.1f} % of one core; sender loop missed {st.missed} of {st.ticks + st.missed} ticks")
    for name, got, sent in (("forward", fwd, seq[0]), ("backward", bwd, sent_back[0])):
        e = np.array([x[1] for x in got], dtype=np.float64) * 1e-3
        lost = sent - len({x[0] for x in got})
        print(f"  {name:8s} release error [us]  min {e.min() if e.size else float('nan'):7.1f}  p50 {_pct(e, 50):7.1f}  "
              f"p99 {_pct(e, 99):7.1f}  p99.9 {_pct(e, 99.9):7.1f}  max {e.max() if e.size else float('nan'):8.1f};  "
              f"{len(got)} received, {lost} not, {int((e < 0).sum())} early")
    for line in summary[1:]:
        print(f"  relay: {line}")


if __name__ == "__main__":
    main()
