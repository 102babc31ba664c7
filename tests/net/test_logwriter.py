"""The log writer of the real-time processes (``ProcessLogger`` + ``mdteleop.net.logwriter``):
raw rows and records leave the loop, all arrive in order; a full queue drops and counts; a
stopped or killed writer leaves the logger in a defined state that the run's result reports."""

from __future__ import annotations

import math
import os
import signal
import threading
import time

import numpy as np
import pytest

from mdteleop.core.messages import MSG_LEN, Command, Telemetry
from mdteleop.net import mcaplog as M


def _rows(n: int) -> list[np.ndarray]:
    return [Command(i, i * 1e-3, (0.0, 0.01 * math.sin(i), 0.1 - i * 1e-6), (0.0, 0.0, -0.01), (0.0, 0.0, 0.5)).to_row()
            for i in range(1, n + 1)]


def test_rows_and_records_all_arrive_in_order_and_equal_to_the_in_process_encoding(tmp_path):
    rows = _rows(20000)
    fields = ("t_s", "x_m", "f_n")
    for cls, name in ((M.McapLogger, "a.mcap"), (M.ProcessLogger, "b.mcap")):
        with cls(tmp_path / name, station="op") as log:
            rec = M.RecordChannel(log, "/op/trace", fields, title="mdteleop.T")
            for i, r in enumerate(rows):
                log.write_row(r, log_time_ns=1_000 + i)
                if i % 4 == 0:
                    rec.write((i * 1e-3, math.nan if i == 8 else 0.1 * i, -i), log_time_ns=1_000 + i)
            if cls is M.ProcessLogger:
                assert log.status()["writer"] == "running" and log.dropped == 0
        if cls is M.ProcessLogger:
            assert log.status() == {"messages": 25000, "dropped": 0, "queue_max_bytes": log.queue_max_bytes,
                                    "queue_bound_bytes": M.LOG_QUEUE_DEFAULT_BYTES, "writer": "closed"}
    a, b = (M.read_mcap(tmp_path / n) for n in ("a.mcap", "b.mcap"))
    assert a["/op/command"] == b["/op/command"] and a["/op/trace"] == b["/op/trace"]  # same JSON, same times
    back = M.read_rows(tmp_path / "b.mcap", "/op/command")
    assert back.shape == (20000, MSG_LEN) and np.array_equal(back, np.array(rows))  # all of them, in order, bit-exact
    seqs = [m.sequence for m in M.iter_mcap(tmp_path / "b.mcap", ["/op/command"])]
    assert seqs == list(range(1, 20001))
    trace = b["/op/trace"]
    assert len(trace) == 5000 and trace[2]["x_m"] is None and trace[3]["f_n"] == -12


def test_full_queue_drops_counts_and_keeps_the_order_of_what_it_keeps(tmp_path):
    log = M.ProcessLogger(tmp_path / "q.mcap", station="top", max_backlog_bytes=M.LOG_QUEUE_MIN_BYTES)
    os.kill(log._proc.pid, signal.SIGSTOP)  # a writer that does not keep up (the disk stalls)
    try:
        rows = _rows(60000)  # ~8 MiB of frames: more than the pipe and the 1 MiB queue hold
        t0 = time.perf_counter()
        for r in rows:
            log.write_row(r)
        per_row_us = (time.perf_counter() - t0) / len(rows) * 1e6
        assert log.dropped > 0 and log.messages + log.dropped == 60000
        assert log.queue_max_bytes <= M.LOG_QUEUE_MIN_BYTES
        assert per_row_us < 200.0  # never waited for the writer (a blocked write would take seconds)
    finally:
        os.kill(log._proc.pid, signal.SIGCONT)
    log.close()
    assert M.is_complete(tmp_path / "q.mcap") and log.status()["writer"] == "closed"
    back = M.read_rows(tmp_path / "q.mcap", "/op/command")
    assert len(back) == log.messages  # every message not dropped arrived
    seq = back[:, 1]
    assert np.all(np.diff(seq) > 0) and seq[0] == 1  # in order; the dropped ones are a gap at the end of a burst


def test_the_end_of_run_records_survive_a_full_queue(tmp_path):
    log = M.ProcessLogger(tmp_path / "e.mcap", station="top", max_backlog_bytes=M.LOG_QUEUE_MIN_BYTES)
    os.kill(log._proc.pid, signal.SIGSTOP)  # the writer starved during the run: the queue fills up
    try:
        for r in _rows(60000):
            log.write_row(r)
        assert log.dropped > 0
        dropped = log.dropped
        log.write_event("late", "an event when the queue is full")  # dropped, like any message
        log.write_stats({"ticks": 123, "missed": 4})
        log.write_metrics({"rt_ticks": 123})
        assert log.dropped == dropped + 1  # the statistics and the metrics used the reserve
    finally:
        os.kill(log._proc.pid, signal.SIGCONT)
    log.close()
    back = M.read_mcap(tmp_path / "e.mcap", [M.TOPIC_RT_STATS, M.TOPIC_METRICS, M.TOPIC_EVENTS])
    assert back[M.TOPIC_RT_STATS][-1]["ticks"] == 123 and back[M.TOPIC_METRICS][-1]["rt_ticks"] == 123
    assert M.TOPIC_EVENTS not in back


