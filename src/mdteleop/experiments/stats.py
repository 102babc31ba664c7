"""Statistics of the experiments: MMT vs MDT per delay, group summaries, Table-3 rates.

The paper (§4.2.1) compares the methods per delay with a two-sample t-test for parametric
data (max. contact force, task time) and a Wilcoxon rank-sum test for non-parametric data
(error counts/rates). Here:

* ``"ttest"``: :func:`scipy.stats.ttest_ind`; Student's test (pooled variance) by
  default, as in the paper; ``equal_var=False`` gives Welch's test, which does not assume
  equal variances and is the safer choice when group sizes or spreads differ.
  Effect size: Cohen's d with the pooled SD.
* ``"ranksums"``: the Wilcoxon rank-sum test (the paper's), normal approximation with the
  tie correction of the variance; without ties it equals :func:`scipy.stats.ranksums`,
  which has no tie correction and overstates p for tied data such as 0/1 error flags or
  0-3 error counts. Effect size: r = z / sqrt(n_x + n_y).
* ``"mannwhitneyu"``: :func:`scipy.stats.mannwhitneyu` (two-sided, the same test as the
  rank-sum; scipy corrects the normal approximation for ties, which matters for 0/1
  error flags). Effect size: rank-biserial correlation 2U/(n_x n_y) - 1.

Signs: x is the first method (MMT), y the second (MDT); a positive statistic or effect
size means larger values under MMT. Missing values (NaN) are dropped per metric; a test
needs at least two values per group for the t-test and one for the rank tests, otherwise
its results are NaN. All results are tidy :class:`pandas.DataFrame` objects.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from mdteleop.config import METHODS as ALL_METHODS

__all__ = [
    "EXPERIMENT_A_METRICS",
    "EXPERIMENT_B_TESTS",
    "METHODS",
    "METHOD_ORDER",
    "TESTS",
    "compare_methods",
    "experiment_b_statistics",
    "group_summary",
    "mdt_methods",
    "pair_rows",
    "task_performance",
    "two_sample_test",
]

METHODS: tuple[str, str] = ("mmt", "mdt")
"""Method labels compared by default (first = x, second = y): the paper's MMT vs MDT."""
METHOD_ORDER: tuple[str, ...] = ALL_METHODS
"""Order of the methods in tables: mmt, mdt, mdt-dt."""


def pair_rows(df: pd.DataFrame, method: str, *, method_col: str = "method") -> pd.DataFrame:
    """The rows of MMT and of one MDT method (``'mdt'`` or ``'mdt-dt'``): the pair every
    analysis compares. Experiment A's limit 0 rows are MMT and belong to every pair."""
    if method not in ALL_METHODS or method == "mmt":
        raise ValueError(f"method must be an MDT method ('mdt' or 'mdt-dt'), got {method!r}")
    _require(df, [method_col])
    return df[df[method_col].isin(("mmt", method))]


def mdt_methods(df: pd.DataFrame, *, method_col: str = "method") -> list[str]:
    """The MDT methods present in ``df``, in :data:`METHOD_ORDER`."""
    present = set(df[method_col].dropna()) if method_col in df else set()
    return [m for m in METHOD_ORDER if m != "mmt" and m in present]
TESTS = ("ttest", "ranksums", "mannwhitneyu")
EXPERIMENT_A_METRICS: tuple[str, ...] = ("asynchrony_s", "shift_at_contact_m", "model_jump_n")
"""Objective counterparts of the paper's Fig. 6: asynchrony [s], distance error [m], jump [N]."""
EXPERIMENT_B_TESTS: dict[str, str] = {
    "stiffness_errors": "ranksums",
    "force_errors": "ranksums",
    "time_error": "ranksums",
    "max_contact_force_n": "ttest",
    "task_time_s": "ttest",
}
"""Experiment-B metric -> test (the paper's choice of parametric / non-parametric)."""


def _require(df: pd.DataFrame, columns: Sequence[str]) -> None:
    if not isinstance(df, pd.DataFrame):
        raise ValueError(f"expected a pandas DataFrame, got {type(df).__name__}")
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"missing column(s) {missing}; have {list(df.columns)}")


