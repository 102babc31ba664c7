from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from mdteleop.experiments.stats import (
    compare_methods,
    experiment_b_statistics,
    group_summary,
    task_performance,
    two_sample_test,
)

X = [1.0, 2.0, 3.0, 4.0]
Y = [2.0, 4.0, 6.0, 8.0]


def test_student_t_matches_hand_computation_and_scipy():
    # means 2.5 and 5, variances 5/3 and 20/3, pooled 25/6: t = -2.5 / sqrt(25/6 * 1/2)
    res = two_sample_test(X, Y, "ttest")
    assert res["statistic"] == pytest.approx(-math.sqrt(3.0), rel=1e-12)
    assert res["df"] == 6
    assert res["p_value"] == pytest.approx(2 * sps.t.sf(math.sqrt(3.0), 6), rel=1e-12)
    assert res["effect_size"] == pytest.approx(-math.sqrt(1.5), rel=1e-12)  # Cohen's d
    ref = sps.ttest_ind(X, Y)
    assert (res["statistic"], res["p_value"]) == (ref.statistic, ref.pvalue)
    assert res["test"] == "ttest" and res["n_x"] == 4 and res["n_y"] == 4


def test_welch_t_matches_hand_computation_and_scipy():
    res = two_sample_test(X, Y, "ttest", equal_var=False)
    # equal n: same t; Welch-Satterthwaite df = (5/12 + 5/3)^2 / ((5/12)^2/3 + (5/3)^2/3)
    assert res["statistic"] == pytest.approx(-math.sqrt(3.0), rel=1e-12)
    assert res["df"] == pytest.approx(75 / 17, rel=1e-12)
    assert res["p_value"] == sps.ttest_ind(X, Y, equal_var=False).pvalue
    assert res["test"] == "welch_ttest"


def test_rank_sum_matches_hand_computation_and_scipy():
    x, y = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]
    res = two_sample_test(x, y, "ranksums")
    # rank sum of x = 6, expected 3 * 7 / 2 = 10.5, SD sqrt(3 * 3 * 7 / 12)
    z = (6 - 10.5) / math.sqrt(5.25)
    assert res["statistic"] == pytest.approx(z, rel=1e-12)
    assert res["p_value"] == pytest.approx(2 * sps.norm.cdf(z), rel=1e-12)
    assert res["effect_size"] == pytest.approx(z / math.sqrt(6), rel=1e-12)
    ref = sps.ranksums(x, y)
    assert (res["statistic"], res["p_value"]) == (ref.statistic, ref.pvalue)


def test_rank_sum_is_tie_corrected():
    """0/1 flags: the rank-sum p is the tie-corrected normal approximation (scipy's
    mannwhitneyu without continuity correction), much smaller than scipy's ranksums, which
    ignores ties; all values tied gives p = 1."""
    x = [1.0] * 10 + [0.0] * 10
    y = [0.0] * 20
    res = two_sample_test(x, y, "ranksums")
    ref = sps.mannwhitneyu(x, y, alternative="two-sided", method="asymptotic", use_continuity=False)
    assert res["p_value"] == pytest.approx(ref.pvalue, rel=1e-9)
    assert res["p_value"] < 0.1 * sps.ranksums(x, y).pvalue
    assert res["statistic"] > 0  # more errors under x
    same = two_sample_test([0.0] * 5, [0.0] * 4, "ranksums")
    assert (same["statistic"], same["p_value"]) == (0.0, 1.0)


def test_mann_whitney_matches_scipy_with_ties():
    x = [True, True, False, True, False]
    y = [False, False, True, False, False, False]
    res = two_sample_test(x, y, "mannwhitneyu")
    ref = sps.mannwhitneyu(np.array(x, float), np.array(y, float), alternative="two-sided")
    assert (res["statistic"], res["p_value"]) == (ref.statistic, ref.pvalue)
    assert res["effect_size"] == pytest.approx(2 * ref.statistic / 30 - 1, rel=1e-12)
    assert res["effect_size"] > 0  # x (MMT) has more errors


