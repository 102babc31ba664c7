"""The console's HTTP/WebSocket server (aiohttp), run in its own process.

One :class:`ConsoleServer` serves the page (``static/``) and one WebSocket per tab. It
reads the OP's feed (:mod:`mdteleop.console.feed`) on its event loop and fans the newest
state and image frame out to the tabs; what the controlling tab sends (pointer, keys,
re-arm, end of trial) goes back to the OP over the same feed. Nothing here runs in the
haptic loop's process or waits for it.

Flow control, per tab (a late browser drops old data instead of queueing it):

* state messages: at most 60 per second, at once when a new video frame is displayed, and
  never more than :data:`STATE_CREDIT` unacknowledged (the page acknowledges each on
  receipt); a tab without credit gets the newest state when it acknowledges;
* image frames: one unacknowledged at most (the page acknowledges after decoding); frames
  that arrive meanwhile replace each other;
* each tab has its own sender task, so a stalled tab never delays another one.

Security (per run): every HTTP and WebSocket request needs the random token of the printed
URL (query ``token=`` or the cookie the page sets) or gets 403; the WebSocket's Origin must
be this server's own; the Host header must name this server (against DNS rebinding); a
non-loopback bind needs the caller's explicit permission. Every page message is checked
(size, JSON, known type, finite numbers in range, a token-bucket rate limit); a bad one is
dropped and counted by reason and never reaches the OP. The first tab controls; other tabs
only view (their inputs are dropped as ``not_controller``) until no tab controls and one
takes control.
"""

from __future__ import annotations

import argparse
import asyncio
import hmac
import ipaddress
import json
import math
import os
import secrets
import socket
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from aiohttp import WSMsgType, web

from mdteleop.console import feed as F

STATIC_DIR = Path(__file__).with_name("static")
STATE_CREDIT = 2  # state messages in flight per tab at most
STATE_MIN_INTERVAL_S = 1.0 / 60.0  # [s] between two state messages of a tab, unless a new video frame is shown
MAX_PAGE_MESSAGE = 4096  # [bytes] a page message larger than this is dropped
RATE_PER_S = 600.0  # page messages per second per tab (pointer <= 240 Hz, acks <= 90 Hz, pings, stats)
RATE_BURST = 200.0
FORCE_HISTORY_S = 6.0  # [s] of force samples kept for a tab that connects
EVENTS_KEPT = 50
BUILTIN_TYPES = frozenset({"ack", "ping", "stats", "take_control", "response", "pointer", "arm", "end_trial", "settings",
                           "new_trial"})
CONTROL_HEARTBEAT_S = 0.1  # [s] CONTROL message to the OP at least this often
TOKEN_ENV = "MDTELEOP_CONSOLE_TOKEN"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1", "[::1]")
KEY_SPEEDS_M_PER_S = (0.05, 0.10, 0.20, 0.35)  # Experiment A's target velocities (paper §4.1)


class ConsoleAddressError(ValueError):
    """A bad ``--console`` address, a port in use, or a non-loopback bind without permission (one line)."""


def is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_console_address(text: str | None, flag: str = "--console") -> tuple[str, int]:
    """``HOST:PORT``, ``HOST`` or ``:PORT`` (default 127.0.0.1, port 0 = a free one); ``[v6]:PORT``."""
    if text is None or text in ("", "auto"):
        return "127.0.0.1", 0
    t = text.strip()
    host, port_s = t, ""
    if t.startswith("["):
        end = t.find("]")
        if end < 0:
            raise ConsoleAddressError(f"{flag} {text!r}: missing ']' in an IPv6 address")
        host, rest = t[1:end], t[end + 1:]
        if rest and not rest.startswith(":"):
            raise ConsoleAddressError(f"{flag} {text!r}: expected [HOST]:PORT")
        port_s = rest[1:]
    elif t.count(":") == 1:
        host, port_s = t.split(":")
    elif t.count(":") > 1:
        raise ConsoleAddressError(f"{flag} {text!r}: write an IPv6 address as [ADDR]:PORT")
    host = host or "127.0.0.1"
    port = 0
    if port_s:
        if not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
            raise ConsoleAddressError(f"{flag} {text!r}: port {port_s!r} is not a number in 0..65535")
        port = int(port_s)
    if not host.replace(".", "").replace("-", "").replace(":", "").isalnum():
        raise ConsoleAddressError(f"{flag} {text!r}: {host!r} is not a host name or address")
    return host, port


