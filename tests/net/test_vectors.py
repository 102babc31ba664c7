"""Known-answer vectors of the wire format (``docs/protocol.md``): fixed key, session id and counter.

Version 3's vectors were generated when the protocol moved to AES-256-GCM (version 2's
ChaCha20-Poly1305 datagrams differ in every byte after the header); version 2's are what the
version-2 build sealed, byte for byte, and pin the codec this build keeps to refuse such a
peer. A change of any of them is a change of the wire format: a new protocol version.
"""

from __future__ import annotations

import pytest
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM, ChaCha20Poly1305
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from mdteleop.core.messages import Command
from mdteleop.net import protocol as P

KEY = bytes(range(32))
SESSION, COUNTER = 0x01020304, 0x1122334455667788
HEARTBEAT = P.Heartbeat(1.0, -1.0, 0.0)  # sealed at COUNTER
COMMAND = Command(7, 0.5, (0.01, 0.02, 0.1), (0.0, 0.0, -0.2), (0.0, 0.0, 1.0)).to_row()  # sealed at COUNTER + 1

VECTORS = {
    3: ("4d44030700010000040302018877665544332211508305ae3c94f069c5699b19907cdc46e379c0140b6ac73368765fb077d8ac57579a21ddca8f173c",
        "4d44030500010000040302018977665544332211286880d4e76d923ee2562a4e0cd6b4ec77c9c04359f782fc69abdbf30203984abbb1ca38651d85"
        "fb9e7814385bf6bd809da030a132b53070224f1d03215e3ce6381aac0bb4d82d53fe1e923f48f7c564c4d9a87ade4a62db56fc70a75d982e5b0caf"
        "cf91649e5c33aeb449"),
    2: ("4d4402070001000004030201887766554433221119f8ec61523bd0607850e381960a0b5b4f0896bea5884f1ad661fbc8c7c6a5e22eed9ddfdd7f1025",
        "4d440205000100000403020189776655443322116bfcc0b9e0d3f964aecc9938c7a715af7b9f424066ee278faaba414c383221f5e3687d99e324f6"
        "9f89cbf895950ed52665169e07e3c9c15bd357e5105b500f68beba8a09d07cb1a9d6bff329a3b453413de71a925520f25280a1ff467798094142ce"
        "cf4dbd9160029c8f26"),
}
# the documented construction, independent of protocol.py: HKDF label and AEAD per version
DOCUMENTED = {3: (b"mdteleop v3 sender op", AESGCM), 2: (b"mdteleop v1 sender op", ChaCha20Poly1305)}


@pytest.mark.parametrize("version", [3, 2])
def test_sealer_produces_the_vectors(version):
    s = P.Sealer(KEY, "op", session_id=SESSION, counter_start=COUNTER, version=version)
    hb, data = VECTORS[version]
    assert s.seal_body(HEARTBEAT).hex() == hb
    assert s.seal_rows(COMMAND)[0].hex() == data


@pytest.mark.parametrize("version", [3, 2])
def test_the_vectors_follow_the_documented_construction(version):
    """Header as AAD, header bytes 8..19 as nonce, key HKDF-SHA256(psk, salt, label || role)."""
    label, aead = DOCUMENTED[version]
    key = HKDF(algorithm=hashes.SHA256(), length=32, salt=b"mdteleop protocol v1", info=label).derive(KEY)
    for i, (vector, payload) in enumerate(zip(VECTORS[version], (HEARTBEAT.encode(), P.encode_rows(COMMAND)))):
        d = bytes.fromhex(vector)
        header = P.HEADER.pack(P.MAGIC, version, (P.HEARTBEAT, P.DATA)[i], 0, P.ROLE_OP, 0, SESSION, COUNTER + i)
        assert d[:20] == header
        assert aead(key).encrypt(header[8:20], payload, header) == d[20:]


def test_the_vectors_open_only_with_their_version():
    for version, (hb, data) in VECTORS.items():
        o = P.Opener(KEY, "top", version=version)
        assert o.open(bytes.fromhex(hb)).body == HEARTBEAT
        assert (o.open(bytes.fromhex(data)).body.rows[0] == COMMAND).all()
        other = P.Opener(KEY, "top", version=5 - version)
        with pytest.raises(P.DecodeError, match=f"protocol version {version} is not supported") as e:
            other.open(bytes.fromhex(hb))
        assert e.value.reason == "version"
