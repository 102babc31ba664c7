"""The ROS 2 back-end over DDS on loopback, in one process: freshness of every subscribed stream,
nothing published while one is stale, wrong types and QoS mismatches reported."""

from __future__ import annotations

import math
import time

import pytest

pytest.importorskip("cyclonedds", reason="the 'ros2' extra is not installed")

from mdteleop.config import Scenario  # noqa: E402
from mdteleop.ros2 import msgs as m  # noqa: E402
from mdteleop.ros2.config import Ros2Config, load_ros2_config  # noqa: E402
from mdteleop.ros2.dds import QOS_LATEST, Node  # noqa: E402
from mdteleop.ros2.robot import Ros2Robot  # noqa: E402

pytestmark = [pytest.mark.wallclock, pytest.mark.flaky(reruns=1, reruns_delay=1)]

GEOM = [[0.0, 0.0, 0.02, 0.0, 0.0, -1.0]]


def _cfg(domain_id: int, **kw) -> Ros2Config:
    base = dict(domain_id=domain_id, ranges=["/robot/range_0"], sensor_geometry=GEOM, camera_frame="", image="")
    base.update(kw)
    return Ros2Config(**base)


class FakeArm:
    """A scripted robot: publishes wrench, pose and one range; reads the TOP's force command."""

    def __init__(self, cfg: Ros2Config) -> None:
        self.node = Node(cfg)
        self.w = self.node.publisher(cfg.wrench, m.WrenchStamped)
        self.p = self.node.publisher(cfg.pose, m.PoseStamped)
        self.r = self.node.publisher(cfg.ranges[0], m.Range)
        self.cmd = self.node.reader(cfg.target_wrench, m.WrenchStamped)

    def publish(self, k: int, *, wrench: bool = True) -> None:
        h = m.Header(m.stamp(), "world")
        if wrench:
            self.w.write(m.WrenchStamped(h, m.Wrench(m.Vector3(0.0, 0.0, 0.5 + k * 1e-3))))
        self.p.write(m.PoseStamped(h, m.Pose(m.Point(0.01, 0.0, 0.1 - k * 1e-4))))
        self.r.write(m.Range(h, 1, 0.05, 0.04, 0.3, 0.08, 0.0))


def _until(cond, timeout_s: float, step=None) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if step is not None:
            step()
        if cond():
            return True
        time.sleep(0.001)
    return cond()


def test_silent_robot_is_stale_and_gets_no_command(domain_id):
    rb = Ros2Robot(Scenario(), _cfg(domain_id))
    try:
        problems, silent = rb.wait_ready(0.3)
        assert problems == [] and set(silent) == {"/robot/wrench", "/robot/pose", "/robot/range_0"}
        s = rb.sense(0)
        assert rb.stale() == "robot topic /robot/wrench silent (no sample yet)"
        assert all(math.isnan(v) for v in s.x_m)
        rb.station_state(0.0, 2, (0.0, 0.0, 0.1), 1)
        rb.actuate((0.0, 0.0, 1.0))
        assert rb.published == 0 and rb.withheld == 1
    finally:
        rb.close()


def test_fresh_streams_pass_commands_and_a_stale_wrench_stops_them(domain_id):
    cfg = _cfg(domain_id)
    arm = FakeArm(cfg)
    rb = Ros2Robot(Scenario(), cfg)
    try:
        k = [0]

        def step():
            k[0] += 1
            arm.publish(k[0])
            rb.sense(k[0])

        assert _until(lambda: rb.stale() is None, 15.0, step), rb.stale()
        n0 = rb.s_pose.count
        assert _until(lambda: rb.s_pose.count >= n0 + 3, 5.0, lambda: (step(), time.sleep(0.002)))
        s = rb.sense(k[0])
        assert s.f_meas_n[2] == pytest.approx(0.5 + k[0] * 1e-3, abs=3e-3)
        assert 0.0 < s.x_m[2] < 0.1 and s.x_m[0] == 0.01
        assert s.v_m_per_s[2] < 0.0  # from the poses' stamps: the fake arm moves down
        rb.station_state(0.0, 0, s.x_m, 1)
        got = []
        assert _until(lambda: got.extend(arm.cmd.take(8)) or got, 10.0, lambda: (arm.publish(k[0]), rb.sense(k[0]),
                                                                                rb.actuate((0.0, 0.0, -3.25))))
        assert got[-1].wrench.force.z == -3.25 and got[-1].header.frame_id == "world"
        # the wrench stream stops: stale within its limit (the TOP's watchdog, 20 ms) plus a tick
        t_stop = time.monotonic()
        assert _until(lambda: rb.stale() is not None, 1.0, lambda: (arm.publish(k[0], wrench=False), rb.sense(k[0])))
        assert time.monotonic() - t_stop < 0.020 + 0.2  # 0.2 s: scheduling on a loaded machine
        assert rb.stale().startswith("robot topic /robot/wrench: no sample for ") and "(limit 20 ms)" in rb.stale()
        arm.cmd.take(64)
        before = rb.published
        for _ in range(20):
            rb.actuate((0.0, 0.0, -3.25))
        time.sleep(0.05)
        assert rb.published == before and arm.cmd.take(64) == []  # nothing reaches the robot
    finally:
        rb.close()
        arm.node.close()


