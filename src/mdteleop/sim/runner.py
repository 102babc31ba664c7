"""Deterministic simulation runner: OP, TOP, world, operator and channels at a fixed rate.

``run_trial(scenario)`` builds every record and array from a validated ``Scenario``,
runs the whole trial in one compiled loop over integer ticks, and returns a
``TrialResult`` with the metrics of SPEC §6 and, with ``record=True``, the recorded time
series. The loop calls the very same ``op_step``/``top_step`` the real-time runtime uses.
The metrics' reductions over the ticks are streamed inside the loop
(``metrics.summary_tick``); the time series is recorded only when asked for (an empty
``rec`` records nothing), through the same loop.

Order within tick k (time t = k dt):
  1. channels deliver what is due at k (backward -> OP inbox, forward -> TOP inbox);
  2. OP step with the device reading; its command enters the forward channel;
  3. operator decides its hand force; the device integrates to k+1;
  4. sensors and camera sample the world; TOP step; its messages enter the backward
     channels (telemetry, model, video streams);
  5. the slave integrates to k+1 under the actuator and contact forces; record row k.
Row k holds the values of tick k: positions and velocities as the stations read them at
t = k dt (before the integrations), and the forces and states the tick computed.
A message sent at tick k with a delay of D ticks is handled at tick k + D, so the
round trip of an echo is exactly D_f + D_b ticks.

Randomness: one random stream per component (channels, world sensors, operator), the
streams of ``numpy.random.default_rng`` spawned from the scenario seed, held as state
arrays (``sim.rng.trial_streams``: no Generator objects to pass into compiled code); the
same seed gives identical output.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.core.displacement import new_history
from mdteleop.core.estimation import new_rls
from mdteleop.core.filters import lowpass_alpha
from mdteleop.core.geometry import plane_basis
from mdteleop.core.records import copy_record, make_record
from mdteleop.sim import channel as C
from mdteleop.sim import metrics as SM
from mdteleop.sim import operator as O
from mdteleop.sim import world as W
from mdteleop.sim.rng import trial_streams
from mdteleop.stations import op as OPS
from mdteleop.stations import top as TOPS

# recorded columns (one row per tick)
R_T = 0
R_XM = 1  # 1..3 master (device reading) position [m]
R_FM = 4  # 4..6 rendered force [N]
R_XS = 7  # 7..9 slave position [m]
R_FE = 10  # 10..12 contact force on the slave [N]
R_SIGMA = 13  # actual plane shift [m]
R_D_RENDER = 14  # offset of the rendered plane [m]
R_K = 15  # stiffness rendered [N/m]
R_PEN = 16  # master penetration of the rendered plane [m]
R_JUMP = 17  # model-jump force at this tick [N]
R_VCONTACT = 18  # displayed frame shows contact
R_VX = 19  # 19..21 slave position in the displayed frame [m]
R_DELAY = 22  # OP's round-trip estimate [s]
R_TOP_CONTACT = 23
R_ENERGY = 24  # passivity observer [J]
R_XH = 25  # 25..27 operator's intended hand position [m]
R_PHASE = 28
R_K_EST = 29  # TOP's running stiffness estimate [N/m]
R_FN_MEAS = 30  # measured normal contact force [N]
R_V_CAPTURE = 31  # capture time of the displayed frame [s]
R_LINK = 32  # OP link gain
R_TOP_STATUS = 33
R_SLAVE_PEN = 34  # true slave penetration [m]
R_VM = 35  # 35..37 master velocity [m/s]
R_FM_NORM = 38  # |F_m| [N]
R_FE_NORM = 39  # |contact force| [N]
R_FM_RATE = 40  # |dF_m/dt| [N/s] (backward difference)
N_REC = 41

# channel order inside the loop
CH_CMD = 0  # forward: commands
CH_TELE = 1  # backward: telemetry
CH_MODEL = 2  # backward: model updates
CH_VIDEO = 3  # backward: video
CH_OF_TYPE = np.array([-1, CH_CMD, CH_TELE, CH_MODEL, CH_MODEL, CH_VIDEO], dtype=np.int64)


@njit(cache=True, error_model="numpy", inline="always")
def _send_model_video(msg_type: int, src, i: int, ch_p2, ch_s2, ch_w2, ch_c2, ch_p3, ch_s3, ch_w3, ch_c3,
                      r2, r3, tick: int) -> None:
    """Send row ``src[i]`` of the TOP's outbox: model updates and video, all it holds (the OP's
    command and the TOP's telemetry are written straight into their channels' wheels)."""
    if msg_type == M.MSG_STIFFNESS or msg_type == M.MSG_PLANE:
        C.channel_send(ch_p2, ch_s2, ch_w2, ch_c2, r2, tick, src, i)
    elif msg_type == M.MSG_VIDEO:
        C.channel_send(ch_p3, ch_s3, ch_w3, ch_c3, r3, tick, src, i)


@njit(cache=True, error_model="numpy", inline="always")
def _record(rec, k: int, t: float, dt: float, ops, tps, ws, os_) -> None:
    """Row k of the recording: the values of tick k (columns R_*)."""
    rec[k, R_T] = t
    rec[k, R_FM], rec[k, R_FM + 1], rec[k, R_FM + 2] = ops.fx, ops.fy, ops.fz
    rec[k, R_FE], rec[k, R_FE + 1], rec[k, R_FE + 2] = ws.fe_x, ws.fe_y, ws.fe_z
    rec[k, R_SIGMA] = ops.sigma_m
    rec[k, R_D_RENDER] = ops.d_m - ops.sigma_m
    rec[k, R_K] = ops.k_n_per_m
    rec[k, R_PEN] = ops.pen_m
    rec[k, R_JUMP] = ops.jump_n
    rec[k, R_VCONTACT] = ops.video_contact
    rec[k, R_VX], rec[k, R_VX + 1], rec[k, R_VX + 2] = ops.video_x, ops.video_y, ops.video_z
    rec[k, R_DELAY] = ops.delay_est_s
    rec[k, R_TOP_CONTACT] = tps.in_contact
    rec[k, R_ENERGY] = ops.energy_j
    rec[k, R_XH], rec[k, R_XH + 1], rec[k, R_XH + 2] = os_.xh_x, os_.xh_y, os_.xh_z
    rec[k, R_PHASE] = os_.phase
    rec[k, R_K_EST] = tps.k_est_n_per_m
    rec[k, R_FN_MEAS] = tps.fn_meas_n
    rec[k, R_V_CAPTURE] = ops.video_t_capture_s if ops.video_seq >= 0.0 else -1.0
    rec[k, R_LINK] = ops.link_gain
    rec[k, R_TOP_STATUS] = tps.status
    rec[k, R_SLAVE_PEN] = ws.pen_m
    rec[k, R_FM_NORM] = math.sqrt(ops.fx * ops.fx + ops.fy * ops.fy + ops.fz * ops.fz)
    rec[k, R_FE_NORM] = math.sqrt(ws.fe_x * ws.fe_x + ws.fe_y * ws.fe_y + ws.fe_z * ws.fe_z)
    if k > 0:
        rec[k, R_FM_RATE] = math.sqrt((ops.fx - rec[k - 1, R_FM]) ** 2 + (ops.fy - rec[k - 1, R_FM + 1]) ** 2
                                      + (ops.fz - rec[k - 1, R_FM + 2]) ** 2) / dt


@njit(cache=True, error_model="numpy", _nrt=False)
def _loop(
    n_ticks: int, dt: float, settle_ticks: int,
    op_st, op_p, kmap, hist, op_out,
    top_st, top_p, cells, rls, fitbuf, geom, top_out,
    w_st, w_p, env_k, cam_q, ranges, frame,
    o_st, o_p, targets, categories, results, perc_buf,
    ch_p0, ch_s0, ch_w0, ch_c0, ch_p1, ch_s1, ch_w1, ch_c1,
    ch_p2, ch_s2, ch_w2, ch_c2, ch_p3, ch_s3, ch_w3, ch_c3,
    rng_c0, rng_c1, rng_c2, rng_c3, rng_w, rng_o,
    summ, rec,
) -> int:
    ws = w_st[0]
    wq = w_p[0]
    os_ = o_st[0]
    ops = op_st[0]
    op_q = op_p[0]
    tps = top_st[0]
    done_tick = -1
    record = rec.shape[0] > 0
    k = 0
    while k < n_ticks:
        t = k * dt
        # 1. deliveries, read in place (C.channel_take): the rows of tick k's slots stay as
        # they are until the tick ends, since no send of this tick enqueues in them
        sl1, n1 = C.channel_take(ch_s1, ch_w1, ch_c1, k)
        sl2, n2 = C.channel_take(ch_s2, ch_w2, ch_c2, k)
        sl3, n3 = C.channel_take(ch_s3, ch_w3, ch_c3, k)
        sl0, n_top = C.channel_take(ch_s0, ch_w0, ch_c0, k)
        # the device reading and slave state of tick k, as the stations see them, are recorded
        # (the integrations below move them on to k + 1)
        if record:
            rec[k, R_XM], rec[k, R_XM + 1], rec[k, R_XM + 2] = ws.xm_x, ws.xm_y, ws.xm_z
            rec[k, R_VM], rec[k, R_VM + 1], rec[k, R_VM + 2] = ws.vm_x, ws.vm_y, ws.vm_z
        # 2. OP: op_step with its messages in the order one inbox held them (telemetry, model,
        # video); only model updates change the model, so the model stream's op_receive gives
        # the number applied and the plane before them
        OPS.op_receive(ops, op_q, kmap, ch_w1[sl1], n1, t)
        n_upd, onx, ony, onz, od = OPS.op_receive(ops, op_q, kmap, ch_w2[sl2], n2, t)
        OPS.op_receive(ops, op_q, kmap, ch_w3[sl3], n3, t)
        # its command is written straight into the forward channel's wheel, where it is delivered
        # from (C.channel_reserve: the channel's draws as a send makes them; a lost command goes
        # to op_out, which nothing reads)
        sl, row, sl_dup, row_dup = C.channel_reserve(ch_p0, ch_s0, ch_w0, ch_c0, rng_c0, k)
        dst, d_row = (ch_w0[sl], row) if row >= 0 else (op_out, 0)
        OPS.op_control(op_st, op_p, kmap, hist, n_upd, onx, ony, onz, od, dst, d_row,
                       ws.xm_x, ws.xm_y, ws.xm_z, ws.vm_x, ws.vm_y, ws.vm_z, t)
        if row_dup >= 0:
            for j in range(M.MSG_LEN):
                ch_w0[sl_dup, row_dup, j] = dst[d_row, j]
        # 3. operator and device
        O.operator_device_tick(o_st, o_p, targets, categories, results, perc_buf, rng_o, ws, wq,
                               ops.fx, ops.fy, ops.fz, ops.video_contact != 0, ops.video_x, ops.video_y, ops.video_z, t)
        # 4. sensors, camera, TOP
        fsx, fsy, fsz, ready = W.sense_all(ws, wq, geom, rng_w, k, ranges, cam_q, frame)
        # the telemetry straight into the telemetry channel's wheel, as the command above
        sl, row, sl_dup, row_dup = C.channel_reserve(ch_p1, ch_s1, ch_w1, ch_c1, rng_c1, k)
        dst, d_row = (ch_w1[sl], row) if row >= 0 else (top_out, 0)
        n_out = TOPS.top_step_to(top_st, top_p, cells, rls, fitbuf, geom, ch_w0[sl0], n_top, dst, d_row, top_out, 0,
                                 ws.xs_x, ws.xs_y, ws.xs_z, ws.vs_x, ws.vs_y, ws.vs_z,
                                 fsx, fsy, fsz, ranges, frame, ready, t)
        if row_dup >= 0:
            for j in range(M.MSG_LEN):
                ch_w1[sl_dup, row_dup, j] = dst[d_row, j]
        # the rest (model updates, video) through top_out
        for i in range(n_out):
            _send_model_video(int(top_out[i, M.F_TYPE]), top_out, i, ch_p2, ch_s2, ch_w2, ch_c2,
                              ch_p3, ch_s3, ch_w3, ch_c3, rng_c2, rng_c3, k)
        if record:
            rec[k, R_XS], rec[k, R_XS + 1], rec[k, R_XS + 2] = ws.xs_x, ws.xs_y, ws.xs_z
        # 5. slave
        W.slave_integrate(ws, wq, env_k, tps.fx, tps.fy, tps.fz)
        SM.summary_tick(summ, k, ops.fx, ops.fy, ops.fz, ops.video_contact, ops.sigma_m, ops.jump_n,
                        ws.fe_x, ws.fe_y, ws.fe_z)
        if record:
            _record(rec, k, t, dt, ops, tps, ws, os_)
        k += 1
        if os_.done != 0:
            if done_tick < 0:
                done_tick = k
            elif k - done_tick >= settle_ticks:
                break
    return k


@dataclass
class TrialResult:
    """Recorded time series (``rec``, columns R_*; no rows unless recorded) and per-trial
    data of one run."""

    scenario: Scenario
    rec: np.ndarray
    touches: np.ndarray  # (n_touches, TR_COLS)
    targets: np.ndarray  # (n_touches, 3)
    true_k: np.ndarray  # stiffness of the area under each target [N/m]
    packets: dict[str, dict[str, int]]
    top_cells: np.ndarray
    op_map: np.ndarray
    operator_done_s: float
    metrics: dict = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        return self.rec[:, R_T]


def _area_grid(sc: Scenario) -> tuple[float, float, float, float, int, int]:
    n = len(sc.world.areas)
    w = sc.world.area_width_m
    depth = sc.world.area_depth_m
    return -n * w / 2.0, -depth / 2.0, w, depth, n, 1


CONDITION_CACHE_MAX = 512
"""Bound of the per-condition record cache (entries of a few KB each, so at most ~2 MB);
when full it is emptied and refilled."""
_CONDITION_CACHE: dict[tuple, tuple] = {}


def _fields(model) -> bytes:
    """The exact field values of a validated config as a cache key: pickled, so ``-0.0`` and
    ``0.0``, ``1`` and ``1.0`` differ as the records built from them would (equal bytes unpickle
    to equal values; ~1 µs for 27 fields)."""
    return pickle.dumps(tuple(model.__dict__.values()), 5)


def _per_condition(key: tuple, build):
    """``build()`` once per ``key``: what every trial of a condition shares (the records that
    depend only on parts of the validated scenario) is built by its first trial and copied by
    the others (``copy_record``), instead of read from the configs and packed again."""
    hit = _CONDITION_CACHE.get(key)
    if hit is None:
        if len(_CONDITION_CACHE) >= CONDITION_CACHE_MAX:
            _CONDITION_CACHE.clear()
        hit = _CONDITION_CACHE[key] = build()
    return hit


def _op_record(sc: Scenario) -> np.ndarray:
    """OP_PARAMS of a scenario (reads rate_hz, op, top and world)."""
    u0, v0, cu, cv, nu, nv = _area_grid(sc)
    return make_record(OPS.OP_PARAMS, dt_s=sc.dt_s, mdt=int(sc.op.displaced), limit_m=sc.op.shift_limit_m,
                       include_dt=int(sc.op.method == "mdt-dt"), measuring_time_s=sc.stiffness_latency_s,
                       video_extra_s=sc.op.video_extra_s, margin_s=sc.op.margin_s, damping_n_s_per_m=sc.op.damping_n_s_per_m,
                       f_max_n=sc.world.device_f_max_n, u0_m=u0, v0_m=v0, cell_u_m=cu, cell_v_m=cv, nu=nu, nv=nv,
                       delay_alpha=sc.op.delay_alpha, delay_max_rate=sc.op.delay_max_rate,
                       stale_s=sc.op.stale_s, ramp_s=sc.op.ramp_s)


def _top_record(sc: Scenario) -> np.ndarray:
    """TOP_PARAMS of a scenario (reads rate_hz, top and world)."""
    dt = sc.dt_s
    u0, v0, cu, cv, nu, nv = _area_grid(sc)
    t = sc.top
    return make_record(TOPS.TOP_PARAMS, dt_s=dt, kp_n_per_m=t.kp_n_per_m, kd_n_s_per_m=t.kd_n_s_per_m,
                       b_ff_n_s_per_m=sc.world.slave_b_n_s_per_m, kd_contact_n_s_per_m=t.kd_contact_n_s_per_m,
                       f_thresh_n=t.f_thresh_n, f_max_n=t.f_max_n, v_max_m_per_s=t.v_max_m_per_s,
                       contact_force_n=t.contact_force_n, contact_margin_m=t.contact_margin_m,
                       measuring_time_s=t.measuring_time_s, min_samples=t.min_samples,
                       release_rel_std=t.release_rel_std, deadband_rel=t.deadband_rel, rls_lambda=t.rls_lambda,
                       update_rel_std=t.update_rel_std,
                       fs_cutoff_hz=sc.world.force_cutoff_hz,
                       k_min_n_per_m=t.k_min_n_per_m, k_max_n_per_m=t.k_max_n_per_m,
                       repeat_count=t.repeat_count, repeat_interval_s=t.repeat_interval_s, refresh_s=t.refresh_s,
                       update_min_interval_s=t.update_min_interval_s,
                       u0_m=u0, v0_m=v0, cell_u_m=cu, cell_v_m=cv, nu=nu, nv=nv,
                       plane_deadband_m=t.plane_deadband_m, plane_deadband_rad=t.plane_deadband_rad,
                       min_fit_points=t.min_fit_points, watchdog_s=t.watchdog_s, stop_s=t.stop_s,
                       max_cmd_age_s=t.max_cmd_age_s, clock_offset_s=0.0, clock_synced=1,
                       # the simulated channel never queues commands behind a stall: no lateness check
                       # (the runtime sets cmd_age_ref_s from its clock estimate), no workspace bound
                       cmd_age_ref_s=-1.0, max_cmd_late_s=t.max_cmd_late_s, ws_half_m=0.0,
                       fs_alpha=lowpass_alpha(sc.world.force_cutoff_hz, dt))


def _world_part(sc: Scenario) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float], np.ndarray]:
    """WORLD_PARAMS, the task's targets, the device start and the true stiffness under each
    target of a scenario (reads rate_hz, world, operator.task and operator.start_height_m)."""
    dt = sc.dt_s
    u0, v0, cu, cv, nu, nv = _area_grid(sc)
    wc = sc.world
    n = wc.normal
    targets, start = task_geometry(sc)
    w_v = dict(dt_s=dt, env_nx=n[0], env_ny=n[1], env_nz=n[2], env_d_m=wc.offset_m,
               env_u0_m=u0, env_v0_m=v0, env_cell_u_m=cu, env_cell_v_m=cv, env_nu=nu, env_nv=nv,
               env_b_n_s_per_m=wc.damping_n_s_per_m,
               contact_model=W.CONTACT_HUNT_CROSSLEY if wc.contact_model == "hunt-crossley" else 0,
               hc_lambda_n_s_per_m2=wc.hc_lambda_n_s_per_m2,
               slave_mass_kg=wc.slave_mass_kg, slave_b_n_s_per_m=wc.slave_b_n_s_per_m,
               fs_noise_n=wc.force_noise_n, fs_bias_x_n=wc.force_bias_n[0], fs_bias_y_n=wc.force_bias_n[1],
               fs_bias_z_n=wc.force_bias_n[2], fs_cutoff_hz=wc.force_cutoff_hz,
               ds_noise_m=wc.distance_noise_m, ds_noise_rel=wc.distance_noise_rel,
               ds_min_m=wc.distance_min_m, ds_max_m=wc.distance_max_m,
               ds_period_ticks=max(1, int(round(sc.rate_hz / wc.distance_rate_hz))),
               cam_period_ticks=sc.rate_hz / wc.fps,
               cam_latency_ticks=int(round(wc.camera_latency_s / dt)),
               dev_mass_kg=wc.device_mass_kg, dev_b_n_s_per_m=wc.device_b_n_s_per_m,
               dev_f_max_n=wc.device_f_max_n, dev_resolution_m=wc.device_resolution_m,
               dev_workspace_m=wc.device_workspace_m, dev_vel_cutoff_hz=wc.device_vel_cutoff_hz,
               dev_x0=start[0], dev_y0=start[1], dev_z0=start[2])
    return make_record(W.WORLD_PARAMS, w_v, **W.derived_world_params(w_v)), targets, start, true_stiffness(sc, targets)


def _channel_records(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """CHANNEL_PARAMS of the forward and the backward direction (reads rate_hz and network)."""
    net = sc.network
    return tuple(C.channel_params(delay, sc.dt_s, jitter_s=net.jitter_s, reorder=net.reorder, loss=net.loss,
                                  duplicate=net.duplicate, burst=net.burst, burst_len=net.burst_len)
                 for delay in (net.forward_s, net.backward_s))


def _operator_record(sc: Scenario) -> np.ndarray:
    """OPERATOR_PARAMS of a scenario: the simulated subject's own, different in every trial of
    a sweep, so built every time."""
    o = sc.operator
    n = sc.world.normal
    liver = o.task == "liver"
    dt = sc.dt_s
    return make_record(O.OPERATOR_PARAMS, dt_s=dt, hand_k_n_per_m=o.hand_k_n_per_m, hand_b_n_s_per_m=o.hand_b_n_s_per_m,
                       v_approach_m_per_s=o.velocity_m_per_s, rt_haptic_s=o.rt_haptic_s, rt_visual_s=o.rt_visual_s,
                       react_visual=int(o.react_visual), f_detect_n=o.f_detect_n, weber_force=o.weber_force,
                       f_target_n=o.f_target_n, force_gain_m_per_s_per_n=o.force_gain_m_per_s_per_n,
                       perception_delay_s=o.perception_delay_s, press_time_s=o.press_time_s,
                       v_release_m_per_s=o.v_release_m_per_s, release_height_m=o.release_height_m,
                       anticipate=int(o.anticipate if o.anticipate is not None else liver),
                       slow_gap_m=o.slow_gap_m, slow_factor=o.slow_factor,
                       move_and_wait=int(o.move_and_wait if o.move_and_wait is not None else liver),
                       wait_tol_m=o.wait_tol_m, hover_height_m=o.hover_height_m, v_move_m_per_s=o.v_move_m_per_s,
                       idle_s=o.idle_s, weber_stiffness=o.weber_stiffness, nx=n[0], ny=n[1], nz=n[2],
                       d_m=sc.world.offset_m, perception_lag_ticks=int(o.perception_delay_s / dt + 0.5))


def build_params(sc: Scenario) -> dict[str, np.ndarray]:
    """All records of a trial from a scenario (SI everywhere), each a new array the caller
    may change. Those that depend only on parts of the scenario that every trial of a
    condition shares are built once per distinct part and copied (``_per_condition``): in a
    sweep the TOP's, the world's and the channels' records differ between conditions only."""
    rate = sc.rate_hz
    world = _fields(sc.world)
    top = _fields(sc.top)
    op_p = _per_condition(("op", rate, world, top, _fields(sc.op)), lambda: _op_record(sc))
    top_p = _per_condition(("top", rate, world, top), lambda: _top_record(sc))
    w_p, targets, start, true_k = _per_condition(
        ("world", rate, world, pickle.dumps((sc.operator.task, sc.operator.start_height_m))), lambda: _world_part(sc))
    fwd, bwd = _per_condition(("channels", rate, _fields(sc.network)), lambda: _channel_records(sc))
    bwd = copy_record(bwd)
    # the three backward streams share one (read-only) parameter record
    return {"op": copy_record(op_p), "top": copy_record(top_p), "world": copy_record(w_p),
            "operator": _operator_record(sc), "channels": [copy_record(fwd), bwd, bwd, bwd],
            "targets": targets.copy(), "start": start, "true_k": true_k.copy()}


