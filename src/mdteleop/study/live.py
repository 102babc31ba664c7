"""A person at the console: the study's rounds in real time, its pages in the browser.

:class:`LiveParticipant` is the participant of :func:`~mdteleop.study.protocol.run_study` for
``--device pointer|forcedimension|openhaptics|module:Class`` (and for ``--device sim
--connect``). One console server (:class:`~mdteleop.console.server.ConsoleServer`, no trial
controller: the page shows neither method nor settings) serves the page for the whole study;
the protocol's pages are its *views*.

One TOP for the whole study, as in ``mdteleop console``: with ``--local`` one ``mdteleop top``
with the simulated world and no scenario flags (started at the first round, again only if it
dies), with ``--connect`` the given running TOP. Each round is one OP session: ``mdteleop op
--device ...`` with the round's configuration and the console feed, through a ``mdteleop
relay`` with the round's delay (none at zero delay with ``--local``); the OP proposes the
round's whole scenario in its handshake and the TOP resets its simulated world for it
(``rt.session``). The round's scenario is :func:`round_scenario`: the scenario of the
simulated trial of the same plan entry (:func:`~mdteleop.experiments.trial.scenario_for`,
e.g. A's virtual scene, Δt = 0, and its 25 N/cm surface under a 5 N/cm prior), so a live round
and its simulated prediction differ only in who moves the master (and the round's cap). The
OP's result (``--json``) gives the round's metrics; its MCAP log is the round's raw log, the
TOP's log (one per study run, a session record per round) beside it.

Before anything is written, :func:`preflight` asks a ``--connect`` TOP whether it accepts the
configuration of every round of the plan (:func:`~mdteleop.rt.session.probe_session`: the
handshake stops at the TOP's answer, no session starts): a refusal ends the command with one
line naming the round and the TOP's reason.

A round is aborted (recorded, then run again) when the controlling tab is gone (the OP is
stopped after :data:`TAB_GONE_S`; with the pointer device a round during which the tab was gone
at all is aborted however it ended: the page is the device, its force went to zero), when a
child fails, or when the OP ends without a touch. A round (first run or rerun) with the pointer
device starts only when a tab controls the page.
"""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import signal
import tempfile
import time
import webbrowser
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mdteleop.config import Scenario
from mdteleop.console.local import RELAY_READY, TOP_READY, Child, local_relay_args, local_top_args, spawn_child
from mdteleop.experiments.trial import COUNT_METRICS, FLAG_METRICS, flatten_metrics
from mdteleop.sim.metrics import FORCE_LIMIT_N

from .data import StudyDir
from .protocol import TIME_LIMIT_S, RoundAborted, run_study

__all__ = ["LiveCheck", "LiveError", "LiveParticipant", "check_live", "preflight", "round_scenario", "run_live",
           "scenario_toml"]

ROUND_MAX_S = {"a": 40.0, "b": 60.0}  # [s] a round's cap (B: four times the task's 15 s limit)
TAB_GONE_S = 2.0  # [s] a round without a controlling tab this long is aborted
FIRST_PROBE_S = 10.0  # [s] the wait for the TOP's first answer (a TOP just started may still load its code)
VENDOR = ("forcedimension", "openhaptics")


class LiveError(ValueError):
    pass


@dataclass
class LiveCheck:
    device: str
    connect: str | None
    console_host: str
    console_port: int
    key: Path | None = None  # --connect: the running TOP's key file
    rate: str | None = None  # --rate as given (both stations)
    rate_hz: float = 1000.0


def check_live(device: str, connect: str | None, console: str | None, key: Path | None = None,
               rate: str | None = None) -> LiveCheck:
    """Checks that need no DIR: the device exists, the addresses parse, the key file loads
    (``--connect`` needs one: the running TOP's), the rate is the runtime's (``LiveError``)."""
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
    if connect is None and key is not None:
        raise LiveError(f"--key {str(key)!r}: only with --connect (a --local study makes its own key)")
    if connect is not None:
        from mdteleop.net.protocol import KeyFileError, load_key

        if key is None:
            raise LiveError(f"--connect {connect}: give --key, the key file of the TOP there (from 'mdteleop keygen')")
        try:
            load_key(key)
        except KeyFileError as e:
            raise LiveError(f"--key: {e}") from None
    rate_hz = 1000.0
    if rate is not None:
        from mdteleop.rt.loop import is_runtime_rate
        from mdteleop.units import parse_quantity

        try:
            rate_hz = parse_quantity(rate, "frequency", "--rate")
        except ValueError as e:
            raise LiveError(str(e)) from None
        if not is_runtime_rate(rate_hz):
            raise LiveError(f"--rate {rate!r}: {rate_hz:g} Hz is not a rate of the real-time runtime (1000 or 4000 Hz)")
    try:
        host, port = parse_console_address(console)
    except ValueError as e:
        raise LiveError(str(e)) from None
    return LiveCheck(device, connect, host, port, key, rate, rate_hz)


