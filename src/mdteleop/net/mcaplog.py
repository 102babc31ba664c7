"""MCAP recording of a networked run: JSON messages with JSON-schema'd channels.

:class:`McapLogger` writes message rows of :mod:`mdteleop.core.messages` (as JSON objects
with the typed dataclass field names: ``seq``, ``t_send_s``, ``x_m`` ...) and free-form
JSON records (loop statistics, events, metrics) to an MCAP file that standard MCAP tools
and Foxglove read. Log times are integer nanoseconds (by default ``time.time_ns()``, so
files from the two stations line up on a wall-clock axis).

Crash safety: messages are grouped in chunks of ``chunk_size`` bytes (LZ4 when the ``lz4``
package is installed, else uncompressed) and the file is flushed to the OS at least every
``flush_interval_s``. :meth:`McapLogger.close` (also registered with ``atexit``) writes the
summary and footer. A process killed before that leaves the header and every complete
chunk on disk; :func:`iter_mcap` reads such a file up to the cut (``mcap recover`` repairs
it for other tools).

Non-finite floats are written as JSON ``null`` (JSON has no NaN/Inf).
"""

from __future__ import annotations

import atexit
import json
import math
import operator
import os
import struct
import threading
import time
import weakref
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from mdteleop import __version__
from mdteleop.core.messages import (
    F_TYPE,
    MESSAGE_CLASSES,
    MSG_COMMAND,
    MSG_LEN,
    MSG_PLANE,
    MSG_STIFFNESS,
    MSG_TELEMETRY,
    MSG_VIDEO,
    decode_row,
)

TOPIC_COMMAND = "/op/command"
TOPIC_TELEMETRY = "/top/telemetry"
TOPIC_STIFFNESS = "/model/stiffness"
TOPIC_PLANE = "/model/plane"
TOPIC_VIDEO = "/video/frame"
TOPIC_RT_STATS = "/rt/stats"
TOPIC_EVENTS = "/events"
TOPIC_METRICS = "/metrics"

TOPIC_OF_TYPE = {
    MSG_COMMAND: TOPIC_COMMAND,
    MSG_TELEMETRY: TOPIC_TELEMETRY,
    MSG_STIFFNESS: TOPIC_STIFFNESS,
    MSG_PLANE: TOPIC_PLANE,
    MSG_VIDEO: TOPIC_VIDEO,
}

_NUM = {"type": ["number", "null"]}
_JSON_TYPES = {
    "int": {"type": "integer"},
    "float": _NUM,
    "bool": {"type": "boolean"},
    "tuple[float, float, float]": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3},
}


def message_schema(cls: type) -> dict:
    """JSON schema of a message dataclass of :mod:`mdteleop.core.messages` (field names and types)."""
    props = {}
    for f in fields(cls):
        js = _JSON_TYPES.get(f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type)))
        if js is None:
            raise TypeError(f"{cls.__name__}.{f.name}: no JSON schema for type {f.type!r}")
        props[f.name] = dict(js)
    return {
        "title": f"mdteleop.{cls.__name__}",
        "type": "object",
        "properties": props,
        "required": [f.name for f in fields(cls)],
        "additionalProperties": False,
    }


RT_STATS_SCHEMA = {
    "title": "mdteleop.LoopStats",
    "type": "object",
    "description": "Real-time loop statistics; *_us in microseconds, elapsed_s in seconds.",
    "properties": {
        "station": {"type": "string"},
        "rate_hz": _NUM,
        "ticks": {"type": "integer"},
        "missed": {"type": "integer"},
        "overruns": {"type": "integer"},
        "elapsed_s": _NUM,
        **{
            f"{q}_{p}_us": _NUM
            for q in ("jitter", "lateness")
            for p in ("p50", "p99", "p999", "max")
        },
        "cost_p50_us": _NUM,
        "cost_p99_us": _NUM,
        "cost_max_us": _NUM,
        "realtime": {"type": "boolean"},
    },
}
EVENT_SCHEMA = {
    "title": "mdteleop.Event",
    "type": "object",
    "description": "Something that happened (link established, peer lost, safe stop, ...).",
    "properties": {"kind": {"type": "string"}, "text": {"type": "string"}, "station": {"type": "string"}},
    "required": ["kind"],
}
METRICS_SCHEMA = {
    "title": "mdteleop.Metrics",
    "type": "object",
    "description": "Named scalar metrics and counters (SI units, see the key names).",
    "additionalProperties": {"type": ["number", "integer", "string", "boolean", "null"]},
}
GENERIC_SCHEMA = {"title": "mdteleop.Record", "type": "object"}
DEFAULT_SCHEMAS = {TOPIC_RT_STATS: RT_STATS_SCHEMA, TOPIC_EVENTS: EVENT_SCHEMA, TOPIC_METRICS: METRICS_SCHEMA}


