"""Benchmark of the real-time loop, the station steps inside it, and the datagram sealing cost.

Prints, at 1 kHz and 4 kHz, the period jitter percentiles (p50/p99/p99.9/max), the lateness,
the missed ticks and the step cost of the loop running

* a trivial callback (the loop's own floor);
* the OP side of a tick: ``OpStation.step`` + the simulated operator and device
  (``OperatorSide.step``), the code ``mdteleop op`` runs per tick besides the link;
* the TOP side of a tick: sensors + ``TopStation.step`` + slave integration of the
  simulated world (``RemoteWorld``), the code ``mdteleop top`` runs per tick besides the link;
* both runtimes' whole ticks (``OpRuntime.tick`` + ``TopRuntime.tick``: link service,
  sealing, station, simulated side, bookkeeping; no log) connected over loopback in one
  loop, i.e. the sum of what the two processes do per tick;
* the same with each runtime's MCAP log on (``ProcessLogger``, per-tick topics at
  ``--log-rate``, default the CLI's 1000 Hz), each runtime's tick timed on its own. In one
  loop the runtime that ticks second finds the code and data of the link and the cipher
  (which both run) still in the caches: its figure is lower than its own process's;
* the same two runtimes each in a process of its own with its own loop and log (as ``mdteleop
  op`` / ``mdteleop top``, without the relay): the per-tick cost of each process;

then the per-call cost of sealing and opening a typical DATA datagram (one COMMAND row, and
one TELEMETRY plus one STIFFNESS row).

``--processes SECONDS`` instead runs ``mdteleop top``, ``mdteleop relay`` and ``mdteleop op``
as three processes on 127.0.0.1 at ``--rate`` (default 4 kHz) with their MCAP logs, one
trial of that length (a press held until its end), and prints each station's loop
statistics: missed ticks, step cost, longest gap, shortest interval between ticks and the
longest burst (consecutive ticks less than half a period apart: a catch-up burst after a
stall would be as long as the stall in ticks), and the CPU each process and log writer
took during the run (sampled from ``/proc`` on Linux) and their scheduling policies (the
stations SCHED_FIFO 50, the relay 40, when granted: root or ``CAP_SYS_NICE``/``ulimit -r``).
Before the processes start, ``--floor SECONDS`` (default 10) runs the loop with a trivial
callback alone at the same rate: the ticks the host itself makes a loop miss, the floor of
the stations' figures measured in the same run.

    python benchmarks/bench_rt.py [--seconds 3] [--realtime] [--disable-gc] [--log-rate 1000]
                                  [--only TEXT] [--rates 1000,4000] [--split]
    python benchmarks/bench_rt.py --processes 60 [--rate 4000] [--pin] [--rt-runtime US] [--floor 10]

``--realtime`` asks for SCHED_FIFO (needs CAP_SYS_NICE / an rtprio limit); figures from a
shared or virtual machine include its scheduler stalls. ``--rt-runtime US`` sets the kernel's
real-time throttling limit for the ``--processes`` run and restores it afterwards (root; see
:class:`RtRuntime`): it is never changed without it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core.messages import Command, StiffnessUpdate, Telemetry
from mdteleop.net import protocol as P
from mdteleop.rt.common import LoopDriver, Reporter, warm_up_stations
from mdteleop.rt.loop import RATE_1KHZ, RATE_4KHZ, RtLoop
from mdteleop.rt.op import OpRuntime
from mdteleop.rt.top import TopRuntime
from mdteleop.sim import runner as R
from mdteleop.sim.sides import OperatorSide, RemoteWorld
from mdteleop.stations.op import OpStation
from mdteleop.stations.top import TopStation


def _trivial(sc):
    counter = [0]

    def tick(t_s: float, k: int) -> None:
        counter[0] += 1

    return tick


def _op_side(sc):
    pr = R.build_params(sc)
    op = OpStation(pr["op"], np.asarray(sc.op.k_init_n_per_m, dtype=np.float64))
    human = OperatorSide(sc)

    def tick(t_s: float, k: int) -> None:
        x, v = human.reading()
        f, _ = op.step(t_s, x, v, ())
        s = op.state
        human.step(t_s, f, s["video_contact"] != 0, (s["video_x"], s["video_y"], s["video_z"]))

    return tick


def _top_side(sc):
    pr = R.build_params(sc)
    world = RemoteWorld(sc)
    top = TopStation(pr["top"], world.geom)
    cmd = Command(1, 0.0, pr["start"], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).to_row()[None, :]

    def tick(t_s: float, k: int) -> None:
        cmd[0, 1] = k + 1
        cmd[0, 2] = t_s
        xs, vs, fm, ranges, frame = world.sense(k)
        f, _ = top.step(t_s, xs, vs, fm, cmd, ranges=ranges, frame=frame)
        world.actuate(f)

    return tick


def _runtimes(sc):
    quiet = open(os.devnull, "w")  # noqa: SIM115
    top = TopRuntime(sc, bytes(32), "127.0.0.1:0", reporter=Reporter("top", None, stream=quiet))
    op = OpRuntime(sc, bytes(32), top.address, reporter=Reporter("op", None, stream=quiet))
    for k in range(300):  # connect and arm before timing
        top.tick(k / sc.rate_hz, k)
        op.tick(k / sc.rate_hz, k)
        time.sleep(0.0002)
    k0 = 300

    def tick(t_s: float, k: int) -> bool:
        top.tick(t_s + k0 / sc.rate_hz, k + k0)
        return op.tick(t_s + k0 / sc.rate_hz, k + k0)

    return tick


def _logged_scenario(sc):
    """``sc`` as one long trial (a press held for a minute): the costs are those of a running trial."""
    return sc.model_copy(update={"max_duration_s": 120.0, "operator": sc.operator.model_copy(update={"press_time_s": 60.0})})


class _Logged:
    """Both runtimes over loopback, each with its MCAP log (a ``ProcessLogger``, as ``mdteleop
    top/op --log``); each runtime's tick is timed on its own (the per-process cost)."""

    log_rate_hz = 1000.0
    split = False  # --split: also time each runtime's link calls (service + send_rows), to give the non-link part

    def __init__(self, sc) -> None:
        from mdteleop.net.mcaplog import ProcessLogger

        sc = _logged_scenario(sc)

        self.dir = tempfile.TemporaryDirectory()
        quiet = open(os.devnull, "w")  # noqa: SIM115
        d = Path(self.dir.name)
        self.logs = [ProcessLogger(d / "top.mcap", station="top"), ProcessLogger(d / "op.mcap", station="op")]
        lr = min(self.log_rate_hz, sc.rate_hz)
        self.top = TopRuntime(sc, bytes(32), "127.0.0.1:0", log=self.logs[0], log_rate_hz=lr,
                              reporter=Reporter("top", self.logs[0], stream=quiet))
        self.op = OpRuntime(sc, bytes(32), self.top.address, log=self.logs[1], log_rate_hz=lr,
                            reporter=Reporter("op", self.logs[1], stream=quiet))
        for k in range(300):  # connect and arm before timing
            self.top.tick(k / sc.rate_hz, k)
            self.op.tick(k / sc.rate_hz, k)
            time.sleep(0.0002)
        self.k0 = 300
        self.rate_hz = sc.rate_hz
        # (wall, thread CPU, link) [ns] per tick, as _timed records them (link 0 without --split)
        self.cost_ns: dict[str, list[tuple[int, int, int]]] = {"OP": [], "TOP": []}
        self.link_ns = {"OP": [0], "TOP": [0]}  # link time of the current tick [ns] (with --split)
        if self.split:
            for name, rt in (("OP", self.op), ("TOP", self.top)):
                self._time_link(rt.link, self.link_ns[name])

    @staticmethod
    def _time_link(link, acc: list) -> None:
        """Wrap the link's per-tick calls with a timer adding to acc[0] [ns] (costs ~0.3 us per call)."""
        clock = time.perf_counter_ns
        for name in ("service", "send_rows"):
            f = getattr(link, name)

            def timed(*a, f=f):
                t = clock()
                r = f(*a)
                acc[0] += clock() - t
                return r

            setattr(link, name, timed)

    def __call__(self, t_s: float, k: int) -> bool:
        clock, cpu = time.perf_counter_ns, time.thread_time_ns
        t = t_s + self.k0 / self.rate_hz
        a, ca = clock(), cpu()
        self.top.tick(t, k + self.k0)
        b, cb = clock(), cpu()
        keep = self.op.tick(t, k + self.k0)
        c, cc = clock(), cpu()
        tl, ol = self.link_ns["TOP"], self.link_ns["OP"]
        self.cost_ns["TOP"].append((b - a, cb - ca, tl[0]))
        self.cost_ns["OP"].append((c - b, cc - cb, ol[0]))
        tl[0] = ol[0] = 0
        return keep

    def report(self) -> None:
        # wall time, and the thread's CPU time (what the tick itself consumed: on a shared machine
        # the wall time also holds the time the thread waited for a core)
        for name, c in self.cost_ns.items():
            if len(c) > 20:
                print(_cost_lines(name, np.asarray(c[20:], dtype=np.int64)))
        for lg in self.logs:
            lg.close()
        print(f"  log messages: TOP {self.logs[0].messages}, OP {self.logs[1].messages}; dropped "
              f"TOP {self.logs[0].dropped}, OP {self.logs[1].dropped}; phase {self.op.phase_name}")
        self.top.close()
        self.op.close()
        self.dir.cleanup()