def test_wrong_type_on_a_robot_topic_is_named(domain_id):
    cfg = _cfg(domain_id)
    other = Node(cfg)
    w = other.publisher(cfg.wrench, m.PoseStamped)  # a pose published on the wrench topic
    rb = Ros2Robot(Scenario(), cfg)
    try:
        w.write(m.PoseStamped())
        problems, silent = rb.wait_ready(10.0)
        assert "/robot/wrench" in silent
        assert any("topic /robot/wrench is published elsewhere with type geometry_msgs/msg/PoseStamped, mdteleop uses "
                   "geometry_msgs/msg/WrenchStamped" in p for p in problems), problems
    finally:
        rb.close()
        other.close()


def test_qos_mismatch_is_reported(domain_id):
    from mdteleop.ros2.dds import QOS_STATE

    cfg = _cfg(domain_id)
    rb = Ros2Robot(Scenario(), cfg)
    ctl = Node(cfg)
    try:
        ctl.reader(cfg.target_wrench, m.WrenchStamped, QOS_STATE)  # a controller asking for reliable delivery
        assert _until(lambda: any("reliability" in p for p in rb.problems()), 10.0), rb.problems()
        p = next(p for p in rb.problems() if "reliability" in p)
        assert p.startswith("topic /mdteleop/target_wrench: a subscriber requests QoS that mdteleop does not offer")
        ctl.reader(cfg.target_pose, m.PoseStamped, QOS_LATEST)  # a best-effort one matches: nothing to report
        time.sleep(0.2)
        assert not any("target_pose" in p for p in rb.problems())
    finally:
        rb.close()
        ctl.close()


def test_config_table_and_bad_settings(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('seed = 1\n[ros2]\nwrench = "/ft/wrench"\nstale_s = "15 ms"\ndistro = "humble"\n')
    c = load_ros2_config(f)
    assert c.wrench == "/ft/wrench" and c.stale_s == pytest.approx(0.015) and c.distro == "humble"
    assert c.stale_limit_s(0.02) == pytest.approx(0.015) and Ros2Config().stale_limit_s(0.02) == 0.02
    for text, msg in (('wrench = "/9bad"', "is not a ROS 2 topic name"), ('ranges = ["/a"]', "1 topics for 4"),
                      ('pose = "/robot/wrench"', "used twice"), ('stale_s = "-1 ms"', "stale_s"),
                      ('distro = "foxy"', "distro"), ('sensor_geometry = [[0, 0, 0, 1, 1, 0]]', "unit vector")):
        f.write_text(f"[ros2]\n{text}\n")
        with pytest.raises(ValueError, match="^\\[ros2\\] .*" + msg.replace("[", "\\[")):
            load_ros2_config(f)


def test_missing_extra_is_one_line():
    from mdteleop.ros2 import require
    from mdteleop.rt.devices import BackendUnavailable

    with pytest.raises(BackendUnavailable, match=r"^the ROS 2 back-end needs the Python package 'no_such_dds' "
                       r"\(pip install 'mdteleop\[ros2\]'\)"):
        require("no_such_dds")


def test_example_file_loads_as_scenario_and_ros2_settings():
    from pathlib import Path

    from mdteleop.cli.main import scenario_from_flags

    f = Path(__file__).parents[2] / "examples" / "ros2_robot.toml"
    sc = scenario_from_flags(f)
    assert sc.seed == 1 and sc.world.fps == 30
    c = load_ros2_config(f)
    assert c.stale_s == pytest.approx(0.02) and len(c.ranges) == 4 and c.twist == ""


def test_tool_orientation_quaternion_matches_scipy():
    import numpy as np
    from scipy.spatial.transform import Rotation

    from mdteleop.ros2.sim import quaternion

    rots = Rotation.random(500, random_state=3)
    for r in list(rots) + [Rotation.from_euler("x", 180, degrees=True), Rotation.identity()]:
        q, ref = np.array(quaternion(r.as_matrix())), r.as_quat()
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-9


def test_camera_feed_keeps_the_newest_jpeg_as_an_image_frame():
    from mdteleop.ros2.render import frame_image
    from mdteleop.ros2.robot import Ros2Camera, jpeg_size
    from mdteleop.rt.camera_feed import decode_image_header

    cam = Ros2Camera()
    assert cam.poll() is None
    a, b = frame_image((0.0, 0.0, 0.05), False, 0.0, 0.0, 1), frame_image((0.0, 0.0, 0.0), True, 0.002, 0.0, 2)
    assert jpeg_size(a) == (160, 120)
    cam.put(1_700_000_000_000_000_000, "jpeg", a)
    cam.put(1_700_000_000_033_000_000, "rgb8; jpeg compressed bgr8", b)
    cam.put(1_700_000_000_066_000_000, "png", b"\x89PNG....")
    no, payload = cam.poll()
    h = decode_image_header(payload)
    assert (no, h["frame"], h["width"], h["height"]) == (1, 1, 160, 120) and payload[h["offset"]:] == b
    assert h["t_capture_wall"] == pytest.approx(1_700_000_000.033)
    assert cam.poll() is None and (cam.frames_in, cam.frames_dropped, cam.stats()["not_jpeg"]) == (2, 1, 1)
