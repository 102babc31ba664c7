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
from mdteleop.core.rendering import limit_force
from mdteleop.rt.common import block_arrays, keep_finite_rows, log_entry, log_half_full, log_row
from mdteleop.sim import world as W
from mdteleop.stations import top as TOPS

# ---- the io array: values the runtime reads when the returned flags say so
IO_FX, IO_FY, IO_FZ = 0, 1, 2  # actuator force after the fault stop and the limit [N]
IO_PREV_STATUS = 3  # station status before this tick's step
IO_UNEXPECTED = 4  # received rows of a type other than COMMAND (dropped)
IO_ARM_IGNORED = 5  # arm flags cleared while in safe stop (no ARM window open)
IO_NON_FINITE = 6  # outgoing rows dropped because they held NaN/Inf
IO_INBOX_DROPPED = 7  # command rows beyond the inbox capacity
# the commands' one-way clock samples (t_s - t_send [s], rt.clock.ClockOffsetEstimator): the kernel
# flags FLAG_CLOCK only when a tick's smallest sample is a new minimum of its bucket (or starts a
# bucket); the other samples are only counted (IO_OW_PENDING), which is all the estimator does with them
IO_OW_MIN = 8  # smallest finite sample of this tick [s] (when FLAG_CLOCK)
IO_OW_PENDING = 9  # samples not yet given to the estimator
IO_OW_BUCKET = 10  # the estimator's bucket the runtime last wrote IO_OW_BUCKET_MIN for (NaN: none)
IO_OW_BUCKET_MIN = 11  # the estimator's minimum in that bucket [s]
IO_OW_BUCKET_S = 12  # the estimator's bucket length [s]
IO_LEN = 13

# ---- the returned flags (bits): nothing set in the usual tick
FLAG_FAULT = 1  # a non-finite slave position, velocity or force reading: zero force, safe stop
FLAG_STATUS = 2  # the station's status changed
FLAG_CONTACT = 4  # in_contact changed
FLAG_STALL = 8  # the station counted a stall of this process's loop
FLAG_RANGES = 32  # logged tick: some distance sensor has a finite reading
FLAG_COUNTS = 64  # io holds nonzero counts (unexpected rows, arm flags ignored, rows dropped)
FLAG_LOG_FULL = 128  # the log block is more than half full: hand it to the logger now
FLAG_CLOCK = 256  # a one-way clock sample for the estimator in io (IO_OW_MIN, IO_OW_PENDING samples)

# the log block's channels (``log_ch``): logging on (0/1), then the block channels of the records
LOG_ON, LOG_TRACE, LOG_RANGES, LOG_COMMAND_IN = range(4)
LOG_CH_LEN = 4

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

    def __new__(cls, st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges, no_frame, io, trace,
                log_buf, log_ibuf, log_fill, log_ch):
        return structref.StructRefProxy.__new__(cls, st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges,
                                                no_frame, io, trace, log_buf, log_ibuf, log_fill, log_ch)


# (not "st": numba's generated constructor names its struct variable so)
structref.define_proxy(TopTick, TopTickType, ["state", "params", "cells", "rls", "fitbuf", "geom", "inbox", "outbox",
                                              "no_ranges", "no_frame", "io", "trace", "log_buf", "log_ibuf",
                                              "log_fill", "log_ch"])


@structref.register
class TopSimTickType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((n, types.unliteral(t)) for n, t in fields)


class TopSimTick(structref.StructRefProxy):
    """:class:`TopTick`'s fields and those of one ``sim.sides.RemoteWorld`` (its arrays and
    noise generator, the same objects: its state advances, its stream is drawn from): the
    station and the simulated world as one argument of compiled code."""

    def __new__(cls, st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges, no_frame, io, trace,
                log_buf, log_ibuf, log_fill, log_ch, w_st, w_p, w_geom, rng, ranges, cam_q, frame, env_k):
        return structref.StructRefProxy.__new__(cls, st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges,
                                                no_frame, io, trace, log_buf, log_ibuf, log_fill, log_ch,
                                                w_st, w_p, w_geom, rng, ranges, cam_q, frame, env_k)


