from __future__ import annotations

import os
import stat
import struct

import numpy as np
import pytest

from mdteleop.core.messages import (
    MSG_LEN,
    Command,
    PlaneUpdate,
    StiffnessUpdate,
    Telemetry,
    VideoFrame,
    decode_row,
)
from mdteleop.net import protocol as P

KEY = bytes(range(32))


def sample_rows() -> np.ndarray:
    return np.stack(
        [
            Command(7, 12.345, (0.1, -0.2, 0.3), (0.01, 0.0, -0.02), (0.0, 0.0, 1.5), arm=True).to_row(),
            Telemetry(8, 12.5, (0.1, -0.2, 0.29), (0.0, 0.0, 2.0), 7, 12.345, 0.0007, 1).to_row(),
            StiffnessUpdate(3, 13.0, 41, 2500.0, 0.05, True, 11.9).to_row(),
            PlaneUpdate(4, 13.1, (0.0, 0.0, 1.0), 0.02, 0.0004).to_row(),
            VideoFrame(5, 13.2, 13.15, (0.1, -0.2, 0.29), True, 0.003, 2.0, 395).to_row(),
        ]
    )


def pair(**kw) -> tuple[P.Sealer, P.Opener]:
    return P.Sealer(KEY, "op", **kw), P.Opener(KEY, "top")


BODIES = [
    P.Handshake(1000.0, bytes(range(16)), P.pack_session({"op": {"method": "mdt", "limit_m": 0.03}})),
    P.Handshake(4000.0, bytes(range(16))),  # no session proposed
    P.HandshakeAck(4000.0, b"\x01" * 16, b"\x02" * 16, b"\x05" * 32, b'{"f_max_n": 40}', software="other 9"),
    P.PathChallenge(b"\x06" * 16),
    P.PathResponse(b"\x07" * 16),
    P.Reject(b"\x03" * 16, P.REASON_METHOD, "method mismatch: peer mmt, local mdt"),
    P.Confirm(b"\x04" * 16),
    P.Heartbeat(1.25, 0.5, 0.001),
    P.Arm(42, 9.5),
    P.Bye(P.REASON_SHUTDOWN, "operator quit"),
    P.VideoChunk(17, 1, 3, 3000, b"x" * 1000),
]


@pytest.mark.parametrize("body", BODIES, ids=lambda b: type(b).__name__)
def test_round_trip_every_non_data_kind(body):
    s, o = pair()
    dgram = s.seal_body(body)
    assert len(dgram) <= P.MAX_DATAGRAM
    pkt = o.open(dgram)
    assert pkt.kind == body.KIND
    assert pkt.body == body
    assert pkt.session_id == s.session_id
    assert pkt.role == P.ROLE_OP


def test_round_trip_data_every_message_type_bit_exact():
    s, o = pair()
    rows = sample_rows()
    rows[0, 15] = -0.0  # sign of a trailing zero must survive
    rows[1, 14] = 5e-324  # smallest subnormal
    (dgram,) = s.seal_rows(rows)
    pkt = o.open(dgram)
    assert pkt.kind == P.DATA
    assert pkt.body.rows.shape == (5, MSG_LEN)
    assert np.array_equal(pkt.body.rows.view(np.uint64), rows.view(np.uint64))
    for a, b in zip(pkt.body.rows, sample_rows()):
        assert decode_row(a) == decode_row(b)


def test_flag_repeat_round_trip_and_unknown_flags_refused():
    s, o = pair()
    (d,) = s.seal_rows(sample_rows()[:1], flags=P.FLAG_REPEAT)
    assert o.open(d).flags == P.FLAG_REPEAT
    with pytest.raises(ValueError, match="flag"):
        s.seal(P.DATA, P.encode_rows(sample_rows()[:1]), flags=0x80)


def test_trailing_zero_fields_are_not_sent():
    row = np.zeros(MSG_LEN)
    row[0], row[1], row[2] = 1, 3, 0.5
    payload = P.encode_rows(row)
    assert len(payload) == 1 + 2 + 2 * 8  # only seq and t_send
    assert np.array_equal(P.decode_rows(payload)[0], row)
    # a kept field whose high-order bytes are zero (a subnormal) is sent whole; -0.0 is kept
    for j, v in ((9, 1e-310), (9, 5e-324), (12, -0.0), (15, 2.0)):
        r = row.copy()
        r[j] = v
        payload = P.encode_rows(r)
        assert len(payload) == 1 + 2 + j * 8, (j, v)
        assert np.array_equal(P.decode_rows(payload)[0].view(np.uint64), r.view(np.uint64))


