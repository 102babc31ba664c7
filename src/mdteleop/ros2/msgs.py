"""ROS 2 message types as DDS types (Cyclone DDS IDL dataclasses) with ROS 2 naming.

A ROS 2 message ``pkg/msg/Type`` travels over DDS as the type ``pkg::msg::dds_::Type_`` on
the topic ``rt/<ros topic>`` in plain CDR (XCDR1, little endian, 4-byte encapsulation
header), which is what these final structs serialize to: a ROS 2 node with
``rmw_cyclonedds`` (or another DDS) and ``rosbags``' CDR codec read and write the same
bytes (tests/ros2/test_wire.py checks each type both ways).

Standard types used: ``builtin_interfaces/Time``, ``std_msgs/Header``,
``geometry_msgs/{Vector3, Point, Quaternion, Pose, PoseStamped, Wrench, WrenchStamped, Twist,
TwistStamped}``, ``sensor_msgs/{Range, LaserScan, CompressedImage}``. ``sensor_msgs/Range``
gained a ``variance`` field in Jazzy: :class:`Range` is the Jazzy-and-later layout,
:class:`RangeHumble` the older one (the back-end's ``distro`` setting picks one).

mdteleop's own messages (package ``mdteleop_msgs``, definitions in ``ros2/msg/*.msg``):
:class:`TopState` and :class:`CameraFrame` travel over DDS; the others appear in exported
bags only (:func:`msg_definitions`).
"""

# no "from __future__ import annotations": Cyclone DDS reads the field types from the annotations
import time
from dataclasses import dataclass, field

from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as T

from mdteleop.ros2.definitions import CUSTOM, msg_definitions  # noqa: F401 (re-exported)


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: T.int32 = 0
    nanosec: T.uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: T.float64 = 0.0
    y: T.float64 = 0.0
    z: T.float64 = 0.0


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: T.float64 = 0.0
    y: T.float64 = 0.0
    z: T.float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: T.float64 = 0.0
    y: T.float64 = 0.0
    z: T.float64 = 0.0
    w: T.float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass
class Wrench(IdlStruct, typename="geometry_msgs::msg::dds_::Wrench_"):
    force: Vector3 = field(default_factory=Vector3)
    torque: Vector3 = field(default_factory=Vector3)


@dataclass
class WrenchStamped(IdlStruct, typename="geometry_msgs::msg::dds_::WrenchStamped_"):
    header: Header = field(default_factory=Header)
    wrench: Wrench = field(default_factory=Wrench)


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
class TwistStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    header: Header = field(default_factory=Header)
    twist: Twist = field(default_factory=Twist)


RANGE_ULTRASOUND = 0
RANGE_INFRARED = 1


@dataclass
class Range(IdlStruct, typename="sensor_msgs::msg::dds_::Range_"):
    """``sensor_msgs/msg/Range`` of Jazzy and later (with ``variance``). REP 117: +inf no object
    within ``max_range``, -inf closer than ``min_range``."""

    header: Header = field(default_factory=Header)
    radiation_type: T.uint8 = RANGE_INFRARED
    field_of_view: T.float32 = 0.0
    min_range: T.float32 = 0.0
    max_range: T.float32 = 0.0
    range: T.float32 = 0.0
    variance: T.float32 = 0.0


@dataclass
class RangeHumble(IdlStruct, typename="sensor_msgs::msg::dds_::Range_"):
    """``sensor_msgs/msg/Range`` up to Iron (no ``variance``)."""

    header: Header = field(default_factory=Header)
    radiation_type: T.uint8 = RANGE_INFRARED
    field_of_view: T.float32 = 0.0
    min_range: T.float32 = 0.0
    max_range: T.float32 = 0.0
    range: T.float32 = 0.0


@dataclass
class LaserScan(IdlStruct, typename="sensor_msgs::msg::dds_::LaserScan_"):
    header: Header = field(default_factory=Header)
    angle_min: T.float32 = 0.0
    angle_max: T.float32 = 0.0
    angle_increment: T.float32 = 0.0
    time_increment: T.float32 = 0.0
    scan_time: T.float32 = 0.0
    range_min: T.float32 = 0.0
    range_max: T.float32 = 0.0
    ranges: T.sequence[T.float32] = field(default_factory=list)
    intensities: T.sequence[T.float32] = field(default_factory=list)


@dataclass
class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header = field(default_factory=Header)
    format: str = ""
    data: T.sequence[T.uint8] = field(default_factory=list)  # bytes are accepted when writing


STATUS_RUNNING = 0
STATUS_HOLD = 1
STATUS_STOPPED = 2


@dataclass
class TopState(IdlStruct, typename="mdteleop_msgs::msg::dds_::TopState_"):
    header: Header = field(default_factory=Header)
    status: T.uint8 = STATUS_STOPPED
    armed: bool = False
    session: T.uint32 = 0
    reason: str = ""


@dataclass
class CameraFrame(IdlStruct, typename="mdteleop_msgs::msg::dds_::CameraFrame_"):
    header: Header = field(default_factory=Header)
    frame: T.uint32 = 0
    position: Point = field(default_factory=Point)
    contact: bool = False
    depth: T.float64 = 0.0
    force: T.float64 = 0.0


# ROS 2 names of the DDS types (what `ros2 topic info` shows)
ROS_TYPE = {
    PoseStamped: "geometry_msgs/msg/PoseStamped",
    WrenchStamped: "geometry_msgs/msg/WrenchStamped",
    TwistStamped: "geometry_msgs/msg/TwistStamped",
    Range: "sensor_msgs/msg/Range",
    RangeHumble: "sensor_msgs/msg/Range",
    LaserScan: "sensor_msgs/msg/LaserScan",
    CompressedImage: "sensor_msgs/msg/CompressedImage",
    TopState: "mdteleop_msgs/msg/TopState",
    CameraFrame: "mdteleop_msgs/msg/CameraFrame",
}



def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Type`` -> ``pkg::msg::dds_::Type_`` (the DDS type name ROS 2 uses)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def stamp(t_ns=None) -> Time:
    """A ``builtin_interfaces/Time`` of ``t_ns`` [ns since 1970] (default: now, the system clock ROS 2 uses)."""
    t = time.time_ns() if t_ns is None else int(t_ns)
    return Time(t // 1_000_000_000, t % 1_000_000_000)


def stamp_ns(t: Time) -> int:
    """Nanoseconds since 1970 of a ``builtin_interfaces/Time``."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)