def _timed(tick, rate_hz: float, skip_s: float, out: list, link=None, until_s: float = float("inf")):
    """``tick`` with its wall and thread-CPU time and the time of ``link``'s calls in it [ns] (0
    without ``link``; see ``_Logged._time_link``) appended to ``out`` as triples, from ``skip_s``
    [s] of loop time on (the connection, the clock synchronisation and the arming come first)."""
    clock, cpu = time.perf_counter_ns, time.thread_time_ns
    k_first = int(round(skip_s * rate_hz))
    k_end = until_s * rate_hz  # ticks from until_s [s] of loop time on are not timed
    acc = [0]
    if link is not None:
        _Logged._time_link(link, acc)

    def timed(t_s: float, k: int) -> bool:
        a, ca = clock(), cpu()
        keep = tick(t_s, k)
        if k_first <= k < k_end:
            out.append((clock() - a, cpu() - ca, acc[0]))
        acc[0] = 0
        return keep

    return timed


TOP_MARGIN_S = 2.0  # bench_own_processes: the TOP's loop outlasts the OP's by this much [s]


def _top_process(conn, sc_json: str, seconds: float, skip_s: float, log_rate_hz: float, log_path: str,
                 realtime: bool, split: bool) -> None:
    """The TOP of :func:`bench_own_processes`, in a process of its own: its runtime with its MCAP log,
    looping for ``seconds`` [s] once the parent says go; sends back its tick costs and log counts."""
    from mdteleop.net.mcaplog import ProcessLogger

    sc = Scenario.model_validate_json(sc_json)
    warm_up_stations(sc, op=False, top=True)
    log = ProcessLogger(Path(log_path), station="top")
    quiet = open(os.devnull, "w")  # noqa: SIM115
    top = TopRuntime(sc, bytes(32), "127.0.0.1:0", log=log, log_rate_hz=log_rate_hz,
                     reporter=Reporter("top", log, stream=quiet))
    conn.send(top.address)
    conn.recv()  # go
    cost: list = []
    drv = LoopDriver("top", sc.rate_hz, top.reporter, log, realtime=realtime)  # the runtime's own loop conventions
    # the TOP loops TOP_MARGIN_S longer than it is timed: the OP starts its loop after the TOP
    # (it connects, then says go) and must not see the TOP end the session before its own end
    st = drv.run(_timed(top.tick, sc.rate_hz, skip_s, cost, top.link if split else None, until_s=seconds),
                 seconds + TOP_MARGIN_S, on_end=top.flush_log)
    log.close()
    conn.send((np.asarray(cost, dtype=np.int64), st.ticks, st.missed, log.messages, log.dropped))
    top.close()


