"""Simulated human operator (SPEC §5), so experiments run without people.

The operator holds the device through a hand impedance (stiffness and damping coupling
the *intended* hand position ``x_h`` to the device), and follows a touch task: for each
target point on the surface it moves above it, optionally waits for the video to confirm
the move (Ferrell's move-and-wait strategy under delay), approaches at its velocity,
reacts to the first contact cue (haptic or visual, each with its reaction time; until
then the hand keeps moving, which is what makes an unexpected collision hurt), regulates
the force it *perceives* toward a target force (perception noise with a Weber fraction
and a sensorimotor delay), identifies the stiffness from perceived force vs.
displacement, releases and goes on. Experiment A's trial is one touch without
anticipation (the subject follows the reference ball until it perceives contact);
Experiment B's liver task is three touches with visual anticipation and move-and-wait.

Parameter values and their sources are in ``mdteleop.config.OperatorConfig``; nothing is
tuned to reproduce the paper's result tables.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mdteleop.core.records import make_record
from mdteleop.core.ring import ring_next, ring_wrap
from mdteleop.sim.rng import draw_normal
from mdteleop.sim.world import device_integrate

PH_IDLE = 0
PH_MOVE = 1
PH_WAIT = 2
PH_APPROACH = 3
PH_REACT = 4
PH_PRESS = 5
PH_RELEASE = 6
PH_DONE = 7
PHASE_NAMES = ("idle", "move", "wait", "approach", "react", "press", "release", "done")

CUE_NONE = 0
CUE_HAPTIC = 1
CUE_VISUAL = 2

OPERATOR_PARAMS = np.dtype([
    ("dt_s", "f8"),
    ("hand_k_n_per_m", "f8"), ("hand_b_n_s_per_m", "f8"),
    ("v_approach_m_per_s", "f8"),
    ("rt_haptic_s", "f8"), ("rt_visual_s", "f8"), ("react_visual", "i8"),
    ("f_detect_n", "f8"),
    ("weber_force", "f8"),
    ("f_target_n", "f8"), ("force_gain_m_per_s_per_n", "f8"), ("perception_delay_s", "f8"),
    ("press_time_s", "f8"),
    ("v_release_m_per_s", "f8"), ("release_height_m", "f8"),
    ("anticipate", "i8"), ("slow_gap_m", "f8"), ("slow_factor", "f8"),
    ("move_and_wait", "i8"), ("wait_tol_m", "f8"),
    ("hover_height_m", "f8"), ("v_move_m_per_s", "f8"),
    ("idle_s", "f8"),
    ("weber_stiffness", "f8"),
    ("nx", "f8"), ("ny", "f8"), ("nz", "f8"), ("d_m", "f8"),  # the surface as the operator sees it
    ("perception_lag_ticks", "i8"),  # int(perception_delay_s / dt_s + 0.5), derived once
])

OPERATOR_STATE = np.dtype([
    ("phase", "i8"), ("touch", "i8"), ("t_phase_s", "f8"),
    ("xh_x", "f8"), ("xh_y", "f8"), ("xh_z", "f8"), ("vh_x", "f8"), ("vh_y", "f8"), ("vh_z", "f8"),
    ("cue", "i8"), ("t_cue_s", "f8"), ("t_react_end_s", "f8"), ("t_haptic_s", "f8"), ("t_visual_s", "f8"),
    ("bias", "f8"),  # per-touch multiplicative force-perception bias (Weber)
    ("sn", "f8"), ("sx", "f8"), ("sy", "f8"), ("sxx", "f8"), ("sxy", "f8"),
    ("f_max_touch_n", "f8"), ("f_perc_n", "f8"),
    ("perc_head", "i8"),
    ("t_done_s", "f8"), ("done", "i8"),
])

# per-touch results columns
TR_K_PERCEIVED = 0  # perceived stiffness [N/m] (NaN: no usable press)
TR_K_IDENTIFIED = 1  # chosen category [N/m]
TR_T_HAPTIC = 2  # OP time of the first felt contact [s]
TR_T_VISUAL = 3  # OP time the contact was first seen [s]
TR_F_MAX = 4  # max rendered force during the touch [N]
TR_T_RELEASE = 5  # time the release began [s]
TR_COLS = 6


def new_operator_state(x0: tuple[float, float, float]) -> np.ndarray:
    # one make_record call, not st[0][name] = value per field (~0.4 µs each from Python)
    return make_record(OPERATOR_STATE, xh_x=x0[0], xh_y=x0[1], xh_z=x0[2], t_haptic_s=-1.0, t_visual_s=-1.0,
                       perc_head=-1)


@njit(cache=True, error_model="numpy")
def _move_toward(s, tx: float, ty: float, tz: float, v: float, dt: float) -> bool:
    """Move the intended hand position toward t at speed v; True when there."""
    dx, dy, dz = tx - s.xh_x, ty - s.xh_y, tz - s.xh_z
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    step = v * dt
    if dist <= step or dist < 1e-9:
        s.xh_x, s.xh_y, s.xh_z = tx, ty, tz
        s.vh_x, s.vh_y, s.vh_z = 0.0, 0.0, 0.0
        return True
    f = step / dist
    s.vh_x, s.vh_y, s.vh_z = dx / dist * v, dy / dist * v, dz / dist * v
    s.xh_x += dx * f
    s.xh_y += dy * f
    s.xh_z += dz * f
    return False


@njit(cache=True, error_model="numpy")
def _start_touch(s, rng, weber_force: float) -> None:
    s.cue = 0
    s.t_cue_s = -1.0
    s.t_haptic_s = -1.0
    s.t_visual_s = -1.0
    s.sn = 0.0
    s.sx = 0.0
    s.sy = 0.0
    s.sxx = 0.0
    s.sxy = 0.0
    s.f_max_touch_n = 0.0
    s.bias = weber_force * draw_normal(rng) if weber_force > 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def _identify(s, q, rng, categories: np.ndarray) -> tuple[float, float]:
    """Perceived stiffness from the press (least-squares slope of perceived force vs depth)
    and the nearest category in log scale. NaN, NaN when the press gave too little data."""
    n = s.sn
    den = n * s.sxx - s.sx * s.sx
    if n < 10.0 or not (den > 0.0):
        return math.nan, math.nan
    slope = (n * s.sxy - s.sx * s.sy) / den
    k = slope * (1.0 + q.weber_stiffness * draw_normal(rng))
    if not (k > 0.0):
        return k, categories[0]
    best = categories[0]
    bd = math.inf
    for c in categories:
        dd = abs(math.log(k) - math.log(c))
        if dd < bd:
            bd = dd
            best = c
    return k, best


@njit(cache=True, error_model="numpy", inline="always")
def operator_step(
    st: np.ndarray, p: np.ndarray, targets: np.ndarray, categories: np.ndarray, results: np.ndarray,
    perc_buf: np.ndarray, rng,
    f_rendered_n: float, video_contact: bool, vid_x: float, vid_y: float, vid_z: float,
    xd_x: float, xd_y: float, xd_z: float, vd_x: float, vd_y: float, vd_z: float,
    t_s: float,
) -> tuple[float, float, float]:
    """One operator tick; returns the hand force on the device [N].

    ``targets`` (n_touches, 3) are surface points to touch [m]; ``categories`` the
    stiffness values to choose from [N/m]; ``results`` (n_touches, TR_COLS) receives the
    per-touch results; ``perc_buf`` a ring of rendered force magnitudes for the
    sensorimotor delay. Inputs: the rendered force magnitude [N], what the display shows
    (contact flag and slave position), and the device position and velocity.
    """
    s = st[0]
    q = p[0]
    dt = q.dt_s
    nx, ny, nz, d = q.nx, q.ny, q.nz, q.d_m

    # sensorimotor delay of the force the operator regulates on
    nb = perc_buf.shape[0]
    s.perc_head = ring_next(s.perc_head, nb)
    perc_buf[s.perc_head] = f_rendered_n
    lag = q.perception_lag_ticks
    if lag > nb - 1:
        lag = nb - 1
    f_delayed = perc_buf[ring_wrap(s.perc_head - lag, nb)]
    s.f_perc_n = f_delayed * (1.0 + s.bias)

    ph = s.phase
    i = s.touch
    n_t = targets.shape[0]
    if ph != PH_DONE and ph != PH_IDLE and i < n_t:
        if f_rendered_n > s.f_max_touch_n:
            s.f_max_touch_n = f_rendered_n

    if ph == PH_IDLE:
        s.vh_x, s.vh_y, s.vh_z = 0.0, 0.0, 0.0
        if t_s - s.t_phase_s >= q.idle_s:
            _start_touch(s, rng, q.weber_force)
            s.phase = PH_MOVE
            s.t_phase_s = t_s
    elif ph == PH_MOVE:
        tx = targets[i, 0] + nx * q.hover_height_m
        ty = targets[i, 1] + ny * q.hover_height_m
        tz = targets[i, 2] + nz * q.hover_height_m
        # from a start above the hover height, first go down to it only if the target is
        # straight below (Experiment A starts 10 cm above and approaches from there)
        h = nx * s.xh_x + ny * s.xh_y + nz * s.xh_z - d
        # lateral distance of the hand from the target's normal line: the hand's point at the
        # hover height (hand - n (h - hover)) minus the hover point
        lat = math.sqrt((s.xh_x - tx - nx * (h - q.hover_height_m)) ** 2
                        + (s.xh_y - ty - ny * (h - q.hover_height_m)) ** 2
                        + (s.xh_z - tz - nz * (h - q.hover_height_m)) ** 2)
        if lat < 1e-3 and h >= q.hover_height_m:
            there = True
        else:
            there = _move_toward(s, tx, ty, tz, q.v_move_m_per_s, dt)
        if there:
            s.phase = PH_WAIT if q.move_and_wait != 0 else PH_APPROACH
            s.t_phase_s = t_s
    elif ph == PH_WAIT:
        s.vh_x, s.vh_y, s.vh_z = 0.0, 0.0, 0.0
        ex, ey, ez = vid_x - s.xh_x, vid_y - s.xh_y, vid_z - s.xh_z
        if math.sqrt(ex * ex + ey * ey + ez * ez) <= q.wait_tol_m:
            s.phase = PH_APPROACH
            s.t_phase_s = t_s
    if s.phase == PH_APPROACH or s.phase == PH_REACT:
        v = q.v_approach_m_per_s
        if s.phase == PH_APPROACH and q.anticipate != 0:
            gap = nx * vid_x + ny * vid_y + nz * vid_z - d  # the gap seen on the video
            if gap < q.slow_gap_m:
                v *= q.slow_factor
        if s.phase == PH_REACT:
            v = math.sqrt(s.vh_x ** 2 + s.vh_y ** 2 + s.vh_z ** 2)  # keeps going until it reacts
        s.vh_x, s.vh_y, s.vh_z = -nx * v, -ny * v, -nz * v
        s.xh_x += s.vh_x * dt
        s.xh_y += s.vh_y * dt
        s.xh_z += s.vh_z * dt
        # contact cues and reaction
        if f_rendered_n > q.f_detect_n and s.t_haptic_s < 0.0:
            s.t_haptic_s = t_s
            end = t_s + q.rt_haptic_s
            if s.cue == CUE_NONE or end < s.t_react_end_s:
                s.t_react_end_s = end
            if s.cue == CUE_NONE:
                s.cue = CUE_HAPTIC
                s.t_cue_s = t_s
        if video_contact and s.t_visual_s < 0.0:
            s.t_visual_s = t_s
            if q.react_visual != 0:
                end = t_s + q.rt_visual_s
                if s.cue == CUE_NONE or end < s.t_react_end_s:
                    s.t_react_end_s = end
                if s.cue == CUE_NONE:
                    s.cue = CUE_VISUAL
                    s.t_cue_s = t_s
        if s.cue != CUE_NONE:
            if s.phase == PH_APPROACH:
                s.phase = PH_REACT
                s.t_phase_s = t_s
            if t_s >= s.t_react_end_s:
                s.phase = PH_PRESS
                s.t_phase_s = t_s
    elif s.phase == PH_PRESS:
        if video_contact and s.t_visual_s < 0.0:
            s.t_visual_s = t_s
        if f_rendered_n > q.f_detect_n and s.t_haptic_s < 0.0:
            s.t_haptic_s = t_s
        # integral force regulation on the perceived force, rate-limited to the approach speed
        rate = q.force_gain_m_per_s_per_n * (q.f_target_n - s.f_perc_n)
        vmax = q.v_approach_m_per_s
        if rate > vmax:
            rate = vmax
        elif rate < -vmax:
            rate = -vmax
        s.vh_x, s.vh_y, s.vh_z = -nx * rate, -ny * rate, -nz * rate
        s.xh_x += s.vh_x * dt
        s.xh_y += s.vh_y * dt
        s.xh_z += s.vh_z * dt
        # stiffness perception: force against displacement at the same instant (the
        # sensorimotor delay slows the regulation loop, not the felt force-displacement
        # relation); the Weber bias scales the felt force
        f_felt = f_rendered_n * (1.0 + s.bias)
        if f_felt > q.f_detect_n:
            depth = -(nx * xd_x + ny * xd_y + nz * xd_z)
            s.sn += 1.0
            s.sx += depth
            s.sy += f_felt
            s.sxx += depth * depth
            s.sxy += depth * f_felt
        if t_s - s.t_phase_s >= q.press_time_s:
            k_p, k_id = _identify(s, q, rng, categories)
            results[i, TR_K_PERCEIVED] = k_p
            results[i, TR_K_IDENTIFIED] = k_id
            results[i, TR_T_HAPTIC] = s.t_haptic_s
            results[i, TR_T_VISUAL] = s.t_visual_s
            results[i, TR_T_RELEASE] = t_s
            s.phase = PH_RELEASE
            s.t_phase_s = t_s
    elif s.phase == PH_RELEASE:
        h = nx * s.xh_x + ny * s.xh_y + nz * s.xh_z - d
        up = q.release_height_m if i == n_t - 1 else q.hover_height_m
        if h >= up:
            s.vh_x, s.vh_y, s.vh_z = 0.0, 0.0, 0.0
            results[i, TR_F_MAX] = s.f_max_touch_n
            s.touch = i + 1
            if s.touch >= n_t:
                s.phase = PH_DONE
                s.done = 1
                s.t_done_s = t_s
            else:
                _start_touch(s, rng, q.weber_force)
                s.phase = PH_MOVE
            s.t_phase_s = t_s
        else:
            v = q.v_release_m_per_s
            s.vh_x, s.vh_y, s.vh_z = nx * v, ny * v, nz * v
            s.xh_x += s.vh_x * dt
            s.xh_y += s.vh_y * dt
            s.xh_z += s.vh_z * dt
    elif s.phase == PH_DONE:
        s.vh_x, s.vh_y, s.vh_z = 0.0, 0.0, 0.0

    # hand impedance coupling the intended position to the device
    k = q.hand_k_n_per_m
    b = q.hand_b_n_s_per_m
    return (k * (s.xh_x - xd_x) + b * (s.vh_x - vd_x),
            k * (s.xh_y - xd_y) + b * (s.vh_y - vd_y),
            k * (s.xh_z - xd_z) + b * (s.vh_z - vd_z))


@njit(cache=True, error_model="numpy", inline="always")
def operator_device_tick(
    st: np.ndarray, p: np.ndarray, targets: np.ndarray, categories: np.ndarray, results: np.ndarray,
    perc_buf: np.ndarray, rng, ws, wq, fm_x: float, fm_y: float, fm_z: float,
    video_contact: bool, vid_x: float, vid_y: float, vid_z: float, t_s: float,
) -> None:
    """The operator reacts to the rendered force ``F_m`` [N] and the display, then the master
    device (world record ``ws``, params ``wq``) moves one tick: one implementation for the
    compiled loop and ``sides.OperatorSide``."""
    fm = math.sqrt(fm_x * fm_x + fm_y * fm_y + fm_z * fm_z)
    fhx, fhy, fhz = operator_step(st, p, targets, categories, results, perc_buf, rng,
                                  fm, video_contact, vid_x, vid_y, vid_z,
                                  ws.xd_x, ws.xd_y, ws.xd_z, ws.vd_x, ws.vd_y, ws.vd_z, t_s)
    device_integrate(ws, wq, fm_x, fm_y, fm_z, fhx, fhy, fhz)