structref.define_proxy(TopSimTick, TopSimTickType, ["state", "params", "cells", "rls", "fitbuf", "geom", "inbox",
                                                    "outbox", "no_ranges", "no_frame", "io", "trace", "log_buf",
                                                    "log_ibuf", "log_fill", "log_ch", "w_st", "w_p",
                                                    "w_geom", "rng", "ranges", "cam_q", "frame", "env_k"])


# numba compiles a structref's constructor (StructRefProxy.__new__) at its first call in every
# process (0.2-0.6 s) and does not cache it; built inside a cached function it loads from the cache
@njit(cache=True)
def _new_top_tick(st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges, no_frame, io, trace, log_buf, log_ibuf,
                  log_fill, log_ch):
    return TopTick(st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges, no_frame, io, trace, log_buf, log_ibuf,
                   log_fill, log_ch)


@njit(cache=True)
def _new_top_sim_tick(st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges, no_frame, io, trace, log_buf,
                      log_ibuf, log_fill, log_ch, w_st, w_p, w_geom, rng, ranges, cam_q, frame, env_k):
    return TopSimTick(st, p, cells, rls, fitbuf, geom, inbox, outbox, no_ranges, no_frame, io, trace, log_buf, log_ibuf,
                      log_fill, log_ch, w_st, w_p, w_geom, rng, ranges, cam_q, frame, env_k)


def top_tick_handle(station: TOPS.TopStation, world=None, block=None,
                    channels: tuple[int, int, int] | None = None) -> tuple[TopTick | TopSimTick, np.ndarray, np.ndarray]:
    """(handle, io, trace) for ``station`` and, for :func:`top_tick_sim`, the simulated
    ``world`` (a ``sim.sides.RemoteWorld``): the handle shares their arrays. ``block`` a
    ``net.mcaplog.LogBlock`` the tick writes its log entries into, ``channels`` its block
    channels of the trace record, the distance readings and the received commands (None: no log)."""
    io = np.zeros(IO_LEN)
    io[IO_OW_BUCKET], io[IO_OW_BUCKET_MIN], io[IO_OW_BUCKET_S] = math.nan, math.inf, 1.0
    trace = np.zeros(TRACE_LEN)
    log_ch = np.zeros(LOG_CH_LEN, dtype=np.int64)
    buf, ibuf, fill = block_arrays(block)
    if block is not None:
        log_ch[LOG_ON] = 1
        log_ch[LOG_TRACE], log_ch[LOG_RANGES], log_ch[LOG_COMMAND_IN] = channels
    arrays = (station.st, station.p, station.cells, station.rls, station.fitbuf, station.sensor_geom,
              station.inbox, station.outbox, station._no_ranges, station._no_frame, io, trace, buf, ibuf, fill, log_ch)
    if world is None:
        return _new_top_tick(*arrays), io, trace
    return _new_top_sim_tick(*arrays, world.w_st, world.w_p, world.geom, world.rng, world.ranges, world.cam_q, world.frame,
                             world.env_k), io, trace


