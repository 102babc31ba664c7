"""The three methods are one implementation: over random scenarios, MDT with x_limit = 0 is
MMT and MDT-DT with Δt = 0 and no margin is the paper's MDT, tick for tick (every recorded
column of the whole trial, and every metric)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mdteleop.config import Scenario
from mdteleop.sim.runner import run_trial


@st.composite
def scenarios(draw, scene=None):
    task = draw(st.sampled_from(["press", "press", "liver"]))
    n_areas = 3 if task == "liver" else draw(st.sampled_from([1, 3]))
    stiffness = [draw(st.sampled_from([100.0, 500.0, 2500.0, 4000.0])) for _ in range(n_areas)]
    k_init = [draw(st.sampled_from([100.0, 500.0, 2500.0])) for _ in range(n_areas)]
    return {
        "seed": draw(st.integers(0, 2**31)),
        "max_duration_s": 8.0,
        "network": {"delay_s": draw(st.floats(0.01, 0.6)),
                    "jitter_s": draw(st.sampled_from([0.0, 0.003])),
                    "reorder": draw(st.booleans()),
                    "loss": draw(st.sampled_from([0.0, 0.02]))},
        "op": {"limit_m": draw(st.floats(0.005, 0.12)), "k_init_n_per_m": k_init,
               "video_extra_s": draw(st.sampled_from([0.0, 0.02])),
               "margin_s": draw(st.sampled_from([0.0, 0.005, 0.02]))},
        "top": {"measuring_time_s": draw(st.sampled_from([0.02, 0.05, 0.1]))},
        "world": {"stiffness_n_per_m": stiffness, "fps": draw(st.sampled_from([30.0, 1000.0])),
                  "scene": scene or draw(st.sampled_from(["measured", "virtual"]))},
        "operator": {"task": task, "velocity_m_per_s": draw(st.floats(0.03, 0.4))},
    }


def _run(data: dict, **op):
    d = {**data, "op": {**data["op"], **op}}
    return run_trial(Scenario.model_validate(d))


def _same(a, b) -> None:
    np.testing.assert_array_equal(a.rec, b.rec)
    assert a.metrics == b.metrics


@settings(max_examples=25, deadline=None)
@given(scenarios())
def test_mdt_with_zero_limit_is_mmt_tick_for_tick(data):
    _same(_run(data, method="mdt", limit_m=0.0), _run(data, method="mmt"))


@settings(max_examples=25, deadline=None)
@given(scenarios(scene="virtual"))
def test_mdt_dt_without_dt_and_margin_is_mdt_tick_for_tick(data):
    """In the virtual scene Δt = 0; with the margin 0 too, mdt-dt shifts over T̂d like mdt."""
    mdt_dt = _run(data, method="mdt-dt", margin_s=0.0)
    assert mdt_dt.scenario.stiffness_latency_s == 0.0
    _same(mdt_dt, _run(data, method="mdt", margin_s=0.0))


@settings(max_examples=10, deadline=None)
@given(scenarios(scene="measured"))
def test_mdt_dt_with_dt_shifts_further_than_mdt(data):
    """The check that the two equivalences above can fail: with Δt > 0 the methods differ
    (with a limit that does not bind both shifts from the start: v (T̂d + Δt + margin) < 12 cm)."""
    data["operator"]["velocity_m_per_s"] = min(data["operator"]["velocity_m_per_s"], 0.15)
    a, b = _run(data, method="mdt-dt", limit_m=0.12), _run(data, method="mdt", limit_m=0.12)
    moving = a.rec[:, 13] > 0  # R_SIGMA
    assert moving.any() and not np.array_equal(a.rec, b.rec)
