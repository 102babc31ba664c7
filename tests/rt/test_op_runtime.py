"""The OP runtime driven tick by tick in-process against a scripted TOP on loopback: connect and
arm, re-arm only on an operator action, the operator told about a stale link and a safe stop,
the force clamped to the device maximum, device faults, refused configuration, timeouts."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.core.messages import PlaneUpdate, StiffnessUpdate
from mdteleop.rt import op as OPR
from mdteleop.rt.common import Reporter
from mdteleop.rt.devices import HapticDevice
from mdteleop.rt.op import OpRuntime
from mdteleop.stations import top as TOPS

from .peers import KEY, LOOPBACK, FixedDevice, ScriptedTop

DT = 1e-3


class Harness:
    def __init__(self, sc: Scenario | None = None, device: HapticDevice | None = None, top_pinned: dict | None = None,
                 **kw) -> None:
        self.sc = sc or Scenario()
        self.events: list[str] = []
        rep = Reporter("op", None, stream=open(os.devnull, "w"))
        orig = rep.event

        def record(kind, text, **extra):
            self.events.append(kind)
            orig(kind, text, **extra)

        rep.event = record
        self.top = ScriptedTop(self.sc, pinned=top_pinned)
        self.device = device
        self.op = OpRuntime(self.sc, KEY, self.top.ep.address, device=device, reporter=rep, **kw)
        self.t = 0.0
        self.k = 0

    def tick(self, n: int = 1) -> bool:
        keep = True
        for _ in range(n):
            self.top.service(self.t)
            time.sleep(0.0002)
            keep = self.op.tick(self.t, self.k)
            self.t += DT
            self.k += 1
            if not keep:
                break
        return keep

    def until(self, cond, limit: int = 3000) -> None:
        for _ in range(limit):
            if cond():
                return
            self.tick()
        assert cond()

    def close(self) -> None:
        self.top.close()
        self.op.close()


@pytest.fixture
def dev():
    return FixedDevice()


@pytest.fixture
def h(dev):
    hh = Harness(device=dev)
    yield hh
    hh.close()


def test_connect_arm_and_start_the_trial(h):
    assert h.op.phase == OPR.PH_CONNECTING
    h.until(lambda: h.op.phase == OPR.PH_RUNNING)
    assert h.top.arms == [1]  # one explicit request (repeats share its id)
    assert any(c[M.C_ARM] != 0 for c in h.top.cmds)
    assert "armed" in h.events and "trial_start" in h.events
    h.tick(300)  # the arm flag is cleared once the TOP confirmed
    assert h.top.cmds[-1][M.C_ARM] == 0 and h.op.station.st[0]["arm_request"] == 0


def test_safe_stop_is_reported_and_never_rearmed_automatically(h):
    h.until(lambda: h.op.phase == OPR.PH_RUNNING)
    h.tick(300)
    h.top.status = TOPS.TOP_STOPPED
    h.tick(600)
    assert "top_stopped" in h.events
    assert h.top.arms == [1] and h.op.arm_requests == 1  # no request without an operator action
    assert all(c[M.C_ARM] == 0 for c in h.top.cmds[-300:])
    h.device.press = True  # the operator presses the device button
    h.until(lambda: h.top.status == TOPS.TOP_RUNNING, 500)
    assert h.top.arms[-1] == 2 and h.op.arm_requests == 2
    # re-armed or not, a trial with a safe stop in it is not a valid trial of the scenario
    assert len(h.op.top_stops_in_trial) == 1 and 0.25 < h.op.top_stops_in_trial[0] < 0.35
    assert h.op.valid is False


def test_auto_rearm_is_an_explicit_option():
    d = FixedDevice()
    hh = Harness(device=d, auto_rearm=True)
    try:
        hh.until(lambda: hh.op.phase == OPR.PH_RUNNING)
        hh.tick(300)
        hh.top.status = TOPS.TOP_STOPPED
        hh.until(lambda: hh.top.status == TOPS.TOP_RUNNING, 1500)
        assert hh.op.arm_requests == 2 and "top_stopped" in hh.events
    finally:
        hh.close()


def test_stale_link_ramps_the_force_to_zero_and_tells_the_operator():
    sc = Scenario()
    d = FixedDevice(x=(0.0, 0.0, -0.002))  # 2 mm into the plane: a force to ramp down
    hh = Harness(sc, device=d)
    try:
        hh.until(lambda: hh.op.phase == OPR.PH_RUNNING)
        hh.top.send(PlaneUpdate(1, hh.t, (0.0, 0.0, 1.0), 0.0, 0.0).to_row())
        hh.tick(300)
        f_live = np.linalg.norm(d.forces[-1])
        assert f_live == pytest.approx(500.0 * 0.002, rel=0.05)  # k_init x penetration
        hh.top.talk = False  # telemetry stops
        hh.tick(int(sc.op.stale_s / DT) + 20)
        assert "link_stale" in hh.events and d.displays[-1].link_stale
        hh.tick(int(sc.op.ramp_s / DT) + 5)
        assert np.linalg.norm(d.forces[-1]) == 0.0
        gains = [np.linalg.norm(f) / f_live for f in d.forces[-int(sc.op.ramp_s / DT) - 5:]]
        assert np.all(np.diff(gains) <= 1e-12)  # a ramp, monotonically down, not a step up
        hh.top.talk = True
        hh.tick(50)
        assert "link_fresh" in hh.events
    finally:
        hh.close()


def test_the_end_of_the_run_turns_the_force_off_before_anything_else():
    """However the loop ends, the last rendered force does not stay on the hand while the
    reports are written: shutdown() turns it off first (once)."""
    d = FixedDevice(x=(0.0, 0.0, -0.002))  # in contact: a force is being rendered
    hh = Harness(device=d)
    try:
        hh.until(lambda: hh.op.phase == OPR.PH_RUNNING)
        hh.top.send(PlaneUpdate(1, hh.t, (0.0, 0.0, 1.0), 0.0, 0.0).to_row())
        hh.tick(300)
        assert np.linalg.norm(d.forces[-1]) > 0.5
        hh.op.shutdown()
        hh.op.shutdown()
        assert d.forces[-1] == (0.0, 0.0, 0.0) and d.off_calls == 1
    finally:
        hh.close()


def test_force_clamped_to_the_device_maximum():
    d = FixedDevice(x=(0.0, 0.0, -0.05), f_max=10.0)
    hh = Harness(device=d)
    try:
        hh.until(lambda: hh.op.phase == OPR.PH_RUNNING)
        hh.top.send(np.stack([PlaneUpdate(1, hh.t, (0.0, 0.0, 1.0), 0.0, 0.0).to_row(),
                              StiffnessUpdate(2, hh.t, 0, 1e5, 0.01, True, hh.t).to_row()]))
        hh.tick(400)  # link gain fully up
        f = np.linalg.norm(np.array(d.forces), axis=1)
        assert f.max() == pytest.approx(10.0, rel=1e-9) and np.all(f <= 10.0 * (1 + 1e-12))
    finally:
        hh.close()


def test_device_fault_sends_no_nan_and_renders_no_force():
    d = FixedDevice(x=(0.0, 0.0, math.nan))
    hh = Harness(device=d)
    try:
        hh.tick(300)
        assert "device_fault" in hh.events and hh.op.device_faults >= 299
        assert all(np.all(np.isfinite(c)) for c in hh.top.cmds)
        assert hh.op.rows_non_finite >= 299 and not hh.top.cmds  # every command held NaN: none sent
        assert np.all(np.isfinite(d.forces)) and np.abs(d.forces).max() == 0.0
    finally:
        hh.close()


def test_refused_configuration_fails_with_exit_code_2():
    hh = Harness(device=FixedDevice(), top_pinned={"op.method": "mmt"})  # a TOP started with --method mmt
    try:
        for _ in range(2000):
            if not hh.tick():
                break
        assert hh.op.phase == OPR.PH_FAILED and hh.op.fail_code == 2
        assert hh.op.fail_reason == "peer refused the connection: method mismatch: op mdt, top mmt"
    finally:
        hh.close()


def test_no_top_times_out_with_exit_code_1():
    sc = Scenario()
    d = FixedDevice()
    op = OpRuntime(sc, KEY, f"{LOOPBACK}:9", device=d, connect_timeout_s=0.05,
                   reporter=Reporter("op", None, stream=open(os.devnull, "w")))
    try:
        keep, t, k = True, 0.0, 0
        while keep and k < 1000:
            keep = op.tick(t, k)
            t += DT
            k += 1
        assert op.phase == OPR.PH_FAILED and op.fail_code == 1 and "no handshake" in op.fail_reason
        res = op.result()
        assert res["runtime"]["completed"] is False and res["runtime"]["phase"] == "failed"
    finally:
        op.close()


def test_result_has_the_keys_of_simulate(h):
    from mdteleop.sim.runner import run_trial

    h.until(lambda: h.op.phase == OPR.PH_RUNNING)
    h.tick(100)
    res = h.op.result()
    sim_keys = set(run_trial(Scenario.model_validate({"max_duration_s": 0.05})).metrics)
    assert sim_keys <= set(res["metrics"]) and set(res) == {"config", "metrics", "runtime"}
    assert set(res["metrics"]["packets"]) == {"commands", "telemetry", "model", "video"}
    assert res["metrics"]["packets"]["telemetry"]["received"] > 50
    assert res["runtime"]["valid"] is False and res["runtime"]["top_safe_stops_in_trial_s"] == []  # running, not done
