"""Command-line bad input of the ROS 2 commands: one line ``error: ...``, exit 2."""

from __future__ import annotations

import pytest

pytest.importorskip("cyclonedds", reason="the 'ros2' extra is not installed")
from typer.testing import CliRunner  # noqa: E402

from mdteleop.cli.main import app  # noqa: E402
from mdteleop.net.protocol import keygen  # noqa: E402
from mdteleop.ros2 import msgs as m  # noqa: E402
from mdteleop.ros2.config import Ros2Config  # noqa: E402
from mdteleop.ros2.dds import Node  # noqa: E402

pytestmark = [pytest.mark.wallclock, pytest.mark.flaky(reruns=1, reruns_delay=1)]


def _one_line_error(r, *parts: str) -> None:
    assert r.exit_code == 2, r.output
    err = [ln for ln in r.output.strip().splitlines() if ln.startswith("error: ")]
    assert len(err) == 1 and all(p in err[0] for p in parts), r.output


def test_top_refuses_a_robot_topic_of_the_wrong_type(tmp_path, domain_id):
    key = tmp_path / "k.key"
    keygen(key)
    cfg = tmp_path / "s.toml"
    cfg.write_text('[ros2]\nwait_s = "20 s"\n')
    other = Node(Ros2Config(domain_id=domain_id))
    w = other.publisher("/robot/wrench", m.TwistStamped)
    w.write(m.TwistStamped())
    try:
        r = CliRunner().invoke(app, ["top", "--robot", "ros2", "--listen", "127.0.0.1:0", "--key", str(key), "--config",
                                     str(cfg), "--log", str(tmp_path / "top.mcap"), "--no-realtime"])
    finally:
        other.close()
    _one_line_error(r, "--robot ros2: topic /robot/wrench is published elsewhere with type geometry_msgs/msg/TwistStamped",
                    "mdteleop uses geometry_msgs/msg/WrenchStamped")
    assert not (tmp_path / "top.mcap").exists()


@pytest.mark.parametrize("args,parts", [
    (["ros2-sim", "--silence", "force:1s"], ("--silence 'force:1s'", "STREAM one of wrench")),
    (["ros2-sim", "--silence", "wrench:-1s"], ("START must be >= 0",)),
    (["ros2-sim", "--config", "CFG"], ("[ros2] ", "is not a ROS 2 topic name")),
    (["op", "--connect", "127.0.0.1:9", "--key", "KEY", "--foxglove-address", "nohost"], ("--foxglove-address",)),
])
def test_bad_flags(tmp_path, domain_id, args, parts):
    key = tmp_path / "k.key"
    keygen(key)
    cfg = tmp_path / "s.toml"
    cfg.write_text('[ros2]\npose = "/robot/1pose"\n')
    args = [str(cfg) if a == "CFG" else str(key) if a == "KEY" else a for a in args]
    _one_line_error(CliRunner().invoke(app, args), *parts)