def _floats(data) -> np.ndarray:
    """Float array of ``data``, missing values as NaN (bools become 0/1)."""
    if (isinstance(data, (pd.Series, np.ndarray)) and isinstance(data.dtype, np.dtype)
            and data.dtype.kind == "f"):
        # already numbers: the array the conversion below gives, without building a
        # Series and converting it
        return np.asarray(data, dtype=float)
    series = pd.Series(data)
    if series.dtype == object:
        series = series.map(lambda v: np.nan if v is None else v)
    return pd.to_numeric(series).astype(float).to_numpy()


def _without_nan(values: np.ndarray) -> np.ndarray:
    return values[~np.isnan(values)]


def _values(data) -> np.ndarray:
    """Float array of ``data`` without missing values (bools become 0/1)."""
    return _without_nan(_floats(data))


def _column(group: pd.DataFrame, column: str) -> np.ndarray:
    """:func:`_values` of a column, empty when the column is absent."""
    return _values(group[column]) if column in group else np.array([])


def _scipy_stats():
    """:mod:`scipy.stats`, imported on the first test: the import takes about 0.5 s and
    group summaries, Table-3 rates and the whole Experiment-A report need none of it."""
    from scipy import stats

    return stats


def two_sample_test(x, y, test: str = "ttest", *, equal_var: bool = True) -> dict:
    """Compare samples ``x`` and ``y`` (array-likes of numbers or bools).

    Returns ``test``, ``n_x``, ``n_y``, ``statistic``, ``df`` (t-test degrees of freedom,
    else NaN), ``p_value`` (two-sided), ``effect_size`` and ``effect_size_name``.
    """
    if test not in TESTS:
        raise ValueError(f"test must be one of {TESTS}, got {test!r}")
    xs, ys = _values(x), _values(y)
    out = {"test": test, "n_x": len(xs), "n_y": len(ys), "statistic": math.nan,
           "df": math.nan, "p_value": math.nan, "effect_size": math.nan,
           "effect_size_name": {"ttest": "cohen_d", "ranksums": "r",
                                "mannwhitneyu": "rank_biserial"}[test]}
    if test == "ttest" and equal_var is False:
        out["test"] = "welch_ttest"
    needed = 2 if test == "ttest" else 1
    if len(xs) < needed or len(ys) < needed:
        return out
    sps = _scipy_stats()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if test == "ttest":
            res = sps.ttest_ind(xs, ys, equal_var=equal_var)
            out["df"] = float(res.df)
            pooled = math.sqrt(
                ((len(xs) - 1) * xs.var(ddof=1) + (len(ys) - 1) * ys.var(ddof=1))
                / (len(xs) + len(ys) - 2)
            )
            if pooled > 0.0:
                out["effect_size"] = float((xs.mean() - ys.mean()) / pooled)
        elif test == "ranksums":
            res = _rank_sum(xs, ys)
            out["effect_size"] = float(res.statistic / math.sqrt(len(xs) + len(ys)))
        else:
            res = sps.mannwhitneyu(xs, ys, alternative="two-sided")
            out["effect_size"] = float(2.0 * res.statistic / (len(xs) * len(ys)) - 1.0)
    out["statistic"] = float(res.statistic)
    out["p_value"] = float(res.pvalue)
    return out


class _RankSum:
    __slots__ = ("statistic", "pvalue")

    def __init__(self, statistic: float, pvalue: float) -> None:
        self.statistic, self.pvalue = statistic, pvalue


def _rank_sum(xs: np.ndarray, ys: np.ndarray) -> _RankSum:
    """Wilcoxon rank-sum z and two-sided p (normal approximation) with the tie correction
    of the variance, n1 n2 / 12 [(N + 1) - sum(t^3 - t) / (N (N - 1))].

    Without ties this is :func:`scipy.stats.ranksums`, computed the same way (the tests
    check equality); with ties (0/1 error flags, 0-3 error counts) scipy's ``ranksums``
    overstates the variance and so the p-value, by orders of magnitude for binary data.
    All values tied: z = 0, p = 1.
    """
    sps = _scipy_stats()
    n1, n2 = len(xs), len(ys)
    n = n1 + n2
    ranked = sps.rankdata(np.concatenate((xs, ys)))
    s = np.sum(ranked[:n1], axis=0)
    expected = n1 * (n + 1) / 2.0
    _, t = np.unique(ranked, return_counts=True)
    ties = float(np.sum(t.astype(np.float64) ** 3 - t))
    if ties == 0.0:
        var = n1 * n2 * (n1 + n2 + 1) / 12.0  # scipy.stats.ranksums' expression
    else:
        var = n1 * n2 / 12.0 * ((n + 1) - ties / (n * (n - 1)))
    if not var > 0.0:
        return _RankSum(0.0, 1.0)
    z = (s - expected) / np.sqrt(var)
    return _RankSum(float(z), float(2 * sps.norm.sf(abs(z))))


