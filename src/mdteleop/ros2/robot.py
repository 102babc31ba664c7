"""``mdteleop top --robot ros2``: the TOP drives a ROS 2 robot over DDS.

Subscribed (settings :mod:`mdteleop.ros2.config`, QoS best effort, keep last 1):
the tool's contact wrench (``WrenchStamped``) and pose (``PoseStamped``), optionally its
twist (``TwistStamped``; otherwise the velocity is the poses' difference over their
stamps), the distance sensors (one ``Range`` per ray, or one ``LaserScan``), the camera's
state frames (``mdteleop_msgs/CameraFrame``) and images (``CompressedImage``).
Published: the reference the TOP tracks (``PoseStamped``, the tool orientation kept as
measured), the TOP's force command of Eq. 2 at the tool point (``WrenchStamped``), both
best effort, keep last 1, every tick; the TOP's state (``mdteleop_msgs/TopState``,
reliable, transient local) on every change and at 10 Hz.

Safety:

* Every subscribed stream has a freshness limit (wrench and pose: the TOP's watchdog,
  20 ms; distance sensors 0.2 s; camera 0.5 s). While one is older, or has never
  published, :meth:`Ros2Robot.stale` names it: the TOP then holds as for a lost operator
  link (safe stop ``stop_s`` later), refuses to arm, and **no command is published**
  (:meth:`Ros2Robot.actuate` withholds it): nothing reaches the robot unless every
  subscribed stream is fresh. The robot's controller holds on its own command timeout
  (``docs/ros2.md``); the state topic says why.
* DDS's receive threads only fill the readers' depth-1 caches (latest wins); the control
  loop takes what is there without waiting, so a slow or silent robot never delays a tick.
* Topics published elsewhere with another type, and QoS mismatches, are reported
  (:meth:`Ros2Robot.problems`), at start as an error and later as warnings.

Timing: the freshness of a sample is its arrival time on this machine (monotonic clock),
not its header stamp, so robot and TOP clocks need not agree; the capture time of a
camera frame is converted from its stamp with the system clock (synchronised clocks,
chrony/PTP, as ROS 2 labs use; exact on one machine).
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.ros2 import msgs as m
from mdteleop.ros2.config import Ros2Config
from mdteleop.ros2.dds import QOS_STATE, Node, Stream
from mdteleop.rt.robots import RobotBackend, Sensing, Vec3
from mdteleop.sim import runner as R
from mdteleop.stations import top as TOPS

_NAN3 = (math.nan, math.nan, math.nan)
HISTORY = 2048  # pose samples kept to place image-derived frames (2 s at 1 kHz)


class Ros2Robot(RobotBackend):
    """A ROS 2 robot as the TOP's :class:`~mdteleop.rt.robots.RobotBackend`; see the module docstring.

    ``sc`` the scenario (the TOP's watchdog and contact threshold), ``cfg`` the ``[ros2]``
    settings (default: :class:`~mdteleop.ros2.config.Ros2Config`), ``clock`` the monotonic
    clock [s] used for freshness. ``reporter`` (set by the runtime's owner) receives
    warnings found while running (a new publisher with another type, a QoS mismatch).
    """

    name = "ros2"

    def __init__(self, sc: Scenario, cfg: Ros2Config | None = None, *, clock: Callable[[], float] = time.monotonic) -> None:
        cfg = cfg if cfg is not None else Ros2Config()
        cfg.check()
        self.cfg = cfg
        self.sc = sc
        self.clock = clock
        self.dt_s = sc.dt_s
        top = R.build_params(sc)["top"][0]
        self.contact_force_n = float(top["contact_force_n"])
        self.reporter = None
        node = self.node = Node(cfg)
        lim = cfg.stale_limit_s(float(top["watchdog_s"]))
        self.s_wrench = node.subscribe(cfg.wrench, m.WrenchStamped, lim)
        self.s_pose = node.subscribe(cfg.pose, m.PoseStamped, lim)
        self.s_twist = node.subscribe(cfg.twist, m.TwistStamped, lim) if cfg.twist else None
        range_cls = m.Range if cfg.distro == "jazzy" else m.RangeHumble
        self.s_scan = node.subscribe(cfg.scan, m.LaserScan, cfg.ranges_stale_s) if cfg.scan else None
        self.s_ranges = [] if cfg.scan else [node.subscribe(n, range_cls, cfg.ranges_stale_s) for n in cfg.ranges]
        self.s_frame = node.subscribe(cfg.camera_frame, m.CameraFrame, cfg.camera_stale_s) if cfg.camera_frame else None
        self.s_image = node.subscribe(cfg.image, m.CompressedImage, cfg.camera_stale_s) if cfg.image else None
        self.w_pose = node.publisher(cfg.target_pose, m.PoseStamped) if cfg.target_pose else None
        self.w_wrench = node.publisher(cfg.target_wrench, m.WrenchStamped) if cfg.target_wrench else None
        self.w_state = node.publisher(cfg.state, m.TopState, QOS_STATE) if cfg.state else None
        self._geom = np.asarray(cfg.sensor_geometry, dtype=np.float64)
        self._ranges = np.full(self._geom.shape[0], np.nan)
        self._x: Vec3 = _NAN3
        self._v: Vec3 = _NAN3
        self._f: Vec3 = _NAN3
        self._q = m.Quaternion()
        self._pose_ns = -1
        self._hist = np.full((HISTORY, 5), np.nan)  # stamp [ns, as float], x, y, z, |F| of each pose sample
        self._hist_n = 0
        self._frame = np.zeros(M.MSG_LEN)
        self._frames = 0
        self._stale: str | None = "no sample yet"
        self._ref: Vec3 = _NAN3
        self._status = TOPS.TOP_STOPPED
        self._session = 0
        self._sent_state: tuple | None = None
        self._next_state_s = -math.inf
        self._next_check_s = 0.0
        self._reported: set[str] = set()
        self.withheld = 0  # ticks whose command was not published because a stream was stale
        self.published = 0  # commands published
        self.scan_mismatch = 0  # LaserScans whose beam count differs from the sensor geometry
        self.camera = Ros2Camera() if self.s_image is not None else None
        self._cmd_pose = m.PoseStamped(m.Header(frame_id=cfg.frame_id))
        self._cmd_wrench = m.WrenchStamped(m.Header(frame_id=cfg.frame_id))

    # ---- RobotBackend

    @property
    def sensor_geometry(self) -> np.ndarray:
        return self._geom

    @property
    def streams(self) -> list[Stream]:
        return self.node.streams

    def sense(self, tick: int) -> Sensing:
        now = self.clock()
        w = self.s_wrench.take(now)
        if w is not None:
            f = w.wrench.force
            self._f = (f.x, f.y, f.z)
        p = self.s_pose.take(now)
        if p is not None:
            self._on_pose(p)
        if self.s_twist is not None:
            tw = self.s_twist.take(now)
            if tw is not None:
                lin = tw.twist.linear
                self._v = (lin.x, lin.y, lin.z)
        rg = self._ranges
        rg[:] = np.nan
        for i, s in enumerate(self.s_ranges):
            r = s.take(now)
            if r is not None and math.isfinite(r.range) and r.min_range <= r.range <= r.max_range:
                rg[i] = r.range
        if self.s_scan is not None:
            sc = self.s_scan.take(now)
            if sc is not None:
                v = np.asarray(sc.ranges, dtype=np.float64)
                if len(v) != len(rg):
                    self.scan_mismatch += 1
                else:
                    ok = np.isfinite(v) & (v >= sc.range_min) & (v <= sc.range_max)
                    rg[ok] = v[ok]
        t_station = tick * self.dt_s
        frame = None
        if self.s_frame is not None:
            cf = self.s_frame.take(now)
            if cf is not None:
                frame = self._frame_row(t_station, m.stamp_ns(cf.header.stamp), (cf.position.x, cf.position.y, cf.position.z),
                                        cf.contact, cf.depth, cf.force, cf.frame)
        if self.s_image is not None:
            im = self.s_image.take(now)
            if im is not None:
                t_ns = m.stamp_ns(im.header.stamp)
                self.camera.put(t_ns, im.format, bytes(im.data))
                if self.s_frame is None:
                    frame = self._image_frame(t_station, t_ns)
        self._stale = self._staleness(now)
        if now >= self._next_check_s:
            self._next_check_s = now + 1.0
            self._warn_problems()
        return Sensing(self._x, self._v, self._f, rg, frame)

    def stale(self) -> str | None:
        return self._stale

    def station_state(self, t_s: float, status: int, reference_m: Vec3, session: int) -> None:
        self._status = int(status)
        self._ref = reference_m
        self._session = int(session)
        self._publish_state(False)

    def actuate(self, force_n: Vec3) -> None:
        """Publish the reference and the force command, unless a stream is stale (then nothing)."""
        if self._stale is not None or not all(map(math.isfinite, self._ref)):
            self.withheld += 1
            return
        st = m.stamp()
        if self.w_pose is not None:
            c = self._cmd_pose
            c.header.stamp = st
            pos = c.pose.position
            pos.x, pos.y, pos.z = self._ref
            c.pose.orientation = self._q
            self.w_pose.write(c)
        if self.w_wrench is not None:
            c = self._cmd_wrench
            c.header.stamp = st
            fo = c.wrench.force
            fo.x, fo.y, fo.z = float(force_n[0]), float(force_n[1]), float(force_n[2])
            self.w_wrench.write(c)
        self.published += 1

    def safe_stop(self) -> None:
        """Tell the robot the TOP stopped (state STOPPED); commands end here, so its controller's
        timeout holds it."""
        self._status = TOPS.TOP_STOPPED
        self._publish_state(True, "TOP shutting down")

    def close(self) -> None:
        self.node.close()
        if self.camera is not None:
            self.camera.close()

    # ---- start-up and checks

    def problems(self) -> list[str]:
        """Wrong types and QoS mismatches on the robot's topics (one line each)."""
        return self.node.problems()

    def wait_ready(self, timeout_s: float | None = None) -> tuple[list[str], list[str]]:
        """Wait up to ``timeout_s`` (default ``wait_s``) for a sample on every subscribed stream.

        Returns (problems, silent topics). Returns early when a wrong type or QoS mismatch shows up
        for a stream still silent (discovery is done by then: it is why the stream is silent)."""
        timeout_s = self.cfg.wait_s if timeout_s is None else timeout_s
        end = time.monotonic() + timeout_s
        while True:
            left = self.node.wait_matched(0.1)
            probs = self.problems()
            if not left:
                return probs, []
            silent = {s.ros_name for s in left}
            if any(any(n in p for n in silent) for p in probs) or time.monotonic() >= end:
                return probs, sorted(silent)

    def status_line(self) -> str:
        """Counts for the exit summary."""
        rx = ", ".join(f"{s.ros_name} {s.count}" for s in self.streams)
        return f"ros2: received {rx}; commands published {self.published}, withheld {self.withheld} (stale streams)"

    # ---- internals

    def _on_pose(self, p) -> None:
        pos = p.pose.position
        x = (pos.x, pos.y, pos.z)
        t_ns = m.stamp_ns(p.header.stamp)
        if self.s_twist is None:
            if self._pose_ns >= 0 and t_ns > self._pose_ns:
                dt = (t_ns - self._pose_ns) * 1e-9
                x0 = self._x
                self._v = ((x[0] - x0[0]) / dt, (x[1] - x0[1]) / dt, (x[2] - x0[2]) / dt)
            elif self._pose_ns < 0:
                self._v = (0.0, 0.0, 0.0)
        self._x = x
        self._q = p.pose.orientation
        self._pose_ns = t_ns
        fn = math.sqrt(sum(c * c for c in self._f)) if all(map(math.isfinite, self._f)) else math.nan
        self._hist[self._hist_n % HISTORY] = (float(t_ns), x[0], x[1], x[2], fn)
        self._hist_n += 1

    def _frame_row(self, t_station: float, stamp_ns: int, x: Vec3, contact: bool, depth: float, force: float,
                   index: int) -> np.ndarray:
        r = self._frame
        r[:] = 0.0
        r[M.F_TYPE] = M.MSG_VIDEO
        r[M.V_T_CAPTURE] = t_station - max(0.0, (time.time_ns() - stamp_ns) * 1e-9)
        r[M.V_X:M.V_X + 3] = x
        r[M.V_CONTACT] = 1.0 if contact else 0.0
        r[M.V_DEPTH] = depth
        r[M.V_FORCE] = force
        r[M.V_FRAME] = index
        self._frames += 1
        return r

    def _image_frame(self, t_station: float, stamp_ns: int) -> np.ndarray | None:
        """A state frame for an image without one: the pose sampled at or before the image's
        stamp, contact when the force then exceeded the TOP's contact threshold."""
        n = min(self._hist_n, HISTORY)
        if n == 0:
            return None
        h = self._hist[:n]
        ok = h[:, 0] <= float(stamp_ns)
        i = int(np.argmax(np.where(ok, h[:, 0], -np.inf))) if ok.any() else int(np.argmin(h[:, 0]))
        fn = h[i, 4]
        return self._frame_row(t_station, stamp_ns, (h[i, 1], h[i, 2], h[i, 3]), bool(fn > self.contact_force_n), 0.0,
                               0.0 if not math.isfinite(fn) else fn, self._frames)

    def _staleness(self, now: float) -> str | None:
        for s in self.node.streams:
            age = s.age_s(now)
            if age > s.limit_s:
                if s.last_rx_s < 0:
                    return f"robot topic {s.ros_name} silent (no sample yet)"
                return f"robot topic {s.ros_name}: no sample for {age * 1e3:.0f} ms (limit {s.limit_s * 1e3:g} ms)"
        return None

    def _publish_state(self, force: bool, reason: str | None = None) -> None:
        if self.w_state is None:
            return
        now = self.clock()
        st = self._status
        if reason is None:
            reason = self._stale or ("" if st == TOPS.TOP_RUNNING else "holding: operator commands late or missing"
                                     if st == TOPS.TOP_HOLD else "safe stop: motion needs the operator's re-arm")
        key = (st, self._session, reason)
        if not force and key == self._sent_state and now < self._next_state_s:
            return
        self._sent_state = key
        self._next_state_s = now + 0.1
        self.w_state.write(m.TopState(m.Header(m.stamp(), self.cfg.frame_id), st, st != TOPS.TOP_STOPPED,
                                      self._session & 0xFFFFFFFF, reason))

    def _warn_problems(self) -> None:
        if self.reporter is None:
            return
        for p in self.problems():
            if p not in self._reported:
                self._reported.add(p)
                self.reporter.event("warning", f"warning: ros2: {p}")


class Ros2Camera:
    """The robot's ``CompressedImage`` stream as a camera feed of the TOP (``rt.camera_feed``):
    :meth:`put` (from :meth:`Ros2Robot.sense`) keeps the newest JPEG image, :meth:`poll`
    (from the TOP's ``VideoSender``, the same tick) hands it over as an image frame payload
    (``camera_feed.encode_image_frame``: frame number, capture stamp, size), older ones are
    dropped (latest wins). Images in other formats are counted and not forwarded. ``view``
    (a live view, optional) gets each image as well."""

    def __init__(self) -> None:
        self._new: tuple[int, bytes] | None = None
        self.frames_in = 0
        self.frames_dropped = 0
        self.not_jpeg = 0
        self.view = None

    def put(self, t_capture_ns: int, fmt: str, data: bytes) -> None:
        from mdteleop.rt.camera_feed import encode_image_frame

        if "jpeg" not in fmt.lower() and "jpg" not in fmt.lower() or data[:2] != b"\xff\xd8":
            self.not_jpeg += 1
            return
        if self._new is not None:
            self.frames_dropped += 1
        w, h = jpeg_size(data)
        self._new = (self.frames_in, encode_image_frame(self.frames_in, t_capture_ns, w, h, data))
        self.frames_in += 1
        if self.view is not None:
            self.view.write_image("/camera/image", data)

    def poll(self) -> tuple[int, bytes] | None:
        new, self._new = self._new, None
        return new

    def stats(self) -> dict[str, int]:
        return {"not_jpeg": self.not_jpeg}

    def close(self) -> None:
        self._new = None


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) [px] from a JPEG's start-of-frame marker; (0, 0) when none is found."""
    i, n = 2, len(data)
    while i + 9 < n:
        if data[i] != 0xFF:
            return 0, 0
        marker = data[i + 1]
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h = int.from_bytes(data[i + 5:i + 7], "big")
            w = int.from_bytes(data[i + 7:i + 9], "big")
            return w, h
        i += 2 + seg
    return 0, 0