class _OwnProcesses:
    """Marker of the loop case :func:`bench_own_processes` (run by ``bench_loop``)."""


def _cost_lines(name: str, cost: np.ndarray) -> str:
    """The tick cost line(s) of (wall, thread CPU, link) triples [ns] (:func:`_timed`'s and
    ``_Logged``'s): wall and CPU percentiles, and with ``--split`` the link and non-link parts."""
    a = cost.reshape(-1, 3) * 1e-3
    w, u, lk = a[:, 0], a[:, 1], a[:, 2]
    text = (f"  {name:3s} tick cost [us]  wall p50 {np.percentile(w, 50):8.2f}  p99 {np.percentile(w, 99):8.2f}  "
            f"max {w.max():9.1f};  CPU p50 {np.percentile(u, 50):8.2f}  p99 {np.percentile(u, 99):8.2f}")
    if lk.any():  # --split
        rest = w - lk
        text += (f"\n      of which link p50 {np.percentile(lk, 50):8.2f} mean {lk.mean():8.2f};  non-link "
                 f"p50 {np.percentile(rest, 50):8.2f} mean {rest.mean():8.2f}  p99 {np.percentile(rest, 99):8.2f}")
    return text


def bench_own_processes(rate_hz: float, seconds: float, realtime: bool) -> None:
    """The OP and TOP runtimes each in a process of its own (as ``mdteleop op`` and ``mdteleop top``
    run) over loopback, each with its MCAP log and its own real-time loop at ``rate_hz`` run by
    the runtimes' :class:`~mdteleop.rt.common.LoopDriver` (so the garbage collector is frozen,
    not off: ``--disable-gc`` does not apply); prints each one's tick cost from its second
    second on (with ``--split`` also the link's part, as in the one-loop case).

    In the one-loop case (:class:`_Logged`) the runtime that ticks second finds the link's and
    the cipher's code and data in the caches where the first one left them (both run the same
    ``Link.service`` / ``send_rows``); in its own process, a runtime's tick always follows its
    own loop's sleep, as in a deployment."""
    import multiprocessing as mp

    from mdteleop.net.mcaplog import ProcessLogger

    sc = _logged_scenario(Scenario.model_validate({"rate_hz": rate_hz, "world": {"fps": 1000}}))
    lr = min(_Logged.log_rate_hz, sc.rate_hz)
    skip_s = 1.0
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        here, there = ctx.Pipe()
        child = ctx.Process(target=_top_process, args=(there, sc.model_dump_json(), seconds + skip_s, skip_s, lr,
                                                       str(d / "top.mcap"), realtime, _Logged.split))
        child.start()
        try:
            if not here.poll(120.0):
                raise SystemExit("the TOP process did not start")
            top_address = here.recv()
            log = ProcessLogger(d / "op.mcap", station="op")
            quiet = open(os.devnull, "w")  # noqa: SIM115
            op = OpRuntime(sc, bytes(32), top_address, log=log, log_rate_hz=lr, reporter=Reporter("op", log, stream=quiet))
            cost: list = []
            here.send("go")
            drv = LoopDriver("op", sc.rate_hz, op.reporter, log, realtime=realtime)
            st = drv.run(_timed(op.tick, sc.rate_hz, skip_s, cost, op.link if _Logged.split else None), seconds + skip_s,
                         on_end=op.flush_log)
            log.close()
            phase = op.phase_name
            op.close()
            if not here.poll(60.0):
                raise SystemExit("the TOP process sent no result")
            top_cost, top_ticks, top_missed, top_messages, top_dropped = here.recv()
        finally:
            child.join(30.0)
            if child.is_alive():
                child.terminate()
    print(f"OP and TOP runtimes in processes of their own (loopback, MCAP logs) at {rate_hz:4.0f} Hz for "
          f"{seconds + skip_s:g} s, timed from {skip_s:g} s: OP {st.missed} of {st.ticks + st.missed} ticks missed, "
          f"TOP {top_missed} of {top_ticks + top_missed}; phase {phase}")
    print(_cost_lines("OP", np.asarray(cost, dtype=np.int64)))
    print(_cost_lines("TOP", top_cost))
    print(f"  log messages: TOP {top_messages}, OP {log.messages}; dropped TOP {top_dropped}, OP {log.dropped}")