def _jsonable(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (bool, int, str)) or v is None:
        return v
    if isinstance(v, (np.floating,)):
        return _jsonable(float(v))
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_jsonable(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    raise TypeError(f"value {v!r} of type {type(v).__name__} is not JSON-serialisable")


def row_to_dict(row: np.ndarray) -> dict:
    """Typed JSON-ready dict of a message row (dataclass field names)."""
    msg = decode_row(np.asarray(row, dtype=np.float64))
    return {f.name: _jsonable(getattr(msg, f.name)) for f in fields(msg)}


def dict_to_row(topic_or_type: str | int, d: dict) -> np.ndarray:
    """Inverse of :func:`row_to_dict`: the message row of a logged dict (a message topic or type code)."""
    t = topic_or_type
    if isinstance(t, str):
        inv = {v: k for k, v in TOPIC_OF_TYPE.items()}
        if t not in inv:
            raise ValueError(f"topic {t!r} does not carry message rows")
        t = inv[t]
    cls = MESSAGE_CLASSES.get(int(t))
    if cls is None:
        raise ValueError(f"unknown message type {t}")
    vals = {}
    for f in fields(cls):
        v = d[f.name]
        if v is None:
            v = float("nan")
        vals[f.name] = tuple(float("nan") if x is None else x for x in v) if isinstance(v, list) else v
    return cls(**vals).to_row()


class McapLogger:
    """Writer of one MCAP file; not shared between processes, safe to call from several threads.

    ``path``: output file (refused if it exists unless ``overwrite``); ``station`` a label
    stored in the file metadata; ``chunk_size`` [bytes]; ``flush_interval_s`` [s].
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        station: str = "",
        overwrite: bool = False,
        chunk_size: int = 256 * 1024,
        flush_interval_s: float = 1.0,
        metadata: dict[str, str] | None = None,
        fileobj: Any = None,
    ) -> None:
        self.path = Path(path)
        if chunk_size < 1024:
            raise ValueError(f"chunk_size={chunk_size} below 1024 bytes")
        if fileobj is None:
            if self.path.exists() and not overwrite:
                raise FileExistsError(f"log file {self.path} already exists")
            fileobj = open(self.path, "wb")
        self._file = fileobj
        try:
            import lz4.frame  # noqa: F401

            compression = CompressionType.LZ4
        except ImportError:
            compression = CompressionType.NONE
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile="", library=f"mdteleop {__version__}")
        meta = {"station": station, "software": f"mdteleop {__version__}"}
        meta.update(metadata or {})
        self._writer.add_metadata("mdteleop", {str(k): str(v) for k, v in meta.items()})
        self._init_common(station, flush_interval_s)

    def _init_common(self, station: str, flush_interval_s: float) -> None:
        self.station = station
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self._flush_ns = int(flush_interval_s * 1e9)
        self._last_flush = time.monotonic_ns()
        self._closed = False
        self.messages = 0
        self.dropped = 0  # entries of a LogBlock that did not fit (and, in a ProcessLogger, messages its queue refused)
        self._adopted: list[LogBlock] = []  # blocks whose entries close() writes before the end of the file
        self._atexit = _register_close(self)

    def adopt_block(self, block: LogBlock) -> None:
        """Write what ``block`` holds when the log is closed (a runtime's last ticks, if it did not
        hand them over itself)."""
        self._adopted.append(block)

    def _write_adopted(self) -> None:
        for b in self._adopted:
            if b.fill[FILL_ENTRIES] or b.fill[FILL_DROPPED]:
                self.write_block(b)

    # ---- channels

    def register_topic(self, topic: str, schema: dict, schema_name: str | None = None) -> int:
        """Register (once) a JSON channel with a JSON schema; returns its channel id."""
        with self._lock:
            return self._register(topic, schema, schema_name)

    def _register(self, topic: str, schema: dict, schema_name: str | None = None) -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        name = schema_name or schema.get("title") or topic.strip("/").replace("/", ".")
        sid = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        ch = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = ch
        self._seq[topic] = 0
        return ch

    def register_record(self, topic: str, schema: dict, fields: tuple[str, ...], fmt: str) -> int:
        """Register a :class:`RecordChannel`'s topic (numeric records of ``fields``); its channel id."""
        return self.register_topic(topic, schema)

    # ---- writing

    def write_record(self, channel: RecordChannel, values: tuple, log_time_ns: int | None = None) -> None:
        """Write one record of a :class:`RecordChannel` (encoded here, in the caller's thread)."""
        self.write_encoded(channel.topic, channel.encode(values), log_time_ns)

    def write_json(self, topic: str, obj: dict, log_time_ns: int | None = None, publish_time_ns: int | None = None) -> None:
        """Write one JSON object on ``topic`` (registered on first use with its default schema,
        or a generic object schema). Times [ns]; default ``time.time_ns()``.
        """
        if not isinstance(obj, dict):
            raise TypeError(f"MCAP JSON record must be a dict, got {type(obj).__name__}")
        data = json.dumps(_jsonable(obj), separators=(",", ":"), allow_nan=False).encode()
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"log file {self.path} is closed")
            ch = self._register(topic, DEFAULT_SCHEMAS.get(topic, GENERIC_SCHEMA))
            self._add(topic, ch, data, t, t if publish_time_ns is None else int(publish_time_ns))

    def write_row(self, row: np.ndarray, log_time_ns: int | None = None, topic: str | None = None) -> None:
        """Write a message row on its default topic (:data:`TOPIC_OF_TYPE`) or ``topic``.

        The publish time is the row's sender time ``t_send_s`` in ns. The JSON is the same
        as ``json.dumps(row_to_dict(row))`` (floats in shortest round-trip form, so rows
        read back bit-exactly), produced by a per-type encoder that is about ten times
        faster, for use inside a real-time loop.
        """
        r = np.asarray(row, dtype=np.float64)
        msg_type = int(r[F_TYPE]) if np.isfinite(r[F_TYPE]) else -1
        enc = _ROW_ENCODERS.get(msg_type)
        if enc is None:
            raise ValueError(f"row has unknown message type {r[F_TYPE]}")
        tp = topic or TOPIC_OF_TYPE[msg_type]
        data, pub = enc(r)
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"log file {self.path} is closed")
            ch = self._channels.get(tp)
            if ch is None:
                ch = self._register(tp, message_schema(MESSAGE_CLASSES[msg_type]))
            self._add(tp, ch, data, t, pub if pub is not None else t)

    def write_encoded(self, topic: str, data: bytes, log_time_ns: int | None = None, publish_time_ns: int | None = None) -> None:
        """Write an already encoded JSON message on a topic registered with :meth:`register_topic`."""
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"log file {self.path} is closed")
            ch = self._channels.get(topic)
            if ch is None:
                raise KeyError(f"topic {topic!r} is not registered")
            self._add(topic, ch, data, t, t if publish_time_ns is None else int(publish_time_ns))

    def _add(self, topic: str, ch: int, data: bytes, t: int, pub: int) -> None:
        # caller holds the lock
        self._seq[topic] += 1
        self._writer.add_message(ch, t, data, pub, self._seq[topic] & 0xFFFFFFFF)
        self.messages += 1
        self._maybe_flush()

    def write_rows(self, rows: np.ndarray, log_time_ns: int | None = None) -> None:
        """Write each row of an (n, MSG_LEN) array (all with the same log time)."""
        t = time.time_ns() if log_time_ns is None else log_time_ns
        for r in np.atleast_2d(rows):
            self.write_row(r, t)

    def write_block(self, block: LogBlock) -> None:
        """Write the entries of a :class:`LogBlock` (encoded here) and empty it; its dropped
        entries are counted in :attr:`dropped`."""
        self.dropped += int(block.fill[FILL_DROPPED])
        try:
            write_entries(self, block)
        finally:
            block.clear()

    def write_stats(self, stats: Any, log_time_ns: int | None = None) -> None:
        """Write a :class:`~mdteleop.rt.loop.LoopStats` (or its dict) on ``/rt/stats``."""
        d = stats.as_dict() if hasattr(stats, "as_dict") else dict(stats)
        d.setdefault("station", self.station)
        self.write_json(TOPIC_RT_STATS, d, log_time_ns)

    def write_event(self, kind: str, text: str = "", log_time_ns: int | None = None, **extra: Any) -> None:
        """Write an event on ``/events``."""
        self.write_json(TOPIC_EVENTS, {"kind": kind, "text": text, "station": self.station, **extra}, log_time_ns)

    def write_metrics(self, metrics: dict, log_time_ns: int | None = None) -> None:
        """Write a flat dict of scalars on ``/metrics``."""
        self.write_json(TOPIC_METRICS, metrics, log_time_ns)

    def _maybe_flush(self) -> None:
        now = time.monotonic_ns()
        if now - self._last_flush >= self._flush_ns:
            self._file.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Push buffered file data to the OS (complete chunks only; the open chunk stays in memory)."""
        with self._lock:
            if not self._closed:
                self._file.flush()

    def close(self) -> None:
        """Finish the file (last chunk, summary, footer) and close it; safe to call twice."""
        if not self._closed:
            self._write_adopted()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()
                atexit.unregister(self._atexit)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> McapLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _num(v: float) -> str:
    return repr(v) if math.isfinite(v) else "null"


def _make_row_encoder(cls: type):
    """Encoder of one message type: row (array or sequence of MSG_LEN floats) -> (JSON bytes,
    publish time [ns] or None).

    Same output as ``json.dumps(row_to_dict(row), separators=(",", ":"))``.
    """
    parts: list[tuple[str, str, int]] = []  # (name, kind, index)
    i = 1
    for f in fields(cls):
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if kind == "tuple[float, float, float]":
            parts.append((f.name, "v3", i))
            i += 3
        else:
            parts.append((f.name, kind, i))
            i += 1
    # the dataclass lists seq, t_send_s first: row fields 1 and 2
    keys = [f'"{name}":' for name, _, _ in parts]
    # the usual row (every value finite): one %-format of the values gathered by one C call;
    # %r is repr (the shortest round-trip form json.dumps writes), %d is str(int(v))
    spec = {"float": "%r", "int": "%d", "bool": "%s", "v3": "[%r,%r,%r]"}
    template = "{" + ",".join(key + spec[kind] for key, (_, kind, _) in zip(keys, parts)) + "}"
    # one (row index, kind) per value the template formats (a v3 field gives three)
    flat = [(j + c, kind) for _, kind, j in parts for c in (range(3) if kind == "v3" else (0,))]
    gather = operator.itemgetter(*(i for i, _ in flat))
    bools = [n for n, (_, kind) in enumerate(flat) if kind == "bool"]

    def encode_any(vals) -> str:
        out = []
        for key, (_, kind, j) in zip(keys, parts):
            if kind == "float":
                out.append(key + _num(vals[j]))
            elif kind == "int":
                v = vals[j]
                out.append(key + (str(int(v)) if math.isfinite(v) else "null"))
            elif kind == "bool":
                out.append(key + ("true" if vals[j] != 0.0 else "false"))
            else:  # v3
                out.append(key + "[" + _num(vals[j]) + "," + _num(vals[j + 1]) + "," + _num(vals[j + 2]) + "]")
        return "{" + ",".join(out) + "}"

    def encode(r) -> tuple[bytes, int | None]:
        vals = r.tolist() if hasattr(r, "tolist") else r
        args = gather(vals)
        if all(map(math.isfinite, args)):
            if bools:
                args = list(args)
                for n in bools:
                    args[n] = "true" if args[n] != 0.0 else "false"
            text = template % tuple(args)
        else:  # NaN/Inf: null (and an int field's NaN too)
            text = encode_any(vals)
        pub_s = vals[2]
        pub = int(pub_s * 1e9) if math.isfinite(pub_s) and 0 <= pub_s < 1.8e10 else None  # u64 ns
        return text.encode(), pub

    return encode


_ROW_ENCODERS = {t: _make_row_encoder(c) for t, c in MESSAGE_CLASSES.items()}


def record_encoder(fields: tuple[str, ...], fmt: str = "%.10g"):
    """Encoder of flat numeric records: values in ``fields`` order -> JSON bytes (``fmt`` per
    number, non-finite values ``null``); ``ValueError`` when the number of values is wrong.
    Used by :class:`RecordChannel` in-process and by the writer process of :class:`ProcessLogger`."""
    template = "{" + ",".join(f'"{n}":{fmt}' for n in fields) + "}"
    keys = [f'"{n}":' for n in fields]
    n_fields = len(fields)

    def encode(values: Iterable[float], topic: str = "") -> bytes:
        vals = [float(v) for v in values]
        if len(vals) != n_fields:
            raise ValueError(f"{topic}: {len(vals)} values for {n_fields} fields")
        if all(map(math.isfinite, vals)):
            return (template % tuple(vals)).encode()
        return ("{" + ",".join(k + (fmt % v if math.isfinite(v) else "null") for k, v in zip(keys, vals)) + "}").encode()

    return encode


class RecordChannel:
    """Fast writer of flat numeric records (one JSON object per message) on one topic.

    For per-tick traces inside a real-time loop: the JSON text is produced by one
    ``%``-format with ``fmt`` (default ``%.10g``: 10 significant digits, i.e. 0.1 µs at
    1000 s, 1 nm at 10 m) instead of ``json.dumps``; non-finite values become ``null``.
    With a :class:`ProcessLogger` the values go raw to its writer process, which encodes them.
    ``fields`` are the key names (with their unit in the name); the schema marks each as
    a number. ``description`` goes into the JSON schema.
    """

    def __init__(self, logger: McapLogger, topic: str, fields: Iterable[str], *, title: str, description: str = "",
                 fmt: str = "%.10g") -> None:
        self.fields = tuple(fields)
        if not self.fields:
            raise ValueError("a record channel needs at least one field")
        for name in self.fields:
            if not name.isidentifier():
                raise ValueError(f"field name {name!r} is not an identifier")
        self.logger = logger
        self.topic = topic
        schema = {
            "title": title,
            "type": "object",
            "description": description,
            "properties": {n: dict(_NUM) for n in self.fields},
            "required": list(self.fields),
            "additionalProperties": False,
        }
        self.fmt = fmt
        self._encode = record_encoder(self.fields, fmt)
        self._id = logger.register_record(topic, schema, self.fields, fmt)

    def encode(self, values: Iterable[float]) -> bytes:
        """The JSON bytes of one record (``values`` in field order)."""
        return self._encode(values, self.topic)

    def write(self, values: tuple, log_time_ns: int | None = None) -> None:
        """Write one record (a tuple of numbers in field order)."""
        self.logger.write_record(self, values, log_time_ns)


# ---- log blocks: the entries of many ticks handed to the logger in one call

LOG_BLOCK_HEAD = 3  # slots ahead of an entry's values: block channel, log time [ns], number of values
LOG_BLOCK_SLOTS = 1 << 14  # default size of a LogBlock [float64 slots] (128 KiB: ~500 trace records)
LOG_BLOCK_MIN_SLOTS, LOG_BLOCK_MAX_SLOTS = 256, 1 << 20  # the bounds of a LogBlock's size [slots]
FILL_USED, FILL_ENTRIES, FILL_DROPPED = 0, 1, 2  # LogBlock.fill: slots used, entries, entries refused (full)


class LogBlock:
    """Log entries of several ticks, written by compiled code, handed to a logger in one call.

    Writing one message through a logger costs its caller 3-6 µs of Python (a frame built, a
    queue appended); a control tick's compiled code writes its rows and records into this
    preallocated buffer instead (``rt.common.log_entry``, ``log_row``: each entry
    :data:`LOG_BLOCK_HEAD` int64 slots, its block channel, log time [ns] and number of values,
    then the values as float64), and the runtime hands the block to :func:`write_block` every
    few ticks. ``slots`` [float64 slots] bounds it (:data:`LOG_BLOCK_MIN_SLOTS` ..
    :data:`LOG_BLOCK_MAX_SLOTS`); an entry that does not fit is dropped and counted
    (``fill[FILL_DROPPED]``), never waited for. Block channel 0 is a message row on its
    type's default topic (:data:`TOPIC_OF_TYPE`); :meth:`row_topic` and :meth:`record`
    give the ids of the other destinations.
    """

    def __init__(self, slots: int = LOG_BLOCK_SLOTS) -> None:
        if not LOG_BLOCK_MIN_SLOTS <= slots <= LOG_BLOCK_MAX_SLOTS:
            raise ValueError(f"log block of {slots} slots not in {LOG_BLOCK_MIN_SLOTS}..{LOG_BLOCK_MAX_SLOTS}")
        self.buf = np.zeros(int(slots))
        self.ibuf = self.buf.view(np.int64)  # the same memory: the entries' int64 head slots
        self.fill = np.zeros(3, dtype=np.int64)
        self.channels: list = [None]  # block channel -> None (row, default topic), a topic (row), a RecordChannel

    def row_topic(self, topic: str) -> int:
        """The block channel of message rows written on ``topic`` instead of their default one."""
        if topic not in self.channels:
            self.channels.append(topic)
        return self.channels.index(topic)

    def record(self, channel: RecordChannel) -> int:
        """The block channel of ``channel``'s records (registered with the logger it writes to)."""
        for i, c in enumerate(self.channels):
            if c is channel:
                return i
        self.channels.append(channel)
        return len(self.channels) - 1

    @property
    def entries(self) -> int:
        return int(self.fill[FILL_ENTRIES])

    def clear(self) -> None:
        self.fill[:] = 0

    def items(self) -> Iterator[tuple[int, int, list[float]]]:
        """The entries in the order written: (block channel, log time [ns], values)."""
        return _block_items(self.buf[: int(self.fill[FILL_USED])])


