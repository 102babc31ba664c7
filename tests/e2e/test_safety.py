"""Safety with real processes: a killed OP stops the TOP within the watchdog time, keys are
required, 20 % loss degrades without a crash."""

from __future__ import annotations

import os
import subprocess
import time

import pytest

from mdteleop.net.mcaplog import is_complete, read_mcap

from .harness import CLI, LOOPBACK, capped, stall_s

WATCHDOG_S = 0.020
STOP_S = 0.200
GAP_CAP_S = 0.05  # the watchdog checks widen by the TOP loop's measured gaps up to this (stop_s / 4), else skip


def _top_gaps_s(path, t0_ns: int, t1_ns: int) -> float:
    """Stalls of the TOP loop between two wall-clock times (gaps > 2 ms between ticks) [s]."""
    times = [r["log_time_ns"] for r in read_mcap(path, ["/top/trace"])["/top/trace"]]
    return sum((min(b, t1_ns) - max(a, t0_ns)) * 1e-9 for a, b in zip(times, times[1:])
               if b > t0_ns and a < t1_ns and b - a > 2_000_000)


def test_killing_the_op_holds_then_stops_the_top_within_the_watchdog(cluster):
    top, port = cluster.top("--fps", "1000")
    op = cluster.op(port, "--fps", "1000", "--velocity", "3cm/s")  # direct link; a slow approach of 3 s
    top.wait_for(r"armed by operator request 1", 30)
    time.sleep(1.5)  # the simulated operator is approaching
    t_kill = time.time_ns()
    op.p.kill()
    t_killed = time.time_ns()  # this process can be descheduled between the two: the kill lies in [t_kill, t_killed]
    assert op.wait(5) == -9
    assert top.wait(15) == 0, top.stderr  # --once: session lost, safe stop, exit 0
    events = read_mcap(cluster.tmp / "top.mcap", ["/events"])["/events"]
    after = [e for e in events if e["log_time_ns"] > t_kill]
    hold = next(e for e in after if e["kind"] == "hold")
    stop = next(e for e in after if e["kind"] == "safe_stop")
    assert [e["kind"] for e in events].count("armed") == 1  # never re-armed by itself
    assert not any(e["kind"] in ("armed", "resumed") for e in after)
    # the station's own clock: hold after the watchdog time, safe stop stop_s later (give or take a
    # tick, and the ticks the loop skipped during stalls of the machine)
    log = cluster.tmp / "top.mcap"
    for e, limit in ((hold, WATCHDOG_S), (stop, WATCHDOG_S + STOP_S)):
        last_cmd_ns = e["log_time_ns"] - int(e["since_last_command_s"] * 1e9)
        gaps = capped(_top_gaps_s(log, last_cmd_ns, e["log_time_ns"]), GAP_CAP_S, e["kind"])
        assert limit <= e["since_last_command_s"] <= limit + 0.003 + gaps
    # wall clock from the kill, allowing for the last command in flight and measured loop stalls
    slack = 0.010 + capped(_top_gaps_s(log, t_killed, hold["log_time_ns"]), GAP_CAP_S, "hold after the kill")
    assert (hold["log_time_ns"] - t_killed) * 1e-9 <= WATCHDOG_S + slack
    assert (stop["log_time_ns"] - t_killed) * 1e-9 <= WATCHDOG_S + STOP_S + slack + capped(
        _top_gaps_s(log, hold["log_time_ns"], stop["log_time_ns"]), GAP_CAP_S, "safe stop after the hold")
    assert "peer_lost" in [e["kind"] for e in after]
    final = read_mcap(cluster.tmp / "top.mcap", ["/metrics"])["/metrics"][-1]
    assert final["status"] == 2 and final["rt_holds"] >= 1 and final["rt_safe_stops"] == 1
    # the killed OP's log writer still finished its file
    assert is_complete(cluster.tmp / "op.mcap")
    assert "/op/trace" in read_mcap(cluster.tmp / "op.mcap", ["/op/trace"])


@pytest.mark.parametrize("station", ["top", "op"])
def test_no_key_or_bad_key_refuses_to_start(tmp_path, station):
    addr = ("--listen", f"{LOOPBACK}:0") if station == "top" else ("--connect", f"{LOOPBACK}:9")
    r = subprocess.run(CLI + [station, *addr], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("error: --key PATH is required") and r.stderr.count("\n") == 1
    bad = tmp_path / "bad.key"
    bad.write_text("mdteleop-key-v1:" + "ab" * 32 + "\n")
    os.chmod(bad, 0o644)  # readable by others: refused
    r = subprocess.run(CLI + [station, *addr, "--key", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "has mode 0644" in r.stderr and r.stderr.count("\n") == 1
    os.chmod(bad, 0o600)
    bad.write_text("not a key\n")
    r = subprocess.run(CLI + [station, *addr, "--key", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "expected 'mdteleop-key-v1:" in r.stderr


@pytest.mark.slow
def test_twenty_percent_loss_degrades_never_crashes(cluster):
    flags = ("--method", "mdt-dt", "--fps", "1000")
    top, port = cluster.top(*flags)
    relay, rport = cluster.relay(port, "--delay", "200ms", "--loss", "20%", "--seed", "7", "--duration", "60")
    op = cluster.op(rport, *flags)
    assert op.wait(60) == 0, op.stderr
    assert top.wait(20) == 0, top.stderr
    relay.stop()
    res = cluster.result()
    m = res["metrics"]
    tele = m["packets"]["telemetry"]
    assert tele["lost"] / tele["sent"] == pytest.approx(0.2, abs=0.04)
    assert m["packets"]["video"]["lost"] / m["packets"]["video"]["sent"] == pytest.approx(0.2, abs=0.04)
    assert res["runtime"]["completed"] is True
    assert m["haptic_contact_time_s"] is not None and m["visual_contact_time_s"] is not None
    t_h, t_v = m["haptic_contact_time_s"], m["visual_contact_time_s"]
    stall = capped(stall_s(cluster, min(t_h, t_v) - 0.6, max(t_h, t_v) + 0.05), 0.05, "asynchrony")
    assert m["asynchrony_s"] == pytest.approx(-0.055, abs=0.04 + stall)  # still MDT-DT's, degraded by the holes
    # the estimate comes from the TOP's own force and position data, which loss on the network does not
    # touch, and the repeats bring it through: 0.0-0.3 % off the true 25 N/cm over 8 relay seeds (and at
    # most 0.5 % in the simulator with 20 % loss over 8 seeds)
    assert m["stiffness_estimate_n_per_m"]["0"] == pytest.approx(2500.0, rel=0.03)
    assert "forward  received" in relay.stderr and "lost" in relay.stderr
    fwd = next(line for line in relay.stderr.splitlines() if line.startswith("forward")).split()
    received, lost, sent = int(fwd[2]), int(fwd[4]), int(fwd[10])
    assert lost / received == pytest.approx(0.2, abs=0.03)
    final = read_mcap(cluster.tmp / "top.mcap", ["/metrics"])["/metrics"][-1]
    assert final["endpoint_received"] == pytest.approx(sent, abs=3)  # every datagram that got through was accepted
    assert final["rx_bad"] == 0 and final["endpoint_rejected_bad_tag"] == 0 and final["rx_stale"] == 0
