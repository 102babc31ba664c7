"""Wire protocol of the networked runtime: sealed, versioned UDP datagrams.

Every datagram is ``header (20 bytes) || ciphertext || tag (16 bytes)``, sealed with
ChaCha20-Poly1305 under a per-direction key derived from a pre-shared 32-byte key; the
header is the AEAD associated data and its bytes 8..19 (session id and counter) are the
96-bit nonce. ``docs/protocol.md`` describes the format byte by byte; the summary:

* Header, little-endian: magic ``b"MD"``, version (2), kind, flags, sender role (1 OP,
  2 TOP), reserved (u16, zero), session id (u32, random per :class:`Sealer`), counter (u64,
  starts at the wall clock in ns when the sealer is made, +1 per datagram).
* Decoding (:class:`Opener`) checks the size, the header, the replay window (read only),
  then the tag, and only then parses the payload; the replay window of the sender's
  session is updated only when the whole datagram is accepted. Every rejection raises
  :class:`DecodeError` (a ``ValueError``) with a ``reason`` from :data:`REJECT_REASONS`; no
  other exception leaves :meth:`Opener.open` or :func:`decode_body`.
* HANDSHAKE carries the initiator's (the OP's) proposed session configuration, an opaque
  blob (:func:`pack_session`: zlib-compressed canonical JSON); HANDSHAKE_ACK echoes its
  SHA-256 digest (what the responder accepted) and the responder's own information.
* PATH_CHALLENGE / PATH_RESPONSE carry a 16-byte token: a new source address of an
  established peer is used only after it answered a challenge (RFC 9000 §8.2, §9).
* DATA carries 1..:data:`MAX_ROWS` message rows of :mod:`mdteleop.core.messages`, each as
  ``type (u8) | n (u8) | n float64`` (fields 1..n of the row; trailing all-zero fields are
  left out, so rows round-trip bit-exactly). Non-finite values are refused on both ends.

Units: times [s] unless a name ends in ``_ns``; sizes [bytes].
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import stat
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, NamedTuple

import numpy as np
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from mdteleop import __version__
from mdteleop.core.messages import MSG_LEN
from mdteleop.net.rowcodec import (
    DEC_COUNT,
    DEC_FIELDS_TRUNCATED,
    DEC_HEAD_TRUNCATED,
    DEC_NON_FINITE,
    DEC_SEQ,
    DEC_TYPE,
    ERR_NON_FINITE,
    ERR_TYPE,
)
from mdteleop.net.rowcodec import decode_rows_kernel as _decode_kernel
from mdteleop.net.rowcodec import encode_rows_kernel as _encode_kernel

# ---------------------------------------------------------------------------------------
# constants

PROTOCOL_VERSION = 2  # 2: negotiated session configuration in the handshake, path validation
MAGIC = b"MD"

HEADER = struct.Struct("<2sBBBBHIQ")  # magic, version, kind, flags, role, reserved, session, counter
HEADER_LEN = HEADER.size  # 20
_HEADER_UNPACK_FROM = HEADER.unpack_from
_HEADER_PACK_INTO = HEADER.pack_into
_DATA_HEAD = struct.Struct("<QIQ")  # the header as (bytes 0..7 as one u64, session id, counter): Opener.open_data
_DATA_HEAD_UNPACK_FROM = _DATA_HEAD.unpack_from
NONCE_OFFSET = 8  # header[8:20] (session id || counter) is the 12-byte AEAD nonce
TAG_LEN = 16
OVERHEAD = HEADER_LEN + TAG_LEN  # 36

MAX_DATAGRAM = 1400  # [bytes] whole datagram; below a 1500-byte Ethernet MTU with IP/UDP/tunnel headroom
MAX_PAYLOAD = MAX_DATAGRAM - OVERHEAD  # 1364 [bytes] plaintext payload
MAX_ROWS = 16  # message rows per DATA datagram
ROW_HEAD = struct.Struct("<BB")  # message type, number of float64 fields that follow
MAX_ROW_BYTES = ROW_HEAD.size + 8 * (MSG_LEN - 1)  # 122

VIDEO_HEAD = struct.Struct("<IHHI")  # frame id, chunk index, chunk count, frame length
MAX_CHUNK_DATA = MAX_PAYLOAD - VIDEO_HEAD.size  # 1352 [bytes] frame bytes per VIDEO datagram
MAX_CHUNKS = 1024  # chunks per frame
MAX_FRAME_BYTES = 1 << 20  # [bytes] largest reassembled video frame (1 MiB)

MAX_INFO_BLOB = 512  # [bytes] HANDSHAKE_ACK responder information
# [bytes] HANDSHAKE session blob: the payload minus the fixed fields (21 + software 65 + length 2)
MAX_SESSION_BLOB = MAX_PAYLOAD - (1 + 4 + 8 + 16) - (1 + 64) - 2

REPLAY_WINDOW = 1024  # counters tracked behind the highest one seen, per session
MAX_SESSIONS = 8  # unpinned sender sessions tracked per Opener (pinned ones come on top)
NONCE_BYTES = 16  # handshake freshness nonce
MAX_TEXT_BYTES = 200  # UTF-8 reason text of REJECT / BYE
MAX_SOFTWARE_BYTES = 64  # UTF-8 software identification in HANDSHAKE
DIGEST_BYTES = 32  # SHA-256 of the session configuration blob, echoed in HANDSHAKE_ACK
TOKEN_BYTES = 16  # PATH_CHALLENGE / PATH_RESPONSE token
MAX_SESSION_JSON = 64 * 1024  # [bytes] largest decompressed session configuration (bounds zlib)

KEY_LEN = 32
KEY_PREFIX = "mdteleop-key-v1:"
_KDF_SALT = b"mdteleop protocol v1"

# message kinds (header byte 3)
HANDSHAKE = 1
HANDSHAKE_ACK = 2
REJECT = 3
CONFIRM = 4
DATA = 5
VIDEO = 6
HEARTBEAT = 7
ARM = 8
BYE = 9
PATH_CHALLENGE = 10
PATH_RESPONSE = 11
KIND_NAMES = {
    HANDSHAKE: "HANDSHAKE",
    HANDSHAKE_ACK: "HANDSHAKE_ACK",
    REJECT: "REJECT",
    CONFIRM: "CONFIRM",
    DATA: "DATA",
    VIDEO: "VIDEO",
    HEARTBEAT: "HEARTBEAT",
    ARM: "ARM",
    BYE: "BYE",
    PATH_CHALLENGE: "PATH_CHALLENGE",
    PATH_RESPONSE: "PATH_RESPONSE",
}

# header flags (byte 4)
FLAG_REPEAT = 0x01  # DATA: the rows repeat earlier ones (model updates re-sent against loss)
FLAGS_KNOWN = FLAG_REPEAT

# sender roles (byte 5)
ROLE_OP = 1
ROLE_TOP = 2
ROLE_NAMES = {ROLE_OP: "op", ROLE_TOP: "top"}
ROLE_OF_NAME = {"op": ROLE_OP, "top": ROLE_TOP}

# methods: bit (1 << code) of the allowed-methods mask a responder reports; one entry per method
METHOD_CODES = {"mmt": 0, "mdt": 1, "mdt-dt": 2}
METHOD_NAMES = {v: k for k, v in METHOD_CODES.items()}


def methods_mask(methods) -> int:
    """Bit mask (1 << METHOD_CODES[m]) of method names; ``ValueError`` naming an unknown one."""
    mask = 0
    for m in methods:
        if m not in METHOD_CODES:
            raise ValueError(f"method {m!r} is not one of {', '.join(METHOD_CODES)}")
        mask |= 1 << METHOD_CODES[m]
    return mask

# capability bits in HANDSHAKE (informational; the link uses the intersection)
CAP_VIDEO_CHUNKS = 0x01
CAP_ARM = 0x02
CAP_HEARTBEAT_RTT = 0x04
CAP_ALL = CAP_VIDEO_CHUNKS | CAP_ARM | CAP_HEARTBEAT_RTT

# REJECT / BYE reason codes
REASON_OTHER = 0
REASON_VERSION = 1
REASON_METHOD = 2
REASON_RATE = 3
REASON_SHIFT_LIMIT = 4
REASON_MAX_FORCE = 5
REASON_SHUTDOWN = 6
REASON_CONFIG = 7  # the proposed session configuration is not valid (cannot be decoded or validated)
REASON_LIMIT = 8  # it exceeds a limit of the responder (force, velocity, workspace)
REASON_MISMATCH = 9  # it differs from a value the responder pins
REASON_DIGEST = 10  # the responder accepted another configuration than the one proposed
REASON_NAMES = {
    REASON_OTHER: "other",
    REASON_VERSION: "version",
    REASON_METHOD: "method",
    REASON_RATE: "rate",
    REASON_SHIFT_LIMIT: "shift_limit",
    REASON_MAX_FORCE: "max_force",
    REASON_SHUTDOWN: "shutdown",
    REASON_CONFIG: "config",
    REASON_LIMIT: "limit",
    REASON_MISMATCH: "mismatch",
    REASON_DIGEST: "digest",
}

# DecodeError reasons (the UDP endpoint counts rejections by these)
REJECT_REASONS = ("too_big", "malformed", "version", "bad_tag", "replay", "bad_source")  # bad_source: the endpoint's, before opening


class DecodeError(ValueError):
    """A datagram was refused: malformed, forged, replayed or too big.

    ``reason`` is one of :data:`REJECT_REASONS`; the message is one line and names the bad
    value. This is the only exception :meth:`Opener.open` and :func:`decode_body` raise.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class KeyFileError(ValueError):
    """A key file is missing, unsafe (group/other permissions) or not a valid key; one line naming the file."""


