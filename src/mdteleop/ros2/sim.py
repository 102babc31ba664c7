"""``mdteleop ros2-sim``: the simulated world as a ROS 2 robot, for tests and demos without ROS.

It runs the scenario's simulated slave, object, sensors and camera (``sim.sides.RemoteWorld``,
the code of ``mdteleop simulate`` and of ``top --robot sim``; or, with ``world="mujoco"``,
the arm, wrist sensor and liver in MuJoCo, ``mujoco.world.MujocoWorld``, the world of
``top --robot mujoco``, whose tool orientation the pose then carries) in its own real-time loop and
speaks the topics of :mod:`mdteleop.ros2.config`: it publishes the contact wrench, the tool
pose and twist, one ``Range`` per distance sensor (or a ``LaserScan``), the camera's state
frames and JPEG images (at most 30 per second), and obeys the TOP's commands the way the
documented robot controller does (``docs/ros2.md``):

* a fresh force command (younger than ``command_timeout_s``, 10 ms) is applied at the tool,
  like a torque-controlled arm applying ``J^T F``;
* without one it holds where the tool was when the commands stopped (a spring-damper with
  the TOP's gains), like an arm's controller on its command timeout.

Each new operator session the TOP reports (``TopState.session``) restarts the world from
the scenario's start (``--keep-world`` to not), as ``top --robot sim`` does. ``--silence``
stops publishing a stream for a while, to exercise the TOP's freshness checks.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.ros2 import msgs as m
from mdteleop.ros2.config import Ros2Config
from mdteleop.ros2.dds import QOS_STATE, Node
from mdteleop.ros2.render import frame_image
from mdteleop.rt.common import Reporter
from mdteleop.sim import runner as R
from mdteleop.sim.sides import RemoteWorld

STREAMS = ("wrench", "pose", "twist", "ranges", "camera_frame", "image")
WORLDS = ("builtin", "mujoco")
MAX_IMAGE_HZ = 30.0


@dataclass(frozen=True)
class Silence:
    """Do not publish ``stream`` from ``start_s`` to ``start_s + duration_s`` [s] after the TOP
    first reported running in the session (``duration_s`` inf: for good)."""

    stream: str
    start_s: float
    duration_s: float

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


def parse_silence(text: str) -> Silence:
    """``STREAM:START[:DURATION]`` (e.g. ``wrench:1s:0.5s``) -> :class:`Silence`; ``ValueError`` naming the bad part."""
    from mdteleop.units import parse_quantity

    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[0] not in STREAMS:
        raise ValueError(f"--silence {text!r}: expected STREAM:START[:DURATION] with STREAM one of {', '.join(STREAMS)}")
    start = parse_quantity(parts[1], "time", "--silence start")
    dur = parse_quantity(parts[2], "time", "--silence duration") if len(parts) == 3 else math.inf
    if not (start >= 0 and dur > 0):
        raise ValueError(f"--silence {text!r}: START must be >= 0 and DURATION > 0")
    return Silence(parts[0], start, dur)


class Ros2Sim:
    """The fake robot's state and tick (``tick(t_s, k)`` for :class:`~mdteleop.rt.loop.RtLoop`)."""

    def __init__(self, sc: Scenario, cfg: Ros2Config | None = None, *, reporter: Reporter | None = None,
                 silences: tuple[Silence, ...] = (), images: bool = True, keep_world: bool = False,
                 world: str = "builtin") -> None:
        if world not in WORLDS:
            raise ValueError(f"--world {world!r} is not one of {', '.join(WORLDS)}")
        cfg = cfg if cfg is not None else Ros2Config()
        cfg.check()
        self.sc, self.cfg = sc, cfg
        self.reporter = reporter if reporter is not None else Reporter("ros2-sim")
        self.silences = tuple(silences)
        self.keep_world = keep_world
        pr = R.build_params(sc)
        self.kp = float(pr["top"][0]["kp_n_per_m"])
        self.kd = float(pr["top"][0]["kd_n_s_per_m"])
        self.f_max_n = float(pr["top"][0]["f_max_n"])
        self.world_name = world
        self._scene = None
        if world == "mujoco":
            from mdteleop.mujoco import require

            require()
            from mdteleop.mujoco.world import MujocoWorld

            scratch = MujocoWorld(sc, np.random.default_rng(0))  # compile the world's code before the loop
            scratch.sense(0)
            scratch.actuate((0.0, 0.0, 0.0))
            self._scene = scratch.scene
        self.world = self._new_world()
        wp = self.world.w_p[0]
        self.surface_z_m = float(wp["env_d_m"]) if float(wp["env_nz"]) > 0.99 else 0.0
        self.ds_period = int(wp["ds_period_ticks"])
        self.ds_min, self.ds_max = float(wp["ds_min_m"]), float(wp["ds_max_m"])
        node = self.node = Node(cfg)
        fid = cfg.frame_id
        self.p_wrench = node.publisher(cfg.wrench, m.WrenchStamped)
        self.p_pose = node.publisher(cfg.pose, m.PoseStamped)
        self.p_twist = node.publisher(cfg.twist, m.TwistStamped) if cfg.twist else None
        rcls = m.Range if cfg.distro == "jazzy" else m.RangeHumble
        self.p_scan = node.publisher(cfg.scan, m.LaserScan) if cfg.scan else None
        self.p_ranges = [] if cfg.scan else [node.publisher(n, rcls) for n in cfg.ranges]
        self.p_frame = node.publisher(cfg.camera_frame, m.CameraFrame) if cfg.camera_frame else None
        self.p_image = node.publisher(cfg.image, m.CompressedImage) if cfg.image and images else None
        self.r_wrench = node.reader(cfg.target_wrench, m.WrenchStamped) if cfg.target_wrench else None
        self.r_state = node.reader(cfg.state, m.TopState, QOS_STATE) if cfg.state else None
        self._m_wrench = m.WrenchStamped(m.Header(frame_id=fid))
        self._m_pose = m.PoseStamped(m.Header(frame_id=fid))
        self._m_twist = m.TwistStamped(m.Header(frame_id=fid))
        self._m_ranges = [rcls(m.Header(frame_id=f"{fid}"), m.RANGE_INFRARED, 0.05, self.ds_min, self.ds_max)
                          for _ in self.p_ranges]
        self._cmd = (0.0, 0.0, 0.0)
        self._cmd_rx_s = -math.inf
        self._hold: tuple[float, float, float] | None = None
        self._session: int | None = None
        self._status = m.STATUS_STOPPED
        self._t_running_s: float | None = None
        self._k0 = 0
        self._image_every = max(1, int(math.ceil(float(sc.world.fps) / MAX_IMAGE_HZ))) if sc.world.fps > 0 else 1
        self._next_image_s = 0.0
        self.counters = {"ticks": 0, "commands": 0, "hold_ticks": 0, "resets": 0, "images": 0, "silenced": 0}

    def _new_world(self):
        if self.world_name == "mujoco":
            from mdteleop.mujoco.world import MujocoWorld

            return MujocoWorld(self.sc, scene=self._scene)
        return RemoteWorld(self.sc)

    def _silent(self, stream: str, t_s: float) -> bool:
        if self._t_running_s is None:
            return False
        for s in self.silences:
            if s.stream == stream and s.active(t_s - self._t_running_s):
                self.counters["silenced"] += 1
                return True
        return False

    def _read_commands(self, t_s: float, k: int) -> None:
        now = time.monotonic()
        if self.r_wrench is not None:
            got = self.r_wrench.take(1)
            if got:
                f = got[-1].wrench.force
                self._cmd = (f.x, f.y, f.z)
                self._cmd_rx_s = now
                self.counters["commands"] += 1
        if self.r_state is not None:
            for s in self.r_state.take(4):
                if self._session is not None and s.session != self._session and not self.keep_world:
                    self.world = self._new_world()
                    self._k0 = k
                    self._t_running_s = None
                    self.counters["resets"] += 1
                    self.reporter.event("reset", f"new operator session {s.session}: world restarted from the scenario's start")
                if s.status != self._status:
                    self.reporter.event("top_state", f"TOP {('running', 'hold', 'stopped')[min(s.status, 2)]}"
                                        + (f": {s.reason}" if s.reason else ""))
                self._session, self._status = s.session, s.status
                if s.status == m.STATUS_RUNNING and self._t_running_s is None:
                    self._t_running_s = t_s

    def _force(self, now: float) -> tuple[float, float, float]:
        st = self.world.w_st[0]
        if now - self._cmd_rx_s <= self.cfg.command_timeout_s:
            self._hold = None
            return self._cmd
        # command timeout: hold where the tool is now (spring-damper, the TOP's gains)
        self.counters["hold_ticks"] += 1
        if self._hold is None:
            self._hold = (float(st["xs_x"]), float(st["xs_y"]), float(st["xs_z"]))
        h = self._hold
        f = [self.kp * (h[0] - st["xs_x"]) - self.kd * st["vs_x"], self.kp * (h[1] - st["xs_y"]) - self.kd * st["vs_y"],
             self.kp * (h[2] - st["xs_z"]) - self.kd * st["vs_z"]]
        n = math.sqrt(sum(c * c for c in f))
        if n > self.f_max_n:
            f = [c * self.f_max_n / n for c in f]
        return float(f[0]), float(f[1]), float(f[2])

    def tick(self, t_s: float, k: int) -> bool:
        c = self.counters
        c["ticks"] += 1
        self._read_commands(t_s, k)
        xs, vs, fm, ranges, frame = self.world.sense(k - self._k0)
        stamp = m.stamp()
        if not self._silent("wrench", t_s):
            w = self._m_wrench
            w.header.stamp = stamp
            wf = w.wrench.force
            wf.x, wf.y, wf.z = fm
            self.p_wrench.write(w)
        if not self._silent("pose", t_s):
            p = self._m_pose
            p.header.stamp = stamp
            pp = p.pose.position
            pp.x, pp.y, pp.z = xs
            if self._scene is not None:
                q = p.pose.orientation
                q.x, q.y, q.z, q.w = quaternion(self.world.tool_rotation)
            self.p_pose.write(p)
        if self.p_twist is not None and not self._silent("twist", t_s):
            tw = self._m_twist
            tw.header.stamp = stamp
            tl = tw.twist.linear
            tl.x, tl.y, tl.z = vs
            self.p_twist.write(tw)
        if self.ds_period > 0 and (k - self._k0) % self.ds_period == 0 and not self._silent("ranges", t_s):
            self._publish_ranges(stamp, ranges)
        if frame is not None and not self._silent("camera_frame", t_s):
            self._publish_frame(frame, t_s)
        self.world.actuate(self._force(time.monotonic()))
        return True

    def _publish_ranges(self, stamp: m.Time, ranges: np.ndarray) -> None:
        # REP 117: +inf when nothing is within range
        vals = [float(r) if math.isfinite(r) else math.inf for r in ranges]
        if self.p_scan is not None:
            self.p_scan.write(m.LaserScan(m.Header(stamp, self.cfg.frame_id), 0.0, 0.0, 0.0, 0.0, 0.0, self.ds_min,
                                          self.ds_max, vals, []))
            return
        for pub, msg, v in zip(self.p_ranges, self._m_ranges, vals):
            msg.header.stamp = stamp
            msg.range = v
            pub.write(msg)

    def _publish_frame(self, frame: np.ndarray, t_s: float) -> None:
        lag_s = t_s - float(frame[M.V_T_CAPTURE]) - self._k0 * self.sc.dt_s  # capture was this long ago
        cap = m.stamp(time.time_ns() - int(max(0.0, lag_s) * 1e9))
        x = (float(frame[M.V_X]), float(frame[M.V_X + 1]), float(frame[M.V_X + 2]))
        contact = frame[M.V_CONTACT] != 0.0
        if self.p_frame is not None:
            self.p_frame.write(m.CameraFrame(m.Header(cap, self.cfg.frame_id), int(frame[M.V_FRAME]) & 0xFFFFFFFF,
                                             m.Point(*x), bool(contact), float(frame[M.V_DEPTH]), float(frame[M.V_FORCE])))
        if (self.p_image is not None and int(frame[M.V_FRAME]) % self._image_every == 0 and t_s >= self._next_image_s
                and not self._silent("image", t_s)):
            self._next_image_s = t_s + 1.0 / MAX_IMAGE_HZ - 1e-6
            data = frame_image(x, bool(contact), float(frame[M.V_DEPTH]), self.surface_z_m, int(frame[M.V_FRAME]))
            self.p_image.write(m.CompressedImage(m.Header(cap, self.cfg.frame_id), "jpeg", data))
            self.counters["images"] += 1

    def describe(self) -> str:
        cfg = self.cfg
        pubs = [cfg.wrench, cfg.pose, cfg.twist, cfg.scan or f"{len(cfg.ranges)} ranges", cfg.camera_frame,
                cfg.image if self.p_image is not None else ""]
        return (f"publishing the simulated world ({self.world_name}) on DDS domain {cfg.domain_id} ({', '.join(p for p in pubs if p)}); "
                f"obeying {cfg.target_wrench} (hold after {cfg.command_timeout_s * 1e3:g} ms without a command)")

    def close(self) -> None:
        self.node.close()


def quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) unit quaternion of the rotation matrix ``r`` (3, 3) (Shepperd's method)."""
    r = np.asarray(r, dtype=np.float64)
    t = r[0, 0] + r[1, 1] + r[2, 2]
    if t > 0.0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + r[i, i] - r[j, j] - r[k, k]))
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        q = (v[0], v[1], v[2], (r[k, j] - r[j, k]) / s)
    n = math.sqrt(sum(c * c for c in q))
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n