CASES = {"trivial callback": _trivial, "OP station + simulated operator": _op_side,
         "TOP station + simulated world": _top_side, "OP + TOP runtime ticks (loopback)": _runtimes,
         "OP + TOP runtime ticks with MCAP logs (loopback)": _Logged,
         "OP and TOP runtimes with MCAP logs, each in its own process (loopback)": _OwnProcesses}


def bench_loop(name: str, rate_hz: float, seconds: float, realtime: bool, disable_gc: bool) -> None:
    if CASES[name] is _OwnProcesses:
        bench_own_processes(rate_hz, seconds, realtime)
        return
    sc = Scenario.model_validate({"rate_hz": rate_hz, "world": {"fps": 1000}})
    tick = CASES[name](sc)
    for k in range(20):  # first calls (compilation or cache load) outside the timing
        tick(k / rate_hz, k)
    st = RtLoop(tick, rate_hz, realtime=realtime, disable_gc=disable_gc).run(seconds)
    print(f"{name} at {rate_hz:4.0f} Hz for {seconds:g} s: {st.ticks} ticks, {st.missed} missed "
          f"({100.0 * st.missed / max(1, st.ticks + st.missed):.2f} %), {st.overruns} overruns")
    print(
        f"  period jitter [us]  p50 {st.jitter_p50_us:8.1f}  p99 {st.jitter_p99_us:8.1f}  p99.9 {st.jitter_p999_us:8.1f}  "
        f"max {st.jitter_max_us:9.1f}"
    )
    print(
        f"  lateness      [us]  p50 {st.lateness_p50_us:8.1f}  p99 {st.lateness_p99_us:8.1f}  p99.9 {st.lateness_p999_us:8.1f}  "
        f"max {st.lateness_max_us:9.1f}"
    )
    print(f"  step cost     [us]  p50 {st.cost_p50_us:8.2f}  p99 {st.cost_p99_us:8.2f}  max {st.cost_max_us:9.1f}  "
          f"SCHED_FIFO {'yes' if st.realtime else 'no'}")
    if hasattr(tick, "report"):
        tick.report()


