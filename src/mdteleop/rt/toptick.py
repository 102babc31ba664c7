"""The per-tick arithmetic of the TOP process in one compiled call.

What :meth:`mdteleop.rt.top.TopRuntime.tick` does every tick besides the link and the
decisions taken on change (events, arming, sessions) is arithmetic on arrays: copy the
received command rows into the station's inbox (clearing arm flags outside an ARM
window), read the sensors, step the TOP station (``stations.top.top_step``, the
simulator's code: watchdog, plane fit, stiffness estimation, slave control, Eq. 2), stop
on a non-finite sensor reading, limit the actuator force, drop outgoing rows that hold
NaN/Inf and, on a logged tick, gather the ``/top/trace`` record. Crossing from Python into
compiled code costs a few hundred nanoseconds per argument (numba unboxes each array or
record at every call), so the arrays live in one handle (:class:`TopTick` for the
station, :class:`TopSimTick` for the station and the simulated world) passed as one argument, and the
results the runtime needs are a returned pair (rows to send, what changed) and a small
``io`` array it reads only when something changed.

Two entry points share one body (``_station_part``):

* :func:`top_tick_sim` for the simulated robot (``rt.robots.SimulatedRobot``): its sensors
  (``sim.world.sense_all``) and slave integration (``sim.world.slave_integrate``) inside
  the same call, the functions ``sim.sides.RemoteWorld`` and the simulator's loop run;
* :func:`top_tick_ext` for any other robot back-end: the readings come in as values, the
  limited force goes out in ``io`` to :meth:`RobotBackend.actuate`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.experimental import structref

from mdteleop.core import messages as M
from mdteleop.rt.common import keep_finite_rows, limit_force
from mdteleop.sim import world as W
from mdteleop.stations import top as TOPS

# ---- the io array: values the runtime reads when the returned flags say so
IO_FX, IO_FY, IO_FZ = 0, 1, 2  # actuator force after the fault stop and the limit [N]
IO_PREV_STATUS = 3  # station status before this tick's step
IO_UNEXPECTED = 4  # received rows of a type other than COMMAND (dropped)
IO_ARM_IGNORED = 5  # arm flags cleared while in safe stop (no ARM window open)
IO_NON_FINITE = 6  # outgoing rows dropped because they held NaN/Inf
IO_INBOX_DROPPED = 7  # command rows beyond the inbox capacity
IO_LEN = 8

# ---- the returned flags (bits): nothing set in the usual tick
FLAG_FAULT = 1  # a non-finite slave position, velocity or force reading: zero force, safe stop
FLAG_STATUS = 2  # the station's status changed
FLAG_CONTACT = 4  # in_contact changed
FLAG_STALL = 8  # the station counted a stall of this process's loop
FLAG_MODEL_OUT = 16  # a stiffness or plane update is among the outgoing rows (always logged)
FLAG_RANGES = 32  # logged tick: some distance sensor has a finite reading
FLAG_COUNTS = 64  # io holds nonzero counts (unexpected rows, arm flags ignored, rows dropped)

# the /top/trace record (rt.top.TOP_TRACE_FIELDS) as the kernel fills it
TRACE_LEN = 28


@structref.register
class TopTickType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((n, types.unliteral(t)) for n, t in fields)


class TopTick(structref.StructRefProxy):
    """The arrays of one :class:`~mdteleop.stations.top.TopStation` (the same buffers, not
    copies) and the runtime's ``io`` [IO_LEN] and ``trace`` [TRACE_LEN] arrays, as one
    argument of compiled code."""

    def __new__(cls, st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges, no_frame, io, trace):
        return structref.StructRefProxy.__new__(cls, st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges,
                                                no_frame, io, trace)


# (not "st": numba's generated constructor names its struct variable so)
structref.define_proxy(TopTick, TopTickType, ["state", "params", "cells", "rls", "fitbuf", "geom", "inbox", "outbox",
                                              "no_ranges", "no_frame", "io", "trace"])


@structref.register
class TopSimTickType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((n, types.unliteral(t)) for n, t in fields)


class TopSimTick(structref.StructRefProxy):
    """:class:`TopTick`'s fields and those of one ``sim.sides.RemoteWorld`` (its arrays and
    noise generator, the same objects: its state advances, its stream is drawn from): the
    station and the simulated world as one argument of compiled code."""

    def __new__(cls, st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges, no_frame, io, trace,
                w_st, w_p, w_geom, rng, ranges, cam_q, frame, env_k):
        return structref.StructRefProxy.__new__(cls, st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges,
                                                no_frame, io, trace, w_st, w_p, w_geom, rng, ranges, cam_q, frame, env_k)


structref.define_proxy(TopSimTick, TopSimTickType, ["state", "params", "cells", "rls", "fitbuf", "geom", "inbox",
                                                    "outbox", "no_ranges", "no_frame", "io", "trace", "w_st", "w_p",
                                                    "w_geom", "rng", "ranges", "cam_q", "frame", "env_k"])


def top_tick_handle(station: TOPS.TopStation, world=None) -> tuple[TopTick | TopSimTick, np.ndarray, np.ndarray]:
    """(handle, io, trace) for ``station`` and, for :func:`top_tick_sim`, the simulated
    ``world`` (a ``sim.sides.RemoteWorld``): the handle shares their arrays."""
    io = np.zeros(IO_LEN)
    trace = np.zeros(TRACE_LEN)
    arrays = (station.st, station.p, station.cells, station.rls, station.fitbuf, station.sensor_geom,
              station.inbox, station.outbox, station._no_ranges, station._no_frame, io, trace)
    if world is None:
        return TopTick(*arrays), io, trace
    return TopSimTick(*arrays, world.w_st, world.w_p, world.geom, world.rng, world.ranges, world.cam_q, world.frame,
                      world.env_k), io, trace


@njit(cache=True, error_model="numpy", inline="always")
def _take_commands(inbox: np.ndarray, rows: np.ndarray, take: bool, arm_ok: bool, stopped: bool, io: np.ndarray) -> int:
    """Copy the COMMAND rows of ``rows`` into ``inbox`` (when ``take``); returns how many.

    Other types are counted and dropped; an arm flag outside an ARM window (``arm_ok``
    False) is cleared, and counted when it would have re-armed a stopped station. The
    inbox is bounded: rows beyond it are counted (later commands supersede earlier ones)."""
    n = 0
    unexpected = 0
    ignored = 0
    dropped = 0
    cap = inbox.shape[0]
    for i in range(rows.shape[0]):
        r = rows[i]
        if r[M.F_TYPE] != M.MSG_COMMAND:
            unexpected += 1
            continue
        clear = r[M.C_ARM] != 0.0 and not arm_ok
        if clear and stopped:
            ignored += 1
        if not take:
            continue
        if n >= cap:
            dropped += 1
            continue
        o = inbox[n]
        for j in range(M.MSG_LEN):
            o[j] = r[j]
        if clear:
            o[M.C_ARM] = 0.0
        n += 1
    io[IO_UNEXPECTED] = unexpected
    io[IO_ARM_IGNORED] = ignored
    io[IO_INBOX_DROPPED] = dropped
    return n


@njit(cache=True, error_model="numpy", inline="always")
def _station_part(h, rows: np.ndarray, take: bool, arm_ok: bool, check_fault: bool, decim: bool,
                  xsx: float, xsy: float, xsz: float, vsx: float, vsy: float, vsz: float,
                  fmx: float, fmy: float, fmz: float, ranges: np.ndarray, frame: np.ndarray, ready: bool,
                  t_s: float) -> tuple[int, int]:
    """Inbox, ``top_step``, fault stop, force limit, outgoing finite check and the trace record
    of one tick at ``t_s`` [s]; returns (outgoing rows in ``h.outbox``, FLAG_* bits)."""
    st = h.state
    s = st[0]
    q = h.params[0]
    io = h.io
    prev = s.status
    stalls = s.n_stalls
    contact = s.in_contact
    n_in = _take_commands(h.inbox, rows, take, arm_ok, prev == TOPS.TOP_STOPPED, io)
    fault = check_fault and not (math.isfinite(xsx) and math.isfinite(xsy) and math.isfinite(xsz)
                                 and math.isfinite(vsx) and math.isfinite(vsy) and math.isfinite(vsz)
                                 and math.isfinite(fmx) and math.isfinite(fmy) and math.isfinite(fmz))
    n_out = TOPS.top_step(st, h.params, h.cells, h.rls, h.fitbuf, h.geom, h.inbox, n_in, h.outbox,
                          xsx, xsy, xsz, vsx, vsy, vsz, fmx, fmy, fmz, ranges, frame, ready, t_s)
    if fault:  # a robot whose sensors fail is stopped and needs an explicit re-arm
        s.status = TOPS.TOP_STOPPED
        s.armed = 0
        fx, fy, fz = 0.0, 0.0, 0.0
    else:
        fx, fy, fz = s.fx, s.fy, s.fz
    # checked again here, whatever the station computed: the actuator only ever sees a finite
    # force within f_max_n (the OP's check of the device force too)
    fx, fy, fz = limit_force(fx, fy, fz, q.f_max_n)
    io[IO_FX], io[IO_FY], io[IO_FZ] = fx, fy, fz
    io[IO_PREV_STATUS] = prev

    # the wire protocol refuses NaN/Inf: such rows are dropped (order kept), never sent
    out = h.outbox
    kept = keep_finite_rows(out, n_out)
    model = False
    for i in range(kept):
        typ = out[i, M.F_TYPE]
        if typ == M.MSG_STIFFNESS or typ == M.MSG_PLANE:
            model = True
    io[IO_NON_FINITE] = n_out - kept

    flags = 0
    if fault:
        flags |= FLAG_FAULT
    if s.status != prev:
        flags |= FLAG_STATUS
    if s.in_contact != contact:
        flags |= FLAG_CONTACT
    if s.n_stalls != stalls:
        flags |= FLAG_STALL
    if model:
        flags |= FLAG_MODEL_OUT
    if io[IO_UNEXPECTED] != 0.0 or io[IO_ARM_IGNORED] != 0.0 or io[IO_NON_FINITE] != 0.0 or io[IO_INBOX_DROPPED] != 0.0:
        flags |= FLAG_COUNTS
    if decim:
        tr = h.trace  # in rt.top.TOP_TRACE_FIELDS order
        tr[0] = t_s
        tr[1], tr[2], tr[3], tr[4] = s.status, s.armed, s.have_cmd, s.cmd_seq
        tr[5] = t_s - s.t_cmd_recv_s
        tr[6], tr[7], tr[8] = xsx, xsy, xsz
        tr[9], tr[10], tr[11] = s.xr_x, s.xr_y, s.xr_z
        tr[12], tr[13], tr[14] = s.fx, s.fy, s.fz
        tr[15], tr[16], tr[17], tr[18] = s.fn_meas_n, s.pen_m, s.in_contact, s.k_est_n_per_m
        tr[19], tr[20] = s.plane_valid, s.d_m
        tr[21], tr[22] = q.clock_offset_s, q.clock_synced
        tr[23], tr[24], tr[25], tr[26] = s.ref_x, s.ref_y, s.ref_z, s.ref_valid
        tr[27] = s.gap_s
        for i in range(ranges.shape[0]):
            if math.isfinite(ranges[i]):
                flags |= FLAG_RANGES
                break
    return kept, flags


@njit(cache=True, error_model="numpy")
def top_tick_sim(h, rows: np.ndarray, take: bool, arm_ok: bool, decim: bool, t_s: float, tick: int,
                 wall_s: float) -> tuple[int, int]:
    """One TOP tick of station and simulated world ``h`` (:class:`TopSimTick`) at station time ``t_s`` [s].

    ``tick`` the world's tick (counted from its trial's start), ``wall_s`` this host's wall
    clock [s] (a frame's capture time on it, for the console's display latency); ``rows`` the
    received rows, used when ``take``; ``arm_ok`` an ARM window is open; ``decim`` a logged
    tick. Sensors, station and slave integration, in the simulator's order."""
    s = h.w_st[0]
    q = h.w_p[0]
    fmx, fmy, fmz, ready = W.sense_all(s, q, h.w_geom, h.rng, tick, h.ranges, h.cam_q, h.frame)
    if ready:  # captured tick * dt - t_capture ago (the camera's latency; rt.robots.SimulatedRobot.sense)
        h.frame[M.V_T_WALL] = wall_s - (tick * q.dt_s - h.frame[M.V_T_CAPTURE])
    n_out, flags = _station_part(h, rows, take, arm_ok, True, decim, s.xs_x, s.xs_y, s.xs_z, s.vs_x, s.vs_y, s.vs_z,
                                 fmx, fmy, fmz, h.ranges, h.frame, ready, t_s)
    io = h.io
    W.slave_integrate(s, q, h.env_k, io[IO_FX], io[IO_FY], io[IO_FZ])
    return n_out, flags


