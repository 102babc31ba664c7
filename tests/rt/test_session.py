"""The negotiated session (protocol v2): the OP proposes its scenario, the TOP accepts it within its
limits and pinned values or refuses it naming the reason, and starts each session from it; one TOP
serves many OP sessions in sequence, each with its own world."""

from __future__ import annotations

import json
import os
import time
import zlib

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.net import protocol as P
from mdteleop.rt import op as OPR
from mdteleop.rt.common import Reporter
from mdteleop.rt.op import OpRuntime
from mdteleop.rt.session import SessionPolicy, TopLimits, given_paths, pinned_values, session_blob, session_config
from mdteleop.rt.top import TopRuntime
from mdteleop.stations import top as TOPS

from .peers import KEY, LOOPBACK, FixedDevice

QUIET = Reporter("x", None, stream=open(os.devnull, "w"))


def _hello(sc: Scenario | None = None, blob: bytes | None = None) -> P.Handshake:
    return P.Handshake(1000.0, b"n" * 16, session_blob(sc or Scenario()) if blob is None else blob)


def sc_of(**sections) -> Scenario:
    return Scenario.model_validate(sections)


def test_the_default_proposal_is_accepted_and_kept_by_digest():
    pol = SessionPolicy(1000.0)
    h = _hello(sc_of(op={"method": "mmt"}, seed=4))
    assert pol.judge(h) is None
    sc = pol.scenario(h.digest)
    assert sc.op.method == "mmt" and sc.seed == 4
    assert session_config(sc) == session_config(sc_of(op={"method": "mmt"}, seed=4))


@pytest.mark.parametrize("proposal,policy,code,text", [
    (dict(rate_hz=4000.0), {}, P.REASON_RATE, "rate_hz mismatch: op 4000, top 1000"),
    (dict(op={"method": "mmt"}), dict(limits=TopLimits(methods=("mdt",))), P.REASON_METHOD,
     "method mmt is not allowed by the TOP (allowed: mdt)"),
    # issue 7 item 4: a TOP started with --measuring-time 200ms refuses an OP compensating 50 ms
    (dict(), dict(pinned={"top.measuring_time_s": 0.2}), P.REASON_MISMATCH, "measuring_time_s mismatch: op 0.05, top 0.2"),
    (dict(op={"method": "mmt"}), dict(pinned={"op.method": "mdt"}), P.REASON_MISMATCH, "method mismatch: op mmt, top mdt"),
    (dict(op={"method": "mdt"}), dict(pinned={"op.method": "mdt-dt"}), P.REASON_MISMATCH,
     "method mismatch: op mdt, top mdt-dt"),  # the Δt policy is the method
    (dict(op={"margin_s": 0.01}), dict(pinned={"op.margin_s": 0.005}), P.REASON_MISMATCH, "margin_s mismatch: op 0.01, top 0.005"),
    (dict(world={"stiffness_n_per_m": [100.0, 500.0]}, op={"k_init_n_per_m": 100.0}),
     dict(pinned={"world.stiffness_n_per_m": 2500.0}), P.REASON_MISMATCH, "stiffness_n_per_m mismatch: op 100,500, top 2500"),
    (dict(top={"f_max_n": 60.0}), {}, P.REASON_LIMIT, "top.f_max_n 60 exceeds the TOP's limit 40 (--max-force; propose at most that)"),
    (dict(world={"device_f_max_n": 12.0}, top={"f_max_n": 10.0}), dict(limits=TopLimits(f_max_n=10.0)), P.REASON_LIMIT,
     "world.device_f_max_n 12 exceeds the TOP's limit 10 (--max-force; propose at most that)"),
    (dict(operator={"velocity_m_per_s": 1.5}), {}, P.REASON_LIMIT, "operator.velocity_m_per_s 1.5 exceeds the TOP's limit 1"),
    (dict(operator={"start_height_m": 0.4}), {}, P.REASON_LIMIT, "the start position (0, 0, 0.4) m with the device workspace"),
    (dict(world={"offset_m": 0.7}), {}, P.REASON_LIMIT, "leaves the TOP's workspace of +/- 0.5 m"),
])
def test_a_proposal_beyond_the_limits_or_the_pins_is_refused_naming_both_values(proposal, policy, code, text):
    pol = SessionPolicy(1000.0, **policy)
    why = pol.judge(_hello(sc_of(**proposal)))
    assert why is not None and why[0] == code and text in why[1], why
    assert "\n" not in why[1]


def test_undecodable_or_invalid_proposals_are_refused():
    pol = SessionPolicy(1000.0)
    assert pol.judge(_hello(blob=b"not zlib"))[0] == P.REASON_CONFIG
    bomb = zlib.compress(b"[" + b" " * (P.MAX_SESSION_JSON + 10) + b"]", 9)  # decompresses beyond the bound
    code, text = pol.judge(_hello(blob=bomb))
    assert code == P.REASON_CONFIG and "more than" in text
    assert pol.judge(_hello(blob=zlib.compress(b"[1, 2]")))[1].endswith("a JSON list, expected an object")
    assert "non-finite" in pol.judge(_hello(blob=zlib.compress(b'{"seed": NaN}')))[1]
    # a value the simulator cannot honour is refused by the TOP as by 'simulate'
    unstable = P.pack_session({"world": {"stiffness_n_per_m": 1e8}})
    code, text = pol.judge(_hello(blob=unstable))
    assert code == P.REASON_CONFIG and "world.stiffness_n_per_m 1e+08 N/m exceeds" in text
    assert pol.judge(_hello(blob=P.pack_session({"seed": True})))[1] == ("invalid session configuration: seed: Input should "
                                                                         "be a valid integer (got True)")