def compare_methods(
    df: pd.DataFrame,
    tests: Mapping[str, str],
    *,
    by: str = "delay_s",
    method_col: str = "method",
    methods: tuple[str, str] = METHODS,
    equal_var: bool = True,
) -> pd.DataFrame:
    """Per value of ``by``: compare ``methods[0]`` (x) with ``methods[1]`` (y) per metric.

    ``tests`` maps metric column -> test name (see :data:`TESTS`). Returns one row per
    (``by`` value, metric) with ``n``, mean and SD of each method (suffixes ``_<method>``),
    and the columns of :func:`two_sample_test`.
    """
    if not isinstance(tests, Mapping) or not tests:
        raise ValueError(f"tests must be a non-empty dict metric -> test, got {tests!r}")
    _require(df, [by, method_col, *tests])
    if len(methods) != 2 or methods[0] == methods[1]:
        raise ValueError(f"methods must be two different labels, got {methods!r}")
    unknown = sorted(set(df[method_col].dropna()) - set(methods))
    if unknown:
        raise ValueError(f"{method_col} has values {unknown} besides {list(methods)}")
    a, b = methods
    rows = []
    # each metric column converted once and each group's rows of a method picked by a
    # mask: selecting the rows of a trial table per group and metric copied every column
    # (most of a report's statistics time)
    grouped = df.groupby(by, sort=True)
    codes = grouped.ngroup().to_numpy()
    method = df[method_col].to_numpy()
    is_a, is_b = method == a, method == b
    columns = {metric: _floats(df[metric]) for metric in tests}
    for g, key in enumerate(grouped.size().index):
        in_group = codes == g
        of_a, of_b = in_group & is_a, in_group & is_b
        for metric, test in tests.items():
            xs, ys = _without_nan(columns[metric][of_a]), _without_nan(columns[metric][of_b])
            result = two_sample_test(xs, ys, test, equal_var=equal_var)
            rows.append({
                by: key, "metric": metric,
                f"n_{a}": len(xs), f"mean_{a}": _mean(xs), f"sd_{a}": _sd(xs),
                f"n_{b}": len(ys), f"mean_{b}": _mean(ys), f"sd_{b}": _sd(ys),
                **{k: v for k, v in result.items() if k not in ("n_x", "n_y")},
            })
    return pd.DataFrame.from_records(rows)


def experiment_b_statistics(
    df_b: pd.DataFrame, *, equal_var: bool = True, nonparametric: str = "ranksums",
    methods: tuple[str, str] = METHODS,
) -> pd.DataFrame:
    """``methods[0]`` vs ``methods[1]`` (default MMT vs MDT) per delay for the
    Experiment-B metrics present in ``df_b``; rows of other methods are left out.

    Uses :data:`EXPERIMENT_B_TESTS` (t-test for max. contact force and task time, rank
    test for error counts/flags); ``nonparametric`` selects ``"ranksums"`` (the paper's
    Wilcoxon rank-sum) or ``"mannwhitneyu"`` for the latter.
    """
    if nonparametric not in ("ranksums", "mannwhitneyu"):
        raise ValueError(
            f"nonparametric must be 'ranksums' or 'mannwhitneyu', got {nonparametric!r}"
        )
    tests = {
        metric: (test if test == "ttest" else nonparametric)
        for metric, test in EXPERIMENT_B_TESTS.items()
        if metric in df_b.columns
    }
    if not tests:
        raise ValueError(f"df_b has none of the metrics {list(EXPERIMENT_B_TESTS)}")
    _require(df_b, ["method"])
    rows = df_b[df_b["method"].isin(methods)]
    return compare_methods(rows, tests, equal_var=equal_var, methods=methods)


