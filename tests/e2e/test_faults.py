"""Faults injected into real processes on loopback (top + relay 200 ms + op):

* the TOP process stopped (SIGSTOP ... SIGCONT) for 0.05 s, 0.3 s and 2 s while the slave
  presses on the object: a gap longer than the watchdog holds, one longer than watchdog +
  stop time is a safe stop at the first tick after it that only an explicit re-arm ends;
  the commands the socket queued meanwhile are never taken as fresh, the reference restarts
  from the slave, and the contact force never exceeds its value before the stall by 10 %;
* the TOP or the relay killed mid-trial: the OP aborts the trial within the link's timeout
  and exits 3 with ``valid: false`` and the reason in its JSON.

Wall clock: the test measures the stall it injected (and any other) from the TOP's own trace
and skips, saying why, when the machine made it something else than intended."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from mdteleop.net.mcaplog import read_mcap

from .harness import Cluster

WATCHDOG_S = 0.020
STOP_S = 0.200
V_MAX = 1.0  # [m/s] the session's reference velocity limit (TopConfig default)
DT = 0.001
PEER_TIMEOUT_S = 1.0

# a slow approach (2 cm/s, the issue's) and a long press: contact after the 0.5 s idle and the
# 10 cm approach, at about 5.5 s of trial time, then a steady 2.5 N for most of the 3 s press
SCENARIO_TOML = """
[operator]
velocity_m_per_s = "2 cm/s"
press_time_s = "3 s"
"""
STALL_AFTER_CONTACT_S = 1.0  # after the TOP reported the contact: the force is steady at 2.5 N by then


def _start(cluster: Cluster, op_extra: tuple[str, ...] = ()):
    cfg = cluster.tmp / "scenario.toml"
    cfg.write_text(SCENARIO_TOML)
    top, port = cluster.top()  # no scenario flags: the TOP takes the session the OP proposes
    relay, rport = cluster.relay(port, "--delay", "200ms", "--duration", "120")
    op = cluster.op(rport, "--config", str(cfg), extra=op_extra)
    top.wait_for(r"armed by operator request 1", 60)
    return top, relay, op, time.monotonic()


def _wait_press(top) -> None:
    top.wait_for(r"top: slave in contact", 60)
    time.sleep(STALL_AFTER_CONTACT_S)


def _trace(cluster: Cluster) -> dict[str, np.ndarray]:
    rows = read_mcap(cluster.tmp / "top.mcap", ["/top/trace"])["/top/trace"]
    keys = ("t_s", "status", "fn_meas_n", "gap_s", "ref_valid")
    out = {k: np.array([r[k] for r in rows], dtype=float) for k in keys}
    out["log_time_ns"] = np.array([r["log_time_ns"] for r in rows], dtype=np.int64)
    out["xs"] = np.array([[r["xs_x_m"], r["xs_y_m"], r["xs_z_m"]] for r in rows])
    out["ref"] = np.array([[r["ref_x_m"], r["ref_y_m"], r["ref_z_m"]] for r in rows])
    return out


def _events(cluster: Cluster) -> list[dict]:
    return read_mcap(cluster.tmp / "top.mcap", ["/events"])["/events"]


def _stall_run(cluster: Cluster, stall_s: float, lo_s: float, hi_s: float):
    top, relay, op, t_armed = _start(cluster)
    _wait_press(top)
    os.kill(top.p.pid, signal.SIGSTOP)
    time.sleep(stall_s)
    os.kill(top.p.pid, signal.SIGCONT)
    rc = op.wait(60)
    assert top.wait(30) == 0, top.stderr  # --once: the session is over and the robot in safe stop
    relay.stop()
    tr = _trace(cluster)
    i = int(np.argmax(tr["gap_s"]))  # the first tick after the injected stall
    gap = float(tr["gap_s"][i])
    if not lo_s <= gap <= hi_s:
        pytest.skip(f"the injected stall measured {gap:.3f} s in the TOP's trace, outside {lo_s}-{hi_s} s (loaded machine)")
    others = np.delete(tr["gap_s"], i)
    if others.max() > 0.1:
        pytest.skip(f"the machine stalled the TOP for {others.max():.3f} s besides the injected stall")
    pre = tr["fn_meas_n"][max(0, i - 300):i]
    if np.median(pre) < 1.5 or tr["status"][i - 1] != 0:
        pytest.skip(f"the stall did not fall in the steady press (contact force {np.median(pre):.2f} N before it, "
                    f"status {tr['status'][i - 1]:g}: the simulated operator was slowed by a loaded machine)")
    return rc, tr, i, gap


def _check_no_force_rise_no_jump(tr, i):
    """The contact force after the stall never exceeds its value before it by 10 %; the reference restarts
    from the slave and moves at most v_max per tick."""
    pre = float(tr["fn_meas_n"][max(0, i - 300):i].max())
    post = float(tr["fn_meas_n"][i:].max())
    assert post <= 1.1 * pre, (pre, post)
    run = np.flatnonzero((tr["status"] == 0) & (tr["ref_valid"] == 1) & (np.arange(len(tr["status"])) >= i))
    if len(run):
        first = run[0]
        assert np.linalg.norm(tr["ref"][first] - tr["xs"][first]) <= V_MAX * DT * 1.001 + 1e-9  # from where the slave is
        seg = run[np.diff(np.r_[run, -1]) == 1]  # consecutive running ticks
        steps = np.linalg.norm(tr["ref"][seg + 1] - tr["ref"][seg], axis=1)
        assert steps.max() <= V_MAX * DT * 1.001 + 1e-9


def test_a_short_stall_holds_and_resumes_without_a_stop(cluster):
    rc, tr, i, gap = _stall_run(cluster, 0.05, WATCHDOG_S, STOP_S)
    ev = _events(cluster)
    after = [e for e in ev if e["log_time_ns"] >= tr["log_time_ns"][i] - 1_000_000]
    assert not any(e["kind"] == "safe_stop" for e in ev)
    stall = next(e for e in after if e["kind"] in ("stall", "hold"))
    assert abs(stall["log_time_ns"] - int(tr["log_time_ns"][i])) < 3_000_000  # reported at the first tick after the gap
    end = next(e["log_time_ns"] for e in ev if e["kind"] in ("session_end_stop", "bye", "peer_lost"))
    assert (tr["status"][i + 50:][tr["log_time_ns"][i + 50:] < end] == 0).all()  # running to the end of the session
    _check_no_force_rise_no_jump(tr, i)
    res = cluster.result()
    assert rc == 0, cluster.procs[-1].stderr
    assert res["runtime"]["valid"] is True and res["runtime"]["invalid_reason"] is None
    final = read_mcap(cluster.tmp / "top.mcap", ["/metrics"])["/metrics"][-1]
    assert final["rt_stalls"] >= 1 and final["rt_safe_stops"] == 0


@pytest.mark.parametrize("stall_s,lo_s,hi_s", [(0.3, WATCHDOG_S + STOP_S, 0.8), pytest.param(2.0, 1.5, 3.0, marks=pytest.mark.slow)],
                         ids=["0.3s", "2s"])
def test_a_long_stall_is_a_safe_stop_that_needs_a_rearm(cluster, stall_s, lo_s, hi_s):
    rc, tr, i, gap = _stall_run(cluster, stall_s, lo_s, hi_s)
    ev = _events(cluster)
    stop = next(e for e in ev if e["kind"] == "safe_stop")
    assert stop["cause"] == "stall" and stop["since_last_command_s"] == pytest.approx(gap, abs=0.002)
    # at the first tick after the gap: the documented time (a stopped process cannot brake before)
    assert abs(stop["log_time_ns"] - int(tr["log_time_ns"][i])) < 3_000_000
    assert tr["status"][i] == 2 and (tr["status"][i:] == 2).all()  # never resumed by itself
    assert not any(e["kind"] in ("armed", "resumed") and e["log_time_ns"] > stop["log_time_ns"] for e in ev)
    _check_no_force_rise_no_jump(tr, i)
    assert rc == 3
    res = cluster.result()
    assert res["runtime"]["valid"] is False
    reason = res["runtime"]["invalid_reason"]
    if stall_s < PEER_TIMEOUT_S:  # the OP sees the stop in the telemetry that follows
        assert "safe stop" in reason
    else:  # the link was silent longer than the OP's peer timeout: the OP aborted the trial
        assert "the link to the TOP was lost" in reason and res["runtime"]["phase"] == "aborted"


@pytest.mark.slow
def test_after_a_stall_stop_only_an_operator_rearm_resumes(cluster):
    """With --auto-rearm (the simulated operator's re-arm action) the TOP resumes after the stall's
    safe stop, and only on a new ARM request: the reference starts where the slave is."""
    top, relay, op, t_armed = _start(cluster, op_extra=("--auto-rearm",))
    _wait_press(top)
    os.kill(top.p.pid, signal.SIGSTOP)
    time.sleep(0.3)
    os.kill(top.p.pid, signal.SIGCONT)
    assert op.wait(60) == 3, op.stderr  # still invalid: the TOP stopped during the trial
    assert top.wait(30) == 0
    relay.stop()
    tr = _trace(cluster)
    i = int(np.argmax(tr["gap_s"]))
    if not 0.22 <= tr["gap_s"][i] <= 0.8:
        pytest.skip(f"the injected stall measured {tr['gap_s'][i]:.3f} s (loaded machine)")
    ev = _events(cluster)
    stop = next(e for e in ev if e["kind"] == "safe_stop")
    later = [e for e in ev if e["log_time_ns"] > stop["log_time_ns"]]
    kinds = [e["kind"] for e in later]
    assert "armed" in kinds and "arm_request" in kinds[: kinds.index("armed")]
    req = next(e for e in later if e["kind"] == "arm_request")
    assert req["request_id"] >= 2  # a new request, not the one that armed the trial
    armed_at = next(e["log_time_ns"] for e in later if e["kind"] == "armed")
    k = int(np.searchsorted(tr["log_time_ns"], armed_at))
    run = np.flatnonzero((tr["status"] == 0) & (np.arange(len(tr["status"])) >= k - 2))
    assert np.linalg.norm(tr["ref"][run[0]] - tr["xs"][run[0]]) <= V_MAX * DT * 1.001 + 1e-9


@pytest.mark.parametrize("victim", ["top", pytest.param("relay", marks=pytest.mark.slow)])
def test_a_lost_top_invalidates_the_trial(cluster, victim):
    top, relay, op, t_armed = _start(cluster)
    time.sleep(max(0.0, 1.5 - (time.monotonic() - t_armed)))
    t_kill = time.monotonic()
    (top if victim == "top" else relay).p.kill()
    rc = op.wait(30)
    took = time.monotonic() - t_kill
    assert rc == 3, op.stderr
    assert took < PEER_TIMEOUT_S + 5.0  # the trial ends at the peer timeout, not at its 20 s maximum
    res = cluster.result()
    rt = res["runtime"]
    assert rt["valid"] is False and rt["completed"] is False and rt["phase"] == "aborted"
    assert "the link to the TOP was lost" in rt["invalid_reason"]
    assert "TRIAL INVALID" in op.stderr
    if victim == "relay":  # the TOP, cut off, holds and then stops by its watchdog
        assert top.wait(30) == 0
        kinds = [e["kind"] for e in _events(cluster)]
        assert "hold" in kinds and "safe_stop" in kinds
