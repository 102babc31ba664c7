"""The console server without a browser: token, Origin, Host, page message validation, roles."""

import asyncio
import json
import socket

import aiohttp
import pytest

from mdteleop.console import feed as F
from mdteleop.console.server import (
    ConsoleAddressError,
    ConsoleServer,
    bind_console,
    check_response,
    parse_console_address,
)

HELLO = {"start_m": [0.0, 0.0, 0.1], "workspace_m": 0.25, "rate_hz": 1000.0, "method": "mdt", "limit_m": 0.05,
         "device": "pointer", "world": {"normal": [0, 0, 1], "offset_m": 0, "area_width_m": 0.04, "area_depth_m": 0.12,
                                        "n_areas": 1}}


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


async def _server(**kw):
    srv = ConsoleServer("sekrit-token", bind_console("127.0.0.1", 0), **kw)
    await srv.start()
    op, con = F.socket_pair()
    srv.attach_feed(con)
    op.send(F.encode_json(F.T_HELLO, HELLO))
    base = f"http://127.0.0.1:{srv.port}"
    return srv, op, base


def _op_inputs(op):
    out = []
    op.setblocking(False)
    while True:
        try:
            out.append(op.recv(256))
        except BlockingIOError:
            return out


def test_token_host_and_origin_are_required():
    async def go():
        srv, op, base = await _server()
        try:
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
                for url, want in ((f"{base}/", 403), (f"{base}/?token=wrong", 403), (f"{base}/static/console.js", 403),
                                  (f"{base}/?token=sekrit-token", 200)):
                    async with s.get(url) as r:
                        assert r.status == want, url
                        if want == 200:
                            assert "mdteleop console" in await r.text()
                            assert r.cookies[srv.cookie].value == "sekrit-token"
                async with s.get(f"{base}/static/console.js") as r:  # the cookie the page got suffices
                    assert r.status == 200
                async with s.get(f"{base}/?token=sekrit-token", headers={"Host": "evil.example:80"}) as r:
                    assert r.status == 403  # DNS rebinding
                for origin in ("http://evil.example", None):
                    hdr = {"Origin": origin} if origin else {}
                    with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                        await s.ws_connect(f"{base}/ws?token=sekrit-token", headers=hdr)
                    assert e.value.status == 403
                ws = await s.ws_connect(f"{base}/ws?token=sekrit-token", headers={"Origin": base})
                hello = json.loads((await ws.receive()).data)
                assert hello["type"] == "hello" and hello["role"] == "controller"
                await ws.close()
            assert srv.http_refused["token"] == 3 and srv.http_refused["origin"] == 2 and srv.http_refused["host"] == 1
        finally:
            await srv.stop()
    run(go())


def test_page_messages_are_validated_rate_limited_and_only_the_controller_drives():
    async def go():
        srv, op, base = await _server()
        try:
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
                url, hdr = f"{base}/ws?token=sekrit-token", {"Origin": base}
                ctl = await s.ws_connect(url, headers=hdr)
                await ctl.receive()
                view = await s.ws_connect(url, headers=hdr)
                assert json.loads((await view.receive()).data)["role"] == "viewer"
                await asyncio.sleep(0.2)
                _op_inputs(op)  # control heartbeats so far
                good = {"type": "pointer", "drag": True, "keys": False, "x": 0.0, "y": 0.0, "z": 0.05}
                await ctl.send_str(json.dumps(good))
                for bad in ("not json", json.dumps([1]), json.dumps({"type": "nope"}),
                            json.dumps(dict(good, z=1.0)),  # outside the workspace
                            '{"type": "pointer", "drag": true, "x": 0, "y": 0, "z": NaN}',
                            json.dumps({"type": "pointer", "keys": True, "vx": 0, "vy": 0, "vz": -5.0}),
                            "x" * 5000):
                    await ctl.send_str(bad)
                await view.send_str(json.dumps(good))  # a viewer's input
                await asyncio.sleep(0.3)
                got = [m for m in _op_inputs(op) if m[:1] == F.T_POINTER]
                assert len(got) == 1 and F.POINTER.unpack(got[0])[6] == pytest.approx(0.05)
                r = srv.refused
                assert r["not_json"] == 2 and r["unknown_type"] == 1 and r["bad_value"] == 3
                assert r["not_controller"] == 1 and r["too_big"] + srv.http_refused.get("too_big", 0) <= 1
                for _ in range(400):  # a flood: the bucket (burst 200) drops the excess
                    await ctl.send_str(json.dumps({"type": "ack", "s": 1}))
                await asyncio.sleep(0.3)
                assert r["rate"] > 100
                await ctl.close()  # the controller leaves: the OP is told, the viewer may take control
                await asyncio.sleep(0.3)
                ctrl = [m for m in _op_inputs(op) if m[:1] == F.T_CONTROL]
                assert ctrl and F.CONTROL.unpack(ctrl[-1])[1] == 0
                await view.send_str(json.dumps({"type": "take_control"}))
                await asyncio.sleep(0.3)
                assert any(c.controller for c in srv.clients.values())
                await view.close()
        finally:
            await srv.stop()
    run(go())


