"""A person at the console: the study's rounds in real time, its pages in the browser.

:class:`LiveParticipant` is the participant of :func:`~mdteleop.study.protocol.run_study` for
``--device pointer|forcedimension|openhaptics|module:Class`` (and for ``--device sim
--connect``). One console server (:class:`~mdteleop.console.server.ConsoleServer`, no trial
controller: the page shows neither method nor settings) serves the page for the whole study;
the protocol's pages are its *views*. Each round runs as child processes on 127.0.0.1, as in
``mdteleop console`` (:mod:`mdteleop.console.local`): with ``--local`` a ``mdteleop top``
with the simulated world and a ``mdteleop relay`` with the round's delay (none at zero delay),
with ``--connect`` only the relay in front of the given TOP; then ``mdteleop op --device ...``
with the round's configuration and the console feed. The OP's result (``--json``) gives the
round's metrics; its MCAP log and the TOP's are the round's raw logs.

A round is aborted (recorded, then run again) when the controlling tab is gone for more than
:data:`TAB_GONE_S`, when a child fails, or when the OP ends without a touch.
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import shutil
import signal
import tempfile
import time
import webbrowser
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mdteleop.console.local import Child, spawn_child
from mdteleop.experiments.trial import COUNT_METRICS, FLAG_METRICS, flatten_metrics
from mdteleop.sim.metrics import FORCE_LIMIT_N

from .data import StudyDir
from .protocol import TIME_LIMIT_S, RoundAborted, run_study

__all__ = ["LiveCheck", "LiveError", "LiveParticipant", "check_live", "preflight", "run_live"]

ROUND_MAX_S = {"a": 40.0, "b": 60.0}  # [s] a round's cap (B: four times the task's 15 s limit)
TAB_GONE_S = 2.0  # [s] a round without a controlling tab this long is aborted
VENDOR = ("forcedimension", "openhaptics")


class LiveError(ValueError):
    pass


@dataclass
class LiveCheck:
    device: str
    connect: str | None
    console_host: str
    console_port: int


def check_live(device: str, connect: str | None, console: str | None) -> LiveCheck:
    """Checks that need no DIR: the device exists, the addresses parse (``LiveError``)."""
    from mdteleop.console.server import parse_console_address

    if device not in ("pointer", "sim", *VENDOR) and ":" not in device:
        raise LiveError(f"--device {device!r}: not pointer, sim, forcedimension, openhaptics or package.module:Class")
    if device in VENDOR or ":" in device:
        from mdteleop.config import Scenario
        from mdteleop.rt.devices import BackendUnavailable, make_device
        try:
            dev = make_device(device, Scenario())
        except (BackendUnavailable, ImportError, ValueError) as e:
            raise LiveError(f"--device {device}: {e}") from None
        close = getattr(dev, "close", None)
        if callable(close):
            close()
    if connect is not None and not re.match(r"^[^\s:]+:\d{1,5}$", connect):
        raise LiveError(f"--connect {connect!r}: give HOST:PORT")
    try:
        host, port = parse_console_address(console)
    except ValueError as e:
        raise LiveError(str(e)) from None
    return LiveCheck(device, connect, host, port)


def preflight(check: LiveCheck) -> None:
    """Before DIR is touched: the console's port is free."""
    from mdteleop.console.server import bind_console

    try:
        s = bind_console(check.console_host, check.console_port)
    except (OSError, ValueError) as e:
        raise LiveError(f"--console {check.console_host}:{check.console_port}: {e}") from None
    s.close()


def _flags(entry: dict) -> list[str]:
    """Scenario flags of a round (the OP's and the TOP's: they must agree)."""
    out = ["--method", entry["method"], "--limit", f"{float(entry['limit_m']):g}m"]
    if entry["experiment"] == "A":
        out += ["--task", "press", "--stiffness", "2500N/m", "--k-init", "500N/m"]
    else:
        n = int(entry["n_areas"])
        out += ["--task", "liver",
                "--stiffness", ",".join(f"{float(entry[f'stiffness_area{i}_n_per_m']):g}N/m" for i in range(n)),
                "--k-init", ",".join(f"{float(entry[f'k_init_area{i}_n_per_m']):g}N/m" for i in range(n))]
    return out


