"""Live view of a running station in the Foxglove app (``op --foxglove``, ``top --foxglove``).

The station's log topics (the same JSON messages and schemas as its MCAP log: ``/op/trace``,
``/top/trace``, ``/events``, ...) and its camera images (``/camera/image``, Foxglove's
``CompressedImage``) are served by ``foxglove-sdk``'s WebSocket server (loopback by default;
open ``ws://HOST:PORT`` in Foxglove, or load ``docs/foxglove/mdteleop-mdt.json``).

Off the control loop's thread: the loop only appends ``(topic, bytes, time)`` to a bounded
deque (latest wins: when it is full the oldest entry is dropped and counted) and returns; a
daemon thread hands the messages to the SDK. Per-tick topics are thinned to ``max_rate_hz``
(100 Hz) before they are queued. A slow, closed or absent viewer never changes a tick.
Resource bounds: ``queue_len`` messages (4096) in the queue, one image per topic in it.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from typing import Any

import numpy as np

from mdteleop.net.mcaplog import (
    _ROW_ENCODERS,
    DEFAULT_SCHEMAS,
    F_TYPE,
    GENERIC_SCHEMA,
    MESSAGE_CLASSES,
    TOPIC_EVENTS,
    TOPIC_METRICS,
    TOPIC_OF_TYPE,
    TOPIC_RT_STATS,
    _jsonable,
    message_schema,
    write_block,
    write_entries,
)

DEFAULT_ADDRESS = "127.0.0.1:8765"


class FoxgloveView:
    """A Foxglove WebSocket server fed from a station's loop; see the module docstring.

    ``host``, ``port`` where to serve (port 0: any free one, see :attr:`port`); ``max_rate_hz``
    the highest rate per topic; ``queue_len`` the bound of the hand-off queue.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, name: str = "mdteleop", max_rate_hz: float = 100.0,
                 queue_len: int = 4096) -> None:
        import foxglove

        if not (max_rate_hz > 0 and 16 <= queue_len <= 1 << 20):
            raise ValueError(f"max_rate_hz={max_rate_hz} must be > 0 and queue_len={queue_len} in 16..1048576")
        self._fg = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        except Exception as e:  # noqa: BLE001 - the SDK raises its own error type for a port in use
            raise OSError(f"--foxglove: cannot serve on {host}:{port} ({e})") from None
        self.host = host
        self.port = int(self.server.port)
        self.min_gap_ns = int(1e9 / max_rate_hz)
        self._q: collections.deque = collections.deque(maxlen=queue_len)
        self._schemas: dict[str, dict] = {}
        self._last_ns: dict[str, int] = {}
        self._channels: dict[str, Any] = {}
        self._wake = threading.Event()
        self._stop = False
        self.queued = 0
        self.published = 0
        self.thinned = 0  # messages left out by max_rate_hz
        self.dropped = 0  # messages pushed out of the full queue (latest wins)
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="foxglove-view", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # ---- called from the control loop (never blocks)

    def register_topic(self, topic: str, schema: dict, schema_name: str | None = None) -> None:
        self._schemas.setdefault(topic, schema)

    def register_record(self, topic: str, schema: dict, fields, fmt: str) -> int:
        self.register_topic(topic, schema)
        return 0

    def write_record(self, channel, values, log_time_ns: int | None = None) -> None:
        """A record of a :class:`~mdteleop.net.mcaplog.RecordChannel`, encoded only when not thinned out."""
        if time.time_ns() - self._last_ns.get(channel.topic, 0) < self.min_gap_ns:
            self.thinned += 1
            return
        self.push(channel.topic, channel.encode(values), log_time_ns)

    def push(self, topic: str, data: bytes, t_ns: int | None = None, *, thin: bool = True) -> None:
        t = time.time_ns() if t_ns is None else int(t_ns)
        if thin:
            last = self._last_ns.get(topic, 0)
            if t - last < self.min_gap_ns:
                self.thinned += 1
                return
            self._last_ns[topic] = t
        q = self._q
        if len(q) == q.maxlen:
            self.dropped += 1
        q.append((topic, data, t))
        self.queued += 1
        self._wake.set()

    def write_json(self, topic: str, obj: dict, log_time_ns: int | None = None, publish_time_ns: int | None = None) -> None:
        self._schemas.setdefault(topic, DEFAULT_SCHEMAS.get(topic, GENERIC_SCHEMA))
        thin = topic not in (TOPIC_EVENTS, TOPIC_METRICS, TOPIC_RT_STATS)
        if thin and time.time_ns() - self._last_ns.get(topic, 0) < self.min_gap_ns:
            self.thinned += 1
            return
        self.push(topic, json.dumps(_jsonable(obj), separators=(",", ":"), allow_nan=False).encode(), log_time_ns, thin=thin)

    def write_row(self, row: np.ndarray, log_time_ns: int | None = None, topic: str | None = None) -> None:
        r = np.asarray(row, dtype=np.float64)
        typ = int(r[F_TYPE]) if np.isfinite(r[F_TYPE]) else -1
        enc = _ROW_ENCODERS.get(typ)
        if enc is None:
            return
        tp = topic or TOPIC_OF_TYPE[typ]
        if tp not in self._schemas:
            self._schemas[tp] = message_schema(MESSAGE_CLASSES[typ])
        if time.time_ns() - self._last_ns.get(tp, 0) < self.min_gap_ns and tp in self._last_ns:
            self.thinned += 1
            return
        self.push(tp, enc(r)[0], log_time_ns)

    def write_encoded(self, topic: str, data: bytes, log_time_ns: int | None = None, publish_time_ns: int | None = None) -> None:
        self.push(topic, data, log_time_ns)

    def write_image(self, topic: str, jpeg: bytes, log_time_ns: int | None = None) -> None:
        """A camera image (JPEG) on ``topic`` as Foxglove's CompressedImage."""
        self.push(topic, bytes(jpeg), log_time_ns, thin=False)
        self._schemas.setdefault(topic, {"_image": True})

    # ---- the publishing thread

    def _channel(self, topic: str):
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            sch = self._schemas.get(topic, GENERIC_SCHEMA)
            if sch.get("_image"):
                from foxglove.channels import CompressedImageChannel

                ch = CompressedImageChannel(topic, context=self.context)
            else:
                ch = fg.Channel(topic, schema=sch, message_encoding="json", context=self.context)
            self._channels[topic] = ch
        return ch

    def _run(self) -> None:
        q = self._q
        while not self._stop:
            self._wake.wait(0.05)
            self._wake.clear()
            while q:
                try:
                    topic, data, t = q.popleft()
                except IndexError:
                    break
                try:
                    ch = self._channel(topic)
                    if self._schemas.get(topic, {}).get("_image"):
                        from foxglove.messages import CompressedImage, Timestamp

                        ch.log(CompressedImage(timestamp=Timestamp(t // 1_000_000_000, t % 1_000_000_000), frame_id="camera",
                                               data=data, format="jpeg"), log_time=t)
                    else:
                        ch.log(data, log_time=t)
                    self.published += 1
                except Exception:  # noqa: BLE001 - a viewer problem must never reach the station
                    self.errors += 1

    def close(self) -> None:
        """Stop the thread and the server (idempotent)."""
        if self._stop:
            return
        self._stop = True
        self._wake.set()
        self._thread.join(2.0)
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001
            pass

    def counters(self) -> dict[str, int]:
        return {"queued": self.queued, "published": self.published, "thinned": self.thinned, "dropped": self.dropped,
                "errors": self.errors}


class TeeLog:
    """What a station's runtime uses as its log: the MCAP log (or none) and a live view.

    Every write goes to the log (if any) and to the :class:`FoxgloveView`; attributes of
    the log (path, counters) are the log's."""

    def __init__(self, log, view: FoxgloveView) -> None:
        self.log = log
        self.view = view

    def __getattr__(self, name: str):
        if self.log is None:
            raise AttributeError(name)
        return getattr(self.log, name)

    @property
    def closed(self) -> bool:
        return self.log.closed if self.log is not None else self.view._stop

    def register_topic(self, topic: str, schema: dict, schema_name: str | None = None):
        self.view.register_topic(topic, schema, schema_name)
        return self.log.register_topic(topic, schema, schema_name) if self.log is not None else 0

    def write_json(self, topic, obj, log_time_ns=None, publish_time_ns=None) -> None:
        if self.log is not None:
            self.log.write_json(topic, obj, log_time_ns, publish_time_ns)
        self.view.write_json(topic, obj, log_time_ns, publish_time_ns)

    def write_row(self, row, log_time_ns=None, topic=None) -> None:
        if self.log is not None:
            self.log.write_row(row, log_time_ns, topic)
        self.view.write_row(row, log_time_ns, topic)

    def write_block(self, block) -> None:
        """A :class:`~mdteleop.net.mcaplog.LogBlock`: its entries to the view, then the block to the
        log in one call (which empties it and counts its dropped entries), as a log alone takes it."""
        write_entries(self.view, block)
        if self.log is not None:
            write_block(self.log, block)
        else:
            block.clear()

    def register_record(self, topic: str, schema: dict, fields, fmt: str) -> int:
        self.view.register_record(topic, schema, fields, fmt)
        return self.log.register_record(topic, schema, fields, fmt) if self.log is not None else 0

    def write_record(self, channel, values, log_time_ns=None) -> None:
        if self.log is not None:
            self.log.write_record(channel, values, log_time_ns)
        self.view.write_record(channel, values, log_time_ns)

    def write_encoded(self, topic, data, log_time_ns=None, publish_time_ns=None) -> None:
        if self.log is not None:
            self.log.write_encoded(topic, data, log_time_ns, publish_time_ns)
        self.view.write_encoded(topic, data, log_time_ns, publish_time_ns)

    def write_image(self, topic: str, jpeg: bytes) -> None:
        self.view.write_image(topic, jpeg)

    def write_event(self, kind: str, text: str = "", log_time_ns=None, **extra) -> None:
        station = getattr(self.log, "station", "") if self.log is not None else self.station
        self.write_json(TOPIC_EVENTS, {"kind": kind, "text": text, "station": station, **extra}, log_time_ns)

    def write_metrics(self, metrics: dict, log_time_ns=None) -> None:
        self.write_json(TOPIC_METRICS, metrics, log_time_ns)

    def write_stats(self, stats, log_time_ns=None) -> None:
        d = stats.as_dict() if hasattr(stats, "as_dict") else dict(stats)
        d.setdefault("station", getattr(self.log, "station", "") if self.log is not None else self.station)
        self.write_json(TOPIC_RT_STATS, d, log_time_ns)

    station = ""

    def flush(self) -> None:
        if self.log is not None:
            self.log.flush()

    def close(self) -> None:
        try:
            if self.log is not None:
                self.log.close()
        finally:
            self.view.close()


# ---- the layout shipped in docs/foxglove/

LAYOUT_PLOTS = (
    ("heights above the object [m]: master, slave, slave on video, rendered plane", "/op/trace",
     (("xm_z_m", "master", "#1f77b4"), ("xs_z_m", "slave (telemetry)", "#d62728"), ("video_z_m", "slave on video", "#ff7f0e"),
      ("d_render_m", "rendered plane", "#2ca02c"))),
    ("forces [N]: rendered on the master, measured contact", "/op/trace",
     (("fm_n", "master force", "#1f77b4"), ("fe_n", "contact force (telemetry)", "#d62728"), ("jump_n", "model jump", "#9467bd"))),
    ("MDT shift sigma [m] and round-trip estimate [s]", "/op/trace",
     (("sigma_m", "shift sigma", "#2ca02c"), ("delay_est_s", "round trip estimate", "#7f7f7f"))),
    ("TOP: actuator and measured normal force [N], status", "/top/trace",
     (("fs_z_n", "actuator force z", "#8c564b"), ("fn_meas_n", "measured normal force", "#d62728"),
      ("status", "status (0 run, 1 hold, 2 stop)", "#7f7f7f"))),
)


def layout_json() -> str:
    """The Foxglove layout for an MDT run (``docs/foxglove/mdteleop-mdt.json``): plots of the
    master, slave and rendered-plane heights, the forces, the shift and delay estimate, the
    TOP's forces and status, and the camera image; built with ``foxglove.layouts``."""
    import foxglove.layouts as fl

    def plot(title: str, topic: str, series) -> object:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{topic}.{f}", label=label, color=color) for f, label, color in series],
            show_legend=True, legend_display="top", is_synced=True))

    plots = [fl.SplitItem(content=plot(*p)) for p in LAYOUT_PLOTS]
    image = fl.ImagePanel(title="camera (delayed video)", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic="/camera/image")))
    left = fl.SplitContainer(direction="column", items=plots[:3])
    right = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=image), plots[3]])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=left), fl.SplitItem(proportion=1, content=right)]))
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"


if __name__ == "__main__":  # python -m mdteleop.net.foxglove > docs/foxglove/mdteleop-mdt.json
    print(layout_json(), end="")
