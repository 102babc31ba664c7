"""The Foxglove live view: a Foxglove WebSocket client (protocol foxglove.sdk.v1, written out
here) subscribes and receives what a station logs; the loop's side never blocks and is bounded."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="the 'foxglove' extra is not installed")

from mdteleop.net.foxglove import FoxgloveView, TeeLog  # noqa: E402
from mdteleop.net.mcaplog import RecordChannel  # noqa: E402


class WsClient:
    """Just enough RFC 6455 for the test: handshake, masked text frames out, frames in."""

    def __init__(self, port: int) -> None:
        self.s = socket.create_connection(("127.0.0.1", port), timeout=10)
        key = base64.b64encode(os.urandom(16)).decode()
        self.s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                        "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.s.recv(1)
        assert b" 101 " in head.split(b"\r\n")[0], head
        self.buf = b""

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.s.recv(65536)
            if not chunk:
                raise EOFError
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        return b0 & 0x0F, self._read(n)

    def send_json(self, obj) -> None:
        data = json.dumps(obj).encode()
        mask = os.urandom(4)
        hdr = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126 else bytes([0x80 | 126]) + struct.pack(">H", len(data)))
        self.s.sendall(hdr + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def test_view_serves_the_station_topics_to_a_foxglove_client():
    view = FoxgloveView("127.0.0.1", 0, max_rate_hz=1000.0)
    tee = TeeLog(None, view)
    tee.station = "op"
    try:
        tr = RecordChannel(tee, "/op/trace", ("t_s", "xm_z_m", "fm_n"), title="mdteleop.OpTrace")
        tr.write((0.0, 0.1, 0.0))  # announces the channel
        tee.write_image("/camera/image", b"\xff\xd8jpeg\xff\xd9")
        c = WsClient(view.port)
        chans = {}
        end = time.monotonic() + 10
        while len(chans) < 2 and time.monotonic() < end:
            op, data = c.recv()
            if op == 1:
                msg = json.loads(data)
                if msg.get("op") == "advertise":
                    chans.update({ch["topic"]: ch for ch in msg["channels"]})
        assert chans["/op/trace"]["encoding"] == "json"
        assert json.loads(chans["/op/trace"]["schema"])["title"] == "mdteleop.OpTrace"
        assert chans["/camera/image"]["schemaName"] == "foxglove.CompressedImage"
        c.send_json({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": chans["/op/trace"]["id"]}]})
        time.sleep(0.3)
        got = []
        deadline = time.monotonic() + 10
        k = 1
        while not got and time.monotonic() < deadline:
            tr.write((k * 1e-3, 0.1 - k * 1e-4, 0.5))
            k += 1
            c.s.settimeout(0.05)
            try:
                while True:
                    op, data = c.recv()
                    if op == 2 and data[0] == 1:
                        sub, _t = struct.unpack("<IQ", data[1:13])
                        got.append((sub, json.loads(data[13:])))
            except (socket.timeout, TimeoutError):
                pass
        assert got and got[0][0] == 7 and set(got[0][1]) == {"t_s", "xm_z_m", "fm_n"} and got[0][1]["fm_n"] == 0.5
    finally:
        tee.close()


def test_the_loop_side_is_bounded_and_never_waits():
    view = FoxgloveView("127.0.0.1", 0, max_rate_hz=1e9, queue_len=64)
    try:
        view._stop = True  # the publishing thread gone (or stuck): the loop must not notice
        view._thread.join(2.0)
        t0 = time.perf_counter()
        for i in range(20000):
            view.write_encoded("/op/trace", b'{"t_s":%d}' % i)
        per_call_us = (time.perf_counter() - t0) / 20000 * 1e6
        assert len(view._q) == 64 and view.dropped == 20000 - 64  # latest wins: the newest 64 are kept
        assert view._q[-1][1] == b'{"t_s":19999}'
        assert per_call_us < 50
    finally:
        view.close()


def test_per_tick_topics_are_thinned_to_the_rate():
    view = FoxgloveView("127.0.0.1", 0, max_rate_hz=100.0)
    try:
        t = 1_000_000_000_000
        for i in range(1000):  # 1 s at 1 kHz of log time
            view.push("/top/trace", b"{}", t + i * 1_000_000)
        assert view.queued == 100 and view.thinned == 900
        for i in range(5):
            view.write_json("/events", {"kind": "hold", "text": str(i)})  # events are never thinned
        assert view.queued == 105
    finally:
        view.close()


def test_layout_file_is_current_and_names_logged_fields():
    from pathlib import Path

    from mdteleop.net.foxglove import LAYOUT_PLOTS, layout_json
    from mdteleop.rt.op import OP_TRACE_FIELDS
    from mdteleop.rt.top import TOP_TRACE_FIELDS

    f = Path(__file__).parents[2] / "docs" / "foxglove" / "mdteleop-mdt.json"
    assert f.read_text() == layout_json()  # regenerate: python -m mdteleop.net.foxglove > docs/foxglove/mdteleop-mdt.json
    text = f.read_text()
    fields = {"/op/trace": OP_TRACE_FIELDS, "/top/trace": TOP_TRACE_FIELDS}
    for _title, topic, series in LAYOUT_PLOTS:
        for name, _label, _color in series:
            assert name in fields[topic] and f'"{topic}.{name}"' in text
    assert '"/camera/image"' in text


def test_a_log_block_reaches_the_view_entry_by_entry_and_the_log_in_one_call(tmp_path):
    """``--foxglove`` with a log: a station's LogBlock goes to the view entry by entry and to the log
    as one block, and the block's dropped entries are counted by the log itself (not on the wrapper,
    where the log's later drops would be hidden from its watch)."""
    import math

    from mdteleop.core.messages import Command
    from mdteleop.net import mcaplog as M
    from mdteleop.rt.common import log_row

    rows = [Command(i, i * 1e-3, (0.0, 0.01 * math.sin(i), 0.1), (0.0, 0.0, -0.01), (0.0, 0.0, 0.5)).to_row()
            for i in range(1, 9)]
    log = M.McapLogger(tmp_path / "t.mcap", station="op")
    view = FoxgloveView("127.0.0.1", 0, max_rate_hz=1e9)
    calls = []
    real = log.write_block
    log.write_block = lambda b: (calls.append(int(b.fill[M.FILL_ENTRIES])), real(b))
    tee = TeeLog(log, view)
    try:
        block = M.LogBlock(4096)
        for i, r in enumerate(rows):
            log_row(block.buf, block.ibuf, block.fill, 0, 1_000 + i, r)
        block.fill[M.FILL_DROPPED] = 5  # entries a full block refused
        M.write_block(tee, block)
        assert calls == [8]  # the log got the block in one call
        assert view.queued + view.thinned == 8  # the view saw every entry
        assert log.dropped == 5 and "dropped" not in vars(tee) and tee.dropped == 5
        assert block.entries == 0 and block.fill[M.FILL_DROPPED] == 0
        M.write_block(TeeLog(None, view), block)  # a view alone: nothing to hand over, the block stays empty
        assert view.queued + view.thinned == 8
    finally:
        view.close()
        log.close()
    np.testing.assert_array_equal(M.read_rows(tmp_path / "t.mcap", "/op/command"), np.array(rows))
