"""The study's plan: reproducible from the seed, counterbalanced, every condition once."""

from __future__ import annotations

import itertools
from collections import Counter

import pytest

from mdteleop.experiments.protocols import A_DELAYS_S, A_LIMITS_M, A_VELOCITIES_M_PER_S, B_DELAYS_S, B_LIMITS_M
from mdteleop.study.plan import balanced_latin_square, build_plan


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_williams_square_balances_positions_and_carry_over(n):
    sq = balanced_latin_square(n)
    assert len(sq) == (n if n % 2 == 0 else 2 * n)
    for block in (sq[:n], sq[n:] or sq[:n]):  # every n consecutive rows: each condition once per position
        for col in range(n):
            assert sorted(r[col] for r in block) == list(range(n))
    pairs = Counter((r[i], r[i + 1]) for r in sq for i in range(n - 1))
    want = 1 if n % 2 == 0 else 2
    assert set(pairs) == {(a, b) for a, b in itertools.permutations(range(n), 2)}
    assert set(pairs.values()) == {want}


def test_plan_is_reproducible_from_the_seed_and_differs_with_it():
    a = build_plan("b", 7, 2, "S03")
    assert a == build_plan("b", 7, 2, "S03")
    assert [r["seed"] for r in a["rounds"]] != [r["seed"] for r in build_plan("b", 8, 2, "S03")["rounds"]]


@pytest.mark.parametrize("experiment,n", [("a", 3), ("b", 4)])
def test_session_order_is_balanced_over_consecutive_participants(experiment, n):
    firsts = []
    for number in range(n):
        p = build_plan(experiment, 0, number, f"P{number}")
        order = p["session_order"][:n]
        firsts.append(order)
    for pos in range(n):
        assert sorted(o[pos] for o in firsts) == list(range(n))  # each delay once at each position


def test_a_holds_all_24_conditions_once_per_session_after_a_zero_delay_reference():
    p = build_plan("a", 0, 1, "S02")
    ref, *main = p["rounds"]
    assert ref["phase"] == "reference" and ref["delay_s"] == 0.0 and ref["method"] == "mmt"
    assert len(main) == 72
    for s in range(3):
        rounds = [r for r in main if r["session"] == s]
        assert len({r["delay_s"] for r in rounds}) == 1
        conds = {(r["velocity_m_per_s"], r["limit_m"]) for r in rounds}
        assert conds == set(itertools.product(A_VELOCITIES_M_PER_S, A_LIMITS_M))
        assert all((r["method"] == "mmt") == (r["limit_m"] == 0.0) for r in rounds)
        assert [r["round"] for r in rounds] == list(range(24))
    assert {r["delay_s"] for r in main} == set(A_DELAYS_S)
    # shuffled within the session: not the generator's sorted order
    assert [(r["velocity_m_per_s"], r["limit_m"]) for r in main[:24]] != sorted(conds)


def test_b_holds_every_delay_and_method_once_per_pass_with_liver_draws():
    p = build_plan("b", 0, 0, "S01")
    main = [r for r in p["rounds"] if r["phase"] == "main"]
    assert len(main) == 16 and len([r for r in p["rounds"] if r["phase"] == "training"]) == 2
    for rep in (0, 1):
        conds = [(r["delay_s"], r["method"]) for r in main if r["pass"] == rep]
        assert sorted(conds) == sorted(itertools.product(B_DELAYS_S, ("mdt", "mmt")))
    limits = dict(zip(B_DELAYS_S, B_LIMITS_M))
    assert all(r["limit_m"] == (0.0 if r["method"] == "mmt" else limits[r["delay_s"]]) for r in main)
    assert all(r[f"stiffness_area{i}_n_per_m"] in (100.0, 500.0, 2500.0) for r in main for i in range(3))
    order = p["session_order"]
    assert order[4:] == order[:4][::-1]  # the second pass mirrors the first


def test_shortened_plan_keeps_the_first_rounds_and_sessions_and_refuses_too_many():
    p = build_plan("a", 0, 0, "S01", rounds=2, sessions=1)
    assert [r["phase"] for r in p["rounds"]] == ["reference", "main", "main"]
    full = build_plan("a", 0, 0, "S01")
    assert [r["seed"] for r in p["rounds"][1:]] == [r["seed"] for r in full["rounds"][1:3]]
    with pytest.raises(ValueError, match="--sessions 9"):
        build_plan("b", 0, 0, "S01", sessions=9)


def test_main_rounds_are_the_simulated_subjects_conditions():
    from mdteleop.experiments.protocols import experiment_b_conditions

    p = build_plan("b", 5, 1, "S02")
    sim = {c["seed"] for c in experiment_b_conditions(2, base_seed=5) if c["subject"] == 1}
    assert {r["seed"] for r in p["rounds"] if r["phase"] == "main"} == sim


@pytest.mark.parametrize("experiment", ["a", "b"])
def test_a_live_round_proposes_the_simulated_trials_scenario_and_its_config_file_reads_back_equal(experiment):
    import tomllib

    from mdteleop.config import Scenario
    from mdteleop.experiments.trial import scenario_for
    from mdteleop.rt.session import session_config
    from mdteleop.study.live import ROUND_MAX_S, round_scenario, scenario_toml

    plan = build_plan(experiment, 0, 1, "S02")
    for entry in plan["rounds"]:
        live = round_scenario(entry, 4000.0)
        sim, _ = scenario_for({k: v for k, v in entry.items() if k not in ("phase", "index", "delay_index", "pass")})
        assert session_config(live) == {**session_config(sim), "max_duration_s": ROUND_MAX_S[experiment], "rate_hz": 4000.0}
        assert live.world.scene == ("virtual" if experiment == "a" else "measured")  # A: the paper's virtual scene
        assert Scenario.model_validate(tomllib.loads(scenario_toml(live))) == live  # what the OP's --config holds
