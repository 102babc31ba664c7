"""The channel between the OP's control loop and the console server process.

The OP loop must never wait for the console (SPEC §9): the two talk over a Unix
``SOCK_SEQPACKET`` socket pair (message boundaries kept, in order, connection-oriented so
either side sees the other end close). The loop's end is non-blocking and bounded:

* **OP -> console** (:class:`OpConsoleFeed`, called in the loop's thread): a fixed-size
  binary *state* message at most every ``publish_every`` ticks (250 Hz at 1 kHz), and at
  once when a new video frame is displayed; image frames (JPEG from the TOP's camera) in
  parts of at most :data:`PART_BYTES`; events and the final result as small JSON messages.
  A send that would block is dropped and counted (``dropped``), never retried: the kernel
  buffer of the pair is the only queue, and the console keeps only the newest state and
  frame it finds (latest wins). A frame whose first part is dropped is skipped whole.
* **console -> OP** (:meth:`OpConsoleFeed.poll`, once per tick): pointer targets, key
  velocities, re-arm and end-of-trial requests and the controller heartbeat, at most
  :data:`MAX_INPUTS_PER_TICK` messages per tick; the newest pointer message wins. The
  console server has validated and rate-limited everything it forwards; this side checks
  again (finite, sizes) and counts what it refuses.

Times are wall-clock seconds (``time.time()``, CLOCK_REALTIME) where the name ends in
``_wall``: capture -> display latency compares clocks of different processes (and, for a
TOP on another machine, of different hosts; see ``docs/console.md``).
"""

from __future__ import annotations

import functools
import json
import math
import socket
import struct
import time
from dataclasses import dataclass, field

VERSION = 1
PART_BYTES = 32768  # [bytes] image frame bytes per feed message (SEQPACKET messages must fit the socket buffer)
SOCKET_BUFFER = 1 << 20  # [bytes] requested send/receive buffer of each end (the kernel caps it at wmem_max)
MAX_INPUTS_PER_TICK = 32  # console -> OP messages handled per control tick at most (the rest wait for the next)
MAX_JSON_BYTES = 16384  # events and results larger than this are cut (the loop never sends big JSON)

# message types (first byte)
T_HELLO = b"H"  # OP -> console, JSON: the station's configuration (once, at start)
T_STATE = b"S"  # OP -> console, binary state (STATE)
T_IMAGE = b"I"  # OP -> console, one part of an image frame (IMAGE_HEAD + bytes)
T_EVENT = b"E"  # OP -> console, JSON event {kind, text, t_s}
T_RESULT = b"R"  # OP -> console, JSON final result of the trial
T_POINTER = b"P"  # console -> OP, pointer target / key velocity (POINTER)
T_ARM = b"A"  # console -> OP, the operator asks for a re-arm (ARM)
T_CONTROL = b"C"  # console -> OP, controller present or not (CONTROL), sent on change and as a heartbeat
T_END = b"X"  # console -> OP, the operator ends the trial

PHASE_NAMES = ("connecting", "arming", "running", "settling", "done", "failed")
LINK_STATES = ("connecting", "established", "peer_lost", "rejected", "closed")  # net.link.LinkState values
_LINK_CODE = {n: i for i, n in enumerate(LINK_STATES)}

# flags of the state message
SF_STALE, SF_IN_CONTACT, SF_VIDEO_CONTACT, SF_CELL_MEASURED, SF_PLANE_VALID, SF_ARM_PENDING, SF_STARTED = (
    1 << i for i in range(7))

