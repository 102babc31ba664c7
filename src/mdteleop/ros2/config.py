"""Settings of the ROS 2 back-end and fake robot: the ``[ros2]`` table of a scenario TOML file.

Every topic is a ROS 2 name (the DDS topic is ``rt`` + the name); ``""`` switches an optional
stream off. Times in seconds (unit strings accepted: ``"20 ms"``). Defaults:

========================  ====================================  ==========================================
setting                   default                               type / meaning
========================  ====================================  ==========================================
``wrench``                ``/robot/wrench``                     WrenchStamped: contact force on the tool [N], world frame
``pose``                  ``/robot/pose``                       PoseStamped: tool point [m], world frame
``twist``                 ``""``                                TwistStamped: tool velocity [m/s]; "" = from the poses' stamps
``ranges``                ``/robot/range_0`` ... ``_3``         Range, one per distance sensor (``sensor_geometry`` rows)
``scan``                  ``""``                                LaserScan instead of ``ranges``: beam i is geometry row i
``camera_frame``          ``/robot/camera/frame``               mdteleop_msgs/CameraFrame: what a frame shows ("" = none)
``image``                 ``/robot/camera/image/compressed``    CompressedImage (JPEG), forwarded to the OP ("" = none)
``target_pose``           ``/mdteleop/target_pose``             published PoseStamped: the reference the TOP tracks
``target_wrench``         ``/mdteleop/target_wrench``           published WrenchStamped: the TOP's force command (Eq. 2)
``state``                 ``/mdteleop/top_state``               published mdteleop_msgs/TopState
``frame_id``              ``world``                             frame of every pose and wrench
``distro``                ``jazzy``                             ``humble`` or ``jazzy`` (the Range layout)
``domain_id``             ``ROS_DOMAIN_ID`` or 0                DDS domain
``interface``             ``127.0.0.1``                         network interface DDS uses ("" = Cyclone's choice)
``peers``                 ``["127.0.0.1"]``                     unicast discovery peers (no multicast needed)
``multicast``             false                                 allow multicast (SPDP discovery on a LAN)
``stale_s``               0.02 (the TOP's watchdog)             wrench and pose freshness limit
``ranges_stale_s``        0.2                                   distance sensors' freshness limit
``camera_stale_s``        0.5                                   camera frames' and images' freshness limit
``wait_s``                5                                     at start: wait this long for every stream
``command_timeout_s``     0.01                                  ros2-sim: hold when no command for this long
========================  ====================================  ==========================================

``sensor_geometry``: the distance-sensor rays, one ``[dx, dy, dz, ux, uy, uz]`` per sensor:
offset from the tool point [m] and unit direction, in the world frame (default: the
simulated robot's four rays). The TOP does not read TF: give the geometry here.
When ``CYCLONEDDS_URI`` is set in the environment it configures DDS and ``interface``,
``peers`` and ``multicast`` are not used.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from mdteleop.config import Seconds, first_error


def _default_geometry() -> list[list[float]]:
    from mdteleop.sim.world import default_sensor_geometry

    return default_sensor_geometry().tolist()


def _domain_default() -> int:
    try:
        return int(os.environ.get("ROS_DOMAIN_ID", "0"))
    except ValueError:
        return 0


class Ros2Config(BaseModel):
    """The ``[ros2]`` table; see the module docstring for every field."""

    model_config = ConfigDict(extra="forbid")

    wrench: str = "/robot/wrench"
    pose: str = "/robot/pose"
    twist: str = ""
    ranges: list[str] = Field(default_factory=lambda: [f"/robot/range_{i}" for i in range(4)])
    scan: str = ""
    camera_frame: str = "/robot/camera/frame"
    image: str = "/robot/camera/image/compressed"
    target_pose: str = "/mdteleop/target_pose"
    target_wrench: str = "/mdteleop/target_wrench"
    state: str = "/mdteleop/top_state"
    frame_id: str = "world"
    distro: Literal["humble", "jazzy"] = "jazzy"
    domain_id: int = Field(default_factory=_domain_default, ge=0, le=232)
    interface: str = "127.0.0.1"
    peers: list[str] = Field(default_factory=lambda: ["127.0.0.1"])
    multicast: bool = False
    stale_s: Seconds | None = Field(None, gt=0.0, le=10.0)
    ranges_stale_s: Seconds = Field(0.2, gt=0.0, le=60.0)
    camera_stale_s: Seconds = Field(0.5, gt=0.0, le=60.0)
    wait_s: Seconds = Field(5.0, ge=0.0, le=600.0)
    command_timeout_s: Seconds = Field(0.01, gt=0.0, le=10.0)
    sensor_geometry: list[list[float]] = Field(default_factory=_default_geometry)

    @field_validator("wrench", "pose")
    @classmethod
    def _required(cls, v: str) -> str:
        if not v:
            raise ValueError("the wrench and pose topics are required")
        return _ros_name(v)

    @field_validator("twist", "scan", "camera_frame", "image", "target_pose", "target_wrench", "state")
    @classmethod
    def _optional(cls, v: str) -> str:
        return _ros_name(v) if v else v

    @field_validator("ranges")
    @classmethod
    def _names(cls, v: list[str]) -> list[str]:
        return [_ros_name(x) for x in v]

    @field_validator("sensor_geometry")
    @classmethod
    def _geometry(cls, v: list[list[float]]) -> list[list[float]]:
        g = np.asarray(v, dtype=np.float64)
        if g.ndim != 2 or g.shape[1] != 6 or not np.all(np.isfinite(g)):
            raise ValueError(f"sensor_geometry must be finite rows [dx, dy, dz, ux, uy, uz], got shape {g.shape}")
        n = np.linalg.norm(g[:, 3:], axis=1)
        if np.any(np.abs(n - 1.0) > 1e-6):
            raise ValueError("sensor_geometry: each ray direction (ux, uy, uz) must be a unit vector")
        return v

    def check(self) -> None:
        """Cross-field checks (``ValueError``, one line)."""
        n = len(self.sensor_geometry)
        if not self.scan and self.ranges and len(self.ranges) != n:
            raise ValueError(f"[ros2] ranges: {len(self.ranges)} topics for {n} sensor_geometry rows")
        if not (self.scan or self.ranges):
            raise ValueError("[ros2] needs distance sensors: 'ranges' topics or a 'scan' topic (the plane fit uses them)")
        names = [self.wrench, self.pose, self.twist, self.scan, self.camera_frame, self.image, *self.ranges,
                 self.target_pose, self.target_wrench, self.state]
        names = [x for x in names if x]
        dup = {x for x in names if names.count(x) > 1}
        if dup:
            raise ValueError(f"[ros2] topic {sorted(dup)[0]!r} is used twice")

    def stale_limit_s(self, watchdog_s: float) -> float:
        """Wrench and pose freshness limit [s]: ``stale_s``, by default the TOP's watchdog."""
        return float(self.stale_s) if self.stale_s is not None else float(watchdog_s)


def _ros_name(v: str) -> str:
    if not v.startswith("/"):
        v = "/" + v
    bad = [c for c in v if not (c.isalnum() or c in "/_")]
    if bad or "//" in v or v.endswith("/") or any(p[:1].isdigit() for p in v.split("/") if p):
        raise ValueError(f"{v!r} is not a ROS 2 topic name (letters, digits, '_' and '/', no part starting with a digit)")
    return v


def load_ros2_config(path: str | os.PathLike[str] | None = None, **overrides) -> Ros2Config:
    """The ``[ros2]`` table of the TOML file ``path`` (none: the defaults), with ``overrides``;
    ``ValueError`` with one line naming the bad setting."""
    data: dict = {}
    if path is not None:
        try:
            doc = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"--config: {path}: {e}") from None
        data = dict(doc.get("ros2", {}))
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        cfg = Ros2Config.model_validate(data)
    except ValidationError as e:
        raise ValueError(f"[ros2] {first_error(e)}") from None
    cfg.check()
    return cfg