def bench_seal(n: int) -> None:
    key = bytes(range(32))
    cases = {
        "COMMAND x1": Command(1, 0.5, (0.01, 0.02, 0.1), (0.0, 0.0, -0.2), (0.0, 0.0, 1.0)).to_row()[None, :],
        "TELEMETRY+STIFFNESS": np.stack(
            [
                Telemetry(2, 0.5, (0.01, 0.02, 0.099), (0.0, 0.0, 1.2), 1, 0.499, 0.0004, 1).to_row(),
                StiffnessUpdate(3, 0.5, 17, 2500.0, 0.05, True, 0.45).to_row(),
            ]
        ),
    }
    for name, rows in cases.items():
        sealer, opener = P.Sealer(key, "op"), P.Opener(key, "top")
        dgrams = sealer.seal_rows(rows)
        size = sum(len(d) for d in dgrams)
        t = time.perf_counter_ns()
        out = [sealer.seal_rows(rows)[0] for _ in range(n)]
        t_seal = (time.perf_counter_ns() - t) / n
        t = time.perf_counter_ns()
        for d in out:
            opener.open(d)
        t_open = (time.perf_counter_ns() - t) / n
        print(f"seal {name:20s} ({size:4d} bytes): encode+seal {t_seal / 1e3:6.2f} us  "
              f"open+decode {t_open / 1e3:6.2f} us  per datagram")


class _CpuSampler:
    """Samples the CPU time [s] (user + system, ``/proc``) of processes and of their children
    (the log writers) twice a second in a thread; :meth:`shares` gives each one's CPU between
    the first and the last sample as a fraction of one core. Linux only (elsewhere: nothing)."""

    def __init__(self) -> None:
        import threading

        self.names: dict[int, str] = {}
        self.first: dict[str, tuple[float, float]] = {}
        self.last: dict[str, tuple[float, float]] = {}
        self.policy: dict[str, str] = {}  # the scheduling policy and priority of each process while it ran
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

    def add(self, pid: int, name: str) -> None:
        self.names[pid] = name

    def _cpu(self, pid: int) -> float | None:
        try:
            f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return (int(f[11]) + int(f[12])) / self._tick  # utime, stime (fields 14, 15)

    def _sample(self) -> None:
        now = time.monotonic()
        for pid, name in list(self.names.items()):
            try:  # a station gives SCHED_FIFO back when its loop ends: what it had while running counts
                if os.sched_getscheduler(pid) == os.SCHED_FIFO:
                    self.policy[name] = f"FIFO {os.sched_getparam(pid).sched_priority}"
                else:
                    self.policy.setdefault(name, "normal")
            except (OSError, AttributeError):
                pass
            pids = {name: pid}
            try:
                kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
            except OSError:
                kids = []
            pids.update({f"{name} log writer": int(k) for k in kids})
            for n, q in pids.items():
                c = self._cpu(q)
                if c is not None:
                    self.first.setdefault(n, (now, c))
                    self.last[n] = (now, c)

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            self._sample()

    def start(self) -> None:
        if Path("/proc/self/stat").exists():
            self._thread.start()

    def shares(self) -> dict[str, float]:
        self._stop.set()
        return {n: (self.last[n][1] - c0) / (self.last[n][0] - t0) for n, (t0, c0) in self.first.items()
                if self.last[n][0] - t0 > 1.0}


RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")
RT_PERIOD = Path("/proc/sys/kernel/sched_rt_period_us")


