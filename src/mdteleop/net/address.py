"""UDP addresses: ``HOST:PORT`` text to a (host, port) pair.

Apart from :mod:`mdteleop.net.udp` so that the relay, which forwards datagrams without
opening them, starts without importing the wire protocol (numpy, numba's row codec, the
cipher): about 0.7 s less CPU at its start.
"""

from __future__ import annotations

Address = tuple[str, int]


def parse_hostport(text: str | Address, *, what: str = "address") -> Address:
    """``"HOST:PORT"`` (IPv6 as ``"[::1]:PORT"``) or a (host, port) tuple -> (host, port).

    ``ValueError`` naming the bad value when the port is missing or not in 0..65535.
    """
    if isinstance(text, tuple):
        host, port = text
    else:
        s = str(text).strip()
        if s.startswith("["):
            host, sep, rest = s[1:].partition("]")
            if not sep or not rest.startswith(":"):
                raise ValueError(f"{what} {text!r} is not [HOST]:PORT")
            port_s = rest[1:]
        else:
            host, sep, port_s = s.rpartition(":")
            if not sep:
                raise ValueError(f"{what} {text!r} is not HOST:PORT")
        try:
            port = int(port_s)
        except ValueError:
            raise ValueError(f"{what} {text!r}: port {port_s!r} is not a number") from None
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"{what} {text!r}: port {port} not in 0..65535")
    return (host or "0.0.0.0"), port