def test_split_rows_respects_limits_and_keeps_order():
    rng = np.random.default_rng(1)
    rows = np.tile(sample_rows(), (20, 1))
    rows[:, 3:] += rng.normal(size=(100, MSG_LEN - 3))  # no trailing zeros: full-size rows
    rows[:, 1] = np.arange(100)
    s, o = pair()
    dgrams = s.seal_rows(rows)
    assert len(dgrams) >= 100 // P.MAX_ROWS + 1
    assert all(len(d) <= P.MAX_DATAGRAM for d in dgrams)
    back = np.concatenate([o.open(d).body.rows for d in dgrams])
    assert np.array_equal(back, rows)


@pytest.mark.parametrize("bad,match", [(np.nan, "non-finite"), (np.inf, "non-finite"), (-np.inf, "non-finite")])
def test_encoder_refuses_non_finite(bad, match):
    rows = sample_rows()
    rows[2, 4] = bad
    with pytest.raises(ValueError, match=match) as e:
        P.encode_rows(rows)
    assert "row 2 field 4" in str(e.value)


def test_encoder_refuses_bad_rows():
    r = sample_rows()[0]
    with pytest.raises(ValueError, match="unknown message type"):
        P.encode_rows(np.r_[99.0, r[1:]])
    with pytest.raises(ValueError, match="sequence number"):
        P.encode_rows(np.r_[r[:1], -1.0, r[2:]])
    with pytest.raises(ValueError, match="sequence number"):
        P.encode_rows(np.r_[r[:1], 1.5, r[2:]])
    with pytest.raises(ValueError, match="rows per datagram"):
        P.encode_rows(np.tile(r, (P.MAX_ROWS + 1, 1)))
    with pytest.raises(ValueError, match="shape"):
        P.encode_rows(np.zeros((2, 5)))


def _raw_data_payload(vals: list[float], msg_type: int = 1) -> bytes:
    return struct.pack("<BBB", 1, msg_type, len(vals)) + struct.pack(f"<{len(vals)}d", *vals)


@pytest.mark.parametrize(
    "payload,match",
    [
        (_raw_data_payload([1.0, 0.5, float("nan")]), "non-finite"),
        (_raw_data_payload([1.0, float("inf")]), "non-finite"),
        (_raw_data_payload([1.0, 0.5], msg_type=0), "unknown message type"),
        (_raw_data_payload([1.0, 0.5], msg_type=6), "unknown message type"),
        (_raw_data_payload([-2.0, 0.5]), "sequence number"),
        (_raw_data_payload([1.0]), "field count"),
        (_raw_data_payload([1.0, 0.5]) + b"\x00", "trailing"),
        (_raw_data_payload([1.0, 0.5])[:-1], "truncated"),
        (b"\x00", "row count"),
        (b"", "empty"),
    ],
)
def test_verified_but_malformed_data_is_refused_without_state_change(payload, match):
    s, o = pair()
    o.open(s.seal_rows(sample_rows()[:1])[0])
    before = o.window_state()
    with pytest.raises(P.DecodeError, match=match) as e:
        o.open(s.seal(P.DATA, payload))
    assert e.value.reason == "malformed"
    assert o.window_state() == before


def test_every_bit_flip_is_refused_and_leaves_state_unchanged():
    s, o = pair()
    o.open(s.seal_rows(sample_rows()[:2])[0])
    good = s.seal_rows(sample_rows()[2:3])[0]
    before = o.window_state()
    for i in range(len(good)):
        for bit in range(8):
            bad = bytearray(good)
            bad[i] ^= 1 << bit
            with pytest.raises(P.DecodeError):
                o.open(bytes(bad))
    assert o.window_state() == before
    assert o.open(good).counter == s.counter - 1  # the untouched datagram is still accepted


def test_every_truncation_and_extension_is_refused():
    s, o = pair()
    good = s.seal_body(P.Heartbeat(1.0))
    for n in range(len(good)):
        with pytest.raises(P.DecodeError):
            o.open(good[:n])
    with pytest.raises(P.DecodeError):
        o.open(good + b"\x00")
    assert o.window_state() == {}
    o.open(good)


