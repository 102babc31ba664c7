"""Never lose a participant's data: fsynced rows, sidecars, resume after a killed process,
bad input refused with one line and nothing in DIR touched."""

from __future__ import annotations

import asyncio
import hashlib
import json
import multiprocessing as mp
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mdteleop.study.data import open_study, read_tsv
from mdteleop.study.plan import build_plan
from mdteleop.study.protocol import SimParticipant, beh_columns, run_study

CLI = [sys.executable, "-m", "mdteleop.cli.main"]


def _open(out: Path, experiment="b", pid="S01", resume=False, rounds=None, sessions=2):
    return open_study(out, experiment, pid, seed=0, resume=resume, device="sim", rounds=rounds, sessions=sessions,
                      plan_fn=lambda n: build_plan(experiment, 0, n, pid, rounds=rounds, sessions=sessions))


def _plan(sd):
    return json.loads(sd.plan_path.read_text())


class Killed(SimParticipant):
    """Dies like a killed process (no cleanup, no exception handling) at a given point."""

    def __init__(self, at_index: int, during: str) -> None:
        self.at, self.during = at_index, during

    async def run_round(self, entry, sd, attempt):
        if self.during == "round" and entry["index"] == self.at:
            os._exit(9)
        return await super().run_round(entry, sd, attempt)

    async def show(self, view, context):
        if self.during == "questionnaire" and view["id"] == f"likert-{self.at}":
            os._exit(9)
        return await super().show(view, context)


def _child(out: str, at: int, during: str) -> None:
    sd = _open(Path(out))
    asyncio.run(run_study(sd, _plan(sd), Killed(at, during), log=lambda *_: None))


@pytest.mark.parametrize("during", ["round", "questionnaire"])
def test_a_study_killed_mid_round_or_mid_questionnaire_resumes_without_losing_or_repeating(tmp_path, during):
    out = tmp_path / "b"
    at = 3
    p = mp.get_context("fork").Process(target=_child, args=(str(out), at, during))
    p.start()
    p.join(120)
    assert p.exitcode == 9
    sd = _open(out, resume=True)
    before = read_tsv(sd.tsv_path)
    assert [int(r["index"]) for r in before] == list(range(at))  # every round before the kill is on disk
    counts = asyncio.run(run_study(sd, _plan(sd), SimParticipant(), log=lambda *_: None))
    assert counts["complete"]
    rows = read_tsv(sd.tsv_path)
    assert rows[: len(before)] == before  # never overwritten
    done = [int(r["index"]) for r in rows if r["status"] == "completed"]
    assert sorted(done) == list(range(len(_plan(sd)["rounds"])))  # each once, none lost
    aborted = [r for r in rows if r["status"] == "aborted"]
    assert [int(r["index"]) for r in aborted] == [at] and "interrupted" in aborted[0]["note"]
    rerun = next(r for r in rows if int(r["index"]) == at and r["status"] == "completed")
    assert rerun["attempt"] == "2"
    prefs = read_tsv(sd.pref_path)
    assert sorted(int(r["session"]) for r in prefs) == [0, 1]
    # a second --resume has nothing left to do
    assert asyncio.run(run_study(sd, _plan(sd), SimParticipant(), log=lambda *_: None))["ran"] == 0


