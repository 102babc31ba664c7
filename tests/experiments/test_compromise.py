from __future__ import annotations

import math
from dataclasses import fields

import pandas as pd
import pytest

from mdteleop.experiments.compromise import (
    COMPROMISE_MODELS,
    DEFAULT_COST_MODEL,
    PerceptualCostModel,
    best_limits,
    compromise_table,
    cost_curves,
    model_parameters,
    predict_compromise,
    trial_costs,
)
from mdteleop.experiments.protocols import A_LIMITS_M


def trial(delay, velocity, limit, asynchrony, shift, jump=0.0, peak=2.0):
    return {"delay_s": delay, "velocity_m_per_s": velocity, "limit_m": limit,
            "asynchrony_s": asynchrony, "shift_at_contact_m": shift, "model_jump_n": jump,
            "peak_master_force_n": peak}


def ideal_trials(delay, velocities, limits=A_LIMITS_M):
    """Noise-free MDT kinematics: shift = min(v·Td, limit), asynchrony = Td − shift/v."""
    rows = []
    for v in velocities:
        for limit in limits:
            shift = min(v * delay, limit)
            rows.append(trial(delay, v, limit, delay - shift / v, shift))
    return pd.DataFrame(rows)


def test_trial_cost_terms_by_hand():
    df = pd.DataFrame([
        trial(0.4, 0.2, 0.022, 0.2, 0.022, jump=0.14, peak=2.0),   # lead 0.2 s
        trial(0.4, 0.2, 0.08, -0.03, 0.08),                          # lag below 50 ms
        trial(0.4, 0.2, 0.08, -0.1, 0.0, jump=0.07, peak=0.2),       # lag, low force
    ])
    costs = trial_costs(df)
    assert costs["cost_async"].tolist() == pytest.approx([3.0, 0.0, 1.0])
    assert costs["cost_dist"].tolist() == pytest.approx([2.0, 0.08 / 0.011, 0.0])
    # jump / (0.07 · max(force, 1 N))
    assert costs["cost_jump"].tolist() == pytest.approx([1.0, 0.0, 1.0])
    assert costs["cost"].iloc[0] == pytest.approx(6.0)
    lead15 = trial_costs(df, COMPROMISE_MODELS["lead threshold 15 ms (Di Luca & Mahnan 2019)"])
    assert lead15["cost_async"].iloc[0] == pytest.approx((0.2 - 0.015) / 0.015)
    assert lead15["cost_async"].iloc[1] == 0.0  # the lag threshold is unchanged


def test_prediction_by_hand_for_one_delay_and_velocity():
    # Td = 0.4 s, v = 0.2 m/s: cost(L) = (0.4 - L/0.2 - 0.05)/0.05 + L/0.011 below 8 cm
    df = ideal_trials(0.4, [0.2])
    curve = cost_curves(df).set_index("limit_m")["cost"]
    expected = {0.0: 7.0, 0.02: 5 + 0.02 / 0.011, 0.03: 4 + 0.03 / 0.011,
                0.05: 2 + 0.05 / 0.011, 0.08: 0.08 / 0.011, 0.12: 0.08 / 0.011}
    assert curve.to_dict() == pytest.approx(expected)
    best = predict_compromise(df)
    assert best["predicted_limit_m"].tolist() == [0.05]
    assert best["paper_limit_m"].tolist() == [0.05]
    assert best["at_largest_limit"].tolist() == [False]  # a minimum inside the range
    # only limits up to 3 cm run: the cost still falls at the largest one, a lower bound
    edge = predict_compromise(ideal_trials(0.4, [0.2], limits=(0.0, 0.02, 0.03)))
    assert edge["predicted_limit_m"].tolist() == [0.03] and edge["at_largest_limit"].tolist() == [True]


def test_velocities_are_averaged_with_equal_weight():
    slow = ideal_trials(0.2, [0.05])
    fast = ideal_trials(0.2, [0.35])
    # ten times more slow trials must not outweigh the fast velocity
    df = pd.concat([slow] * 10 + [fast], ignore_index=True)
    curves = cost_curves(df)
    single = cost_curves(pd.concat([slow, fast], ignore_index=True))
    assert curves["cost"].tolist() == pytest.approx(single["cost"].tolist())
    assert set(curves["n_velocities"]) == {2}


def test_ties_go_to_the_smaller_limit():
    df = pd.DataFrame([trial(0.05, 0.1, x, 0.0, 0.0) for x in (0.0, 0.02, 0.05)])
    assert predict_compromise(df)["predicted_limit_m"].tolist() == [0.0]


def test_compromise_table_sits_next_to_the_papers_values():
    df = pd.concat([ideal_trials(d, [0.05, 0.1, 0.2, 0.35]) for d in (0.05, 0.2, 0.4, 1.0)],
                   ignore_index=True)
    table = compromise_table(df)
    assert table["delay_s"].tolist() == [0.05, 0.2, 0.4, 1.0]
    assert table["paper_limit_m"].tolist()[:3] == [0.02, 0.03, 0.05]
    assert math.isnan(table["paper_limit_m"].iloc[3])
    names = [f"predicted_limit_m[{n}]" for n in COMPROMISE_MODELS]
    edges = [f"at_largest_limit[{n}]" for n in COMPROMISE_MODELS]
    assert list(table.columns) == ["delay_s", "paper_limit_m", *names, *edges]
    for name in names:
        assert set(table[name]) <= set(A_LIMITS_M)
    # with the default 50 ms lead threshold, a 50 ms delay needs no shift at all
    assert table[names[0]].iloc[0] == 0.0
    # a stricter (15 ms) lead threshold never asks for less shift
    assert (table[names[1]] >= table[names[0]]).all()
    with pytest.raises(ValueError, match="at least one"):
        compromise_table(df, {})


def test_a_prediction_computed_once_is_the_one_computed_here():
    df = pd.concat([ideal_trials(d, [0.05, 0.1, 0.2, 0.35]) for d in (0.05, 0.2, 0.4)],
                   ignore_index=True)
    pd.testing.assert_frame_equal(best_limits(cost_curves(df)), predict_compromise(df))
    default, other = COMPROMISE_MODELS
    known = predict_compromise(df).assign(predicted_limit_m=0.07, at_largest_limit=True)
    table = compromise_table(df, predictions={default: known})
    # the given prediction is used for its model, the other model predicted here
    assert table[f"predicted_limit_m[{default}]"].tolist() == [0.07] * 3
    assert table[f"at_largest_limit[{default}]"].all()
    pd.testing.assert_series_equal(table[f"predicted_limit_m[{other}]"],
                                   compromise_table(df)[f"predicted_limit_m[{other}]"])


def test_every_constant_has_a_unit_and_a_source():
    params = model_parameters()
    assert list(params["name"]) == [f.name for f in fields(PerceptualCostModel)]
    assert params["source"].str.len().min() > 20
    assert dict(zip(params["name"], params["value"]))["distance_jnd_m"] == pytest.approx(0.011)
    assert DEFAULT_COST_MODEL.async_lead_threshold_s == 0.05
    assert DEFAULT_COST_MODEL.force_weber_fraction == 0.07


@pytest.mark.parametrize("bad", [{"distance_jnd_m": 0.0}, {"w_jump": -1.0},
                                 {"async_lag_threshold_s": float("nan")}])
def test_bad_model_constants_raise(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        PerceptualCostModel(**bad)


def test_missing_metric_columns_raise():
    df = ideal_trials(0.2, [0.1]).drop(columns="peak_master_force_n")
    with pytest.raises(ValueError, match="peak_master_force_n"):
        predict_compromise(df)