def round_scenario(entry: dict, rate_hz: float = 1000.0) -> Scenario:
    """The session a live round proposes: the scenario of the simulated trial of the same plan
    entry (:func:`~mdteleop.experiments.trial.scenario_for`: method, limit, stiffness map and
    priors, scene, the simulated subject, seed), with the round's cap :data:`ROUND_MAX_S` [s] as
    ``max_duration_s`` and the stations' control rate ``rate_hz`` [Hz]. Its ``network`` section
    (the simulated delay) is not proposed: the relay sets the delay."""
    from mdteleop.experiments.trial import scenario_for

    cond = {k: v for k, v in entry.items() if k not in ("phase", "index", "delay_index", "pass")}
    sc, _ = scenario_for(cond)
    exp = str(entry["experiment"]).lower()
    return sc.model_copy(update={"max_duration_s": ROUND_MAX_S[exp], "rate_hz": float(rate_hz)})


def scenario_toml(sc: Scenario) -> str:
    """``sc`` as a scenario TOML file (``--config``; ``Scenario.from_toml`` reads it back equal).
    Fields that are None (their default) are left out: TOML has no null."""
    import tomli_w

    def drop_none(d: dict) -> dict:
        return {k: drop_none(v) if isinstance(v, dict) else v for k, v in d.items() if v is not None}

    return tomli_w.dumps(drop_none(sc.model_dump(mode="json")))


def _label(entry: dict) -> str:
    """A round's condition in one phrase (for messages)."""
    from mdteleop.config import METHOD_LABELS

    out = [f"experiment {str(entry['experiment']).upper()}", METHOD_LABELS.get(entry["method"], entry["method"])]
    if float(entry["limit_m"]) > 0:
        out.append(f"limit {float(entry['limit_m']) * 100:g} cm")
    out.append(f"Td {float(entry['delay_s']) * 1e3:g} ms")
    if entry.get("velocity_m_per_s") is not None:
        out.append(f"{float(entry['velocity_m_per_s']) * 100:g} cm/s")
    return ", ".join(out)


