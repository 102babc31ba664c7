"""Child process of :class:`mdteleop.net.mcaplog.ProcessLogger`: encodes and writes the MCAP file.

``python -m mdteleop.net.logwriter FD`` reads length-prefixed frames from stdin (see
``mcaplog.FRAME``: message rows and records as raw float64 values, everything else
pickled), encodes them as JSON with the encoders of :mod:`mdteleop.net.mcaplog`, writes
them with :class:`~mdteleop.net.mcaplog.McapLogger` to the already open file descriptor
``FD``, and finishes the file at end-of-file of its stdin, which is also what happens when
the parent is killed. Termination signals are ignored: only the parent's end decides when
the file is finished. The frames come from the parent process only (a pipe it created),
never from the network.

The writer reads its pipe at most every :data:`READ_INTERVAL_S` (and at once again while a read
fills the chunk, i.e. while it is behind): it runs in few long stretches instead of waking up
for every hand-over of the stations' queues. On a machine whose cores are shared with the
real-time loops every wake-up of another process between two ticks costs the next tick: the
tick's code and data are no longer in the core's caches (measured with the three-process
benchmark, docs/runtime.md "Three processes on two cores").
"""

from __future__ import annotations

import math
import os
import pickle
import signal
import struct
import sys
import time

FRAME_SIZE = 4  # the little-endian u32 length prefix of every frame (mcaplog.FRAME)
# [s] shortest time between two reads of the pipe while the writer keeps up. Bound: the writer
# takes at least one pipe's capacity per interval (a full 1 MiB chunk is read on at once), 20 MB/s
# with the 1 MiB pipe ProcessLogger asks for, 1.3 MB/s with the kernel's 64 KiB default, against
# ~0.4 MB/s (20 kB per interval) that a 4 kHz station logs; between two reads the parent's bounded
# queue (16 MiB by default) holds what the pipe does not, without blocking. The end of the file
# comes at most this much after the parent's end.
READ_INTERVAL_S = 0.05


def _frames(fd: int, chunk: int = 1 << 20, interval_s: float = READ_INTERVAL_S):
    """The frames' bodies in the order written, read from ``fd`` in chunks of up to ``chunk``
    bytes (whatever the pipe holds: one read per batch of the parent's queue, not two per
    frame), at most one read every ``interval_s`` [s] unless the last one filled the chunk;
    ends at end-of-file (a frame cut short by the parent's end is dropped)."""
    buf = bytearray()
    size = FRAME_SIZE
    interval_ns = int(interval_s * 1e9)
    next_ns = 0
    while True:
        wait_ns = next_ns - time.monotonic_ns()
        if wait_ns > 0:
            time.sleep(wait_ns * 1e-9)
        next_ns = time.monotonic_ns() + interval_ns
        data = os.read(fd, chunk)
        if not data:
            return
        if len(data) == chunk:
            next_ns = 0  # behind: the pipe held more than one chunk, read on at once
        buf += data
        off, n = 0, len(buf)
        while off + size <= n:
            length = int.from_bytes(buf[off : off + size], "little")
            end = off + size + length
            if end > n:
                break
            yield bytes(buf[off + size : end])
            off = end
        del buf[:off]


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if s is not None:
            signal.signal(s, signal.SIG_IGN)
    try:
        os.nice(5)
    except OSError:
        pass
    import numpy as np

    from mdteleop.net import mcaplog as L

    fd = int(args[0])
    logger = None
    topics: dict[int, str] = {}  # channel id of the parent -> topic
    records: dict[int, tuple] = {}  # channel id -> (encoder, values struct)
    row_values = struct.Struct(f"<{L.MSG_LEN}d")
    row_head = struct.Struct("<Hq")
    block_head = struct.Struct("<3xI")
    blocks: dict[int, list] = {}  # block number -> its channels: ("row", topic or None) or ("record", channel id)
    row_dest: dict[tuple, tuple] = {}  # (topic or None, message type) -> (topic, encoder), registered

    def row_destination(topic: str | None, typ: float) -> tuple:
        cls = L.MESSAGE_CLASSES.get(int(typ)) if math.isfinite(typ) else None
        if cls is None:  # the kernels log rows of known types only; anything else is left out
            return None, None
        tp = topic or L.TOPIC_OF_TYPE[int(typ)]
        logger.register_topic(tp, L.message_schema(cls))
        return tp, L._ROW_ENCODERS[int(typ)]

    try:
        for body in _frames(sys.stdin.fileno()):
            op = body[0]
            if op == L.OP_BLOCK and logger is not None:
                dests = blocks.get(block_head.unpack_from(body, 1)[0], ())
                payload = np.frombuffer(body, dtype=np.float64, offset=1 + block_head.size)
                write = logger.write_encoded
                for ch, t, vals in L._block_items(payload):
                    if ch >= len(dests):
                        continue  # cannot happen: the parent sends a block only after its channels
                    kind, x = dests[ch]
                    if kind == "row":
                        key = (x, vals[L.F_TYPE])
                        d = row_dest.get(key)
                        if d is None:
                            d = row_dest[key] = row_destination(x, vals[L.F_TYPE])
                        if d[1] is not None:
                            data, pub = d[1](vals)
                            write(d[0], data, t, pub if pub is not None else t)
                        continue
                    try:
                        data = records[x][0](vals)
                    except ValueError:  # a record of the wrong length (a robot's ranges): left out, not fatal
                        continue
                    write(topics[x], data, t)
                continue
            if op == L.OP_ROW and logger is not None:
                ch, t = row_head.unpack_from(body, 1)
                vals = row_values.unpack_from(body, 1 + row_head.size)
                enc = L._ROW_ENCODERS.get(int(vals[L.F_TYPE]))
                if enc is not None:
                    data, pub = enc(vals)
                    logger.write_encoded(topics[ch], data, t, pub if pub is not None else t)
                continue
            if op == L.OP_RECORD and logger is not None:
                ch, t = row_head.unpack_from(body, 1)
                enc, values = records[ch]
                logger.write_encoded(topics[ch], enc(values.unpack_from(body, 1 + row_head.size)), t)
                continue
            if op != L.OP_PICKLE:
                continue
            msg = pickle.loads(body[1:])
            kind = msg[0]
            if kind == "open":
                _, name, meta, chunk_size, flush_s = msg
                station = meta.pop("station", "")
                logger = L.McapLogger(name, station=station, metadata=meta, chunk_size=chunk_size,
                                      flush_interval_s=flush_s, fileobj=os.fdopen(fd, "wb"))
            elif logger is None:
                continue
            elif kind == "schema":
                _, ch, topic, schema, schema_name = msg
                topics[ch] = topic
                logger.register_topic(topic, schema, schema_name)
            elif kind == "record":
                _, ch, fields, fmt = msg
                records[ch] = (L.record_encoder(fields, fmt), struct.Struct(f"<{len(fields)}d"))
            elif kind == "block":
                _, bid, start, dests = msg
                known = blocks.setdefault(bid, [])
                del known[start:]
                known.extend(dests)
            elif kind == "json":
                _, topic, obj, t, pub = msg
                logger.write_json(topic, obj, t, pub)
            elif kind == "msg":
                _, topic, data, t, pub = msg
                logger.write_encoded(topic, data, t, pub)
    finally:
        if logger is not None:
            logger.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
