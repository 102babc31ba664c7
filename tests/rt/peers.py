"""Scripted peers for the in-process runtime tests: a hand-driven OP or TOP link on loopback."""

from __future__ import annotations

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.core.messages import Command, Telemetry
from mdteleop.net.link import Link, LinkConfig
from mdteleop.net.udp import UdpEndpoint
from mdteleop.rt.devices import Display, HapticDevice
from mdteleop.rt.session import SessionPolicy, op_link_config
from mdteleop.stations import top as TOPS

KEY = bytes(range(32))
LOOPBACK = "127.0.0.1"


def _record(ep: UdpEndpoint) -> list[bytes]:
    """Keep a copy of every datagram ``ep`` sends."""
    sent: list[bytes] = []
    orig = ep.send_datagram

    def send(datagram: bytes, addr=None) -> bool:
        sent.append(bytes(datagram))
        return orig(datagram, addr)

    ep.send_datagram = send
    return sent


class ScriptedOp:
    """An OP link (handshake, heartbeats) whose commands the test writes by hand."""

    def __init__(self, sc: Scenario, top_addr) -> None:
        self.ep = UdpEndpoint(f"{LOOPBACK}:0", KEY, "op", peer=top_addr)
        self.link = Link(self.ep, op_link_config(sc))
        self.sent = _record(self.ep)
        self.seq = 0
        self.inbox: list[np.ndarray] = []

    def command(self, t_s: float, x=(0.0, 0.0, 0.1), arm: bool = False, t_send_s: float | None = None) -> None:
        self.seq += 1
        row = Command(self.seq, t_s if t_send_s is None else t_send_s, x, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), arm=arm).to_row()
        self.link.send_rows(row)

    def service(self) -> None:
        ib = self.link.service()
        if len(ib.rows):
            self.inbox.append(ib.rows)

    def close(self) -> None:
        self.ep.close()


class ScriptedTop:
    """A TOP link that answers with hand-written telemetry echoing the newest command."""

    def __init__(self, sc: Scenario, pinned: dict | None = None) -> None:
        self.ep = UdpEndpoint(f"{LOOPBACK}:0", KEY, "top")
        # accepts any session the OP proposes, unless it pins values the way `mdteleop top` flags do
        policy = SessionPolicy(sc.rate_hz, pinned=pinned) if pinned else None
        self.link = Link(self.ep, LinkConfig(rate_hz=sc.rate_hz), accept_session=policy.judge if policy else None)
        self.sent = _record(self.ep)
        self.seq = 0
        self.status = TOPS.TOP_STOPPED
        self.talk = True
        self.last_cmd: np.ndarray | None = None
        self.arms: list[int] = []
        self.cmds: list[np.ndarray] = []

    def service(self, t_s: float) -> None:
        ib = self.link.service()
        self.arms += [a.request_id for a in ib.arms]
        for r in ib.rows:
            if int(r[M.F_TYPE]) == M.MSG_COMMAND:
                self.last_cmd = r
                self.cmds.append(r)
                if r[M.C_ARM] != 0 and self.arms and self.status == TOPS.TOP_STOPPED:
                    self.status = TOPS.TOP_RUNNING
        if self.talk and self.link.established:
            c = self.last_cmd
            self.seq += 1
            echo = (int(c[M.F_SEQ]), float(c[M.F_T_SEND])) if c is not None else (-1, 0.0)
            self.link.send_rows(Telemetry(self.seq, t_s, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0), echo[0], echo[1], 0.0,
                                          self.status).to_row())

    def send(self, row: np.ndarray) -> None:
        self.link.send_rows(row)

    def close(self) -> None:
        self.ep.close()


class FixedDevice(HapticDevice):
    """A device held at a fixed position (or NaN), recording the forces it is given."""

    name = "fixed"

    def __init__(self, x=(0.0, 0.0, 0.1), f_max: float = 10.0) -> None:
        self.x = x
        self.max_force_n = f_max
        self.forces: list[tuple[float, float, float]] = []
        self.displays: list[Display] = []
        self.press = False

    def read(self):
        return self.x, (0.0, 0.0, 0.0)

    def output(self, t_s, force_n, display) -> None:
        self.forces.append(tuple(force_n))
        self.displays.append(display)

    def forces_off(self) -> None:
        self.forces.append((0.0, 0.0, 0.0))
        self.off_calls = getattr(self, "off_calls", 0) + 1

    def arm_pressed(self) -> bool:
        p, self.press = self.press, False
        return p
