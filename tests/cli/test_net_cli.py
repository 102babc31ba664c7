"""Command-line contract of the networked runtime: keygen, top, op, relay, log summarize.
Bad input exits with status 2 and one line ``error: ...`` naming the bad value, before any
socket is opened or any log written."""

from __future__ import annotations

import json
import os
import stat
import time

import pytest
from typer.testing import CliRunner

from mdteleop.cli.main import app
from mdteleop.config import Scenario
from mdteleop.net.mcaplog import McapLogger
from mdteleop.net.protocol import load_key
from mdteleop.rt.common import Reporter
from mdteleop.sim.runner import run_trial

runner = CliRunner()


@pytest.fixture
def key(tmp_path):
    p = tmp_path / "k.key"
    r = runner.invoke(app, ["keygen", str(p)])
    assert r.exit_code == 0, r.output
    return p


def one_line_error(r, needle: str) -> None:
    assert r.exit_code == 2, (r.exit_code, r.stdout, r.stderr)
    assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1, r.stderr
    assert needle in r.stderr, r.stderr


def test_keygen_writes_a_0600_key_and_refuses_to_overwrite(tmp_path, key):
    assert stat.S_IMODE(os.stat(key).st_mode) == 0o600 and len(load_key(key)) == 32
    first = key.read_bytes()
    one_line_error(runner.invoke(app, ["keygen", str(key)]), "already exists")
    assert key.read_bytes() == first
    r = runner.invoke(app, ["keygen", str(key), "--force"])
    assert r.exit_code == 0 and key.read_bytes() != first and "fingerprint" in r.stdout
    one_line_error(runner.invoke(app, ["keygen", str(tmp_path / "no" / "dir" / "k.key")]), "cannot write key file")


@pytest.mark.parametrize("station", ["top", "op"])
def test_key_is_required_and_checked(tmp_path, key, station):
    addr = ["--listen", "127.0.0.1:0"] if station == "top" else ["--connect", "127.0.0.1:9"]
    one_line_error(runner.invoke(app, [station, *addr]), "--key PATH is required")
    one_line_error(runner.invoke(app, [station, *addr, "--key", str(tmp_path / "missing")]), "cannot read")
    os.chmod(key, 0o640)
    one_line_error(runner.invoke(app, [station, *addr, "--key", str(key)]), "has mode 0640")


@pytest.mark.parametrize("args, needle", [
    (["top", "--key", "K"], "--listen HOST:PORT is required"),
    (["top", "--key", "K", "--listen", "127.0.0.1"], "is not HOST:PORT"),
    (["top", "--key", "K", "--listen", "127.0.0.1:70000"], "not in 0..65535"),
    (["top", "--key", "K", "--listen", "127.0.0.1:0", "--duration", "soon"], "--duration"),
    (["top", "--key", "K", "--listen", "127.0.0.1:0", "--duration", "-1s"], "must be > 0"),
    (["top", "--key", "K", "--listen", "127.0.0.1:0", "--robot", "kuka"], "robot 'kuka' is not one of sim"),
    (["top", "--key", "K", "--listen", "127.0.0.1:0", "--method", "xyz"], "op.method"),
    (["top", "--key", "K", "--listen", "127.0.0.1:0", "--stiffness", "5 apples"], "--stiffness"),
    (["op", "--key", "K"], "--connect HOST:PORT is required"),
    (["op", "--key", "K", "--connect", "127.0.0.1:9", "--device", "phantom"], "device 'phantom' is not one of"),
    (["op", "--key", "K", "--connect", "127.0.0.1:9", "--velocity", "fast"], "--velocity"),
    (["op", "--key", "K", "--connect", "127.0.0.1:9", "--rate", "50 Hz"], "rate_hz"),
    (["op", "--key", "K", "--connect", "127.0.0.1:9", "--log-rate", "0"], "--log-rate"),
    (["relay", "--to", "127.0.0.1:9"], "--listen HOST:PORT is required"),
    (["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--delay", "200ms", "--delay-forward", "1ms"],
     "exclude each other"),
    (["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--loss", "150%"], "loss"),
    (["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--delay-forward", "2min"], "not in 0..60 s"),
])
def test_bad_input_is_one_line_exit_2(key, args, needle):
    args = [str(key) if a == "K" else a for a in args]
    policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    one_line_error(runner.invoke(app, args), needle)
    if policy is not None:  # a command that asked for SCHED_FIFO gave it back on the error path
        after = os.sched_getscheduler(0)
        if after != policy:  # put it back, so that no other test runs under SCHED_FIFO
            os.sched_setscheduler(0, policy, os.sched_param(0))
        assert after == policy