def test_killed_writer_ends_in_a_defined_state(tmp_path):
    log = M.ProcessLogger(tmp_path / "k.mcap", station="op")
    for r in _rows(100):
        log.write_row(r)
    log.flush()
    os.kill(log._proc.pid, signal.SIGKILL)
    log._proc.wait(10)
    t0 = time.perf_counter()
    tele = Telemetry(1, 0.0, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0), 1, 0.0, 0.0, 0).to_row()
    for _ in range(2000):  # the loop goes on: nothing raises, nothing blocks
        log.write_row(tele)
        log.flush()
    assert time.perf_counter() - t0 < 5.0
    st = log.status()
    assert "log writer process ended (killed by signal 9)" in st["writer"]
    assert st["dropped"] >= 1999  # every message after the failure is counted
    log.close(timeout_s=2.0)  # returns at once
    assert log.closed and "killed by signal 9" in log.status()["writer"]
    with pytest.raises(ValueError, match="closed"):
        log.write_row(tele)


def test_queue_bound_is_checked():
    with pytest.raises(ValueError, match="log queue of 1024 bytes not in"):
        M.ProcessLogger("unused.mcap", max_backlog_bytes=1024)
    assert not os.path.exists("unused.mcap")


@pytest.mark.parametrize("bad", [math.nan, math.inf, 99.0])
def test_a_row_of_unknown_type_is_refused_in_one_line(tmp_path, bad):
    with M.ProcessLogger(tmp_path / "u.mcap") as log:
        row = np.zeros(MSG_LEN)
        row[0] = bad
        with pytest.raises(ValueError, match="unknown message type"):
            log.write_row(row)



def _fill_block(block, rows, k0, rec_ch, topic_ch):
    """What a compiled tick does (``rt.common.log_entry`` / ``log_row``): rows ``k0``.. on their
    default topic, every third on another topic, every fourth index a record."""
    from mdteleop.rt.common import log_entry, log_row

    for i in range(k0, k0 + len(rows)):
        r = rows[i - k0]
        log_row(block.buf, block.ibuf, block.fill, 0, 1_000 + i, r)
        if i % 3 == 0:
            log_row(block.buf, block.ibuf, block.fill, topic_ch, 1_000 + i, r)
        if i % 4 == 0:
            j = log_entry(block.buf, block.ibuf, block.fill, rec_ch, 1_000 + i, 3)
            block.buf[j:j + 3] = (i * 1e-3, math.nan if i == 8 else 0.1 * i, -i)


def test_a_log_block_writes_the_same_file_content_as_one_call_per_message(tmp_path):
    rows = _rows(3000)
    fields = ("t_s", "x_m", "f_n")
    with M.McapLogger(tmp_path / "ref.mcap", station="op") as log:  # one call per message
        rec = M.RecordChannel(log, "/op/trace", fields, title="mdteleop.T")
        for i, r in enumerate(rows):
            log.write_row(r, 1_000 + i)
            if i % 3 == 0:
                log.write_row(r, 1_000 + i, "/top/command_in")
            if i % 4 == 0:
                rec.write((i * 1e-3, math.nan if i == 8 else 0.1 * i, -i), 1_000 + i)
    for cls, name in ((M.McapLogger, "a.mcap"), (M.ProcessLogger, "b.mcap")):
        with cls(tmp_path / name, station="op") as log:
            block = M.LogBlock(4096)
            rec = M.RecordChannel(log, "/op/trace", fields, title="mdteleop.T")
            rec_ch, topic_ch = block.record(rec), block.row_topic("/top/command_in")
            assert (rec_ch, topic_ch) == (block.record(rec), block.row_topic("/top/command_in"))  # one id each
            for k in range(0, 3000, 60):  # per hand-off 60 + 20 rows and 15 records: 3,385 of 4,096 slots
                _fill_block(block, rows[k:k + 60], k, rec_ch, topic_ch)
                M.write_block(log, block)
                assert block.entries == 0
            assert log.dropped == 0 and log.messages == 3000 + 1000 + 750
    ref, a, b = (M.read_mcap(tmp_path / n) for n in ("ref.mcap", "a.mcap", "b.mcap"))
    assert set(ref) == {"/op/command", "/top/command_in", "/op/trace"}
    for topic in ref:  # the same JSON at the same log times, in the same order
        assert ref[topic] == a[topic] == b[topic], topic
    assert [m.sequence for m in M.iter_mcap(tmp_path / "b.mcap", ["/top/command_in"])] == list(range(1, 1001))


