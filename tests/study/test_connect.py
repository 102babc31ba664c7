"""``mdteleop study --connect HOST:PORT`` against a real ``mdteleop top`` process over UDP:
a TOP that refuses a round's configuration is found before anything is written; a dry run
(``--device sim``) runs the protocol's rounds as OP sessions of that TOP, each proposing the
scenario of the simulated trial of its plan entry; the data validate and ``study report`` runs."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mdteleop.study.data import read_tsv

from .test_data_resume import _tree

CLI = [sys.executable, "-m", "mdteleop.cli.main"]
SHORT = ["--sessions", "1", "--rounds", "1"]  # A: the reference round and one main round


class Top:
    """A real ``mdteleop top`` on 127.0.0.1 (a free port), with its own key file."""

    def __init__(self, tmp: Path, *args: str) -> None:
        self.key = tmp / "top.key"
        if not self.key.exists():
            subprocess.run(CLI + ["keygen", str(self.key)], check=True, capture_output=True, timeout=60)
        self.out = tmp / f"top-{time.monotonic_ns()}.txt"
        self.proc = subprocess.Popen(CLI + ["top", "--listen", "127.0.0.1:0", "--key", str(self.key), *args],
                                     stdout=open(self.out, "w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        end = time.monotonic() + 120
        while time.monotonic() < end:
            m = re.search(r"listening on (127\.0\.0\.1:\d+)", self.out.read_text())
            if m:
                self.address = m.group(1)
                return
            assert self.proc.poll() is None, self.out.read_text()
            time.sleep(0.1)
        raise AssertionError("the TOP did not start")

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.out.read_text()


def _cli(*args, timeout=300):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def test_a_top_that_refuses_a_rounds_configuration_is_found_before_anything_is_written(tmp_path, compiled_stations):
    out = tmp_path / "study"
    r = _cli("study", "a", "--device", "sim", "--participant", "S01", "--out", str(out), *SHORT, "--quiet")
    assert r.returncode == 0, r.stderr
    before = _tree(out)
    top = Top(tmp_path, "--methods", "mmt")  # the plan's main round is MDT
    try:
        plan = json.loads((out / "sub-S01" / "beh" / "sub-S01_task-a_plan.json").read_text())
        assert [e["method"] for e in plan["rounds"]] == ["mmt", "mdt"]  # S02's plan: the same conditions' kinds
        t0 = time.monotonic()
        r = _cli("study", "a", "--device", "sim", "--participant", "S02", "--out", str(out), *SHORT,
                 "--connect", top.address, "--key", str(top.key))
        took = time.monotonic() - t0
        assert r.returncode == 2, (r.stdout, r.stderr)
        line = r.stderr.strip()
        assert len(line.splitlines()) == 1 and line.startswith("error: --connect "), r.stderr
        assert "refuses round 2 of the plan (experiment A, MDT, limit" in line  # the refused round and its value
        assert line.endswith("method mdt is not allowed by the TOP (allowed: mmt)")  # the TOP's own reason
        assert _tree(out) == before  # nothing in DIR touched: S02 is not even listed
        assert "study console" not in r.stdout and took < 60
    finally:
        text = top.stop()
    assert "rt_sessions=0" in text and "rt_sessions_refused=1" in text  # probes start no session


def test_a_velocity_limit_an_absent_top_and_a_missing_key_are_refused_before_anything_is_written(tmp_path,
                                                                                                compiled_stations):
    out = tmp_path / "study"
    r = _cli("study", "a", "--device", "sim", "--participant", "S01", "--out", str(out), *SHORT, "--quiet")
    assert r.returncode == 0, r.stderr
    before = _tree(out)
    slow = Top(tmp_path, "--max-velocity", "0.02m/s")
    try:
        r = _cli("study", "a", "--device", "sim", "--participant", "S02", "--out", str(out), *SHORT,
                 "--connect", slow.address, "--key", str(slow.key))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "refuses round 1 of the plan" in r.stderr and "exceeds the TOP's limit 0.02 (--max-velocity" in r.stderr
    finally:
        slow.stop()
    assert _tree(out) == before
    # no TOP at the address (it stopped), or no key: one line, exit 2, DIR untouched
    r = _cli("study", "a", "--device", "sim", "--participant", "S02", "--out", str(out), *SHORT,
             "--connect", slow.address, "--key", str(slow.key), timeout=120)
    assert r.returncode == 2 and "no answer from the TOP at" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _cli("study", "a", "--device", "sim", "--participant", "S02", "--out", str(out), "--connect", slow.address)
    assert r.returncode == 2 and "give --key" in r.stderr
    assert _tree(out) == before


def test_a_dry_run_through_a_networked_top_proposes_the_simulated_trials_scenarios(tmp_path, compiled_stations):
    from mdteleop.experiments.trial import scenario_for
    from mdteleop.net.mcaplog import read_mcap
    from mdteleop.rt.session import session_config
    from mdteleop.rt.top import TOPIC_TOP_SESSION

    out = tmp_path / "study"
    log = tmp_path / "top.mcap"
    top = Top(tmp_path, "--log", str(log))
    try:
        r = _cli("study", "a", "--device", "sim", "--participant", "S01", "--out", str(out), *SHORT,
                 "--connect", top.address, "--key", str(top.key))
        assert r.returncode == 0, r.stderr
    finally:
        text = top.stop()
    assert "rt_sessions=2" in text and "rt_sessions_refused=0" in text  # one TOP session per round, no refusal
    beh = out / "sub-S01" / "beh"
    side = json.loads((beh / "sub-S01_task-a_beh.json").read_text())
    rows = read_tsv(beh / "sub-S01_task-a_beh.tsv")
    assert [r["status"] for r in rows] == ["completed", "completed"] and list(rows[0]) == list(side)
    assert all(r["device"] == "sim" and float(r["haptic_contact_time_s"]) > 0 for r in rows)
    assert 1 <= int(rows[1]["rating"]) <= 5
    assert sorted(p.name for p in beh.glob("*_op.mcap")) == ["sub-S01_task-a_run-001_rec-1_op.mcap",
                                                             "sub-S01_task-a_run-002_rec-1_op.mcap"]
    # what the TOP accepted for each round is the simulated trial's scenario of its plan entry
    plan = json.loads((beh / "sub-S01_task-a_plan.json").read_text())
    sessions = read_mcap(log, [TOPIC_TOP_SESSION])[TOPIC_TOP_SESSION]
    assert len(sessions) == 2
    for entry, s in zip(plan["rounds"], sessions):
        sim, _ = scenario_for({k: v for k, v in entry.items() if k not in ("phase", "index", "delay_index", "pass")})
        want = session_config(sim)
        got = s["scenario"]
        assert got["world"]["scene"] == "virtual" and got["operator"]["task"] == "press"  # the paper's A scene, Δt = 0
        assert got["max_duration_s"] == 40.0  # the live round's cap
        assert {k: v for k, v in got.items() if k != "max_duration_s"} == {k: v for k, v in want.items()
                                                                           if k != "max_duration_s"}
    r = _cli("study", "report", str(out), "--no-prediction")
    assert r.returncode == 0, r.stderr
    assert (out / "report.md").read_text().count("|") > 20


@pytest.mark.parametrize("bad", [["--key", "nonexistent.key"], ["--local", "--connect", "127.0.0.1:9"]])
def test_bad_connect_flags_are_one_line_and_exit_2(tmp_path, bad):
    out = tmp_path / "study"
    args = ["study", "a", "--device", "sim", "--participant", "S01", "--out", str(out), *bad]
    if bad[0] == "--key":
        args += ["--connect", "127.0.0.1:9"]
    r = _cli(*args, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()
