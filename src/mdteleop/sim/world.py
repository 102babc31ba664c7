"""The simulated remote world and operator-side device (SPEC §3.2, §3.4, §5).

* Environment: a soft planar object ``n . x = d`` with spatially varying stiffness over
  a grid of plane-coordinate cells; Kelvin-Voigt contact ``F = k δ + b δ̇`` (default)
  or Hunt-Crossley ``F = k δ + λ δ δ̇``; never pulling; frictionless.
* Slave robot: point mass with viscous friction, driven by the TOP's actuator force.
* Force sensor: noise, bias and first-order bandwidth. Distance sensors: rays fixed to
  the tool with noise and a range window (Phidgets IR: 4-30 cm).
* Camera: frames at a frame rate with capture/encode latency; a frame records what it
  shows (slave position, contact, deformation).
* Master device: point mass with damping, force limit, position resolution, workspace.

Everything integrates with semi-implicit Euler at the simulator's tick; all noise comes
from the world's own seeded generator.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from numba import njit

from mdteleop.core import messages as M
from mdteleop.core.filters import lowpass_alpha
from mdteleop.core.geometry import plane_basis, plane_coords_in, ray_plane
from mdteleop.core.model import cell_index
from mdteleop.core.records import make_record
from mdteleop.core.rendering import saturate3
from mdteleop.core.ring import ring_next, ring_wrap
from mdteleop.sim.rng import draw_normal

CONTACT_KELVIN_VOIGT = 0
CONTACT_HUNT_CROSSLEY = 1

WORLD_PARAMS = np.dtype([
    ("dt_s", "f8"),
    ("env_nx", "f8"), ("env_ny", "f8"), ("env_nz", "f8"), ("env_d_m", "f8"),
    ("env_u0_m", "f8"), ("env_v0_m", "f8"), ("env_cell_u_m", "f8"), ("env_cell_v_m", "f8"),
    ("env_nu", "i8"), ("env_nv", "i8"),
    ("env_b_n_s_per_m", "f8"), ("contact_model", "i8"), ("hc_lambda_n_s_per_m2", "f8"),
    ("slave_mass_kg", "f8"), ("slave_b_n_s_per_m", "f8"),
    ("fs_noise_n", "f8"), ("fs_bias_x_n", "f8"), ("fs_bias_y_n", "f8"), ("fs_bias_z_n", "f8"),
    ("fs_cutoff_hz", "f8"),
    ("ds_noise_m", "f8"), ("ds_noise_rel", "f8"), ("ds_min_m", "f8"), ("ds_max_m", "f8"),
    ("ds_period_ticks", "i8"),
    ("cam_period_ticks", "f8"), ("cam_latency_ticks", "i8"),
    ("dev_mass_kg", "f8"), ("dev_b_n_s_per_m", "f8"), ("dev_f_max_n", "f8"),
    ("dev_resolution_m", "f8"), ("dev_workspace_m", "f8"), ("dev_vel_cutoff_hz", "f8"),
    ("dev_x0", "f8"), ("dev_y0", "f8"), ("dev_z0", "f8"),
    # derived from the fields above once, not every tick (``derived_world_params``)
    ("env_e1x", "f8"), ("env_e1y", "f8"), ("env_e1z", "f8"),  # plane_basis of the object's normal
    ("env_e2x", "f8"), ("env_e2y", "f8"), ("env_e2z", "f8"),
    ("slave_inv_mass", "f8"), ("dev_inv_mass", "f8"),  # 1 / mass [1/kg]
    ("fs_alpha", "f8"), ("dev_vel_alpha", "f8"),  # lowpass_alpha of the force sensor, device velocity
])


def derived_world_params(values: dict) -> dict:
    """The derived fields of ``WORLD_PARAMS`` from the others (SI): the object plane's basis,
    inverse masses and the low-pass factors; the compiled code uses them as it computed
    them every tick before, so the values are the same bit for bit."""
    e = plane_basis(values["env_nx"], values["env_ny"], values["env_nz"])
    dt = values["dt_s"]
    return {"env_e1x": e[0], "env_e1y": e[1], "env_e1z": e[2], "env_e2x": e[3], "env_e2y": e[4], "env_e2z": e[5],
            "slave_inv_mass": 1.0 / values["slave_mass_kg"], "dev_inv_mass": 1.0 / values["dev_mass_kg"],
            "fs_alpha": lowpass_alpha(values["fs_cutoff_hz"], dt),
            "dev_vel_alpha": lowpass_alpha(values["dev_vel_cutoff_hz"], dt)}

WORLD_STATE = np.dtype([
    ("xs_x", "f8"), ("xs_y", "f8"), ("xs_z", "f8"), ("vs_x", "f8"), ("vs_y", "f8"), ("vs_z", "f8"),
    ("fe_x", "f8"), ("fe_y", "f8"), ("fe_z", "f8"), ("pen_m", "f8"), ("env_k", "f8"), ("env_cell", "i8"),
    ("fs_x", "f8"), ("fs_y", "f8"), ("fs_z", "f8"),
    ("xd_x", "f8"), ("xd_y", "f8"), ("xd_z", "f8"), ("vd_x", "f8"), ("vd_y", "f8"), ("vd_z", "f8"),
    ("xm_x", "f8"), ("xm_y", "f8"), ("xm_z", "f8"), ("vm_x", "f8"), ("vm_y", "f8"), ("vm_z", "f8"),
    ("cam_next", "f8"), ("cam_frame", "i8"), ("cam_head", "i8"), ("cam_count", "i8"),
    ("xq_x", "f8"), ("xq_y", "f8"), ("xq_z", "f8"),  # device position xm_* was quantised from (NaN: none yet)
    # distance sensors: the tick of the last call and the ticks from it to the next reading
    # (1..ds_period_ticks; 0: not counted yet), see distance_sensors
    ("ds_last_tick", "i8"), ("ds_wait", "i8"),
])

# The smallest normal double [-]. A device velocity below it is set to zero: when the quantised
# position stands still, the low-pass filter's ``v + a (0 - v)`` rounds back to ``v`` once v is
# subnormal (~5e-324), so the velocity never reaches zero, and every multiplication with a
# subnormal is ~37x slower on common x86 CPUs (it made the simulated trial's loop ~40 % slower).
FLOAT_MIN = sys.float_info.min

CAM_QUEUE = 64  # frames in flight at least (more when fps x latency needs them)
CAM_READY = M.MSG_LEN - 1  # column of a queued frame row holding its ready tick


def camera_queue(p: np.ndarray) -> np.ndarray:
    """The camera's frame queue for world parameters ``p``: room for every frame in flight
    (latency / frame period + margin), so no capture is skipped at any fps and latency."""
    q = p[0]
    period = float(q["cam_period_ticks"])
    in_flight = int(math.ceil(float(q["cam_latency_ticks"]) / period)) + 4 if period > 0.0 else 0
    return np.zeros((max(CAM_QUEUE, in_flight), M.MSG_LEN))


def new_world_state(p: np.ndarray, slave_x0: tuple[float, float, float]) -> np.ndarray:
    q = p[0]
    x0, y0, z0 = q["dev_x0"], q["dev_y0"], q["dev_z0"]
    # one make_record call, not st[0][name] = value per field (~0.4 µs each from Python)
    return make_record(WORLD_STATE, xs_x=slave_x0[0], xs_y=slave_x0[1], xs_z=slave_x0[2],
                       xd_x=x0, xd_y=y0, xd_z=z0, xm_x=x0, xm_y=y0, xm_z=z0, cam_head=-1,
                       xq_x=math.nan, xq_y=math.nan, xq_z=math.nan)


def default_sensor_geometry(tilt_rad: float = 0.17, spread_m: float = 0.03, up_m: float = 0.02) -> np.ndarray:
    """Four distance sensors around the tool looking down, tilted outwards (n_sensors, 6).

    Offsets [m] from the tool point and unit ray directions in the world frame.
    """
    rows = []
    for ax, ay in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        dx, dy, dz = ax * math.sin(tilt_rad), ay * math.sin(tilt_rad), -math.cos(tilt_rad)
        rows.append((ax * spread_m, ay * spread_m, up_m, dx, dy, dz))
    return np.array(rows, dtype=np.float64)


@njit(cache=True, error_model="numpy", inline="always")
def env_contact(q, env_k: np.ndarray, x: float, y: float, z: float, vx: float, vy: float, vz: float
                ) -> tuple[float, float, float, float, float, int]:
    """Contact force of the environment on a point (Fx, Fy, Fz, penetration, k, cell)."""
    nx, ny, nz, d = q.env_nx, q.env_ny, q.env_nz, q.env_d_m
    pen = d - (nx * x + ny * y + nz * z)
    u1, u2 = plane_coords_in(x, y, z, nx, ny, nz, d, q.env_e1x, q.env_e1y, q.env_e1z, q.env_e2x, q.env_e2y, q.env_e2z)
    c = cell_index(u1, u2, q.env_u0_m, q.env_v0_m, q.env_cell_u_m, q.env_cell_v_m, q.env_nu, q.env_nv)
    k = env_k[c]
    if not (pen > 0.0):
        return 0.0, 0.0, 0.0, pen, k, c
    rate = -(nx * vx + ny * vy + nz * vz)
    if q.contact_model == CONTACT_HUNT_CROSSLEY:
        f = k * pen + q.hc_lambda_n_s_per_m2 * pen * rate
    else:
        f = k * pen + q.env_b_n_s_per_m * rate
    if f < 0.0:
        f = 0.0  # a soft object pushes, it never pulls
    return f * nx, f * ny, f * nz, pen, k, c


@njit(cache=True, error_model="numpy", inline="always")
def slave_integrate(s, q, env_k: np.ndarray, fax: float, fay: float, faz: float) -> None:
    """Advance the slave one tick under actuator force F_a [N] and the contact force."""
    fex, fey, fez, pen, k, c = env_contact(q, env_k, s.xs_x, s.xs_y, s.xs_z, s.vs_x, s.vs_y, s.vs_z)
    s.fe_x, s.fe_y, s.fe_z, s.pen_m, s.env_k, s.env_cell = fex, fey, fez, pen, k, c
    dt = q.dt_s
    im = q.slave_inv_mass
    b = q.slave_b_n_s_per_m
    s.vs_x += dt * im * (fax + fex - b * s.vs_x)
    s.vs_y += dt * im * (fay + fey - b * s.vs_y)
    s.vs_z += dt * im * (faz + fez - b * s.vs_z)
    s.xs_x += dt * s.vs_x
    s.xs_y += dt * s.vs_y
    s.xs_z += dt * s.vs_z


@njit(cache=True, error_model="numpy", inline="always")
def force_sensor(s, q, rng) -> tuple[float, float, float]:
    """Measured contact force [N]: first-order low-pass of force + bias + noise."""
    return force_sensor_of(s, q, rng, s.fe_x, s.fe_y, s.fe_z)


@njit(cache=True, error_model="numpy", inline="always")
def force_sensor_of(s, q, rng, fx: float, fy: float, fz: float) -> tuple[float, float, float]:
    """The force sensor's reading [N] of the force ``F`` [N] it is loaded with: bias and
    noise added, then a first-order low-pass (state ``s.fs_*``). The built-in world loads
    it with the contact force; the MuJoCo world with the wrist sensor's load-compensated
    reading."""
    a = q.fs_alpha
    nz_ = q.fs_noise_n
    rx = fx + q.fs_bias_x_n + (nz_ * draw_normal(rng) if nz_ > 0.0 else 0.0)
    ry = fy + q.fs_bias_y_n + (nz_ * draw_normal(rng) if nz_ > 0.0 else 0.0)
    rz = fz + q.fs_bias_z_n + (nz_ * draw_normal(rng) if nz_ > 0.0 else 0.0)
    s.fs_x += a * (rx - s.fs_x)
    s.fs_y += a * (ry - s.fs_y)
    s.fs_z += a * (rz - s.fs_z)
    return s.fs_x, s.fs_y, s.fs_z


@njit(cache=True, error_model="numpy", inline="always")
def distance_sensors(s, q, geom: np.ndarray, rng, tick: int, ranges: np.ndarray) -> None:
    """Fill ``ranges`` [m] with one reading per sensor, NaN when none this tick.

    A reading exists every ``ds_period_ticks`` when the ray hits the (undeformed) object
    plane within [ds_min_m, ds_max_m]; noise std = ds_noise_m + ds_noise_rel * range.
    """
    for i in range(geom.shape[0]):
        ranges[i] = math.nan
    period = q.ds_period_ticks
    if period <= 0:
        return
    # a reading when ``tick % period == 0``; counted down from the last call when the ticks come
    # one after another (the simulator's loop), so that the integer division (tens of cycles)
    # runs only at the first call or after a driver skipped or repeated ticks
    if s.ds_wait > 0 and tick == s.ds_last_tick + 1:
        wait = s.ds_wait - 1
    else:
        r = tick % period
        wait = period - r if r != 0 else 0
    s.ds_last_tick = tick
    if wait != 0:
        s.ds_wait = wait
        return
    s.ds_wait = period
    for i in range(geom.shape[0]):
        r = ray_plane(s.xs_x + geom[i, 0], s.xs_y + geom[i, 1], s.xs_z + geom[i, 2],
                      geom[i, 3], geom[i, 4], geom[i, 5], q.env_nx, q.env_ny, q.env_nz, q.env_d_m)
        ranges[i] = distance_reading(q, rng, r)


@njit(cache=True, error_model="numpy", inline="always")
def distance_reading(q, rng, r: float) -> float:
    """One distance sensor's reading [m] of the true range ``r`` [m] (negative or inf: the
    ray hits nothing): ``r`` plus Gaussian noise of std ``ds_noise_m + ds_noise_rel * r``,
    NaN outside [ds_min_m, ds_max_m] (a miss). The noise is drawn for every ray, hit or
    not, so the generator's sequence does not depend on what the rays see."""
    noise = (q.ds_noise_m + q.ds_noise_rel * r) * draw_normal(rng)
    if r < q.ds_min_m or r > q.ds_max_m:
        return math.nan
    return r + noise


