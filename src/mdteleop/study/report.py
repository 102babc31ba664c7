"""``mdteleop study report DIR...``: the paper's results from people's data (Fig. 6, Table 2,
Table 3, Fig. 8), each beside the simulated prediction of the same plan and the paper's value.

People's data: the completed main rounds of every participant in the directories (aborted
runs, the reference and the training are left out). The simulated prediction runs every one
of those rounds' conditions (same seeds, same liver draws) with the simulated operator of
``mdteleop experiment`` (:func:`~mdteleop.experiments.trial.run_condition`) and answers the
questions as the dry run's participant does (:class:`~mdteleop.study.protocol.SimParticipant`:
ratings from the perceptual cost model). The statistics are those of the simulated experiments
(:mod:`mdteleop.experiments.stats`: two-sample t-test, Wilcoxon rank-sum; preference with an
exact binomial test as in :func:`~mdteleop.experiments.findings.preference_proxy`); the figure
helpers are :mod:`mdteleop.report.figures`'.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.stats as sps

from mdteleop.experiments.compromise import RATING_LABELS, trial_costs
from mdteleop.experiments.findings import preference_proxy
from mdteleop.experiments.paper import (
    PAPER_COMPROMISE_LIMITS_M,
    PAPER_TABLE2_PREFERENCE_PCT,
    PAPER_TABLE3,
    for_delay,
)
from mdteleop.experiments.stats import experiment_b_statistics, group_summary, task_performance
from mdteleop.report.figures import _delay_label, _save, format_p
from mdteleop.report.markdown import REPORT_FILE, _mean_sd, _num, markdown_table

from .data import STUDY_FILE, read_tsv
from .protocol import answer_errors

__all__ = ["ReportError", "load_study", "simulate_rounds", "write_study_report", "rating_compromise"]


class ReportError(ValueError):
    pass


def _num_frame(rows: list[dict]) -> pd.DataFrame:
    df = pd.DataFrame.from_records(rows)
    for c in df.columns:
        if c == "participant_id" or pd.api.types.is_numeric_dtype(df[c]):
            continue
        try:
            df[c] = pd.to_numeric(df[c].replace({"n/a": np.nan, "true": 1, "false": 0}))
        except (ValueError, TypeError):
            pass
    return df


def load_study(dirs: list[Path]) -> tuple[str, pd.DataFrame, pd.DataFrame, list[dict]]:
    """(experiment, completed main rounds, preference rows, plans) of the merged directories."""
    experiment = None
    rounds, prefs, plans = [], [], []
    seen: set[str] = set()
    for d in dirs:
        f = d / STUDY_FILE
        if not f.is_file():
            raise ReportError(f"{str(d)!r} is not a study directory (no {STUDY_FILE})")
        try:
            study = json.loads(f.read_text())
        except (OSError, ValueError):
            raise ReportError(f"{str(f)!r} is unreadable") from None
        exp = study.get("experiment")
        if experiment is not None and exp != experiment:
            raise ReportError(f"{str(d)!r} holds experiment {exp!r}, the others {experiment!r}: report one experiment at a time")
        experiment = exp
        for sub in sorted(d.glob("sub-*/beh")):
            pid = sub.parent.name[4:]
            if pid in seen:
                raise ReportError(f"participant {pid} appears in more than one directory")
            seen.add(pid)
            tsv = sub / f"sub-{pid}_task-{exp}_beh.tsv"
            plan = sub / f"sub-{pid}_task-{exp}_plan.json"
            if not tsv.exists():
                continue
            rows = [r for r in read_tsv(tsv) if r["status"] == "completed" and r["phase"] == "main"]
            rounds += rows
            if plan.exists():
                plans.append(json.loads(plan.read_text()))
            ptsv = sub / f"sub-{pid}_task-{exp}_desc-preference_beh.tsv"
            if ptsv.exists():
                prefs += read_tsv(ptsv)
    if experiment is None:
        raise ReportError("no study directory given")
    if not rounds:
        raise ReportError("no completed rounds in " + ", ".join(repr(str(d)) for d in dirs))
    df = _num_frame(rounds)
    pf = _num_frame(prefs) if prefs else pd.DataFrame()
    return experiment, df, pf, plans


def simulate_rounds(df: pd.DataFrame, plans: list[dict]) -> pd.DataFrame:
    """The simulated operator's rows for the same rounds (same conditions and seeds), with the
    answers the dry run's participant gives."""
    from mdteleop.experiments.trial import run_condition

    from .protocol import SimParticipant, _base_row

    entries = {(p["participant_id"], e["index"]): e for p in plans for e in p["rounds"]}
    sim = SimParticipant()
    out = []
    import asyncio

    for _, r in df.iterrows():
        e = entries.get((r["participant_id"], int(r["index"])))
        if e is None:
            continue
        cond = {k: v for k, v in e.items() if k not in ("phase", "index", "delay_index", "pass")}
        row = {**r.to_dict(), **run_condition(cond)}
        if e["experiment"] == "A":
            row["rating"] = asyncio.run(sim.show({"id": "rating-x"}, {"row": row}))["rating"]
        else:
            ans = asyncio.run(sim.show({"id": "stiffness-x"}, {"row": row}))
            row["answer_errors"] = row["stiffness_errors"] = answer_errors(e, ans)
            lk = asyncio.run(sim.show({"id": "likert-x"}, {"row": row}))
            row.update(s1=lk["s1"], s2=lk["s2"])
        out.append(row)
    _ = _base_row  # the same row layout as the study's
    return pd.DataFrame.from_records(out)


