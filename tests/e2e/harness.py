"""Real-process harness for the end-to-end tests: ``mdteleop top``, ``relay`` and ``op`` on 127.0.0.1 with ephemeral ports."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

LOOPBACK = "127.0.0.1"
CLI = [sys.executable, "-m", "mdteleop.cli.main"]


class Proc:
    """One ``mdteleop`` subprocess with its stderr in a file (so a full pipe never blocks it)."""

    def __init__(self, name: str, args: list[str], tmp: Path) -> None:
        self.name = name
        self.err_path = tmp / f"{name}.stderr"
        self.out_path = tmp / f"{name}.stdout"
        self._err = open(self.err_path, "wb")
        self._out = open(self.out_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen(CLI + args, stdout=self._out, stderr=self._err, stdin=subprocess.DEVNULL, env=env)

    @property
    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    @property
    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def wait_for(self, pattern: str, timeout_s: float = 60.0) -> re.Match:
        """The first match of ``pattern`` in stderr (fails when the process exits or the time is up)."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = rx.search(self.stderr)
            if m:
                return m
            if self.p.poll() is not None:
                m = rx.search(self.stderr)
                if m:
                    return m
                raise AssertionError(f"{self.name} exited ({self.p.returncode}) before {pattern!r}:\n{self.stderr}")
            time.sleep(0.02)
        raise AssertionError(f"{self.name}: no {pattern!r} within {timeout_s} s:\n{self.stderr}")

    def port(self, pattern: str) -> int:
        return int(self.wait_for(pattern).group(1))

    def wait(self, timeout_s: float) -> int:
        try:
            return self.p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} still running after {timeout_s} s:\n{self.stderr}") from None

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._err.close()
        self._out.close()


class Cluster:
    """Starts processes, remembers them, stops whatever still runs at the end of the test."""

    def __init__(self, tmp: Path, key: Path) -> None:
        self.tmp = tmp
        self.key = key
        self.procs: list[Proc] = []

    def start(self, name: str, *args: str) -> Proc:
        p = Proc(name, list(args), self.tmp)
        self.procs.append(p)
        return p

    def top(self, *scenario: str, log: bool = True, extra: tuple[str, ...] = ()) -> tuple[Proc, int]:
        args = ["top", "--listen", f"{LOOPBACK}:0", "--key", str(self.key), "--once", *scenario, *extra]
        if log:
            args += ["--log", str(self.tmp / "top.mcap")]
        p = self.start("top", *args)
        return p, p.port(r"listening on 127\.0\.0\.1:(\d+)")

    def relay(self, to_port: int, *impairments: str) -> tuple[Proc, int]:
        p = self.start("relay", "relay", "--listen", f"{LOOPBACK}:0", "--to", f"{LOOPBACK}:{to_port}", *impairments)
        return p, p.port(r"relay 127\.0\.0\.1:(\d+) <->")

    def op(self, port: int, *scenario: str, extra: tuple[str, ...] = ()) -> Proc:
        return self.start("op", "op", "--connect", f"{LOOPBACK}:{port}", "--key", str(self.key), "--log",
                          str(self.tmp / "op.mcap"), "--json", str(self.tmp / "op.json"), "--quiet", *scenario, *extra)

    def result(self) -> dict:
        return json.loads((self.tmp / "op.json").read_text())

    def stop(self) -> None:
        for p in reversed(self.procs):
            p.stop()


def stall_s(cluster: Cluster, t_from_s: float, t_to_s: float) -> float:
    """Scheduling stalls of the OP and TOP loops between two OP trial times [s].

    On a shared machine a FIFO thread can still be stopped for tens of milliseconds (the
    hypervisor, memory reclaim). Lockstep simulated sides then pause while the network
    keeps its wall-clock delays, so trial times measured on the wall clock grow by up to
    the stall. This is the sum, over both stations' per-tick traces, of every gap longer
    than 2 ms between consecutive ticks inside the wall-clock window of the two trial
    times; 0 on a quiet machine.
    """
    from mdteleop.net.mcaplog import read_mcap

    op = [r for r in read_mcap(cluster.tmp / "op.mcap", ["/op/trace"])["/op/trace"] if r["t_s"] is not None]
    t0 = next((r["log_time_ns"] for r in op if r["t_s"] >= t_from_s), op[0]["log_time_ns"])
    t1 = next((r["log_time_ns"] for r in op if r["t_s"] >= t_to_s), op[-1]["log_time_ns"])
    total = 0.0
    for name, topic in (("op.mcap", "/op/trace"), ("top.mcap", "/top/trace")):
        times = [r["log_time_ns"] for r in read_mcap(cluster.tmp / name, [topic])[topic]]
        for a, b in zip(times, times[1:]):
            if b > t0 and a < t1 and b - a > 2_000_000:
                total += (min(b, t1) - max(a, t0)) * 1e-9
    return total


def capped(stall: float, cap_s: float, what: str) -> float:
    """``stall`` [s] when it is at most ``cap_s``, else the test is skipped with the measured stall.

    A tolerance widened by the machine's stalls stops testing anything once it grows too far;
    ``cap_s`` is how far it may grow (stated per check), and beyond it the run is not evidence
    either way: a skip that says so, never a pass.
    """
    if stall > cap_s:
        test = os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0].rsplit("::", 1)[-1]
        pytest.skip(f"{test}: {what}: the host stalled the loops for {stall * 1e3:.1f} ms, beyond the "
                    f"{cap_s * 1e3:.1f} ms this check's tolerance may grow by")
    return stall
