"""Known-answer vectors of the wire format (``docs/protocol.md``): fixed key, session id and counter.

The vectors are what this build seals, byte for byte, and follow the documented
construction independently of :mod:`mdteleop.net.protocol`. A change of either vector is a
change of the wire format: a new protocol version.
"""

from __future__ import annotations

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from mdteleop.core.messages import Command
from mdteleop.net import protocol as P

KEY = bytes(range(32))
SESSION, COUNTER = 0x01020304, 0x1122334455667788
HEARTBEAT = P.Heartbeat(1.0, -1.0, 0.0)  # sealed at COUNTER
COMMAND = Command(7, 0.5, (0.01, 0.02, 0.1), (0.0, 0.0, -0.2), (0.0, 0.0, 1.0)).to_row()  # sealed at COUNTER + 1

VECTORS = (
    "4d4402070001000004030201887766554433221119f8ec61523bd0607850e381960a0b5b4f0896bea5884f1ad661fbc8c7c6a5e22eed9ddfdd7f1025",
    "4d440205000100000403020189776655443322116bfcc0b9e0d3f964aecc9938c7a715af7b9f424066ee278faaba414c383221f5e3687d99e324f6"
    "9f89cbf895950ed52665169e07e3c9c15bd357e5105b500f68beba8a09d07cb1a9d6bff329a3b453413de71a925520f25280a1ff467798094142ce"
    "cf4dbd9160029c8f26",
)


def test_sealer_produces_the_vectors():
    s = P.Sealer(KEY, "op", session_id=SESSION, counter_start=COUNTER)
    assert s.seal_body(HEARTBEAT).hex() == VECTORS[0]
    assert s.seal_rows(COMMAND)[0].hex() == VECTORS[1]


def test_the_vectors_follow_the_documented_construction():
    """Header as AAD, header bytes 8..19 as nonce, key HKDF-SHA256(psk, salt, label || role)."""
    key = HKDF(algorithm=hashes.SHA256(), length=32, salt=b"mdteleop protocol v1",
               info=b"mdteleop v1 sender op").derive(KEY)
    for i, (vector, payload) in enumerate(zip(VECTORS, (HEARTBEAT.encode(), P.encode_rows(COMMAND)))):
        d = bytes.fromhex(vector)
        header = P.HEADER.pack(P.MAGIC, P.PROTOCOL_VERSION, (P.HEARTBEAT, P.DATA)[i], 0, P.ROLE_OP, 0, SESSION, COUNTER + i)
        assert d[:20] == header
        assert ChaCha20Poly1305(key).encrypt(header[8:20], payload, header) == d[20:]


def test_the_vectors_open():
    o = P.Opener(KEY, "top")
    assert o.open(bytes.fromhex(VECTORS[0])).body == HEARTBEAT
    assert (o.open(bytes.fromhex(VECTORS[1])).body.rows[0] == COMMAND).all()
