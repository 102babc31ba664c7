"""``mdteleop console``: try MMT and MDT locally in the browser, one trial after another.

One process (this one) runs the console server and supervises three kinds of child
processes on 127.0.0.1, each with its own real-time loop:

* ``mdteleop relay`` with the chosen round-trip delay (split equally);
* ``mdteleop top`` with the simulated world (robot, object, sensors, camera);
* ``mdteleop op --device pointer``, one per trial, with the console feed inherited as a
  file descriptor: the page's pointer and arrow keys are its master device.

A trial ends when the pointer device says so (0.5 s after the force returned to zero
following a touch), on "New trial", when a setting changes, or at the trial's maximum
duration; the next trial starts by itself with the current settings.

The TOP stays up for all trials: it is started with no scenario flags, so each trial's OP
proposes its whole configuration (method, shift limit, the object's stiffness, the prior,
...) in its handshake (``rt.session``), and the TOP accepts it within its limits and
resets its simulated world and station for it. A settings change restarts only the relay,
and only when the round-trip delay changes (the delay is the network's, not the
session's). The OP's automatic re-arm at the start of a trial is the operator's explicit
action (they asked for the trial).

Trials are numbered in the order they are listed: a trial that ends before a touch (a
setting changed first, or nobody pressed) is not listed and its number is used by the next.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import shutil
import signal
import socket
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from mdteleop.config import METHOD_LABELS, METHODS
from mdteleop.console import feed as F
from mdteleop.console.launch import result_summary

CLI = [sys.executable, "-m", "mdteleop.cli.main"]
START_TIMEOUT_S = 90.0  # [s] a child must print its address within this (the first run compiles)
TRIAL_MAX_S = 120.0  # [s] maximum duration of one trial
TRIALS_KEPT = 50
MAX_FAILURES = 3  # consecutive failed trials before the console stops starting new ones

DELAYS_MS = (0.0, 50.0, 100.0, 200.0, 400.0, 1000.0)


@dataclass(frozen=True)
class Settings:
    """What a person switches in the page (units in the names, as shown)."""

    method: str = "mmt"
    delay_ms: float = 200.0  # round trip Td, split equally by the relay
    limit_cm: float = 5.0  # MDT shift limit x_limit
    stiffness_n_per_cm: float = 25.0  # the object
    prior_n_per_cm: float = 5.0  # k_init, rendered until the measured stiffness arrives

    RANGES = {"delay_ms": (0.0, 2000.0), "limit_cm": (0.0, 20.0), "stiffness_n_per_cm": (0.5, 100.0),
              "prior_n_per_cm": (0.5, 100.0)}

    @classmethod
    def checked(cls, d: dict) -> Settings:
        """Settings from a page message (``ValueError`` naming the bad field)."""
        if not isinstance(d, dict):
            raise ValueError("settings must be an object")
        unknown = set(d) - {"method", *cls.RANGES}
        if unknown:
            raise ValueError(f"unknown setting {sorted(unknown)[0]!r}")
        out = {}
        m = d.get("method", "mmt")
        if m not in METHODS:
            raise ValueError(f"method {m!r} is not one of {', '.join(METHODS)}")
        out["method"] = m
        for k, (lo, hi) in cls.RANGES.items():
            v = d.get(k, getattr(cls, k))
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{k}={v!r} not in {lo:g}..{hi:g}")
            out[k] = float(v)
        return cls(**out)

    def restarts(self, new: Settings) -> set[str]:
        """The child processes a change from ``self`` to ``new`` restarts: the relay when the delay
        changes; never the TOP (each trial negotiates its session with it)."""
        return {"relay"} if self.delay_ms != new.delay_ms else set()

    def label(self) -> str:
        """One line for the status: method, delay, limit (displaced methods), object, prior."""
        return (f"{METHOD_LABELS[self.method]}, Td {self.delay_ms:g} ms"
                + (f", limit {self.limit_cm:g} cm" if self.method != "mmt" else "")
                + f", object {self.stiffness_n_per_cm:g} N/cm, prior {self.prior_n_per_cm:g} N/cm")

    def scenario_flags(self) -> list[str]:
        return ["--method", self.method, "--limit", f"{self.limit_cm:g}cm", "--stiffness", f"{self.stiffness_n_per_cm:g}N/cm",
                "--k-init", f"{self.prior_n_per_cm:g}N/cm"]


def _read_log(log: Path) -> str:
    try:
        return log.read_text(errors="replace")
    except OSError:
        return ""


class ChildFailed(RuntimeError):
    pass


class Child:
    """One supervised ``mdteleop`` child with its output in a file."""

    def __init__(self, name: str, proc: asyncio.subprocess.Process, log: Path) -> None:
        self.name, self.proc, self.log = name, proc, log

    def text(self) -> str:
        return _read_log(self.log)

    def last_error(self) -> str:
        lines = [ln for ln in self.text().splitlines() if "error" in ln.lower()]
        return lines[-1] if lines else (self.text().strip().splitlines() or ["(no output)"])[-1]

    async def stop(self, timeout_s: float = 10.0) -> int | None:
        p = self.proc
        if p.returncode is None:
            try:
                p.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                await asyncio.wait_for(p.wait(), timeout_s)
            except asyncio.TimeoutError:
                p.kill()
                await p.wait()
        return p.returncode


async def spawn_child(workdir: Path, name: str, args: list[str], pattern: str | None, *, pass_fds=(),
                      failure: type[Exception] = ChildFailed, preexec_fn=None) -> tuple[Child, re.Match | None]:
    """Start ``mdteleop ARGS`` with its output appended to ``workdir/NAME.log``; with ``pattern``,
    wait (at most START_TIMEOUT_S) for the child to print it and return its match. A child that
    exits or stays silent first raises ``failure`` (one line with the child's last error)."""
    log = workdir / f"{name}.log"
    start = len(_read_log(log))  # measured before the start: the child may print its line at once
    fh = open(log, "ab")
    proc = await asyncio.create_subprocess_exec(*CLI, *args, stdin=asyncio.subprocess.DEVNULL, stdout=fh, stderr=fh,
                                                pass_fds=tuple(pass_fds), env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                                preexec_fn=preexec_fn)
    fh.close()
    child = Child(name, proc, log)
    if pattern is None:
        return child, None
    rx = re.compile(pattern)
    end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < end:
        m = rx.search(child.text()[start:])
        if m:
            return child, m
        if proc.returncode is not None:
            raise failure(f"{name} exited ({proc.returncode}): {child.last_error()}")
        await asyncio.sleep(0.05)
    await child.stop()
    raise failure(f"{name} did not start within {START_TIMEOUT_S:g} s")


# The children of ``mdteleop console`` that ask for SCHED_FIFO. The browser that shows the
# console runs on the same cores at normal priority, and every real-time thread takes a core from
# it whenever it wakes. The OP's loop is the one the person's hand is in, and the relay keeps the
# emulated delay (it waits in select(), no busy-wait); the TOP, the simulated remote side whose
# loop busy-waits 200 us of every period, runs at normal priority. Measured on two cores, five
# interleaved pairs of runs (docs/console.md, "Real-time priority in the local demo"): display
# latency p95 34.0 -> 26.3 ms, the relay's delay error unchanged (p95 1.5 ms); the TOP's loop
# misses 5-9 % of its ticks beside the drawing browser instead of 0.3 %.
REALTIME_STATIONS = frozenset({"op", "relay"})


def realtime_flags(station: str) -> list[str]:
    """``--no-realtime`` for a child of ``mdteleop console`` that does not get SCHED_FIFO
    (:data:`REALTIME_STATIONS`), else nothing."""
    return [] if station in REALTIME_STATIONS else ["--no-realtime"]


def local_top_args(key: Path | str, *extra: str) -> list[str]:
    """Arguments of a loopback ``mdteleop top`` that serves many sessions: no scenario flags,
    so every trial's (or study round's) OP proposes its session in the handshake
    (:mod:`mdteleop.rt.session`) and the TOP keeps only its own limits. Wait for
    :data:`TOP_READY` (group 1: the port)."""
    return ["top", "--listen", "127.0.0.1:0", "--key", str(key), *extra]


def local_relay_args(to: str, round_trip_s: float) -> list[str]:
    """Arguments of a loopback ``mdteleop relay`` to ``to`` (HOST:PORT) with half of the round
    trip ``round_trip_s`` [s] each way. Wait for :data:`RELAY_READY` (group 1: the port)."""
    half = f"{round_trip_s / 2 * 1e3:g}ms"
    return ["relay", "--listen", "127.0.0.1:0", "--to", to, "--delay-forward", half, "--delay-backward", half]


TOP_READY = r"listening on 127\.0\.0\.1:(\d+)"
RELAY_READY = r"relay 127\.0\.0\.1:(\d+) <->"


class LocalConsole:
    """The trial manager behind ``mdteleop console`` (the ``controller`` of the console server)."""

    def __init__(self, settings: Settings, *, workdir: Path, keep: bool, rate: str | None = None, fps: str | None = None,
                 camera: str = "sim", top_args: tuple[str, ...] = (), quiet: bool = False, log=print) -> None:
        self.settings = settings
        self.workdir = Path(workdir)
        self.keep = keep
        self.rate, self.fps, self.camera = rate, fps, camera
        self.quiet = quiet
        self.say = log
        self.server = None
        self.trials: list[dict] = []
        self.status = "starting"
        self.n = 0
        self.key = self.workdir / "psk.key"
        self.top: Child | None = None
        self.relay: Child | None = None
        self.op: Child | None = None
        self.top_port: int | None = None
        self.relay_port: int | None = None
        self._running_settings: Settings | None = None
        self._relay_delay: float | None = None
        self._restart = asyncio.Event()
        self._stop = asyncio.Event()
        self._why = ""
        self.failures = 0
        self.top_starts = 0
        self.attempts = 0
        self._top_extra: list[str] = list(top_args)

    # ---- the page's controls

    def snapshot(self) -> dict:
        return {"settings": asdict(self.settings), "trials": self.trials[-TRIALS_KEPT:], "status": self.status,
                "delays_ms": list(DELAYS_MS), "top_starts": self.top_starts}

    def apply_settings(self, d) -> None:
        new = Settings.checked(d)
        if new != self.settings:
            self.settings = new
            self.new_trial("settings changed")
        else:
            self._publish()

    def new_trial(self, why: str) -> None:
        self._why = why
        self.failures = 0
        self._restart.set()

    def stop(self) -> None:
        self._stop.set()
        self._restart.set()

    def _publish(self) -> None:
        if self.server is not None:
            self.server.broadcast({"type": "local", "local": self.snapshot()})

    def _set_status(self, text: str) -> None:
        self.status = text
        if not self.quiet:
            self.say(f"console: {text}")
        self._publish()

    # ---- children

    async def _spawn(self, name: str, args: list[str], pattern: str | None, pass_fds=()) -> tuple[Child, re.Match | None]:
        return await spawn_child(self.workdir, name, args, pattern, pass_fds=pass_fds)

    async def _ensure(self) -> None:
        s = self.settings
        need = set() if self._running_settings is not None else {"top", "relay"}
        if self._running_settings is not None:
            need = self._running_settings.restarts(s)
        if self.top is not None and self.top.proc.returncode is not None:
            need |= {"top", "relay"}
        if self.relay is not None and self.relay.proc.returncode is not None:
            need.add("relay")
        if "top" in need or self.top is None:
            if self.top is not None:
                await self.top.stop()
            args = local_top_args(self.key, "--camera", self.camera, *realtime_flags("top"), *self._top_extra)
            args += self._common()  # the same rate and frame rate on both sides
            self.top_starts += 1
            if self.keep:
                args += ["--log", str(self.workdir / f"top-{self.top_starts:03d}.mcap")]
            self.top, m = await self._spawn("top", args, TOP_READY)
            self.top_port = int(m.group(1))
            need.add("relay")
        if "relay" in need or self.relay is None:
            if self.relay is not None:
                await self.relay.stop()
            self.relay, m = await self._spawn("relay", local_relay_args(f"127.0.0.1:{self.top_port}", s.delay_ms * 1e-3)
                                              + realtime_flags("relay"), RELAY_READY)
            self.relay_port = int(m.group(1))
        self._running_settings = s

    def _common(self) -> list[str]:
        out = []
        if self.rate:
            out += ["--rate", self.rate]
        if self.fps:
            out += ["--fps", self.fps]
        return out

    # ---- trials

    async def run(self) -> None:
        """Start trials until :meth:`stop`."""
        from mdteleop.net.protocol import keygen

        keygen(self.key, force=True)
        try:
            while not self._stop.is_set():
                if self.failures >= MAX_FAILURES:
                    self._set_status(f"stopped after {self.failures} failed trials: {self._why} (change a setting or "
                                     "press New trial to try again)")
                    self._restart.clear()
                    await self._restart.wait()
                    continue
                try:
                    await self._trial()
                except ChildFailed as e:
                    self.failures += 1
                    self._why = str(e)
                    self._set_status(f"error: {e}")
                    await asyncio.sleep(0.5)
        finally:
            for c in (self.op, self.relay, self.top):
                if c is not None:
                    await c.stop()

    async def _trial(self) -> None:
        await self._ensure()
        s = self.settings
        n = self.n + 1  # the number it is listed under (self.n: trials listed so far)
        self.attempts += 1
        a = self.attempts  # names its files (unlisted trials have files too, with --out)
        op_end, con_end = F.socket_pair()
        op_end.setblocking(True)
        op_end.set_inheritable(True)
        self.server.attach_feed(con_end)
        args = ["op", "--connect", f"127.0.0.1:{self.relay_port}", "--key", str(self.key), "--device", "pointer",
                "--console-feed-fd", str(op_end.fileno()), *s.scenario_flags(), "--duration", f"{TRIAL_MAX_S:g}s",
                "--connect-timeout", "60s", "--quiet", *realtime_flags("op"), *self._common()]
        json_path = self.workdir / f"trial-{a:03d}.json"
        args += ["--json", str(json_path)]
        if self.keep:
            args += ["--log", str(self.workdir / f"op-{a:03d}.mcap")]
        self._restart.clear()
        self._set_status(f"starting trial {n} ({METHOD_LABELS[s.method]}, Td {s.delay_ms:g} ms)")
        try:
            self.op, _ = await self._spawn("op", args, None, pass_fds=[op_end.fileno()])
        finally:
            op_end.close()
        self._set_status(f"trial {n}: {s.label()}")
        self.server.add_event("trial", f"trial {n}: {s.label()}")
        waiter = asyncio.ensure_future(self.op.proc.wait())
        restart = asyncio.ensure_future(self._restart.wait())
        await asyncio.wait({waiter, restart}, return_when=asyncio.FIRST_COMPLETED)
        aborted = not waiter.done()
        restart.cancel()
        if aborted:
            await self.op.stop()
        rc = self.op.proc.returncode
        await asyncio.sleep(0.05)  # the result message and the feed's end reach the server
        row = self._row(n, s, json_path, aborted, rc)
        if row is None:
            self.server.add_event("note", "ended before a touch: not listed")
        else:
            self.n = n
            self.trials.append(row)
            self.trials = self.trials[-TRIALS_KEPT:]
        if not aborted and rc not in (0, 3):
            self.failures += 1
            self._why = self.op.last_error()
            self._set_status(f"trial {n} failed (exit {rc}): {self._why}")
        else:
            self.failures = 0
            self._publish()
        if not self.keep:
            json_path.unlink(missing_ok=True)

    def _row(self, n: int, s: Settings, json_path: Path, aborted: bool, rc: int | None) -> dict | None:
        res = self.server.result if self.server is not None else None
        if res is None and json_path.exists():
            try:
                res = result_summary(json.loads(json_path.read_text()))
            except (OSError, ValueError):
                res = None
        if res is None:
            return None
        m = res.get("metrics", {})
        touched = m.get("haptic_contact_time_s") is not None
        if aborted and not touched:
            return None  # switched before touching: nothing to list
        if not aborted and not touched:
            return None  # ran out of time without a touch (nobody at the page)
        return {"n": n, **asdict(s), "completed": bool(res.get("completed")) and not aborted, "valid": res.get("valid"),
                "metrics": m, "note": "aborted" if aborted else ("" if rc == 0 else f"exit {rc}")}


def free_workdir(keep_dir: Path | None) -> tuple[Path, bool]:
    if keep_dir is not None:
        keep_dir.mkdir(parents=True, exist_ok=True)
        return keep_dir, True
    return Path(tempfile.mkdtemp(prefix="mdteleop-console-")), False


def cleanup(workdir: Path, keep: bool) -> None:
    if not keep:
        shutil.rmtree(workdir, ignore_errors=True)


async def serve(console: LocalConsole, lsock: socket.socket, token: str, *, allow_remote: bool, force_limit_n: float,
                intro: bool, on_ready=None) -> None:
    """Run the console server and the trials until SIGINT/SIGTERM."""
    from mdteleop.console.server import ConsoleServer

    loop = asyncio.get_running_loop()
    srv = ConsoleServer(token, lsock, allow_remote=allow_remote, force_limit_n=force_limit_n, controller=console,
                        intro=intro)
    console.server = srv
    await srv.start()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, console.stop)
    if on_ready is not None:
        on_ready()
    try:
        await console.run()
    finally:
        await srv.stop()
