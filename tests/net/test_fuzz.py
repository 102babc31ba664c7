"""Fuzzing the decoder: nothing but DecodeError may come out of it, and refusals change no state."""

from __future__ import annotations

import math
import struct

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from mdteleop.core.messages import MESSAGE_CLASSES, MSG_LEN
from mdteleop.net import protocol as P

KEY = bytes(range(32))
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_sealer = P.Sealer(KEY, "op")
_valid = [
    _sealer.seal_body(P.Heartbeat(1.0, 0.5, 0.01)),
    _sealer.seal_body(P.Handshake(1000.0, b"n" * 16, P.pack_session({"op": {"method": "mdt"}, "seed": 3}))),
    _sealer.seal_body(P.VideoChunk(3, 0, 2, 1500, b"v" * 800)),
    _sealer.seal_rows(np.stack([np.r_[1.0, 5.0, 0.25, np.arange(13.0)], np.r_[2.0, 6.0, 0.5, np.zeros(13)]]))[0],
]
_valid_bodies = [P.Opener(KEY, "top").open(d).body for d in _valid]


def _open_only_decode_error(opener: P.Opener, data: bytes) -> P.Packet | None:
    before = opener.window_state()
    try:
        pkt = opener.open(data)
    except P.DecodeError as e:
        assert e.reason in P.REJECT_REASONS
        assert "\n" not in str(e)
        assert opener.window_state() == before
        return None
    return pkt


@FUZZ
@given(st.binary(min_size=0, max_size=P.MAX_DATAGRAM + 40))
def test_random_bytes(data):
    o = P.Opener(KEY, "top")
    assert _open_only_decode_error(o, data) is None  # a random datagram never verifies


@FUZZ
@given(st.binary(min_size=0, max_size=200))
def test_random_bytes_behind_a_valid_header(tail):
    # a syntactically perfect header so the fuzzer reaches the tag check
    header = P.HEADER.pack(P.MAGIC, P.PROTOCOL_VERSION, P.DATA, 0, P.ROLE_OP, 0, 1234, 99)
    o = P.Opener(KEY, "top")
    assert _open_only_decode_error(o, header + tail) is None


@st.composite
def mutations(draw):
    base = bytearray(draw(st.sampled_from(_valid)))
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate"]))
        if op == "flip" and base:
            i = draw(st.integers(0, len(base) - 1))
            base[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and base:
            base[draw(st.integers(0, len(base) - 1))] = draw(st.integers(0, 255))
        elif op == "insert":
            i = draw(st.integers(0, len(base)))
            base[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete" and base:
            i = draw(st.integers(0, len(base) - 1))
            del base[i : i + draw(st.integers(1, 8))]
        elif op == "truncate":
            del base[draw(st.integers(0, len(base))) :]
    return bytes(base)


@FUZZ
@given(mutations())
def test_mutated_valid_datagrams(data):
    o = P.Opener(KEY, "top")
    pkt = _open_only_decode_error(o, data)
    if pkt is not None:  # only an unmodified original can pass, and it decodes to what was sealed
        assert data in _valid
        assert pkt.size == len(data) and pkt.session_id == _sealer.session_id
        assert pkt.body == _valid_bodies[_valid.index(data)] or pkt.kind == P.DATA


def _reference_rows(payload: bytes) -> np.ndarray:
    """DATA rows parsed straight from the layout (count, then per row: type, n, n float64)."""
    rows = np.zeros((payload[0], MSG_LEN))
    off = 1
    for i in range(payload[0]):
        t, n = struct.unpack_from("<BB", payload, off)
        rows[i, 0] = t
        rows[i, 1 : 1 + n] = struct.unpack_from(f"<{n}d", payload, off + 2)
        off += 2 + 8 * n
    return rows


_FIXED = {P.HEARTBEAT: 24, P.ARM: 12, P.CONFIRM: P.NONCE_BYTES, P.PATH_CHALLENGE: P.TOKEN_BYTES,
          P.PATH_RESPONSE: P.TOKEN_BYTES}


@st.composite
def kind_payloads(draw):
    """(kind, payload): random bytes, or the kind's layout with random content, so that a good
    share of them decode and the content check below has something to check."""
    kind = draw(st.sampled_from(sorted(P.KIND_NAMES)))
    if draw(st.booleans()):
        return kind, draw(st.binary(min_size=0, max_size=P.MAX_PAYLOAD))
    text = draw(st.text(max_size=30)).encode()
    text = bytes([len(text)]) + text
    if kind == P.DATA:
        return kind, draw(st.one_of(near_valid_data(), valid_data()))
    if kind in _FIXED:
        return kind, draw(st.binary(min_size=_FIXED[kind], max_size=_FIXED[kind]))
    if kind == P.VIDEO:
        data = draw(st.binary(max_size=64))
        count = draw(st.integers(1, 4))
        head = P.VIDEO_HEAD.pack(draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, count)), count,
                                 draw(st.integers(len(data), len(data) + 100)))
        return kind, head + data
    if kind in (P.REJECT, P.BYE):
        return kind, draw(st.binary(min_size=P.NONCE_BYTES if kind == P.REJECT else 0,
                                    max_size=P.NONCE_BYTES if kind == P.REJECT else 0)) + bytes([draw(st.integers(0, 255))]) + text
    # HANDSHAKE(_ACK), protocol v2: hello (version, capabilities, a positive rate, nonce, software text),
    # then the HANDSHAKE's session blob, or the ACK's echo, digest and info blob (opaque bytes here)
    hello = P._HELLO_HEAD.pack(draw(st.integers(0, 255)), draw(st.integers(0, 2**32 - 1)),
                               draw(st.floats(1.0, 1e5)), draw(st.binary(min_size=P.NONCE_BYTES, max_size=P.NONCE_BYTES)))
    blob = draw(st.binary(max_size=40))
    blob = struct.pack("<H", len(blob)) + blob
    if kind == P.HANDSHAKE_ACK:
        return kind, hello + text + draw(st.binary(min_size=P.NONCE_BYTES + P.DIGEST_BYTES,
                                                   max_size=P.NONCE_BYTES + P.DIGEST_BYTES)) + blob
    return kind, hello + text + blob


