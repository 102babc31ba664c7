"""What the simulated experiments show, set against the paper's claims.

* :func:`method_comparison_a`: Experiment A per delay, MMT (limit 0) against MDT at the
  paper's compromise limit and at the predicted one: asynchrony left, distance error
  (shift at contact) and model jump, mean ± SD over all velocities and repetitions.
* :func:`preference_proxy`: a *proxy* for the paper's Table 2 (which method a subject
  preferred in a session). Simulated operators have no preference; the proxy calls the
  round of a session with the lower perceptual cost
  (:func:`mdteleop.experiments.compromise.trial_costs`: asynchrony beyond its detection
  threshold, distance error and model jump, each in threshold units) the preferred one.
  It is defined from objective metrics only and labelled as a proxy wherever shown.
* :func:`findings`: one entry per claim of the paper (abstract, §4.1.2, §4.2.2) with the
  paper's numbers, the simulated ones and a verdict from a stated rule.

Verdict rules (fixed before looking at any simulated result): ``agrees`` when the
simulated effect has the paper's direction and reaches the paper's size where the claim
states one, ``partly`` when the direction agrees but the size or significance does not,
``disagrees`` when the direction is opposite or absent, ``n/a`` without data.
Significance is two-sided p < 0.05 with the paper's tests (:mod:`.stats`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from mdteleop.config import METHOD_LABELS

from .compromise import DEFAULT_COST_MODEL, PerceptualCostModel, predict_compromise, trial_costs
from .paper import PAPER_COMPROMISE_LIMITS_M, PAPER_TABLE2_PREFERENCE_PCT, PAPER_TABLE3, for_delay
from .stats import _scipy_stats, experiment_b_statistics, pair_rows, task_performance

__all__ = [
    "ALPHA",
    "PROXY_INPUTS",
    "SMALL_DELAY_S",
    "findings",
    "findings_frame",
    "has_proxy_inputs",
    "method_comparison_a",
    "preference_proxy",
]

ALPHA = 0.05
"""Significance level of the verdicts (two-sided)."""
SMALL_DELAY_S = 0.05
"""The paper's claims concern delays above 50 ms (abstract, §4.2.2)."""
HALF_RATIO = 0.6
"""'About half the error rate': MDT/MMT rate ratio at most 0.6 counts as about half."""
FORCE_DROP_N = 0.6
"""'More than 0.6 N lower' max. contact force with MDT for delays ≥ 200 ms (§4.2.2)."""

_A_METRICS = ("asynchrony_s", "shift_at_contact_m", "model_jump_n")


def _stats(values: pd.Series) -> tuple[int, float, float]:
    v = pd.to_numeric(values, errors="coerce").astype(float).dropna().to_numpy()
    mean = float(v.mean()) if len(v) else math.nan
    sd = float(v.std(ddof=1)) if len(v) > 1 else math.nan
    return len(v), mean, sd


def _close(a: float, b: float) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)