def test_replay_and_window():
    s, o = pair(counter_start=1000)
    dgrams = [s.seal_body(P.Heartbeat(float(i))) for i in range(1100)]
    o.open(dgrams[5])
    with pytest.raises(P.DecodeError, match="already received") as e:
        o.open(dgrams[5])
    assert e.value.reason == "replay"
    o.open(dgrams[3])  # older but inside the window and new: accepted (reordering)
    with pytest.raises(P.DecodeError) as e:
        o.open(dgrams[3])
    assert e.value.reason == "replay"
    o.open(dgrams[1050])
    with pytest.raises(P.DecodeError, match="outside the replay window") as e:
        o.open(dgrams[4])  # 1046 behind the newest: too old although never seen
    assert e.value.reason == "replay"
    with pytest.raises(P.DecodeError, match="1024 behind the newest") as e:
        o.open(dgrams[1050 - P.REPLAY_WINDOW])  # exactly one window behind: the first refused
    assert e.value.reason == "replay"
    o.open(dgrams[1050 - P.REPLAY_WINDOW + 1])  # the oldest still tracked counter


@pytest.mark.parametrize("size", [64, 100, P.REPLAY_WINDOW])
def test_replay_window_edge_is_exactly_size_behind(size):
    """A counter ``size`` behind the newest is refused, ``size - 1`` behind still accepted once,
    whatever was accepted before; accepted counters stay refused as replays across the edge."""
    w = P.ReplayWindow(size)
    w.commit(1000)
    assert w.check(1000 - size) is not None and "outside the replay window" in w.check(1000 - size)
    assert w.check(1000 - size - 1) is not None
    assert w.check(1000 - size + 1) is None
    w.commit(1000 - size + 1)
    assert "already received" in w.check(1000 - size + 1)
    w.commit(1001)  # the window slides by one: the counter just committed falls out of it
    assert "outside the replay window" in w.check(1000 - size + 1)
    assert w.check(1001 - size + 1) is None and "already received" in w.check(1000)


def test_forged_high_counter_does_not_advance_the_window():
    s, o = pair(counter_start=10)
    o.open(s.seal_body(P.Heartbeat(0.0)))
    forger = P.Sealer(KEY, "op", session_id=s.session_id, counter_start=10**12)
    forged = bytearray(forger.seal_body(P.Heartbeat(0.0)))
    forged[-1] ^= 0x55  # break the tag
    before = o.window_state()
    with pytest.raises(P.DecodeError) as e:
        o.open(bytes(forged))
    assert e.value.reason == "bad_tag"
    assert o.window_state() == before
    o.open(s.seal_body(P.Heartbeat(1.0)))  # counter 11 is still acceptable


def test_wrong_key_role_version_size():
    s, o = pair()
    other = P.Sealer(bytes(32), "op")
    with pytest.raises(P.DecodeError) as e:
        o.open(other.seal_body(P.Heartbeat(0.0)))
    assert e.value.reason == "bad_tag"
    same_role = P.Sealer(KEY, "top")  # a TOP datagram reflected back to the TOP
    with pytest.raises(P.DecodeError, match="role") as e:
        o.open(same_role.seal_body(P.Heartbeat(0.0)))
    assert e.value.reason == "malformed"
    d = bytearray(s.seal_body(P.Heartbeat(0.0)))
    d[5] = P.ROLE_TOP  # relabelled role: header is authenticated and the key differs
    with pytest.raises(P.DecodeError):
        P.Opener(KEY, "op").open(bytes(d))
    d = bytearray(s.seal_body(P.Heartbeat(0.0)))
    d[2] = 1  # the previous protocol version
    with pytest.raises(P.DecodeError, match="version 1 is not supported \\(this build speaks 2\\)") as e:
        o.open(bytes(d))
    assert e.value.reason == "version"
    with pytest.raises(P.DecodeError) as e:
        o.open(b"\x00" * (P.MAX_DATAGRAM + 1))
    assert e.value.reason == "too_big"
    with pytest.raises(ValueError, match="exceeds"):
        s.seal(P.VIDEO, b"\x00" * (P.MAX_PAYLOAD + 1))


def test_decode_error_is_value_error_and_only_exception():
    assert issubclass(P.DecodeError, ValueError)
    o = P.Opener(KEY, "top")
    for junk in (b"", b"MD", b"MD\x01" + b"\x00" * 60, os.urandom(200), "text", None, 5):
        with pytest.raises(P.DecodeError):
            o.open(junk)  # type: ignore[arg-type]


def test_nonces_unique_across_restarted_sealers():
    first = P.Sealer(KEY, "op")
    a = [first.seal_body(P.Heartbeat(0.0)) for _ in range(2000)]
    second = P.Sealer(KEY, "op")  # same key, a "restarted" process
    b = [second.seal_body(P.Heartbeat(0.0)) for _ in range(2000)]
    nonces = [P.nonce_of(d) for d in a + b]
    assert len(set(nonces)) == len(nonces)
    assert second.session_id != first.session_id
    # counter ranges do not overlap either: the restart starts above the old high-water mark
    last_a = struct.unpack("<Q", P.nonce_of(a[-1])[4:])[0]
    first_b = struct.unpack("<Q", P.nonce_of(b[0])[4:])[0]
    assert first_b > last_a
    # and the receiver accepts both sessions independently
    o = P.Opener(KEY, "top")
    o.open(a[-1])
    o.open(b[0])