def test_student_and_welch_t_with_unequal_group_sizes():
    """n_x = 5, n_y = 3: the pooled variance weighs each group by its own n - 1."""
    x, y = [1.0, 2.0, 3.0, 4.0, 5.0], [2.0, 4.0, 9.0]
    # means 3 and 5, variances 5/2 and 13, pooled (4 * 5/2 + 2 * 13) / 6 = 6
    res = two_sample_test(x, y, "ttest")
    assert res["statistic"] == pytest.approx(-2.0 / math.sqrt(6.0 * (1 / 5 + 1 / 3)), rel=1e-12)
    assert res["df"] == 6
    assert res["effect_size"] == pytest.approx(-2.0 / math.sqrt(6.0), rel=1e-12)  # Cohen's d, pooled SD
    ref = sps.ttest_ind(x, y)
    assert res["statistic"] == pytest.approx(ref.statistic, rel=1e-12)
    assert res["p_value"] == pytest.approx(ref.pvalue, rel=1e-12)
    assert (res["n_x"], res["n_y"]) == (5, 3)
    welch = two_sample_test(x, y, "ttest", equal_var=False)
    vx, vy = 2.5 / 5, 13.0 / 3  # s^2 / n per group
    assert welch["statistic"] == pytest.approx(-2.0 / math.sqrt(vx + vy), rel=1e-12)
    assert welch["df"] == pytest.approx((vx + vy) ** 2 / (vx**2 / 4 + vy**2 / 2), rel=1e-12)
    assert welch["p_value"] == pytest.approx(sps.ttest_ind(x, y, equal_var=False).pvalue, rel=1e-12)
    assert welch["effect_size"] == res["effect_size"]  # d uses the pooled SD for either test
    swapped = two_sample_test(y, x, "ttest")
    assert swapped["effect_size"] == pytest.approx(-res["effect_size"], rel=1e-12)


