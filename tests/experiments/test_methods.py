"""The three methods in the experiments: the paper's protocols by default, the Δt-aware
extension only when asked for, and seeds that do not depend on which methods run."""

from __future__ import annotations

from collections import Counter

import pytest

from mdteleop.experiments.protocols import (
    EXTENDED_METHODS,
    PAPER_METHODS,
    experiment_a_conditions,
    experiment_b_conditions,
    seed_identity,
)
from mdteleop.experiments.run import ExperimentA, ExperimentB
from mdteleop.experiments.trial import scenario_for

A_SMALL = {"repetitions": 2, "delays_s": (0.05, 0.2), "velocities_m_per_s": (0.2, 0.35)}
B_SMALL = {"subjects": 2, "passes": 1, "delays_s": (0.05, 0.4), "limits_m": (0.02, 0.05)}


def test_default_experiment_a_plan_is_the_papers():
    """A: MMT (limit 0) and MDT over T̂d only, in the virtual scene (stiffness at contact)."""
    spec = ExperimentA(**A_SMALL)
    assert spec.methods == PAPER_METHODS == ("mmt", "mdt") and spec.scene == "virtual"
    conds = spec.conditions()
    assert Counter(c["method"] for c in conds) == {"mmt": 2 * 2 * 2, "mdt": 2 * 2 * 2 * 5}
    for c in conds:
        sc, _ = scenario_for(c)
        assert sc.world.scene == "virtual" and sc.stiffness_latency_s == 0.0
        assert sc.op.method == ("mmt" if c["limit_m"] == 0.0 else "mdt")
    settings = spec.settings()
    assert settings["methods"] == "MMT, MDT (the paper's)"
    assert "over T̂d (Eq. 4)" in settings["MDT (mdt)"] and "MDT-DT (mdt-dt)" not in settings
    assert "Δt = 0" in settings["stiffness at the TOP (scene)"]


def test_default_experiment_b_plan_is_the_papers():
    """B: MMT vs MDT over T̂d only (Δt neglected, §4.2), the TOP measuring with its Δt."""
    spec = ExperimentB(**B_SMALL)
    assert spec.methods == PAPER_METHODS
    conds = spec.conditions()
    assert Counter(c["method"] for c in conds) == {"mmt": 4, "mdt": 4}
    for c in conds:
        sc, _ = scenario_for(c)
        assert sc.world.scene == "measured" and sc.stiffness_latency_s == sc.top.measuring_time_s > 0
        assert sc.op.method == c["method"]
    assert "Δt = 50 ms" in spec.settings()["stiffness at the TOP (scene)"]


@pytest.mark.parametrize("make", [lambda m: ExperimentA(methods=m, **A_SMALL),
                                  lambda m: ExperimentB(methods=m, **B_SMALL)])
def test_extended_adds_mdt_dt_and_keeps_every_other_trial(make):
    paper, extended = make(PAPER_METHODS).conditions(), make(EXTENDED_METHODS).conditions()
    by_id = {(c["method"], c["delay_s"], c.get("velocity_m_per_s"), c["limit_m"], c["subject"],
              c.get("repetition")): c["seed"] for c in extended}
    for c in paper:  # the same trials, with the same seeds (hence the same numbers)
        key = (c["method"], c["delay_s"], c.get("velocity_m_per_s"), c["limit_m"], c["subject"],
               c.get("repetition"))
        assert by_id[key] == c["seed"]
    extra = [c for c in extended if c["method"] == "mdt-dt"]
    assert len(extra) == len([c for c in paper if c["method"] == "mdt"])
    assert len(extended) == len(paper) + len(extra)
    assert not {c["seed"] for c in extra} & {c["seed"] for c in paper}
    settings = make(EXTENDED_METHODS).settings()
    assert "extension, not the paper's" in settings["MDT-DT (mdt-dt)"]


def test_b_sessions_hold_one_round_per_method_in_random_order():
    conds = experiment_b_conditions(3, base_seed=5, methods=EXTENDED_METHODS)
    sessions: dict = {}
    for c in conds:
        sessions.setdefault((c["subject"], c["session"]), []).append(c["method"])
    assert all(sorted(ms) == ["mdt", "mdt-dt", "mmt"] for ms in sessions.values())
    assert len({tuple(ms) for ms in sessions.values()}) > 1  # the order varies


def test_seed_identity_keeps_the_seeds_of_earlier_versions():
    base = {"experiment": "B", "delay_s": 0.2, "limit_m": 0.03, "subject": 1, "session": 4,
            "round": 9, "seed": 123, "subject_seed": 7, "jitter_s": 0.0}
    old = {k: v for k, v in base.items() if k not in ("session", "round", "seed", "subject_seed")}
    assert seed_identity({**base, "method": "mdt-dt"}) == {**old, "method": "mdt", "include_dt": True}
    assert seed_identity({**base, "method": "mdt"}) == {**old, "method": "mdt", "include_dt": False}
    assert seed_identity({**base, "method": "mmt", "limit_m": 0.0}) == {
        **old, "limit_m": 0.0, "method": "mmt", "include_dt": True}
    assert seed_identity({**base, "method": "mdt", "scene": "measured"}) == seed_identity(
        {**base, "method": "mdt"})
    assert seed_identity({**base, "method": "mdt", "scene": "virtual"})["scene"] == "virtual"


@pytest.mark.parametrize(("methods", "limits", "match"), [
    (("mdt",), (0.0, 0.02), "the shift limit 0 is MMT"),
    (("mmt",), (0.0, 0.02), "no MDT method for the non-zero limits"),
    (("mmt", "xdt"), (0.0,), "'xdt' is not one of"),
    (("mdt", "mdt"), (0.02,), "duplicates"),
    ((), (0.02,), "non-empty"),
])
def test_bad_method_sets_are_refused(methods, limits, match):
    with pytest.raises(ValueError, match=match):
        experiment_a_conditions(1, limits_m=limits, methods=methods)


def test_a_runs_mdt_dt_alone_and_b_without_mmt():
    conds = experiment_a_conditions(1, delays_s=[0.2], velocities_m_per_s=[0.2], limits_m=[0.03],
                                    methods=("mdt-dt",))
    assert [c["method"] for c in conds] == ["mdt-dt"]
    conds = experiment_b_conditions(1, delays_s=[0.2], limits_m=[0.03], repetitions=1,
                                    methods=("mdt", "mdt-dt"))
    assert sorted(c["method"] for c in conds) == ["mdt", "mdt-dt"]
    assert {c["limit_m"] for c in conds} == {0.03}
