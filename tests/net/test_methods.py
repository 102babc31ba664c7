"""The three methods travel in the negotiated session; a TOP accepts only the methods it allows."""

from __future__ import annotations

import pytest

from mdteleop.cli.main import scenario_from_flags
from mdteleop.net import protocol as P
from mdteleop.rt.session import SessionPolicy, TopLimits, scenario_from_session, session_blob


def _hello(method: str, limit: str = "3cm") -> P.Handshake:
    sc = scenario_from_flags(None, method=method, limit=limit)
    return P.Handshake(sc.rate_hz, bytes(range(16)), session=session_blob(sc))


@pytest.mark.parametrize("method", ["mmt", "mdt", "mdt-dt"])
def test_the_session_carries_every_method_and_its_limit(method):
    h = _hello(method)
    back = P.decode_body(P.HANDSHAKE, h.encode())
    sc = scenario_from_session(P.unpack_session(back.session))
    assert back == h and sc.op.method == method and sc.op.shift_limit_m == (0.0 if method == "mmt" else 0.03)
    assert P.methods_mask([method]) == 1 << P.METHOD_CODES[method]


def test_a_top_refuses_a_method_it_does_not_allow_and_names_it():
    policy = SessionPolicy(1000.0, TopLimits(methods=("mmt", "mdt")))
    assert policy.judge(_hello("mdt")) is None
    code, why = policy.judge(_hello("mdt-dt"))
    assert code == P.REASON_METHOD and why == "method mdt-dt is not allowed by the TOP (allowed: mmt, mdt)"


def test_a_top_pinned_to_a_method_refuses_the_other_mdt():
    policy = SessionPolicy(1000.0, pinned={"op.method": "mdt"})
    code, why = policy.judge(_hello("mdt-dt"))
    assert code == P.REASON_MISMATCH and why == "method mismatch: op mdt-dt, top mdt"


def test_the_virtual_scene_is_accepted_only_by_a_top_with_a_simulated_world():
    """A real robot measures the stiffness with its force sensor; a simulated world (the
    paper's Experiment A environment) may report it at contact."""
    sc = scenario_from_flags(None, method="mdt").model_copy(deep=True)
    sc.world.scene = "virtual"
    hello = P.Handshake(1000.0, bytes(16), session=session_blob(sc))
    code, why = SessionPolicy(1000.0).judge(hello)
    assert code == P.REASON_CONFIG and "world.scene virtual" in why and "--robot sim" in why
    assert SessionPolicy(1000.0, virtual_scene=True).judge(hello) is None


def test_a_top_with_the_simulated_robot_reports_the_virtual_scene_at_contact():
    """The session's station holds the stiffness map as the simulator's virtual scene does."""
    import numpy as np

    from mdteleop.net.protocol import keygen, load_key
    from mdteleop.rt.top import TopRuntime
    from mdteleop.sim.runner import top_cells
    from mdteleop.stations.top import CELL_K_REPORTED

    sc = scenario_from_flags(None, method="mdt", stiffness="100N/m,500N/m,2500N/m").model_copy(deep=True)
    sc.world.scene = "virtual"
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        psk = load_key(keygen(Path(d) / "k.key"))
    rt = TopRuntime(sc, psk, "127.0.0.1:0")
    try:
        assert rt.policy.virtual_scene
        assert np.array_equal(rt.station.cells[:, CELL_K_REPORTED], [100.0, 500.0, 2500.0])
        assert np.array_equal(rt.station.cells, top_cells(sc))
        measured = rt._new_station(scenario_from_flags(None, method="mdt"))
        assert not measured.cells[:, CELL_K_REPORTED].any()  # measured: nothing reported
    finally:
        rt.close()
