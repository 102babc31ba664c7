"""Findings against the paper's claims, the Table-2 proxy and the MMT/MDT comparison of A."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps
from synthetic_trial import synthetic_trial

from mdteleop.experiments.compromise import predict_compromise, trial_costs
from mdteleop.experiments.findings import findings, method_comparison_a, preference_proxy
from mdteleop.experiments.protocols import experiment_a_conditions
from mdteleop.experiments.stats import pair_rows
from mdteleop.experiments.sweep import run_sweep


def rounds(delay, costs_mmt, costs_mdt):
    """B rounds whose only cost term is the distance error (shift at contact, JND 1.1 cm)."""
    rows = []
    for subject, (a, b) in enumerate(zip(costs_mmt, costs_mdt)):
        for method, cost in (("mmt", a), ("mdt", b)):
            rows.append({"subject": subject, "repetition": 0, "delay_s": delay,
                         "method": method, "asynchrony_s": 0.0,
                         "shift_at_contact_m": cost * 0.011, "model_jump_n": 0.0,
                         "peak_master_force_n": 2.0})
    return rows


def test_preference_proxy_counts_sessions_and_ties():
    df = pd.DataFrame(rounds(0.2, [3.0, 3.0, 3.0, 1.0, 2.0], [1.0, 1.0, 1.0, 2.0, 2.0])
                      + rounds(0.05, [1.0, 1.0], [2.0, 2.0]))
    costs = trial_costs(df)
    assert costs["cost"].iloc[0] == pytest.approx(3.0)
    proxy = preference_proxy(df).set_index("delay_s")
    at200 = proxy.loc[0.2]
    assert at200["n_sessions"] == 5
    assert at200["mdt_pct"] == pytest.approx(100 * 3.5 / 5)  # 3 wins + a tie counted half
    assert at200["mmt_pct"] == pytest.approx(100 * 1.5 / 5)
    assert at200["p_value"] == pytest.approx(sps.binomtest(3, 4, 0.5).pvalue)
    assert (at200["paper_mmt_pct"], at200["paper_mdt_pct"]) == (29.0, 71.0)
    assert proxy.loc[0.05, "mdt_pct"] == 0.0


def test_preference_proxy_skips_sessions_without_contact_and_needs_columns():
    rows = rounds(0.4, [2.0, 2.0], [1.0, 1.0])
    rows[0]["asynchrony_s"] = math.nan
    proxy = preference_proxy(pd.DataFrame(rows))
    assert proxy["n_sessions"].tolist() == [1] and proxy["mdt_pct"].tolist() == [100.0]
    with pytest.raises(ValueError, match="lack column"):
        preference_proxy(pd.DataFrame(rows).drop(columns="repetition"))


@pytest.fixture(scope="module")
def df_a(tmp_path_factory):
    conds = experiment_a_conditions(3, base_seed=2)
    return run_sweep(conds, synthetic_trial, tmp_path_factory.mktemp("a"), progress=False,
                     batch_size=72)


def test_method_comparison_a_means_and_variants(df_a):
    table = method_comparison_a(df_a)
    assert set(table["variant"]) == {"MMT", "MDT, paper limit", "MDT, predicted limit"}
    row = table[(table["delay_s"] == 0.2) & (table["variant"] == "MDT, paper limit")].iloc[0]
    assert row["limit_m"] == 0.03
    cell = df_a[(df_a["delay_s"] == 0.2) & (df_a["limit_m"] == 0.03)]
    assert row["n"] == len(cell) == 3 * 4
    assert row["asynchrony_s_mean"] == pytest.approx(cell["asynchrony_s"].mean(), rel=1e-12)
    assert row["model_jump_n_sd"] == pytest.approx(cell["model_jump_n"].std(ddof=1), rel=1e-12)
    mmt = table[(table["delay_s"] == 0.4) & (table["variant"] == "MMT")].iloc[0]
    assert mmt["shift_at_contact_m_mean"] == 0.0
    # a prediction the caller has already is the one used for the predicted limit
    predicted = set(table.loc[table["variant"] == "MDT, predicted limit", "limit_m"])
    pinned = predict_compromise(pair_rows(df_a, "mdt")).assign(predicted_limit_m=0.12)
    given = method_comparison_a(df_a, compromise=pinned)
    assert predicted != {0.12}
    assert set(given.loc[given["variant"] == "MDT, predicted limit", "limit_m"]) == {0.12}


def test_method_comparison_a_with_overridden_limits_never_shows_mmt_alone(df_a):
    """Limits without the paper's (0 and 5 cm at 50 ms, paper 2 cm): every MDT limit run is
    shown; a predicted limit of 0 is labelled as MMT, not as MDT."""
    sub = df_a[(df_a["delay_s"] == 0.05) & df_a["limit_m"].isin([0.0, 0.05])]
    table = method_comparison_a(sub)
    names = set(table["variant"])
    assert "MDT, paper limit" not in names
    assert any(n.startswith("MDT") for n in names)
    only_mmt = method_comparison_a(sub[sub["limit_m"] == 0.0])
    assert set(only_mmt["variant"]) == {"MMT", "predicted limit 0 (= MMT)"}


def b_frame(mmt_err, mdt_err, mmt_force, mdt_force, mmt_time, mdt_time, n=40, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for delay in (0.05, 0.2, 0.4, 1.0):
        for subject in range(n):
            for method, err, force, time in (("mmt", mmt_err, mmt_force, mmt_time),
                                             ("mdt", mdt_err, mdt_force, mdt_time)):
                rows.append({
                    "subject": subject, "repetition": 0, "delay_s": delay, "method": method,
                    "n_areas": 3, "stiffness_errors": int(rng.random() < err) * 3,
                    "force_error": bool(rng.random() < err),
                    "time_error": False,
                    "max_contact_force_n": force + 0.3 * rng.standard_normal(),
                    "task_time_s": time + 0.3 * rng.standard_normal(),
                    "asynchrony_s": delay if method == "mmt" else 0.0,
                    "shift_at_contact_m": 0.0 if method == "mmt" else 0.005,
                    "model_jump_n": 1.0 if method == "mmt" else 0.0,
                    "peak_master_force_n": 2.0,
                })
    return pd.DataFrame(rows)


def verdicts(df_b):
    return {item["claim"].split(" (")[0]: item["verdict"] for item in findings(df_b=df_b)}


def test_findings_agree_when_mdt_halves_errors_and_forces():
    v = verdicts(b_frame(0.4, 0.1, 5.0, 3.5, 12.0, 10.0))
    assert v["MDT about halves the stiffness-identification error rate for delays > 50 ms"] \
        == "agrees"
    assert v["MDT about halves the force error rate for delays > 50 ms"] == "agrees"
    assert v["Mean max. contact force more than 0.6 N lower with MDT for delays ≥ 200 ms"] \
        == "agrees"
    assert v["Shorter task time with MDT for delays > 50 ms, significant at 400 and 1000 ms"] \
        == "agrees"
    assert v["Users prefer MDT once the delay exceeds 50 ms"] == "agrees"


def test_findings_disagree_when_mdt_is_worse_and_partly_when_small():
    v = verdicts(b_frame(0.1, 0.4, 3.0, 4.0, 10.0, 12.0))
    assert v["MDT about halves the force error rate for delays > 50 ms"] == "disagrees"
    assert v["Mean max. contact force more than 0.6 N lower with MDT for delays ≥ 200 ms"] \
        == "disagrees"
    assert v["Shorter task time with MDT for delays > 50 ms, significant at 400 and 1000 ms"] \
        == "disagrees"
    small = verdicts(b_frame(0.4, 0.35, 4.0, 3.8, 12.0, 11.9))
    assert small["Mean max. contact force more than 0.6 N lower with MDT for delays ≥ 200 ms"] \
        == "partly"


def test_findings_of_experiment_a_and_inputs(df_a):
    items = findings(df_a=df_a)
    claims = [item["claim"] for item in items]
    assert any("2/3/5 cm" in c for c in claims)
    compromise = next(item for item in items if "2/3/5 cm" in item["claim"])
    assert "paper 2 cm" in compromise["simulation"] and "paper 5 cm" in compromise["simulation"]
    assert all(item["verdict"] in {"agrees", "partly", "disagrees", "n/a"}
               or item["verdict"].startswith("partly") for item in items)
    with pytest.raises(ValueError, match="needs df_a or df_b"):
        findings()


PAPER_LIMITS = {0.05: 0.02, 0.2: 0.03, 0.4: 0.05}


def a_frame(mmt_async, mdt_async, best, mmt_jump=1.0):
    """Hand-made Experiment-A trials (3 delays x 2 velocities x limits 0/2/3/5 cm x 2 repetitions).

    MMT (limit 0): asynchrony ``mmt_async[delay]``, model jump ``mmt_jump``; MDT: asynchrony
    ``mdt_async[delay]`` at every limit and a model jump whose cost is 0.5 + one unit per cm away
    from ``best[delay]`` (peak force 1 N, so the cost of a jump is jump / 0.07 N), no shift at
    contact: the perceptual cost is smallest at ``best`` by construction."""
    rows = []
    for delay in (0.05, 0.2, 0.4):
        for velocity in (0.1, 0.2):
            for limit in (0.0, 0.02, 0.03, 0.05):
                for rep in range(2):
                    mdt = limit > 0.0
                    rows.append({
                        "delay_s": delay, "velocity_m_per_s": velocity, "limit_m": limit, "repetition": rep,
                        "method": "mdt" if mdt else "mmt",
                        "asynchrony_s": mdt_async[delay] if mdt else mmt_async[delay],
                        "shift_at_contact_m": 0.0,
                        "model_jump_n": 0.07 * (0.5 + 100.0 * abs(limit - best[delay])) if mdt else mmt_jump,
                        "peak_master_force_n": 1.0,
                    })
    return pd.DataFrame(rows)


def verdicts_a(df_a):
    out = {}
    for item in findings(df_a=df_a):
        for key in ("Under MMT", "MDT compensates", "Optimal shift-limit"):
            if item["claim"].startswith(key):
                out[key] = item["verdict"]
    assert len(out) == 3, out
    return out


TD = {0.05: 0.05, 0.2: 0.2, 0.4: 0.4}


def test_experiment_a_verdicts_agree_on_the_papers_picture():
    v = verdicts_a(a_frame(TD, dict.fromkeys(TD, -0.02), PAPER_LIMITS))
    assert v == {"Under MMT": "agrees", "MDT compensates": "agrees", "Optimal shift-limit": "agrees"}


def test_experiment_a_verdicts_partly_when_mixed_or_only_growing():
    """MMT leads by Td at 50 and 200 ms but not at 400 ms, where MDT cannot do better than an
    MMT asynchrony of 0; the best limits 3/3/5 cm grow with the delay without being the paper's."""
    mmt = {0.05: 0.05, 0.2: 0.2, 0.4: 0.0}
    v = verdicts_a(a_frame(mmt, dict.fromkeys(TD, -0.02), {0.05: 0.03, 0.2: 0.03, 0.4: 0.05}))
    assert v == {"Under MMT": "partly (mixed across delays)", "MDT compensates": "partly (mixed across delays)",
                 "Optimal shift-limit": "partly (the limit grows with the delay)"}


