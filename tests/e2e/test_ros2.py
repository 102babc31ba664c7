"""``top --robot ros2`` end to end over DDS on loopback: ``ros2-sim`` + ``top`` + ``relay`` + ``op``
as real processes. The asynchrony matches the built-in robot (``simulate`` of the same scenario,
which the built-in networked robot reproduces, tests/e2e/test_asynchrony.py) within 10 ms plus
the stalls measured in the stations' logs; a stopped wrench stream holds the robot within the
TOP's limit and its return needs an explicit re-arm; the logs export to ROS 2 bags that
rosbags and mcap-ros2-support read back to the logged samples."""

from __future__ import annotations

import json
import math
import re

import pytest

pytest.importorskip("cyclonedds", reason="the 'ros2' extra is not installed")
pytest.importorskip("rosbags", reason="the 'ros2' extra is not installed")

from typer.testing import CliRunner  # noqa: E402

from mdteleop.cli.main import app  # noqa: E402
from mdteleop.net.mcaplog import read_mcap  # noqa: E402

from .harness import stall_s  # noqa: E402

SCENARIO = ("--fps", "1000", "--seed", "3")
TOL_S = 0.010  # the bound against the built-in robot; plus the measured stalls


@pytest.fixture
def domain_id(monkeypatch, tmp_path) -> int:
    d = 100 + (hash(str(tmp_path)) % 130)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(d))
    return d