STATE = struct.Struct(
    "<cBBBBBH"  # type, version, phase, link state, top status (255 unknown), flags, pad
    "II"  # publish sequence number, loop missed ticks
    "Q"  # loop ticks
    "ddd"  # t_wall, t_station_s, t_trial_s (NaN before the trial)
    "3d3d3d"  # master position [m], velocity [m/s], force rendered [N]
    "d"  # largest |F| [N] since the previous state message (peaks between messages)
    "dddd"  # sigma [m], delay estimate [s], stiffness rendered [N/m], penetration [m]
    "3dd"  # slave position [m] and measured contact force [N] from telemetry
    "d3ddd"  # displayed video frame: sequence, slave position [m], depth [m], capture time (wall) [s]
    "d"  # when the OP received that frame (wall) [s]
    "3dd"  # estimated plane normal, offset d [m]
    "dd"  # passivity energy [J], largest model jump [N] since the previous message
    "d"  # largest loop period jitter so far [us]
)
STATE_FIELDS = (
    "type", "version", "phase", "link_state", "top_status", "flags", "pad",
    "seq", "missed", "ticks", "t_wall", "t_station_s", "t_trial_s",
    "xm_x", "xm_y", "xm_z", "vm_x", "vm_y", "vm_z", "f_x", "f_y", "f_z", "f_peak_n",
    "sigma_m", "delay_est_s", "k_n_per_m", "pen_m",
    "xs_x", "xs_y", "xs_z", "fe_n",
    "video_seq", "video_x", "video_y", "video_z", "video_depth_m", "video_t_capture_wall",
    "video_t_recv_wall",
    "plane_nx", "plane_ny", "plane_nz", "plane_d_m", "energy_j", "jump_n", "jitter_max_us",
)
IMAGE_HEAD = struct.Struct("<cBHHId")  # type, version, part index, part count, frame id, OP receive time (wall) [s]
POINTER = struct.Struct("<cBBxI3d3d")  # type, version, flags (POINTER_*), seq, target [m], key velocity [m/s]
POINTER_DRAG, POINTER_KEYS = 1, 2
ARM = struct.Struct("<cxxxI")  # type, request counter (increases per operator action)
CONTROL = struct.Struct("<cB")  # type, controller present (1) or not (0)


@functools.cache
def _op_layout():
    """(index of each field of the OP station's state tuple, ``core.messages``), for the loop's end.

    Imported on first use, not with this module: the console process reads the feed without
    the OP's numeric stack (numpy, numba, the MCAP log): its start-up took 0.56 s of CPU with
    them, 0.24 s without, on the same cores and just as the OP's loop starts."""
    from mdteleop.core import messages as M
    from mdteleop.stations import op as OPS

    return {n: i for i, n in enumerate(OPS.OP_STATE.names)}, M


