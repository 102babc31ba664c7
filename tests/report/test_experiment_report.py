"""The report's experiment sections: settings, MMT/MDT of A, both tests, proxy, findings."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps
from synthetic_trial import synthetic_trial

from mdteleop.experiments.protocols import experiment_a_conditions
from mdteleop.experiments.subjects import parameter_table, subjects_summary
from mdteleop.experiments.sweep import run_sweep
from mdteleop.report.figures import format_p
from mdteleop.report.markdown import write_report


def b_rounds(n_subjects=12, seed=3) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for delay in (0.05, 0.2, 0.4, 1.0):
        for subject in range(n_subjects):
            for rep in range(2):
                for method in ("mmt", "mdt"):
                    mmt = method == "mmt"
                    rows.append({
                        "experiment": "B", "subject": subject, "subject_seed": 100 + subject,
                        "repetition": rep, "delay_s": delay, "method": method,
                        "limit_m": 0.0 if mmt else 0.03, "n_areas": 3,
                        "stiffness_errors": int(rng.binomial(3, 0.3 if mmt else 0.1)),
                        "force_error": bool(rng.random() < (0.4 if mmt else 0.2)),
                        "time_error": bool(rng.random() < 0.05),
                        "max_contact_force_n": float(rng.normal(4.3 if mmt else 3.9, 1.0)),
                        "task_time_s": float(rng.normal(11.0, 1.0)),
                        "asynchrony_s": delay if mmt else -0.05,
                        "shift_at_contact_m": 0.0 if mmt else 0.02,
                        "model_jump_n": float(rng.uniform(0, 3)) if mmt else 0.0,
                        "peak_master_force_n": 3.0,
                    })
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def df_a(tmp_path_factory):
    return run_sweep(experiment_a_conditions(2, base_seed=5), synthetic_trial,
                     tmp_path_factory.mktemp("a"), progress=False, batch_size=72)


def test_report_sections_for_experiment_b(tmp_path):
    df_b = b_rounds()
    path = write_report(tmp_path, df_b=df_b, params_table=parameter_table(),
                        settings={"simulated subjects": "12", "round-trip delays": "50 ms"},
                        subjects_table=subjects_summary(df_b["subject_seed"]))
    text = path.read_text(encoding="utf-8")
    assert "| simulated subjects | 12 |" in text
    # both tests for every metric, equal to scipy's on the raw rounds
    assert "### Both tests for every metric" in text
    at400 = df_b[df_b["delay_s"] == 0.4]
    x = at400.loc[at400["method"] == "mmt", "max_contact_force_n"]
    y = at400.loc[at400["method"] == "mdt", "max_contact_force_n"]
    p_t = sps.ttest_ind(x, y).pvalue
    p_w = sps.ranksums(x, y).pvalue
    both = text.split("### Both tests for every metric")[1].split("###")[0]
    line = next(row for row in both.splitlines() if row.startswith("| 400 |"))
    assert 0.001 < p_t < 0.5 and p_t != p_w  # informative, not saturated
    cells = [c.strip() for c in line.strip("|").split("|")]
    header = [c.strip() for c in next(row for row in both.splitlines()
                                      if row.startswith("| Td")).strip("|").split("|")]
    assert cells[header.index("max. contact force [N]")] == f"{format_p(p_t)} / {format_p(p_w)}"
    xs = at400.loc[at400["method"] == "mmt", "stiffness_errors"]
    ys = at400.loc[at400["method"] == "mdt", "stiffness_errors"]
    p_ties = sps.mannwhitneyu(xs, ys, alternative="two-sided", method="asymptotic", use_continuity=False).pvalue
    assert re.search(rf"\| 400 \| stiffness errors per round \| ranksums \|.*"
                     rf"{re.escape(format_p(p_ties))}", text)  # the tie-corrected rank-sum
    # proxy next to the paper's Table 2, labelled as a proxy
    assert "simulated PROXY" in text
    assert re.search(r"\| 400 \| 3 % \| 97 % \| \d+ % \| \d+ % \| 24 \| p", text)
    # findings against the paper's claims with verdicts
    assert "## What the simulation shows against the paper's claims" in text
    findings = text.split("## What the simulation shows")[1].split("## Operator-model")[0]
    assert "MDT about halves the force error rate" in findings
    assert re.search(r"\| (agrees|partly[^|]*|disagrees) \|", findings)
    # parameter table with sources and the drawn traits
    assert "| weber_force | LogNormal(mean=0.07, cv=0.25) per subject | 1 |" in text
    assert "### Drawn traits of the simulated subjects of this run" in text
    assert re.search(r"\| hand_k_n_per_m \| 12 \| ", text)
    assert str(tmp_path) not in text


def test_report_sections_for_experiment_a(df_a, tmp_path):
    text = write_report(tmp_path, df_a=df_a).read_text(encoding="utf-8")
    assert "### MMT vs MDT per delay (all velocities pooled)" in text
    assert re.search(r"\| 200 \| MDT, paper limit \| 3 \| 8 \|", text)
    assert re.search(r"\| 400 \| MMT \| 0 \| 8 \|", text)
    assert "Optimal shift-limit compromise 2/3/5 cm" in text
    terms = text.split("Mean cost and its terms")[1].split("Cost-model constants")[0]
    assert re.search(r"\| 200 \| 3 \| \d+\.\d\d \| \d+\.\d\d \| \d+\.\d\d \| \d+\.\d\d \|",
                     terms)
    assert re.search(r"\| 400 \| 0 \| [\d.]+ \| [\d.]+ \| 0\.00 \|", terms)  # MMT: no distance
    assert "## Settings" not in text  # none given


def test_findings_can_be_left_out(tmp_path):
    df_b = b_rounds(n_subjects=3)
    text = write_report(tmp_path, df_b=df_b, with_findings=False).read_text(encoding="utf-8")
    assert "What the simulation shows" not in text and "simulated PROXY" in text
    with pytest.raises(ValueError, match="settings must be a dict"):
        write_report(tmp_path, df_b=df_b, settings=[("a", "b")])


_REPORT_A_ALONE = """
import sys
import pandas as pd
from mdteleop.report.markdown import write_report
write_report(sys.argv[2], df_a=pd.read_parquet(sys.argv[1]))
print("scipy.stats imported" if "scipy.stats" in sys.modules else "no scipy.stats")
"""


def test_experiment_a_report_does_not_import_scipy_stats(df_a, tmp_path):
    # scipy.stats takes about 0.5 s to import; only Experiment B's tests use it
    df_a.to_parquet(tmp_path / "a.parquet")
    done = subprocess.run([sys.executable, "-c", _REPORT_A_ALONE, str(tmp_path / "a.parquet"),
                           str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["no", "scipy.stats"]
    assert "## Experiment A" in (tmp_path / "out" / "report.md").read_text(encoding="utf-8")