def test_state_reaches_the_page_and_a_late_page_gets_the_newest_not_a_queue():
    async def go():
        srv, op, base = await _server()
        try:
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
                ws = await s.ws_connect(f"{base}/ws?token=sekrit-token", headers={"Origin": base})
                await ws.receive()
                msg = bytearray(F.STATE.size)
                for i in range(200):  # 200 states, the page acknowledges none
                    vals = [0.0] * len(F.STATE_FIELDS)
                    d = dict(zip(F.STATE_FIELDS, vals))
                    d.update(type=F.T_STATE, version=F.VERSION, phase=2, link_state=1, top_status=0, flags=0, pad=0,
                             seq=i + 1, missed=0, ticks=i, video_seq=float(i))
                    msg = F.STATE.pack(*[d[k] for k in F.STATE_FIELDS])
                    op.send(msg)
                await asyncio.sleep(0.5)
                states = []
                while True:
                    try:
                        m = await ws.receive(timeout=0.2)
                    except asyncio.TimeoutError:
                        break
                    d = json.loads(m.data)
                    if d["type"] == "state":
                        states.append(d)
                assert 1 <= len(states) <= 2  # the credit: at most 2 unacknowledged
                if states[-1]["seq"] != 200:
                    for st in states:
                        await ws.send_str(json.dumps({"type": "ack", "s": st["seq"]}))
                    while True:
                        m = json.loads((await ws.receive(timeout=2)).data)
                        if m["type"] == "state":
                            break
                    states.append(m)
                assert states[-1]["seq"] == 200  # the newest, nothing in between
                await ws.close()
        finally:
            await srv.stop()
    run(go())


def test_addresses_and_binding():
    assert parse_console_address(None) == ("127.0.0.1", 0)
    assert parse_console_address(":8080") == ("127.0.0.1", 8080)
    assert parse_console_address("[::1]:9") == ("::1", 9)
    for bad in ("host:port", "1.2.3.4:70000", "a b:1", "::1:5"):
        with pytest.raises(ConsoleAddressError):
            parse_console_address(bad)
    with pytest.raises(ConsoleAddressError, match="not a loopback address"):
        bind_console("0.0.0.0", 0)
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    with pytest.raises(ConsoleAddressError, match="port in use"):
        bind_console("127.0.0.1", busy.getsockname()[1])
    busy.close()


def test_view_responses_must_fit_the_view():
    view = {"id": "rate", "blocks": [{"kind": "choice", "name": "r", "options": [{"value": v, "label": str(v)} for v in range(1, 6)]},
                                     {"kind": "textarea", "name": "c", "max_chars": 10}]}
    assert check_response(view, {"view": "rate", "answers": {"r": 3, "c": "ok"}}) == {"r": 3, "c": "ok"}
    for bad in ({"view": "other", "answers": {"r": 3}}, {"view": "rate", "answers": {"r": 6}},
                {"view": "rate", "answers": {}}, {"view": "rate", "answers": {"r": 1, "c": "x" * 11}},
                {"view": "rate", "answers": {"r": 1, "zz": 1}}):
        with pytest.raises(Exception):
            check_response(view, bad)


def test_extension_routes_messages_and_numbered_events():
    from aiohttp import web

    async def go():
        srv = ConsoleServer("sekrit-token", bind_console("127.0.0.1", 0))
        got = []

        async def study(request):
            return web.json_response({"study": True})

        def on_rating(c, msg):
            v = msg.get("value")
            if not isinstance(v, int) or not 1 <= v <= 7:
                raise ValueError(f"rating {v!r}")
            got.append((c.cid, v))

        with pytest.raises(ValueError):
            srv.on_message("pointer", on_rating)  # the console's own types stay its own
        with pytest.raises(ValueError):
            srv.add_route("GET", "/ws", study)
        srv.on_message("rating", on_rating)
        srv.add_route("GET", "/study", study)  # before start: the routes are fixed then
        await srv.start()
        op, con = F.socket_pair()
        srv.attach_feed(con)
        op.send(F.encode_json(F.T_HELLO, HELLO))
        base = f"http://127.0.0.1:{srv.port}"
        try:
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
                async with s.get(f"{base}/study") as r:
                    assert r.status == 403  # behind the token like the page
                async with s.get(f"{base}/study?token=sekrit-token") as r:
                    assert r.status == 200 and (await r.json()) == {"study": True}
                    assert "Content-Security-Policy" in r.headers
                srv.add_event("trial", "trial 1: MMT")
                op.send(F.encode_json(F.T_EVENT, {"kind": "armed", "text": "armed", "t_s": 0.1}))
                await asyncio.sleep(0.2)
                ws = await s.ws_connect(f"{base}/ws?token=sekrit-token", headers={"Origin": base})
                hello = json.loads((await ws.receive()).data)
                assert [(e["seq"], e["text"]) for e in hello["events"]] == [(1, "trial 1: MMT"), (2, "armed")]
                for v in (3, 99, "x"):
                    await ws.send_str(json.dumps({"type": "rating", "value": v}))
                await asyncio.sleep(0.2)
                await ws.close()
            assert got == [(hello["cid"], 3)] and srv.refused["bad_value"] == 2
        finally:
            await srv.stop()
    run(go())


def test_console_process_imports_no_numeric_stack():
    """The console process starts beside the OP's loop on the same cores: it must not load the
    OP's numpy/numba stack (0.4 s of CPU at each start), only the feed's wire format."""
    import subprocess
    import sys

    code = ("import sys, mdteleop.console.server as s; from mdteleop.console import feed; "
            "feed.decode_state; print(sorted(m for m in ('numpy', 'numba', 'mdteleop.stations.op', 'mdteleop.rt.common') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.strip() == "[]"


def test_console_reporter_forwards_events():
    from mdteleop.rt.common import ConsoleReporter, Reporter

    a, b = F.socket_pair()
    try:
        rep = ConsoleReporter("op", None, F.OpConsoleFeed(a), quiet=True)
        assert isinstance(rep, Reporter)
        rep.event("warning", "a test event", t_s=1.5)
        msg = b.recv(4096)
        assert msg[:1] == F.T_EVENT and json.loads(msg[1:])["text"] == "a test event"
    finally:
        a.close()
        b.close()