def _mean(values: np.ndarray) -> float:
    return float(values.mean()) if len(values) else math.nan


def _sd(values: np.ndarray) -> float:
    return float(values.std(ddof=1)) if len(values) > 1 else math.nan


def group_summary(
    df: pd.DataFrame, metrics: Sequence[str], by: Sequence[str] = ("delay_s", "method")
) -> pd.DataFrame:
    """Tidy mean ± SD (sample SD, ddof=1) per group and metric.

    Columns: the ``by`` columns, ``metric``, ``n`` (non-missing values), ``mean``, ``sd``
    (NaN for n < 2), in the metric's own units.
    """
    by = list(by)
    _require(df, [*by, *metrics])
    rows = []
    for key, group in df.groupby(by, sort=True):
        key = key if isinstance(key, tuple) else (key,)
        for metric in metrics:
            values = _values(group[metric])
            rows.append({**dict(zip(by, key)), "metric": metric, "n": len(values),
                         "mean": _mean(values), "sd": _sd(values)})
    return pd.DataFrame.from_records(rows)


def task_performance(df_b: pd.DataFrame, *, n_areas: int = 3) -> pd.DataFrame:
    """Counterpart of the paper's Table 3 per delay and method.

    Columns: ``delay_s``, ``method``, ``n_rounds``,
    ``stiffness_error_pct`` = 100 · Σ stiffness_errors / Σ areas (total rate over all
    identifications; areas per round from the ``n_areas`` column if present, else the
    argument), ``force_error_pct`` = 100 · Σ force_errors / Σ areas (touched areas whose
    max. master force exceeded 4 N, over all areas, as the paper counts them; from the
    ``force_error`` flag per round when ``force_errors`` is absent),
    ``time_error_pct`` = 100 · share of rounds over 15 s, ``max_contact_force_mean_n`` /
    ``_sd_n`` [N] and ``task_time_mean_s`` / ``_sd_s`` [s]. Rates of absent metrics are NaN.
    """
    _require(df_b, ["delay_s", "method"])
    if isinstance(n_areas, bool) or not isinstance(n_areas, int) or n_areas < 1:
        raise ValueError(f"n_areas must be an int >= 1, got {n_areas!r}")
    rows = []
    for (delay, method), group in df_b.groupby(["delay_s", "method"], sort=True):
        row = {"delay_s": delay, "method": method, "n_rounds": len(group)}
        if "stiffness_errors" in group:
            row["stiffness_error_pct"] = _per_area_pct(group, "stiffness_errors", n_areas)
        else:
            row["stiffness_error_pct"] = math.nan
        if "force_errors" in group and group["force_errors"].notna().any():
            row["force_error_pct"] = _per_area_pct(group, "force_errors", n_areas)
        else:
            values = _column(group, "force_error")
            row["force_error_pct"] = _pct(values.sum(), len(values))
        values = _column(group, "time_error")
        row["time_error_pct"] = _pct(values.sum(), len(values))
        for metric, unit in (("max_contact_force", "n"), ("task_time", "s")):
            values = _column(group, f"{metric}_{unit}")
            row[f"{metric}_mean_{unit}"] = _mean(values)
            row[f"{metric}_sd_{unit}"] = _sd(values)
        rows.append(row)
    methods = {m: i for i, m in enumerate(METHOD_ORDER)}
    frame = pd.DataFrame.from_records(rows)
    order = frame["method"].map(lambda m: methods.get(m, len(methods)))
    return (frame.assign(_o=order).sort_values(["delay_s", "_o", "method"], kind="mergesort")
            .drop(columns="_o").reset_index(drop=True))


def _per_area_pct(group: pd.DataFrame, column: str, n_areas: int) -> float:
    """100 · Σ column / Σ areas over the rounds with a value (areas per round from the
    ``n_areas`` column if present, else the argument)."""
    areas = group["n_areas"] if "n_areas" in group else pd.Series(n_areas, group.index)
    ok = group[column].notna()
    return _pct(group.loc[ok, column].sum(), areas[ok].sum())


def _pct(count: float, total: float) -> float:
    return 100.0 * float(count) / float(total) if total else math.nan
