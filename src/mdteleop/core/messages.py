"""Messages exchanged between the OP and TOP stations.

Inside the stations and the simulator every message is a row of ``MSG_LEN`` float64
values (so compiled loops can queue and copy them without allocation). Field 0 is the
message type, field 1 the sender's sequence number for that stream, field 2 the sender's
clock at sending [s]. The remaining fields depend on the type; their indices are the
module constants below. The typed dataclasses at the end convert rows to and from
readable objects for the networked runtime, logs and tests.

All quantities are SI: positions [m], velocities [m/s], forces [N], stiffness [N/m],
times [s]. Vectors are in the world frame of the side that produced them (OP and TOP
share one frame: the master workspace is mapped 1:1 onto the slave workspace).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

MSG_LEN = 16

# message types (field F_TYPE)
MSG_NONE = 0
MSG_COMMAND = 1  # OP -> TOP, every OP tick
MSG_TELEMETRY = 2  # TOP -> OP, every TOP tick; carries the echo for the delay estimate
MSG_STIFFNESS = 3  # TOP -> OP, model update: stiffness of one map cell
MSG_PLANE = 4  # TOP -> OP, model update: plane estimate
MSG_VIDEO = 5  # TOP -> OP, one camera frame (what it shows, not pixels)

# streams (one channel per stream and direction); index into packet counters
STREAM_COMMAND = 0
STREAM_TELEMETRY = 1
STREAM_MODEL = 2
STREAM_VIDEO = 3
N_STREAMS = 4
STREAM_NAMES = ("commands", "telemetry", "model", "video")

# common header
F_TYPE = 0
F_SEQ = 1
F_T_SEND = 2

# COMMAND
C_X = 3  # 3..5 master position [m]
C_V = 6  # 6..8 master velocity [m/s]
C_F = 9  # 9..11 force rendered on the master [N] (points out of the object)
C_ARM = 12  # 1.0: operator asks the TOP to (re-)arm after a safe stop

# TELEMETRY
T_X = 3  # 3..5 slave position [m]
T_F = 6  # 6..8 measured contact force on the slave [N]
T_ECHO_SEQ = 9  # seq of the newest command received (-1: none yet)
T_ECHO_T = 10  # that command's F_T_SEND [s] (OP clock)
T_HOLD = 11  # time the TOP held that command before this telemetry was sent [s]
T_STATUS = 12  # TOP status code (see stations.top: TOP_RUNNING, TOP_HOLD, TOP_STOPPED)

# STIFFNESS (model update)
K_CELL = 3  # flat index of the map cell
K_VALUE = 4  # stiffness [N/m]
K_REL_STD = 5  # relative standard deviation of the estimate (confidence)
K_MEASURED = 6  # 1.0 measured, 0.0 prior
K_T_CONTACT = 7  # TOP time when the contact that produced it began [s]

# PLANE (model update)
P_N = 3  # 3..5 unit normal, out of the object
P_D = 6  # offset d of n.x = d [m]
P_RMS = 7  # fit residual [m]

# VIDEO (camera frame record)
V_T_CAPTURE = 3  # TOP time of capture [s]
V_X = 4  # 4..6 slave position shown [m]
V_CONTACT = 7  # 1.0 if the frame shows the slave touching the object
V_DEPTH = 8  # deformation shown [m] (slave penetration)
V_FORCE = 9  # contact force at capture [N] (for overlays; not seen by the operator)
V_FRAME = 10  # frame index
V_T_WALL = 11  # capture time on the TOP host's wall clock [s since the epoch] (0: unknown; for display latency)


def new_msg(msg_type: int) -> np.ndarray:
    """A zeroed message row of the given type."""
    m = np.zeros(MSG_LEN)
    m[F_TYPE] = msg_type
    return m


@dataclass(frozen=True)
class _Msg:
    """Base of the typed views; subclasses list their fields in row order after the header."""

    seq: int
    t_send_s: float

    TYPE = MSG_NONE

    def to_row(self) -> np.ndarray:
        row = np.zeros(MSG_LEN)
        row[F_TYPE] = self.TYPE
        row[F_SEQ] = self.seq
        row[F_T_SEND] = self.t_send_s
        i = 3
        for f in fields(self)[2:]:
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                row[i : i + len(v)] = v
                i += len(v)
            else:
                row[i] = float(v)
                i += 1
        return row

    @classmethod
    def from_row(cls, row: np.ndarray) -> "_Msg":
        if int(row[F_TYPE]) != cls.TYPE:
            raise ValueError(f"message type {int(row[F_TYPE])} is not {cls.__name__}")
        vals = {"seq": int(row[F_SEQ]), "t_send_s": float(row[F_T_SEND])}
        i = 3
        for f in fields(cls)[2:]:
            if f.type in ("tuple[float, float, float]",):
                vals[f.name] = tuple(float(x) for x in row[i : i + 3])
                i += 3
            elif f.type == "int":
                vals[f.name] = int(row[i])
                i += 1
            elif f.type == "bool":
                vals[f.name] = bool(row[i] != 0.0)
                i += 1
            else:
                vals[f.name] = float(row[i])
                i += 1
        return cls(**vals)


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Command(_Msg):
    x_m: tuple[float, float, float]
    v_m_per_s: tuple[float, float, float]
    f_n: tuple[float, float, float]
    arm: bool = False
    TYPE = MSG_COMMAND


@dataclass(frozen=True)
class Telemetry(_Msg):
    x_m: tuple[float, float, float]
    f_n: tuple[float, float, float]
    echo_seq: int
    echo_t_s: float
    hold_s: float
    status: int
    TYPE = MSG_TELEMETRY


@dataclass(frozen=True)
class StiffnessUpdate(_Msg):
    cell: int
    k_n_per_m: float
    rel_std: float
    measured: bool
    t_contact_s: float
    TYPE = MSG_STIFFNESS


@dataclass(frozen=True)
class PlaneUpdate(_Msg):
    normal: tuple[float, float, float]
    d_m: float
    rms_m: float
    TYPE = MSG_PLANE


@dataclass(frozen=True)
class VideoFrame(_Msg):
    t_capture_s: float
    x_m: tuple[float, float, float]
    contact: bool
    depth_m: float
    force_n: float
    frame: int
    t_capture_wall_s: float = 0.0
    TYPE = MSG_VIDEO


MESSAGE_CLASSES = {c.TYPE: c for c in (Command, Telemetry, StiffnessUpdate, PlaneUpdate, VideoFrame)}
STREAM_OF_TYPE = {
    MSG_COMMAND: STREAM_COMMAND,
    MSG_TELEMETRY: STREAM_TELEMETRY,
    MSG_STIFFNESS: STREAM_MODEL,
    MSG_PLANE: STREAM_MODEL,
    MSG_VIDEO: STREAM_VIDEO,
}


def decode_row(row: np.ndarray) -> _Msg:
    """Typed view of a message row; ``ValueError`` for an unknown type."""
    t = int(row[F_TYPE])
    if t not in MESSAGE_CLASSES:
        raise ValueError(f"unknown message type {t}")
    return MESSAGE_CLASSES[t].from_row(row)