@FUZZ
@given(kind_payloads())
def test_sealed_random_payloads(kind_payload):
    """A key holder sending garbage: the tag verifies, the parser must still only raise DecodeError;
    and what it accepts is exactly what the bytes say: the header's fields, DATA rows equal to a
    reference parse of the layout, and every other body encodes back to the very same payload."""
    kind, payload = kind_payload
    s = P.Sealer(KEY, "op")
    o = P.Opener(KEY, "top")
    datagram = s.seal(kind, payload)
    pkt = _open_only_decode_error(o, datagram)
    if pkt is None:
        return
    event(f"accepted {P.KIND_NAMES[kind]}")  # --hypothesis-show-statistics: how many of each kind got through
    assert (pkt.kind, pkt.role, pkt.session_id, pkt.counter, pkt.size) == (
        kind, P.ROLE_OP, s.session_id, s.counter - 1, len(datagram))
    if kind == P.DATA:
        rows = pkt.body.rows
        assert rows.shape[1] == MSG_LEN and np.all(np.isfinite(rows))
        assert np.array_equal(rows.view(np.uint64), _reference_rows(payload).view(np.uint64))
    else:
        assert P.encode_body(pkt.body) == (kind, payload)


@FUZZ
@given(st.integers(0, 255), st.binary(min_size=0, max_size=400))
def test_decode_body_any_kind(kind, payload):
    try:
        P.decode_body(kind, payload)
    except P.DecodeError as e:
        assert e.reason == "malformed"


_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def near_valid_data(draw):
    """DATA payloads that are structurally plausible: real row headers, random values and counts."""
    n = draw(st.integers(0, P.MAX_ROWS + 1))
    out = bytearray(struct.pack("<B", draw(st.sampled_from([n, n, n, draw(st.integers(0, 255))]))))
    for _ in range(n):
        t = draw(st.sampled_from(sorted(MESSAGE_CLASSES) + [0, 6, 255]))
        k = draw(st.integers(0, MSG_LEN + 1))
        vals = draw(st.lists(_floats, min_size=k, max_size=k))
        out += struct.pack("<BB", t, draw(st.sampled_from([k, k, draw(st.integers(0, 255))])))
        out += struct.pack(f"<{k}d", *vals)
    if draw(st.booleans()):
        out += draw(st.binary(max_size=9))
    return bytes(out)


@st.composite
def valid_data(draw):
    """DATA payloads of well-formed rows (known type, integral sequence number, finite values)."""
    n = draw(st.integers(1, 8))
    out = bytearray([n])
    for _ in range(n):
        k = draw(st.integers(2, MSG_LEN - 1))
        vals = [float(draw(st.integers(0, 2**53 - 1)))] + draw(
            st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=k - 1, max_size=k - 1))
        out += struct.pack("<BB", draw(st.sampled_from(sorted(MESSAGE_CLASSES))), k) + struct.pack(f"<{k}d", *vals)
    return bytes(out)


@FUZZ
@given(near_valid_data())
def test_near_valid_data_payloads(payload):
    try:
        rows = P.decode_rows(payload)
    except P.DecodeError as e:
        assert e.reason == "malformed"
        return
    assert rows.ndim == 2 and rows.shape[1] == MSG_LEN and 1 <= rows.shape[0] <= P.MAX_ROWS
    assert all(math.isfinite(v) for v in rows.ravel())
    assert set(rows[:, 0].astype(int)) <= set(MESSAGE_CLASSES)


@FUZZ
@given(st.lists(st.lists(_floats, min_size=MSG_LEN - 1, max_size=MSG_LEN - 1), min_size=1, max_size=P.MAX_ROWS),
       st.sampled_from(sorted(MESSAGE_CLASSES)))
def test_encoder_either_refuses_or_round_trips(values, msg_type):
    rows = np.array([[float(msg_type)] + v for v in values])
    seq = rows[:, 1]
    seq_ok = bool(np.all(np.isfinite(seq)) and np.all(seq >= 0) and np.all(seq == np.floor(seq)) and np.all(seq < 2**53))
    try:
        payload = P.encode_rows(rows)
    except ValueError as e:
        msg = str(e)
        if "non-finite" in msg:
            assert not np.all(np.isfinite(rows))
        elif "sequence number" in msg:
            assert not seq_ok
        else:
            assert "exceeds" in msg and np.all(np.isfinite(rows)) and seq_ok
            back = np.concatenate([P.decode_rows(p) for p in P.split_rows(rows)])
            assert np.array_equal(back.view(np.uint64), rows.view(np.uint64))
        return
    assert np.all(np.isfinite(rows)) and seq_ok
    back = P.decode_rows(payload)
    assert np.array_equal(back.view(np.uint64), rows.view(np.uint64))
