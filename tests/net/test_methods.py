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


def test_the_virtual_scene_is_refused_by_a_top():
    """The TOP measures the stiffness with its force sensor; the virtual scene is the simulator's."""
    sc = scenario_from_flags(None, method="mdt").model_copy(deep=True)
    sc.world.scene = "virtual"
    code, why = SessionPolicy(1000.0).judge(P.Handshake(1000.0, bytes(16), session=session_blob(sc)))
    assert code == P.REASON_CONFIG and "virtual" in why and "simulator" in why