class RtRuntime:
    """Sets the kernel's real-time throttling limit (``sched_rt_runtime_us``) for the run of a
    ``with`` block and puts the previous value back at its end (also on an error or Ctrl-C; not
    if the process is killed, then write it back by hand).

    The kernel lets the SCHED_FIFO/RR threads of a CPU run ``sched_rt_runtime_us`` of every
    ``sched_rt_period_us`` (950,000 of 1,000,000 µs by default) and stops all of them for the
    rest of the period when they used it up: with OP, TOP and relay at SCHED_FIFO on two cores,
    a stall of ~50 ms. ``-1`` lifts the limit (and with it the protection against a real-time
    thread that never sleeps); needs root. ``value`` None: nothing is read or changed.
    """

    def __init__(self, value: int | None) -> None:
        self.value = value
        self.previous: int | None = None

    @staticmethod
    def check(value: int) -> str | None:
        """Why ``value`` [µs] cannot be set here (None: it can)."""
        try:
            period = int(RT_PERIOD.read_text())
        except OSError as e:
            return f"--rt-runtime {value}: {RT_PERIOD} cannot be read ({e.strerror})"
        if not (value == -1 or 0 <= value <= period):
            return f"--rt-runtime {value}: not -1 or 0..{period} us (sched_rt_period_us)"
        if not os.access(RT_RUNTIME, os.W_OK):
            return f"--rt-runtime {value}: {RT_RUNTIME} is not writable (needs root)"
        return None

    def __enter__(self) -> RtRuntime:
        if self.value is not None:
            self.previous = int(RT_RUNTIME.read_text())
            try:
                RT_RUNTIME.write_text(f"{self.value}\n")
            except OSError as e:  # e.g. EBUSY: a cgroup holds real-time runtime the value would not cover
                print(f"--rt-runtime {self.value}: {RT_RUNTIME} refused it ({e.strerror})", file=sys.stderr)
                raise SystemExit(2) from None
            print(f"sched_rt_runtime_us {self.previous} -> {self.value} for this run")
        return self

    def __exit__(self, *exc: object) -> None:
        if self.previous is not None:
            RT_RUNTIME.write_text(f"{self.previous}\n")
            print(f"sched_rt_runtime_us restored to {int(RT_RUNTIME.read_text())}")


_SUMMARY = re.compile(
    r"(?P<ticks>\d+) ticks, (?P<missed>\d+) missed, (?P<overruns>\d+) overruns;.*lateness p99 (?P<lateness_p99_us>[\d.]+) "
    r".*step cost p50 (?P<cost_p50_us>[\d.]+) p99 (?P<cost_p99_us>[\d.]+) us; longest gap (?P<gap_max_ms>[\d.]+) ms, "
    r"shortest interval (?P<interval_min_us>[\d.]+) us, longest burst (?P<burst_max>\d+)")


def _summary_stats(text: str, station: str) -> dict:
    """The loop statistics in a station's last ``LoopStats.summary()`` line on stderr ({}: none)."""
    for line in reversed(text.splitlines()):
        m = _SUMMARY.search(line) if line.startswith(f"{station}: ") else None
        if m:
            d = {k: (int(v) if k in ("ticks", "missed", "overruns", "burst_max") else float(v)) for k, v in m.groupdict().items()}
            d["realtime"] = line.rstrip().endswith("SCHED_FIFO")
            return d
    return {}


def host_floor(seconds: float, rate_hz: float) -> None:
    """The host's own floor, measured just before the processes start: the loop with a trivial
    callback (no work, nothing else of ours running) at ``rate_hz`` for ``seconds``, SCHED_FIFO
    when granted. Its missed ticks are deadlines the machine itself made the loop miss (sleeps
    that woke past the tolerance: on a virtual machine the timer interrupt can come hundreds of
    µs late); a station cannot miss fewer."""
    st = RtLoop(_trivial(None), rate_hz, realtime=True).run(seconds)
    n = st.ticks + st.missed
    print(f"host floor: a trivial callback alone at {rate_hz:g} Hz for {seconds:g} s: {st.missed} of {n} ticks missed "
          f"({100.0 * st.missed / max(1, n):.3f} %), lateness p99 {st.lateness_p99_us:.1f} p99.9 {st.lateness_p999_us:.1f} "
          f"max {st.lateness_max_us:.0f} us, longest gap {st.gap_max_ms:.2f} ms, SCHED_FIFO {'yes' if st.realtime else 'no'}")