def test_experiment_a_verdicts_disagree_when_opposite():
    """No MMT lead at all, MDT further from simultaneity than MMT, best limits shrinking with the delay."""
    v = verdicts_a(a_frame(dict.fromkeys(TD, 0.0), dict.fromkeys(TD, -0.1), {0.05: 0.05, 0.2: 0.03, 0.4: 0.02}))
    assert v == {"Under MMT": "disagrees", "MDT compensates": "disagrees", "Optimal shift-limit": "disagrees"}
    # MDT with the asynchrony compensated but a larger model jump than MMT does not "reduce the jump"
    v = verdicts_a(a_frame(TD, dict.fromkeys(TD, -0.02), PAPER_LIMITS, mmt_jump=0.01))
    assert v["MDT compensates"] == "disagrees"


def test_experiment_a_mmt_lead_of_about_td_is_within_a_quarter_of_td():
    inside = verdicts_a(a_frame({d: 1.24 * d for d in TD}, dict.fromkeys(TD, -0.02), PAPER_LIMITS))
    outside = verdicts_a(a_frame({d: 0.74 * d for d in TD}, dict.fromkeys(TD, -0.02), PAPER_LIMITS))
    assert inside["Under MMT"] == "agrees" and outside["Under MMT"] == "disagrees"


def test_findings_take_the_results_a_caller_has_computed():
    from mdteleop.experiments.stats import experiment_b_statistics, task_performance

    data = Path(__file__).resolve().parents[1] / "data"
    df_a = pd.read_parquet(data / "reference_a_extended.parquet")
    df_b = pd.read_parquet(data / "reference_b_extended.parquet")
    for method in ("mdt", "mdt-dt"):
        pair_b = pair_rows(df_b, method)
        given = findings(df_a, df_b, method,
                         comparison_a=method_comparison_a(df_a, method=method),
                         statistics_b=experiment_b_statistics(pair_b, methods=("mmt", method)),
                         proxy_b=preference_proxy(pair_b, method=method),
                         compromise_a=predict_compromise(pair_rows(df_a, method)),
                         performance_b=task_performance(pair_b))
        assert given == findings(df_a, df_b, method) and len(given) >= 5
    # what is passed is what is judged: a p-value changed in the statistics shows up
    stats = experiment_b_statistics(pair_rows(df_b, "mdt"))
    changed = findings(None, df_b, statistics_b=stats.assign(p_value=0.5))
    assert [f["simulation"] for f in changed] != [f["simulation"] for f in findings(None, df_b)]
    assert any("p = 0.500" in f["simulation"] for f in changed)
    perf = task_performance(pair_rows(df_b, "mdt"))
    halved = findings(None, df_b, performance_b=perf.assign(task_time_mean_s=perf["task_time_mean_s"] / 2))
    assert [f["simulation"] for f in halved] != [f["simulation"] for f in findings(None, df_b)]