def rating_compromise(df: pd.DataFrame) -> pd.DataFrame:
    """Per delay the shift limit with the best mean rating (velocities weighted equally; the
    smaller limit on a tie), as the paper reads Fig. 6."""
    cells = df.groupby(["delay_s", "limit_m", "velocity_m_per_s"])["rating"].mean()
    curve = cells.groupby(["delay_s", "limit_m"]).mean().reset_index()
    rows = []
    for delay, c in curve.groupby("delay_s"):
        best = c.sort_values(["rating", "limit_m"], ascending=[False, True], kind="mergesort").iloc[0]
        rows.append({"delay_s": delay, "limit_m": float(best["limit_m"]), "rating": float(best["rating"])})
    return pd.DataFrame.from_records(rows)


def _fig6(people: pd.DataFrame, sim: pd.DataFrame | None, figures: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    delays = sorted(people["delay_s"].unique())
    fig = Figure(figsize=(4.2 * len(delays), 3.6), layout="constrained")
    axes = fig.subplots(1, len(delays), squeeze=False)[0]
    colours = {0.05: "#1f77b4", 0.1: "#ff7f0e", 0.2: "#2ca02c", 0.35: "#d62728"}
    for ax, delay in zip(axes, delays):
        for v, g in people[people["delay_s"] == delay].groupby("velocity_m_per_s"):
            s = g.groupby("limit_m")["rating"].agg(["mean", "std"]).reset_index()
            ax.errorbar(s["limit_m"] * 100, s["mean"], yerr=s["std"].fillna(0), marker="o", capsize=3,
                        color=colours.get(round(v, 2)), label=f"{v * 100:g} cm/s")
            if sim is not None:
                q = sim[(sim["delay_s"] == delay) & (sim["velocity_m_per_s"] == v)].groupby("limit_m")["rating"].mean()
                ax.plot(q.index * 100, q.values, ls=":", color=colours.get(round(v, 2)))
        ax.set_title(_delay_label(delay))
        ax.set_xlabel("shift limit [cm] (0 = MMT)")
        ax.set_ylim(0.8, 5.2)
        ax.set_yticks([1, 2, 3, 4, 5])
    axes[0].set_ylabel("naturalness rating (mean ± SD)")
    axes[-1].legend(title="velocity (dotted: simulated)", fontsize=7)
    return _save(fig, figures, "study_fig6")


def _rel(paths: list[Path], out: Path) -> str:
    return f"![Fig. 6 counterpart]({paths[0].relative_to(out).as_posix()})"


def _report_a(people: pd.DataFrame, sim: pd.DataFrame | None, out: Path) -> list[str]:
    lines = ["## Experiment A: naturalness vs. shift limit (Fig. 6)", ""]
    n = people["participant_id"].nunique()
    lines.append(f"{n} participant(s), {len(people)} rated rounds. Ratings: "
                 + "; ".join(f"{k} {v}" for k, v in RATING_LABELS.items()) + ".")
    lines += ["", _rel(_fig6(people, sim, out / "figures"), out), ""]
    summ = group_summary(people, ["rating"], by=("delay_s", "velocity_m_per_s", "limit_m"))
    simm = sim.groupby(["delay_s", "velocity_m_per_s", "limit_m"])["rating"].mean() if sim is not None else None
    rows = []
    for _, r in summ.iterrows():
        key = (r["delay_s"], r["velocity_m_per_s"], r["limit_m"])
        rows.append([f"{r['delay_s'] * 1e3:g}", f"{r['velocity_m_per_s'] * 100:g}", f"{r['limit_m'] * 100:g}",
                     int(r["n"]), _mean_sd(r["mean"], r["sd"], 2),
                     _num(simm.get(key, math.nan), 2) if simm is not None else "–"])
    lines += [markdown_table(["Td [ms]", "velocity [cm/s]", "limit [cm]", "n", "rating (people)", "rating (simulated)"],
                             rows), ""]
    comp = rating_compromise(people)
    sc = rating_compromise(sim).set_index("delay_s") if sim is not None else None
    rows = []
    for _, r in comp.iterrows():
        paper = for_delay(PAPER_COMPROMISE_LIMITS_M, r["delay_s"])
        rows.append([f"{r['delay_s'] * 1e3:g}", f"{r['limit_m'] * 100:g} (mean {r['rating']:.2f})",
                     f"{sc.loc[r['delay_s'], 'limit_m'] * 100:g}" if sc is not None and r["delay_s"] in sc.index else "–",
                     "–" if paper is None else f"{paper * 100:g}"])
    lines += ["Compromise limit per delay: the limit with the best mean rating (velocities weighted equally).", "",
              markdown_table(["Td [ms]", "people [cm]", "simulated [cm]", "paper [cm]"], rows), ""]
    return lines


def _pref_table(pf: pd.DataFrame, sim: pd.DataFrame | None) -> list[str]:
    rows = []
    proxy = None
    if sim is not None:
        s = sim.copy()
        s["subject"] = s["participant_id"]
        s["repetition"] = s["pass"]
        proxy = preference_proxy(s).set_index("delay_s")
    for delay, g in pf.groupby("delay_s"):
        n = len(g)
        k = int((g["preferred_method"] != "mmt").sum())
        p = float(sps.binomtest(k, n, 0.5).pvalue) if n else math.nan
        paper = for_delay(PAPER_TABLE2_PREFERENCE_PCT, delay) or {}
        simc = (f"{proxy.loc[delay, 'mmt_pct']:.0f} % / {proxy.loc[delay, 'mdt_pct']:.0f} %"
                if proxy is not None and delay in proxy.index else "–")
        rows.append([f"{delay * 1e3:g}", n, f"{100 * (n - k) / n:.0f} % / {100 * k / n:.0f} %", format_p(p), simc,
                     f"{paper.get('mmt', math.nan):g} % / {paper.get('mdt', math.nan):g} %"])
    return ["## Experiment B: preference (Table 2)", "",
            "Share of sessions whose preferred round was MMT / MDT; p: exact binomial test against 50 %. Simulated: "
            "the round of lower perceptual cost (a tie counts half).", "",
            markdown_table(["Td [ms]", "sessions", "people MMT / MDT", "p", "simulated MMT / MDT", "paper MMT / MDT"],
                           rows), ""]


def _table3(people: pd.DataFrame, sim: pd.DataFrame | None) -> list[str]:
    tp = task_performance(people).set_index(["delay_s", "method"])
    ts = task_performance(sim).set_index(["delay_s", "method"]) if sim is not None else None
    specs = [("stiffness errors", "stiffness_error_pct", None, "{:.0f} %", "stiffness_error_pct"),
             ("force errors (> 4 N)", "force_error_pct", None, "{:.0f} %", "force_error_pct"),
             ("max. contact force [N]", "max_contact_force_mean_n", "max_contact_force_sd_n", 1,
              "max_contact_force_mean_n"),
             ("time [s]", "task_time_mean_s", "task_time_sd_s", 1, "task_time_mean_s")]
    rows = []
    for (delay, method), r in tp.iterrows():
        paper = ((for_delay(PAPER_TABLE3, delay) or {}).get(method) or {})
        for label, col, sd, fmt, pcol in specs:
            def cell(src, _col=col, _sd=sd, _fmt=fmt):
                if src is None:
                    return "–"
                if _sd is None:
                    v = src.get(_col, math.nan)
                    return "n/a" if not math.isfinite(v) else _fmt.format(v)
                return _mean_sd(src.get(_col), src.get(_sd), _fmt)
            simr = ts.loc[(delay, method)] if ts is not None and (delay, method) in ts.index else None
            pap = paper.get(pcol)
            pap_s = "–" if pap is None else (f"{pap:g} %" if sd is None else
                                             _mean_sd(pap, paper.get(pcol.replace("mean", "sd")), 1))
            rows.append([f"{delay * 1e3:g}", method.upper(), label, cell(r), cell(simr), pap_s])
    lines = ["## Experiment B: task performance (Table 3)", "",
             "Stiffness errors are the participants' answers against the true stiffness, per area; force errors per "
             "touched area whose peak master force exceeded 4 N; time is the task time.", "",
             markdown_table(["Td [ms]", "method", "measure", "people", "simulated", "paper"], rows), ""]
    stats = experiment_b_statistics(people)
    srows = [[f"{r['delay_s'] * 1e3:g}", r["metric"], r["test"], f"{r['statistic']:.3g}" if math.isfinite(r["statistic"])
              else "n/a", format_p(r["p_value"])] for _, r in stats.iterrows()]
    lines += ["Statistics (people; the paper's tests: two-sample t-test for force and time, Wilcoxon rank-sum for "
              "error counts):", "", markdown_table(["Td [ms]", "metric", "test", "statistic", "p"], srows), ""]
    return lines


def _likert(people: pd.DataFrame, sim: pd.DataFrame | None) -> list[str]:
    rows = []
    gs = group_summary(people, ["s1", "s2"])
    ss = sim.groupby(["delay_s", "method"])[["s1", "s2"]].mean() if sim is not None else None
    for _, r in gs.iterrows():
        simv = ss.loc[(r["delay_s"], r["method"]), r["metric"]] if ss is not None else math.nan
        rows.append([f"{r['delay_s'] * 1e3:g}", r["method"].upper(), r["metric"].upper(), _mean_sd(r["mean"], r["sd"], 1),
                     _num(simv, 1)])
    return ["## Experiment B: questionnaire (Fig. 8)", "",
            "S1 'I completed the task required without any error', S2 'the temporal synchrony between haptic and "
            "visual rendering was unnatural'; 1 strongly disagree .. 5 strongly agree. The paper shows these as a "
            "figure only (S2 higher for MMT at every delay).", "",
            markdown_table(["Td [ms]", "method", "statement", "people", "simulated"], rows), ""]


def write_study_report(dirs: list[Path], out: Path | None = None, *, prediction: bool = True) -> Path:
    """Write ``report.md`` (and ``figures/``) for the merged study directories; returns its path."""
    experiment, people, pf, plans = load_study(dirs)
    out = Path(out) if out is not None else Path(dirs[0])
    out.mkdir(parents=True, exist_ok=True)
    sim = simulate_rounds(people, plans) if prediction else None
    if sim is not None and experiment == "b":
        sim = trial_costs(sim)
    lines = [f"# Study report: Experiment {experiment.upper()}", "",
             f"Participants: {', '.join(sorted(people['participant_id'].astype(str).unique()))} "
             f"(from {', '.join(str(d) for d in dirs)}). Each people's value is beside the simulated prediction of the "
             "same rounds (same conditions and seeds; `mdteleop experiment`'s operator, ratings from the perceptual "
             "cost model) and the paper's.", ""]
    if experiment == "a":
        lines += _report_a(people, sim, out)
    else:
        if not pf.empty:
            lines += _pref_table(pf, sim)
        lines += _table3(people, sim)
        lines += _likert(people, sim)
    path = out / REPORT_FILE
    path.write_text("\n".join(lines) + "\n")
    people.to_csv(out / "study_rounds.tsv", sep="\t", index=False)
    if sim is not None:
        sim.to_csv(out / "study_prediction.tsv", sep="\t", index=False)
    return path