def test_rank_sum_with_unequal_group_sizes():
    """n_x = 5, n_y = 3 without ties (= scipy's ranksums) and with ties (= the tie-corrected
    normal approximation of scipy's mannwhitneyu)."""
    x, y = [1.0, 2.0, 3.0, 7.0, 8.0], [4.0, 5.0, 6.0]
    res = two_sample_test(x, y, "ranksums")
    # rank sum of x = 1 + 2 + 3 + 7 + 8 = 21, expected 5 * 9 / 2 = 22.5, variance 5 * 3 * 9 / 12
    z = (21.0 - 22.5) / math.sqrt(11.25)
    assert res["statistic"] == pytest.approx(z, rel=1e-12)
    assert res["p_value"] == pytest.approx(2 * sps.norm.cdf(z), rel=1e-12)
    assert res["effect_size"] == pytest.approx(z / math.sqrt(8), rel=1e-12)
    ref = sps.ranksums(x, y)
    assert res["statistic"] == pytest.approx(ref.statistic, rel=1e-12)
    assert res["p_value"] == pytest.approx(ref.pvalue, rel=1e-12)
    swapped = two_sample_test(y, x, "ranksums")
    assert swapped["statistic"] == pytest.approx(-z, rel=1e-12)
    tx, ty = [1.0, 1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    tied = two_sample_test(tx, ty, "ranksums")
    mw = sps.mannwhitneyu(tx, ty, alternative="two-sided", method="asymptotic", use_continuity=False)
    assert tied["p_value"] == pytest.approx(mw.pvalue, rel=1e-9)
    # by hand: seven 0s share rank 4, four 1s rank 9.5; x has three 1s and a 0
    n1, n2, n = 4, 7, 11
    s = 3 * 9.5 + 4.0
    var = n1 * n2 / 12.0 * ((n + 1) - ((7**3 - 7) + (4**3 - 4)) / (n * (n - 1)))
    assert tied["statistic"] == pytest.approx((s - n1 * (n + 1) / 2) / math.sqrt(var), rel=1e-12)


def test_small_or_missing_samples_give_nan_not_errors():
    res = two_sample_test([1.0], [2.0, float("nan")], "ttest")
    assert res["n_x"] == 1 and res["n_y"] == 1 and math.isnan(res["p_value"])
    res = two_sample_test([1.0, 1.0], [1.0, 1.0], "ttest")
    assert math.isnan(res["effect_size"])
    with pytest.raises(ValueError, match="test must be one of"):
        two_sample_test(X, Y, "anova")


def b_frame() -> pd.DataFrame:
    return pd.DataFrame({
        "delay_s": [0.4] * 4 + [1.0] * 4,
        "method": ["mmt", "mmt", "mdt", "mdt"] * 2,
        "stiffness_errors": [1, 2, 0, 1, 3, 2, 1, 0],
        "n_areas": [3] * 8,
        "force_error": [True, False, False, False, True, True, False, True],
        "force_errors": [1, 0, 0, 0, 2, 1, 0, 1],  # touched areas over 4 N (0..3)
        "time_error": [False] * 7 + [True],
        "max_contact_force_n": [3.0, 5.0, 2.0, 3.0, 5.0, 6.0, 3.0, 3.5],
        "task_time_s": [10.0, 12.0, 9.0, 10.0, 15.0, 16.0, 13.0, 15.5],
    })


def test_task_performance_totals_like_table_3():
    table = task_performance(b_frame())
    assert list(zip(table["delay_s"], table["method"])) == [
        (0.4, "mmt"), (0.4, "mdt"), (1.0, "mmt"), (1.0, "mdt")]
    row = table.iloc[0]
    assert row["n_rounds"] == 2
    assert row["stiffness_error_pct"] == pytest.approx(100 * 3 / 6)
    assert row["force_error_pct"] == pytest.approx(100 * 1 / 6)  # per area, as the paper counts
    assert table.iloc[2]["force_error_pct"] == pytest.approx(100 * 3 / 6)
    # without the per-area counts (an older table): the per-round flag
    flags = task_performance(b_frame().drop(columns="force_errors"))
    assert flags.iloc[0]["force_error_pct"] == pytest.approx(50.0)
    assert row["time_error_pct"] == 0.0
    assert row["max_contact_force_mean_n"] == pytest.approx(4.0)
    assert row["max_contact_force_sd_n"] == pytest.approx(math.sqrt(2.0))
    assert row["task_time_mean_s"] == pytest.approx(11.0)
    last = table.iloc[3]
    assert last["time_error_pct"] == pytest.approx(50.0)
    assert last["stiffness_error_pct"] == pytest.approx(100 * 1 / 6)


def test_experiment_b_statistics_uses_the_papers_tests():
    df = b_frame()
    res = experiment_b_statistics(df)
    assert len(res) == 2 * 5
    by = res.set_index(["delay_s", "metric"])
    assert by.loc[(0.4, "task_time_s"), "test"] == "ttest"
    assert by.loc[(0.4, "stiffness_errors"), "test"] == "ranksums"
    sub = df[df["delay_s"] == 1.0]
    ref = sps.ttest_ind(sub.loc[sub.method == "mmt", "max_contact_force_n"],
                        sub.loc[sub.method == "mdt", "max_contact_force_n"])
    assert by.loc[(1.0, "max_contact_force_n"), "statistic"] == ref.statistic
    assert by.loc[(1.0, "max_contact_force_n"), "p_value"] == ref.pvalue
    assert by.loc[(1.0, "max_contact_force_n"), "mean_mmt"] == pytest.approx(5.5)
    ref = sps.ranksums([3, 2], [1, 0])
    assert by.loc[(1.0, "stiffness_errors"), "p_value"] == ref.pvalue
    mw = experiment_b_statistics(df, nonparametric="mannwhitneyu", equal_var=False)
    assert set(mw["test"]) == {"mannwhitneyu", "welch_ttest"}
    with pytest.raises(ValueError, match="nonparametric"):
        experiment_b_statistics(df, nonparametric="kruskal")
    with pytest.raises(ValueError, match="none of the metrics"):
        experiment_b_statistics(df[["delay_s", "method"]])


def test_compare_methods_validates_input():
    df = b_frame()
    with pytest.raises(ValueError, match=r"missing column\(s\) \['nope'\]"):
        compare_methods(df, {"nope": "ttest"})
    bad = df.assign(method=["mmt", "xyz"] * 4)
    with pytest.raises(ValueError, match="'xyz'"):
        compare_methods(bad, {"task_time_s": "ttest"})
    with pytest.raises(ValueError, match="test must be one of"):
        compare_methods(df, {"task_time_s": "chi2"})


def test_group_summary_is_tidy_mean_and_sample_sd():
    df = pd.DataFrame({"delay_s": [0.2, 0.2, 0.2, 0.4], "method": ["mdt"] * 4,
                       "x": [1.0, 2.0, float("nan"), 5.0]})
    summary = group_summary(df, ["x"])
    assert list(summary.columns) == ["delay_s", "method", "metric", "n", "mean", "sd"]
    first = summary.iloc[0]
    assert (first["n"], first["mean"]) == (2, 1.5)
    assert first["sd"] == pytest.approx(math.sqrt(0.5))
    assert math.isnan(summary.iloc[1]["sd"])