def test_direction_keys_differ():
    assert P.direction_key(KEY, "op") != P.direction_key(KEY, "top")
    with pytest.raises(ValueError, match="32 bytes"):
        P.direction_key(b"short", "op")
    with pytest.raises(ValueError, match="role"):
        P.Sealer(KEY, "robot")


def test_pinned_session_survives_session_churn():
    o = P.Opener(KEY, "top", max_sessions=2)
    peer = P.Sealer(KEY, "op")
    first = peer.seal_body(P.Heartbeat(0.0))
    o.open(first)
    o.pin(peer.session_id)
    for _ in range(6):  # other sessions (e.g. replayed handshakes of old processes)
        o.open(P.Sealer(KEY, "op").seal_body(P.Heartbeat(0.0)))
    state = o.window_state()
    assert peer.session_id in state and state[peer.session_id][2] is True
    assert len(state) == 3  # 2 unpinned + the pinned one
    with pytest.raises(P.DecodeError) as e:
        o.open(first)
    assert e.value.reason == "replay"


# ---- video


def test_video_split_and_reassemble_out_of_order():
    frame = os.urandom(5000)
    chunks = P.split_frame(9, frame)
    assert len(chunks) == -(-5000 // P.MAX_CHUNK_DATA)
    s, o = pair()
    dgrams = [s.seal_body(c) for c in chunks]
    r = P.Reassembler(timeout_s=0.5)
    out = None
    for d in reversed(dgrams):
        pkt = o.open(d)
        res = r.add(pkt.body, 1.0, pkt.session_id)
        out = res or out
    assert out == (9, frame)
    assert r.counters.completed == 1 and r.pending == 0


def test_video_incomplete_frame_dropped_after_timeout_and_stale_frames():
    r = P.Reassembler(timeout_s=0.2)
    c = P.split_frame(1, b"a" * 3000)
    assert r.add(c[0], 0.0) is None
    assert r.pending == 1
    assert r.expire(0.1) == 0
    assert r.expire(0.25) == 1
    assert r.pending == 0 and r.counters.dropped_timeout == 1
    assert r.add(c[1], 0.3) is None  # the rest of the dropped frame starts a new partial
    assert r.add(c[2], 0.3) is None
    done = P.split_frame(2, b"b" * 10)
    assert r.add(done[0], 0.31) == (2, b"b" * 10)
    assert r.pending == 0 and r.counters.dropped_stale == 1  # frame 1 is older than 2: dropped
    assert r.add(c[0], 0.32) is None  # stale after a newer frame completed
    assert r.counters.dropped_stale == 2


def test_video_inconsistent_chunks_dropped():
    r = P.Reassembler()
    a = P.VideoChunk(5, 0, 2, 2000, b"x" * 1000)
    b = P.VideoChunk(5, 1, 3, 2000, b"y" * 1000)
    assert r.add(a, 0.0) is None
    assert r.add(b, 0.0) is None
    assert r.counters.dropped_inconsistent == 1
    short = [P.VideoChunk(6, 0, 2, 2000, b"x" * 10), P.VideoChunk(6, 1, 2, 2000, b"y" * 10)]
    assert r.add(short[0], 0.0) is None and r.add(short[1], 0.0) is None
    assert r.counters.dropped_inconsistent == 2


@pytest.mark.parametrize(
    "fid,idx,count,flen,n",
    [(1, 2, 2, 100, 10), (1, 0, 0, 100, 10), (1, 0, P.MAX_CHUNKS + 1, 10**6, 10), (1, 0, 1, P.MAX_FRAME_BYTES + 1, 10),
     (1, 0, 1, 5, 10), (1, 0, 7, 5, 1)],
)
def test_video_chunk_header_validation(fid, idx, count, flen, n):
    payload = P.VIDEO_HEAD.pack(fid, idx, count, flen) + b"z" * n
    with pytest.raises(P.DecodeError, match="VIDEO"):
        P.decode_body(P.VIDEO, payload)
    with pytest.raises(ValueError):
        P.VideoChunk(fid, idx, count, flen, b"z" * n).encode()


# ---- key files


def test_keygen_and_load(tmp_path):
    path = tmp_path / "link.key"
    P.keygen(path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    key = P.load_key(path)
    assert len(key) == 32
    with pytest.raises(FileExistsError, match="link.key"):
        P.keygen(path)
    assert P.load_key(path) == key
    P.keygen(path, force=True)
    assert P.load_key(path) != key
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.key"]  # no temporary left behind


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o644])
def test_load_key_refuses_group_or_world_access(tmp_path, mode):
    path = tmp_path / "k"
    P.keygen(path)
    os.chmod(path, mode)
    with pytest.raises(P.KeyFileError) as e:
        P.load_key(path)
    msg = str(e.value)
    assert str(path) in msg and f"{mode:04o}" in msg and "\n" not in msg