def _malformed(message: str) -> DecodeError:
    return DecodeError("malformed", message)


# ---------------------------------------------------------------------------------------
# keys


def keygen(path: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Write a new random 32-byte pre-shared key to ``path`` with mode 0600 and return the path.

    The file holds one line ``mdteleop-key-v1:<64 hex digits>``. An existing file is
    refused (:class:`FileExistsError`) unless ``force``; with ``force`` the new key is
    written to a temporary file in the same directory and atomically renamed over it.
    """
    p = Path(path)
    text = (KEY_PREFIX + secrets.token_bytes(KEY_LEN).hex() + "\n").encode("ascii")
    if p.is_dir():
        raise FileExistsError(f"key path {p} is a directory")
    if p.exists() and not force:
        raise FileExistsError(f"key file {p} already exists (pass --force to replace it)")
    target = p if not force else p.with_name(f".{p.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text)
        os.fsync(fd)
    finally:
        os.close(fd)
    if force:
        os.replace(target, p)
    return p


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a key written by :func:`keygen`; :class:`KeyFileError` naming the file when unsafe or invalid.

    Refused: a file that is not a regular file, has any group/other permission bit
    (``mode & 0o077``), or does not hold exactly ``mdteleop-key-v1:`` + 64 hex digits
    (a 32-byte key).
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError as e:
        raise KeyFileError(f"key file {p}: cannot read ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {p} is not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"key file {p} has mode {mode:04o}, readable or writable by group/others; run chmod 600 on it")
    if st.st_size > 256:
        raise KeyFileError(f"key file {p} is {st.st_size} bytes, too long for a key file")
    try:
        text = p.read_bytes().decode("ascii").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise KeyFileError(f"key file {p}: not an ASCII key file ({e})") from None
    if not text.startswith(KEY_PREFIX):
        raise KeyFileError(f"key file {p}: expected '{KEY_PREFIX}<64 hex digits>'")
    hexpart = text[len(KEY_PREFIX) :]
    try:
        key = bytes.fromhex(hexpart)
    except ValueError:
        raise KeyFileError(f"key file {p}: key is not hexadecimal") from None
    if len(key) != KEY_LEN:
        raise KeyFileError(f"key file {p}: key is {len(key)} bytes, expected {KEY_LEN}")
    return key


def _role_code(role: str | int) -> int:
    if isinstance(role, str):
        code = ROLE_OF_NAME.get(role.lower())
        if code is None:
            raise ValueError(f"role {role!r} is not 'op' or 'top'")
        return code
    if role not in ROLE_NAMES:
        raise ValueError(f"role {role!r} is not ROLE_OP ({ROLE_OP}) or ROLE_TOP ({ROLE_TOP})")
    return int(role)


def peer_role(role: str | int) -> int:
    """The role code of the other station (OP <-> TOP)."""
    return ROLE_TOP if _role_code(role) == ROLE_OP else ROLE_OP


def direction_key(psk: bytes, sender_role: str | int) -> bytes:
    """The 32-byte AEAD key for datagrams sent by ``sender_role`` (HKDF-SHA256 of the pre-shared key).

    Each direction has its own key, so a datagram reflected back to its sender fails the
    tag, and the nonces of the two stations can never collide.
    """
    if not isinstance(psk, (bytes, bytearray)) or len(psk) != KEY_LEN:
        raise ValueError(f"pre-shared key must be {KEY_LEN} bytes, got {len(psk) if hasattr(psk, '__len__') else type(psk).__name__}")
    code = _role_code(sender_role)
    info = b"mdteleop v1 sender " + ROLE_NAMES[code].encode("ascii")
    return HKDF(algorithm=hashes.SHA256(), length=KEY_LEN, salt=_KDF_SALT, info=info).derive(bytes(psk))


def key_fingerprint(psk: bytes) -> str:
    """A short, non-secret identifier of a key (first 8 hex digits of SHA-256 of a derived value), for logs."""
    return hashlib.sha256(b"mdteleop key fingerprint" + bytes(psk)).hexdigest()[:8]


# ---------------------------------------------------------------------------------------
# payload bodies


def _check_finite(values: tuple[float, ...], what: str) -> None:
    for v in values:
        if v != v or v in (float("inf"), float("-inf")):
            raise _malformed(f"{what}: non-finite value {v}")


def _pack_text(text: str, limit: int) -> bytes:
    raw = text.encode("utf-8")[:limit]
    raw = raw.decode("utf-8", "ignore").encode("utf-8")  # never cut a code point in half
    return struct.pack("<B", len(raw)) + raw


def _unpack_text(payload: bytes, offset: int, limit: int, what: str) -> tuple[str, int]:
    if offset >= len(payload):
        raise _malformed(f"{what}: missing text length at byte {offset}")
    n = payload[offset]
    if n > limit:
        raise _malformed(f"{what}: text length {n} exceeds {limit}")
    end = offset + 1 + n
    if end > len(payload):
        raise _malformed(f"{what}: text of {n} bytes truncated at {len(payload)}")
    try:
        return payload[offset + 1 : end].decode("utf-8"), end
    except UnicodeDecodeError:
        raise _malformed(f"{what}: text is not UTF-8") from None


def _expect_len(payload: bytes, n: int, what: str) -> None:
    if len(payload) != n:
        raise _malformed(f"{what}: payload is {len(payload)} bytes, expected {n}")


def pack_session(config: dict) -> bytes:
    """The session configuration blob of a HANDSHAKE: canonical JSON (sorted keys, no spaces,
    finite numbers only), zlib-compressed. ``ValueError`` when it does not fit one datagram."""
    raw = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")
    if len(raw) > MAX_SESSION_JSON:
        raise ValueError(f"session configuration of {len(raw)} bytes of JSON exceeds {MAX_SESSION_JSON}")
    blob = zlib.compress(raw, 9)
    if len(blob) > MAX_SESSION_BLOB:
        raise ValueError(f"session configuration of {len(blob)} bytes compressed exceeds the {MAX_SESSION_BLOB} "
                         "bytes a HANDSHAKE can carry (fewer areas or per-area values)")
    return blob


def unpack_session(blob: bytes) -> dict:
    """The configuration dict of a session blob; :class:`DecodeError` (``malformed``) when it is not
    zlib-compressed JSON of an object, or decompresses to more than :data:`MAX_SESSION_JSON` bytes."""
    try:
        d = zlib.decompressobj()
        raw = d.decompress(bytes(blob), MAX_SESSION_JSON + 1)
        if len(raw) > MAX_SESSION_JSON or d.unconsumed_tail:
            raise _malformed(f"session configuration decompresses to more than {MAX_SESSION_JSON} bytes")
        if not d.eof:
            raise _malformed("session configuration: truncated zlib stream")
        obj = json.loads(raw.decode("utf-8"), parse_constant=_no_constant)
    except DecodeError:
        raise
    except (zlib.error, UnicodeDecodeError, ValueError, RecursionError) as e:
        raise _malformed(f"session configuration is not compressed JSON ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise _malformed(f"session configuration is a JSON {type(obj).__name__}, expected an object")
    return obj


def _no_constant(name: str):
    raise ValueError(f"non-finite number {name}")


def session_digest(blob: bytes) -> bytes:
    """SHA-256 of a session blob (what HANDSHAKE_ACK echoes)."""
    return hashlib.sha256(bytes(blob)).digest()


def _pack_blob(blob: bytes, what: str, limit: int) -> bytes:
    if len(blob) > limit:
        raise ValueError(f"{what} of {len(blob)} bytes exceeds {limit}")
    return struct.pack("<H", len(blob)) + bytes(blob)


def _unpack_blob(payload: bytes, offset: int, limit: int, what: str) -> tuple[bytes, int]:
    if offset + 2 > len(payload):
        raise _malformed(f"{what}: missing length at byte {offset}")
    (n,) = struct.unpack_from("<H", payload, offset)
    if n > limit:
        raise _malformed(f"{what}: length {n} exceeds {limit}")
    end = offset + 2 + n
    if end > len(payload):
        raise _malformed(f"{what}: {n} bytes truncated at {len(payload)}")
    return bytes(payload[offset + 2 : end]), end


_HELLO_HEAD = struct.Struct("<BId16s")  # version, capabilities, rate_hz, nonce


def _pack_hello(version: int, caps: int, rate: float, nonce: bytes, software: str) -> bytes:
    if len(nonce) != NONCE_BYTES:
        raise ValueError(f"handshake nonce must be {NONCE_BYTES} bytes, got {len(nonce)}")
    if not 0 <= version <= 255:
        raise ValueError(f"handshake version {version} is not a byte")
    if not 0 <= caps < 2**32:
        raise ValueError(f"handshake capabilities {caps} is not a u32")
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"handshake rate_hz={rate} is not finite and > 0")
    return _HELLO_HEAD.pack(version, caps, rate, nonce) + _pack_text(software, MAX_SOFTWARE_BYTES)


def _unpack_hello(payload: bytes, what: str) -> tuple[dict, int]:
    if len(payload) < _HELLO_HEAD.size + 1:
        raise _malformed(f"{what}: payload is {len(payload)} bytes, expected at least {_HELLO_HEAD.size + 1}")
    version, caps, rate, nonce = _HELLO_HEAD.unpack_from(payload, 0)
    _check_finite((rate,), what)
    if not rate > 0:
        raise _malformed(f"{what}: rate_hz {rate} is not > 0")
    software, end = _unpack_text(payload, _HELLO_HEAD.size, MAX_SOFTWARE_BYTES, what)
    return dict(version=version, capabilities=caps, rate_hz=rate, nonce=nonce, software=software), end


@dataclass(frozen=True)
class Handshake:
    """HANDSHAKE body: the initiator's protocol version, capabilities, control rate [Hz], a fresh
    nonce, its software, and ``session``: the proposed session configuration (an opaque blob,
    :func:`pack_session`; empty when the initiator proposes none).

    ``nonce`` (16 random bytes, one per connection attempt) must be echoed by the peer's
    HANDSHAKE_ACK / REJECT, which proves those replies are not replays.
    """

    rate_hz: float
    nonce: bytes
    session: bytes = b""
    capabilities: int = CAP_ALL
    version: int = PROTOCOL_VERSION
    software: str = f"mdteleop {__version__}"

    KIND: ClassVar[int] = HANDSHAKE

    def encode(self) -> bytes:
        return _pack_hello(self.version, self.capabilities, self.rate_hz, self.nonce, self.software) + _pack_blob(
            self.session, "HANDSHAKE session configuration", MAX_SESSION_BLOB)

    @property
    def digest(self) -> bytes:
        """SHA-256 of the proposed session blob."""
        return session_digest(self.session)

    @classmethod
    def decode(cls, payload: bytes) -> Handshake:
        vals, end = _unpack_hello(payload, "HANDSHAKE")
        blob, end = _unpack_blob(payload, end, MAX_SESSION_BLOB, "HANDSHAKE session configuration")
        if end != len(payload):
            raise _malformed(f"HANDSHAKE: {len(payload) - end} trailing bytes")
        return cls(session=blob, **vals)


@dataclass(frozen=True)
class HandshakeAck:
    """HANDSHAKE_ACK body: the responder's version, capabilities, control rate [Hz], its own nonce
    (to be echoed by CONFIRM), software; ``echo`` the initiator's nonce; ``digest`` the SHA-256
    of the session configuration it accepted; ``info`` its own description (opaque bytes; the
    TOP sends its limits as JSON)."""

    rate_hz: float
    nonce: bytes
    echo: bytes
    digest: bytes
    info: bytes = b""
    capabilities: int = CAP_ALL
    version: int = PROTOCOL_VERSION
    software: str = f"mdteleop {__version__}"

    KIND: ClassVar[int] = HANDSHAKE_ACK

    def encode(self) -> bytes:
        if len(self.echo) != NONCE_BYTES:
            raise ValueError(f"echo nonce must be {NONCE_BYTES} bytes, got {len(self.echo)}")
        if len(self.digest) != DIGEST_BYTES:
            raise ValueError(f"digest must be {DIGEST_BYTES} bytes, got {len(self.digest)}")
        return (_pack_hello(self.version, self.capabilities, self.rate_hz, self.nonce, self.software) + bytes(self.echo)
                + bytes(self.digest) + _pack_blob(self.info, "HANDSHAKE_ACK info", MAX_INFO_BLOB))

    @classmethod
    def decode(cls, payload: bytes) -> HandshakeAck:
        vals, end = _unpack_hello(payload, "HANDSHAKE_ACK")
        if len(payload) < end + NONCE_BYTES + DIGEST_BYTES:
            raise _malformed(f"HANDSHAKE_ACK: payload is {len(payload)} bytes, expected at least "
                             f"{end + NONCE_BYTES + DIGEST_BYTES + 2}")
        echo = bytes(payload[end : end + NONCE_BYTES])
        digest = bytes(payload[end + NONCE_BYTES : end + NONCE_BYTES + DIGEST_BYTES])
        info, end = _unpack_blob(payload, end + NONCE_BYTES + DIGEST_BYTES, MAX_INFO_BLOB, "HANDSHAKE_ACK info")
        if end != len(payload):
            raise _malformed(f"HANDSHAKE_ACK: {len(payload) - end} trailing bytes")
        return cls(echo=echo, digest=digest, info=info, **vals)


@dataclass(frozen=True)
class PathChallenge:
    """PATH_CHALLENGE body: a random token the peer must send back in PATH_RESPONSE, from the
    address the challenge went to (RFC 9000 §8.2)."""

    token: bytes

    KIND: ClassVar[int] = PATH_CHALLENGE

    def encode(self) -> bytes:
        if len(self.token) != TOKEN_BYTES:
            raise ValueError(f"path token must be {TOKEN_BYTES} bytes, got {len(self.token)}")
        return bytes(self.token)

    @classmethod
    def decode(cls, payload: bytes):
        _expect_len(payload, TOKEN_BYTES, KIND_NAMES[cls.KIND])
        return cls(token=bytes(payload))


@dataclass(frozen=True)
class PathResponse(PathChallenge):
    """PATH_RESPONSE body: the token of a PATH_CHALLENGE, echoed."""

    KIND: ClassVar[int] = PATH_RESPONSE


@dataclass(frozen=True)
class Confirm:
    """CONFIRM body: the responder's nonce (from its HANDSHAKE_ACK), echoed; completes the handshake."""

    echo: bytes

    KIND: ClassVar[int] = CONFIRM

    def encode(self) -> bytes:
        if len(self.echo) != NONCE_BYTES:
            raise ValueError(f"echo nonce must be {NONCE_BYTES} bytes, got {len(self.echo)}")
        return bytes(self.echo)

    @classmethod
    def decode(cls, payload: bytes) -> Confirm:
        _expect_len(payload, NONCE_BYTES, "CONFIRM")
        return cls(echo=payload)


@dataclass(frozen=True)
class Reject:
    """REJECT body: why the sender refuses the handshake whose nonce is ``echo``; ``code`` from ``REASON_*``."""

    echo: bytes
    code: int
    text: str

    KIND: ClassVar[int] = REJECT

    def encode(self) -> bytes:
        if len(self.echo) != NONCE_BYTES:
            raise ValueError(f"echo nonce must be {NONCE_BYTES} bytes, got {len(self.echo)}")
        if not 0 <= self.code <= 255:
            raise ValueError(f"reject code {self.code} is not a byte")
        return bytes(self.echo) + struct.pack("<B", self.code) + _pack_text(self.text, MAX_TEXT_BYTES)

    @classmethod
    def decode(cls, payload: bytes) -> Reject:
        if len(payload) < NONCE_BYTES + 2:
            raise _malformed(f"REJECT: payload is {len(payload)} bytes, expected at least {NONCE_BYTES + 2}")
        code = payload[NONCE_BYTES]
        text, end = _unpack_text(payload, NONCE_BYTES + 1, MAX_TEXT_BYTES, "REJECT")
        if end != len(payload):
            raise _malformed(f"REJECT: {len(payload) - end} trailing bytes")
        return cls(echo=payload[:NONCE_BYTES], code=code, text=text)


@dataclass(frozen=True)
class Bye:
    """BYE body: the sender is shutting down (``code`` from ``REASON_*``, ``text`` for logs)."""

    code: int = REASON_SHUTDOWN
    text: str = ""

    KIND: ClassVar[int] = BYE

    def encode(self) -> bytes:
        if not 0 <= self.code <= 255:
            raise ValueError(f"bye code {self.code} is not a byte")
        return struct.pack("<B", self.code) + _pack_text(self.text, MAX_TEXT_BYTES)

    @classmethod
    def decode(cls, payload: bytes) -> Bye:
        if len(payload) < 2:
            raise _malformed(f"BYE: payload is {len(payload)} bytes, expected at least 2")
        text, end = _unpack_text(payload, 1, MAX_TEXT_BYTES, "BYE")
        if end != len(payload):
            raise _malformed(f"BYE: {len(payload) - end} trailing bytes")
        return cls(code=payload[0], text=text)


@dataclass(frozen=True)
class Heartbeat:
    """HEARTBEAT body: liveness and a round-trip sample.

    ``t_send_s`` sender's monotonic clock at sending [s]; ``echo_t_s`` the ``t_send_s`` of
    the newest heartbeat received from the peer (-1: none yet) and ``hold_s`` how long the
    sender held it before this one [s], so the peer's RTT = now - echo_t_s - hold_s.
    """

    t_send_s: float
    echo_t_s: float = -1.0
    hold_s: float = 0.0

    KIND: ClassVar[int] = HEARTBEAT
    _S: ClassVar[struct.Struct] = struct.Struct("<3d")

    def encode(self) -> bytes:
        vals = (self.t_send_s, self.echo_t_s, self.hold_s)
        if not all(np.isfinite(vals)):
            raise ValueError(f"heartbeat values {vals} are not all finite")
        return self._S.pack(*vals)

    @classmethod
    def decode(cls, payload: bytes) -> Heartbeat:
        _expect_len(payload, cls._S.size, "HEARTBEAT")
        vals = cls._S.unpack(payload)
        _check_finite(vals, "HEARTBEAT")
        return cls(*vals)


@dataclass(frozen=True)
class Arm:
    """ARM body: the operator asks the TOP to (re-)arm after a safe stop.

    ``request_id`` increases with every new request (repeats of one request share it);
    ``t_send_s`` sender's clock [s].
    """

    request_id: int
    t_send_s: float

    KIND: ClassVar[int] = ARM
    _S: ClassVar[struct.Struct] = struct.Struct("<Id")

    def encode(self) -> bytes:
        if not 0 <= self.request_id < 2**32:
            raise ValueError(f"arm request_id {self.request_id} is not a u32")
        if not np.isfinite(self.t_send_s):
            raise ValueError(f"arm t_send_s={self.t_send_s} is not finite")
        return self._S.pack(self.request_id, self.t_send_s)

    @classmethod
    def decode(cls, payload: bytes) -> Arm:
        _expect_len(payload, cls._S.size, "ARM")
        rid, t = cls._S.unpack(payload)
        _check_finite((t,), "ARM")
        return cls(rid, t)


@dataclass(frozen=True)
class VideoChunk:
    """VIDEO body: chunk ``index`` of ``count`` of frame ``frame_id`` (``frame_len`` bytes in all)."""

    frame_id: int
    index: int
    count: int
    frame_len: int
    data: bytes

    KIND: ClassVar[int] = VIDEO

    def encode(self) -> bytes:
        _validate_chunk(self.frame_id, self.index, self.count, self.frame_len, len(self.data), ValueError)
        return VIDEO_HEAD.pack(self.frame_id, self.index, self.count, self.frame_len) + bytes(self.data)

    @classmethod
    def decode(cls, payload: bytes) -> VideoChunk:
        if len(payload) < VIDEO_HEAD.size:
            raise _malformed(f"VIDEO: payload is {len(payload)} bytes, expected at least {VIDEO_HEAD.size}")
        fid, idx, count, flen = VIDEO_HEAD.unpack_from(payload, 0)
        data = payload[VIDEO_HEAD.size :]
        _validate_chunk(fid, idx, count, flen, len(data), _malformed)
        return cls(fid, idx, count, flen, data)


def _validate_chunk(fid: int, idx: int, count: int, flen: int, n: int, err) -> None:
    if not 0 <= fid < 2**32:
        raise err(f"VIDEO: frame id {fid} is not a u32")
    if not 1 <= count <= MAX_CHUNKS:
        raise err(f"VIDEO: chunk count {count} not in 1..{MAX_CHUNKS}")
    if not 0 <= idx < count:
        raise err(f"VIDEO: chunk index {idx} not below count {count}")
    if not 0 <= flen <= MAX_FRAME_BYTES:
        raise err(f"VIDEO: frame length {flen} exceeds {MAX_FRAME_BYTES}")
    if n > MAX_CHUNK_DATA or n > flen:
        raise err(f"VIDEO: chunk of {n} bytes exceeds {min(MAX_CHUNK_DATA, flen)}")
    if count > max(1, flen):
        raise err(f"VIDEO: chunk count {count} exceeds frame length {flen}")


def split_frame(frame_id: int, frame: bytes, chunk_bytes: int = MAX_CHUNK_DATA) -> list[VideoChunk]:
    """Split a frame payload (≤ :data:`MAX_FRAME_BYTES`) into VIDEO chunks of at most ``chunk_bytes`` each."""
    if not 1 <= chunk_bytes <= MAX_CHUNK_DATA:
        raise ValueError(f"chunk_bytes {chunk_bytes} not in 1..{MAX_CHUNK_DATA}")
    if len(frame) > MAX_FRAME_BYTES:
        raise ValueError(f"video frame of {len(frame)} bytes exceeds {MAX_FRAME_BYTES}")
    count = max(1, -(-len(frame) // chunk_bytes))
    if count > MAX_CHUNKS:
        raise ValueError(f"video frame of {len(frame)} bytes needs {count} chunks of {chunk_bytes}, more than {MAX_CHUNKS}")
    return [
        VideoChunk(frame_id & 0xFFFFFFFF, i, count, len(frame), bytes(frame[i * chunk_bytes : (i + 1) * chunk_bytes]))
        for i in range(count)
    ]


class Data:
    """DATA body: message rows, shape (n, MSG_LEN) float64, 1 <= n <= :data:`MAX_ROWS`.

    A slotted class rather than a frozen dataclass: one is made for every DATA datagram
    received (several per control tick), and a frozen dataclass's ``__init__`` costs a
    microsecond more."""

    __slots__ = ("rows",)
    KIND: ClassVar[int] = DATA

    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows

    def __repr__(self) -> str:
        return f"Data(rows={self.rows!r})"

    def encode(self) -> bytes:
        return encode_rows(self.rows)

    @classmethod
    def decode(cls, payload: bytes) -> Data:
        return cls(decode_rows(payload))


_F64 = struct.Struct("<d")  # one little-endian float64 (an error message's value)
_WIRE_F64 = np.dtype("<f8")  # decoded rows: the wire's byte order (native float64 on little-endian hosts)
_zeros = np.zeros
_frombuffer = np.frombuffer
_U8 = np.dtype(np.uint8)
_FLOAT64 = np.dtype(np.float64)


def _as_rows(rows: np.ndarray) -> np.ndarray:
    if type(rows) is np.ndarray and rows.ndim == 2 and rows.dtype is _FLOAT64 and rows.shape[1] == MSG_LEN:
        return rows  # what the stations send every tick: nothing to convert
    a = np.asarray(rows, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != MSG_LEN:
        raise ValueError(f"message rows must have shape (n, {MSG_LEN}), got {np.shape(rows)}")
    return a


def _row_error(a: np.ndarray, err: int, first: int = 0) -> ValueError:
    """The one-line error of :func:`~mdteleop.net.rowcodec.encode_rows_kernel`'s code ``err``
    (positive) for rows ``a`` (``first``: the index of ``a[0]`` among the caller's rows)."""
    code, at = err % 4, err // 4
    i, j = divmod(at, MSG_LEN)
    if code == ERR_NON_FINITE:
        return ValueError(f"row {first + i} field {j} is {float(a[i, j])}: non-finite values are not sent")
    if code == ERR_TYPE:
        return ValueError(f"row {first + i} has unknown message type {float(a[i, 0])}")
    return ValueError(f"row {first + i} sequence number {float(a[i, 1])} is not an integer in 0..2^53")


def _encode_rows_into(buf: np.ndarray, rows: np.ndarray) -> int:
    """DATA payload of 1..:data:`MAX_ROWS` rows written to ``buf[0:]`` (uint8, which must hold
    ``1 + len(rows) * MAX_ROW_BYTES`` bytes); returns its length. The one DATA encoder
    (:func:`encode_rows`, and the sealer's reused buffer): the compiled kernel
    :func:`~mdteleop.net.rowcodec.encode_rows_kernel`."""
    a = _as_rows(rows)
    n = a.shape[0]
    if not 1 <= n <= MAX_ROWS:
        raise ValueError(f"{n} rows per datagram not in 1..{MAX_ROWS}")
    off = _encode_kernel(buf, a)
    if off < 0:
        raise _row_error(a, -off)
    if off > MAX_PAYLOAD:
        raise ValueError(f"DATA payload of {off} bytes exceeds {MAX_PAYLOAD}; split the rows")
    return off


def _encode_row(a: np.ndarray, i: int) -> bytes:
    """Wire form of row ``i`` of ``a`` (its head and fields, without the row count) as bytes."""
    buf = np.empty(1 + MAX_ROW_BYTES, np.uint8)
    off = _encode_kernel(buf, a[i : i + 1])
    if off < 0:
        raise _row_error(a[i : i + 1], -off, i)
    return buf[1:off].tobytes()


def encode_rows(rows: np.ndarray) -> bytes:
    """DATA payload of 1..:data:`MAX_ROWS` message rows; ``ValueError`` naming the bad row/field.

    Refused: a wrong shape, an unknown message type, a sequence number that is not a
    non-negative integer, any NaN/Inf, or a payload above :data:`MAX_PAYLOAD` bytes (use
    :func:`split_rows`).
    """
    a = _as_rows(rows)
    buf = np.empty(1 + max(1, a.shape[0]) * MAX_ROW_BYTES, np.uint8)
    return buf[: _encode_rows_into(buf, a)].tobytes()


def split_rows(rows: np.ndarray) -> list[bytes]:
    """DATA payloads for any number of rows, greedily packed in order, each within the size limits."""
    a = _as_rows(rows)
    if len(a) <= MAX_ROWS and len(a) * MAX_ROW_BYTES < MAX_PAYLOAD:  # the usual tick: one datagram, no packing needed
        return [encode_rows(a)] if len(a) else []
    encoded = [_encode_row(a, i) for i in range(len(a))]
    out: list[bytes] = []
    cur: list[bytes] = []
    size = 1
    for e in encoded:
        if cur and (len(cur) == MAX_ROWS or size + len(e) > MAX_PAYLOAD):
            out.append(bytes((len(cur),)) + b"".join(cur))
            cur, size = [], 1
        cur.append(e)
        size += len(e)
    if cur:
        out.append(bytes((len(cur),)) + b"".join(cur))
    return out


def decode_rows(payload: bytes) -> np.ndarray:
    """Message rows of a DATA payload, shape (n, MSG_LEN) float64 (a new, writable array); :class:`DecodeError` if malformed.

    The compiled kernel :func:`~mdteleop.net.rowcodec.decode_rows_kernel` checks and copies
    every row in one call (the Python loop it replaces cost about 1 us per row); its error
    code becomes the one-line message naming the row and field (:func:`_decode_error`)."""
    size = len(payload)
    if size < 1:
        raise _malformed("DATA: empty payload")
    n_rows = payload[0]
    if not 1 <= n_rows <= MAX_ROWS:
        raise _malformed(f"DATA: row count {n_rows} not in 1..{MAX_ROWS}")
    out = _zeros((n_rows, MSG_LEN), _WIRE_F64)  # fields the encoder dropped are +0.0
    err = _decode_kernel(_frombuffer(payload, _U8), out)
    if err:
        raise _decode_error(payload, -err)
    return out


def _decode_error(payload: bytes, err: int) -> DecodeError:
    """The :class:`DecodeError` of :func:`~mdteleop.net.rowcodec.decode_rows_kernel`'s code ``err`` (positive)."""
    code, i, j, off = err % 8, (err >> 3) % 16, (err >> 7) % 16, err >> 11
    size = len(payload)
    if code == DEC_HEAD_TRUNCATED:
        return _malformed(f"DATA: row {i} header truncated at byte {size}")
    if code == DEC_TYPE:
        return _malformed(f"DATA: row {i} has unknown message type {payload[off]}")
    if code == DEC_COUNT:
        return _malformed(f"DATA: row {i} field count {payload[off + 1]} not in 2..{MSG_LEN - 1}")
    if code == DEC_FIELDS_TRUNCATED:
        return _malformed(f"DATA: row {i} fields truncated at byte {size}")
    if code == DEC_NON_FINITE:
        return _malformed(f"DATA: row {i} field {j} is non-finite ({_F64.unpack_from(payload, off)[0]})")
    if code == DEC_SEQ:
        seq = _F64.unpack_from(payload, off)[0]
        return _malformed(f"DATA: row {i} sequence number {seq} is not an integer in 0..2^53")
    return _malformed(f"DATA: {size - off} trailing bytes")


BODY_CLASSES: dict[int, type] = {
    HANDSHAKE: Handshake,
    HANDSHAKE_ACK: HandshakeAck,
    REJECT: Reject,
    CONFIRM: Confirm,
    DATA: Data,
    VIDEO: VideoChunk,
    HEARTBEAT: Heartbeat,
    ARM: Arm,
    BYE: Bye,
    PATH_CHALLENGE: PathChallenge,
    PATH_RESPONSE: PathResponse,
}
Body = Handshake | HandshakeAck | Reject | Confirm | Data | VideoChunk | Heartbeat | Arm | Bye | PathChallenge | PathResponse


def decode_body(kind: int, payload: bytes) -> Body:
    """Parse a (verified) payload of the given kind; :class:`DecodeError` is the only exception raised."""
    cls = BODY_CLASSES.get(kind)
    if cls is None:
        raise _malformed(f"unknown message kind {kind}")
    return cls.decode(bytes(payload))


def encode_body(body: Body) -> tuple[int, bytes]:
    """(kind, payload) of a body object; ``ValueError`` when a field is out of range."""
    cls = type(body)
    if cls not in BODY_CLASSES.values():
        raise TypeError(f"{cls.__name__} is not a protocol body")
    payload = body.encode()
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"{KIND_NAMES[body.KIND]} payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return body.KIND, payload


# ---------------------------------------------------------------------------------------
# sealing and opening


class Packet(NamedTuple):
    """An accepted datagram: header fields and the parsed body (a tuple: one is made per
    datagram received, several per control tick)."""

    kind: int
    flags: int
    role: int
    session_id: int
    counter: int
    body: Body
    size: int  # [bytes] whole datagram


class Sealer:
    """Seals outgoing datagrams of one sender (one role, one session).

    ``session_id`` is a random u32 per instance (``secrets``); ``counter`` starts at
    ``time.time_ns()`` when the instance is made and increases by one per datagram, so the
    nonce (session id, counter) never repeats within an instance, and a later instance
    (a restart) starts above every counter an earlier one could have reached unless the
    wall clock stepped back or more than 10^9 datagrams/s were sent; the random session id
    then still makes a collision a 2^-32 event per pair of instances. ``docs/protocol.md``
    gives the full argument.
    """

    def __init__(self, psk: bytes, role: str | int, *, session_id: int | None = None, counter_start: int | None = None) -> None:
        self.role = _role_code(role)
        self._aead = ChaCha20Poly1305(direction_key(psk, self.role))
        self.session_id = secrets.randbits(32) if session_id is None else int(session_id)
        if not 0 <= self.session_id < 2**32:
            raise ValueError(f"session_id {self.session_id} is not a u32")
        self.counter = time.time_ns() if counter_start is None else int(counter_start)
        if not 0 <= self.counter < 2**64:
            raise ValueError(f"counter_start {self.counter} is not a u64")
        # Every datagram is sealed into this one buffer (header, then ciphertext and tag written
        # by the AEAD in place): no per-datagram concatenation. The AEAD reads the nonce and the
        # associated data through fixed views of the header; the views of the payload, the
        # ciphertext and the whole datagram for each payload length are made once.
        self._dg = bytearray(MAX_DATAGRAM)
        self._pt = bytearray(1 + MAX_ROWS * MAX_ROW_BYTES)  # a DATA payload being encoded (room for MAX_ROWS whole rows)
        self._pt_u8 = np.frombuffer(self._pt, np.uint8)  # the same bytes, as the compiled encoder writes them
        dg = memoryview(self._dg)
        self._dg_view = dg
        self._nonce_view = dg[NONCE_OFFSET:HEADER_LEN]
        self._aad_view = dg[:HEADER_LEN]
        self._views: dict[int, tuple[memoryview, memoryview, memoryview]] = {}  # payload length -> (payload, ciphertext, datagram)
        self._encrypt_into = self._aead.encrypt_into

    def _views_of(self, n: int) -> tuple[memoryview, memoryview, memoryview]:
        v = self._views.get(n)
        if v is None:  # at most MAX_PAYLOAD + 1 entries
            v = self._views[n] = (memoryview(self._pt)[:n], self._dg_view[HEADER_LEN : HEADER_LEN + n + TAG_LEN],
                                  self._dg_view[: HEADER_LEN + n + TAG_LEN])
        return v

    def _seal_into(self, kind: int, payload, flags: int, n: int, views: tuple[memoryview, memoryview, memoryview]) -> memoryview:
        """Seal ``payload`` (``n`` bytes) into the reused buffer; the datagram's view (valid until the next seal)."""
        if kind not in KIND_NAMES:
            raise ValueError(f"unknown message kind {kind}")
        if flags & ~FLAGS_KNOWN:
            raise ValueError(f"unknown flag bits 0x{flags & ~FLAGS_KNOWN:02x}")
        if n > MAX_PAYLOAD:
            raise ValueError(f"payload of {n} bytes exceeds {MAX_PAYLOAD}")
        c = self.counter
        if c >= 2**64 - 1:
            raise RuntimeError("nonce counter exhausted; make a new Sealer")
        _HEADER_PACK_INTO(self._dg, 0, MAGIC, PROTOCOL_VERSION, kind, flags, self.role, 0, self.session_id, c)
        self.counter = c + 1
        self._encrypt_into(self._nonce_view, payload, self._aad_view, views[1])
        return views[2]

    def seal(self, kind: int, payload: bytes, flags: int = 0) -> bytes:
        """One sealed datagram; ``ValueError`` when the kind, flags or size are out of range."""
        n = len(payload)
        return bytes(self._seal_into(kind, payload, flags, n, self._views_of(min(n, MAX_PAYLOAD))))

    def seal_body(self, body: Body, flags: int = 0) -> bytes:
        """Encode and seal a body object (:class:`Data`, :class:`Heartbeat`, ...)."""
        kind, payload = encode_body(body)
        return self.seal(kind, payload, flags)

    def seal_rows(self, rows: np.ndarray, flags: int = 0) -> list[bytes]:
        """DATA datagrams carrying all ``rows`` (as many datagrams as the size limits need)."""
        return [self.seal(DATA, p, flags) for p in split_rows(rows)]

    def seal_rows_view(self, rows: np.ndarray, flags: int = 0) -> memoryview | None:
        """The one DATA datagram carrying ``rows`` (1..:data:`MAX_ROWS` of them, within
        :data:`MAX_PAYLOAD`), encoded and sealed in this sealer's reused buffer: a view that is
        valid until the next datagram is sealed (send it, or copy it, before). None when the
        rows need more than one datagram or none (then :meth:`seal_rows`); ``ValueError`` as
        :func:`encode_rows` for a bad row. Byte for byte what :meth:`seal_rows` returns."""
        n_rows = len(rows)
        if not 1 <= n_rows <= MAX_ROWS or n_rows * MAX_ROW_BYTES >= MAX_PAYLOAD:
            return None
        n = _encode_rows_into(self._pt_u8, rows)
        views = self._views_of(n)
        return self._seal_into(DATA, views[0], flags, n, views)

    def seal_frame(self, frame_id: int, frame: bytes) -> list[bytes]:
        """VIDEO datagrams carrying one frame payload in chunks."""
        return [self.seal(VIDEO, c.encode()) for c in split_frame(frame_id, frame)]


class ReplayWindow:
    """Sliding window over the counters of one sender session (RFC 6479 style bitmap).

    ``check`` is read-only; ``commit`` records an accepted counter. Counters more than
    ``size - 1`` below the highest accepted one are refused as too old.
    """

    __slots__ = ("size", "highest", "bits", "_mask")

    def __init__(self, size: int = REPLAY_WINDOW) -> None:
        if size < 64:
            raise ValueError(f"replay window of {size} is below 64")
        self.size = size
        self.highest = -1
        self.bits = 0  # bit i set: counter (highest - i) was accepted
        self._mask = (1 << size) - 1  # made once: a 1024-bit integer per commit otherwise

    def check(self, counter: int) -> str | None:
        """None if ``counter`` is new, else a one-line reason."""
        if counter > self.highest:
            return None
        back = self.highest - counter
        if back >= self.size:
            return f"counter {counter} is {back} behind the newest {self.highest}, outside the replay window of {self.size}"
        if (self.bits >> back) & 1:
            return f"counter {counter} was already received"
        return None

    def commit(self, counter: int) -> None:
        if counter > self.highest:
            shift = counter - self.highest
            self.bits = ((self.bits << shift) | 1) & self._mask if shift < self.size else 1
            self.highest = counter
        else:
            self.bits |= 1 << (self.highest - counter)

    def state(self) -> tuple[int, int]:
        return self.highest, self.bits


@dataclass
class _Session:
    window: ReplayWindow
    last_used: int = 0
    pinned: bool = False


class Opener:
    """Verifies and decodes datagrams from the peer of ``role`` (the receiver's own role).

    Keeps one :class:`ReplayWindow` per sender session: at most ``max_sessions`` unpinned
    ones (least recently accepted evicted first) plus any pinned with :meth:`pin` (the link
    pins its established peer, so injected old sessions cannot evict its window).
    """

    def __init__(self, psk: bytes, role: str | int, *, window: int = REPLAY_WINDOW, max_sessions: int = MAX_SESSIONS) -> None:
        self.role = _role_code(role)
        self.peer_role = peer_role(self.role)
        self._aead = ChaCha20Poly1305(direction_key(psk, self.peer_role))
        self._window_size = window
        ReplayWindow(window)  # validates the size
        if max_sessions < 1:
            raise ValueError(f"max_sessions {max_sessions} is below 1")
        self._max_sessions = max_sessions
        self._sessions: dict[int, _Session] = {}
        self._use = 0
        self._decrypt = self._aead.decrypt
        # open_data: header bytes 0..7 of a DATA datagram of the peer (with or without
        # FLAG_REPEAT) as one u64, so that one comparison checks magic, version, kind, flags,
        # role and the reserved field; and the views of the receive buffer it reads
        self._data_h0 = tuple(_DATA_HEAD.unpack(HEADER.pack(MAGIC, PROTOCOL_VERSION, DATA, f, self.peer_role, 0, 0, 0))[0]
                              for f in (0, FLAG_REPEAT))
        self._rx_buf: memoryview | None = None
        self._rx_ct: dict[int, memoryview] = {}
        self._rx_nonce = self._rx_aad = None

    def open(self, datagram: bytes, *, commit: bool = True) -> Packet:
        """The accepted :class:`Packet`; :class:`DecodeError` for anything refused (state unchanged then).

        ``commit=False`` verifies only (size, header, replay window read-only, tag, payload)
        and records nothing: the caller decides whether to act on the datagram and then calls
        :meth:`commit` (the link does, so that a raced copy from an unvalidated address does
        not turn the genuine copy into a replay)."""
        try:
            return self._open(datagram, commit)
        except DecodeError:
            raise
        except Exception as e:  # defence in depth: the contract is DecodeError only
            raise DecodeError("malformed", f"malformed datagram ({type(e).__name__}: {e})") from None

    def open_data(self, buf: memoryview, n: int, session: int) -> np.ndarray | None:
        """The rows of the DATA datagram ``buf[:n]`` of sender session ``session``, accepted and
        recorded in its replay window: the control stream's path, with no :class:`Packet` or
        :class:`Data` object. None when the datagram is anything else (another kind, session,
        version, flags or size, or a session not yet in a window: the first datagram of a
        session is a handshake); then :meth:`open` decides. :class:`DecodeError` when it is
        refused, with the reasons and messages of :meth:`open` (state unchanged then).

        ``buf`` is a view of the caller's receive buffer, the same one every call: the views of
        it that the AEAD reads are made once (per datagram length, at most :data:`MAX_DATAGRAM`).
        The checks are those of :meth:`open` followed by :meth:`commit`, in the same order."""
        h0, s, counter = _DATA_HEAD_UNPACK_FROM(buf, 0)
        if s != session or (h0 != self._data_h0[0] and h0 != self._data_h0[1]) or not OVERHEAD <= n <= MAX_DATAGRAM:
            return None
        sess = self._sessions.get(s)
        if sess is None:
            return None
        why = sess.window.check(counter)
        if why is not None:
            raise DecodeError("replay", f"session {s:08x}: {why}")
        if buf is not self._rx_buf:
            self._rx_buf, self._rx_ct = buf, {}
            self._rx_nonce, self._rx_aad = buf[NONCE_OFFSET:HEADER_LEN], buf[:HEADER_LEN]
        ct = self._rx_ct.get(n)
        if ct is None:
            ct = self._rx_ct[n] = buf[HEADER_LEN:n]
        try:
            rows = decode_rows(self._decrypt(self._rx_nonce, ct, self._rx_aad))
        except InvalidTag:
            raise _bad_tag(DATA, s, counter) from None
        except DecodeError:
            raise
        except Exception as e:  # defence in depth, as in open()
            raise DecodeError("malformed", f"malformed datagram ({type(e).__name__}: {e})") from None
        self._commit(s, counter, sess)
        return rows

    def commit(self, pkt: Packet) -> str | None:
        """Record a verified packet's counter in its session's window; None when it was new, else
        the reason it is now a replay (another copy was committed since it was verified)."""
        session, counter = pkt.session_id, pkt.counter
        sess = self._sessions.get(session)
        if sess is None:
            self._commit(session, counter)
            return None
        why = sess.window.check(counter)
        if why is not None:
            return f"session {session:08x}: {why}"
        self._commit(session, counter, sess)
        return None

    def seen(self, pkt: Packet) -> str | None:
        """Why a verified packet is a replay now (its counter was committed, or fell out of the
        window, since it was verified), else None; read only."""
        sess = self._sessions.get(pkt.session_id)
        if sess is None:
            return None
        why = sess.window.check(pkt.counter)
        return None if why is None else f"session {pkt.session_id:08x}: {why}"

    def highest(self, session_id: int) -> int:
        """The highest counter committed for ``session_id`` (-1: none)."""
        sess = self._sessions.get(session_id)
        return -1 if sess is None else sess.window.highest

    def _open(self, datagram: bytes, commit: bool = True) -> Packet:
        if not isinstance(datagram, (bytes, bytearray, memoryview)):
            raise _malformed(f"datagram of type {type(datagram).__name__} is not bytes")
        # a memoryview (the endpoint's receive buffer): the AEAD reads the header, nonce and
        # ciphertext through views of it, no copy of the datagram is made; what it returns
        # (the plaintext) is new bytes, so nothing parsed refers to the reused buffer
        data = datagram if type(datagram) is memoryview else memoryview(datagram)
        if data.itemsize != 1 or not data.c_contiguous:  # byte offsets below: one flat byte view
            data = memoryview(data.tobytes())
        n = data.nbytes
        if n > MAX_DATAGRAM:
            raise DecodeError("too_big", f"datagram of {n} bytes exceeds {MAX_DATAGRAM}")
        if n < OVERHEAD:
            raise _malformed(f"datagram of {n} bytes is shorter than the {OVERHEAD}-byte header and tag")
        magic, version, kind, flags, role, reserved, session, counter = _HEADER_UNPACK_FROM(data, 0)
        if (magic != MAGIC or version != PROTOCOL_VERSION or kind not in KIND_NAMES or flags & ~FLAGS_KNOWN
                or role != self.peer_role or reserved != 0):
            self._header_error(magic, version, kind, flags, role, reserved)  # raises the first check that fails
        sess = self._sessions.get(session)
        if sess is not None:
            why = sess.window.check(counter)
            if why is not None:
                raise DecodeError("replay", f"session {session:08x}: {why}")
        try:
            payload = self._aead.decrypt(data[NONCE_OFFSET:HEADER_LEN], data[HEADER_LEN:], data[:HEADER_LEN])
        except InvalidTag:
            raise _bad_tag(kind, session, counter) from None
        body = Data(decode_rows(payload)) if kind == DATA else decode_body(kind, payload)
        if commit:
            self._commit(session, counter)
        return Packet(kind, flags, role, session, counter, body, n)

    def _header_error(self, magic: bytes, version: int, kind: int, flags: int, role: int, reserved: int) -> None:
        """Raise the :class:`DecodeError` of a header that failed a check (in the order checked)."""
        if magic != MAGIC:
            raise _malformed(f"bad magic {magic!r}")
        if version != PROTOCOL_VERSION:
            raise DecodeError("version", f"protocol version {version} is not supported (this build speaks {PROTOCOL_VERSION})")
        if kind not in KIND_NAMES:
            raise _malformed(f"unknown message kind {kind}")
        if flags & ~FLAGS_KNOWN:
            raise _malformed(f"unknown flag bits 0x{flags & ~FLAGS_KNOWN:02x}")
        if role != self.peer_role:
            raise _malformed(f"sender role {ROLE_NAMES.get(role, role)} is not the expected peer {ROLE_NAMES[self.peer_role]}")
        raise _malformed(f"reserved header field is {reserved}, expected 0")

    def _commit(self, session: int, counter: int, sess: _Session | None = None) -> None:
        """Record ``counter`` in the window of ``session`` (``sess``: its entry, already looked up)."""
        self._use += 1
        if sess is None:
            sess = self._sessions.get(session)
        if sess is None:
            unpinned = [k for k, s in self._sessions.items() if not s.pinned]
            if len(unpinned) >= self._max_sessions:
                oldest = min(unpinned, key=lambda k: self._sessions[k].last_used)
                del self._sessions[oldest]
            sess = self._sessions[session] = _Session(ReplayWindow(self._window_size))
        sess.window.commit(counter)
        sess.last_used = self._use

    def pin(self, session_id: int) -> None:
        """Keep the window of ``session_id`` (already accepted at least once) from eviction."""
        sess = self._sessions.get(session_id)
        if sess is None:
            raise KeyError(f"session {session_id:08x} has no accepted datagram")
        sess.pinned = True

    def unpin(self, session_id: int) -> None:
        """Let the window of ``session_id`` be evicted again (no-op for unknown sessions)."""
        sess = self._sessions.get(session_id)
        if sess is not None:
            sess.pinned = False

    def window_state(self) -> dict[int, tuple[int, int, bool]]:
        """Snapshot {session id: (highest counter, bitmap, pinned)} for tests and diagnostics."""
        return {k: (*s.window.state(), s.pinned) for k, s in self._sessions.items()}


def _bad_tag(kind: int, session: int, counter: int) -> DecodeError:
    return DecodeError("bad_tag", f"authentication tag of {KIND_NAMES[kind]} datagram (session {session:08x}, "
                       f"counter {counter}) does not verify")


def nonce_of(datagram: bytes) -> bytes:
    """The 12-byte AEAD nonce of a sealed datagram (session id || counter, as on the wire)."""
    if len(datagram) < HEADER_LEN:
        raise ValueError(f"datagram of {len(datagram)} bytes has no complete header")
    return bytes(datagram[NONCE_OFFSET:HEADER_LEN])


# ---------------------------------------------------------------------------------------
# video reassembly


@dataclass
class _Partial:
    count: int
    frame_len: int
    first_s: float
    chunks: dict[int, bytes] = field(default_factory=dict)


@dataclass
class ReassemblyCounters:
    completed: int = 0
    dropped_timeout: int = 0  # incomplete after timeout_s
    dropped_stale: int = 0  # frame id not newer than the last completed one
    dropped_inconsistent: int = 0  # chunks disagree on count/length or lengths do not add up
    dropped_overflow: int = 0  # more than max_frames incomplete frames at once
    duplicate_chunks: int = 0


class Reassembler:
    """Reassembles VIDEO chunks of one sender session into frames.

    Only frames newer than the last completed one are kept (the OP shows the newest
    frame). An incomplete frame is dropped ``timeout_s`` [s] after its first chunk, or when
    more than ``max_frames`` are incomplete at once (oldest first). A chunk from another
    session resets the state (the sender restarted and its frame ids start over).
    """

    def __init__(self, timeout_s: float = 0.5, max_frames: int = 8) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s {timeout_s} must be > 0")
        if max_frames < 1:
            raise ValueError(f"max_frames {max_frames} is below 1")
        self.timeout_s = timeout_s
        self.max_frames = max_frames
        self.counters = ReassemblyCounters()
        self._session: int | None = None
        self._last_done = -1
        self._partials: dict[int, _Partial] = {}

    def reset(self) -> None:
        self.counters.dropped_timeout += len(self._partials)
        self._partials.clear()
        self._last_done = -1
        self._session = None

    def expire(self, now_s: float) -> int:
        """Drop frames incomplete for longer than ``timeout_s``; returns how many were dropped."""
        old = [fid for fid, p in self._partials.items() if now_s - p.first_s > self.timeout_s]
        for fid in old:
            del self._partials[fid]
        self.counters.dropped_timeout += len(old)
        return len(old)

    def add(self, chunk: VideoChunk, now_s: float, session_id: int = 0) -> tuple[int, bytes] | None:
        """Add a chunk received at ``now_s`` [s]; returns (frame id, frame bytes) when a frame completes."""
        if session_id != self._session:
            if self._session is not None:
                self.reset()
            self._session = session_id
        self.expire(now_s)
        fid = chunk.frame_id
        if fid <= self._last_done:
            self.counters.dropped_stale += 1
            return None
        p = self._partials.get(fid)
        if p is None:
            if len(self._partials) >= self.max_frames:
                oldest = min(self._partials)
                del self._partials[oldest]
                self.counters.dropped_overflow += 1
            p = self._partials[fid] = _Partial(chunk.count, chunk.frame_len, now_s)
        elif p.count != chunk.count or p.frame_len != chunk.frame_len:
            del self._partials[fid]
            self.counters.dropped_inconsistent += 1
            return None
        if chunk.index in p.chunks:
            self.counters.duplicate_chunks += 1
            return None
        p.chunks[chunk.index] = chunk.data
        if len(p.chunks) < p.count:
            return None
        del self._partials[fid]
        frame = b"".join(p.chunks[i] for i in range(p.count))
        if len(frame) != p.frame_len:
            self.counters.dropped_inconsistent += 1
            return None
        for old in [k for k in self._partials if k < fid]:
            del self._partials[old]
            self.counters.dropped_stale += 1
        self._last_done = fid
        self.counters.completed += 1
        return fid, frame

    @property
    def pending(self) -> int:
        """Number of incomplete frames held."""
        return len(self._partials)


def constant_time_equal(a: bytes, b: bytes) -> bool:
    """Compare two nonces without leaking where they differ."""
    return hmac.compare_digest(bytes(a), bytes(b))