def task_geometry(sc: Scenario) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Surface points the operator touches and the device start position [m].

    Press task: one touch at the centre of the first area... the middle area when there
    are several; start ``start_height_m`` above it. Liver task: the centre of each area in
    order, starting above the first.
    """
    n = np.array(sc.world.normal)
    d = sc.world.offset_m
    e = plane_basis(*sc.world.normal)
    e1 = np.array(e[:3])
    u0, _, cu, _, nu, _ = _area_grid(sc)
    centres = [d * n + (u0 + (i + 0.5) * cu) * e1 for i in range(nu)]
    if sc.operator.task == "liver":
        targets = np.array(centres)
    else:
        targets = np.array([centres[nu // 2]])
    start = targets[0] + n * sc.operator.start_height_m
    return targets, (float(start[0]), float(start[1]), float(start[2]))


def true_stiffness(sc: Scenario, targets: np.ndarray) -> np.ndarray:
    """Stiffness [N/m] of the environment area under each target point (n_targets,)."""
    areas = np.asarray(sc.world.areas, dtype=np.float64)
    u0, _, cu, _, nu, _ = _area_grid(sc)
    n = np.asarray(sc.world.normal)
    e1 = np.asarray(plane_basis(*sc.world.normal)[:3])
    out = np.empty(targets.shape[0])
    for i in range(targets.shape[0]):
        u = (targets[i] - n * sc.world.offset_m) @ e1
        out[i] = areas[min(max(int((u - u0) // cu), 0), nu - 1)]
    return out


def top_cells(sc: Scenario) -> np.ndarray:
    """The TOP's per-cell bookkeeping for a scenario: in the virtual scene each cell holds the
    stiffness its environment area reports at contact (cells and areas share one grid)."""
    reported = np.asarray(sc.world.areas, dtype=np.float64) if sc.world.scene == "virtual" else None
    return TOPS.new_cells(len(sc.world.areas), reported)


def packet_counts(chans) -> dict[str, dict[str, int]]:
    """Per stream (M.STREAM_NAMES order), the packets a trial's channels sent, received, lost,
    duplicated and had no room for."""
    packets = {}
    for name, c in zip(M.STREAM_NAMES, chans):
        # the whole state as Python ints at once (indexing the record per field costs ~0.3 µs each)
        st = dict(zip(C.CHANNEL_STATE.names, c.st[0].item()))
        # as the networked OP counts them: received = distinct packets (a duplicate copy is
        # refused there), lost = every packet that did not arrive for a reason other than
        # being still in flight (random loss and, never in practice, no room)
        packets[name] = {"sent": st["sent"], "received": max(0, st["delivered"] - st["duplicated"]),
                         "lost": st["lost"] + st["overflow"],
                         "duplicated": st["duplicated"], "overflow": st["overflow"]}
    return packets


_SENSOR_GEOMETRY = W.default_sensor_geometry()


def run_trial(sc: Scenario, record: bool = True) -> TrialResult:
    """Run one trial; returns the metrics (SPEC §6) and, with ``record``, the time series."""
    pr = build_params(sc)
    dt = sc.dt_s
    n_ticks = int(round(sc.max_duration_s / dt))
    n_areas = len(sc.world.areas)
    # the six random streams of the trial (channels 0-3, world sensors, operator)
    streams = trial_streams(sc.seed)

    # OP
    k_init = np.asarray(sc.op.k_init_n_per_m, dtype=np.float64)
    kmap = OPS.new_op_map(n_areas, k_init)
    op_st = OPS.new_op_state()
    hist = new_history(OPS.history_length(pr["op"], sc.network.round_trip_s + sc.top.measuring_time_s
                                          + sc.op.margin_s + sc.op.video_extra_s + 0.5))
    op_out = np.zeros((OPS.OP_OUTBOX, M.MSG_LEN))
    # TOP
    top_st = TOPS.new_top_state()
    cells = top_cells(sc)
    rls = new_rls()
    fitbuf = np.zeros((64, 3))
    geom = _SENSOR_GEOMETRY.copy()
    top_out = np.zeros((TOPS.outbox_rows(n_areas), M.MSG_LEN))
    # world
    start = pr["start"]
    # the initial world and operator states depend only on the start position
    w_st0, o_st0 = _per_condition(("initial states", pickle.dumps(start)),
                                  lambda: (W.new_world_state(pr["world"], start), O.new_operator_state(start)))
    w_st = copy_record(w_st0)
    env_k = np.asarray(sc.world.areas, dtype=np.float64)
    cam_q = W.camera_queue(pr["world"])
    ranges = np.full(geom.shape[0], np.nan)
    frame = np.zeros(M.MSG_LEN)
    # operator
    targets = np.ascontiguousarray(pr["targets"], dtype=np.float64)
    o_st = copy_record(o_st0)
    categories = np.asarray(sc.operator.categories_n_per_m, dtype=np.float64)
    results = np.full((targets.shape[0], O.TR_COLS), np.nan)
    perc_buf = np.zeros(max(2, int(sc.operator.perception_delay_s / dt) + 2))
    # channels
    chans = [C.ChannelBuffers(p) for p in pr["channels"]]
    rec = np.zeros((n_ticks if record else 0, N_REC))
    summ = SM.new_summary()
    cargs = []
    for c in chans:
        cargs += [c.p, c.st, c.wheel, c.count]
    n_run = _loop(n_ticks, dt, int(round(0.2 / dt)),
                  op_st, pr["op"], kmap, hist, op_out,
                  top_st, pr["top"], cells, rls, fitbuf, geom, top_out,
                  w_st, pr["world"], env_k, cam_q, ranges, frame,
                  o_st, pr["operator"], targets, categories, results, perc_buf,
                  *cargs, *streams, summ, rec)
    rec = rec[:n_run]
    packets = packet_counts(chans)
    true_k = pr["true_k"]  # ground truth for identification errors
    o = o_st[0]
    res = TrialResult(scenario=sc, rec=rec, touches=results, targets=targets,
                      true_k=true_k, packets=packets, top_cells=cells, op_map=kmap,
                      operator_done_s=float(o["t_done_s"]) if o["done"] else math.nan)
    res.metrics = SM.metrics_from_summary(res, summ, n_run, float(op_st[0]["energy_j"]))
    return res
