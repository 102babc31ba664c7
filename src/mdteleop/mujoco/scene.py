"""The MuJoCo scene of a scenario: the arm, the tool and its sensors, the table, the object.

``build_scene(sc)`` loads the package's MJCF (``assets/lwr_liver.xml``) and, with
MuJoCo's model editing API (``MjSpec``), places what the scenario decides:

* the object: a slab whose top face is the scenario's plane ``n . x = d`` (any tilt),
  with one coloured patch per stiffness area (the liver's three equal areas, 4 cm x 12 cm
  by default, along the plane's first axis as in the built-in world; soft areas pale,
  hard ones dark). Outside the patches the slab has the nearest area's stiffness, as the
  built-in world's clamped cell lookup gives;
* the table under its lowest corner and the arm's base on the table, 0.55 m from the
  plane's centre;
* the distance sensors: one site per ray of ``sim.world.default_sensor_geometry`` (the
  built-in world's pattern: four rays 3 cm around the tool point, 2 cm above it, tilted
  17 deg outwards), fixed to the tool so that they point as the geometry says when the
  tool points down;
* the fixed camera (an oblique view from the front right onto the arm and the object,
  like the paper's Fig. 7) and the off-screen buffer size;
* the arm's start configuration: the tool point at the scenario's start, the tool
  pointing down (inverse kinematics, damped least squares).

The controller's posture task holds the arm near that start configuration.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core.geometry import plane_basis
from mdteleop.mujoco import lwr
from mdteleop.sim import runner as R
from mdteleop.sim import world as W

BASE_DISTANCE_M = 0.55  # arm base to the object's centre along -x [m]
SLAB_THICKNESS_M = 0.06
SLAB_MARGIN_M = 0.14  # slab beyond the stiffness areas [m]: rays reach 8 cm around the tool, which is 3.4 cm off an area over a 20 deg tilt
TOOL_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # tool frame -> world: pointing down (Ry(pi))
CAMERA_POS = (0.42, -0.78, 0.5)  # [m] the fixed scene camera
CAMERA_TARGET = (-0.17, 0.0, 0.17)  # [m] the point it looks at
K_SOFT, K_HARD = 100.0, 2500.0  # [N/m] colour scale of the areas (1 and 25 N/cm, Experiment B)


def mjcf_path() -> str:
    """Path of the package's MJCF file."""
    return str(resources.files("mdteleop.mujoco") / "assets" / "lwr_liver.xml")


@dataclass
class Scene:
    """A compiled scene and what the world needs to know about it (SI, world frame)."""

    model: object  # mujoco.MjModel
    q_start: np.ndarray  # (7,) start configuration [rad]
    tool_body: int
    tip_site: int
    ft_site: int
    com_site: int
    ray_sites: np.ndarray  # (n_rays,) site ids of the distance sensors
    ray_dirs_local: np.ndarray  # (n_rays, 3) ray directions in the tool frame
    env_geomgroup: np.ndarray  # (6,) uint8: the geom groups the rays see
    r_des: np.ndarray  # (3, 3) tool orientation the controller holds
    ik_error_m: float  # tool point error of the start configuration [m]
    ik_error_rad: float
    table_top_z_m: float
    camera: str = "scene"


def _area_rgba(k: float) -> list[float]:
    """Colour of an area of stiffness ``k`` [N/m]: pale (soft) to dark red (hard), log scale."""
    s = min(max(math.log(k / K_SOFT) / math.log(K_HARD / K_SOFT), 0.0), 1.0) if k > 0 else 0.0
    soft, hard = np.array([0.93, 0.66, 0.62]), np.array([0.42, 0.08, 0.08])
    return [*(soft + s * (hard - soft)).tolist(), 1.0]


def scene_key(sc: Scenario) -> str:
    """What :func:`build_scene` builds from ``sc``, except the areas' stiffness (only their
    colour in the scene, :func:`set_area_colours`): two scenarios with the same key share one
    compiled scene."""
    w = sc.world
    return json.dumps({"dt_s": sc.dt_s, "normal": list(w.normal), "offset_m": w.offset_m, "n_areas": len(w.areas),
                       "grid": [float(v) for v in R._area_grid(sc)], "start": [float(v) for v in R.task_geometry(sc)[1]]},
                      sort_keys=True)


