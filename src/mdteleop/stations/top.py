"""The teleoperator-side (TOP) station: slave control, plane fitting, stiffness estimation.

``top_step`` is one control tick: it takes the newest valid command, the slave state
and the sensor readings (force sensor, distance sensors, a camera frame when one is
ready), and produces the slave actuator force (Eq. 2), the plane estimate from the
distance sensors (least squares), the online stiffness estimate (RLS) with its release
and deadband policy, and the outgoing telemetry (with the echo for the OP's delay
estimate), model updates and video frames. It also supervises the link: no valid
command for ``watchdog_s`` -> hold; ``stop_s`` later -> safe stop, which only an explicit
re-arm from the operator ends. Time is passed in; no clock, socket or thread here.

Arrays owned by the station (float64):
  * ``st``    TOP_STATE record; ``p`` TOP_PARAMS record;
  * ``cells`` per map cell, (n_cells, CELL_COLS): what was sent and what is pending;
  * ``rls``   stiffness estimator state (``core.estimation``);
  * ``fitbuf`` ring of distance-sensor hit points, (n_fit, 3) [m];
  * ``sensor_geom`` ray offsets from the tool point and unit directions, (n_sensors, 6).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mdteleop.core import messages as M
from mdteleop.core.estimation import (
    RLS_N,
    deadband_exceeded,
    new_rls,
    release_due,
    rls_k,
    rls_rel_std,
    rls_reset,
    rls_update,
)
from mdteleop.core.geometry import fit_plane, plane_basis, plane_coords_in
from mdteleop.core.model import cell_index
from mdteleop.core.records import copy_record, make_record
from mdteleop.core.rendering import limit_force
from mdteleop.core.ring import ring_next
from mdteleop.core.slave import slave_force
from mdteleop.stations import fill_inbox

TOP_RUNNING = 0
TOP_HOLD = 1
TOP_STOPPED = 2
TOP_STATUS_NAMES = ("running", "hold", "stopped")

# per-cell bookkeeping columns
CELL_K_SENT = 0  # last stiffness sent [N/m] (0: none)
CELL_MEASURED = 1  # 1.0 once a measured value was released
CELL_REPEATS = 2  # sends still pending for loss protection
CELL_NEXT_T = 3  # TOP time of the next pending send [s]
CELL_REL_STD = 4  # relative std of the value sent
CELL_T_CONTACT = 5  # contact onset that produced the value [s]
CELL_EST_TIME = 6  # measuring time of the first release: release - contact onset [s] (0: none)
CELL_K_REPORTED = 7  # stiffness a virtual environment reports for the cell [N/m] (0: measured)
CELL_COLS = 8

TOP_PARAMS = np.dtype([
    ("dt_s", "f8"),
    ("kp_n_per_m", "f8"), ("kd_n_s_per_m", "f8"), ("b_ff_n_s_per_m", "f8"),
    ("kd_contact_n_s_per_m", "f8"),  # normal damping while in contact (force-control D part)
    ("f_thresh_n", "f8"), ("f_max_n", "f8"),
    ("v_max_m_per_s", "f8"),  # reference velocity limit
    ("contact_force_n", "f8"),  # measured normal force above which the slave is in contact
    ("contact_margin_m", "f8"),  # cap on within this height above the estimated plane
    ("measuring_time_s", "f8"), ("min_samples", "f8"), ("release_rel_std", "f8"),
    ("deadband_rel", "f8"), ("rls_lambda", "f8"),
    ("update_rel_std", "f8"),  # a sent estimate is replaced only at this relative std or better
    ("fs_cutoff_hz", "f8"),  # force sensor bandwidth: the regressors get the same low-pass (0: none)
    ("k_min_n_per_m", "f8"), ("k_max_n_per_m", "f8"),  # plausible stiffness range (clamp)
    ("repeat_count", "i8"), ("repeat_interval_s", "f8"), ("refresh_s", "f8"),
    ("update_min_interval_s", "f8"),  # minimum time between deadband updates of a cell
    ("u0_m", "f8"), ("v0_m", "f8"), ("cell_u_m", "f8"), ("cell_v_m", "f8"), ("nu", "i8"), ("nv", "i8"),
    ("plane_deadband_m", "f8"), ("plane_deadband_rad", "f8"), ("min_fit_points", "i8"),
    ("watchdog_s", "f8"), ("stop_s", "f8"),
    ("max_cmd_age_s", "f8"),  # commands older than this (by synchronised clock) are rejected
    ("clock_offset_s", "f8"),  # TOP clock minus OP clock, if known
    ("clock_synced", "i8"),
    ("cmd_age_ref_s", "f8"),  # age of a command on the fastest path [s] (< 0: unknown, lateness check off)
    ("max_cmd_late_s", "f8"),  # a command older than cmd_age_ref_s + this is late (rejected) [s]
    ("ws_half_m", "f8"),  # the reference stays inside |x_i| <= ws_half_m (0: no workspace bound) [m]
    ("fs_alpha", "f8"),  # lowpass_alpha(fs_cutoff_hz, dt_s), derived once (runner.build_params)
])

TOP_STATE = np.dtype([
    ("tick", "i8"), ("t_s", "f8"), ("status", "i8"), ("armed", "i8"),
    ("cmd_seq", "f8"), ("cmd_t_send_s", "f8"), ("t_cmd_recv_s", "f8"), ("have_cmd", "i8"),
    ("xr_x", "f8"), ("xr_y", "f8"), ("xr_z", "f8"), ("vr_x", "f8"), ("vr_y", "f8"), ("vr_z", "f8"),
    ("fm_x", "f8"), ("fm_y", "f8"), ("fm_z", "f8"),
    ("hold_x", "f8"), ("hold_y", "f8"), ("hold_z", "f8"),
    ("ref_x", "f8"), ("ref_y", "f8"), ("ref_z", "f8"), ("ref_valid", "i8"),  # rate-limited reference [m]
    ("tele_seq", "i8"), ("model_seq", "i8"), ("video_seq", "i8"),
    ("plane_valid", "i8"), ("nx", "f8"), ("ny", "f8"), ("nz", "f8"), ("d_m", "f8"), ("rms_m", "f8"),
    ("sent_nx", "f8"), ("sent_ny", "f8"), ("sent_nz", "f8"), ("sent_d_m", "f8"),
    ("plane_repeats", "i8"), ("plane_next_t_s", "f8"),
    ("fit_head", "i8"), ("fit_count", "i8"), ("fit_new", "i8"),
    ("in_contact", "i8"), ("t_contact_s", "f8"), ("contact_cell", "i8"), ("released", "i8"),
    ("last_update_t_s", "f8"), ("t_refresh_s", "f8"),
    ("fx", "f8"), ("fy", "f8"), ("fz", "f8"),  # actuator force [N]
    ("fn_meas_n", "f8"), ("pen_m", "f8"), ("k_est_n_per_m", "f8"),
    ("pen_f_m", "f8"), ("rate_f_m_per_s", "f8"), ("one_f", "f8"),  # regressors through the force sensor's filter
    ("rx_commands", "i8"), ("rx_stale", "i8"), ("rx_old", "i8"), ("rx_bad", "i8"),
    ("n_watchdog", "i8"),
    ("rx_late", "i8"),  # commands later than max_cmd_late_s behind the fastest path
    ("gap_s", "f8"),  # time since the previous tick [s] (one period unless the loop stalled)
    ("n_stalls", "i8"),  # gaps longer than watchdog_s while running or holding
    # plane_basis of the plane in use (the estimate, or n = z before the first one)
    ("e1x", "f8"), ("e1y", "f8"), ("e1z", "f8"), ("e2x", "f8"), ("e2y", "f8"), ("e2z", "f8"),
])

TOP_MAX_OUT_EXTRA = 4  # telemetry, plane, video, spare


@njit(cache=True, error_model="numpy", inline="always")
def _clear(o: np.ndarray) -> None:
    for j in range(M.MSG_LEN):
        o[j] = 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _put_stiffness(s, cells: np.ndarray, c: int, outbox: np.ndarray, n_out: int, t_s: float) -> int:
    s.model_seq += 1
    o = outbox[n_out]
    _clear(o)
    o[M.F_TYPE] = M.MSG_STIFFNESS
    o[M.F_SEQ] = s.model_seq
    o[M.F_T_SEND] = t_s
    o[M.K_CELL] = c
    o[M.K_VALUE] = cells[c, CELL_K_SENT]
    o[M.K_REL_STD] = cells[c, CELL_REL_STD]
    o[M.K_MEASURED] = cells[c, CELL_MEASURED]
    o[M.K_T_CONTACT] = cells[c, CELL_T_CONTACT]
    return n_out + 1


@njit(cache=True, error_model="numpy", inline="always")
def _report_stiffness(cells: np.ndarray, c: int, repeats: int, t_s: float) -> None:
    """Send the stiffness a virtual environment reports for cell ``c`` (once: Δt = 0, exact)."""
    if cells[c, CELL_K_REPORTED] > 0.0 and cells[c, CELL_MEASURED] == 0.0:
        cells[c, CELL_K_SENT] = cells[c, CELL_K_REPORTED]
        cells[c, CELL_MEASURED] = 1.0
        cells[c, CELL_REL_STD] = 0.0
        cells[c, CELL_T_CONTACT] = t_s
        cells[c, CELL_EST_TIME] = 0.0
        cells[c, CELL_REPEATS] = repeats
        cells[c, CELL_NEXT_T] = t_s


@njit(cache=True, error_model="numpy", inline="always")
def top_receive(s, q, inbox: np.ndarray, n_in: int, t_s: float) -> None:
    """Take the newest valid command; drop stale, too old and malformed ones."""
    for i in range(n_in):
        m = inbox[i]
        if int(m[M.F_TYPE]) != M.MSG_COMMAND:
            continue
        s.rx_commands += 1
        ok = True
        for j in range(M.C_X, M.C_ARM + 1):
            if not math.isfinite(m[j]):
                ok = False
        if not ok:
            s.rx_bad += 1
            continue
        if m[M.F_SEQ] <= s.cmd_seq:
            s.rx_stale += 1
            continue
        if q.clock_synced != 0:
            age = t_s - (m[M.F_T_SEND] + q.clock_offset_s)  # by the sender's time stamp
            if age > q.max_cmd_age_s:
                s.rx_old += 1
                continue
            # freshness by the send time, not the arrival: a command queued (in a socket
            # buffer during a stall of this process, in a bloated network buffer) is as old
            # as its time stamp says, however recently it was read
            if q.cmd_age_ref_s >= 0.0 and age - q.cmd_age_ref_s > q.max_cmd_late_s:
                s.rx_late += 1
                continue
        s.cmd_seq = m[M.F_SEQ]
        s.cmd_t_send_s = m[M.F_T_SEND]
        s.t_cmd_recv_s = t_s
        s.have_cmd = 1
        s.xr_x, s.xr_y, s.xr_z = m[M.C_X], m[M.C_X + 1], m[M.C_X + 2]
        s.vr_x, s.vr_y, s.vr_z = m[M.C_V], m[M.C_V + 1], m[M.C_V + 2]
        s.fm_x, s.fm_y, s.fm_z = m[M.C_F], m[M.C_F + 1], m[M.C_F + 2]
        if m[M.C_ARM] != 0.0 and s.status == TOP_STOPPED:
            s.status = TOP_RUNNING  # explicit re-arm by the operator
            s.armed = 1


@njit(cache=True, error_model="numpy", inline="always")
def top_step(
    st: np.ndarray, p: np.ndarray, cells: np.ndarray, rls: np.ndarray,
    fitbuf: np.ndarray, sensor_geom: np.ndarray,
    inbox: np.ndarray, n_in: int, outbox: np.ndarray,
    xsx: float, xsy: float, xsz: float, vsx: float, vsy: float, vsz: float,
    fmeas_x: float, fmeas_y: float, fmeas_z: float,
    ranges: np.ndarray, frame: np.ndarray, frame_ready: bool,
    t_s: float,
) -> int:
    """One TOP tick at time ``t_s`` [s].

    Slave position x_s [m], velocity v_s [m/s]; measured contact force on the slave
    F_meas [N] (pushing it out of the object, along +n); ``ranges`` [m] one distance
    reading per sensor (NaN: no reading this tick or out of range); ``frame`` a video
    frame row to forward when ``frame_ready``. Writes the actuator force to ``st``
    fields fx, fy, fz [N] and returns the number of outgoing rows in ``outbox``, the
    telemetry first (:func:`top_step_to` with the telemetry in row 0).
    """
    return top_step_to(st, p, cells, rls, fitbuf, sensor_geom, inbox, n_in, outbox, 0, outbox, 1,
                       xsx, xsy, xsz, vsx, vsy, vsz, fmeas_x, fmeas_y, fmeas_z, ranges, frame, frame_ready, t_s)


@njit(cache=True, error_model="numpy", inline="always")
def top_step_to(
    st: np.ndarray, p: np.ndarray, cells: np.ndarray, rls: np.ndarray,
    fitbuf: np.ndarray, sensor_geom: np.ndarray,
    inbox: np.ndarray, n_in: int, tele: np.ndarray, tele_row: int, outbox: np.ndarray, n_out: int,
    xsx: float, xsy: float, xsz: float, vsx: float, vsy: float, vsz: float,
    fmeas_x: float, fmeas_y: float, fmeas_z: float,
    ranges: np.ndarray, frame: np.ndarray, frame_ready: bool,
    t_s: float,
) -> int:
    """:func:`top_step` with the telemetry row (one every tick) written to ``tele[tele_row]``
    and the other outgoing rows (model updates, video) to ``outbox`` from row ``n_out``;
    returns the row after the last one written to ``outbox``. The simulator's loop passes a
    row of the backward channel's timing wheel as ``tele``, so the telemetry is written where
    it is delivered from, with no copy (``sim.channel.channel_reserve``).
    """
    s = st[0]
    q = p[0]
    gap = t_s - s.t_s if s.tick > 0 else 0.0
    s.gap_s = gap
    s.t_s = t_s
    s.tick += 1

    # --- a gap in this station's own loop (the process did not run: a stall) is time in which
    # no command was received, whatever the socket queued meanwhile: like missing commands,
    # a gap above watchdog_s holds, above watchdog_s + stop_s it is a safe stop (re-arm needed),
    # and the reference restarts from where the slave is
    if gap > q.watchdog_s and s.status != TOP_STOPPED and s.have_cmd != 0:
        s.n_stalls += 1
        s.ref_valid = 0
        if gap > q.watchdog_s + q.stop_s or (s.status == TOP_HOLD and t_s - s.t_cmd_recv_s > q.watchdog_s + q.stop_s):
            s.status = TOP_STOPPED
            s.armed = 0
        elif s.status == TOP_RUNNING:
            s.status = TOP_HOLD
            s.n_watchdog += 1
            s.hold_x, s.hold_y, s.hold_z = xsx, xsy, xsz

    top_receive(s, q, inbox, n_in, t_s)

    # --- link supervision (watchdog): hold, then safe stop until re-armed
    age = t_s - s.t_cmd_recv_s
    if s.status == TOP_RUNNING:
        if s.have_cmd == 0 or age > q.watchdog_s:
            if s.have_cmd != 0:
                s.status = TOP_HOLD
                s.n_watchdog += 1
                s.hold_x, s.hold_y, s.hold_z = xsx, xsy, xsz
    elif s.status == TOP_HOLD:
        if age <= q.watchdog_s:
            s.status = TOP_RUNNING  # link back within the hold time: resume
        elif age > q.watchdog_s + q.stop_s:
            s.status = TOP_STOPPED
            s.armed = 0

    # --- plane estimate from the distance sensors (least squares over recent hits)
    n_fit = fitbuf.shape[0]
    pose_ok = math.isfinite(xsx) and math.isfinite(xsy) and math.isfinite(xsz)
    for i in range(sensor_geom.shape[0]):
        r = ranges[i]
        if pose_ok and math.isfinite(r) and r > 0.0:  # a bad reading never enters the fit
            s.fit_head = ring_next(s.fit_head, n_fit)
            fitbuf[s.fit_head, 0] = xsx + sensor_geom[i, 0] + r * sensor_geom[i, 3]
            fitbuf[s.fit_head, 1] = xsy + sensor_geom[i, 1] + r * sensor_geom[i, 4]
            fitbuf[s.fit_head, 2] = xsz + sensor_geom[i, 2] + r * sensor_geom[i, 5]
            if s.fit_count < n_fit:
                s.fit_count += 1
            s.fit_new = 1
    if s.fit_new != 0 and s.fit_count >= q.min_fit_points:
        s.fit_new = 0
        nx, ny, nz, d, rms = fit_plane(fitbuf, s.fit_count, xsx, xsy, xsz)
        if rms >= 0.0:
            s.nx, s.ny, s.nz, s.d_m, s.rms_m = nx, ny, nz, d, rms
            s.e1x, s.e1y, s.e1z, s.e2x, s.e2y, s.e2z = plane_basis(nx, ny, nz)
            first = s.plane_valid == 0
            s.plane_valid = 1
            dot = nx * s.sent_nx + ny * s.sent_ny + nz * s.sent_nz
            ang = math.acos(min(1.0, max(-1.0, dot)))
            if first or abs(d - s.sent_d_m) > q.plane_deadband_m or ang > q.plane_deadband_rad:
                s.sent_nx, s.sent_ny, s.sent_nz, s.sent_d_m = nx, ny, nz, d
                s.plane_repeats = q.repeat_count
                s.plane_next_t_s = t_s

    nx, ny, nz, d = s.nx, s.ny, s.nz, s.d_m
    if s.plane_valid == 0:
        nx, ny, nz, d = 0.0, 0.0, 1.0, -1e9  # no plane yet: never "in contact" geometrically

    # --- contact and online stiffness estimation (RLS), release and deadband policy
    fn = fmeas_x * nx + fmeas_y * ny + fmeas_z * nz
    s.fn_meas_n = fn
    pen = d - (nx * xsx + ny * xsy + nz * xsz)
    s.pen_m = pen
    pen_rate = -(nx * vsx + ny * vsy + nz * vsz)
    # matched filtering: the force reading lags through the sensor's first-order low-pass, so
    # the contact-model regressors (zero out of contact, like the force) go through the same
    # filter; otherwise the lag biases the stiffness during the first, fast part of a press.
    # All three are switched by the force-detected contact, not by pen > 0: the estimated
    # plane may lie below the true surface (pen < 0 in contact), and clipping at it would
    # break the offset term c = k e that absorbs the plane error (k biased at low forces)
    touching = fn > q.contact_force_n and s.plane_valid != 0
    a = q.fs_alpha
    s.pen_f_m += a * ((pen if touching else 0.0) - s.pen_f_m)
    s.rate_f_m_per_s += a * ((pen_rate if touching else 0.0) - s.rate_f_m_per_s)
    s.one_f += a * ((1.0 if touching else 0.0) - s.one_f)
    e1x, e1y, e1z, e2x, e2y, e2z = s.e1x, s.e1y, s.e1z, s.e2x, s.e2y, s.e2z
    u1, u2 = plane_coords_in(xsx, xsy, xsz, nx, ny, nz, d, e1x, e1y, e1z, e2x, e2y, e2z)
    c = cell_index(u1, u2, q.u0_m, q.v0_m, q.cell_u_m, q.cell_v_m, q.nu, q.nv)
    if touching and (s.in_contact == 0 or c != s.contact_cell):
        # a new contact (or sliding into another cell): start a new measurement
        rls_reset(rls)
        s.in_contact = 1
        s.t_contact_s = t_s
        s.contact_cell = c
        s.released = 0
    elif not touching and s.in_contact != 0:
        s.in_contact = 0
    kr = cells[c, CELL_K_REPORTED]
    if s.plane_valid != 0 and kr > 0.0:
        # a virtual environment (the paper's Experiment A) reports the stiffness of the area at
        # contact, Δt = 0: when the slave or the commanded position (the master's, T_f ago; the
        # slave follows it a few ms behind at speed) is in contact or within the contact margin of
        # the estimated plane (the zone of the force cap below), so that neither a plane estimate
        # a few tenths of a millimetre low nor the slave's tracking lag makes the report late
        if pen > -q.contact_margin_m:
            _report_stiffness(cells, c, q.repeat_count, t_s)
        if s.have_cmd != 0 and d - (nx * s.xr_x + ny * s.xr_y + nz * s.xr_z) > -q.contact_margin_m:
            r1, r2 = plane_coords_in(s.xr_x, s.xr_y, s.xr_z, nx, ny, nz, d, e1x, e1y, e1z, e2x, e2y, e2z)
            _report_stiffness(cells, cell_index(r1, r2, q.u0_m, q.v0_m, q.cell_u_m, q.cell_v_m, q.nu, q.nv),
                              q.repeat_count, t_s)
    if s.in_contact != 0:
        rls_update(rls, s.pen_f_m, s.rate_f_m_per_s, s.one_f, fn, q.rls_lambda)
        k_est = rls_k(rls)
        s.k_est_n_per_m = k_est
        kc = min(max(k_est, q.k_min_n_per_m), q.k_max_n_per_m)
        # the estimate's relative std (a square root and a division) only where it is used: not
        # on the ticks of a press after the release whose estimate stays within the deadband
        if cells[c, CELL_K_REPORTED] > 0.0:
            s.released = 1  # a reported stiffness is exact: no estimate replaces it
        elif s.released == 0:
            rel = rls_rel_std(rls)
            if release_due(t_s - s.t_contact_s, rls[RLS_N], rel, q.measuring_time_s, q.min_samples,
                           q.release_rel_std):
                s.released = 1
                # a cell's first estimate goes out after Δt whatever its quality (the paper's
                # policy); a re-measurement replaces it only when confident, since re-contacts
                # at low force (an MDT slave resting at F_thresh) barely excite k against c
                if cells[c, CELL_MEASURED] == 0.0 or (
                        rel <= q.update_rel_std and deadband_exceeded(kc, cells[c, CELL_K_SENT], q.deadband_rel)):
                    cells[c, CELL_K_SENT] = kc
                    cells[c, CELL_MEASURED] = 1.0
                    cells[c, CELL_REL_STD] = rel
                    cells[c, CELL_T_CONTACT] = s.t_contact_s
                    if cells[c, CELL_EST_TIME] == 0.0:
                        cells[c, CELL_EST_TIME] = t_s - s.t_contact_s
                    cells[c, CELL_REPEATS] = q.repeat_count
                    cells[c, CELL_NEXT_T] = t_s
                s.last_update_t_s = t_s
        elif (t_s - s.last_update_t_s) >= q.update_min_interval_s and deadband_exceeded(
                kc, cells[c, CELL_K_SENT], q.deadband_rel):
            rel = rls_rel_std(rls)
            if rel <= q.update_rel_std:
                cells[c, CELL_K_SENT] = kc
                cells[c, CELL_REL_STD] = rel
                cells[c, CELL_REPEATS] = q.repeat_count
                cells[c, CELL_NEXT_T] = t_s
                s.last_update_t_s = t_s

    # --- slave control (Eq. 2) with safety states
    cap = s.in_contact != 0 or (s.plane_valid != 0 and pen > -q.contact_margin_m)
    if s.status == TOP_RUNNING and s.have_cmd != 0:
        # extrapolate the reference over the command's age (bounded by the watchdog)
        a = min(age, q.watchdog_s)
        vrx, vry, vrz = s.vr_x, s.vr_y, s.vr_z
        vm = math.sqrt(vrx * vrx + vry * vry + vrz * vrz)
        if vm > q.v_max_m_per_s:
            sc = q.v_max_m_per_s / vm
            vrx, vry, vrz = vrx * sc, vry * sc, vrz * sc
        # the velocity limit also bounds the reference itself: it moves toward the commanded
        # position by at most v_max per tick, starting where the slave is (when motion starts
        # or resumes), so a position step in the commands (a re-arm after the hand moved, a
        # forged or faulty command) is approached at v_max instead of at the force limit
        tx, ty, tz = s.xr_x + vrx * a, s.xr_y + vry * a, s.xr_z + vrz * a
        w = q.ws_half_m
        if w > 0.0:  # the TOP's workspace: the reference never leaves it, whatever is commanded
            tx, ty, tz = min(max(tx, -w), w), min(max(ty, -w), w), min(max(tz, -w), w)
        if s.ref_valid == 0:
            s.ref_x, s.ref_y, s.ref_z = xsx, xsy, xsz
            s.ref_valid = 1
        ex, ey, ez = tx - s.ref_x, ty - s.ref_y, tz - s.ref_z
        e = math.sqrt(ex * ex + ey * ey + ez * ez)
        step = q.v_max_m_per_s * q.dt_s
        if e > step:
            sc = step / e
            s.ref_x, s.ref_y, s.ref_z = s.ref_x + ex * sc, s.ref_y + ey * sc, s.ref_z + ez * sc
        else:
            s.ref_x, s.ref_y, s.ref_z = tx, ty, tz
        fx, fy, fz = slave_force(xsx, xsy, xsz, vsx, vsy, vsz,
                                 s.ref_x, s.ref_y, s.ref_z, vrx, vry, vrz,
                                 s.fm_x, s.fm_y, s.fm_z, nx, ny, nz, cap,
                                 q.kp_n_per_m, q.kd_n_s_per_m, q.b_ff_n_s_per_m, q.f_thresh_n, q.f_max_n)
        if cap:
            vn = vsx * nx + vsy * ny + vsz * nz
            fx -= q.kd_contact_n_s_per_m * vn * nx
            fy -= q.kd_contact_n_s_per_m * vn * ny
            fz -= q.kd_contact_n_s_per_m * vn * nz
    elif s.status == TOP_HOLD:
        s.ref_valid = 0  # motion resumes from where the slave is then
        # hold where the link was lost, without the operator's force
        fx, fy, fz = slave_force(xsx, xsy, xsz, vsx, vsy, vsz, s.hold_x, s.hold_y, s.hold_z, 0.0, 0.0, 0.0,
                                 0.0, 0.0, 0.0, nx, ny, nz, cap,
                                 q.kp_n_per_m, q.kd_n_s_per_m, 0.0, q.f_thresh_n, q.f_max_n)
    else:
        s.ref_valid = 0
        # safe stop (or no command yet): brake only
        fx = -q.kd_n_s_per_m * vsx
        fy = -q.kd_n_s_per_m * vsy
        fz = -q.kd_n_s_per_m * vsz
    fx, fy, fz = limit_force(fx, fy, fz, q.f_max_n)
    s.fx, s.fy, s.fz = fx, fy, fz

    # --- outgoing: telemetry with echo, model updates (with repeats), video
    s.tele_seq += 1
    o = tele[tele_row]
    _clear(o)
    o[M.F_TYPE] = M.MSG_TELEMETRY
    o[M.F_SEQ] = s.tele_seq
    o[M.F_T_SEND] = t_s
    o[M.T_X], o[M.T_X + 1], o[M.T_X + 2] = xsx, xsy, xsz
    o[M.T_F], o[M.T_F + 1], o[M.T_F + 2] = fmeas_x, fmeas_y, fmeas_z
    if s.have_cmd != 0:
        o[M.T_ECHO_SEQ] = s.cmd_seq
        o[M.T_ECHO_T] = s.cmd_t_send_s
        o[M.T_HOLD] = t_s - s.t_cmd_recv_s
    else:
        o[M.T_ECHO_SEQ] = -1.0
    o[M.T_STATUS] = s.status

    if s.plane_valid != 0 and s.plane_repeats > 0 and t_s >= s.plane_next_t_s:
        s.plane_repeats -= 1
        s.plane_next_t_s = t_s + q.repeat_interval_s
        s.model_seq += 1
        o = outbox[n_out]
        _clear(o)
        o[M.F_TYPE] = M.MSG_PLANE
        o[M.F_SEQ] = s.model_seq
        o[M.F_T_SEND] = t_s
        o[M.P_N], o[M.P_N + 1], o[M.P_N + 2] = s.sent_nx, s.sent_ny, s.sent_nz
        o[M.P_D] = s.sent_d_m
        o[M.P_RMS] = s.rms_m
        n_out += 1

    if q.refresh_s > 0.0 and t_s - s.t_refresh_s >= q.refresh_s:
        # periodic refresh of everything measured (and the plane), against loss
        s.t_refresh_s = t_s
        for j in range(cells.shape[0]):
            if cells[j, CELL_MEASURED] != 0.0 and cells[j, CELL_REPEATS] <= 0.0:
                cells[j, CELL_REPEATS] = 1.0
                cells[j, CELL_NEXT_T] = t_s
        if s.plane_valid != 0 and s.plane_repeats <= 0:
            s.plane_repeats = 1
            s.plane_next_t_s = t_s
    cap_out = outbox.shape[0] - 1  # keep a row for the video frame
    for j in range(cells.shape[0]):
        if n_out >= cap_out:
            break
        if cells[j, CELL_REPEATS] > 0.0 and t_s >= cells[j, CELL_NEXT_T]:
            cells[j, CELL_REPEATS] -= 1.0
            cells[j, CELL_NEXT_T] = t_s + q.repeat_interval_s
            n_out = _put_stiffness(s, cells, j, outbox, n_out, t_s)

    if frame_ready:
        s.video_seq += 1
        o = outbox[n_out]
        for j in range(M.MSG_LEN):
            o[j] = frame[j]
        o[M.F_TYPE] = M.MSG_VIDEO
        o[M.F_SEQ] = s.video_seq
        o[M.F_T_SEND] = t_s
        n_out += 1
    return n_out


# plane_basis of the stand-in plane n = z (see top_step), used until the first estimate
_E_Z = dict(zip(("e1x", "e1y", "e1z", "e2x", "e2y", "e2z"), plane_basis(0.0, 0.0, 1.0)))


# the initial TOP state, built once and copied for every station or trial
_TOP_STATE0 = make_record(TOP_STATE, _E_Z, cmd_seq=-1.0, fit_head=-1, t_refresh_s=0.0, armed=1,
                          t_cmd_recv_s=-np.inf)


def new_top_state() -> np.ndarray:
    return copy_record(_TOP_STATE0)


def new_cells(n_cells: int, reported_k_n_per_m: np.ndarray | None = None) -> np.ndarray:
    """Per-cell bookkeeping; ``reported_k_n_per_m`` (one per cell [N/m]): the stiffnesses a
    virtual environment reports at contact (``WorldConfig.scene = 'virtual'``), else measured."""
    cells = np.zeros((n_cells, CELL_COLS))
    if reported_k_n_per_m is not None:
        k = np.asarray(reported_k_n_per_m, dtype=np.float64)
        if k.shape != (n_cells,) or not np.all(np.isfinite(k) & (k > 0.0)):
            raise ValueError(f"reported stiffness needs {n_cells} positive values, got {k!r}")
        cells[:, CELL_K_REPORTED] = k
    return cells


def outbox_rows(n_cells: int) -> int:
    return n_cells + TOP_MAX_OUT_EXTRA


class TopStation:
    """The TOP station for drivers outside compiled code; calls the same ``top_step``."""

    def __init__(self, params: np.ndarray, sensor_geom: np.ndarray, n_fit: int = 64, max_inbox: int = 256):
        if params.dtype != TOP_PARAMS:
            raise TypeError("params must be a TOP_PARAMS record")
        self.p = params
        n_cells = int(params[0]["nu"] * params[0]["nv"])
        self.cells = new_cells(n_cells)
        self.rls = new_rls()
        self.fitbuf = np.zeros((n_fit, 3))
        self.sensor_geom = np.ascontiguousarray(sensor_geom, dtype=np.float64)
        self.st = new_top_state()
        self.inbox = np.zeros((max_inbox, M.MSG_LEN))
        self.outbox = np.zeros((outbox_rows(n_cells), M.MSG_LEN))
        self.dropped = 0  # rows beyond the inbox capacity of a tick
        self._no_frame = np.zeros(M.MSG_LEN)
        self._no_ranges = np.full(self.sensor_geom.shape[0], np.nan)

    @property
    def state(self) -> np.void:
        return self.st[0]

    # kept when the runtime starts a new session's station: the station's clock, its outgoing
    # sequence numbers (monotonic for any receiver) and its counters (per process, as the
    # runtime reports them)
    SESSION_KEEP = ("tick", "t_s", "tele_seq", "model_seq", "video_seq",
                    "rx_commands", "rx_stale", "rx_old", "rx_bad", "n_watchdog", "rx_late", "n_stalls")

    def step(self, t_s: float, x_s, v_s, f_meas, rows=(), ranges=None, frame=None):
        """One tick. Returns (actuator force [N], outgoing rows)."""
        n, dropped = fill_inbox(self.inbox, rows)
        self.dropped += dropped
        rg = self._no_ranges if ranges is None else np.asarray(ranges, dtype=np.float64)
        fr = self._no_frame if frame is None else np.asarray(frame, dtype=np.float64)
        n_out = top_step(self.st, self.p, self.cells, self.rls, self.fitbuf, self.sensor_geom,
                         self.inbox, n, self.outbox,
                         float(x_s[0]), float(x_s[1]), float(x_s[2]),
                         float(v_s[0]), float(v_s[1]), float(v_s[2]),
                         float(f_meas[0]), float(f_meas[1]), float(f_meas[2]),
                         rg, fr, frame is not None, float(t_s))
        s = self.st[0]
        return (float(s["fx"]), float(s["fy"]), float(s["fz"])), self.outbox[:n_out].copy()
