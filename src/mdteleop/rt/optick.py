"""The per-tick arithmetic of the OP process in one compiled call.

:class:`~mdteleop.rt.op.OpRuntime` spends a tick on the link (receive, send), on a few
decisions that change rarely (phases, events) and on arithmetic: counting the received
rows, tracking the TOP's model, the OP station step (``stations.op.op_step``, the
simulator's code), the simulated operator and device (``sim.operator.operator_device_tick``,
the simulator's code), the force check, the recorder row and the log row. Called from
Python one by one these cost ~40 µs per tick at 4 kHz, mostly in crossing into compiled
code (numba unboxes every record and array argument at every call, ~0.2-0.5 µs each, a
structured record far more). :func:`op_tick` does all of that arithmetic in one call with
one :class:`OpTick` handle (a ``structref`` holding every array by reference: unboxed as
one pointer) and returns one integer: the number of commands to send and flags saying
what Python must look at (a change of the link's state, the start of the trial, a full
recorder chunk...). Python does bookkeeping only on those flags.

The handle's arrays are the objects the runtime, the station, the recorder and the
simulated side hold (the same memory), so reading ``station.st`` from Python sees what
the kernel wrote, and the other way round.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
from numba import njit, types
from numba.experimental import structref

from mdteleop.core import messages as M
from mdteleop.core.rendering import limit_force
from mdteleop.rt.common import block_arrays, keep_finite_rows, log_half_full, log_row
from mdteleop.sim import operator as O
from mdteleop.stations import op as OPS
from mdteleop.stations import top as TOPS

# ---- the streams of LinkTally: rows (telemetry, model, video) x (received, first seq, last seq)
TALLY_TELEMETRY, TALLY_MODEL, TALLY_VIDEO = range(3)
TALLY_RECEIVED, TALLY_FIRST, TALLY_LAST = range(3)


def new_tally() -> np.ndarray:
    """Counters of the three backward streams: (3, 3) float64, see the ``TALLY_*`` indices."""
    t = np.zeros((3, 3))
    t[:, TALLY_FIRST] = math.inf
    t[:, TALLY_LAST] = -math.inf
    return t


@njit(cache=True, error_model="numpy", inline="always")
def tally_row(tally, row) -> None:
    """Count one received row in its stream (commands and unknown types are not counted)."""
    t = row[M.F_TYPE]
    if t == M.MSG_TELEMETRY:
        j = TALLY_TELEMETRY
    elif t == M.MSG_STIFFNESS or t == M.MSG_PLANE:
        j = TALLY_MODEL
    elif t == M.MSG_VIDEO:
        j = TALLY_VIDEO
    else:
        return
    seq = row[M.F_SEQ]
    tally[j, TALLY_RECEIVED] += 1.0
    if seq < tally[j, TALLY_FIRST]:
        tally[j, TALLY_FIRST] = seq
    if seq > tally[j, TALLY_LAST]:
        tally[j, TALLY_LAST] = seq


@njit(cache=True, error_model="numpy", inline="always")
def track_model_row(cells, cell_seq, row) -> None:
    """Apply one STIFFNESS row to the OP's copy of the TOP's model (``stations.top`` CELL_* columns):
    the newest value by sequence number; CELL_EST_TIME the first measured update's send time minus
    its contact onset [s]. Other rows, unknown cells and non-positive or non-finite values are ignored."""
    if row[M.F_TYPE] != M.MSG_STIFFNESS:
        return
    kf = row[M.K_CELL]
    k = row[M.K_VALUE]
    n = cells.shape[0]
    if not (math.isfinite(kf) and math.isfinite(k) and k > 0.0):
        return
    c = int(kf)  # truncated toward zero, as Python's int()
    if not (0 <= c < n):
        return
    if row[M.F_SEQ] <= cell_seq[c]:
        return
    cell_seq[c] = row[M.F_SEQ]
    cells[c, TOPS.CELL_K_SENT] = k
    cells[c, TOPS.CELL_REL_STD] = row[M.K_REL_STD]
    if row[M.K_MEASURED] != 0.0:
        if cells[c, TOPS.CELL_MEASURED] == 0.0:
            cells[c, TOPS.CELL_EST_TIME] = row[M.F_T_SEND] - row[M.K_T_CONTACT]
            cells[c, TOPS.CELL_T_CONTACT] = row[M.K_T_CONTACT]
        cells[c, TOPS.CELL_MEASURED] = 1.0


@njit(cache=True, error_model="numpy", inline="always")
def record_row(words, inputs, n, state_words, idx, t_s, xmx, xmy, xmz, vmx, vmy, vmz, fx, fy, fz,
               xhx, xhy, xhz, phase) -> None:
    """Row ``n`` of a recorder chunk (``rt.trial.OpRecorder``): the station record's words at
    ``idx`` and the tick's inputs (trial time [s], device position [m] and velocity [m/s],
    rendered force [N], operator hand [m] and phase, NaN for a real device)."""
    w = words[n]
    for j in range(idx.shape[0]):
        w[j] = state_words[idx[j]]
    r = inputs[n]
    r[0] = t_s
    r[1], r[2], r[3] = xmx, xmy, xmz
    r[4], r[5], r[6] = vmx, vmy, vmz
    r[7], r[8], r[9] = fx, fy, fz
    r[10], r[11], r[12] = xhx, xhy, xhz
    r[13] = phase


# ---- the handle

@structref.register
class OpTickType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((n, types.unliteral(t)) for n, t in fields)


class OpTick(structref.StructRefProxy):
    """Every array one OP tick reads or writes, by reference (see the module docstring)."""

    def __new__(cls, *fields):
        return structref.StructRefProxy.__new__(cls, *fields)


FIELDS = (
    # the OP station (stations.op.OpStation): state record, parameters, map, history, inbox, outbox
    # (not named "st": numba's generated constructor has a local variable of that name)
    "op_st", "op_p", "kmap", "hist", "inbox", "outbox",
    # the simulated operator and master device (sim.sides.OperatorSide); scratch copies for a real device
    "o_st", "o_p", "targets", "categories", "results", "perc_buf", "rng", "w_st", "w_p",
    # a real device's reading (x, y, z [m], vx, vy, vz [m/s]), written by Python before the call
    "xin",
    # LinkTally counters, ModelTracker cells and sequence numbers
    "tally", "cells", "cell_seq",
    # recorder: the state record as int64 words, the fields' word indices, the current chunk, its fill
    "state_words", "rec_idx", "rec_words", "rec_inputs", "rec_fill",
    # the decimated log row (OP_TRACE_FIELDS), the force limit [N], int counters, float outputs
    "trace", "f_max", "ctr", "out",
    # the log block (net.mcaplog.LogBlock: slots, their int64 view, fill) and its channels (LOG_*)
    "log_buf", "log_ibuf", "log_fill", "log_ch",
)
structref.define_proxy(OpTick, OpTickType, list(FIELDS))


# numba compiles a structref's constructor (StructRefProxy.__new__) at its first call in every
# process (0.2-0.6 s) and does not cache it; built inside a cached function it loads from the cache
@njit(cache=True)
def _new_op_tick(op_st, op_p, kmap, hist, inbox, outbox, o_st, o_p, targets, categories, results, perc_buf, rng, w_st,
                 w_p, xin, tally, cells, cell_seq, state_words, rec_idx, rec_words, rec_inputs, rec_fill, trace, f_max, ctr,
                 out, log_buf, log_ibuf, log_fill, log_ch):
    return OpTick(op_st, op_p, kmap, hist, inbox, outbox, o_st, o_p, targets, categories, results, perc_buf, rng, w_st,
                  w_p, xin, tally, cells, cell_seq, state_words, rec_idx, rec_words, rec_inputs, rec_fill, trace, f_max, ctr,
                  out, log_buf, log_ibuf, log_fill, log_ch)

# flags of the tick (argument)
IN_SIM = 1  # the simulated device: read it and step the simulated operator in the call
IN_MAY_START = 2  # arming and no re-arm pending: the trial starts when the TOP reports running
IN_RECORD = 4  # the trial is running or settling: record the tick (once started)
IN_LOG = 8  # a decimated log tick: fill the trace row
IN_PHASE_SHIFT = 8  # flags >> IN_PHASE_SHIFT: the runtime's phase (the trace record's "phase")

# flags of the result (result >> RES_SHIFT); the low bits are the number of commands to send
RES_SHIFT = 8
RES_WATCH = 1  # link stale, TOP status, telemetry seen or ever-linked changed: supervise
RES_STARTED = 2  # the trial started at this tick
RES_REC_FULL = 4  # the recorder's chunk is full: rotate it
RES_MODEL_ROWS = 8  # STIFFNESS or PLANE rows received (logged at every tick)
RES_FAULT = 16  # the device reading is not finite
RES_DONE = 32  # the simulated operator is done
RES_BAD_ROWS = 64  # outgoing rows with NaN/Inf dropped (counted in ctr[CTR_BAD_ROWS])
RES_LOG_FULL = 128  # the log block is more than half full: hand it to the logger now

# log_ch: logging on (0/1), the block channel of the trace record
LOG_ON, LOG_TRACE = range(2)
LOG_CH_LEN = 2

# ctr: int64 counters and the supervision's last values
CTR_BAD_ROWS, CTR_INBOX_DROPPED, CTR_PREV_STALE, CTR_PREV_STATUS, CTR_PREV_TELE, CTR_PREV_EVER = range(6)
CTR_TRACE_AT = 6  # the log block slot of this tick's trace record (-1: none): the runtime corrects its phase there
N_CTR = 7
# out: float64 values Python reads when it needs them
OUT_FX, OUT_FY, OUT_FZ, OUT_T0, OUT_XM, OUT_VM = 0, 1, 2, 3, 4, 7
N_OUT = 10

_SI = {n: i for i, n in enumerate(OPS.OP_STATE.names)}


@njit(cache=True, error_model="numpy")
def set_recorder_chunk(h, words, inputs) -> None:
    """Point the handle at a new recorder chunk (its fill array is shared and reset by the recorder)."""
    h.rec_words = words
    h.rec_inputs = inputs


@njit(cache=True, error_model="numpy")
def op_tick(h, rows, t_s, t0_s, flags, t_ns):
    """One OP tick at station time ``t_s`` [s]; ``rows`` the message rows received (n, MSG_LEN),
    ``t0_s`` the station time the trial started at [s] (NaN: not yet), ``flags`` the ``IN_*`` bits
    and the phase, ``t_ns`` the log time [ns] of the tick's log entries (with the log on: every
    received row of a logged tick but a TOP's commands, model updates always, the trace record).

    In the order of :meth:`~mdteleop.rt.op.OpRuntime.tick`: rows (a TOP's COMMAND rows are
    dropped; the others counted, tracked and copied into the bounded inbox), device reading,
    ``op_step`` (Eq. 1 rendering, Eqs. 3-4 displacement), the force checked again (finite, at
    most the device maximum), outgoing rows with NaN/Inf dropped, the trial start, the simulated
    operator's reaction (``operator_device_tick``), the recorder row, the log row. Returns the
    number of commands in ``outbox`` plus the ``RES_*`` flags shifted by ``RES_SHIFT``.
    """
    st = h.op_st
    s = st[0]
    ctr = h.ctr
    out = h.out
    res = 0
    # --- received rows
    inbox = h.inbox
    cap = inbox.shape[0]
    n_in = 0
    logging = h.log_ch[LOG_ON] != 0
    decim = (flags & IN_LOG) != 0
    for i in range(rows.shape[0]):
        r = rows[i]
        typ = r[M.F_TYPE]
        if typ == M.MSG_COMMAND:  # a TOP never sends commands: dropped
            continue
        model = typ == M.MSG_STIFFNESS or typ == M.MSG_PLANE
        if model:
            res |= RES_MODEL_ROWS
        if logging and (decim or model):
            log_row(h.log_buf, h.log_ibuf, h.log_fill, 0, t_ns, r)
        tally_row(h.tally, r)
        track_model_row(h.cells, h.cell_seq, r)
        if n_in < cap:
            for j in range(M.MSG_LEN):
                inbox[n_in, j] = r[j]
            n_in += 1
        else:  # bounded: later rows of a kind supersede earlier ones anyway
            ctr[CTR_INBOX_DROPPED] += 1
    # --- device reading
    sim = (flags & IN_SIM) != 0
    if sim:
        ws = h.w_st[0]
        xmx, xmy, xmz, vmx, vmy, vmz = ws.xm_x, ws.xm_y, ws.xm_z, ws.vm_x, ws.vm_y, ws.vm_z
    else:
        xin = h.xin
        xmx, xmy, xmz, vmx, vmy, vmz = xin[0], xin[1], xin[2], xin[3], xin[4], xin[5]
    out[OUT_XM], out[OUT_XM + 1], out[OUT_XM + 2] = xmx, xmy, xmz
    out[OUT_VM], out[OUT_VM + 1], out[OUT_VM + 2] = vmx, vmy, vmz
    if not (math.isfinite(xmx) and math.isfinite(xmy) and math.isfinite(xmz)
            and math.isfinite(vmx) and math.isfinite(vmy) and math.isfinite(vmz)):
        res |= RES_FAULT
    # --- the station (the simulator's code)
    outbox = h.outbox
    n_out = OPS.op_step(st, h.op_p, h.kmap, h.hist, inbox, n_in, outbox, xmx, xmy, xmz, vmx, vmy, vmz, t_s)
    fx, fy, fz = limit_force(s.fx, s.fy, s.fz, h.f_max)
    out[OUT_FX], out[OUT_FY], out[OUT_FZ] = fx, fy, fz
    # a command with NaN is never sent: the TOP's watchdog holds the robot
    n_ok = keep_finite_rows(outbox, n_out)
    if n_ok != n_out:
        ctr[CTR_BAD_ROWS] += n_out - n_ok
        res |= RES_BAD_ROWS
    # --- supervision: Python looks only when one of these changed
    stale = s.link_stale
    status = s.top_status
    tele = 1 if s.tele_seq >= 0.0 else 0
    if (stale != ctr[CTR_PREV_STALE] or status != ctr[CTR_PREV_STATUS] or tele != ctr[CTR_PREV_TELE]
            or s.ever_linked != ctr[CTR_PREV_EVER]):
        res |= RES_WATCH
        ctr[CTR_PREV_STALE], ctr[CTR_PREV_STATUS], ctr[CTR_PREV_TELE], ctr[CTR_PREV_EVER] = (
            stale, status, tele, s.ever_linked)
    # --- the trial starts when the TOP runs after the operator's arm request was confirmed
    started = t0_s == t0_s
    if not started and (flags & IN_MAY_START) != 0 and status == TOPS.TOP_RUNNING:
        t0_s = t_s
        started = True
        res |= RES_STARTED
    out[OUT_T0] = t0_s
    t_trial = t_s - t0_s if started else math.nan
    # --- the simulated operator reacts, its device moves (the simulator's code)
    o_st = h.o_st
    if sim and started:
        O.operator_device_tick(o_st, h.o_p, h.targets, h.categories, h.results, h.perc_buf, h.rng, h.w_st[0],
                               h.w_p[0], fx, fy, fz, s.video_contact != 0, s.video_x, s.video_y, s.video_z, t_trial)
    if sim and o_st[0].done != 0:
        res |= RES_DONE
    # --- recorder row
    if started and ((flags & IN_RECORD) != 0 or (res & RES_STARTED) != 0):
        fill = h.rec_fill
        if sim:
            o = o_st[0]
            xhx, xhy, xhz, ph = o.xh_x, o.xh_y, o.xh_z, float(o.phase)
        else:
            xhx = xhy = xhz = ph = math.nan
        record_row(h.rec_words, h.rec_inputs, fill[0], h.state_words, h.rec_idx, t_trial, xmx, xmy, xmz,
                   vmx, vmy, vmz, fx, fy, fz, xhx, xhy, xhz, ph)
        fill[0] += 1
        if fill[0] >= h.rec_words.shape[0]:
            res |= RES_REC_FULL
    # --- log row (OP_TRACE_FIELDS; the phase is the runtime's at the call, corrected by it if it changes)
    if decim:
        g = h.trace
        g[0], g[1], g[2] = t_trial, t_s, float(flags >> IN_PHASE_SHIFT)
        g[3], g[4], g[5], g[6], g[7], g[8] = xmx, xmy, xmz, vmx, vmy, vmz
        g[9], g[10], g[11], g[12] = fx, fy, fz, math.sqrt(fx * fx + fy * fy + fz * fz)
        g[13], g[14], g[15], g[16] = s.xs_x, s.xs_y, s.xs_z, s.fe_n
        g[17], g[18], g[19], g[20], g[21] = s.sigma_m, s.d_m - s.sigma_m, s.k_n_per_m, s.pen_m, s.jump_n
        g[22], g[23], g[24], g[25] = s.video_contact, s.video_x, s.video_y, s.video_z
        g[26], g[27], g[28], g[29], g[30] = s.delay_est_s, s.energy_j, s.link_gain, stale, status
        g[31], g[32] = s.cell_measured, s.arm_request
        if logging:
            ctr[CTR_TRACE_AT] = log_row(h.log_buf, h.log_ibuf, h.log_fill, h.log_ch[LOG_TRACE], t_ns, g)
    if logging and log_half_full(h.log_buf, h.log_fill):
        res |= RES_LOG_FULL
    return n_ok | (res << RES_SHIFT)


N_TRACE = 33  # len(rt.op.OP_TRACE_FIELDS)


def make_op_tick(station, side, tally, model, recorder, f_max_n: float, block=None, trace_channel: int = 0):
    """The handle of one OP runtime: ``station`` its ``OpStation``, ``side`` the simulated
    operator's ``OperatorSide`` (for a real device a scratch one that is never stepped: the
    handle's field types must not depend on the device, or the call would compile once more),
    ``tally`` / ``model`` / ``recorder`` its ``rt.trial`` LinkTally / ModelTracker / OpRecorder,
    ``f_max_n`` the device maximum force [N]; ``block`` the ``net.mcaplog.LogBlock`` the tick writes
    its log entries into and ``trace_channel`` its block channel of the trace record (None: no log).

    Returns (handle, arrays): ``arrays`` holds the handle's own arrays for Python (a
    structref's fields are not attributes of its Python proxy): ``xin``, ``ctr``, ``out``, ``trace``."""
    arrays = SimpleNamespace(xin=np.zeros(6), ctr=np.zeros(N_CTR, dtype=np.int64), out=np.zeros(N_OUT),
                             trace=np.zeros(N_TRACE))
    arrays.ctr[CTR_PREV_STALE:CTR_PREV_EVER + 1] = -2  # nothing seen yet: the first tick is supervised
    arrays.ctr[CTR_TRACE_AT] = -1
    log_ch = np.zeros(LOG_CH_LEN, dtype=np.int64)
    buf, ibuf, fill = block_arrays(block)
    if block is not None:
        log_ch[LOG_ON], log_ch[LOG_TRACE] = 1, trace_channel
    h = _new_op_tick(station.st, station.p, station.kmap, station.hist, station.inbox, station.outbox,
                     side.o_st, side.o_p, side.targets, side.categories, side.results, side.perc_buf, side.rng,
                     side.w_st, side.w_p, arrays.xin, tally.counters, model.cells, model.seq,
                     station.st.view(np.int64), recorder.state_index, recorder.words, recorder.inputs, recorder.fill,
                     arrays.trace, float(f_max_n), arrays.ctr, arrays.out, buf, ibuf, fill, log_ch)
    return h, arrays