def test_relay_asks_for_a_priority_below_the_stations(monkeypatch):
    """On one machine a station's wake-up must preempt the relay (equal FIFO priorities do not)."""
    from mdteleop.net.relay import RELAY_PRIORITY
    from mdteleop.rt import loop

    asked = []
    monkeypatch.setattr(loop, "try_realtime", lambda priority=loop.STATION_PRIORITY: asked.append(priority))
    # a bad --loss is refused by the relay itself, after it asked for its scheduling
    one_line_error(runner.invoke(app, ["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--loss", "1.5"]), "loss")
    assert asked == [RELAY_PRIORITY]
    assert 0 < RELAY_PRIORITY < loop.STATION_PRIORITY


def test_missing_vendor_library_is_bad_input(key, monkeypatch):
    import sys

    for mod in ("forcedimension_core", "forcedimension_core.dhd"):
        monkeypatch.setitem(sys.modules, mod, None)
    r = runner.invoke(app, ["op", "--key", str(key), "--connect", "127.0.0.1:9", "--device", "forcedimension"])
    one_line_error(r, "pip install forcedimension-core")


def test_existing_log_is_refused_and_kept(tmp_path, key):
    log = tmp_path / "top.mcap"
    log.write_bytes(b"previous run")
    r = runner.invoke(app, ["top", "--key", str(key), "--listen", "127.0.0.1:0", "--log", str(log)])
    one_line_error(r, "already exists")
    assert log.read_bytes() == b"previous run"


def test_bind_failure_is_bad_input_and_leaves_no_log(tmp_path, key):
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        port = s.getsockname()[1]
        log = tmp_path / "t.mcap"
        r = runner.invoke(app, ["top", "--key", str(key), "--listen", f"127.0.0.1:{port}", "--log", str(log)])
        one_line_error(r, f"cannot bind UDP socket to 127.0.0.1:{port}")
        assert not log.exists()
    finally:
        s.close()


def test_relay_runs_for_a_duration_and_prints_its_counters():
    r = runner.invoke(app, ["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--delay", "200ms", "--jitter", "5ms",
                            "--loss", "1%", "--duplicate", "0.1%", "--reorder", "--seed", "3", "--duration", "0.2s",
                            "--no-realtime"])
    assert r.exit_code == 0, r.stderr
    assert "forward 100 ms  backward 100 ms  jitter 5 ms  loss 0.01  duplicate 0.001  reorder on  seed 3" in r.stderr
    assert "forward  received 0" in r.stderr and "backward received 0" in r.stderr


def test_top_serves_for_a_duration_and_writes_a_summarizable_log(tmp_path, key):
    log = tmp_path / "top.mcap"
    t0 = time.monotonic()
    r = runner.invoke(app, ["top", "--key", str(key), "--listen", "127.0.0.1:0", "--log", str(log), "--duration", "0.5s",
                            "--no-realtime"])
    assert r.exit_code == 0, r.stderr
    assert time.monotonic() - t0 < 30
    assert "listening on 127.0.0.1:" in r.stderr and "1000 Hz:" in r.stderr and "status_name=stopped" in r.stderr
    s = runner.invoke(app, ["log", "summarize", str(log)])
    assert s.exit_code == 0, s.stderr
    assert "station top" in s.stdout and "complete" in s.stdout and "loop (final statistics): 1000 Hz" in s.stdout
    assert "counters (final counters (/metrics))" in s.stdout and "rx_commands=0" in s.stdout
    j = runner.invoke(app, ["log", "summarize", str(log), "--json"])
    d = json.loads(j.stdout)
    assert d["station"] == "top" and d["complete"] is True and d["loop"]["ticks"] > 100
    assert d["counters"]["status"] == 2  # never armed: safe stop


