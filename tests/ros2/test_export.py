"""``mdteleop log export --ros2``: bad input is one line and exit 2; a station log becomes a ROS 2 bag
whose messages, read back with rosbags and mcap-ros2-support, carry the logged values."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the 'ros2' extra is not installed")
pytest.importorskip("mcap_ros2", reason="the 'ros2' extra is not installed")
from typer.testing import CliRunner  # noqa: E402

from mdteleop.cli.main import app  # noqa: E402
from mdteleop.config import Scenario  # noqa: E402
from mdteleop.core.messages import StiffnessUpdate, Telemetry, VideoFrame  # noqa: E402
from mdteleop.net.mcaplog import McapLogger, RecordChannel, read_mcap  # noqa: E402
from mdteleop.rt.top import TOP_TRACE_FIELDS  # noqa: E402


def _top_log(path, n: int = 50) -> None:
    sc = Scenario()
    lg = McapLogger(path, station="top", metadata={"scenario": json.dumps(sc.model_dump(mode="json"))})
    tr = RecordChannel(lg, "/top/trace", TOP_TRACE_FIELDS, title="mdteleop.TopTrace")
    rg = RecordChannel(lg, "/top/ranges", ("t_s", "range_0_m", "range_1_m"), title="mdteleop.TopRanges")
    t0 = 1_700_000_000_000_000_000
    for i in range(n):
        vals = [i * 1e-3 if f == "t_s" else 0.0 for f in TOP_TRACE_FIELDS]
        vals[TOP_TRACE_FIELDS.index("xs_z_m")] = 0.1 - i * 1e-4
        vals[TOP_TRACE_FIELDS.index("fs_z_n")] = -0.25 * i
        vals[TOP_TRACE_FIELDS.index("status")] = 0 if i > 10 else 2
        tr.write(vals, t0 + i * 1_000_000)
        if i % 10 == 0:
            rg.write((i * 1e-3, 0.05 + i * 1e-4, float("nan")), t0 + i * 1_000_000)
        lg.write_row(Telemetry(i, i * 1e-3, (0.0, 0.0, 0.1 - i * 1e-4), (0.0, 0.0, 0.3), i - 1, 0.0, 0.0, 0).to_row(),
                     t0 + i * 1_000_000)
    lg.write_row(StiffnessUpdate(1, 0.04, 0, 2480.5, 0.02, True, 0.01).to_row(), t0 + 41_000_000)
    lg.write_row(VideoFrame(1, 0.045, 0.04, (0.0, 0.0, -0.001), True, 0.001, 2.5, 12).to_row(), t0 + 45_000_000)
    lg.write_event("hold", "HOLD: robot topic /robot/wrench: no sample for 21 ms (limit 20 ms): holding position", t0 + 46_000_000)
    lg.write_metrics({"rx_commands": 40, "status": 2, "clock_synced": True}, t0 + 49_000_000)
    lg.close()


def _read_back(bag):
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as rd:
        got: dict[str, list] = {}
        for conn, t, raw in rd.messages():
            got.setdefault(conn.topic, []).append((t, rd.deserialize(raw, conn.msgtype), conn.msgtype))
    other: dict[str, list] = {}
    for msg in read_ros2_messages(str(next(bag.glob("*.mcap")))):
        other.setdefault(msg.channel.topic, []).append(msg.ros_msg)
    return got, other


@pytest.mark.parametrize("distro", ["jazzy", "humble"])
def test_export_round_trip(tmp_path, distro):
    log, bag = tmp_path / "top.mcap", tmp_path / "bag"
    _top_log(log)
    r = CliRunner().invoke(app, ["log", "export", str(log), "--ros2", str(bag), "--distro", distro])
    assert r.exit_code == 0, r.output
    assert "rosbag2 version 8" in r.output
    assert "version: 8" in (bag / "metadata.yaml").read_text()
    got, other = _read_back(bag)
    assert {k: len(v) for k, v in got.items()} == {k: len(v) for k, v in other.items()}
    assert len(got["/top/slave/pose"]) == len(got["/top/actuator/wrench"]) == len(got["/top/status"]) == 50
    assert got["/top/slave/pose"][0][2] == "geometry_msgs/msg/PoseStamped"
    js = read_mcap(log)["/top/trace"]  # the JSON log's values (the trace keeps 10 significant digits)
    assert [p.pose.position.z for _t, p, _ in got["/top/slave/pose"]] == [r["xs_z_m"] for r in js]
    assert [p.pose.position.z for _t, p, _ in got["/top/slave/pose"]] == pytest.approx([0.1 - i * 1e-4 for i in range(50)])
    assert [w.wrench.force.z for w in other["/top/actuator/wrench"]] == [r["fs_z_n"] for r in js]
    assert [s.status for _t, s, _ in got["/top/status"]] == [2] * 11 + [0] * 39
    assert got["/top/slave/pose"][3][0] == 1_700_000_000_003_000_000  # bag time = log time
    assert [np.float32(r.range) for _t, r, _ in got["/top/range_0"]] == [np.float32(0.05 + i * 1e-4) for i in range(0, 50, 10)]
    assert "/top/range_1" not in got  # null: no reading, no message
    assert ("variance" in got["/top/range_0"][0][1].__dataclass_fields__) == (distro == "jazzy")
    (_t, k, typ), = got["/model/stiffness"]
    assert typ == "mdteleop_msgs/msg/StiffnessUpdate" and (k.cell, k.stiffness, k.measured) == (0, 2480.5, True)
    (_t, f, _), = got["/video/frame"]
    assert (f.frame, f.contact, f.force, f.position.z) == (12, True, 2.5, -0.001)
    assert got["/video/frame"][0][1].header.stamp.nanosec == 45_000_000 - 5_000_000  # capture: 5 ms before sending
    (_t, img, _), = got["/video/image"]
    assert img.format == "jpeg" and bytes(img.data[:2]) == b"\xff\xd8"
    (_t, e, _), = got["/events"]
    assert (e.kind, e.station) == ("hold", "top") and "no sample for 21 ms" in e.text
    (_t, met, _), = got["/metrics"]
    assert dict(zip(met.names, met.values)) == {"rx_commands": 40.0, "status": 2.0, "clock_synced": 1.0}
    assert len(got["/top/telemetry/pose"]) == len(other["/top/telemetry/wrench"]) == 50


def test_bad_input_is_one_line_exit_2(tmp_path):
    run = CliRunner().invoke
    log = tmp_path / "top.mcap"
    _top_log(log)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[:-200])
    foreign = tmp_path / "foreign.mcap"
    from mcap.writer import Writer

    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    text = tmp_path / "x.mcap"
    text.write_text("hello")
    (tmp_path / "exists").mkdir()
    cases = [
        ([str(tmp_path / "none.mcap"), "--ros2", str(tmp_path / "o1")], "does not exist"),
        ([str(text), "--ros2", str(tmp_path / "o2")], "is not an MCAP file"),
        ([str(foreign), "--ros2", str(tmp_path / "o3")], "is not an mdteleop log"),
        ([str(cut), "--ros2", str(tmp_path / "o4")], "is cut short"),
        ([str(log), "--ros2", str(tmp_path / "exists")], "exists (a bag is never overwritten"),
        ([str(log)], "give the output, e.g. --ros2 OUT_DIR"),
        ([str(log), "--ros2", str(tmp_path / "o5"), "--distro", "foxy"], "--distro 'foxy'"),
    ]
    for args, msg in cases:
        r = run(app, ["log", "export", *args])
        assert r.exit_code == 2, (args, r.output)
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0], (args, r.output)
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 6))