def warm_up_op_tick(sc) -> float:
    """Compile (or load from the disk cache) :func:`op_tick` for the row arrays the link delivers
    (writable and read-only), on scratch objects, before a real-time loop; returns the time it took [s]."""
    import time

    from mdteleop.rt.trial import LinkTally, ModelTracker, OpRecorder
    from mdteleop.sim import runner as R
    from mdteleop.sim.sides import OperatorSide

    t0 = time.perf_counter()
    pr = R.build_params(sc)
    st = OPS.OpStation(pr["op"].copy(), np.asarray(sc.op.k_init_n_per_m, dtype=np.float64))
    side = OperatorSide(sc, np.random.default_rng(0))
    n_cells = int(pr["op"][0]["nu"] * pr["op"][0]["nv"])
    from mdteleop.net.mcaplog import LogBlock

    h, _ = make_op_tick(st, side, LinkTally(), ModelTracker(n_cells), OpRecorder(chunk_rows=4), float(sc.world.device_f_max_n),
                        LogBlock(), 1)
    rows = np.zeros((1, M.MSG_LEN))
    rows[0, M.F_TYPE] = M.MSG_TELEMETRY
    frozen = rows.copy()
    frozen.flags.writeable = False
    for k, r in enumerate((rows, frozen, rows[:0])):
        op_tick(h, r, k * sc.dt_s, 0.0, IN_SIM | IN_RECORD | IN_LOG, 0)
    set_recorder_chunk(h, np.zeros((4, len(OpRecorder.STATE_FIELDS)), dtype=np.int64), np.zeros((4, OpRecorder.N_IN)))
    return time.perf_counter() - t0