def method_comparison_a(
    df_a: pd.DataFrame, model: PerceptualCostModel = DEFAULT_COST_MODEL, method: str = "mdt",
    *, compromise: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """MMT vs one MDT method (``method``: the paper's 'mdt' or the extension 'mdt-dt')
    per delay in Experiment A; rows of the other MDT method are left out.

    Rows per delay: ``variant`` 'MMT' (limit 0), 'MDT, paper limit' (the paper's
    compromise for that delay, when it was run) and 'MDT, predicted limit'
    (:func:`~mdteleop.experiments.compromise.predict_compromise`; 'predicted limit 0
    (= MMT)' when no shift is best); when neither a paper limit nor a non-zero prediction
    was run, 'MDT, limit X cm' for every non-zero limit run ('MDT-DT, ...' for
    ``method='mdt-dt'``). Columns ``delay_s``, ``variant``, ``limit_m``, ``n`` and
    ``<metric>_mean`` / ``<metric>_sd`` for asynchrony [s], shift at contact [m] and
    model jump [N], over all velocities. ``compromise``: the prediction of ``model`` for
    these trials when the caller has it already (else it is computed here).
    """
    df_a = pair_rows(df_a, method) if "method" in df_a.columns else df_a
    label = METHOD_LABELS[method]
    if compromise is None:
        compromise = predict_compromise(df_a, model)
    predicted = compromise.set_index("delay_s")["predicted_limit_m"]
    rows = []
    for delay, group in df_a.groupby("delay_s", sort=True):
        limits = sorted(group["limit_m"].unique())
        variants = [("MMT", 0.0)]
        paper = for_delay(PAPER_COMPROMISE_LIMITS_M, delay)
        if paper is not None and any(_close(paper, x) for x in limits):
            variants.append((f"{label}, paper limit", paper))
        if delay in predicted.index:
            best = float(predicted[delay])
            variants.append((f"{label}, predicted limit" if best > 0.0 else "predicted limit 0 (= MMT)", best))
        if len(variants) == 1 or not any(lim > 0.0 for _, lim in variants):
            # neither the paper's limit nor a non-zero prediction among the limits run: show
            # every MDT limit that was run, so the comparison is never MMT alone
            variants += [(f"{label}, limit {x * 1e2:g} cm", float(x)) for x in limits if x > 0.0]
        for name, limit in variants:
            cell = group[np.isclose(group["limit_m"].astype(float), limit)]
            if cell.empty:
                continue
            row: dict[str, Any] = {"delay_s": float(delay), "variant": name, "limit_m": limit,
                                   "n": len(cell)}
            for metric in _A_METRICS:
                _, row[f"{metric}_mean"], row[f"{metric}_sd"] = _stats(cell[metric])
            rows.append(row)
    return pd.DataFrame.from_records(rows)


PROXY_INPUTS = ("subject", "repetition", "delay_s", "method", "asynchrony_s",
                "shift_at_contact_m", "model_jump_n", "peak_master_force_n")
"""Columns :func:`preference_proxy` needs."""


def has_proxy_inputs(df_b: pd.DataFrame) -> bool:
    """Whether ``df_b`` has every column of :data:`PROXY_INPUTS`."""
    return all(column in df_b.columns for column in PROXY_INPUTS)


def preference_proxy(
    df_b: pd.DataFrame, model: PerceptualCostModel = DEFAULT_COST_MODEL, method: str = "mdt"
) -> pd.DataFrame:
    """Proxy for Table 2: share of sessions in which each method had the lower cost.

    ``method`` is the MDT method set against MMT ('mdt', the paper's, or 'mdt-dt'; its
    share is the column ``mdt_pct``). A session is one subject's MMT round and MDT round at
    one delay in one pass
    (``subject``, ``repetition``, ``delay_s``). Per round the perceptual cost of
    :func:`~mdteleop.experiments.compromise.trial_costs` is computed (first touch's
    asynchrony and shift at contact, the round's largest model jump); the round with the
    lower cost is "preferred", a tie (|Δ| < 1e-9) counts half for each; sessions with a
    missing cost (no contact) are left out. Columns: ``delay_s``, ``n_sessions``,
    ``mmt_pct``, ``mdt_pct``, ``p_value`` (two-sided exact binomial test of the untied
    sessions against 50 %, scipy.stats.binomtest), ``paper_mmt_pct``, ``paper_mdt_pct``.
    """
    missing = [c for c in PROXY_INPUTS if c not in df_b.columns]
    if missing:
        raise ValueError(f"Experiment-B rounds lack column(s) {missing}")
    costs = trial_costs(df_b, model)
    # one row per session (delay, subject, pass) with its MMT and MDT round's cost; a session
    # counts only with exactly one round of each and both costs finite
    keys = ["delay_s", "subject", "repetition"]
    rounds = costs[costs["method"].isin(("mmt", method))]
    per = rounds.groupby([*keys, "method"], sort=True)["cost"].agg(["size", "first"]).unstack("method")
    sessions = pd.DataFrame(index=per.index)
    for m, name in (("mmt", "a"), (method, "b")):
        present = ("size", m) in per.columns
        sessions[f"n_{name}"] = per[("size", m)] if present else 0
        sessions[name] = per[("first", m)] if present else math.nan
    sessions = sessions[(sessions["n_a"] == 1) & (sessions["n_b"] == 1)
                        & np.isfinite(sessions["a"]) & np.isfinite(sessions["b"])]
    tied = (sessions["a"] - sessions["b"]).abs() < 1e-9
    sessions = sessions.assign(tie=tied, mdt=~tied & (sessions["b"] < sessions["a"]),
                               mmt=~tied & ~(sessions["b"] < sessions["a"]))
    tally = sessions.groupby(level="delay_s", sort=True)[["mdt", "mmt", "tie"]].sum()
    rows = []
    for delay in sorted(costs["delay_s"].unique()):
        wins_mdt, wins_mmt, ties = (int(tally.at[delay, c]) if delay in tally.index else 0
                                    for c in ("mdt", "mmt", "tie"))
        n = wins_mdt + wins_mmt + ties
        untied = wins_mdt + wins_mmt
        p = float(_scipy_stats().binomtest(wins_mdt, untied, 0.5).pvalue) if untied else math.nan
        paper = for_delay(PAPER_TABLE2_PREFERENCE_PCT, delay) or {}
        rows.append({
            "delay_s": float(delay), "n_sessions": n,
            "mmt_pct": 100.0 * (wins_mmt + 0.5 * ties) / n if n else math.nan,
            "mdt_pct": 100.0 * (wins_mdt + 0.5 * ties) / n if n else math.nan,
            "p_value": p,
            "paper_mmt_pct": paper.get("mmt", math.nan),
            "paper_mdt_pct": paper.get("mdt", math.nan),
        })
    return pd.DataFrame.from_records(rows)


# --------------------------------------------------------------------------- findings


def _ms(delay: float) -> str:
    return f"{delay * 1e3:g} ms"


def _p(p: float) -> str:
    if p is None or not math.isfinite(p):
        return "p n/a"
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def _finding(claim: str, paper: str, simulated: str, verdict: str) -> dict[str, str]:
    return {"claim": claim, "paper": paper, "simulation": simulated, "verdict": verdict}


def _verdict(directions: list[bool], sizes: list[bool]) -> str:
    """agrees: all in direction and size; partly: all in direction; else disagrees."""
    if not directions:
        return "n/a"
    if all(directions) and all(sizes):
        return "agrees"
    if all(directions):
        return "partly"
    if any(directions):
        return "partly (mixed across delays)"
    return "disagrees"


def _findings_a(df_a: pd.DataFrame, method: str = "mdt",
                comparison: pd.DataFrame | None = None,
                compromise: pd.DataFrame | None = None) -> list[dict[str, str]]:
    out = []
    label = METHOD_LABELS[method]
    df_a = pair_rows(df_a, method) if "method" in df_a.columns else df_a
    if compromise is None:
        compromise = predict_compromise(df_a)
    if comparison is None:
        comparison = method_comparison_a(df_a, method=method, compromise=compromise)
    mmt = comparison[comparison["variant"] == "MMT"]
    if len(mmt):
        parts = [f"{_ms(r.delay_s)}: {r.asynchrony_s_mean * 1e3:.0f} ms"
                 for r in mmt.itertuples()]
        ok = [abs(r.asynchrony_s_mean - r.delay_s) <= 0.25 * r.delay_s for r in mmt.itertuples()]
        out.append(_finding(
            "Under MMT the haptic contact leads the video by about Td (§2.1, Fig. 2)",
            "asynchrony ≈ Td",
            "MMT asynchrony (visual − haptic), mean: " + "; ".join(parts),
            _verdict(ok, ok)))
    paper_mdt = comparison[comparison["variant"] == f"{label}, paper limit"]
    if len(mmt) and len(paper_mdt):
        parts, direction = [], []
        for r in paper_mdt.itertuples():
            base = mmt[np.isclose(mmt["delay_s"], r.delay_s)].iloc[0]
            parts.append(f"{_ms(r.delay_s)}: {base.asynchrony_s_mean * 1e3:.0f} → "
                         f"{r.asynchrony_s_mean * 1e3:.0f} ms, jump "
                         f"{base.model_jump_n_mean:.2f} → {r.model_jump_n_mean:.2f} N at "
                         f"{r.limit_m * 1e2:g} cm")
            direction.append(abs(r.asynchrony_s_mean) < abs(base.asynchrony_s_mean)
                             and r.model_jump_n_mean <= base.model_jump_n_mean)
        out.append(_finding(
            "MDT compensates the asynchrony and reduces the model jump (§3.1)",
            "asynchrony and jump reduced at the compromise limits",
            f"MMT → {label} (paper's limit): " + "; ".join(parts),
            _verdict(direction, direction)))
    known = compromise[compromise["paper_limit_m"].notna()]
    if len(known):
        parts = [f"{_ms(r.delay_s)}: {'≥ ' if r.at_largest_limit else ''}{r.predicted_limit_m * 1e2:g} cm "
                 f"(paper {r.paper_limit_m * 1e2:g} cm)" for r in known.itertuples()]
        if known["at_largest_limit"].any():
            parts[-1] += " (≥: the largest limit run, the cost may fall further beyond it)"
        same = [_close(r.predicted_limit_m, r.paper_limit_m) for r in known.itertuples()]
        grows = list(known["predicted_limit_m"]) == sorted(known["predicted_limit_m"])
        verdict = ("agrees" if all(same) else
                   "partly (the limit grows with the delay)" if grows and any(
                       r.predicted_limit_m > 0 for r in known.itertuples()) else "disagrees")
        out.append(_finding(
            "Optimal shift-limit compromise 2/3/5 cm at 50/200/400 ms (§4.1.2)",
            "2, 3, 5 cm",
            "predicted by the perceptual cost model: " + "; ".join(parts), verdict))
    return out


def _method_pairs(perf: pd.DataFrame, stats_b: pd.DataFrame, column: str, metric: str,
                  method: str = "mdt"):
    """Per delay with both methods: (delay_s, MMT value, ``method``'s value, p-value of
    ``metric``, the paper's (MMT, MDT) values of ``column`` or None)."""
    # the columns taken out once and the rows found with numpy (a pandas selection per
    # delay in both tables was most of the Experiment-B findings' time)
    perf_delay = perf["delay_s"].to_numpy(dtype=float)
    perf_method = perf["method"].to_numpy()
    values = perf[column].to_numpy(dtype=float)
    stat_metric = stats_b["metric"].to_numpy()
    stat_delay = stats_b["delay_s"].to_numpy(dtype=float)
    stat_p = stats_b["p_value"].to_numpy(dtype=float)
    for delay in sorted(perf["delay_s"].unique()):
        rows = {perf_method[i]: i for i in np.flatnonzero(np.isclose(perf_delay, delay))}
        if not {"mmt", method} <= set(rows):
            continue
        a, b = float(values[rows["mmt"]]), float(values[rows[method]])
        hit = np.flatnonzero((stat_metric == metric) & np.isclose(stat_delay, delay))
        p = float(stat_p[hit[0]]) if len(hit) else math.nan
        paper = for_delay(PAPER_TABLE3, delay)
        yield delay, a, b, p, ((paper["mmt"][column], paper["mdt"][column]) if paper else None)


def _rate_finding(perf: pd.DataFrame, stats_b: pd.DataFrame, column: str, metric: str,
                  label: str, method: str = "mdt") -> dict[str, str]:
    parts, paper_parts, direction, size = [], [], [], []
    for delay, a, b, p, paper in _method_pairs(perf, stats_b, column, metric, method):
        if delay <= SMALL_DELAY_S + 1e-12:
            continue
        ratio = b / a if a > 0 else (math.inf if b > 0 else math.nan)
        parts.append(f"{_ms(delay)}: {a:.1f} % → {b:.1f} % ({_p(p)})")
        if paper:
            paper_parts.append(f"{_ms(delay)}: {paper[0]:g} → {paper[1]:g} %")
        direction.append(b < a)
        size.append(math.isfinite(ratio) and ratio <= HALF_RATIO)
    return _finding(
        f"MDT about halves the {label} error rate for delays > 50 ms (abstract, Table 3)",
        "; ".join(paper_parts) or "–",
        f"MMT → {METHOD_LABELS[method]}: " + ("; ".join(parts) or "no delays > 50 ms"),
        _verdict(direction, size))


def _findings_b(df_b: pd.DataFrame, method: str = "mdt", stats_b: pd.DataFrame | None = None,
                proxy: pd.DataFrame | None = None,
                perf: pd.DataFrame | None = None) -> list[dict[str, str]]:
    out = []
    label = METHOD_LABELS[method]
    df_b = pair_rows(df_b, method)
    if perf is None:
        perf = task_performance(df_b)
    if stats_b is None:
        stats_b = experiment_b_statistics(df_b, methods=("mmt", method))
    if proxy is None:
        proxy = preference_proxy(df_b, method=method) if has_proxy_inputs(df_b) else pd.DataFrame()
    if len(proxy):
        above = proxy[proxy["delay_s"] > SMALL_DELAY_S + 1e-12]
        parts = [f"{_ms(r.delay_s)}: {label} {r.mdt_pct:.0f} % ({_p(r.p_value)})"
                 for r in proxy.itertuples()]
        direction = [r.mdt_pct > 50.0 for r in above.itertuples()]
        size = [r.mdt_pct > 50.0 and r.p_value < ALPHA for r in above.itertuples()]
        out.append(_finding(
            "Users prefer MDT once the delay exceeds 50 ms (abstract, Table 2)",
            "MDT 59/71/97/91 % at 50/200/400/1000 ms",
            "PROXY (lower perceptual cost in the session, not a preference): "
            + "; ".join(parts),
            _verdict(direction, size)))
    if "stiffness_error_pct" in perf:
        out.append(_rate_finding(perf, stats_b, "stiffness_error_pct", "stiffness_errors",
                                 "stiffness-identification", method))
    if "force_error_pct" in perf:
        out.append(_rate_finding(perf, stats_b, "force_error_pct", "force_errors", "force", method))
    parts, paper_parts, direction, size = [], [], [], []
    for delay, a, b, p, paper in _method_pairs(perf, stats_b, "max_contact_force_mean_n",
                                               "max_contact_force_n", method):
        if delay < 0.2 - 1e-12:
            continue
        parts.append(f"{_ms(delay)}: {a:.2f} → {b:.2f} N ({_p(p)})")
        if paper:
            paper_parts.append(f"{_ms(delay)}: {paper[0]:g} → {paper[1]:g} N")
        direction.append(b < a)
        size.append(a - b >= FORCE_DROP_N - 1e-9 and p < ALPHA)
    if direction:
        out.append(_finding(
            "Mean max. contact force more than 0.6 N lower with MDT for delays ≥ 200 ms "
            "(§4.2.2)", "; ".join(paper_parts), f"MMT → {label}: " + "; ".join(parts),
            _verdict(direction, size)))
    parts, paper_parts, direction, size = [], [], [], []
    for delay, a, b, p, paper in _method_pairs(perf, stats_b, "task_time_mean_s", "task_time_s",
                                               method):
        parts.append(f"{_ms(delay)}: {a:.2f} → {b:.2f} s ({_p(p)})")
        if paper:
            paper_parts.append(f"{_ms(delay)}: {paper[0]:g} → {paper[1]:g} s")
        if delay > SMALL_DELAY_S + 1e-12:
            direction.append(b < a)
            size.append(b < a and (delay < 0.4 - 1e-12 or p < ALPHA))
    if direction:
        out.append(_finding(
            "Shorter task time with MDT for delays > 50 ms, significant at 400 and 1000 ms "
            "(§4.2.2)", "; ".join(paper_parts), f"MMT → {label}: " + "; ".join(parts),
            _verdict(direction, size)))
    return out


def findings(df_a: pd.DataFrame | None = None,
             df_b: pd.DataFrame | None = None, method: str = "mdt", *,
             comparison_a: pd.DataFrame | None = None,
             statistics_b: pd.DataFrame | None = None,
             proxy_b: pd.DataFrame | None = None,
             compromise_a: pd.DataFrame | None = None,
             performance_b: pd.DataFrame | None = None) -> list[dict[str, str]]:
    """The paper's claims with the simulated numbers and a verdict (see module docstring).

    ``method``: the MDT method whose trials stand for the paper's MDT ('mdt', the paper's,
    by default; 'mdt-dt' sets the extension against the same claims); the other one's rows
    are left out. Each entry: ``claim``, ``paper`` (the paper's numbers), ``simulation``
    (ours, with p-values where the paper tests) and ``verdict``.

    A caller that has shown them already passes the results of the same trials, so they
    are not computed twice: ``comparison_a`` = :func:`method_comparison_a` of ``df_a`` and
    ``method``, ``statistics_b`` = :func:`~mdteleop.experiments.stats.experiment_b_statistics`
    of MMT vs ``method`` in ``df_b``, ``proxy_b`` = :func:`preference_proxy` of ``df_b`` and
    ``method`` (an empty frame when ``df_b`` lacks :data:`PROXY_INPUTS`),
    ``compromise_a`` = :func:`~mdteleop.experiments.compromise.predict_compromise` of MMT
    and ``method`` in ``df_a`` (default cost model), ``performance_b`` =
    :func:`~mdteleop.experiments.stats.task_performance` of MMT and ``method`` in ``df_b``.
    Each one left out (None) is computed here.
    """
    if df_a is None and df_b is None:
        raise ValueError("findings needs df_a or df_b")
    out: list[dict[str, str]] = []
    if df_a is not None:
        out += _findings_a(df_a, method, comparison_a, compromise_a)
    if df_b is not None:
        out += _findings_b(df_b, method, statistics_b, proxy_b, performance_b)
    return out


def findings_frame(items: list[Mapping[str, str]]) -> pd.DataFrame:
    """:func:`findings` as a table (columns claim, paper, simulation, verdict)."""
    return pd.DataFrame.from_records(list(items), columns=["claim", "paper", "simulation",
                                                            "verdict"])

