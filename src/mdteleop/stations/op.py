"""The operator-side (OP) station: local model, MMT/MDT rendering, delay estimate.

``op_step`` is one control tick: it takes the device state and the messages received
since the last tick, updates the local model (plane, stiffness map), the round-trip delay
estimate and, for MDT, the model displacement (Eqs. 3-4 with the rules of SPEC §2.4),
renders the force (Eq. 1), and writes the outgoing command. Time is passed in; there is
no clock, socket or thread here. The simulator calls ``op_step`` from its compiled loop;
the real-time runtime calls it through ``OpStation``. It is the same code.

Arrays owned by a station (all float64):
  * ``st``   OP_STATE record (length-1 structured array), mutable state;
  * ``p``    OP_PARAMS record, parameters;
  * ``kmap`` stiffness map, (n_cells, MAP_COLS) (see ``core.model``);
  * ``hist`` master position history, (n_hist, 4): x, y, z [m], t [s] (see ``core.displacement``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mdteleop.core import messages as M
from mdteleop.core.delay import delay_update, rtt_sample
from mdteleop.core.displacement import (
    apply_contact_rules,
    history_lookup,
    history_push,
    new_history,
    shift_formula,
    tangential_offset,
)
from mdteleop.core.geometry import plane_basis, plane_coords_in
from mdteleop.core.model import MAP_COLS, MAP_K, MAP_MEASURED, MAP_REL_STD, MAP_T_UPDATE, cell_index
from mdteleop.core.records import copy_record, make_record
from mdteleop.core.rendering import render_plane, saturate3
from mdteleop.stations import fill_inbox

MAP_SEQ = MAP_COLS  # extra column of the OP map: sequence number of the last update applied
MAP_PREV_K = MAP_COLS + 1  # extra column: stiffness before the last update (model-jump metric)
OP_MAP_COLS = MAP_COLS + 2

OP_PARAMS = np.dtype([
    ("dt_s", "f8"),  # control period [s]
    ("mdt", "i8"),  # 1: model-displaced teleoperation (methods mdt, mdt-dt), 0: MMT
    ("limit_m", "f8"),  # x_limit, maximum plane shift [m]
    ("include_dt", "i8"),  # 1: method mdt-dt, compensates T̂d + Δt + margin; 0: T̂d only (the paper's mdt)
    ("measuring_time_s", "f8"),  # Δt, how long after contact the TOP has the stiffness [s] (0: virtual scene)
    ("video_extra_s", "f8"),  # extra video latency to compensate as well [s]
    ("margin_s", "f8"),  # added with Δt: the TOP's contact detection and sensing latency [s]
    ("damping_n_s_per_m", "f8"),  # rendering damping on the penetration rate [N s/m]
    ("f_max_n", "f8"),  # device maximum force [N]
    ("u0_m", "f8"), ("v0_m", "f8"), ("cell_u_m", "f8"), ("cell_v_m", "f8"),  # map grid
    ("nu", "i8"), ("nv", "i8"),
    ("delay_alpha", "f8"),  # EWMA weight per round-trip sample
    ("delay_max_rate", "f8"),  # max rate of change of the estimate [s/s]
    ("stale_s", "f8"),  # telemetry older than this: link stale, force ramps to zero [s]
    ("ramp_s", "f8"),  # duration of the force ramp on link loss / return [s]
])

OP_STATE = np.dtype([
    ("tick", "i8"), ("t_s", "f8"),
    ("cmd_seq", "i8"),
    ("plane_valid", "i8"), ("nx", "f8"), ("ny", "f8"), ("nz", "f8"), ("d_m", "f8"), ("plane_seq", "f8"),
    ("sigma_m", "f8"),  # actual normal shift sigma_act [m]
    ("tx_m", "f8"), ("ty_m", "f8"), ("tz_m", "f8"),  # tangential map-lookup offset [m]
    ("in_contact", "i8"), ("pen_m", "f8"), ("height_prev_m", "f8"),
    ("delay_est_s", "f8"), ("delay_n", "i8"), ("t_last_rtt_s", "f8"), ("echo_seq", "f8"),
    ("tele_seq", "f8"), ("t_last_tele_s", "f8"), ("ever_linked", "i8"),
    ("xs_x", "f8"), ("xs_y", "f8"), ("xs_z", "f8"), ("fe_n", "f8"), ("top_status", "i8"),
    ("video_seq", "f8"), ("video_t_capture_s", "f8"), ("video_contact", "i8"), ("video_depth_m", "f8"),
    ("video_x", "f8"), ("video_y", "f8"), ("video_z", "f8"), ("t_video_display_s", "f8"),
    ("fx", "f8"), ("fy", "f8"), ("fz", "f8"),  # force to the device [N]
    ("k_n_per_m", "f8"), ("cell", "i8"), ("cell_measured", "i8"),
    ("jump_n", "f8"),  # force change caused by model updates at this tick [N]
    ("n_updates", "i8"),
    ("energy_j", "f8"),  # passivity observer: energy delivered to the operator [J]
    ("px", "f8"), ("py", "f8"), ("pz", "f8"),  # previous master position
    ("pfx", "f8"), ("pfy", "f8"), ("pfz", "f8"),  # previous force
    ("link_gain", "f8"), ("link_stale", "i8"),
    ("arm_request", "i8"),
    ("hist_head", "i8"), ("hist_count", "i8"),
    ("hist_age", "i8"),  # age of the history sample the last lookup found (-1: none), its next hint
    ("rx_telemetry", "i8"), ("rx_model", "i8"), ("rx_video", "i8"), ("rx_stale", "i8"),
    # plane_basis of the model plane (n), computed when a plane update is applied
    ("e1x", "f8"), ("e1y", "f8"), ("e1z", "f8"), ("e2x", "f8"), ("e2y", "f8"), ("e2z", "f8"),
])

OP_OUTBOX = 4


@njit(cache=True, error_model="numpy", inline="always")
def op_receive(s, q, kmap, inbox: np.ndarray, n_in: int, t_s: float) -> tuple[int, float, float, float, float]:
    """Apply the messages received this tick.

    Returns (n_applied, old_nx, old_ny, old_nz, old_d): the number of model updates
    that changed the model, and the plane before them, so the caller can measure the model
    jump. A stiffness update keeps the cell's previous value in column ``MAP_PREV_K``.
    Messages older than the newest of their kind (by sequence number) are dropped.
    """
    n_applied = 0
    onx, ony, onz, od = s.nx, s.ny, s.nz, s.d_m
    n_cells = kmap.shape[0]
    for i in range(n_in):
        m = inbox[i]
        typ = int(m[M.F_TYPE])
        seq = m[M.F_SEQ]
        if typ == M.MSG_TELEMETRY:
            s.rx_telemetry += 1
            if seq <= s.tele_seq:
                s.rx_stale += 1
                continue
            s.tele_seq = seq
            s.t_last_tele_s = t_s
            s.ever_linked = 1
            s.xs_x = m[M.T_X]
            s.xs_y = m[M.T_X + 1]
            s.xs_z = m[M.T_X + 2]
            s.fe_n = math.sqrt(m[M.T_F] ** 2 + m[M.T_F + 1] ** 2 + m[M.T_F + 2] ** 2)
            s.top_status = int(m[M.T_STATUS])
            es = m[M.T_ECHO_SEQ]
            if es >= 0.0 and es > s.echo_seq:
                s.echo_seq = es
                sample = rtt_sample(t_s, m[M.T_ECHO_T], m[M.T_HOLD])
                el = t_s - s.t_last_rtt_s if s.delay_n > 0 else 0.0
                s.delay_est_s = delay_update(s.delay_est_s, s.delay_n, sample, q.delay_alpha, q.delay_max_rate, el)
                s.delay_n += 1
                s.t_last_rtt_s = t_s
        elif typ == M.MSG_STIFFNESS:
            s.rx_model += 1
            c = int(m[M.K_CELL])
            k = m[M.K_VALUE]
            if c < 0 or c >= n_cells or not (k > 0.0) or not math.isfinite(k):
                continue
            if seq <= kmap[c, MAP_SEQ]:
                s.rx_stale += 1
                continue
            kmap[c, MAP_SEQ] = seq
            if kmap[c, MAP_K] != k or kmap[c, MAP_MEASURED] != m[M.K_MEASURED]:
                if kmap[c, MAP_T_UPDATE] != t_s:  # keep the value from before this tick
                    kmap[c, MAP_PREV_K] = kmap[c, MAP_K]
                kmap[c, MAP_K] = k
                kmap[c, MAP_MEASURED] = m[M.K_MEASURED]
                kmap[c, MAP_REL_STD] = m[M.K_REL_STD]
                kmap[c, MAP_T_UPDATE] = t_s
                n_applied += 1
        elif typ == M.MSG_PLANE:
            s.rx_model += 1
            if seq <= s.plane_seq:
                s.rx_stale += 1
                continue
            nx, ny, nz, d = m[M.P_N], m[M.P_N + 1], m[M.P_N + 2], m[M.P_D]
            nn = math.sqrt(nx * nx + ny * ny + nz * nz)
            if not (abs(nn - 1.0) < 1e-6) or not math.isfinite(d):
                continue
            s.plane_seq = seq
            s.nx, s.ny, s.nz, s.d_m = nx, ny, nz, d
            s.e1x, s.e1y, s.e1z, s.e2x, s.e2y, s.e2z = plane_basis(nx, ny, nz)
            if s.plane_valid == 0:
                s.plane_valid = 1
                onx, ony, onz, od = nx, ny, nz, d  # first plane: nothing to jump from
            else:
                n_applied += 1
        elif typ == M.MSG_VIDEO:
            s.rx_video += 1
            if seq <= s.video_seq:
                s.rx_stale += 1
                continue
            s.video_seq = seq
            s.video_t_capture_s = m[M.V_T_CAPTURE]
            s.video_x = m[M.V_X]
            s.video_y = m[M.V_X + 1]
            s.video_z = m[M.V_X + 2]
            s.video_contact = 1 if m[M.V_CONTACT] != 0.0 else 0
            s.video_depth_m = m[M.V_DEPTH]
            s.t_video_display_s = t_s
    return n_applied, onx, ony, onz, od


@njit(cache=True, error_model="numpy", inline="always")
def op_step(
    st: np.ndarray, p: np.ndarray, kmap: np.ndarray, hist: np.ndarray,
    inbox: np.ndarray, n_in: int, outbox: np.ndarray,
    xmx: float, xmy: float, xmz: float, vmx: float, vmy: float, vmz: float,
    t_s: float,
) -> int:
    """One OP tick at time ``t_s`` [s] with master position x_m [m] and velocity v_m [m/s].

    Reads ``inbox[:n_in]`` (message rows), writes the force to ``st`` fields fx, fy, fz
    [N] and the outgoing messages to ``outbox``; returns how many were written.
    ``op_receive`` then ``op_control``.
    """
    # --- model updates, telemetry (delay estimate), video
    n_upd, onx, ony, onz, od = op_receive(st[0], p[0], kmap, inbox, n_in, t_s)
    return op_control(st, p, kmap, hist, n_upd, onx, ony, onz, od, outbox, 0, xmx, xmy, xmz, vmx, vmy, vmz, t_s)


@njit(cache=True, error_model="numpy", inline="always")
def op_control(
    st: np.ndarray, p: np.ndarray, kmap: np.ndarray, hist: np.ndarray,
    n_upd: int, onx: float, ony: float, onz: float, od: float, outbox: np.ndarray, row: int,
    xmx: float, xmy: float, xmz: float, vmx: float, vmy: float, vmz: float,
    t_s: float,
) -> int:
    """The rest of an OP tick after ``op_receive`` of this tick's messages (``op_step``):
    displacement (Eqs. 3-4), rendering (Eq. 1), link supervision, passivity observer and the
    outgoing command. ``n_upd`` and the plane before the updates (``onx, ony, onz, od``) are
    what ``op_receive`` returned (summed / the first, when the messages came in several
    calls, as the simulator's loop reads each channel's rows in place). Writes one row, the
    command, to ``outbox[row]`` (the simulator's loop passes a row of the forward channel's
    timing wheel, so the command is written where it is delivered from, with no copy) and
    returns 1, the number of rows written.
    """
    s = st[0]
    q = p[0]
    s.t_s = t_s
    s.tick += 1

    # --- master history and model displacement (Eqs. 3-4, SPEC §2.4)
    s.hist_head, s.hist_count = history_push(hist, s.hist_head, s.hist_count, t_s, xmx, xmy, xmz)
    nx, ny, nz, d = s.nx, s.ny, s.nz, s.d_m
    sigma = 0.0
    if q.mdt != 0 and s.plane_valid != 0:
        t_comp = s.delay_est_s + q.video_extra_s
        if q.include_dt != 0:
            t_comp += q.measuring_time_s + q.margin_s
        # started from last tick's pair, one sample older after the push above
        lx, ly, lz, s.hist_age = history_lookup(hist, s.hist_head, s.hist_count, t_s - t_comp,
                                                s.hist_age + 1 if s.hist_age >= 0 else -1)
        sx, sy, sz = xmx - lx, xmy - ly, xmz - lz
        sig_f = shift_formula(sx, sy, sz, nx, ny, nz, q.limit_m)
        in_c = s.in_contact != 0
        sigma = apply_contact_rules(sig_f, s.sigma_m, in_c, d, s.height_prev_m)
        if not in_c:
            s.tx_m, s.ty_m, s.tz_m = tangential_offset(sx, sy, sz, nx, ny, nz, q.limit_m)
    else:
        s.tx_m, s.ty_m, s.tz_m = 0.0, 0.0, 0.0
    s.sigma_m = sigma

    # --- rendering (Eq. 1) on the displaced plane with the map read at the shifted point
    fx, fy, fz, pen = 0.0, 0.0, 0.0, -1.0
    if s.plane_valid != 0:
        u1, u2 = plane_coords_in(xmx - s.tx_m, xmy - s.ty_m, xmz - s.tz_m, nx, ny, nz, d,
                                 s.e1x, s.e1y, s.e1z, s.e2x, s.e2y, s.e2z)
        c = cell_index(u1, u2, q.u0_m, q.v0_m, q.cell_u_m, q.cell_v_m, q.nu, q.nv)
        k = kmap[c, MAP_K]
        s.cell = c
        s.cell_measured = 1 if kmap[c, MAP_MEASURED] != 0.0 else 0
        s.k_n_per_m = k
        fx, fy, fz, pen = render_plane(xmx, xmy, xmz, vmx, vmy, vmz, nx, ny, nz, d - sigma,
                                       k, q.damping_n_s_per_m, q.f_max_n)
        jump = 0.0
        if n_upd > 0:
            # model jump: the force change the update alone causes at this master position
            ko = kmap[c, MAP_PREV_K] if kmap[c, MAP_T_UPDATE] == t_s else k
            gx, gy, gz, _ = render_plane(xmx, xmy, xmz, vmx, vmy, vmz, onx, ony, onz, od - sigma,
                                         ko, q.damping_n_s_per_m, q.f_max_n)
            jump = math.sqrt((fx - gx) ** 2 + (fy - gy) ** 2 + (fz - gz) ** 2)
        s.jump_n = jump
        s.n_updates += n_upd
    else:
        s.jump_n = 0.0
    s.pen_m = pen
    s.in_contact = 1 if pen > 0.0 else 0
    s.height_prev_m = nx * xmx + ny * xmy + nz * xmz

    # --- link supervision: a stale link ramps the force to zero, a live one back up
    stale = s.ever_linked == 0 or (t_s - s.t_last_tele_s) > q.stale_s
    s.link_stale = 1 if stale else 0
    step = q.dt_s / q.ramp_s if q.ramp_s > 0.0 else 1.0
    if stale:
        s.link_gain = max(0.0, s.link_gain - step)
    else:
        s.link_gain = min(1.0, s.link_gain + step)
    fx, fy, fz = saturate3(fx * s.link_gain, fy * s.link_gain, fz * s.link_gain, q.f_max_n)
    s.fx, s.fy, s.fz = fx, fy, fz

    # --- passivity observer (trapezoidal: exact for a linear spring)
    if math.isfinite(xmx) and math.isfinite(xmy) and math.isfinite(xmz):
        if s.tick > 1:
            de = 0.5 * ((fx + s.pfx) * (xmx - s.px) + (fy + s.pfy) * (xmy - s.py) + (fz + s.pfz) * (xmz - s.pz))
            if math.isfinite(de):  # an absurd reading (overflow) is not energy
                s.energy_j += de
        s.px, s.py, s.pz = xmx, xmy, xmz
        s.pfx, s.pfy, s.pfz = fx, fy, fz
    # a non-finite device reading renders zero force; it is sent on, and the TOP refuses it

    # --- outgoing command
    s.cmd_seq += 1
    o = outbox[row]
    for j in range(M.MSG_LEN):
        o[j] = 0.0
    o[M.F_TYPE] = M.MSG_COMMAND
    o[M.F_SEQ] = s.cmd_seq
    o[M.F_T_SEND] = t_s
    o[M.C_X], o[M.C_X + 1], o[M.C_X + 2] = xmx, xmy, xmz
    o[M.C_V], o[M.C_V + 1], o[M.C_V + 2] = vmx, vmy, vmz
    o[M.C_F], o[M.C_F + 1], o[M.C_F + 2] = fx, fy, fz
    o[M.C_ARM] = 1.0 if s.arm_request != 0 else 0.0
    return 1


def new_op_map(n_cells: int, k_init_n_per_m: float | np.ndarray) -> np.ndarray:
    """OP stiffness map: prior everywhere, no update applied yet."""
    m = np.zeros((n_cells, OP_MAP_COLS))
    m[:, MAP_K] = k_init_n_per_m
    m[:, MAP_T_UPDATE] = -np.inf
    m[:, MAP_SEQ] = -1.0
    return m


# the initial OP state, built once and copied for every station or trial
_OP_STATE0 = make_record(OP_STATE, plane_seq=-1.0, tele_seq=-1.0, video_seq=-1.0, echo_seq=-1.0, hist_head=-1,
                         hist_age=-1, cell=0)


def new_op_state() -> np.ndarray:
    return copy_record(_OP_STATE0)


def history_length(p: np.ndarray, max_delay_s: float = 4.0) -> int:
    """Ticks of master history to keep: enough for ``max_delay_s`` of compensation."""
    return int(math.ceil(max_delay_s / float(p[0]["dt_s"]))) + 2


class OpStation:
    """The OP station for drivers outside compiled code (real-time runtime, tests).

    Holds the state arrays and calls the same ``op_step`` the simulator uses.

    >>> op = OpStation(params, k_init_n_per_m=500.0)          # doctest: +SKIP
    >>> force, out = op.step(t_s, (x, y, z), (vx, vy, vz), rows)  # doctest: +SKIP
    """

    def __init__(self, params: np.ndarray, k_init_n_per_m: float | np.ndarray, max_delay_s: float = 4.0,
                 max_inbox: int = 256):
        if params.dtype != OP_PARAMS:
            raise TypeError("params must be an OP_PARAMS record")
        self.p = params
        n_cells = int(params[0]["nu"] * params[0]["nv"])
        self.kmap = new_op_map(n_cells, k_init_n_per_m)
        self.hist = new_history(history_length(params, max_delay_s))
        self.st = new_op_state()
        self.inbox = np.zeros((max_inbox, M.MSG_LEN))
        self.outbox = np.zeros((OP_OUTBOX, M.MSG_LEN))
        self.dropped = 0  # rows beyond the inbox capacity of a tick

    @property
    def state(self) -> np.void:
        return self.st[0]

    def reset_receive_sequences(self) -> None:
        """Forget the peer's sequence numbers (a restarted TOP numbers its rows from 0 again);
        the model, the delay estimate and the rest of the state are kept."""
        st = self.st[0]
        for f in ("tele_seq", "video_seq", "plane_seq", "echo_seq"):
            st[f] = -1.0
        self.kmap[:, MAP_SEQ] = -1.0

    def step(self, t_s: float, x_m, v_m, rows=()) -> tuple[tuple[float, float, float], np.ndarray]:
        """One tick; ``rows`` are received message rows. Returns (force [N], outgoing rows)."""
        n, dropped = fill_inbox(self.inbox, rows)
        self.dropped += dropped
        n_out = op_step(self.st, self.p, self.kmap, self.hist, self.inbox, n, self.outbox,
                        float(x_m[0]), float(x_m[1]), float(x_m[2]),
                        float(v_m[0]), float(v_m[1]), float(v_m[2]), float(t_s))
        s = self.st[0]
        return (float(s["fx"]), float(s["fy"]), float(s["fz"])), self.outbox[:n_out].copy()