def test_summarize_an_op_log_recomputes_metrics_from_the_trace_when_cut_short(tmp_path):
    """An OP log without its final result (as after a kill): metrics from the per-tick trace."""
    from mdteleop.rt.op import OpRuntime
    from mdteleop.rt.top import TopRuntime

    sc = Scenario.model_validate({"world": {"fps": 1000}, "op": {"method": "mmt"}})
    psk = bytes(range(32))
    path = tmp_path / "op.mcap"
    log = McapLogger(path, station="op", metadata={"scenario": json.dumps(sc.model_dump(mode="json"))})
    quiet = open(os.devnull, "w")  # noqa: SIM115
    top = TopRuntime(sc, psk, "127.0.0.1:0", reporter=Reporter("top", None, stream=quiet))
    op = OpRuntime(sc, psk, top.address, log=log, reporter=Reporter("op", log, stream=quiet))
    try:
        t, k = 0.0, 0
        while k < 2000:  # both stations in one loop, direct link: about 1.8 s of trial, past the contact
            top.tick(t, k)
            time.sleep(0.0001)
            op.tick(t, k)
            t += 1e-3
            k += 1
    finally:
        op.close()
        top.close()
        log.close()
        quiet.close()
    s = runner.invoke(app, ["log", "summarize", str(path), "--json"])
    assert s.exit_code == 0, s.stderr
    d = json.loads(s.stdout)
    assert d["station"] == "op" and d["metrics_source"].startswith("recomputed from /op/trace")
    m = d["metrics"]
    sim = run_trial(sc.model_copy(update={"network": sc.network.model_copy(update={"delay_s": 0.001})})).metrics
    assert m["haptic_contact_time_s"] == pytest.approx(sim["haptic_contact_time_s"], abs=0.02)  # simulate's
    assert abs(m["asynchrony_s"]) < 0.01 and m["duration_s"] > 1.5  # direct link: Td ~ 1 ms
    assert "trial_start" in d["event_counts"]
    text = runner.invoke(app, ["log", "summarize", str(path)]).stdout
    assert "metrics (recomputed from /op/trace" in text and "asynchrony_s" in text


@pytest.mark.parametrize("content, needle", [(None, "does not exist"), (b"not an mcap file", "is not an MCAP file")])
def test_summarize_bad_file(tmp_path, content, needle):
    p = tmp_path / "x.mcap"
    if content is not None:
        p.write_bytes(content)
    one_line_error(runner.invoke(app, ["log", "summarize", str(p)]), needle)


def test_op_json_is_checked_before_the_trial_and_never_overwritten_silently(tmp_path, key):
    """Nothing listens on the --connect port: every one of these must fail before connecting."""
    op = ["op", "--key", str(key), "--connect", "127.0.0.1:9", "--connect-timeout", "0.2s"]
    old = tmp_path / "op.json"
    old.write_text('{"previous": "trial"}\n')
    one_line_error(runner.invoke(app, [*op, "--json", str(old)]), "exists (pass --force")
    assert old.read_text() == '{"previous": "trial"}\n'
    one_line_error(runner.invoke(app, [*op, "--json", str(tmp_path)]), "is a directory")
    one_line_error(runner.invoke(app, [*op, "--json", str(old / "x.json")]), "is not a directory")
    one_line_error(runner.invoke(app, [*op, "--json", str(tmp_path / "a.mcap"), "--log", str(tmp_path / "a.mcap")]),
                   "name the same file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.key", "op.json"]  # no log, no probe left
    # with --force the check passes and the run goes on (here: to the connect time-out, exit 1)
    r = runner.invoke(app, [*op, "--json", str(old), "--force", "--quiet"])
    assert r.exit_code == 1, r.stderr


def test_op_without_a_top_ends_with_one_line_that_says_what_to_check(key):
    """Nothing listens there (or the TOP has another key, which looks the same from the OP):
    one error line naming the address and the key, no loop statistics of a run that never
    started."""
    r = runner.invoke(app, ["op", "--key", str(key), "--connect", "127.0.0.1:9", "--connect-timeout", "0.2s", "--quiet"])
    assert r.exit_code == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error:" in ln]
    assert len(errors) == 1 and "127.0.0.1:9" in errors[0] and "same key file" in errors[0]
    assert not any("ticks" in ln for ln in lines)


def test_summarize_and_keygen_name_a_directory(tmp_path):
    one_line_error(runner.invoke(app, ["log", "summarize", str(tmp_path)]), "is a directory")
    one_line_error(runner.invoke(app, ["keygen", str(tmp_path)]), "is a directory")