def test_session_blob_bounds():
    assert len(session_blob(Scenario())) < P.MAX_SESSION_BLOB
    many = [float(100 + i) for i in range(400)]  # 400 areas with per-area priors: beyond one datagram
    with pytest.raises(ValueError, match="exceeds the .* bytes a HANDSHAKE can carry"):
        session_blob(sc_of(world={"stiffness_n_per_m": many}, op={"k_init_n_per_m": many}))
    with pytest.raises(ValueError):
        P.pack_session({"x": float("nan")})


def test_pins_are_the_values_given_explicitly():
    data = {"op": {"method": "mmt"}, "top": {"measuring_time_s": 0.2}, "network": {"delay_s": 1.0}, "seed": 3}
    paths = given_paths(data)
    assert sorted(paths) == ["op.method", "seed", "top.measuring_time_s"]  # the network is not negotiated
    sc = Scenario.model_validate(data)
    assert pinned_values(sc, paths) == {"op.method": "mmt", "seed": 3, "top.measuring_time_s": 0.2}


# ---- one TOP, many sessions, in-process


class Stations:
    def __init__(self, **top_kw) -> None:
        self.top = TopRuntime(Scenario(), KEY, f"{LOOPBACK}:0", reporter=QUIET, **top_kw)
        self.t = 0.0
        self.k = 0

    def session(self, sc: Scenario, device=None, ticks: int = 3000) -> OpRuntime:
        op = OpRuntime(sc, KEY, self.top.address, device=device, reporter=QUIET, connect_timeout_s=3.0)
        n = self.top.counters.sessions
        for _ in range(ticks):
            keep = op.tick(self.t, self.k)
            time.sleep(0.0002)
            self.top.tick(self.t, self.k)
            self.t += 1e-3
            self.k += 1
            if not keep or (self.top.counters.sessions > n and op.phase != OPR.PH_CONNECTING):
                break
        return op

    def end(self, op: OpRuntime) -> None:
        op.close()  # BYE
        for _ in range(50):
            time.sleep(0.0002)
            self.top.tick(self.t, self.k)
            self.t += 1e-3
            self.k += 1

    def close(self) -> None:
        self.top.close()


def test_one_top_serves_sessions_with_different_scenarios_each_from_its_own_world():
    st = Stations()
    try:
        a = sc_of(op={"method": "mmt"}, world={"stiffness_n_per_m": 1500.0}, seed=1)
        op = st.session(a)
        assert op.link.established and st.top.counters.sessions == 1
        assert st.top.session_sc == a  # exactly what the OP proposed
        assert st.top.station.cells.shape[0] == 1
        assert np.array_equal(st.top.robot.world.env_k, [1500.0])
        assert op.top_info == {"f_max_n": 40.0, "v_max_m_per_s": 1.0, "workspace_m": 0.5, "methods": ["mmt", "mdt", "mdt-dt"]}
        assert st.top.status == TOPS.TOP_STOPPED or op.phase == OPR.PH_ARMING  # each session starts disarmed
        st.end(op)

        b = sc_of(op={"method": "mdt", "k_init_n_per_m": [100.0, 500.0, 2500.0]},
                  world={"stiffness_n_per_m": [100.0, 500.0, 2500.0]}, operator={"task": "liver"}, seed=2)
        op2 = st.session(b)
        assert st.top.counters.sessions == 2 and st.top.session_sc == b
        assert st.top.station.cells.shape[0] == 3  # the new session's map layout, not the last one's
        assert np.array_equal(st.top.robot.world.env_k, [100.0, 500.0, 2500.0])
        assert float(st.top.station.p[0]["measuring_time_s"]) == b.top.measuring_time_s
        assert int(st.top.station.st[0]["cmd_seq"]) <= int(op2.station.st[0]["cmd_seq"])  # numbering restarted
        st.end(op2)
    finally:
        st.close()


def test_a_refused_session_fails_the_op_with_the_reason_and_leaves_the_top_serving():
    st = Stations(limits=TopLimits(f_max_n=8.0))
    try:
        op = st.session(sc_of(world={"device_f_max_n": 10.0}, top={"f_max_n": 8.0}), device=FixedDevice(f_max=10.0))
        assert op.phase == OPR.PH_FAILED and op.fail_code == 2
        assert op.fail_reason == ("peer refused the connection: world.device_f_max_n 10 exceeds the TOP's limit 8 "
                                  "(--max-force; propose at most that)")
        assert st.top.counters.sessions == 0 and st.top.counters.sessions_refused >= 1
        op.close()
        ok = st.session(sc_of(world={"device_f_max_n": 8.0}, top={"f_max_n": 8.0}), device=FixedDevice(f_max=8.0))
        assert ok.link.established and st.top.counters.sessions == 1 and st.top.f_max_n == 8.0
        st.end(ok)
    finally:
        st.close()


def test_the_session_is_logged_with_its_scenario(tmp_path):
    from mdteleop.net.mcaplog import McapLogger, read_mcap

    log = McapLogger(tmp_path / "top.mcap", station="top")
    st = Stations(log=log)
    try:
        op = st.session(sc_of(seed=9))
        st.end(op)
    finally:
        st.close()
        log.close()
    rows = read_mcap(tmp_path / "top.mcap", ["/top/session"])["/top/session"]
    assert len(rows) == 1 and rows[0]["scenario"]["seed"] == 9 and "network" not in rows[0]["scenario"]
    assert json.dumps(rows[0]["scenario"], sort_keys=True) == json.dumps(session_config(sc_of(seed=9)), sort_keys=True)
