"""Byte-level wire compatibility: every DDS message type mdteleop uses serializes to exactly the
CDR bytes ``rosbags`` produces for the ROS 2 type of that name, and each side decodes the
other's bytes to the same values (with the .msg definitions of mdteleop_msgs for its own)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

pytest.importorskip("cyclonedds", reason="the 'ros2' extra is not installed")
pytest.importorskip("rosbags", reason="the 'ros2' extra is not installed")

from mdteleop.ros2 import msgs as m  # noqa: E402
from mdteleop.ros2.export import _typestore  # noqa: E402

H = m.Header(m.Time(1_700_000_123, 456_789_012), "world")

SAMPLES = [
    ("geometry_msgs/msg/PoseStamped", m.PoseStamped(H, m.Pose(m.Point(0.1, -0.25, 1e-9), m.Quaternion(0.0, 0.6, 0.0, 0.8)))),
    ("geometry_msgs/msg/WrenchStamped", m.WrenchStamped(H, m.Wrench(m.Vector3(1.5, -2.0, 39.99), m.Vector3(0.0, -0.0, 3e-300)))),
    ("geometry_msgs/msg/TwistStamped", m.TwistStamped(H, m.Twist(m.Vector3(0.2, 0.0, -0.35), m.Vector3(0.1, 0.2, 0.3)))),
    ("sensor_msgs/msg/Range", m.Range(H, m.RANGE_INFRARED, 0.05, 0.04, 0.3, 0.125, 1e-4)),
    ("sensor_msgs/msg/Range", m.Range(m.Header(m.Time(3, 4), "ray_2"), m.RANGE_ULTRASOUND, 0.5, 0.04, 0.3, math.inf, 0.0)),
    ("sensor_msgs/msg/LaserScan", m.LaserScan(H, -0.5, 0.5, 0.25, 1e-4, 0.01, 0.04, 0.3, [0.1, 0.2, math.inf, 0.125, 0.3],
                                              [1.0, 2.0])),
    ("sensor_msgs/msg/CompressedImage", m.CompressedImage(m.Header(m.Time(5, 6), "camera"), "jpeg", list(b"\xff\xd8abc\x00\xff\xd9"))),
    ("mdteleop_msgs/msg/TopState", m.TopState(H, m.STATUS_HOLD, True, 7, "robot topic /robot/wrench: no sample for 25 ms")),
    ("mdteleop_msgs/msg/CameraFrame", m.CameraFrame(H, 4242, m.Point(0.01, 0.02, 0.0031), True, 0.0012, 3.25)),
]
HUMBLE = [("sensor_msgs/msg/Range", m.RangeHumble(H, m.RANGE_INFRARED, 0.05, 0.04, 0.3, 0.2))]


def _same(a, b, path="") -> None:
    """a (cyclonedds dataclass) equals b (rosbags dataclass) field by field (float32 as stored)."""
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            _same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(b, np.ndarray) or isinstance(a, (list, bytes)):
        aa, bb = np.asarray(list(a), dtype=np.float64), np.asarray(b, dtype=np.float64)
        assert aa.shape == bb.shape and np.array_equal(aa, bb), path
    elif isinstance(a, float):
        assert (a == b and math.copysign(1, a) == math.copysign(1, b)) or (math.isnan(a) and math.isnan(b)), (path, a, b)
    else:
        assert a == b, (path, a, b)


def _rosbags_msg(ts, typename: str, a):
    """The rosbags object with the values of the cyclonedds object ``a``."""
    cls = ts.types[typename]
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name == "__msgtype__" or f.name.isupper():
            continue
        v = getattr(a, f.name)
        if dataclasses.is_dataclass(v):
            kw[f.name] = _rosbags_msg(ts, _ros_of(v), v)
        elif isinstance(v, list):
            kw[f.name] = np.array(v, dtype=np.uint8 if typename.endswith("CompressedImage") else np.float32)
        else:
            kw[f.name] = v
    return cls(**kw)


def _ros_of(obj) -> str:
    pkg, kind, _, name = type(obj).__idl_typename__.split("::")
    return f"{pkg}/{kind}/{name[:-1]}"


@pytest.mark.parametrize("distro,samples", [("jazzy", SAMPLES), ("humble", HUMBLE)])
def test_bytes_and_values_match_rosbags_both_ways(distro, samples):
    ts = _typestore(distro)
    for typename, a in samples:
        ours = a.serialize()
        theirs = bytes(ts.serialize_cdr(_rosbags_msg(ts, typename, a), typename))
        assert ours == theirs, typename  # byte-level: same encapsulation, alignment, padding, strings, sequences
        mine = type(a).deserialize(ours)  # what a subscriber of ours gets (float32 fields rounded)
        _same(mine, ts.deserialize_cdr(ours, typename), typename)  # ours decoded by rosbags
        assert mine.header == a.header
        _same(type(a).deserialize(theirs), ts.deserialize_cdr(theirs, typename), typename)  # theirs decoded by us


def test_humble_and_jazzy_range_differ_on_the_wire():
    """Range gained 'variance' in Jazzy: the two layouts are different bytes (the distro setting matters)."""
    j = m.Range(H, 1, 0.05, 0.04, 0.3, 0.2, 0.0).serialize()
    h = m.RangeHumble(H, 1, 0.05, 0.04, 0.3, 0.2).serialize()
    assert len(j) == len(h) + 4 and j[: len(h)] == h


def test_dds_type_names_follow_ros2():
    for cls, ros in m.ROS_TYPE.items():
        assert cls.__idl_typename__ == m.dds_type_name(ros)
    assert m.dds_type_name("geometry_msgs/msg/WrenchStamped") == "geometry_msgs::msg::dds_::WrenchStamped_"


def test_custom_messages_parse_with_their_definitions():
    from rosbags.typesys import get_types_from_msg

    defs = m.msg_definitions()
    assert set(defs) == {f"mdteleop_msgs/msg/{n}" for n in m.CUSTOM}
    types = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    fields = [f[0] for f in types["mdteleop_msgs/msg/TopState"][1]]
    assert fields == ["header", "status", "armed", "session", "reason"]
    assert [c[0] for c in types["mdteleop_msgs/msg/TopState"][0]] == ["RUNNING", "HOLD", "STOPPED"]
