"""The OP <-> console feed: never blocks the loop, latest wins, what the console sends is checked."""

import math
import socket

import numpy as np
import pytest

from mdteleop.console import feed as F
from mdteleop.core import messages as M
from mdteleop.stations import op as OPS

IDX = {n: i for i, n in enumerate(OPS.OP_STATE.names)}


class _Link:
    class state:
        value = "established"


class _Rt:
    phase = 2
    link = _Link
    _arm_pending = False
    t0_s = 0.0
    loop_driver = None


def _state(**kw):
    st = np.zeros(1, dtype=OPS.OP_STATE)
    st[0]["tele_seq"] = 5
    for k, v in kw.items():
        st[0][k] = v
    return st[0].item()


def _drain(sock):
    out = []
    sock.setblocking(False)
    while True:
        try:
            out.append(sock.recv(1 << 16))
        except BlockingIOError:
            return out


def test_state_messages_decimated_peaks_kept_and_new_video_sent_at_once():
    a, b = F.socket_pair()
    feed = F.OpConsoleFeed(a, publish_every=4)
    rows = np.zeros((0, M.MSG_LEN))
    for k in range(1, 8):  # ticks 1..7: only tick 4 publishes; tick 2 has the force peak
        f = (0.0, 0.0, 3.0 if k == 2 else 1.0)
        feed.publish_runtime(_Rt, k, k * 1e-3, k * 1e-3, (0, 0, 0.1), (0, 0, 0), f, _state(video_seq=-1.0), rows, [])
    msgs = [F.decode_state(m) for m in _drain(b)]
    assert len(msgs) == 1 and msgs[0]["ticks"] == 0  # tick 4 only
    assert msgs[0]["f_peak_n"] == pytest.approx(3.0) and msgs[0]["f_z"] == 1.0  # the peak between messages is kept
    vrow = M.VideoFrame(9, 0.01, 0.009, (0.0, 0.0, 0.05), True, 0.002, 1.0, 3, t_capture_wall_s=1234.5).to_row()
    feed.publish_runtime(_Rt, 9, 9e-3, 9e-3, (0, 0, 0.1), (0, 0, 0), (0, 0, 1.0),
                         _state(video_seq=9.0, video_contact=1, video_z=0.05), vrow[None, :], [])
    (m,) = [F.decode_state(x) for x in _drain(b)]  # tick 9 is not a publishing tick: sent for the new frame
    assert m["video_seq"] == 9.0 and m["flags"] & F.SF_VIDEO_CONTACT
    assert m["video_t_capture_wall"] == 1234.5 and m["video_t_recv_wall"] > 1e9


def test_a_full_console_never_blocks_the_loop_and_drops_are_counted():
    a, b = F.socket_pair()
    feed = F.OpConsoleFeed(a, publish_every=1)
    big = bytes(200_000)
    for k in range(400):  # nobody reads b
        feed.publish_runtime(_Rt, k, 0.0, 0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0), _state(), np.zeros((0, M.MSG_LEN)),
                             [(k, big)] if k % 10 == 0 else [])
    c = feed.counters
    assert c.dropped > 0 and c.frames_skipped > 0 and not feed.closed
    # the console end reassembles only whole frames
    asm = F.ImageAssembler()
    frames = [x for x in (asm.add(m) for m in _drain(b) if m[:1] == F.T_IMAGE) if x is not None]
    assert all(len(fr[2]) == len(big) for fr in frames)


def test_console_gone_closes_the_feed_without_raising():
    a, b = F.socket_pair()
    feed = F.OpConsoleFeed(a)
    b.close()
    feed.poll()
    feed.publish_runtime(_Rt, 4, 0.0, 0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0), _state(), np.zeros((0, M.MSG_LEN)), [])
    assert feed.closed and not feed.pointer.connected


def test_inputs_parsed_checked_and_silence_disconnects():
    t = [0.0]
    a, b = F.socket_pair()
    feed = F.OpConsoleFeed(a, silence_s=0.5, clock=lambda: t[0])
    b.send(F.pointer_message(1, (0, 0, 0.05), (0, 0, 0), dragging=True, keys=False))  # before control: ignored
    b.send(F.control_message(True))
    b.send(F.pointer_message(2, (0.01, 0.0, 0.05), (0, 0, 0), dragging=True, keys=False))
    b.send(F.POINTER.pack(F.T_POINTER, F.VERSION, 1, 3, math.inf, 0, 0, 0, 0, 0))  # non-finite target
    b.send(b"Zgarbage")
    b.send(F.arm_message(1))
    b.send(F.arm_message(1))  # the same request again: one re-arm
    feed.poll()
    p = feed.pointer
    assert p.connected and p.dragging and p.target_m == (0.01, 0.0, 0.05)
    assert feed.counters.inputs_refused == 2
    assert feed.take_arm() and not feed.take_arm()
    t[0] = 0.6  # nothing heard for longer than silence_s
    feed.poll()
    assert not feed.pointer.connected


def test_socket_pair_is_seqpacket_and_nonblocking_on_the_op_side():
    a, b = F.socket_pair()
    assert a.type == socket.SOCK_SEQPACKET and a.gettimeout() == 0.0