@njit(cache=True, error_model="numpy", inline="always")
def camera_step(s, q, queue: np.ndarray, tick: int, frame_out: np.ndarray) -> bool:
    """Capture a frame when due and release the one whose latency has passed.

    Returns True and fills ``frame_out`` when a frame is ready to send at this tick.
    """
    if q.cam_period_ticks > 0.0 and tick >= s.cam_next:
        s.cam_next += q.cam_period_ticks
        if s.cam_count < queue.shape[0]:
            s.cam_head = ring_next(s.cam_head, queue.shape[0])
            r = queue[s.cam_head]
            for j in range(M.MSG_LEN):
                r[j] = 0.0
            r[M.F_TYPE] = M.MSG_VIDEO
            r[M.V_T_CAPTURE] = tick * q.dt_s
            r[M.V_X], r[M.V_X + 1], r[M.V_X + 2] = s.xs_x, s.xs_y, s.xs_z
            # contact as the picture shows it: the penetration of the position in this frame
            pen = q.env_d_m - (q.env_nx * s.xs_x + q.env_ny * s.xs_y + q.env_nz * s.xs_z)
            r[M.V_CONTACT] = 1.0 if pen > 0.0 else 0.0
            r[M.V_DEPTH] = pen if pen > 0.0 else 0.0
            r[M.V_FORCE] = math.sqrt(s.fe_x ** 2 + s.fe_y ** 2 + s.fe_z ** 2)
            r[M.V_FRAME] = s.cam_frame
            r[CAM_READY] = tick + q.cam_latency_ticks
            s.cam_frame += 1
            s.cam_count += 1
    if s.cam_count == 0:
        return False
    tail = ring_wrap(s.cam_head - s.cam_count + 1, queue.shape[0])
    if queue[tail, CAM_READY] > tick:
        return False
    for j in range(M.MSG_LEN):
        frame_out[j] = queue[tail, j]
    frame_out[CAM_READY] = 0.0
    s.cam_count -= 1
    return True