def _block_items(buf: np.ndarray) -> Iterator[tuple[int, int, list[float]]]:
    vals = buf.tolist()
    ints = buf.view(np.int64).tolist()
    p, end = 0, len(vals)
    while p + LOG_BLOCK_HEAD <= end:
        n = ints[p + 2]
        yield ints[p], ints[p + 1], vals[p + LOG_BLOCK_HEAD : p + LOG_BLOCK_HEAD + n]
        p += LOG_BLOCK_HEAD + n


def write_block(log, block: LogBlock) -> None:
    """Hand ``block``'s entries to ``log`` and empty it: in one call to a log that takes blocks
    (:meth:`McapLogger.write_block`, :meth:`ProcessLogger.write_block`, a log with a live view,
    :meth:`~mdteleop.net.foxglove.TeeLog.write_block`), else one ``write_row`` /
    ``write_record`` per entry (a live view alone). Only the log's own class is asked: a
    wrapper that hands unknown attributes to its log must not pass the block to the log alone.
    The block's dropped entries are counted by the log that takes the block."""
    if getattr(type(log), "write_block", None) is not None:
        log.write_block(block)
        return
    try:
        write_entries(log, block)
    finally:
        block.clear()


def write_entries(sink, block: LogBlock) -> None:
    """Write ``block``'s entries to ``sink`` in their order, one ``write_row`` (a row
    channel: its topic or None) or ``write_record`` (a record channel) each; the block is left
    as it is."""
    chans = block.channels
    for ch, t, vals in block.items():
        c = chans[ch]
        if c is None or isinstance(c, str):
            sink.write_row(np.asarray(vals), t, c)
        else:
            sink.write_record(c, vals, t)