def test_a_row_torn_by_a_power_loss_is_cut_and_the_round_rerun(tmp_path):
    out = tmp_path / "b"
    sd = _open(out)
    asyncio.run(run_study(sd, _plan(sd), SimParticipant(), log=lambda *_: None))
    lines = sd.tsv_path.read_text().splitlines(keepends=True)
    last = lines[-1]
    sd.tsv_path.write_text("".join(lines[:-1]) + last[: len(last) // 2])  # the last row half written
    (sd.pref_path).write_text("".join(sd.pref_path.read_text().splitlines(keepends=True)[:-1]))
    sd2 = _open(out, resume=True)
    counts = asyncio.run(run_study(sd2, _plan(sd2), SimParticipant(), log=lambda *_: None))
    assert counts["ran"] == 1
    rows = read_tsv(sd2.tsv_path)
    assert sd2.tsv_path.read_text().endswith("\n")
    assert sum(r["status"] == "completed" for r in rows) == len(_plan(sd2)["rounds"])


def test_rows_match_the_sidecar_and_the_simulated_experiments_metric_columns(tmp_path):
    import pandas as pd

    from mdteleop.experiments.trial import run_condition

    sd = _open(tmp_path / "b", rounds=None, sessions=1)
    asyncio.run(run_study(sd, _plan(sd), SimParticipant(), log=lambda *_: None))
    side = json.loads(sd.name("beh.json").read_text())
    rows = read_tsv(sd.tsv_path)
    assert list(rows[0]) == beh_columns("b") == list(side)
    assert all("Description" in d for d in side.values())
    assert side["delay_s"]["Units"] == "s" and side["max_contact_force_n"]["Units"] == "N"
    entry = _plan(sd)["rounds"][-1]
    sim = run_condition({k: v for k, v in entry.items() if k not in ("phase", "index", "delay_index", "pass")})
    metric_cols = [c for c in sim if not c.startswith("operator_")]
    assert set(metric_cols) <= set(rows[0])
    last = rows[-1]
    assert float(last["peak_master_force_n"]) == pytest.approx(sim["peak_master_force_n"])
    assert list(sd.beh.glob("*_sim.mcap"))
    from mdteleop.net.mcaplog import read_mcap
    trace = read_mcap(next(iter(sorted(sd.beh.glob("*run-001*_sim.mcap")))), topics=["/sim/trace"])["/sim/trace"]
    assert len(trace) > 1000 and {"t_s", "fm_z_n", "sigma_m"} <= set(trace[0])
    part = pd.read_csv(tmp_path / "b" / "participants.tsv", sep="\t")
    assert list(part["participant_id"]) == ["S01"] and set(part.columns) == {
        "participant_id", "number", "task", "device", "created_utc"}


def _tree(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def _cli(*args):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=300)


def test_bad_input_is_one_line_exit_2_and_leaves_dir_untouched(tmp_path):
    out = tmp_path / "study"
    r = _cli("study", "b", "--device", "sim", "--participant", "S01", "--out", str(out), "--sessions", "1", "--quiet")
    assert r.returncode == 0, r.stderr
    before = _tree(out)
    cases = [
        (["study", "b", "--device", "sim", "--participant", "S01", "--out", str(out), "--sessions", "1"], "already in"),
        (["study", "b", "--device", "sim", "--participant", "S09", "--resume", "--out", str(out), "--sessions", "1"],
         "nothing to resume"),
        (["study", "a", "--device", "sim", "--participant", "S02", "--out", str(out)], "holds experiment 'b'"),
        (["study", "b", "--device", "sim", "--participant", "S02", "--out", str(out), "--sessions", "1", "--seed", "3"],
         "another plan"),
        (["study", "b", "--device", "sim", "--participant", "Jane Doe", "--out", str(out)], "letters and digits"),
        (["study", "b", "--device", "sim", "--participant", "S02", "--out", str(out), "--sessions", "1", "--rounds",
          "0"], "--rounds"),
        (["study", "b", "--device", "forcedimension", "--participant", "S02", "--out", str(out), "--sessions", "1"],
         "forcedimension"),
        (["study", "b", "--device", "nosuchdevice", "--participant", "S02", "--out", str(out)], "nosuchdevice"),
    ]
    for args, text in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and text in r.stderr, (args, r.stderr)
        assert _tree(out) == before, args
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    r = _cli("study", "a", "--device", "sim", "--participant", "S01", "--out", str(other))
    assert r.returncode == 2 and "not a study directory" in r.stderr
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]
    r = _cli("study", "b", "--device", "sim", "--participant", "S01", "--out", str(out), "--sessions", "1", "--resume")
    assert r.returncode == 0 and "0 round(s) run" in r.stdout


def test_dry_run_and_report_agree_with_the_simulated_prediction(tmp_path):
    out = tmp_path / "a"
    for pid in ("S01", "S02"):
        r = _cli("study", "a", "--device", "sim", "--participant", pid, "--out", str(out), "--rounds", "6")
        assert r.returncode == 0, r.stderr
    r = _cli("study", "report", str(out))
    assert r.returncode == 0, r.stderr
    import pandas as pd
    people = pd.read_csv(out / "study_rounds.tsv", sep="\t").sort_values(["participant_id", "index"])
    sim = pd.read_csv(out / "study_prediction.tsv", sep="\t").sort_values(["participant_id", "index"])
    assert list(people["rating"]) == list(sim["rating"])  # same code path: the "participant" is the prediction
    assert people["rating"].between(1, 5).all() and people["rating"].nunique() > 1
    text = (out / "report.md").read_text()
    assert "Compromise limit" in text and "paper [cm]" in text and (out / "figures" / "study_fig6.png").exists()