def bind_console(host: str, port: int, *, allow_remote: bool = False, flag: str = "--console",
                 remote_flag: str = "--console-remote") -> socket.socket:
    """A listening TCP socket for the console (``ConsoleAddressError`` with one line on failure)."""
    if not is_loopback(host) and not allow_remote:
        raise ConsoleAddressError(f"{flag} {host}:{port} is not a loopback address: anyone who can reach it and "
                                  f"has the URL's token can drive the OP; add {remote_flag} to allow it")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise ConsoleAddressError(f"{flag} {host}:{port}: cannot resolve {host!r} ({e.strerror})") from None
    fam, _, _, _, addr = infos[0]
    s = socket.socket(fam, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(addr)
        s.listen(64)
    except OSError as e:
        s.close()
        why = "port in use" if e.errno == 98 else (e.strerror or str(e))
        raise ConsoleAddressError(f"{flag} {host}:{port}: cannot listen ({why})") from None
    s.set_inheritable(True)
    return s


def console_url(sock: socket.socket, token: str, host: str | None = None) -> str:
    h, p = sock.getsockname()[:2]
    h = host or h
    if h in ("0.0.0.0", "::"):
        h = socket.gethostname()
    if ":" in h:
        h = f"[{h}]"
    return f"http://{h}:{p}/?token={token}"


def new_token() -> str:
    return secrets.token_urlsafe(24)


# ---- page message validation


class Refused(Exception):
    """A page message is dropped; ``reason`` names the counter."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _num(d: dict, key: str, lo: float, hi: float) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise Refused("bad_value")
    v = float(v)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise Refused("bad_value")
    return v


class TokenBucket:
    def __init__(self, rate: float, burst: float, clock=time.monotonic) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self.level = burst
        self.t = clock()

    def take(self) -> bool:
        now = self.clock()
        self.level = min(self.burst, self.level + (now - self.t) * self.rate)
        self.t = now
        if self.level >= 1.0:
            self.level -= 1.0
            return True
        return False


@dataclass
class Client:
    ws: web.WebSocketResponse
    cid: int
    controller: bool = False
    state_inflight: int = 0
    image_inflight: bool = False
    sent_state_seq: int = -1
    sent_video_seq: float = -1.0
    sent_image_id: int = -1
    sent_sample: int = 0
    last_state_t: float = -math.inf
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    timer: asyncio.TimerHandle | None = None
    bucket: TokenBucket = field(default_factory=lambda: TokenBucket(RATE_PER_S, RATE_BURST))
    stats: dict = field(default_factory=dict)
    view_id: str | None = None  # the study/intro view this tab shows
    closed: bool = False


# ---- views (instructions, questions, ratings, breaks): pages pushed to a tab


class ViewError(ValueError):
    pass


def check_view(view: dict) -> dict:
    """A view the page can render: ``{"id", "title", "blocks": [...], "submit"}``; blocks are
    ``{"kind": "text", "text"}``, ``{"kind": "choice", "name", "options": [{"value", "label"}],
    "required"}`` (ratings and Likert scales are choices) or ``{"kind": "textarea", "name",
    "max_chars"}``. Returns the view; ``ViewError`` when malformed."""
    if not isinstance(view, dict) or not isinstance(view.get("id"), str) or not 1 <= len(view["id"]) <= 64:
        raise ViewError("a view needs an 'id' string of 1..64 characters")
    blocks = view.get("blocks", [])
    if not isinstance(blocks, list):
        raise ViewError("view blocks must be a list")
    names = set()
    for b in blocks:
        kind = b.get("kind") if isinstance(b, dict) else None
        if kind == "text":
            continue
        if kind in ("choice", "textarea"):
            name = b.get("name")
            if not isinstance(name, str) or not name or name in names:
                raise ViewError(f"view {view['id']!r}: a {kind} block needs a unique 'name'")
            names.add(name)
            if kind == "choice" and not (isinstance(b.get("options"), list) and b["options"]):
                raise ViewError(f"view {view['id']!r}: choice {name!r} has no options")
            continue
        raise ViewError(f"view {view['id']!r}: unknown block kind {kind!r}")
    return view


def check_response(view: dict, msg: dict) -> dict:
    """The answers of a page's response to ``view`` (``Refused`` when they do not fit it)."""
    answers = msg.get("answers", {})
    if not isinstance(answers, dict) or msg.get("view") != view["id"]:
        raise Refused("bad_value")
    out: dict[str, Any] = {}
    for b in view.get("blocks", []):
        kind, name = b.get("kind"), b.get("name")
        if kind == "choice":
            allowed = {o.get("value") for o in b["options"]}
            v = answers.get(name)
            if v is None:
                if b.get("required", True):
                    raise Refused("bad_value")
                continue
            if v not in allowed:
                raise Refused("bad_value")
            out[name] = v
        elif kind == "textarea":
            v = answers.get(name, "")
            if not isinstance(v, str) or len(v) > int(b.get("max_chars", 500)):
                raise Refused("bad_value")
            out[name] = v
    if set(answers) - set(out) - {b.get("name") for b in view.get("blocks", [])}:
        raise Refused("bad_value")
    return out


INTRO_VIEW = {
    "id": "intro",
    "title": "Try model-mediated (MMT) and model-displaced (MDT) teleoperation",
    "blocks": [
        {"kind": "text", "text": "The left panel is the remote scene as its camera shows it: delayed by the network. "
                                 "The bar on the right is the force your hand would feel: immediate, from the local model."},
        {"kind": "text", "text": "Drag down in the scene (or hold the arrow key \u2193) to lower the tool onto the surface, "
                                 "press, then move back up. Each press is one trial; its numbers appear in the table."},
        {"kind": "text", "text": "With MMT the force comes about one round trip before the video shows the touch; "
                                 "MDT shifts the model so that both agree. Switch the method and the delay on the right."},
    ],
    "submit": "Start",
}


class ConsoleServer:
    """See the module docstring.

    ``token`` the per-run secret; ``sock`` a listening TCP socket (:func:`bind_console`);
    ``allow_remote`` the caller accepted a non-loopback bind; ``force_limit_n`` [N] the
    force limit line; ``controller`` the trial manager of ``mdteleop console`` (None: the
    console of one ``mdteleop op``); ``intro`` show :data:`INTRO_VIEW` to a new controlling tab.
    """

    def __init__(self, token: str, sock: socket.socket, *, allow_remote: bool = False, force_limit_n: float = 4.0,
                 controller=None, intro: bool = False, on_feed_closed: Callable[[], None] | None = None,
                 study: bool = False) -> None:
        if not token:
            raise ValueError("empty console token")
        self.token = token
        self.sock = sock
        h, p = sock.getsockname()[:2]
        self.port = int(p)
        self.bind_host = h
        self.allow_remote = allow_remote
        self.force_limit_n = float(force_limit_n)
        self.controller = controller
        self.intro = intro
        self.study = study  # the page of a user study: no method, settings or model shown (mdteleop.study.live)
        self.on_feed_closed = on_feed_closed
        self.cookie = f"mdteleop_console_{self.port}"
        self.clients: dict[int, Client] = {}
        self._next_cid = 1
        self.refused: Counter[str] = Counter()  # page messages dropped, by reason
        self.http_refused: Counter[str] = Counter()
        self.feed_sock: socket.socket | None = None
        self.feed_info: dict | None = None
        self.state: dict | None = None  # newest decoded state message
        self.image: tuple[int, float, bytes] | None = None
        self.image_info: dict | None = None
        self.assembler = F.ImageAssembler()
        self.samples: deque = deque(maxlen=int(FORCE_HISTORY_S * 300))
        self.n_samples = 0
        self.events: deque = deque(maxlen=EVENTS_KEPT)
        self._event_seq = 0
        self._handlers: dict[str, tuple[Callable[[Client, dict], None], bool]] = {}
        self.result: dict | None = None
        self.feed_errors = 0
        self._control_sent = None
        self._control_t = -math.inf
        self._arm_counter = 0
        self._pointer_seq = 0
        self._video_times: deque = deque(maxlen=64)
        self._image_times: deque = deque(maxlen=64)
        self.views: dict[int, dict] = {}  # client id -> view shown
        self.on_response: Callable[[Client, dict, dict], None] | None = None
        self._runner: web.AppRunner | None = None
        self._hb_task: asyncio.Task | None = None
        self.app = self._make_app()

    # ---- HTTP

    def _make_app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard], client_max_size=MAX_PAGE_MESSAGE)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_static("/static/", STATIC_DIR, show_index=False, follow_symlinks=False)
        return app

    def _host_ok(self, request: web.Request) -> bool:
        host = (request.host or "").rsplit(":", 1)[0] if not (request.host or "").startswith("[") else \
            request.host.split("]")[0] + "]"
        if is_loopback(self.bind_host):
            return host.strip("[]") in ("127.0.0.1", "localhost", "::1") or host == self.bind_host
        return True  # a non-loopback bind the caller allowed: any name of this host (Origin and token still checked)

    def _token_ok(self, request: web.Request) -> bool:
        t = request.query.get("token") or request.cookies.get(self.cookie) or ""
        return hmac.compare_digest(t.encode(), self.token.encode())

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        if not self._host_ok(request):
            self.http_refused["host"] += 1
            return web.Response(status=403, text="forbidden: unknown Host\n")
        if not self._token_ok(request):
            self.http_refused["token"] += 1
            return web.Response(status=403, text="forbidden: open the console with the URL it printed (with its token)\n")
        resp = await handler(request)
        resp.headers["Referrer-Policy"] = "no-referrer"
        resp.headers["X-Frame-Options"] = "DENY"
        resp.headers["X-Content-Type-Options"] = "nosniff"
        resp.headers["Content-Security-Policy"] = ("default-src 'self'; img-src 'self' blob: data:; style-src 'self'; "
                                                   "connect-src 'self'; frame-ancestors 'none'")
        return resp

    async def _index(self, request: web.Request) -> web.StreamResponse:
        resp = web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})
        if request.query.get("token"):
            resp.set_cookie(self.cookie, self.token, httponly=True, samesite="Strict", path="/")
        return resp

    def _origin_ok(self, request: web.Request) -> bool:
        origin = request.headers.get("Origin")
        if not origin:
            return False
        return origin in (f"http://{request.host}",) and self._host_ok(request)

    # ---- WebSocket

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        if not self._origin_ok(request):
            self.http_refused["origin"] += 1
            return web.Response(status=403, text="forbidden: foreign Origin\n")
        # frames up to 64 kB are read and then dropped as too big (counted); larger ones close the socket
        ws = web.WebSocketResponse(max_msg_size=1 << 16, heartbeat=5.0, compress=False)
        await ws.prepare(request)
        c = Client(ws, self._next_cid)
        self._next_cid += 1
        if not any(o.controller for o in self.clients.values()):
            c.controller = True
        self.clients[c.cid] = c
        sender = asyncio.ensure_future(self._sender(c))
        try:
            await self._send_json(c, self._hello(c))
            if self.intro and c.controller and self.controller is not None:
                self.intro = False  # once per run: a reloaded tab goes straight to the console
                self.show_view(c, INTRO_VIEW)
            self._update_control()
            c.wake.set()
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._on_page_message(c, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    self.refused["binary"] += 1
                elif msg.type == WSMsgType.ERROR:
                    break
        finally:
            c.closed = True
            c.wake.set()
            self.clients.pop(c.cid, None)
            self.views.pop(c.cid, None)
            if c.timer is not None:
                c.timer.cancel()
            sender.cancel()
            was = c.controller
            c.controller = False
            if was:
                self._update_control()
                self._broadcast_roles()
        return ws

    def _hello(self, c: Client) -> dict:
        return {
            "type": "hello", "cid": c.cid, "role": "controller" if c.controller else "viewer",
            "mode": "local" if self.controller is not None else "op",
            "config": self.feed_info, "force_limit_n": self.force_limit_n, "key_speeds_m_per_s": list(KEY_SPEEDS_M_PER_S),
            "t_wall": time.time(), "events": list(self.events)[-10:],
            "force": self._samples_since(c, history=True),
            "local": self.controller.snapshot() if self.controller is not None else None,
            "result": self.result, "study": self.study,
        }

    def _samples_since(self, c: Client, history: bool = False) -> list:
        n_new = self.n_samples - c.sent_sample
        if history:
            n_new = len(self.samples)
        n_new = min(n_new, len(self.samples))
        c.sent_sample = self.n_samples
        if n_new <= 0:
            return [[], []]
        tail = list(self.samples)[-n_new:]
        return [[round(t, 4) for t, _ in tail], [round(f, 4) for _, f in tail]]

    async def _send_json(self, c: Client, obj: dict) -> None:
        if c.closed or c.ws.closed:
            return
        try:
            await c.ws.send_str(json.dumps(obj, separators=(",", ":"), allow_nan=False))
        except (ConnectionError, RuntimeError):
            c.closed = True

    def _post(self, c: Client, obj: dict) -> None:
        """Queue a small message to a tab without waiting (its order with the sender's is kept by aiohttp)."""
        if not c.closed:
            asyncio.ensure_future(self._send_json(c, obj))

    def broadcast(self, obj: dict) -> None:
        for c in list(self.clients.values()):
            self._post(c, obj)

    def _broadcast_roles(self) -> None:
        free = not any(o.controller for o in self.clients.values())
        for c in self.clients.values():
            self._post(c, {"type": "role", "role": "controller" if c.controller else "viewer", "control_free": free})

    async def _sender(self, c: Client) -> None:
        loop = asyncio.get_running_loop()
        try:
            while not c.closed:
                await c.wake.wait()
                c.wake.clear()
                if c.closed:
                    break
                await self._send_image(c)
                st = self.state
                if st is None or st["seq"] == c.sent_state_seq or c.state_inflight >= STATE_CREDIT:
                    continue
                now = loop.time()
                urgent = st["video_seq"] != c.sent_video_seq
                wait = c.last_state_t + STATE_MIN_INTERVAL_S - now
                if not urgent and wait > 0:
                    if c.timer is None:
                        c.timer = loop.call_later(wait, self._timer_wake, c)
                    continue
                c.sent_state_seq = st["seq"]
                c.sent_video_seq = st["video_seq"]
                c.last_state_t = now
                c.state_inflight += 1
                await self._send_json(c, self._page_state(c, st))
        except asyncio.CancelledError:
            pass

    def _timer_wake(self, c: Client) -> None:
        c.timer = None
        c.wake.set()

    async def _send_image(self, c: Client) -> None:
        img = self.image
        if img is None or c.image_inflight or img[0] == c.sent_image_id or self.image_info is None:
            return
        fid, t_recv, payload = img
        info = dict(self.image_info, type="image", id=fid, t_op_recv_wall=t_recv, t_send_wall=time.time())
        head = json.dumps(info, separators=(",", ":"), allow_nan=False).encode()
        jpeg = payload[self.image_info["offset"]:]
        c.image_inflight = True
        c.sent_image_id = fid
        try:
            await c.ws.send_bytes(len(head).to_bytes(4, "little") + head + jpeg)
        except (ConnectionError, RuntimeError):
            c.closed = True

    def _page_state(self, c: Client, st: dict) -> dict:
        def r(v, nd=6):
            return None if v is None or not math.isfinite(v) else round(v, nd)

        flags = st["flags"]
        status = st["top_status"]
        return {
            "type": "state", "seq": st["seq"], "t_wall": st["t_wall"], "t_send_wall": time.time(),
            "t_feed_wall": st.get("t_feed_wall"),
            "phase": F.PHASE_NAMES[st["phase"]] if st["phase"] < len(F.PHASE_NAMES) else "unknown",
            "link": F.LINK_STATES[st["link_state"]] if st["link_state"] < len(F.LINK_STATES) else "unknown",
            "top": {0: "running", 1: "hold", 2: "safe stop"}.get(status, "unknown"),
            "stale": bool(flags & F.SF_STALE), "started": bool(flags & F.SF_STARTED),
            "arm_pending": bool(flags & F.SF_ARM_PENDING), "in_contact": bool(flags & F.SF_IN_CONTACT),
            "t_station": r(st["t_station_s"], 4), "t_trial": r(st["t_trial_s"], 4),
            "xm": [r(st["xm_x"]), r(st["xm_y"]), r(st["xm_z"])], "vm": [r(st["vm_x"]), r(st["vm_y"]), r(st["vm_z"])],
            "f": [r(st["f_x"], 4), r(st["f_y"], 4), r(st["f_z"], 4)],
            "fn": r(math.sqrt(st["f_x"] ** 2 + st["f_y"] ** 2 + st["f_z"] ** 2), 4), "f_peak": r(st["f_peak_n"], 4),
            "sigma": r(st["sigma_m"]), "delay": r(st["delay_est_s"]), "k": r(st["k_n_per_m"], 2),
            "pen": r(st["pen_m"]), "cell_measured": bool(flags & F.SF_CELL_MEASURED),
            "xs": [r(st["xs_x"]), r(st["xs_y"]), r(st["xs_z"])], "fe": r(st["fe_n"], 4),
            "video": {"seq": st["video_seq"], "x": [r(st["video_x"]), r(st["video_y"]), r(st["video_z"])],
                      "depth": r(st["video_depth_m"]), "contact": bool(flags & F.SF_VIDEO_CONTACT),
                      "t_capture_wall": r(st["video_t_capture_wall"], 6) or None,
                      "t_op_recv_wall": r(st["video_t_recv_wall"], 6), "fps": r(self._fps(self._video_times), 1)},
            "image_fps": r(self._fps(self._image_times), 1),
            "plane": {"valid": bool(flags & F.SF_PLANE_VALID), "n": [r(st["plane_nx"]), r(st["plane_ny"]), r(st["plane_nz"])],
                      "d": r(st["plane_d_m"])},
            "energy": r(st["energy_j"]), "jump": r(st["jump_n"], 4),
            "loop": {"ticks": st["ticks"], "missed": st["missed"], "jitter_max_us": r(st["jitter_max_us"], 1),
                     "rate_hz": (self.feed_info or {}).get("rate_hz")},
            "force": self._samples_since(c),
            "refused": sum(self.refused.values()),
        }

    @staticmethod
    def _fps(times: deque) -> float:
        if len(times) < 2 or time.monotonic() - times[-1] > 1.0:
            return 0.0
        span = times[-1] - times[0]
        return (len(times) - 1) / span if span > 0 else 0.0

    # ---- page messages

    def _on_page_message(self, c: Client, data: str) -> None:
        try:
            if len(data) > MAX_PAGE_MESSAGE:
                raise Refused("too_big")
            if not c.bucket.take():
                raise Refused("rate")
            try:
                msg = json.loads(data)
            except ValueError:
                raise Refused("not_json") from None
            if not isinstance(msg, dict):
                raise Refused("not_json")
            self._handle(c, msg)
        except Refused as e:
            self.refused[e.reason] += 1

    def _handle(self, c: Client, msg: dict) -> None:
        kind = msg.get("type")
        if kind == "ack":
            if "s" in msg:
                c.state_inflight = max(0, c.state_inflight - 1)
            if "img" in msg:
                c.image_inflight = False
            c.wake.set()
            return
        if kind == "ping":
            t = _num(msg, "t", 0.0, 1e13)
            self._post(c, {"type": "pong", "t": t, "ts": time.time() * 1e3})
            return
        if kind == "stats":
            c.stats = {k: _num(msg, k, -1e7, 1e7) for k in msg if k != "type" and isinstance(msg.get(k), (int, float))}
            return
        if kind == "take_control":
            if not any(o.controller for o in self.clients.values()):
                c.controller = True
                self._update_control()
                self._broadcast_roles()
            return
        if kind == "response":
            view = self.views.get(c.cid)
            if view is None:
                raise Refused("bad_value")
            answers = check_response(view, msg)
            self.views.pop(c.cid, None)
            if view["id"] == "intro":
                self._post(c, {"type": "view", "view": None})
            elif self.on_response is not None:
                self.on_response(c, view, answers)
            return
        if kind in self._handlers and kind not in BUILTIN_TYPES:
            handler, controller_only = self._handlers[kind]
            if controller_only and not c.controller:
                raise Refused("not_controller")
            try:
                handler(c, msg)
            except ValueError:
                raise Refused("bad_value") from None
            return
        if kind not in ("pointer", "arm", "end_trial", "settings", "new_trial"):
            raise Refused("unknown_type")
        if not c.controller:
            raise Refused("not_controller")
        if kind == "pointer":
            self._pointer(msg)
        elif kind == "arm":
            self._arm_counter += 1
            self._feed_send(F.arm_message(self._arm_counter))
        elif kind == "end_trial":
            self._feed_send(F.T_END)
        elif self.controller is None:
            raise Refused("unknown_type")
        elif kind == "settings":
            try:
                self.controller.apply_settings(msg.get("settings"))
            except ValueError:
                raise Refused("bad_value") from None
        elif kind == "new_trial":
            self.controller.new_trial("new trial requested")

    def _pointer(self, msg: dict) -> None:
        info = self.feed_info or {}
        start = info.get("start_m")
        ws = float(info.get("workspace_m", 0.25))
        drag = msg.get("drag") is True
        keys = msg.get("keys") is True
        vmax = max(KEY_SPEEDS_M_PER_S) * 1.001
        v = (_num(msg, "vx", -vmax, vmax), _num(msg, "vy", -vmax, vmax), _num(msg, "vz", -vmax, vmax)) if keys else (0.0, 0.0, 0.0)
        if drag:
            if start is None:
                raise Refused("bad_value")
            tgt = tuple(_num(msg, k, s - ws, s + ws) for k, s in zip(("x", "y", "z"), start))
        else:
            tgt = (math.nan, math.nan, math.nan)
        self._pointer_seq += 1
        self._feed_send(F.pointer_message(self._pointer_seq, tgt, v, dragging=drag, keys=keys))

    # ---- control of the OP

    def _update_control(self) -> None:
        on = any(c.controller for c in self.clients.values())
        if on != self._control_sent:
            self._control_sent = on
            self._control_t = time.monotonic()
            self._feed_send(F.control_message(on))

    async def _heartbeat(self) -> None:
        while True:
            await asyncio.sleep(CONTROL_HEARTBEAT_S)
            on = any(c.controller for c in self.clients.values())
            self._control_sent = on
            self._feed_send(F.control_message(on))

    # ---- views

    # ---- extension points (``mdteleop console``'s trial manager, study runners)

    def add_event(self, kind: str, text: str, **extra) -> None:
        """An event line in every page (and in the list a new page gets): numbered, so a page that
        reconnects shows each line once."""
        self._event_seq += 1
        ev = {**extra, "kind": kind, "text": text, "seq": self._event_seq}
        self.events.append(ev)
        self.broadcast({"type": "event", **ev})

    def add_route(self, method: str, path: str, handler) -> None:
        """Serve ``handler`` (an aiohttp handler) at ``path`` (before :meth:`start`); it is behind the
        same token and Host checks and security headers as the page."""
        if path in ("/", "/ws") or path.startswith("/static/"):
            raise ValueError(f"route {path!r} is the console's own")
        self.app.router.add_route(method, path, handler)

    def on_message(self, kind: str, handler: Callable[[Client, dict], None], *, controller_only: bool = True) -> None:
        """Handle page messages of type ``kind`` with ``handler(client, msg)`` (validated by it: raising
        ``ValueError`` or :class:`Refused` drops the message and counts it); the console's own types
        cannot be replaced. Messages are rate-limited as every page message."""
        if kind in BUILTIN_TYPES:
            raise ValueError(f"page message type {kind!r} is the console's own")
        self._handlers[kind] = (handler, controller_only)

    def show_view(self, c: Client, view: dict | None) -> None:
        """Show ``view`` (see :func:`check_view`) to tab ``c``, or hide it (None)."""
        if view is None:
            self.views.pop(c.cid, None)
        else:
            self.views[c.cid] = check_view(view)
        self._post(c, {"type": "view", "view": view})

    # ---- the feed from the OP

    def attach_feed(self, sock: socket.socket) -> None:
        """Read the OP's feed from ``sock`` (the console end of :func:`~mdteleop.console.feed.socket_pair`)."""
        self.detach_feed()
        sock.setblocking(False)
        self.feed_sock = sock
        self.result = None
        self.state = None  # nothing the last OP said holds for the next one
        self.feed_info = None
        self.image = self.image_info = None
        self.assembler = F.ImageAssembler()
        self.broadcast({"type": "config", "config": None})
        self._control_sent = None
        asyncio.get_running_loop().add_reader(sock.fileno(), self._on_feed)
        self._update_control()

    def detach_feed(self) -> None:
        s = self.feed_sock
        if s is not None:
            try:
                asyncio.get_running_loop().remove_reader(s.fileno())
            except (ValueError, OSError):
                pass
            s.close()
            self.feed_sock = None

    def _feed_send(self, data: bytes) -> None:
        s = self.feed_sock
        if s is None:
            return
        try:
            s.send(data)
        except BlockingIOError:
            self.feed_errors += 1
        except OSError:
            self._feed_closed()

    def _feed_closed(self) -> None:
        self.detach_feed()
        self.broadcast({"type": "op_ended"})
        if self.on_feed_closed is not None:
            self.on_feed_closed()

    def _on_feed(self) -> None:
        s = self.feed_sock
        got_state = False
        got_image = False
        for _ in range(1000):
            try:
                data = s.recv(F.PART_BYTES + 64)
            except BlockingIOError:
                break
            except OSError:
                self._feed_closed()
                return
            if not data:
                self._feed_closed()
                return
            kind = data[:1]
            try:
                if kind == F.T_STATE:
                    st = F.decode_state(data)
                    st["t_feed_wall"] = time.time()
                    if self.state is None or st["video_seq"] != self.state["video_seq"]:
                        self._video_times.append(time.monotonic())
                    self.state = st
                    self.samples.append((st["t_station_s"], st["f_peak_n"]))
                    self.n_samples += 1
                    got_state = True
                elif kind == F.T_IMAGE:
                    img = self.assembler.add(data)
                    if img is not None:
                        info = _image_info(img[2])
                        if info is not None:
                            self.image, self.image_info = img, info
                            self._image_times.append(time.monotonic())
                            got_image = True
                elif kind == F.T_HELLO:
                    self.feed_info = json.loads(data[1:])
                    self.broadcast({"type": "config", "config": self.feed_info})
                elif kind == F.T_EVENT:
                    ev = json.loads(data[1:])
                    self.add_event(str(ev.get("kind", "")), str(ev.get("text", "")), **{
                        k: v for k, v in ev.items() if k not in ("kind", "text", "seq")})
                elif kind == F.T_RESULT:
                    self.result = json.loads(data[1:])
                    self.broadcast({"type": "result", "result": self.result})
                else:
                    self.feed_errors += 1
            except ValueError:
                self.feed_errors += 1
        if got_state or got_image:
            for c in self.clients.values():
                c.wake.set()

    # ---- lifetime

    async def start(self) -> None:
        self._runner = web.AppRunner(self.app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await self._runner.setup()
        site = web.SockSite(self._runner, self.sock)
        await site.start()
        self._hb_task = asyncio.ensure_future(self._heartbeat())

    async def stop(self) -> None:
        if self._hb_task is not None:
            self._hb_task.cancel()
        for c in list(self.clients.values()):
            try:
                await c.ws.close()
            except Exception:  # noqa: BLE001 - closing a dead socket
                pass
        if self._runner is not None:
            await self._runner.cleanup()
        self.detach_feed()

    def counters(self) -> dict:
        return {"page_refused": dict(self.refused), "http_refused": dict(self.http_refused), "feed_errors": self.feed_errors,
                "image_parts_dropped": self.assembler.dropped, "tabs": len(self.clients)}


def _image_info(payload: bytes) -> dict | None:
    from mdteleop.rt.camera_feed import decode_image_header

    try:
        return decode_image_header(payload)
    except ValueError:
        return None


# ---- the console process of ``mdteleop op --console``


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mdteleop.console.server",
                                 description="console server of 'mdteleop op --console' (started by the OP)")
    ap.add_argument("--listen-fd", type=int, required=True)
    ap.add_argument("--feed-fd", type=int, required=True)
    ap.add_argument("--force-limit", type=float, default=4.0)
    ap.add_argument("--allow-remote", action="store_true")
    ap.add_argument("--linger", type=float, default=0.5, help="seconds to stay after the OP closed the feed")
    a = ap.parse_args(argv)
    token = os.environ.pop(TOKEN_ENV, "")
    if not token:
        print("console: no token in the environment", file=sys.stderr)
        return 2
    lsock = socket.socket(fileno=a.listen_fd)
    fsock = socket.socket(fileno=a.feed_fd)

    async def run() -> None:
        done = asyncio.Event()
        loop = asyncio.get_running_loop()

        def closed() -> None:
            loop.call_later(a.linger, done.set)

        srv = ConsoleServer(token, lsock, allow_remote=a.allow_remote, force_limit_n=a.force_limit, on_feed_closed=closed)
        await srv.start()
        srv.attach_feed(fsock)
        import signal

        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, done.set)
        await done.wait()
        await srv.stop()

    asyncio.run(run())
    return 0


if __name__ == "__main__":  # pragma: no cover - the OP starts it
    sys.exit(_main())