def _register_close(logger: McapLogger):
    ref = weakref.ref(logger)

    def _close() -> None:
        lg = ref()
        if lg is not None:
            lg.close()

    atexit.register(_close)
    return _close


# ---- reading


@dataclass(frozen=True)
class LoggedMessage:
    """One message read back: topic, times [ns] and the decoded JSON object."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: dict


def _complete(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 16:
                return False
            f.seek(-8, os.SEEK_END)
            if f.read(8) != b"\x89MCAP0\r\n":
                return False
            f.seek(0)
            return make_reader(f).get_summary() is not None
    except (McapError, OSError, ValueError, EOFError):
        return False


def iter_mcap(path: str | os.PathLike[str], topics: Iterable[str] | None = None) -> Iterator[LoggedMessage]:
    """Messages of an MCAP file in log-time order (complete file) or file order up to the cut
    (truncated file, e.g. after a crash), as :class:`LoggedMessage`.
    """
    p = Path(path)
    want = None if topics is None else set([topics] if isinstance(topics, str) else topics)
    if _complete(p):
        with open(p, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages(topics=want):
                yield LoggedMessage(channel.topic, message.log_time, message.publish_time, message.sequence, json.loads(message.data))
        return
    channels: dict[int, Channel] = {}
    with open(p, "rb") as f:
        records = StreamReader(f, record_size_limit=1 << 30).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, OSError, KeyError, struct.error):
                return  # truncated or damaged tail: stop at the last complete record
            if isinstance(rec, Schema):
                continue
            if isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or (want is not None and ch.topic not in want):
                    continue
                try:
                    data = json.loads(rec.data)
                except ValueError:
                    continue
                yield LoggedMessage(ch.topic, rec.log_time, rec.publish_time, rec.sequence, data)


def read_mcap(path: str | os.PathLike[str], topics: Iterable[str] | None = None) -> dict[str, list[dict]]:
    """All messages of a file grouped per topic: {topic: [data dict + ``log_time_ns``, ...]}."""
    out: dict[str, list[dict]] = {}
    for m in iter_mcap(path, topics):
        out.setdefault(m.topic, []).append({**m.data, "log_time_ns": m.log_time_ns})
    return out


def read_rows(path: str | os.PathLike[str], topic: str) -> np.ndarray:
    """The message rows logged on a row topic (e.g. ``/op/command``), shape (n, MSG_LEN)."""
    rows = [dict_to_row(topic, m.data) for m in iter_mcap(path, [topic])]
    return np.array(rows).reshape(-1, MSG_LEN)


def read_metadata(path: str | os.PathLike[str], name: str = "mdteleop") -> dict[str, str]:
    """The metadata record ``name`` of an MCAP file (written when the log was opened), also from a
    truncated file; empty when absent.
    """
    from mcap.records import Metadata

    with open(Path(path), "rb") as f:
        records = StreamReader(f, record_size_limit=1 << 30).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return {}
            except (McapError, EOFError, ValueError, OSError, KeyError, struct.error):
                return {}
            if isinstance(rec, Metadata) and rec.name == name:
                return dict(rec.metadata)


def is_complete(path: str | os.PathLike[str]) -> bool:
    """True when the file has its summary and footer (the writer was closed); False if it was cut short."""
    return _complete(Path(path))


# frames from a ProcessLogger to its writer process (``mdteleop.net.logwriter``): a u32 length,
# then the body; the body's first byte says what it is
FRAME = struct.Struct("<I")
OP_PICKLE = 0  # a pickled tuple: ("open", ...), ("schema", ...), ("record", ...), ("json", ...), ("msg", ...)
OP_ROW = 1  # a message row: channel id (u16), topic-or-default flag, log time [ns] (i64), MSG_LEN float64
OP_RECORD = 2  # a record of a RecordChannel: channel id (u16), log time [ns] (i64), its values as float64
OP_BLOCK = 3  # the entries of a LogBlock: block number (u32), then its used slots as they are (LogBlock layout)
BLOCK_FRAME = struct.Struct("<IB3xI")  # the values start 8 bytes into the body: aligned
ROW_FRAME = struct.Struct(f"<IBHq{MSG_LEN}d")
RECORD_HEAD = struct.Struct("<IBHq")

LOG_QUEUE_DEFAULT_BYTES = 16 << 20  # the default bound of a ProcessLogger's queue [bytes]
LOG_QUEUE_MIN_BYTES = 1 << 20  # [bytes]
LOG_QUEUE_MAX_BYTES = 1 << 30  # the largest queue a ProcessLogger accepts [bytes]
LOG_RESERVE_BYTES = 1 << 18  # [bytes] beyond a ProcessLogger's queue bound, for its end-of-run records only
TOPIC_TRIAL = "/metrics/trial"  # the OP's whole result (rt.op)
# written once, at the end of a run, and what a run is judged by: they use the reserve
END_OF_RUN_TOPICS = frozenset({TOPIC_RT_STATS, TOPIC_METRICS, TOPIC_TRIAL})


class ProcessLogger(McapLogger):
    """:class:`McapLogger` whose messages are encoded and written by a child process, for real-time loops.

    Encoding a message as JSON costs 5-30 µs of Python, compressing and writing a 256 KiB
    chunk milliseconds, and on a loaded machine a file write can stall for tens of
    milliseconds: inside a 4 kHz control loop (250 µs per tick) each of these is a missed
    tick or a watchdog trip. Here the loop only packs each message's raw numbers
    (:meth:`write_row`: the row's float64 values; :class:`RecordChannel` records: their
    values) with one ``struct`` call into a queue, or hands a :class:`LogBlock` of many
    ticks' entries as one frame (:meth:`write_block`); every ``pipe_flush_s`` or 16 KiB the
    queue goes into a non-blocking pipe to a child process (``python -m
    mdteleop.net.logwriter``), which encodes the JSON with the same encoders as
    :class:`McapLogger` and owns the MCAP writer. Rare records (events, state snapshots,
    metrics) travel pickled and are JSON-encoded there too. A process, not a thread: a
    writer thread would take the interpreter lock from the loop for as long as it encodes.
    The file is opened (exclusively unless ``overwrite``) by this process and handed to the
    child, so "file exists" is reported here, synchronously.

    Bounded, never blocking: the queue holds at most ``max_backlog_bytes`` (default 16
    MiB, :data:`LOG_QUEUE_MIN_BYTES` .. :data:`LOG_QUEUE_MAX_BYTES`) that the pipe has not
    taken yet; a message that does not fit is dropped and counted in :attr:`dropped`
    (messages are written in order; a dropped one leaves a gap in its topic's sequence
    numbers). The end-of-run records (:data:`END_OF_RUN_TOPICS`: loop statistics, metrics,
    the trial's result) may use :data:`LOG_RESERVE_BYTES` beyond the bound, so a writer that
    fell behind during the run still gets them, and :meth:`close` (after the loop) waits for
    the writer to take everything queued. When the writer process ends (killed, crashed, disk error) the logger goes to
    a defined state: :attr:`pipe_error` says why, every later message is dropped and
    counted (what the pipe and the queue held at that moment is lost with it), the loop goes
    on. :meth:`status` reports all of it for the run's result.

    When this process dies, even by SIGKILL, the child reads end-of-file and finishes the
    MCAP file (summary and footer), so a killed station still leaves a complete log (all
    but the last ``pipe_flush_s`` of messages, and of a runtime the entries of its log block not yet handed
    over: at most 16 ticks, ``rt.common.LOG_HANDOFF_TICKS``). The child ignores SIGINT/SIGTERM/SIGHUP (a
    Ctrl-C in the terminal reaches the whole process group) and ends only at end-of-file.
    """

    FRAME = FRAME

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        station: str = "",
        overwrite: bool = False,
        chunk_size: int = 256 * 1024,
        flush_interval_s: float = 1.0,
        metadata: dict[str, str] | None = None,
        pipe_flush_s: float = 0.01,
        max_backlog_bytes: int = LOG_QUEUE_DEFAULT_BYTES,
    ) -> None:
        import pickle
        import subprocess
        import sys

        self.path = Path(path)
        if chunk_size < 1024:
            raise ValueError(f"chunk_size={chunk_size} below 1024 bytes")
        if not LOG_QUEUE_MIN_BYTES <= max_backlog_bytes <= LOG_QUEUE_MAX_BYTES:
            raise ValueError(f"log queue of {max_backlog_bytes} bytes not in {LOG_QUEUE_MIN_BYTES}..{LOG_QUEUE_MAX_BYTES}")
        if not (math.isfinite(pipe_flush_s) and 0.0 <= pipe_flush_s <= 1.0):
            raise ValueError(f"pipe_flush_s={pipe_flush_s} not in 0..1 s")
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise FileExistsError(f"log file {self.path} already exists") from None
        self._pickle = pickle
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "mdteleop.net.logwriter", str(fd)],
                stdin=subprocess.PIPE, pass_fds=(fd,), close_fds=True,
            )
        finally:
            os.close(fd)
        self._pipe = self._proc.stdin.fileno()
        try:
            import fcntl

            fcntl.fcntl(self._pipe, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        except OSError:
            pass
        os.set_blocking(self._pipe, False)
        self._buf = bytearray()
        self._pipe_full = False  # the last write left data behind: wait pipe_flush_s before the next
        self._pipe_flush_ns = int(pipe_flush_s * 1e9)
        self._last_pipe_ns = time.monotonic_ns()
        self._max_backlog = int(max_backlog_bytes)
        self._next_id = 1
        self._row_channels: dict[tuple[int, str | None], int] = {}
        self._record_frames: dict[int, struct.Struct] = {}
        # id(block) -> (block, its number for the writer, block channels the writer knows); the block
        # is held, so its id is not reused while it is here; the number is this logger's own (an id
        # cut to the frame's 32 bits could coincide for two blocks)
        self._blocks: dict[int, tuple[LogBlock, int, int]] = {}
        self.queue_max_bytes = 0  # the largest queue seen [bytes]
        self.pipe_error: str | None = None
        self._init_common(station, flush_interval_s)
        meta = {"station": station, "software": f"mdteleop {__version__}"}
        meta.update(metadata or {})
        self._send(("open", self.path.name, {str(k): str(v) for k, v in meta.items()}, chunk_size, flush_interval_s))
        self._push(force=True)

    # ---- the queue (caller holds the lock)

    def _enqueue(self, frame: bytes, reserve: bool = False) -> bool:
        """Append one frame (its length prefix included); False (counted) when it does not fit or the
        writer ended. ``reserve``: an end-of-run record, which may use :data:`LOG_RESERVE_BYTES` beyond
        the bound (a writer that fell behind still gets the run's statistics and metrics)."""
        bound = self._max_backlog + (LOG_RESERVE_BYTES if reserve else 0)
        if self.pipe_error is not None or len(self._buf) + len(frame) > bound:
            self.dropped += 1
            return False
        self._buf += frame
        if len(self._buf) > self.queue_max_bytes:
            self.queue_max_bytes = len(self._buf)
        return True

    def _send(self, obj: tuple, reserve: bool = False) -> bool:
        data = self._pickle.dumps(obj, protocol=5)
        return self._enqueue(FRAME.pack(len(data) + 1) + bytes((OP_PICKLE,)) + data, reserve)

    def _push(self, force: bool = False) -> None:
        if not self._buf:
            return
        now = time.monotonic_ns()
        if not force and now - self._last_pipe_ns < self._pipe_flush_ns and (self._pipe_full or len(self._buf) < 16384):
            return  # a full pipe is tried again after pipe_flush_s, not at every message
        self._last_pipe_ns = now
        try:
            n = os.write(self._pipe, self._buf)
        except BlockingIOError:
            self._pipe_full = True
            return
        except OSError as e:  # BrokenPipeError: the writer process ended
            self._writer_ended(e)
            return
        self._pipe_full = n < len(self._buf)
        del self._buf[:n]

    def _writer_ended(self, e: BaseException | None) -> None:
        code = self._proc.poll()
        how = f"exit status {code}" if code is not None and code >= 0 else (
            f"killed by signal {-code}" if code is not None else f"{type(e).__name__}: {e}")
        # what the pipe and the queue held then is lost with the writer (the file ends at the
        # writer's last complete chunk); every message from now on is dropped and counted
        self.pipe_error = f"log writer process ended ({how}); later messages dropped"
        self._buf.clear()

    # ---- channels

    def _register(self, topic: str, schema: dict, schema_name: str | None = None) -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        ch = self._next_id
        self._next_id += 1
        self._channels[topic] = ch
        self._seq[topic] = 0
        self._send(("schema", ch, topic, schema, schema_name), True)  # rare and small: never lost to a full queue
        return ch

    def register_record(self, topic: str, schema: dict, fields: tuple[str, ...], fmt: str) -> int:
        with self._lock:
            ch = self._register(topic, schema)
            if ch not in self._record_frames:
                self._record_frames[ch] = struct.Struct(f"<IBHq{len(fields)}d")
                self._send(("record", ch, tuple(fields), fmt), True)
            return ch

    # ---- writing (raw numbers; the writer process encodes)

    def write_row(self, row: np.ndarray, log_time_ns: int | None = None, topic: str | None = None) -> None:
        """Queue a message row (its MSG_LEN float64 values) for its default topic or ``topic``; see
        :meth:`McapLogger.write_row` for what the writer process makes of it."""
        vals = row.tolist() if hasattr(row, "tolist") else list(row)
        t_type = vals[F_TYPE]
        key = (int(t_type) if math.isfinite(t_type) else -1, topic)
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"log file {self.path} is closed")
            ch = self._row_channels.get(key)
            if ch is None:
                cls = MESSAGE_CLASSES.get(key[0])
                if cls is None or len(vals) != MSG_LEN:
                    raise ValueError(f"row has unknown message type {t_type} or not {MSG_LEN} values")
                ch = self._row_channels[key] = self._register(topic or TOPIC_OF_TYPE[key[0]], message_schema(cls))
            if self._enqueue(ROW_FRAME.pack(ROW_FRAME.size - 4, OP_ROW, ch, t, *vals)):
                self.messages += 1
            self._push()

    def write_record(self, channel: RecordChannel, values: tuple, log_time_ns: int | None = None) -> None:
        """Queue one record of ``channel`` (its values as float64)."""
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"log file {self.path} is closed")
            ch = self._channels.get(channel.topic)
            fr = self._record_frames.get(ch)
            if fr is None:
                raise KeyError(f"record topic {channel.topic!r} is not registered with this logger")
            try:
                frame = fr.pack(fr.size - 4, OP_RECORD, ch, t, *values)
            except struct.error:
                raise ValueError(f"{channel.topic}: {len(values)} values for {len(channel.fields)} fields") from None
            if self._enqueue(frame):
                self.messages += 1
            self._push()

    def write_block(self, block: LogBlock) -> None:
        """Queue a :class:`LogBlock`'s entries as one frame (its used slots as they are; the writer
        process decodes and encodes them) and empty the block. A block that does not fit the
        queue is dropped and its entries counted, like a message."""
        fill = block.fill
        n = int(fill[FILL_ENTRIES])
        with self._lock:
            if self._closed:
                raise ValueError(f"log file {self.path} is closed")
            self.dropped += int(fill[FILL_DROPPED])
            if n:
                _, bid, known = self._blocks.get(id(block), (block, len(self._blocks) + 1, 0))
                ok = True
                if known < len(block.channels):  # destinations new since the last hand-off: tell the writer
                    dests = [self._block_dest(c) for c in block.channels[known:]]
                    ok = self._send(("block", bid, known, dests), True)
                    if ok:
                        self._blocks[id(block)] = (block, bid, len(block.channels))
                    else:
                        self.dropped -= 1  # not a message: the block's entries are counted below
                used = int(fill[FILL_USED])
                body = block.buf[:used].tobytes()
                if ok and self._enqueue(BLOCK_FRAME.pack(BLOCK_FRAME.size - 4 + len(body), OP_BLOCK, bid) + body):
                    self.messages += n
                else:
                    self.dropped += n - (1 if ok else 0)  # _enqueue counted one
                self._push()
            fill[:] = 0

    def _block_dest(self, c) -> tuple:
        """A block channel as the writer process knows it: ("row", topic or None) or ("record", channel id)."""
        if c is None or isinstance(c, str):
            return ("row", c)
        ch = self._channels.get(c.topic)
        if ch is None or ch not in self._record_frames:
            raise KeyError(f"record topic {c.topic!r} is not registered with this logger")
        return ("record", ch)

    def write_json(self, topic: str, obj: dict, log_time_ns: int | None = None, publish_time_ns: int | None = None) -> None:
        """Queue a JSON record (pickled; the writer process encodes it)."""
        if not isinstance(obj, dict):
            raise TypeError(f"MCAP JSON record must be a dict, got {type(obj).__name__}")
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"log file {self.path} is closed")
            self._register(topic, DEFAULT_SCHEMAS.get(topic, GENERIC_SCHEMA))
            if self._send(("json", topic, obj, t, t if publish_time_ns is None else int(publish_time_ns)),
                          topic in END_OF_RUN_TOPICS):
                self.messages += 1
            self._push()

    def _add(self, topic: str, ch: int, data: bytes, t: int, pub: int) -> None:
        if self._send(("msg", topic, data, t, pub)):
            self.messages += 1
        self._push()

    def status(self) -> dict:
        """What happened to the messages: queued, dropped (queue full or writer ended), the
        largest queue [bytes] and its bound, and the writer's state (``running``, ``closed`` or
        why it ended)."""
        return {"messages": self.messages, "dropped": self.dropped, "queue_max_bytes": self.queue_max_bytes,
                "queue_bound_bytes": self._max_backlog,
                "writer": self.pipe_error or ("closed" if self._closed else "running")}

    def flush(self) -> None:
        """Hand everything queued to the writer process (never blocks)."""
        with self._lock:
            if not self._closed:
                self._push(force=True)

    def close(self, timeout_s: float = 30.0) -> None:
        """Send the rest, let the writer finish the file and wait for it (at most ``timeout_s``
        in all; a writer that takes no data for that long is killed, its file left unfinished)."""
        import select

        if not self._closed:
            self._write_adopted()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            atexit.unregister(self._atexit)
            end = time.monotonic() + timeout_s
            while self._buf and self.pipe_error is None:
                left = end - time.monotonic()
                if left <= 0 or not select.select([], [self._pipe], [], left)[1]:
                    self.pipe_error = f"log writer process took no data for {timeout_s:g} s"
                    break
                self._push(force=True)
            self._buf.clear()
            try:
                self._proc.stdin.close()
            except OSError:
                pass
            try:
                self._proc.wait(max(0.1, end - time.monotonic()))
            except Exception:
                self._proc.kill()
                self._proc.wait()
                self.pipe_error = self.pipe_error or f"log writer process did not finish within {timeout_s:g} s (killed)"


def open_logger(path: str | os.PathLike[str], *, in_process: bool = False, **kwargs: Any) -> McapLogger:
    """A logger for a real-time process: :class:`ProcessLogger` (default) or :class:`McapLogger`."""
    return McapLogger(path, **kwargs) if in_process else ProcessLogger(path, **kwargs)