def test_a_full_log_block_drops_and_counts_and_a_closed_log_writes_what_an_adopted_block_holds(tmp_path):
    from mdteleop.rt.common import log_row

    rows = _rows(100)
    log = M.ProcessLogger(tmp_path / "f.mcap", station="top")
    block = M.LogBlock(M.LOG_BLOCK_MIN_SLOTS)  # 256 slots: 13 rows of 3 + 16 slots
    log.adopt_block(block)
    for r in rows:
        log_row(block.buf, block.ibuf, block.fill, 0, 5, r)
    assert block.entries == 13 and block.fill[M.FILL_DROPPED] == 87  # the tick went on, nothing waited
    log.close()  # the block was never handed over: close() writes it
    assert log.status()["dropped"] == 87 and log.messages == 13
    back = M.read_rows(tmp_path / "f.mcap", "/op/command")
    np.testing.assert_array_equal(back, np.array(rows[:13]))
    with pytest.raises(ValueError, match="log block of 100 slots not in 256"):
        M.LogBlock(100)


def test_a_log_block_reaches_a_wrapping_log_entry_by_entry(tmp_path):
    """A wrapper that passes unknown attributes to its log (``net.foxglove.TeeLog``: log + live view)
    gets each entry through its own write_row / write_record, not the block handed to the log alone."""

    class Tee:
        def __init__(self, log):
            self.log, self.seen = log, []

        def __getattr__(self, name):
            return getattr(self.log, name)

        def write_row(self, row, log_time_ns=None, topic=None):
            self.seen.append(("row", topic, log_time_ns))
            self.log.write_row(row, log_time_ns, topic)

        def write_record(self, channel, values, log_time_ns=None):
            self.seen.append(("record", channel.topic, log_time_ns))
            self.log.write_record(channel, values, log_time_ns)

    with M.McapLogger(tmp_path / "t.mcap", station="op") as log:
        tee = Tee(log)
        block = M.LogBlock(4096)
        rec = M.RecordChannel(tee, "/op/trace", ("t_s", "x_m", "f_n"), title="mdteleop.T")
        _fill_block(block, _rows(8), 0, block.record(rec), block.row_topic("/top/command_in"))
        M.write_block(tee, block)
    assert tee.seen[:4] == [("row", None, 1000), ("row", "/top/command_in", 1000), ("record", "/op/trace", 1000),
                            ("row", None, 1001)]
    assert len(tee.seen) == 8 + 3 + 2 and block.entries == 0
    assert len(M.read_mcap(tmp_path / "t.mcap")["/op/trace"]) == 2


def _frame(body: bytes) -> bytes:
    return len(body).to_bytes(4, "little") + body


def test_writer_reads_its_pipe_in_batches_and_at_once_while_behind(monkeypatch):
    """The writer reads at most every READ_INTERVAL_S while it keeps up (few wake-ups between the
    stations' ticks), back to back while a read fills its chunk; every frame arrives, in order."""
    from mdteleop.net import logwriter as W

    reads = []
    real_read = os.read

    def counted(fd, n):
        reads.append(time.monotonic())
        return real_read(fd, n)

    monkeypatch.setattr(W.os, "read", counted)
    r, w = os.pipe()
    try:
        def trickle():  # a station handing over a frame every 2 ms for 0.3 s
            for i in range(150):
                os.write(w, _frame(b"t%03d" % i))
                time.sleep(0.002)
            os.close(w)

        th = threading.Thread(target=trickle)
        th.start()
        got = list(W._frames(r, chunk=1 << 16, interval_s=0.05))
        th.join()
        assert got == [b"t%03d" % i for i in range(150)]
        gaps = np.diff(reads)
        assert len(reads) <= 12  # ~0.3 s / 50 ms + the end-of-file read, not one read per hand-over (150)
        assert gaps.min() >= 0.045  # never two reads closer than the interval while keeping up
    finally:
        os.close(r)

    reads.clear()
    r, w = os.pipe()
    try:
        bodies = [bytes([i % 256]) * 1000 for i in range(60)]  # 60 kB queued at once: behind, chunk of 4 kB
        data = b"".join(_frame(b) for b in bodies)
        writer = threading.Thread(target=lambda: (os.write(w, data), os.close(w)))
        writer.start()
        t0 = time.monotonic()
        got = list(W._frames(r, chunk=4096, interval_s=0.05))
        writer.join()
        assert got == bodies
        assert len(reads) >= 15 and time.monotonic() - t0 < 0.5  # full chunks: read on at once, not every 50 ms
    finally:
        os.close(r)
