"""``mdteleop log export LOG.mcap --ros2 OUT``: a station's log as a ROS 2 bag.

The bag (``rosbags``, MCAP storage, rosbag2 metadata version 8 by default so that older
distributions read it) holds standard messages and mdteleop's own (``mdteleop_msgs``, their
``.msg`` definitions embedded in the MCAP schemas, so ``ros2 bag``, Foxglove and
``mcap-ros2-support`` decode them without mdteleop installed). The JSON MCAP stays the
native log; every logged sample becomes one message per derived topic:

==================  ==========================================================================
source (JSON log)   bag topics
==================  ==========================================================================
``/op/trace``       ``/op/master/pose``, ``/op/slave/pose`` (PoseStamped), ``/op/master/wrench``
                    (WrenchStamped: the rendered force), ``/op/shift`` (Shift), ``/op/delay_estimate``
                    (DelayEstimate)
``/top/trace``      ``/top/slave/pose``, ``/top/reference/pose`` (PoseStamped), ``/top/actuator/wrench``
                    (WrenchStamped), ``/top/status`` (TopState)
``/top/ranges``     ``/top/range_<i>`` (Range), one per sensor reading
``/top/telemetry``  ``/top/telemetry/pose`` (PoseStamped), ``/top/telemetry/wrench`` (WrenchStamped: measured)
``/op/command``     ``/op/command/pose`` (PoseStamped), ``/op/command/wrench`` (WrenchStamped)
``/model/*``        ``/model/stiffness`` (StiffnessUpdate), ``/model/plane`` (PlaneUpdate)
``/video/frame``    ``/video/frame`` (CameraFrame), ``/video/image`` (CompressedImage: the frame drawn,
                    at most 30 per second of log time)
``/events``         ``/events`` (Event)
others              the same topic as Metrics (the numeric fields of each record; ``/metrics/trial``:
                    the trial's metrics, nested keys joined with ``.``)
==================  ==========================================================================

Times: the bag time of each message is its log time (wall clock, so the two stations' bags
line up); ``header.stamp`` is the log time too, except for CameraFrame (capture time: the
log time minus the frame's send-minus-capture time, exact in the TOP's log). Frame: ``world``.
Values are the logged ones (JSON ``null`` -> NaN); Range holds float32 as the message defines.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from mdteleop.config import Scenario
from mdteleop.net.mcaplog import is_complete, iter_mcap, read_metadata
from mdteleop.ros2.definitions import msg_definitions

MAX_IMAGE_HZ = 30.0


class ExportError(ValueError):
    """The log cannot be exported (not an mdteleop log, cut short, output exists); one line."""


def _typestore(distro: str):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in msg_definitions().items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


def _f(v) -> float:
    return math.nan if v is None else float(v)


def _flat(prefix: str, obj, out: dict[str, float]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flat(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif isinstance(obj, bool):
        out[prefix] = 1.0 if obj else 0.0
    elif isinstance(obj, (int, float)) or obj is None:
        out[prefix] = _f(obj)


class _Bag:
    def __init__(self, writer, ts) -> None:
        self.w, self.ts = writer, ts
        self.conns: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        T = ts.types
        self.Time, self.Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
        self.Point, self.Quat = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
        self.Vec, self.Pose = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Pose"]

    def put(self, topic: str, msgtype: str, msg, t_ns: int) -> None:
        c = self.conns.get(topic)
        if c is None:
            c = self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
            self.counts[topic] = 0
        elif c.msgtype != msgtype:  # one type per topic: a mapping bug, never a silently broken bag
            raise ExportError(f"bag topic {topic} would carry both {c.msgtype} and {msgtype}")
        self.w.write(c, t_ns, bytes(self.ts.serialize_cdr(msg, msgtype)))
        self.counts[topic] += 1

    def header(self, t_ns: int):
        return self.Header(stamp=self.Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id="world")

    def pose(self, topic: str, t_ns: int, x, y, z) -> None:
        T = self.ts.types
        msg = T["geometry_msgs/msg/PoseStamped"](header=self.header(t_ns), pose=self.Pose(
            position=self.Point(x=_f(x), y=_f(y), z=_f(z)), orientation=self.Quat(x=0.0, y=0.0, z=0.0, w=1.0)))
        self.put(topic, "geometry_msgs/msg/PoseStamped", msg, t_ns)

    def wrench(self, topic: str, t_ns: int, x, y, z) -> None:
        T = self.ts.types
        msg = T["geometry_msgs/msg/WrenchStamped"](header=self.header(t_ns), wrench=T["geometry_msgs/msg/Wrench"](
            force=self.Vec(x=_f(x), y=_f(y), z=_f(z)), torque=self.Vec(x=0.0, y=0.0, z=0.0)))
        self.put(topic, "geometry_msgs/msg/WrenchStamped", msg, t_ns)

    def custom(self, topic: str, name: str, t_ns: int, **fields) -> None:
        typ = f"mdteleop_msgs/msg/{name}"
        self.put(topic, typ, self.ts.types[typ](header=self.header(t_ns), **fields), t_ns)


def export_ros2(log: str | os.PathLike[str], out: str | os.PathLike[str], *, distro: str = "jazzy",
                version: int = 8) -> dict[str, int]:
    """Write the ROS 2 bag ``out`` (a new directory) from the station log ``log``; returns
    the number of messages per bag topic. :class:`ExportError` (one line) for a log that is
    not an mdteleop log, is cut short, or an ``out`` that exists."""
    import numpy as np
    from rosbags.rosbag2 import StoragePlugin, Writer

    src, dst = Path(log), Path(out)
    if not src.is_file():
        raise ExportError(f"log file {src} does not exist" if not src.exists() else f"log file {src} is not a file")
    with open(src, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise ExportError(f"{src} is not an MCAP file")
    meta = read_metadata(src)
    if not meta.get("station"):
        raise ExportError(f"{src} is not an mdteleop log (no 'mdteleop' metadata record with the station)")
    if not is_complete(src):
        raise ExportError(f"{src} is cut short (no summary and footer: the process was killed before its log writer "
                          "finished, or it is still running); 'mdteleop log summarize' reads what is there")
    if dst.exists():
        raise ExportError(f"--ros2: {dst} exists (a bag is never overwritten: choose another name or remove it)")
    ts = _typestore(distro)
    from mdteleop.ros2.render import frame_image
    from mdteleop.sim import runner as R

    surface_z, ds_min, ds_max = 0.0, 0.0, float("inf")
    if "scenario" in meta:
        wp = R.build_params(Scenario.model_validate(json.loads(meta["scenario"])))["world"][0]
        surface_z = float(wp["env_d_m"]) if float(wp["env_nz"]) > 0.99 else 0.0
        ds_min, ds_max = float(wp["ds_min_m"]), float(wp["ds_max_m"])
    T = ts.types
    rng_type = "sensor_msgs/msg/Range"
    rng_fields = {f for f in T[rng_type].__dataclass_fields__}
    next_image_ns = 0
    try:
        writer = Writer(dst, version=version, storage_plugin=StoragePlugin.MCAP)
        writer.open()
    except Exception as e:  # noqa: BLE001 - rosbags raises its own errors for unwritable places
        raise ExportError(f"--ros2: cannot write {dst} ({e})") from None
    bag = _Bag(writer, ts)
    try:
        for lm in iter_mcap(src):
            t, d, tp = lm.log_time_ns, lm.data, lm.topic
            if tp == "/op/trace":
                bag.pose("/op/master/pose", t, d["xm_x_m"], d["xm_y_m"], d["xm_z_m"])
                bag.wrench("/op/master/wrench", t, d["fm_x_n"], d["fm_y_n"], d["fm_z_n"])
                bag.pose("/op/slave/pose", t, d["xs_x_m"], d["xs_y_m"], d["xs_z_m"])
                bag.custom("/op/shift", "Shift", t, trial_time=_f(d["t_s"]), sigma=_f(d["sigma_m"]),
                           plane_offset=_f(d["d_render_m"]), stiffness=_f(d["k_n_per_m"]), penetration=_f(d["pen_m"]),
                           model_jump=_f(d["jump_n"]), master_height=_f(d["xm_z_m"]), slave_height=_f(d["xs_z_m"]),
                           video_contact=bool(d["video_contact"]))
                bag.custom("/op/delay_estimate", "DelayEstimate", t, round_trip=_f(d["delay_est_s"]),
                           link_gain=_f(d["link_gain"]), link_stale=bool(d["link_stale"]))
            elif tp == "/top/trace":
                bag.pose("/top/slave/pose", t, d["xs_x_m"], d["xs_y_m"], d["xs_z_m"])
                bag.pose("/top/reference/pose", t, d["xr_x_m"], d["xr_y_m"], d["xr_z_m"])
                bag.wrench("/top/actuator/wrench", t, d["fs_x_n"], d["fs_y_n"], d["fs_z_n"])
                st = int(_f(d["status"])) if d["status"] is not None else 2
                bag.custom("/top/status", "TopState", t, status=st, armed=bool(d["armed"]), session=0, reason="")
            elif tp == "/top/ranges":
                for k, v in d.items():
                    if k.startswith("range_") and v is not None:
                        extra = {"variance": 0.0} if "variance" in rng_fields else {}
                        msg = T[rng_type](header=bag.header(t), radiation_type=1, field_of_view=0.05, min_range=ds_min,
                                          max_range=ds_max, range=float(v), **extra)
                        bag.put(f"/top/{k[:-2]}", rng_type, msg, t)
            elif tp in ("/top/telemetry", "/op/command"):
                bag.pose(f"{tp}/pose", t, *d["x_m"])
                bag.wrench(f"{tp}/wrench", t, *d["f_n"])
            elif tp == "/model/stiffness":
                bag.custom(tp, "StiffnessUpdate", t, seq=int(d["seq"]) & 0xFFFFFFFF, cell=int(d["cell"]),
                           stiffness=_f(d["k_n_per_m"]), rel_std=_f(d["rel_std"]), measured=bool(d["measured"]),
                           contact_time=_f(d["t_contact_s"]))
            elif tp == "/model/plane":
                n = d["normal"]
                bag.custom(tp, "PlaneUpdate", t, seq=int(d["seq"]) & 0xFFFFFFFF,
                           normal=bag.Vec(x=_f(n[0]), y=_f(n[1]), z=_f(n[2])), offset=_f(d["d_m"]), rms=_f(d["rms_m"]))
            elif tp == "/video/frame":
                lag = max(0.0, _f(d["t_send_s"]) - _f(d["t_capture_s"]))
                cap = t - round(lag * 1e9) if math.isfinite(lag) else t
                x = tuple(_f(v) for v in d["x_m"])
                msg = T["mdteleop_msgs/msg/CameraFrame"](header=bag.header(cap), frame=int(d["frame"]) & 0xFFFFFFFF,
                                                          position=bag.Point(x=x[0], y=x[1], z=x[2]),
                                                          contact=bool(d["contact"]), depth=_f(d["depth_m"]),
                                                          force=_f(d["force_n"]))
                bag.put(tp, "mdteleop_msgs/msg/CameraFrame", msg, t)
                if t >= next_image_ns and all(map(math.isfinite, x)):
                    next_image_ns = t + int(1e9 / MAX_IMAGE_HZ)
                    data = frame_image(x, bool(d["contact"]), _f(d["depth_m"]), surface_z, int(d["frame"]))
                    img = T["sensor_msgs/msg/CompressedImage"](header=bag.header(cap), format="jpeg",
                                                               data=np.frombuffer(data, dtype=np.uint8))
                    bag.put("/video/image", "sensor_msgs/msg/CompressedImage", img, t)
            elif tp == "/events":
                bag.custom(tp, "Event", t, station=str(d.get("station", "")), kind=str(d.get("kind", "")),
                           text=str(d.get("text", "")))
            else:
                vals: dict[str, float] = {}
                _flat("", d.get("metrics", d) if tp == "/metrics/trial" else d, vals)
                bag.custom(tp, "Metrics", t, names=list(vals), values=np.array(list(vals.values()), dtype=np.float64))
    finally:
        writer.close()
    return dict(bag.counts)