@njit(cache=True, error_model="numpy", inline="always")
def _take_commands(h, rows: np.ndarray, take: bool, arm_ok: bool, stopped: bool, decim: bool, t_s: float,
                   t_ns: int) -> tuple[int, bool]:
    """Copy the COMMAND rows of ``rows`` into the inbox (when ``take``); returns how many, and
    whether the clock samples are for the estimator (``FLAG_CLOCK``).

    Other types are counted and dropped; an arm flag outside an ARM window (``arm_ok``
    False) is cleared, and counted when it would have re-armed a stopped station. The
    inbox is bounded: rows beyond it are counted (later commands supersede earlier ones).
    Every command is a one-way sample of the clock offset (``t_s - t_send`` [s]; see ``IO_OW_*``); with the
    log on, a command of a logged tick (``decim``) or one with the arm flag is logged as received."""
    inbox = h.inbox
    io = h.io
    log_ch = h.log_ch
    logging = log_ch[LOG_ON] != 0
    n = 0
    unexpected = 0
    ignored = 0
    dropped = 0
    ow_n = 0
    ow_min = math.inf
    cap = inbox.shape[0]
    for i in range(rows.shape[0]):
        r = rows[i]
        if r[M.F_TYPE] != M.MSG_COMMAND:
            unexpected += 1
            continue
        diff = t_s - r[M.F_T_SEND]
        if math.isfinite(diff):
            ow_n += 1
            if diff < ow_min:
                ow_min = diff
        armed = r[M.C_ARM] != 0.0
        if logging and (decim or armed):
            log_row(h.log_buf, h.log_ibuf, h.log_fill, log_ch[LOG_COMMAND_IN], t_ns, r)
        clear = armed and not arm_ok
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
    clock = False
    if ow_n:
        io[IO_OW_PENDING] += ow_n
        # the same bucket as ClockOffsetEstimator._bucket: floor(t_local / bucket_s)
        if math.floor(t_s / io[IO_OW_BUCKET_S]) != io[IO_OW_BUCKET] or ow_min < io[IO_OW_BUCKET_MIN]:
            io[IO_OW_MIN] = ow_min
            clock = True
    return n, clock


@njit(cache=True, error_model="numpy", inline="always")
def _station_part(h, rows: np.ndarray, take: bool, arm_ok: bool, check_fault: bool, decim: bool,
                  xsx: float, xsy: float, xsz: float, vsx: float, vsy: float, vsz: float,
                  fmx: float, fmy: float, fmz: float, ranges: np.ndarray, frame: np.ndarray, ready: bool,
                  t_s: float, t_ns: int) -> tuple[int, int]:
    """Inbox, ``top_step``, fault stop, force limit, outgoing finite check, the trace record
    and the log entries of one tick at ``t_s`` [s] (log time ``t_ns`` [ns]); returns
    (outgoing rows in ``h.outbox``, FLAG_* bits)."""
    st = h.state
    s = st[0]
    q = h.params[0]
    io = h.io
    prev = s.status
    stalls = s.n_stalls
    contact = s.in_contact
    n_in, clock = _take_commands(h, rows, take, arm_ok, prev == TOPS.TOP_STOPPED, decim, t_s, t_ns)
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
    logging = h.log_ch[LOG_ON] != 0
    for i in range(kept):
        typ = out[i, M.F_TYPE]
        is_model = typ == M.MSG_STIFFNESS or typ == M.MSG_PLANE
        if logging and (decim or is_model):  # every row of a logged tick, model updates always
            log_row(h.log_buf, h.log_ibuf, h.log_fill, 0, t_ns, out[i])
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
    if clock:
        flags |= FLAG_CLOCK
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
        if logging:
            buf = h.log_buf
            log_row(buf, h.log_ibuf, h.log_fill, h.log_ch[LOG_TRACE], t_ns, tr)
            if flags & FLAG_RANGES:  # (t_s, one reading per sensor, NaN: none from it)
                j = log_entry(buf, h.log_ibuf, h.log_fill, h.log_ch[LOG_RANGES], t_ns, ranges.shape[0] + 1)
                if j >= 0:
                    buf[j] = t_s
                    for i in range(ranges.shape[0]):
                        buf[j + 1 + i] = ranges[i]
    if log_half_full(h.log_buf, h.log_fill):
        flags |= FLAG_LOG_FULL
    return kept, flags