@pytest.mark.parametrize(
    "content,match",
    [
        ("mdteleop-key-v1:" + "ab" * 16 + "\n", "16 bytes, expected 32"),
        ("mdteleop-key-v1:" + "zz" * 32 + "\n", "not hexadecimal"),
        ("ab" * 32 + "\n", "expected 'mdteleop-key-v1:"),
        ("", "expected 'mdteleop-key-v1:"),
    ],
)
def test_load_key_refuses_bad_content(tmp_path, content, match):
    path = tmp_path / "k"
    path.write_text(content)
    os.chmod(path, 0o600)
    with pytest.raises(P.KeyFileError, match=match) as e:
        P.load_key(path)
    assert str(path) in str(e.value)


def test_load_key_missing_file(tmp_path):
    with pytest.raises(P.KeyFileError, match="cannot read"):
        P.load_key(tmp_path / "nope")


def test_seal_rows_view_is_byte_for_byte_what_seal_rows_returns():
    """The reused-buffer path of the usual tick seals exactly the datagrams of the general one,
    for every row count it takes, and leaves nothing of an earlier, longer datagram behind."""
    rows = sample_rows()
    a = P.Sealer(KEY, "op", session_id=0x1234ABCD, counter_start=77)
    b = P.Sealer(KEY, "op", session_id=0x1234ABCD, counter_start=77)
    opener = P.Opener(KEY, "top")
    for n in (5, 1, 3, 2, 4, 1):  # longer, then shorter payloads through the one buffer
        want = a.seal_rows(rows[:n], flags=P.FLAG_REPEAT if n == 3 else 0)
        got = b.seal_rows_view(rows[:n], flags=P.FLAG_REPEAT if n == 3 else 0)
        assert len(want) == 1 and isinstance(got, memoryview) and bytes(got) == want[0]
        assert np.array_equal(opener.open(bytes(got)).body.rows, rows[:n])
    assert b.counter == a.counter
    many = np.tile(rows[:1], (P.MAX_ROWS + 1, 1))
    assert b.seal_rows_view(many) is None and b.seal_rows_view(rows[:0]) is None  # more than one datagram, or none
    with pytest.raises(ValueError, match="non-finite"):
        b.seal_rows_view(np.r_[rows[:1], np.full((1, MSG_LEN), np.nan)])


def test_decoded_rows_are_new_writable_float64_arrays():
    s, o = pair()
    d = s.seal_rows(sample_rows()[:2])[0]
    a, b = o.open(d).body.rows, P.decode_rows(P.encode_rows(sample_rows()[:2]))
    assert a.shape == (2, MSG_LEN) and a.dtype == np.float64 and a.flags.writeable
    a[0, 1] = -1.0  # a caller may change what it received; a second decode is not affected
    assert b[0, 1] == sample_rows()[0, 1] and not np.shares_memory(a, b)


def test_compiled_codec_takes_any_rows_and_bytes_and_compiles_nothing_more():
    """The compiled encoder has a version for contiguous and strided, writable and read-only
    rows, the decoder one for any bytes (compiled at import: none is compiled inside a control
    loop); each encodes the same bytes."""
    rows = sample_rows()
    want = P.encode_rows(rows)
    ro = rows.copy()
    ro.flags.writeable = False
    wide = np.zeros((len(rows), 2 * MSG_LEN))
    wide[:, ::2] = rows
    for a in (ro, np.asfortranarray(rows), wide[:, ::2]):
        assert P.encode_rows(a) == want
    from mdteleop.net.rowcodec import decode_rows_kernel, encode_rows_kernel
    assert len(encode_rows_kernel.signatures) == 2 and not encode_rows_kernel._can_compile
    for payload in (want, bytearray(want), memoryview(want)):  # the decoder's one version takes any bytes
        assert np.array_equal(P.decode_rows(payload), rows)
    assert len(decode_rows_kernel.signatures) == 1 and not decode_rows_kernel._can_compile