def _simulate(tmp_path, method: str) -> dict:
    out = tmp_path / f"sim_{method}.json"
    r = CliRunner().invoke(app, ["simulate", "--method", method, "--delay", "200ms", *SCENARIO, "--json", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    return json.loads(out.read_text())


def _ros2_run(cluster, method: str, *, sim_extra=(), op_extra=(), top_extra=(), op_code: int = 0) -> dict:
    flags = ("--method", method, *SCENARIO)
    sim = cluster.start("ros2-sim", "ros2-sim", *SCENARIO, "--duration", "90", *sim_extra)
    sim.wait_for(r"publishing the simulated world", 60)
    top, port = cluster.top(*flags, extra=("--robot", "ros2", *top_extra))
    relay, rport = cluster.relay(port, "--delay-forward", "100ms", "--delay-backward", "100ms", "--duration", "90")
    op = cluster.op(rport, *flags, extra=op_extra)
    assert op.wait(90) == op_code, op.stderr + top.stderr
    assert top.wait(20) == 0, top.stderr
    relay.stop()
    sim.stop()
    assert "ros2: received /robot/wrench" in top.stderr
    return cluster.result()


@pytest.mark.parametrize("method", ["mmt", "mdt-dt"])
def test_asynchrony_over_dds_matches_the_builtin_robot(cluster, tmp_path, domain_id, method):
    ref = _simulate(tmp_path, method)["metrics"]
    live = ("--foxglove-address", "127.0.0.1:0") if method == "mmt" else ()  # the live view attached changes nothing
    net = _ros2_run(cluster, method, op_extra=live, top_extra=live)
    m = net["metrics"]
    assert net["runtime"]["valid"] is True
    if live:
        for p in cluster.procs:
            if p.name in ("op", "top"):
                assert re.search(r"foxglove live view at ws://127\.0\.0\.1:\d+", p.stderr), p.stderr
    top_final = read_mcap(tmp_path / "top.mcap", ["/metrics"])["/metrics"][-1]
    assert top_final["camera_frames_sent"] > 0  # ros2-sim's JPEG images went on to the OP as image frames
    t_h = m["haptic_contact_time_s"]
    tol = TOL_S + stall_s(cluster, t_h - 0.3, t_h + 0.3)
    assert m["asynchrony_s"] == pytest.approx(ref["asynchrony_s"], abs=tol)
    if method == "mmt":
        assert m["asynchrony_s"] == pytest.approx(0.2, abs=0.02 + tol)  # ~ Td
    else:
        assert m["asynchrony_s"] == pytest.approx(-(0.05 + 0.005), abs=0.01 + tol)  # ~ -(Δt + margin)
    k_ref, k_net = ref["stiffness_estimate_n_per_m"], m["stiffness_estimate_n_per_m"]
    assert set(k_net) == set(k_ref) and all(k_net[c] == pytest.approx(k_ref[c], rel=0.25) for c in k_ref)
    if method == "mdt-dt":
        _check_export(cluster, tmp_path)


def _check_export(cluster, tmp_path) -> None:
    """Both logs exported with --ros2 and read back with rosbags and mcap-ros2-support give the
    samples of the JSON log and of 'log summarize'."""
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader

    from mdteleop.rt.logsummary import summarize_log

    for station in ("op", "top"):
        log = tmp_path / f"{station}.mcap"
        out = tmp_path / f"{station}_bag"
        r = CliRunner().invoke(app, ["log", "export", str(log), "--ros2", str(out)])
        assert r.exit_code == 0, r.output
        js = read_mcap(log)
        with AnyReader([out]) as rd:
            got: dict[str, list] = {}
            for conn, t, raw in rd.messages():
                got.setdefault(conn.topic, []).append((t, rd.deserialize(raw, conn.msgtype)))
        bag_mcap = next(out.glob("*.mcap"))
        m2 = {}
        for msg in read_ros2_messages(str(bag_mcap)):
            m2.setdefault(msg.channel.topic, []).append(msg.ros_msg)
        assert {k: len(v) for k, v in m2.items()} == {k: len(v) for k, v in got.items()}
        summ = summarize_log(log)
        events = js["/events"]
        assert [(e.kind, e.text) for _t, e in got["/events"]] == [(e["kind"], e["text"]) for e in events]
        assert [e.kind for e in m2["/events"]] == [e["kind"] for e in events]
        assert sum(summ["event_counts"].values()) == len(got["/events"])
        if station == "op":
            tr = js["/op/trace"]
            assert len(got["/op/master/pose"]) == len(tr) == len(m2["/op/shift"])
            for (t, p), row in zip(got["/op/master/pose"], tr):
                assert t == row["log_time_ns"] and (p.pose.position.x, p.pose.position.z) == (row["xm_x_m"], row["xm_z_m"])
            for s, row in zip(m2["/op/shift"], tr):
                assert _eq(s.sigma, row["sigma_m"]) and _eq(s.model_jump, row["jump_n"])
            for (_t, w), row in zip(got["/op/master/wrench"], tr):
                assert w.wrench.force.z == row["fm_z_n"]
            met = got["/metrics/trial"][-1][1]
            vals = dict(zip(met.names, met.values))
            for k in ("asynchrony_s", "haptic_contact_time_s", "model_jump_n", "shift_at_contact_m"):
                assert vals[k] == summ["metrics"][k]
        else:
            tr = js["/top/trace"]
            assert len(got["/top/slave/pose"]) == len(tr) == len(m2["/top/actuator/wrench"])
            for w, row in zip(m2["/top/actuator/wrench"], tr):
                assert (w.wrench.force.x, w.wrench.force.z) == (row["fs_x_n"], row["fs_z_n"])
            sent = {str(s.cell): s.stiffness for _t, s in got["/model/stiffness"] if s.measured}
            assert sent == summ["stiffness_sent_n_per_m"] and sent
            n_rng = sum(1 for row in js["/top/ranges"] for k, v in row.items() if k.startswith("range_") and v is not None)
            assert sum(len(v) for k, v in got.items() if k.startswith("/top/range_")) == n_rng > 0
        assert len(got["/video/frame"]) == len(js["/video/frame"]) and got.get("/video/image")
        assert bytes(got["/video/image"][0][1].data[:2]) == b"\xff\xd8"  # a JPEG


def _eq(a: float, b) -> bool:
    return (math.isnan(a) and b is None) or a == b


def test_silenced_wrench_holds_within_the_limit_and_needs_a_rearm(cluster, tmp_path, domain_id):
    """The wrench stream stops 0.6 s into the trial for 0.6 s, while the slave approaches: the TOP holds as
    soon as the stream is older than its limit (20 ms), safe-stops 0.2 s later, refuses re-arms while it is
    silent, and after it returns stays stopped until the operator's next re-arm (here the simulated
    operator's --auto-rearm, which retries 2 s after the refused one: the 5 cm/s approach keeps the trial
    going until then)."""
    _ros2_run(cluster, "mdt-dt", sim_extra=("--silence", "wrench:0.6s:0.6s"),
              op_extra=("--auto-rearm", "--duration", "8s", "--velocity", "5cm/s"), op_code=3)
    top = read_mcap(tmp_path / "top.mcap", ["/events", "/top/trace"])
    ev = [(e["log_time_ns"], e["kind"], e["text"], e.get("cause")) for e in top["/events"]]
    # (on a loaded machine a stream can also miss its 20 ms now and then: a short hold that resumes)
    i_stop = next(i for i, e in enumerate(ev) if e[1] == "safe_stop")
    assert ev[i_stop][3] == "robot_stale" and "/robot/wrench" in ev[i_stop][2]
    i_hold = max(i for i, e in enumerate(ev[:i_stop]) if e[1] == "hold")
    t_hold, _, text, cause = ev[i_hold]
    assert cause == "robot_stale"
    age_ms = float(re.search(r"/robot/wrench: no sample for (\d+) ms \(limit 20 ms\)", text).group(1))
    assert 20 <= age_ms <= 20 + 2 + 1e3 * stall_s(cluster, 0.0, 6.0)  # within the limit plus a tick or two
    assert (ev[i_stop][0] - t_hold) * 1e-9 == pytest.approx(0.2, abs=0.03 + stall_s(cluster, 0.0, 6.0))
    refused = [e for e in ev[i_stop:] if e[1] == "arm_refused"]
    i_fresh = next(i for i, e in enumerate(ev) if i > i_stop and e[1] == "robot_fresh")
    assert refused and refused[0][0] < ev[i_fresh][0] and "/robot/wrench" in refused[0][2]
    between = [e[1] for e in ev[i_stop:i_fresh]]
    assert "armed" not in between and "resumed" not in between
    i_armed = next(i for i, e in enumerate(ev) if i > i_fresh and e[1] == "armed")
    assert any(e[1] == "arm_request" for e in ev[i_fresh:i_armed])  # only an explicit request re-arms
    # it holds: the slave (its pose stream is still fresh and logged) stops within the stopping distance of
    # the approach (0.2 m/s over the 20 ms limit and the fake robot's 10 ms command timeout, plus v/w_n of the
    # hold's spring-damper, 3 mm) and then stays there
    tr = [(r["log_time_ns"], r["xs_z_m"]) for r in top["/top/trace"] if t_hold <= r["log_time_ns"] <= ev[i_stop][0]]
    z = [v for _t, v in tr]
    assert z and max(z) - min(z) < 0.2 * 0.03 + 0.2 / 63 + 0.001
    late = [v for t, v in tr if t >= ev[i_stop][0] - 80_000_000]
    assert late and max(late) - min(late) < 0.0005


def test_a_robot_that_never_publishes_is_never_armed(cluster, tmp_path, domain_id):
    """No ros2-sim: the TOP says which topics are silent, serves, and refuses the operator's re-arm naming
    the silent topic; the OP gives up (exit 1)."""
    cfg = tmp_path / "s.toml"
    cfg.write_text('[ros2]\nwait_s = "1 s"\n')
    top, port = cluster.top(*SCENARIO, extra=("--robot", "ros2", "--config", str(cfg)))
    assert "silent after the wait: the TOP refuses to arm" in top.stderr and "/robot/wrench" in top.stderr
    op = cluster.op(port, *SCENARIO, extra=("--connect-timeout", "3s"))
    assert op.wait(60) == 1
    assert "the TOP did not confirm the re-arm" in op.stderr
    top.wait_for(r"re-arm request 1 refused: robot topic /robot/wrench silent \(no sample yet\)", 10)
    assert "armed by operator" not in top.stderr


def test_mujoco_world_over_dds_matches_simulate_world_mujoco(cluster, tmp_path, domain_id):
    """ros2-sim --world mujoco (the arm, wrist sensor and liver in MuJoCo, its tool orientation in the pose)
    behind top --robot ros2 gives the asynchrony of simulate --world mujoco within 10 ms."""
    pytest.importorskip("mujoco", reason="the 'mujoco' extra is not installed")
    out = tmp_path / "sim.json"
    r = CliRunner().invoke(app, ["simulate", "--world", "mujoco", "--method", "mdt", "--delay", "200ms", *SCENARIO,
                                 "--json", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    ref = json.loads(out.read_text())["metrics"]
    net = _ros2_run(cluster, "mdt", sim_extra=("--world", "mujoco"))
    m = net["metrics"]
    t_h = m["haptic_contact_time_s"]
    assert m["asynchrony_s"] == pytest.approx(ref["asynchrony_s"], abs=TOL_S + stall_s(cluster, t_h - 0.3, t_h + 0.3))
    k_ref, k_net = ref["stiffness_estimate_n_per_m"], m["stiffness_estimate_n_per_m"]
    assert set(k_net) == set(k_ref) and all(k_net[c] == pytest.approx(k_ref[c], rel=0.25) for c in k_ref)
    sim_err = next(p for p in cluster.procs if p.name == "ros2-sim").stderr
    assert "publishing the simulated world (mujoco)" in sim_err
