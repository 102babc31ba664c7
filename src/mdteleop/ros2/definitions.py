"""The ``.msg`` definitions of mdteleop's own ROS 2 messages (package ``mdteleop_msgs``), shipped in
``ros2/msg/``; importable without ``cyclonedds`` (the bag export needs only ``rosbags``)."""

from __future__ import annotations

from importlib import resources

CUSTOM = ("TopState", "CameraFrame", "Shift", "DelayEstimate", "StiffnessUpdate", "PlaneUpdate", "Event", "Metrics")


def msg_definitions() -> dict[str, str]:
    """The ``.msg`` text of every ``mdteleop_msgs`` message, by ROS 2 type name."""
    base = resources.files("mdteleop.ros2") / "msg"
    return {f"mdteleop_msgs/msg/{n}": (base / f"{n}.msg").read_text() for n in CUSTOM}