def socket_pair() -> tuple[socket.socket, socket.socket]:
    """(OP end, console end) of a new feed; the OP end is non-blocking."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for s in (a, b):
        for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
            try:
                s.setsockopt(socket.SOL_SOCKET, opt, SOCKET_BUFFER)
            except OSError:  # pragma: no cover - a kernel that refuses: its default stays
                pass
    a.setblocking(False)
    return a, b


def encode_json(kind: bytes, obj: dict) -> bytes:
    """A JSON message of type ``kind`` (compact, at most :data:`MAX_JSON_BYTES`)."""
    data = json.dumps(obj, separators=(",", ":"), allow_nan=False, default=float).encode()
    if len(data) > MAX_JSON_BYTES:
        data = json.dumps({"truncated": True, "kind": obj.get("kind")}).encode()
    return kind + data


@dataclass
class PointerInput:
    """The newest operator input from the console, as the OP's pointer device reads it.

    ``target_m`` the absolute handle target [m] (world frame) of a drag; ``velocity_m_per_s``
    the constant velocity of held arrow keys [m/s]; ``seq`` increases with every pointer
    message; ``t_recv_s`` when the OP received it (monotonic) [s]; ``connected`` a controlling
    page is present (False also when the console is silent for :attr:`OpConsoleFeed.silence_s`).
    """

    seq: int = 0
    dragging: bool = False
    keys: bool = False
    target_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    velocity_m_per_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    t_recv_s: float = -math.inf
    connected: bool = False
    epoch: int = 0  # increases each time control is gained or lost


@dataclass
class FeedCounters:
    states_sent: int = 0
    frames_sent: int = 0
    dropped: int = 0  # messages not sent because the console's buffer was full
    frames_skipped: int = 0  # image frames not sent (first part dropped, or the feed closed)
    inputs: int = 0  # console -> OP messages received
    inputs_refused: int = 0  # malformed, non-finite or unknown (never reach the device)
    closed_at_s: float | None = None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class _Peaks:
    f_n: float = 0.0
    jump_n: float = 0.0


class OpConsoleFeed:
    """The OP loop's end of the console feed; see the module docstring.

    ``sock`` the OP end of :func:`socket_pair`; ``publish_every`` ticks between state
    messages (at least 1); ``silence_s`` [s] after which a console that sent nothing (no
    heartbeat) counts as disconnected. Every method is non-blocking and never raises on a
    console that is slow, gone or sending garbage.
    """

    def __init__(self, sock: socket.socket, *, publish_every: int = 4, silence_s: float = 0.5,
                 clock=time.monotonic, wall=time.time) -> None:
        if publish_every < 1:
            raise ValueError(f"publish_every={publish_every} must be >= 1")
        if not silence_s > 0:
            raise ValueError(f"silence_s={silence_s} must be > 0")
        self.sock = sock
        sock.setblocking(False)
        self.publish_every = int(publish_every)
        self.silence_s = float(silence_s)
        self.clock = clock
        self.wall = wall
        self.counters = FeedCounters()
        self.pointer = PointerInput()
        self.arm_requests = 0  # re-arm requests received and not yet taken
        self.end_requested = False
        self.closed = False
        self._seq = 0
        self._arm_seen = 0
        self._last_heard_s = -math.inf
        self._peaks = _Peaks()
        self._video_seq = -1.0
        self._video_wall = 0.0
        self._video_recv = 0.0
        self._frame_id = 0
        self._i, self._M = _op_layout()
        self._vseq_i = self._i["video_seq"]

    # ---- OP -> console

    def _send(self, data: bytes) -> bool:
        if self.closed:
            return False
        try:
            self.sock.send(data)
            return True
        except BlockingIOError:
            self.counters.dropped += 1
        except OSError:  # the console process is gone: stop trying (the loop goes on)
            self._close()
        return False

    def _close(self) -> None:
        if not self.closed:
            self.closed = True
            self.counters.closed_at_s = self.clock()
            self.pointer.connected = False
            self.pointer.epoch += 1

    def hello(self, info: dict) -> None:
        """The station's configuration (JSON-safe dict), sent once before the loop starts."""
        self._send(encode_json(T_HELLO, info))

    def event(self, kind: str, text: str, t_s: float | None = None) -> None:
        self._send(encode_json(T_EVENT, {"kind": kind, "text": text, "t_wall": self.wall(),
                                         "t_s": None if t_s is None or not math.isfinite(t_s) else t_s}))

    def result(self, payload: dict) -> None:
        self._send(encode_json(T_RESULT, payload))

    def publish_runtime(self, rt, k: int, t_s: float, t_trial_s: float, x, v, f, s: tuple, rows, frames) -> None:
        """Called by :class:`~mdteleop.rt.op.OpRuntime` once per tick after the force was rendered:
        sends a state message every ``publish_every`` ticks or when a new video frame is
        displayed, and the newest image frame of ``frames`` ((frame id, bytes) pairs received
        this tick). ``s`` the OP station state tuple, ``rows`` the rows received this tick."""
        if self.closed:
            return
        _I = self._i
        fx, fy, fz = f
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        pk = self._peaks
        if fn > pk.f_n:
            pk.f_n = fn
        j = s[_I["jump_n"]]
        if j > pk.jump_n:
            pk.jump_n = j
        vseq = s[self._vseq_i]
        new_video = vseq != self._video_seq
        if new_video:
            self._video_seq = vseq
            self._video_recv = self.wall()
            self._video_wall = _video_wall(rows, vseq, self._M)
        if frames:
            self._send_frame(frames[-1])
        if not (new_video or k % self.publish_every == 0):
            return
        drv = rt.loop_driver
        lp = None if drv is None else drv.loop
        self._seq += 1
        flags = ((SF_STALE if s[_I["link_stale"]] else 0) | (SF_IN_CONTACT if s[_I["in_contact"]] else 0)
                 | (SF_VIDEO_CONTACT if s[_I["video_contact"]] else 0) | (SF_CELL_MEASURED if s[_I["cell_measured"]] else 0)
                 | (SF_PLANE_VALID if s[_I["plane_valid"]] else 0) | (SF_ARM_PENDING if rt._arm_pending else 0)
                 | (SF_STARTED if rt.t0_s is not None else 0))
        status = int(s[_I["top_status"]]) if s[_I["tele_seq"]] >= 0 else 255
        msg = STATE.pack(
            T_STATE, VERSION, rt.phase, _LINK_CODE.get(rt.link.state.value, 255), status, flags, 0, self._seq & 0xFFFFFFFF,
            min(lp.missed, 0xFFFFFFFF) if lp else 0, lp.ticks if lp else 0,
            self.wall(), t_s, t_trial_s, x[0], x[1], x[2], v[0], v[1], v[2], fx, fy, fz, pk.f_n,
            s[_I["sigma_m"]], s[_I["delay_est_s"]], s[_I["k_n_per_m"]], s[_I["pen_m"]],
            s[_I["xs_x"]], s[_I["xs_y"]], s[_I["xs_z"]], s[_I["fe_n"]],
            vseq, s[_I["video_x"]], s[_I["video_y"]], s[_I["video_z"]], s[_I["video_depth_m"]], self._video_wall,
            self._video_recv, s[_I["nx"]], s[_I["ny"]], s[_I["nz"]], s[_I["d_m"]], s[_I["energy_j"]], pk.jump_n,
            lp.max_jitter_us if lp else math.nan,
        )
        if self._send(msg):
            self.counters.states_sent += 1
            pk.f_n = 0.0
            pk.jump_n = 0.0

    def _send_frame(self, frame: tuple[int, bytes]) -> None:
        fid, data = frame
        t = self.wall()
        n = max(1, -(-len(data) // PART_BYTES))
        if n > 0xFFFF:
            self.counters.frames_skipped += 1
            return
        for i in range(n):
            part = data[i * PART_BYTES:(i + 1) * PART_BYTES]
            if not self._send(IMAGE_HEAD.pack(T_IMAGE, VERSION, i, n, fid & 0xFFFFFFFF, t) + part):
                # the rest of this frame would be useless: skip it (the console drops the partial one)
                self.counters.frames_skipped += 1
                return
        self.counters.frames_sent += 1

    # ---- console -> OP

    def poll(self) -> None:
        """Handle what the console sent (at most :data:`MAX_INPUTS_PER_TICK` messages); never blocks."""
        if self.closed:
            return
        now = self.clock()
        for _ in range(MAX_INPUTS_PER_TICK):
            try:
                data = self.sock.recv(256)
            except BlockingIOError:
                break
            except OSError:
                self._close()
                return
            if not data:  # the console process closed its end
                self._close()
                return
            self.counters.inputs += 1
            if not self._handle(data, now):
                self.counters.inputs_refused += 1
        if self.pointer.connected and now - self._last_heard_s > self.silence_s:
            self._set_connected(False)

    def _set_connected(self, on: bool) -> None:
        p = self.pointer
        if p.connected != on:
            p.connected = on
            p.epoch += 1
            if not on:
                p.dragging = False
                p.keys = False
                p.velocity_m_per_s = (0.0, 0.0, 0.0)

    def _handle(self, data: bytes, now: float) -> bool:
        kind = data[:1]
        if kind == T_POINTER and len(data) == POINTER.size:
            _, ver, flags, seq, tx, ty, tz, vx, vy, vz = POINTER.unpack(data)
            if ver != VERSION or not all(math.isfinite(c) for c in (vx, vy, vz)):
                return False
            drag = bool(flags & POINTER_DRAG)
            if drag and not all(math.isfinite(c) for c in (tx, ty, tz)):
                return False
            self._last_heard_s = now
            p = self.pointer
            if not p.connected:
                return True  # input of a page that is not (or no longer) the controller
            p.seq += 1
            p.dragging = drag
            p.keys = bool(flags & POINTER_KEYS)
            if drag:
                p.target_m = (tx, ty, tz)
            p.velocity_m_per_s = (vx, vy, vz) if p.keys else (0.0, 0.0, 0.0)
            p.t_recv_s = now
            return True
        if kind == T_CONTROL and len(data) == CONTROL.size:
            _, on = CONTROL.unpack(data)
            self._last_heard_s = now
            self._set_connected(bool(on))
            return True
        if kind == T_ARM and len(data) == ARM.size:
            (_, counter) = ARM.unpack(data)
            self._last_heard_s = now
            if counter > self._arm_seen:  # each operator action once
                self._arm_seen = counter
                self.arm_requests += 1
            return True
        if kind == T_END and len(data) == 1:
            self._last_heard_s = now
            self.end_requested = True
            return True
        return False

    def take_arm(self) -> bool:
        """True once per re-arm request from the page."""
        if self.arm_requests:
            self.arm_requests = 0
            return True
        return False

    def close(self) -> None:
        self._close()
        try:
            self.sock.close()
        except OSError:  # pragma: no cover
            pass


def _video_wall(rows, vseq: float, M) -> float:
    """Capture time (wall) of the VIDEO row with sequence ``vseq`` among ``rows`` (0: not there /
    unknown); ``M`` the ``core.messages`` module."""
    for r in rows[::-1] if len(rows) else ():
        if r[M.F_TYPE] == M.MSG_VIDEO and r[M.F_SEQ] == vseq:
            return float(r[M.V_T_WALL])
    return 0.0


# ---- the console's side (decoding)


def decode_state(data: bytes) -> dict:
    """A state message as a dict of :data:`STATE_FIELDS` (``ValueError`` when malformed)."""
    if len(data) != STATE.size or data[:1] != T_STATE:
        raise ValueError(f"state message of {len(data)} bytes, expected {STATE.size}")
    d = dict(zip(STATE_FIELDS, STATE.unpack(data)))
    if d["version"] != VERSION:
        raise ValueError(f"feed version {d['version']} is not {VERSION}")
    return d


@dataclass
class ImageAssembler:
    """Joins the parts of image frames (console side); keeps only the frame being assembled."""

    frame_id: int = -1
    count: int = 0
    t_recv_wall: float = 0.0
    parts: list = field(default_factory=list)
    dropped: int = 0

    def add(self, data: bytes) -> tuple[int, float, bytes] | None:
        if len(data) < IMAGE_HEAD.size:
            self.dropped += 1
            return None
        _, ver, idx, count, fid, t = IMAGE_HEAD.unpack_from(data)
        body = data[IMAGE_HEAD.size:]
        if idx == 0:
            if self.parts:
                self.dropped += 1  # an unfinished frame (a part was dropped at the OP)
            self.frame_id, self.count, self.t_recv_wall, self.parts = fid, count, t, [body]
        elif fid == self.frame_id and idx == len(self.parts) and count == self.count:
            self.parts.append(body)
        else:
            self.dropped += 1
            self.parts = []
            return None
        if len(self.parts) == self.count:
            out = (self.frame_id, self.t_recv_wall, b"".join(self.parts))
            self.parts = []
            return out
        return None


def pointer_message(seq: int, target_m, velocity_m_per_s, *, dragging: bool, keys: bool) -> bytes:
    flags = (POINTER_DRAG if dragging else 0) | (POINTER_KEYS if keys else 0)
    tx, ty, tz = target_m if dragging else (math.nan, math.nan, math.nan)
    return POINTER.pack(T_POINTER, VERSION, flags, seq & 0xFFFFFFFF, tx, ty, tz, *velocity_m_per_s)


def arm_message(counter: int) -> bytes:
    return ARM.pack(T_ARM, counter & 0xFFFFFFFF)


def control_message(on: bool) -> bytes:
    return CONTROL.pack(T_CONTROL, 1 if on else 0)