@njit(cache=True, error_model="numpy", inline="always")
def sense_all(s, q, geom: np.ndarray, rng, tick: int, ranges: np.ndarray, cam_q: np.ndarray,
              frame_out: np.ndarray) -> tuple[float, float, float, bool]:
    """All TOP-side sensing of one tick, in the order the simulator runs it (one implementation
    for the compiled loop and ``sides.RemoteWorld``): distance sensors into ``ranges`` [m],
    the force sensor (returned, [N]) and the camera (True when ``frame_out`` holds a frame)."""
    distance_sensors(s, q, geom, rng, tick, ranges)
    fx, fy, fz = force_sensor(s, q, rng)
    ready = camera_step(s, q, cam_q, tick, frame_out)
    return fx, fy, fz, ready


@njit(cache=True, error_model="numpy", inline="always")
def device_integrate(s, q, fmx: float, fmy: float, fmz: float, fhx: float, fhy: float, fhz: float) -> None:
    """Advance the master device one tick under the rendered force F_m and the hand force.

    The device limits its actuator force to ``dev_f_max_n``, stays inside a cube of
    half-width ``dev_workspace_m`` around its start, and reports its position quantised
    to ``dev_resolution_m`` with a low-pass-filtered finite-difference velocity.
    """
    fmx, fmy, fmz = saturate3(fmx, fmy, fmz, q.dev_f_max_n)
    dt = q.dt_s
    im = q.dev_inv_mass
    b = q.dev_b_n_s_per_m
    s.vd_x += dt * im * (fmx + fhx - b * s.vd_x)
    s.vd_y += dt * im * (fmy + fhy - b * s.vd_y)
    s.vd_z += dt * im * (fmz + fhz - b * s.vd_z)
    s.xd_x += dt * s.vd_x
    s.xd_y += dt * s.vd_y
    s.xd_z += dt * s.vd_z
    w = q.dev_workspace_m
    if w > 0.0:
        if abs(s.xd_x - q.dev_x0) > w:
            s.xd_x = q.dev_x0 + math.copysign(w, s.xd_x - q.dev_x0)
            s.vd_x = 0.0
        if abs(s.xd_y - q.dev_y0) > w:
            s.xd_y = q.dev_y0 + math.copysign(w, s.xd_y - q.dev_y0)
            s.vd_y = 0.0
        if abs(s.xd_z - q.dev_z0) > w:
            s.xd_z = q.dev_z0 + math.copysign(w, s.xd_z - q.dev_z0)
            s.vd_z = 0.0
    res = q.dev_resolution_m
    px, py, pz = s.xm_x, s.xm_y, s.xm_z
    if res > 0.0:
        # the reading of an axis changes only when the device moved along it: an axis at rest
        # (one the hand does not push) costs no division (xq_*: what was last quantised;
        # equal positions quantise to the same reading, -0.0 and 0.0 included)
        # (np.floor: the float, where math.floor gives an int64 that the product converts back,
        # two conversions on the device's latency chain; the same value for any |x| < 2**63)
        if s.xd_x != s.xq_x:
            s.xm_x = np.floor(s.xd_x / res + 0.5) * res
            s.xq_x = s.xd_x
        if s.xd_y != s.xq_y:
            s.xm_y = np.floor(s.xd_y / res + 0.5) * res
            s.xq_y = s.xd_y
        if s.xd_z != s.xq_z:
            s.xm_z = np.floor(s.xd_z / res + 0.5) * res
            s.xq_z = s.xd_z
    else:
        s.xm_x, s.xm_y, s.xm_z = s.xd_x, s.xd_y, s.xd_z
    a = q.dev_vel_alpha
    # finite-difference velocity; a reading that did not change differs by 0, and 0 / dt is 0
    # (the division skipped gives the same sum: vm is never -0.0, so vm + a (0 - vm) is the
    # same whether the difference was +0.0 or -0.0)
    dx, dy, dz = s.xm_x - px, s.xm_y - py, s.xm_z - pz
    s.vm_x += a * ((dx / dt if dx != 0.0 else 0.0) - s.vm_x)
    s.vm_y += a * ((dy / dt if dy != 0.0 else 0.0) - s.vm_y)
    s.vm_z += a * ((dz / dt if dz != 0.0 else 0.0) - s.vm_z)
    if abs(s.vm_x) < FLOAT_MIN:  # a subnormal is zero (FLOAT_MIN)
        s.vm_x = 0.0
    if abs(s.vm_y) < FLOAT_MIN:
        s.vm_y = 0.0
    if abs(s.vm_z) < FLOAT_MIN:
        s.vm_z = 0.0