def live_metrics(metrics: dict, experiment: str) -> dict:
    """The flat metric columns of a real-time round (those of ``trials.parquet``)."""
    m = dict(metrics)
    peak = m.get("peak_master_force_n")
    m.setdefault("force_error", bool(peak is not None and peak > FORCE_LIMIT_N))
    tt = m.get("task_time_s")
    m.setdefault("time_error", bool(tt is not None and tt > TIME_LIMIT_S))
    for k in FLAG_METRICS:
        m[k] = bool(m.get(k) or False)
    for k in COUNT_METRICS:
        m[k] = int(m.get(k) or 0)
    m["packets"] = {stream: {k: (v or 0) for k, v in (counts or {}).items()}
                    for stream, counts in (m.get("packets") or {}).items()}
    n = 1 if experiment == "a" else 3
    touches = m.get("touches") or []
    m["touches"] = touches[: (1 if experiment == "a" else n)]
    return flatten_metrics(m, n, "press" if experiment == "a" else "liver")


def _die_with_parent() -> None:
    """In a child before exec: SIGTERM when the study process dies, even by SIGKILL (Linux)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class LiveParticipant:
    """See the module docstring. ``server`` a started ConsoleServer; ``workdir`` for keys and
    the children's output."""

    def __init__(self, server, check: LiveCheck, workdir: Path, *, rate: str | None = None, log=print) -> None:
        self.server = server
        self.check = check
        self.device = check.device
        self.workdir = workdir
        self.rate = rate
        self.say = log
        self.key = workdir / "psk.key"
        self._answers: asyncio.Future | None = None
        self._view: dict | None = None
        self._shown_to: int | None = None
        server.on_response = self._on_response
        from mdteleop.net.protocol import keygen
        keygen(self.key, force=True)

    # ---- pages

    def _controller(self):
        return next((c for c in self.server.clients.values() if c.controller), None)

    def _on_response(self, client, view: dict, answers: dict) -> None:
        if self._answers is not None and not self._answers.done() and self._view and view["id"] == self._view["id"]:
            self._answers.set_result(answers)

    async def show(self, view: dict, context: dict) -> dict:
        if self.device == "sim":  # the dry run over a network: the simulated operator answers, as in --local
            from .protocol import SimParticipant

            self.server.broadcast({"type": "study", "phase": "view", "view_id": view["id"]})
            return await SimParticipant().show(view, context)
        self._view = view
        self._answers = asyncio.get_running_loop().create_future()
        self._shown_to = None
        self.server.broadcast({"type": "study", "phase": "view", "view_id": view["id"]})
        while not self._answers.done():
            c = self._controller()
            if c is not None and self._shown_to != c.cid:
                self.server.show_view(c, view)  # a reloaded or new tab gets the page again
                self._shown_to = c.cid
            if c is None:
                self._shown_to = None
            await asyncio.sleep(0.1)
        answers = self._answers.result()
        c = self._controller()
        if c is not None:
            self.server.show_view(c, None)
        self._view = None
        return answers

    # ---- rounds

    async def _spawn(self, name: str, args: list[str], pattern: str | None, pass_fds=()) -> tuple[Child, Any]:
        return await spawn_child(self.workdir, name, args, pattern, pass_fds=pass_fds, failure=RoundAborted,
                                 preexec_fn=_die_with_parent)

    async def run_round(self, entry: dict, sd: StudyDir, attempt: int) -> dict:
        from mdteleop.console import feed as F

        exp = sd.experiment
        flags = _flags(entry)
        common = ["--rate", self.rate] if self.rate else []
        children: list[Child] = []
        try:
            if self.check.connect is None:
                top, m = await self._spawn("top", ["top", "--listen", "127.0.0.1:0", "--key", str(self.key), *flags,
                                                   "--log", str(sd.mcap_path(entry["index"], attempt, "top")), *common],
                                           r"listening on 127\.0\.0\.1:(\d+)")
                children.append(top)
                target = f"127.0.0.1:{m.group(1)}"
            else:
                target = self.check.connect
            delay = float(entry["delay_s"])
            if delay > 0.0 or self.check.connect is not None:
                half = f"{delay / 2 * 1e3:g}ms"
                relay, m = await self._spawn("relay", ["relay", "--listen", "127.0.0.1:0", "--to", target,
                                                       "--delay-forward", half, "--delay-backward", half],
                                             r"relay 127\.0\.0\.1:(\d+) <->")
                children.append(relay)
                target = f"127.0.0.1:{m.group(1)}"
            op_end, con_end = F.socket_pair()
            op_end.setblocking(True)
            op_end.set_inheritable(True)
            self.server.attach_feed(con_end)
            json_path = self.workdir / f"round-{entry['index']:03d}-{attempt}.json"
            json_path.unlink(missing_ok=True)
            args = ["op", "--connect", target, "--key", str(self.key), "--device", self.device,
                    "--console-feed-fd", str(op_end.fileno()), *flags, "--duration", f"{ROUND_MAX_S[exp]:g}s",
                    "--connect-timeout", "60s", "--quiet", "--json", str(json_path),
                    "--log", str(sd.mcap_path(entry["index"], attempt, "op")), *common]
            info = {"type": "study", "phase": "round", "experiment": exp, "index": entry["index"],
                    "kind": entry["phase"], "force_limit_n": FORCE_LIMIT_N,
                    "time_limit_s": TIME_LIMIT_S if exp == "b" else None,
                    "target_velocity_m_per_s": entry.get("velocity_m_per_s") if exp == "a" else None}
            self.server.broadcast(info)
            try:
                op, _ = await self._spawn("op", args, None, pass_fds=[op_end.fileno()])
            finally:
                op_end.close()
            children.append(op)
            gone_since = None
            while op.proc.returncode is None:
                if self._controller() is None and self.device == "pointer":
                    gone_since = gone_since or time.monotonic()
                    if time.monotonic() - gone_since > TAB_GONE_S:
                        await op.stop()
                        raise RoundAborted("the console page was closed during the round")
                else:
                    gone_since = None
                try:
                    await asyncio.wait_for(op.proc.wait(), 0.1)
                except asyncio.TimeoutError:
                    pass
            rc = op.proc.returncode
            if rc not in (0, 3) or not json_path.exists():
                raise RoundAborted(f"the operator station ended with exit {rc}: {op.last_error()}")
            result = json.loads(json_path.read_text())
            metrics = result.get("metrics", {})
            if metrics.get("haptic_contact_time_s") is None:
                raise RoundAborted("the round ended without a touch")
            return live_metrics(metrics, exp)
        finally:
            self.server.broadcast({"type": "study", "phase": "between"})
            for c in reversed(children):
                await c.stop()

    async def close(self) -> None:
        return None


def run_live(sd: StudyDir, plan: dict, check: LiveCheck, *, open_browser: bool, log, rate: str | None) -> dict:
    from mdteleop.console.server import ConsoleServer, bind_console, console_url, new_token

    async def main() -> dict:
        token = new_token()
        lsock = bind_console(check.console_host, check.console_port)
        srv = ConsoleServer(token, lsock, force_limit_n=FORCE_LIMIT_N, study=True)
        await srv.start()
        url = console_url(lsock, token)
        print(f"study console: {url}", flush=True)
        if open_browser:
            webbrowser.open(url)
        workdir = Path(tempfile.mkdtemp(prefix="mdteleop-study-"))
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, task.cancel)
        counts = {"ran": 0, "aborted": 0, "complete": False}
        try:
            p = LiveParticipant(srv, check, workdir, rate=rate, log=log)
            counts = await run_study(sd, plan, p, log=log)
            return counts
        except asyncio.CancelledError:
            return counts
        finally:
            srv.broadcast({"type": "study", "phase": "ended", "complete": bool(counts.get("complete"))})
            await asyncio.sleep(0.3)  # the page gets it before the server goes
            await srv.stop()
            shutil.rmtree(workdir, ignore_errors=True)

    return asyncio.run(main())


_ = math