@njit(cache=True, error_model="numpy")
def top_tick_sim(h, rows: np.ndarray, take: bool, arm_ok: bool, decim: bool, t_s: float, tick: int,
                 t_ns: int) -> tuple[int, int]:
    """One TOP tick of station and simulated world ``h`` (:class:`TopSimTick`) at station time ``t_s`` [s].

    ``tick`` the world's tick (counted from its trial's start), ``t_ns`` this host's wall
    clock [ns] (a frame's capture time on it, for the console's display latency, and the log
    time of the tick's log entries); ``rows`` the received rows, used when ``take``; ``arm_ok``
    an ARM window is open; ``decim`` a logged tick. Sensors, station and slave integration, in
    the simulator's order."""
    wall_s = t_ns * 1e-9
    s = h.w_st[0]
    q = h.w_p[0]
    fmx, fmy, fmz, ready = W.sense_all(s, q, h.w_geom, h.rng, tick, h.ranges, h.cam_q, h.frame)
    if ready:  # captured tick * dt - t_capture ago (the camera's latency; rt.robots.SimulatedRobot.sense)
        h.frame[M.V_T_WALL] = wall_s - (tick * q.dt_s - h.frame[M.V_T_CAPTURE])
    n_out, flags = _station_part(h, rows, take, arm_ok, True, decim, s.xs_x, s.xs_y, s.xs_z, s.vs_x, s.vs_y, s.vs_z,
                                 fmx, fmy, fmz, h.ranges, h.frame, ready, t_s, t_ns)
    io = h.io
    W.slave_integrate(s, q, h.env_k, io[IO_FX], io[IO_FY], io[IO_FZ])
    return n_out, flags


@njit(cache=True, error_model="numpy")
def top_tick_ext(h, rows: np.ndarray, take: bool, arm_ok: bool, check_fault: bool, decim: bool, t_s: float,
                 xsx: float, xsy: float, xsz: float, vsx: float, vsy: float, vsz: float,
                 fmx: float, fmy: float, fmz: float, ranges: np.ndarray, frame: np.ndarray, ready: bool,
                 t_ns: int) -> tuple[int, int]:
    """One TOP tick with readings of another robot back-end (x_s [m], v_s [m/s], F_meas [N],
    ``ranges`` [m] one per sensor, ``frame`` when ``ready``); ``check_fault`` the readings are
    fresh (a stale robot is handled by the runtime); ``t_ns`` the log time [ns]. The force to
    apply is in ``h.io``."""
    return _station_part(h, rows, take, arm_ok, check_fault, decim, xsx, xsy, xsz, vsx, vsy, vsz, fmx, fmy, fmz,
                         ranges, frame, ready, t_s, t_ns)


def warm_up(sc, sensor_geometry=None) -> None:
    """Compile (or load from numba's disk cache) the tick kernel a TOP runtime uses, on scratch
    copies of a station (and simulated world) for scenario ``sc`` (``rt.common.warm_up_stations``):
    :func:`top_tick_sim` for the simulated robot (``sensor_geometry`` None), else
    :func:`top_tick_ext` for a robot with these distance-sensor rays, and the handle's constructor
    (compiled in a cached function: numba does not cache a structref's own constructor)."""
    from mdteleop.sim import runner as R
    from mdteleop.sim.sides import RemoteWorld

    world = RemoteWorld(sc, np.random.default_rng(0))
    station = TOPS.TopStation(R.build_params(sc)["top"].copy(), world.geom if sensor_geometry is None else sensor_geometry)
    rows = np.zeros((1, M.MSG_LEN))
    rows[0, M.F_TYPE] = M.MSG_COMMAND
    from mdteleop.net.mcaplog import LogBlock

    h, _, _ = top_tick_handle(station, world if sensor_geometry is None else None, LogBlock(), (1, 2, 3))
    for k in range(2):
        if sensor_geometry is None:
            top_tick_sim(h, rows, True, True, k == 0, k * sc.dt_s, k, 0)
        else:
            top_tick_ext(h, rows, True, True, True, k == 0, k * sc.dt_s, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                         station._no_ranges, station._no_frame, False, 0)
