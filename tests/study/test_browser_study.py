"""A scripted participant completes shortened studies of A and B in a real Chromium: ratings,
stiffness answers, Likert items and preferences by clicking, rounds by pressing the arrow keys
(the pointer device); the data validate against their sidecars and ``study report`` runs."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mdteleop.study.data import read_tsv

CLI = [sys.executable, "-m", "mdteleop.cli.main"]
ARTIFACTS = Path(os.environ.get("MDTELEOP_ARTIFACTS", "test-artifacts"))
VIEWPORT = {"width": 1280, "height": 800}


def _url(out: Path, proc, timeout_s=120.0) -> str:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = re.search(r"study console: (http\S+)", out.read_text() if out.exists() else "")
        if m:
            return m.group(1)
        assert proc.poll() is None, out.read_text()
        time.sleep(0.1)
    raise AssertionError("no console URL")


def _shot(pg, name: str) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    pg.screenshot(path=str(ARTIFACTS / name))


def _view(pg, timeout_s=120.0) -> str:
    pg.wait_for_function("mdt.view && !document.getElementById('view').hidden", timeout=timeout_s * 1000)
    return pg.evaluate("mdt.view.id")


def _choose(pg, index: int, option: int) -> None:
    """Click option ``option`` of the ``index``-th choice block of the view."""
    pg.locator("#viewbody .choice").nth(index).locator("button").nth(option).click()


def _submit(pg, vid: str) -> None:
    pg.click("#viewsubmit")
    pg.wait_for_function(f"!mdt.view || mdt.view.id !== {json.dumps(vid)}", timeout=30000)


def _press(pg, stop_n=0.3):
    pg.keyboard.down("ArrowDown")
    pg.wait_for_function(f"mdt.state && mdt.state.fn > {stop_n}", timeout=60000, polling=5)
    pg.keyboard.up("ArrowDown")
    time.sleep(0.3)
    pg.keyboard.down("ArrowUp")
    pg.wait_for_function("mdt.state && mdt.state.fn < 0.01", timeout=30000, polling=5)
    time.sleep(0.4)
    pg.keyboard.up("ArrowUp")


def _round(pg, experiment: str, shots: dict) -> None:
    pg.wait_for_function("mdtStudy.round && mdt.state && mdt.state.started && mdt.state.top === 'running'",
                         timeout=120000)
    kind = pg.evaluate("mdtStudy.round.kind")
    if experiment == "a":
        time.sleep(0.5)
        if "round" not in shots:
            shots["round"] = True
            _shot(pg, f"study-{experiment}-round.png")
        _press(pg)
    else:
        for i in range(3):
            _press(pg)
            if i == 0 and kind == "main" and "round" not in shots:
                shots["round"] = True
                _shot(pg, f"study-{experiment}-round.png")
            if i < 2:
                target = -0.04 + 0.04 * (i + 1) - 0.008  # [m] the next area's centre (areas 4 cm wide), nearly
                pg.keyboard.down("ArrowRight")
                try:
                    pg.wait_for_function(f"!mdtStudy.round || mdt.state.xm[0] > {target}", timeout=30000, polling=5)
                except Exception:
                    raise AssertionError(pg.evaluate("JSON.stringify([mdtStudy.round, mdt.state && mdt.state.xm, "
                                                     "mdt.state && mdt.state.phase, mdt.view])")) from None
                pg.keyboard.up("ArrowRight")
                if pg.evaluate("!mdtStudy.round"):
                    raise AssertionError(f"the round ended after touch {i + 1}")
    pg.wait_for_function("!mdtStudy.round", timeout=60000)


def _participant(pg, experiment: str) -> int:
    """Walk the study; returns the number of rounds run."""
    shots: dict = {}
    rounds = 0
    while True:
        try:
            vid = _view(pg, 180)
        except Exception:
            break
        name = vid.split("-")[0]
        if name not in shots:
            shots[name] = True
            _shot(pg, f"study-{experiment}-{name}.png")
        if name == "rating":
            pg.click("#viewsubmit")  # no answer yet: the page asks for one and sends nothing
            assert "choose an answer" in pg.inner_text("#studyhint") and pg.evaluate("mdt.view.id") == vid
            _choose(pg, 0, 3)  # 4 - perceptible degradation
        elif name == "stiffness":
            for i in range(3):
                _choose(pg, i, 1)  # medium
        elif name == "likert":
            _choose(pg, 0, 3)
            _choose(pg, 1, 1)
        elif name == "preference":
            _choose(pg, 0, 1)  # the second round
        elif name == "end":
            pg.fill("#viewbody textarea", "x" * 600)  # bounded in the page: 500 characters
            pg.click("#viewsubmit")
            pg.wait_for_function("mdtStudy.ended", timeout=30000)
            assert "complete" in pg.inner_text("#viewbody")
            _shot(pg, f"study-{experiment}-closed.png")
            break
        _submit(pg, vid)
        if name in ("reference", "training", "session") or (name == "instructions" and experiment == "a" and False):
            _round(pg, experiment, shots)
            rounds += 1
        elif name in ("rating", "likert", "feedback"):
            if pg.evaluate("!mdt.view"):
                try:
                    pg.wait_for_function("mdtStudy.round || mdt.view", timeout=120000)
                except Exception:
                    break
                if pg.evaluate("!!mdtStudy.round"):
                    _round(pg, experiment, shots)
                    rounds += 1
    return rounds


def _validate(beh: Path, experiment: str) -> list[dict]:
    tsv = beh / f"sub-P1_task-{experiment}_beh.tsv"
    side = json.loads((beh / f"sub-P1_task-{experiment}_beh.json").read_text())
    rows = read_tsv(tsv)
    assert rows and set(rows[0]) == set(side)  # every column described
    for col, d in side.items():
        assert d["Description"]
    return rows


@pytest.mark.parametrize("experiment", ["a", "b"])
def test_a_scripted_participant_completes_a_shortened_study(browser, tmp_path, experiment, compiled_stations):
    out = tmp_path / "study"
    log = tmp_path / "out.txt"
    args = ["study", experiment, "--participant", "P1", "--out", str(out), "--sessions", "1", "--rounds", "2"]
    proc = subprocess.Popen(CLI + args, stdout=open(log, "w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        url = _url(log, proc)
        ctx = browser.new_context(viewport=VIEWPORT, bypass_csp=True)
        pg = ctx.new_page()
        pg.goto(url)
        pg.wait_for_function("window.mdt && mdt.connected && mdt.role === 'controller'", timeout=30000)
        assert pg.evaluate("document.body.classList.contains('study')")
        assert not pg.is_visible("#method") and not pg.is_visible("#modelpanel")  # blind to the method
        _participant(pg, experiment)
        assert proc.wait(120) == 0, log.read_text()
        ctx.close()
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    beh = out / "sub-P1" / "beh"
    rows = _validate(beh, experiment)
    main = [r for r in rows if r["phase"] == "main" and r["status"] == "completed"]
    assert len(main) == 2
    if experiment == "a":
        assert [r["rating"] for r in main] == ["4", "4"]
    else:
        assert all(r[f"answer_area{i}_n_per_m"] == "500.0" for r in main for i in range(3))
        assert all((r["s1"], r["s2"]) == ("4", "2") for r in main)
        pref = read_tsv(beh / "sub-P1_task-b_desc-preference_beh.tsv")
        assert len(pref) == 1 and int(pref[0]["preferred_index"]) == int(main[1]["index"])
    assert all(float(r["haptic_contact_time_s"]) > 0 for r in main)
    assert list(beh.glob("*_op.mcap")) and list(beh.glob("*_top.mcap"))
    comment = [json.loads(ln) for ln in (beh / f"sub-P1_task-{experiment}_journal.jsonl").read_text().splitlines()
               if '"comment"' in ln]
    assert comment and len(comment[0]["text"]) == 500
    r = subprocess.run(CLI + ["study", "report", str(out), "--no-prediction"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (out / "report.md").read_text().count("|") > 20