@njit(cache=True, error_model="numpy")
def top_tick_ext(h, rows: np.ndarray, take: bool, arm_ok: bool, check_fault: bool, decim: bool, t_s: float,
                 xsx: float, xsy: float, xsz: float, vsx: float, vsy: float, vsz: float,
                 fmx: float, fmy: float, fmz: float, ranges: np.ndarray, frame: np.ndarray, ready: bool) -> tuple[int, int]:
    """One TOP tick with readings of another robot back-end (x_s [m], v_s [m/s], F_meas [N],
    ``ranges`` [m] one per sensor, ``frame`` when ``ready``); ``check_fault`` the readings are
    fresh (a stale robot is handled by the runtime). The force to apply is in ``h.io``."""
    return _station_part(h, rows, take, arm_ok, check_fault, decim, xsx, xsy, xsz, vsx, vsy, vsz, fmx, fmy, fmz,
                         ranges, frame, ready, t_s)


def warm_up(sc, sensor_geometry=None) -> None:
    """Compile (or load from numba's disk cache) the tick kernel a TOP runtime uses, on scratch
    copies of a station (and simulated world) for scenario ``sc`` (``rt.common.warm_up_stations``):
    :func:`top_tick_sim` for the simulated robot (``sensor_geometry`` None), else
    :func:`top_tick_ext` for a robot with these distance-sensor rays. Building a handle type's
    constructor the first time in a process takes ~0.2-0.4 s (numba does not cache it)."""
    from mdteleop.sim import runner as R
    from mdteleop.sim.sides import RemoteWorld

    world = RemoteWorld(sc, np.random.default_rng(0))
    station = TOPS.TopStation(R.build_params(sc)["top"].copy(), world.geom if sensor_geometry is None else sensor_geometry)
    rows = np.zeros((1, M.MSG_LEN))
    rows[0, M.F_TYPE] = M.MSG_COMMAND
    h, _, _ = top_tick_handle(station, world if sensor_geometry is None else None)
    for k in range(2):
        if sensor_geometry is None:
            top_tick_sim(h, rows, True, True, k == 0, k * sc.dt_s, k, 0.0)
        else:
            top_tick_ext(h, rows, True, True, True, k == 0, k * sc.dt_s, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                         station._no_ranges, station._no_frame, False)