def preflight(check: LiveCheck, plan: dict | None = None) -> None:
    """Before DIR is touched: the console's port is free, and a ``--connect`` TOP accepts the
    session of every round of ``plan`` (asked once per distinct proposal; no session starts).
    ``LiveError`` (one line: the round, its condition and the TOP's reason) otherwise."""
    from mdteleop.console.server import bind_console

    try:
        s = bind_console(check.console_host, check.console_port)
    except (OSError, ValueError) as e:
        raise LiveError(f"--console {check.console_host}:{check.console_port}: {e}") from None
    s.close()
    if check.connect is None or plan is None:
        return
    from mdteleop.net.protocol import load_key, session_digest
    from mdteleop.rt.session import ProbeError, probe_session, session_blob

    psk = load_key(check.key)
    asked: set[bytes] = set()
    for entry in plan["rounds"]:
        sc = round_scenario(entry, check.rate_hz)
        digest = session_digest(session_blob(sc))
        if digest in asked:
            continue
        try:
            why = probe_session(check.connect, psk, sc, timeout_s=FIRST_PROBE_S if not asked else 5.0)
        except ProbeError as e:
            raise LiveError(f"--connect {check.connect}: {e}") from None
        asked.add(digest)
        if why is not None:
            raise LiveError(f"--connect {check.connect}: the TOP refuses round {int(entry['index']) + 1} of the plan "
                            f"({_label(entry)}): {why}")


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

    def __init__(self, server, check: LiveCheck, workdir: Path, *, log=print) -> None:
        self.server = server
        self.check = check
        self.device = check.device
        self.workdir = workdir
        self.say = log
        self._answers: asyncio.Future | None = None
        self._view: dict | None = None
        self._shown_to: int | None = None
        self.top: Child | None = None  # the --local TOP, one for every round
        self.top_address: str | None = check.connect
        self.top_starts = 0
        self.last_config: Path | None = None  # the last round's --config (what its OP proposed)
        server.on_response = self._on_response
        if check.connect is not None:
            self.key = Path(check.key)
        else:
            from mdteleop.net.protocol import keygen

            self.key = workdir / "psk.key"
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

    def _common(self) -> list[str]:
        return ["--rate", self.check.rate] if self.check.rate else []

    async def _ensure_top(self, sd: StudyDir) -> str:
        """The TOP's address: the ``--connect`` one, or the ``--local`` TOP, started now if it is
        not running (no scenario flags: every round's OP proposes its session). Its MCAP log is
        ``..._desc-topNN_top.mcap`` (one per TOP process; the journal names it)."""
        if self.check.connect is not None:
            return self.check.connect
        if self.top is not None and self.top.proc.returncode is None:
            return self.top_address
        if self.top is not None:
            self.say(f"study: the TOP ended ({self.top.last_error()}); starting it again")
        k = 1 + len(list(sd.beh.glob(f"sub-{sd.participant}_task-{sd.experiment}_desc-top*_top.mcap")))
        log = sd.name(f"desc-top{k:02d}_top.mcap")
        self.top, m = await self._spawn("top", local_top_args(self.key, "--log", str(log), *self._common()), TOP_READY)
        self.top_starts += 1
        self.top_address = f"127.0.0.1:{m.group(1)}"
        sd.journal({"event": "top", "log": log.name, "address": self.top_address})
        return self.top_address

    async def _wait_for_tab(self) -> None:
        """With the pointer device a round needs a controlling tab: a rerun after the tab was
        closed starts when a tab is open again (the participant reopened the page)."""
        if self.device != "pointer":
            return
        told = False
        while self._controller() is None:
            if not told:
                self.say("study: waiting for the console page (open or reload the URL) to start the round")
                told = True
            await asyncio.sleep(0.1)

    async def run_round(self, entry: dict, sd: StudyDir, attempt: int) -> dict:
        from mdteleop.console import feed as F

        exp = sd.experiment
        await self._wait_for_tab()
        sc = round_scenario(entry, self.check.rate_hz)
        cfg = self.workdir / f"round-{entry['index']:03d}-{attempt}.toml"
        cfg.write_text(scenario_toml(sc))
        self.last_config = cfg
        children: list[Child] = []
        try:
            target = await self._ensure_top(sd)
            delay = float(entry["delay_s"])
            if delay > 0.0 or self.check.connect is not None:
                relay, m = await self._spawn("relay", local_relay_args(target, delay), RELAY_READY)
                children.append(relay)
                target = f"127.0.0.1:{m.group(1)}"
            op_end, con_end = F.socket_pair()
            op_end.setblocking(True)
            op_end.set_inheritable(True)
            self.server.attach_feed(con_end)
            json_path = self.workdir / f"round-{entry['index']:03d}-{attempt}.json"
            json_path.unlink(missing_ok=True)
            args = ["op", "--connect", target, "--key", str(self.key), "--device", self.device,
                    "--console-feed-fd", str(op_end.fileno()), "--config", str(cfg), "--connect-timeout", "60s",
                    "--quiet", "--json", str(json_path), "--log", str(sd.mcap_path(entry["index"], attempt, "op"))]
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
            tab_lost = False
            while op.proc.returncode is None:
                if self._controller() is None and self.device == "pointer":
                    tab_lost = True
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
            if tab_lost:
                # the page is the pointer device: without it the force went to zero, which can end the
                # round by itself (the device's end of a touch); such a round is not the participant's
                raise RoundAborted("the console page was closed during the round")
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
        if self.top is not None:
            await self.top.stop()


def run_live(sd: StudyDir, plan: dict, check: LiveCheck, *, open_browser: bool, log) -> dict:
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
        p = None
        try:
            p = LiveParticipant(srv, check, workdir, log=log)
            counts = await run_study(sd, plan, p, log=log)
            return counts
        except asyncio.CancelledError:
            return counts
        finally:
            if p is not None:
                await p.close()
            srv.broadcast({"type": "study", "phase": "ended", "complete": bool(counts.get("complete"))})
            await asyncio.sleep(0.3)  # the page gets it before the server goes
            await srv.stop()
            shutil.rmtree(workdir, ignore_errors=True)

    return asyncio.run(main())