def bench_processes(seconds: float, rate_hz: float, pin: bool = False, floor_s: float = 0.0) -> None:
    """``mdteleop top``, ``relay`` and ``op`` as three processes at ``rate_hz`` for one trial of
    ``seconds``, with MCAP logs; prints each station's loop statistics. ``pin``: the OP (with its
    log writer) on the first CPU, the TOP (with its writer) on the second, the relay on either.
    ``floor_s`` > 0: first :func:`host_floor` for that long."""
    from mdteleop.net.mcaplog import read_mcap
    from mdteleop.net.protocol import keygen

    if floor_s > 0:
        host_floor(floor_s, rate_hz)

    cli = [sys.executable, "-m", "mdteleop.cli.main"]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        keygen(d / "psk.key")
        # a press held until the end of the trial: the operator is in contact most of the run
        (d / "long.toml").write_text(f"max_duration_s = {seconds + 5.0}\n[operator]\npress_time_s = {seconds}\n")
        common = ["--key", str(d / "psk.key"), "--rate", f"{rate_hz:g}", "--config", str(d / "long.toml")]
        procs = []

        cpus = sorted(os.sched_getaffinity(0)) if pin and hasattr(os, "sched_getaffinity") else []
        if pin and len(cpus) < 2:
            raise SystemExit(f"--pin needs two CPUs, this process may use {len(cpus)}")
        where = {"op": cpus[:1], "top": cpus[1:2]} if pin else {}

        def start(name: str, *args: str) -> subprocess.Popen:
            cpu_set = where.get(name)
            p = subprocess.Popen(cli + list(args), stdout=subprocess.DEVNULL, stderr=open(d / f"{name}.err", "wb"),  # noqa: SIM115
                                 preexec_fn=(lambda: os.sched_setaffinity(0, cpu_set)) if cpu_set else None,
                                 stdin=subprocess.DEVNULL, env=dict(os.environ, PYTHONUNBUFFERED="1"))
            procs.append(p)
            return p

        def port(name: str, marker: str) -> int:
            end = time.monotonic() + 120.0
            while time.monotonic() < end:
                for line in (d / f"{name}.err").read_text(errors="replace").splitlines():
                    if marker in line:
                        return int(line.split(marker, 1)[1].split()[0].rstrip(";,"))
                time.sleep(0.05)
            raise SystemExit(f"{name} did not start:\n{(d / f'{name}.err').read_text()}")

        cpu = _CpuSampler()
        try:
            cpu.add(start("top", "top", "--listen", "127.0.0.1:0", "--once", "--log", str(d / "top.mcap"), *common).pid, "TOP")
            top_port = port("top", "listening on 127.0.0.1:")
            cpu.add(start("relay", "relay", "--listen", "127.0.0.1:0", "--to", f"127.0.0.1:{top_port}",
                          "--delay", "100ms").pid, "relay")
            relay_port = port("relay", "relay 127.0.0.1:")
            op = start("op", "op", "--connect", f"127.0.0.1:{relay_port}", "--log", str(d / "op.mcap"),
                       "--json", str(d / "op.json"), "--quiet", *common)
            cpu.add(op.pid, "OP")
            cpu.start()
            op.wait(seconds + 120.0)
            shares = cpu.shares()
            procs[0].wait(30.0)
        finally:
            for p in reversed(procs):
                if p.poll() is None:
                    p.terminate()
                    p.wait(10.0)
        if not (d / "op.json").exists() or procs[-1].returncode not in (0, 3):
            for name in ("top", "relay", "op"):
                print(f"--- {name}:\n" + (d / f"{name}.err").read_text(errors="replace")[-3000:])
        if not (d / "op.json").exists():
            raise SystemExit("the OP wrote no result")
        res = json.loads((d / "op.json").read_text())
        top_log = read_mcap(d / "top.mcap", ["/rt/stats", "/metrics"])
        top_stats = top_log.get("/rt/stats", [{}])[-1]
        top_dropped = top_log.get("/metrics", [{}])[-1].get("log_dropped", "n/a")  # the TOP's final counters
        if "ticks" not in top_stats:
            # a log writer that did not keep up may drop the final record: the TOP's summary line has the counts
            top_stats = _summary_stats((d / "top.err").read_text(errors="replace"), "top")
            if top_stats:
                print("the TOP's log has no /rt/stats (its writer dropped messages): its figures from its summary line")
        if not res["runtime"]["valid"] or "ticks" not in top_stats:  # say why: the stations' own lines
            print(f"invalid trial: {res['runtime'].get('invalid_reason')}; TOP exit status {procs[0].returncode}")
            for name in ("top", "relay", "op"):
                print(f"--- {name}:\n" + (d / f"{name}.err").read_text(errors="replace")[-3000:])
        op_log = res["runtime"].get("log", {})
        print(f"OP + TOP + relay processes at {rate_hz:g} Hz, trial {seconds:g} s (valid {res['runtime']['valid']}, "
              f"phase {res['runtime']['phase']}; log messages dropped: OP {op_log.get('dropped', 'n/a')}, TOP {top_dropped})")
        for name, st in (("OP", res["runtime"]["loop"]), ("TOP", top_stats)):
            if not st or "ticks" not in st:
                print(f"  {name:3s} no loop statistics (its log has no /rt/stats: incomplete or not finished)")
                continue
            n = st["ticks"] + st["missed"]
            print(f"  {name:3s} {st['ticks']} ticks, {st['missed']} missed ({100.0 * st['missed'] / max(1, n):.3f} %), "
                  f"step cost p50 {st['cost_p50_us']:.1f} p99 {st['cost_p99_us']:.1f} us, lateness p99 "
                  f"{st['lateness_p99_us']:.1f} us, longest gap {st.get('gap_max_ms', float('nan')):.2f} ms, "
                  f"shortest interval {st.get('interval_min_us', float('nan')):.1f} us (period {1e6 / rate_hz:.0f} us), "
                  f"longest burst {st.get('burst_max', 'n/a')}, busy-wait margin at the end "
                  f"{st.get('spin_us', float('nan')):.1f} us, busy-wait {st.get('busy_wait_us', float('nan')):.1f} "
                  f"us/tick, SCHED_FIFO {'yes' if st.get('realtime') else 'no'}")
        # what the processes took of the machine while the trial ran (a 2-core machine has 200 %)
        print("  CPU [% of one core]: " + ", ".join(f"{n} {100.0 * v:.1f}" for n, v in sorted(shares.items()))
              + f"; sum {100.0 * sum(shares.values()):.1f} of {100 * (os.cpu_count() or 1)}")
        print("  scheduling (main threads): " + ", ".join(f"{n} {v}" for n, v in sorted(cpu.policy.items())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="duration of each loop run [s]")
    ap.add_argument("--realtime", action="store_true", help="request SCHED_FIFO")
    ap.add_argument("--disable-gc", action="store_true", help="turn the garbage collector off while looping")
    ap.add_argument("--seal-iterations", type=int, default=20000)
    ap.add_argument("--log-rate", type=float, default=1000.0, help="per-tick log topics' rate in the logged case [Hz]")
    ap.add_argument("--processes", type=float, default=None, metavar="SECONDS",
                    help="run top, relay and op as processes for one trial of SECONDS instead")
    ap.add_argument("--rate", type=float, default=RATE_4KHZ, help="control rate of --processes [Hz]")
    ap.add_argument("--pin", action="store_true", help="--processes: OP on the first CPU, TOP on the second")
    ap.add_argument("--floor", type=float, default=10.0, metavar="SECONDS",
                    help="--processes: first run a trivial loop alone this long, the host's own missed ticks "
                         "(0..600 s, 0: not)")
    ap.add_argument("--rt-runtime", type=int, default=None, metavar="US",
                    help="--processes: set /proc/sys/kernel/sched_rt_runtime_us to US (-1: no real-time "
                         "throttling) for the run and restore it afterwards (root)")
    ap.add_argument("--only", default=None, help="run only the loop cases whose name contains this text")
    ap.add_argument("--split", action="store_true", help="logged cases: also time the link calls of each tick and "
                    "print the link and non-link parts (the timers add ~0.6 us per tick)")
    ap.add_argument("--rates", default="1000,4000", help="loop cases' rates, comma-separated, each 1000 or 4000 [Hz]")
    a = ap.parse_args()
    if a.rt_runtime is not None:
        if a.processes is None:
            ap.error("--rt-runtime applies to --processes only")
        why = RtRuntime.check(a.rt_runtime)
        if why is not None:
            ap.error(why)
    if not (math.isfinite(a.floor) and 0.0 <= a.floor <= 600.0):
        ap.error(f"--floor {a.floor:g}: not in 0..600 s")
    if a.processes is not None:
        with RtRuntime(a.rt_runtime):
            bench_processes(a.processes, a.rate, a.pin, a.floor)
        return
    try:
        rates = [float(r) for r in a.rates.split(",")]
    except ValueError:
        ap.error(f"--rates {a.rates!r} is not a comma-separated list of rates")
    bad = [r for r in rates if r not in (RATE_1KHZ, RATE_4KHZ)]
    if bad:
        ap.error(f"--rates {a.rates!r}: {bad[0]:g} Hz is not one of {RATE_1KHZ:g}, {RATE_4KHZ:g}")
    _Logged.log_rate_hz = a.log_rate
    _Logged.split = a.split
    warm_up_stations(Scenario(), op=True, top=True)
    for rate in rates:
        for name in CASES:
            if a.only is not None and a.only not in name:
                continue
            bench_loop(name, rate, a.seconds, a.realtime, a.disable_gc)
    bench_seal(a.seal_iterations)


if __name__ == "__main__":
    main()
