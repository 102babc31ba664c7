"""The remote world in MuJoCo: arm, wrist force/torque sensor, distance sensors, soft object.

:class:`MujocoWorld` has the interface of the built-in ``sim.sides.RemoteWorld``
(``geom``, ``sense(tick)``, ``actuate(force)``, the ``w_st`` world-state record), so the
same TOP station drives either, in ``simulate`` (``sim.pydriver``) and in the ``top``
process (``mujoco.robot.MujocoRobot``). One tick:

``sense(k)``
  * the tool point's position and velocity from MuJoCo's kinematics (site ``tip``);
  * the wrist force/torque sensor (MuJoCo ``force``/``torque`` sensors on the site ``ft``
    between the JR3 body and the tool, as a JR3 sits between flange and tool), with the
    tool's load compensated as a JR3 driver does: ``F_contact = m_tool a - F_wrist``
    (``a`` the accelerometer at the tool's centre of mass, which includes gravity). It is
    the interaction of the previous physics step, as the built-in world's sensor reads the
    previous tick's contact force; then the built-in sensor model (noise, bias, first-order
    bandwidth: ``sim.world.force_sensor_of``);
  * the distance sensors: MuJoCo rays (``mj_ray``) from the four sensor sites on the tool,
    along their actual directions, against the environment's geoms (object, table); the
    built-in noise and 4-30 cm window (``sim.world.distance_reading``), NaN for a miss; a
    sensor buried in the object sees nothing;
  * the camera's frame record (``sim.world.camera_step``): what frame ``i`` shows; a
    capture also calls ``on_capture(i, t_capture_s, qpos)`` for the image renderer.

``actuate(F)``
  * contact: the built-in world's Kelvin-Voigt (or Hunt-Crossley) force on the tool point
    (``sim.world.env_contact``: the object has the configured stiffness in N/m, per area),
    applied to the tool body at the tool point (MuJoCo's own contact solver is off);
  * control: the station's force to joint torques (``mujoco.control.osc_torques``);
  * one MuJoCo step of ``dt_s`` (semi-implicit Euler, as the built-in slave).

Randomness: the sensors draw from the world's generator in the built-in world's order.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
from numba import njit

from mdteleop.config import Scenario
from mdteleop.mujoco import control as CTL
from mdteleop.mujoco import lwr
from mdteleop.mujoco.scene import Scene, build_scene
from mdteleop.sim import world as W
from mdteleop.sim.sides import init_remote_state


@njit(cache=True, error_model="numpy")
def _sense(w_st, w_p, rng, tick, raw, ranges, cam_q, frame, site_xpos, site_xmat, sensordata, qvel, jacp,
           idx, m_tool, out):
    """The compiled part of ``MujocoWorld.sense``; ``idx`` = (tip site, ft site, com site,
    force sensor address, accelerometer address); ``out`` (7,): F_meas [N], the
    load-compensated wrist force [N], frame ready (1.0)."""
    s = w_st[0]
    q = w_p[0]
    tip, fts, com, fadr, aadr = idx[0], idx[1], idx[2], idx[3], idx[4]
    s.xs_x, s.xs_y, s.xs_z = site_xpos[tip, 0], site_xpos[tip, 1], site_xpos[tip, 2]
    vx, vy, vz = 0.0, 0.0, 0.0
    for j in range(qvel.shape[0]):
        vx += jacp[0, j] * qvel[j]
        vy += jacp[1, j] * qvel[j]
        vz += jacp[2, j] * qvel[j]
    s.vs_x, s.vs_y, s.vs_z = vx, vy, vz
    for i in range(ranges.shape[0]):
        ranges[i] = math.nan
    if q.ds_period_ticks > 0 and tick % q.ds_period_ticks == 0:
        for i in range(ranges.shape[0]):
            ranges[i] = W.distance_reading(q, rng, raw[i])
    # wrist sensor, load-compensated: F_contact = m a - F_wrist (world frame; both site frames rotated)
    for i in range(3):
        fw = 0.0
        aw = 0.0
        for j in range(3):
            fw += site_xmat[fts, 3 * i + j] * sensordata[fadr + j]
            aw += site_xmat[com, 3 * i + j] * sensordata[aadr + j]
        out[3 + i] = m_tool * aw - fw
    fx, fy, fz = W.force_sensor_of(s, q, rng, out[3], out[4], out[5])
    out[0], out[1], out[2] = fx, fy, fz
    out[6] = 1.0 if W.camera_step(s, q, cam_q, tick, frame) else 0.0


@njit(cache=True, error_model="numpy")
def _actuate(w_st, w_p, env_k, params, f_cmd, f_meas, site_xpos, site_xmat, xipos, xfrc, mass, jacp, jacr, jdp, jdr,
             qpos, qvel, bias, q0, q_lim, tau_max, r_des, idx, tau) -> int:
    """The compiled part of ``MujocoWorld.actuate``: the contact force on the tool point
    (``sim.world.env_contact``) into ``xfrc`` (at the tool body's centre of mass, with its
    moment), then the joint torques into ``tau``; returns the clipped joints."""
    s = w_st[0]
    tip, tool = idx[0], idx[5]
    fx, fy, fz, pen, k, c = W.env_contact(w_p[0], env_k, s.xs_x, s.xs_y, s.xs_z, s.vs_x, s.vs_y, s.vs_z)
    s.fe_x, s.fe_y, s.fe_z, s.pen_m, s.env_k, s.env_cell = fx, fy, fz, pen, k, c
    ax = site_xpos[tip, 0] - xipos[tool, 0]
    ay = site_xpos[tip, 1] - xipos[tool, 1]
    az = site_xpos[tip, 2] - xipos[tool, 2]
    xfrc[tool, 0], xfrc[tool, 1], xfrc[tool, 2] = fx, fy, fz
    xfrc[tool, 3] = ay * fz - az * fy
    xfrc[tool, 4] = az * fx - ax * fz
    xfrc[tool, 5] = ax * fy - ay * fx
    n = qvel.shape[0]
    jac = np.empty((6, n))
    jdq = np.zeros(6)
    for j in range(n):
        for i in range(3):
            jac[i, j] = jacp[i, j]
            jac[3 + i, j] = jacr[i, j]
            jdq[i] += jdp[i, j] * qvel[j]
            jdq[3 + i] += jdr[i, j] * qvel[j]
    rot = site_xmat[tip].reshape(3, 3)
    return CTL.osc_torques(params, mass, jac, jdq, bias, qpos[:n], qvel, q0, q_lim, tau_max, rot, r_des,
                           f_cmd, f_meas, tau)


class MujocoWorld:
    """Arm, sensors and object of scenario ``sc`` in MuJoCo (see the module docstring).

    ``rng`` the sensors' noise generator (default: the scenario seed's, as
    ``sides.RemoteWorld``); ``scene`` a scene built before (``build_scene``; default: built
    here, 640 x 480 off-screen buffer).
    """

    def __init__(self, sc: Scenario, rng: np.random.Generator | None = None, scene: Scene | None = None) -> None:
        import mujoco

        self._mj = mujoco
        self.sc = sc
        self.scene = scene if scene is not None else build_scene(sc)
        m = self.model = self.scene.model
        self.data = mujoco.MjData(m)
        init_remote_state(self, sc, rng)
        self.raw = np.full(self.geom.shape[0], -1.0)
        self.nv = m.nv
        self.mass = np.zeros((m.nv, m.nv))
        self.jacp = np.zeros((3, m.nv))
        self.jacr = np.zeros((3, m.nv))
        self.jac = np.zeros((6, m.nv))
        self.jdp = np.zeros((3, m.nv))
        self.jdr = np.zeros((3, m.nv))
        self.jdot = np.zeros((6, m.nv))
        self.tau = np.zeros(m.nv)
        self.f_cmd = np.zeros(3)
        self.f_meas = np.zeros(3)
        self._out = np.zeros(7)
        self.params = CTL.control_params(sc.world.slave_mass_kg, sc.world.slave_b_n_s_per_m)
        self.q_lim = np.array(lwr.JOINT_LIMIT_RAD)
        self.tau_max = np.array(lwr.TORQUE_LIMIT_NM)
        self.m_tool = float(m.body_mass[self.scene.tool_body])
        s = self.scene
        self._tip = s.tip_site
        self._tool = s.tool_body
        self._ft = m.sensor("ft_force").adr[0]
        self._acc = m.sensor("tool_acc").adr[0]
        self._ft_site = s.ft_site
        self._com_site = s.com_site
        self._ray_sites = s.ray_sites
        self._dirs = s.ray_dirs_local
        self._groups = s.env_geomgroup
        self._geomid = np.zeros(1, dtype=np.int32)
        self._idx = np.array([s.tip_site, s.ft_site, s.com_site, self._ft, self._acc, s.tool_body], dtype=np.int64)
        self._ds_period = int(self.w_p[0]["ds_period_ticks"])
        self._jac_site = mujoco.mj_jacSite
        self._env_boxes = [g for g in range(m.ngeom) if m.geom_group[g] == 1 and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
        self.on_capture: Callable[[int, float, np.ndarray], None] | None = None
        self.clipped_ticks = 0  # ticks with a torque at its limit
        self.ticks = 0
        self.braking = False
        self.reset()

    # ---- state

    def reset(self) -> None:
        """The arm at rest in its start configuration, the world state at the scenario's start."""
        mj = self._mj
        mj.mj_resetData(self.model, self.data)
        self.data.qpos[:7] = self.scene.q_start
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = 0.0
        mj.mj_forward(self.model, self.data)
        mj.mj_step1(self.model, self.data)
        self.braking = False
        self.params[10] = 0.0

    @property
    def tool_rotation(self) -> np.ndarray:
        """The tool frame's orientation in the world (3, 3)."""
        return self.data.site_xmat[self._tip].reshape(3, 3)

    # ---- the tick

    def _rays(self) -> None:
        mj, m, d = self._mj, self.model, self.data
        rot = d.site_xmat[self._tip].reshape(3, 3)
        for i, sid in enumerate(self._ray_sites):
            pnt = d.site_xpos[sid]
            if self._inside_env(pnt):
                self.raw[i] = -1.0  # a sensor buried in the object sees nothing
                continue
            self.raw[i] = mj.mj_ray(m, d, pnt, rot @ self._dirs[i], self._groups, 1, -1, self._geomid)

    def _inside_env(self, p: np.ndarray) -> bool:
        d, m = self.data, self.model
        for g in self._env_boxes:
            local = d.geom_xmat[g].reshape(3, 3).T @ (p - d.geom_xpos[g])
            if np.all(np.abs(local) < m.geom_size[g]):
                return True
        return False

    def sense(self, tick: int):
        """Readings at ``tick``: (x_s [m], v_s [m/s], F_meas [N], ranges [m], frame row or None)."""
        d = self.data
        if self._ds_period > 0 and tick % self._ds_period == 0:
            self._rays()
        self._jac_site(self.model, d, self.jacp, self.jacr, self._tip)
        st = self.w_st[0]
        frame0 = int(st["cam_frame"]) if self.on_capture is not None else 0
        out = self._out
        _sense(self.w_st, self.w_p, self.rng, int(tick), self.raw, self.ranges, self.cam_q, self.frame, d.site_xpos,
               d.site_xmat, d.sensordata, d.qvel, self.jacp, self._idx, self.m_tool, out)
        self.f_meas[:] = out[:3]
        if self.on_capture is not None and int(st["cam_frame"]) != frame0:
            self.on_capture(frame0, tick * self.sc.dt_s, d.qpos.copy())
        return ((float(st["xs_x"]), float(st["xs_y"]), float(st["xs_z"])),
                (float(st["vs_x"]), float(st["vs_y"]), float(st["vs_z"])),
                (float(out[0]), float(out[1]), float(out[2])), self.ranges, (self.frame if out[6] != 0.0 else None))

    @property
    def f_contact(self) -> np.ndarray:
        """The wrist sensor's load-compensated force of the last ``sense`` [N], before the sensor model."""
        return self._out[3:6].copy()

    def actuate(self, force_n) -> None:
        """Apply the station's force [N] on the tool point for one tick (contact, control, one step)."""
        mj, m, d = self._mj, self.model, self.data
        f = self.f_cmd
        f[0], f[1], f[2] = force_n[0], force_n[1], force_n[2]
        mj.mj_fullM(m, d, self.mass)
        mj.mj_jacDot(m, d, self.jdp, self.jdr, d.site_xpos[self._tip], self._tool)
        clipped = _actuate(self.w_st, self.w_p, self.env_k, self.params, f, self.f_meas, d.site_xpos, d.site_xmat,
                           d.xipos, d.xfrc_applied, self.mass, self.jacp, self.jacr, self.jdp, self.jdr, d.qpos, d.qvel,
                           d.qfrc_bias, self.scene.q_start, self.q_lim, self.tau_max, self.scene.r_des, self._idx,
                           self.tau)
        if clipped:
            self.clipped_ticks += 1
        d.ctrl[:] = self.tau
        mj.mj_step2(m, d)
        mj.mj_step1(m, d)
        self.ticks += 1

    def brake(self) -> None:
        """Engage the brakes: from now on gravity compensation and joint damping only, whatever
        force is commanded, until :meth:`reset` (the robot's safe stop)."""
        self.braking = True
        self.params[10] = 1.0

    # ---- information

    @property
    def tool_point(self) -> np.ndarray:
        return self.data.site_xpos[self._tip].copy()

    @property
    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[:7].copy()