def area_geoms(model) -> list[int]:
    """Geom ids of the stiffness areas' coloured patches, in area order."""
    out = []
    while True:
        try:
            out.append(model.geom(f"area{len(out)}").id)
        except KeyError:
            return out


def set_area_colours(model, stiffness_n_per_m) -> None:
    """Colour the areas' patches of a compiled scene for these stiffness values [N/m] (as built)."""
    for g, k in zip(area_geoms(model), stiffness_n_per_m):
        model.geom_rgba[g] = _area_rgba(float(k))


def _quat(rot: np.ndarray) -> list[float]:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=np.float64).reshape(9))
    return q.tolist()


def _look_at(pos, target) -> np.ndarray:
    """Camera frame (columns x, y, z; the camera looks along -z, y up in the image)."""
    z = np.asarray(pos, float) - np.asarray(target, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def build_scene(sc: Scenario, width: int = 640, height: int = 480) -> Scene:
    """The scene of scenario ``sc`` with an off-screen buffer of ``width`` x ``height`` pixels."""
    import mujoco

    spec = mujoco.MjSpec.from_file(mjcf_path())
    spec.option.timestep = sc.dt_s
    spec.visual.global_.offwidth = int(width)
    spec.visual.global_.offheight = int(height)
    n = np.asarray(sc.world.normal, dtype=np.float64)
    d = float(sc.world.offset_m)
    e = plane_basis(*sc.world.normal)
    e1, e2 = np.array(e[:3]), np.array(e[3:])
    rot_obj = np.column_stack([e1, e2, n])
    u0, v0, cu, cv, nu, nv = R._area_grid(sc)
    hx = max(abs(u0), abs(u0 + nu * cu)) + SLAB_MARGIN_M
    hy = max(abs(v0), abs(v0 + nv * cv)) + SLAB_MARGIN_M
    obj = spec.body("object")
    obj.pos = (d * n).tolist()
    obj.quat = _quat(rot_obj)
    slab = spec.geom("slab")
    slab.size = [hx, hy, SLAB_THICKNESS_M / 2]
    slab.pos = [0.0, 0.0, -SLAB_THICKNESS_M / 2]
    for i, k in enumerate(sc.world.areas):
        g = obj.add_geom()
        g.name = f"area{i}"
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [cu / 2 - 0.001, cv / 2 - 0.001, 0.0005]
        g.pos = [u0 + (i + 0.5) * cu, v0 + 0.5 * cv, 0.0005]
        g.rgba = _area_rgba(float(k))
        g.contype, g.conaffinity, g.group, g.mass = 0, 0, 0, 0.0
    # table under the slab's lowest corner, the base on the table
    corners = [d * n + rot_obj @ np.array([sx * hx, sy * hy, -SLAB_THICKNESS_M])
               for sx in (-1, 1) for sy in (-1, 1)]
    table_z = float(min(c[2] for c in corners))
    spec.body("table").pos = [-0.15, 0.0, table_z]
    spec.body("lwr_base").pos = [float(d * n[0]) - BASE_DISTANCE_M, float(d * n[1]), table_z]
    spec.geom("floor").pos = [0.0, 0.0, table_z - 0.72]
    cam = spec.camera("scene")
    cam.pos = list(CAMERA_POS)
    cam.quat = _quat(_look_at(CAMERA_POS, CAMERA_TARGET))
    # distance sensors on the tool: the built-in world's ray pattern, in the tool frame
    geom = W.default_sensor_geometry()
    tool = spec.body("tool")
    tip_local = np.array(spec.site("tip").pos)
    dirs_local = []
    for i, row in enumerate(geom):
        off = TOOL_DOWN.T @ row[:3]
        dl = TOOL_DOWN.T @ row[3:]
        dirs_local.append(dl)
        s = tool.add_site()
        s.name = f"ds{i}"
        s.pos = (tip_local + off).tolist()
        s.size = [0.002, 0.002, 0.002]
        b = tool.add_geom()  # the sensor's housing (visual)
        b.type = mujoco.mjtGeom.mjGEOM_BOX
        b.size = [0.006, 0.009, 0.004]
        b.pos = (tip_local + off - 0.004 * dl).tolist()
        b.rgba = [0.12, 0.2, 0.45, 1.0]
        b.contype, b.conaffinity, b.group, b.mass = 0, 0, 2, 0.002
    ring = tool.add_geom()  # the bracket holding them
    ring.type = mujoco.mjtGeom.mjGEOM_CYLINDER
    ring.size = [0.036, 0.002, 0.0]
    ring.pos = (tip_local + TOOL_DOWN.T @ np.array([0.0, 0.0, geom[0, 2] + 0.006])).tolist()
    ring.rgba = [0.2, 0.2, 0.22, 1.0]
    ring.contype, ring.conaffinity, ring.group, ring.mass = 0, 0, 2, 0.01
    model = spec.compile()
    tool_id = model.body("tool").id
    com_site = model.site("tool_com").id
    model.site_pos[com_site] = model.body_ipos[tool_id]  # the accelerometer at the tool's centre of mass
    groups = np.zeros(6, dtype=np.uint8)
    groups[1] = 1
    targets, start = R.task_geometry(sc)
    q0, err_p, err_r = solve_ik(model, np.asarray(start), TOOL_DOWN)
    return Scene(model=model, q_start=q0, tool_body=tool_id, tip_site=model.site("tip").id, ft_site=model.site("ft").id,
                 com_site=com_site, ray_sites=np.array([model.site(f"ds{i}").id for i in range(len(geom))]),
                 ray_dirs_local=np.array(dirs_local), env_geomgroup=groups, r_des=TOOL_DOWN.copy(),
                 ik_error_m=err_p, ik_error_rad=err_r, table_top_z_m=table_z)


IK_SEED = np.array([0.0, -0.5, 0.0, 1.7, 0.0, -0.95, 0.0])  # elbow up, wrist down [rad]


def orientation_error(rot: np.ndarray, rot_des: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] (small-angle, world frame) turning ``rot`` toward ``rot_des``:
    ``0.5 * sum_i r_i x rd_i`` over the columns."""
    return 0.5 * (np.cross(rot[:, 0], rot_des[:, 0]) + np.cross(rot[:, 1], rot_des[:, 1])
                  + np.cross(rot[:, 2], rot_des[:, 2]))


def solve_ik(model, x_des: np.ndarray, rot_des: np.ndarray, q_seed: np.ndarray = IK_SEED,
             iters: int = 400) -> tuple[np.ndarray, float, float]:
    """Joint angles [rad] putting the tool point at ``x_des`` [m] with orientation ``rot_des``:
    damped least squares with a pull toward ``q_seed`` in the null space, within the joint
    limits (5 deg margin). Returns (q, position error [m], orientation error [rad])."""
    import mujoco

    data = mujoco.MjData(model)
    tip = model.site("tip").id
    q = q_seed.astype(np.float64).copy()
    lim = np.array(lwr.JOINT_LIMIT_RAD) - math.radians(5.0)
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    err = np.zeros(6)
    for _ in range(iters):
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)  # the Jacobian needs the subtree centres of mass
        x = data.site_xpos[tip]
        rot = data.site_xmat[tip].reshape(3, 3)
        err[:3] = x_des - x
        err[3:] = orientation_error(rot, rot_des)
        if np.linalg.norm(err[:3]) < 1e-9 and np.linalg.norm(err[3:]) < 1e-9:
            break
        mujoco.mj_jacSite(model, data, jp, jr, tip)
        jac = np.vstack([jp, jr])[:, :7]
        jjt = jac @ jac.T + 1e-6 * np.eye(6)
        pinv = jac.T @ np.linalg.inv(jjt)
        dq = pinv @ err + (np.eye(7) - pinv @ jac) @ (0.1 * (q_seed - q))
        q = np.clip(q + dq, -lim, lim)
    data.qpos[:7] = q
    mujoco.mj_kinematics(model, data)
    ep = float(np.linalg.norm(x_des - data.site_xpos[tip]))
    return q, ep, rotation_angle(data.site_xmat[tip].reshape(3, 3), rot_des)


def rotation_angle(rot: np.ndarray, rot_des: np.ndarray) -> float:
    """Angle [rad] of the rotation between two orientations (any size, up to pi)."""
    c = (float(np.trace(rot_des.T @ rot)) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, c)))
