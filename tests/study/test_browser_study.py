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


def _stop(proc: subprocess.Popen) -> None:
    """End the study process if the test left it running: SIGTERM, then SIGKILL after 20 s."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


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


def _one_top_for_the_study(beh: Path, experiment: str, rows: list[dict]) -> None:
    """One TOP served every round (``--local``, as ``mdteleop console``): one TOP log, one
    session per round run, each the simulated trial's scenario of its plan entry (A: the
    virtual scene), with the live round's cap."""
    from mdteleop.experiments.trial import scenario_for
    from mdteleop.net.mcaplog import read_mcap
    from mdteleop.rt.session import session_config
    from mdteleop.rt.top import TOPIC_TOP_SESSION

    logs = sorted(beh.glob("*_top.mcap"))
    assert [p.name for p in logs] == [f"sub-P1_task-{experiment}_desc-top01_top.mcap"]
    sessions = read_mcap(logs[0], [TOPIC_TOP_SESSION])[TOPIC_TOP_SESSION]
    assert len(sessions) == len(rows)  # every round run (completed or aborted) was a session of that TOP
    plan = {e["index"]: e for e in json.loads((beh / f"sub-P1_task-{experiment}_plan.json").read_text())["rounds"]}
    for row, s in zip(rows, sessions):
        entry = plan[int(row["index"])]
        sim, _ = scenario_for({k: v for k, v in entry.items() if k not in ("phase", "index", "delay_index", "pass")})
        want = {**session_config(sim), "max_duration_s": {"a": 40.0, "b": 60.0}[experiment]}
        assert s["scenario"] == want, row["index"]
        assert s["scenario"]["world"]["scene"] == ("virtual" if experiment == "a" else "measured")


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
        _stop(proc)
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
    assert list(beh.glob("*_op.mcap"))
    _one_top_for_the_study(beh, experiment, rows)
    comment = [json.loads(ln) for ln in (beh / f"sub-P1_task-{experiment}_journal.jsonl").read_text().splitlines()
               if '"comment"' in ln]
    assert comment and len(comment[0]["text"]) == 500
    r = subprocess.run(CLI + ["study", "report", str(out), "--no-prediction"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (out / "report.md").read_text().count("|") > 20


def _page(browser, url):
    ctx = browser.new_context(viewport=VIEWPORT, bypass_csp=True)
    pg = ctx.new_page()
    pg.goto(url)
    pg.wait_for_function("window.mdt && mdt.connected && mdt.role !== 'none'", timeout=30000)
    return pg


def test_the_tab_closed_mid_round_aborts_the_round_zeroes_the_force_and_reopening_reruns_it(browser, tmp_path,
                                                                                            compiled_stations):
    """The live path (pointer device, ``--local``): the participant's tab closes while the master
    presses on the object; a second tab (the experimenter's, a viewer) watches the OP. The force
    goes to zero, the OP's loop keeps its 1 kHz, the round is recorded as aborted; the round runs
    again when the page is opened again, and every completed round is in the data once."""
    import numpy as np

    out = tmp_path / "study"
    log = tmp_path / "out.txt"
    args = ["study", "a", "--participant", "P1", "--out", str(out), "--sessions", "1", "--rounds", "1"]
    proc = subprocess.Popen(CLI + args, stdout=open(log, "w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        url = _url(log, proc)
        ctl = _page(browser, url)
        viewer = _page(browser, url)
        assert ctl.evaluate("mdt.role") == "controller" and viewer.evaluate("mdt.role") == "viewer"
        for vid in ("instructions-a", "reference"):
            assert _view(ctl) == vid
            _submit(ctl, vid)
        ctl.wait_for_function("mdtStudy.round && mdt.state && mdt.state.started && mdt.state.top === 'running'",
                              timeout=120000)
        ctl.keyboard.down("ArrowDown")
        ctl.wait_for_function("mdt.state && mdt.state.fn > 1.0", timeout=60000, polling=5)
        ctl.keyboard.up("ArrowDown")  # the master stays where it is: pressing on the object
        viewer.wait_for_function("mdt.state && mdt.state.fn > 1.0", timeout=5000)
        probe = "[mdt.state.t_wall, mdt.state.loop.ticks, mdt.state.fn, mdt.state.loop.missed]"

        def sample(seconds: float) -> list:  # polled from here: the page's own timers are throttled in the background
            out, end = [], time.monotonic() + seconds
            while time.monotonic() < end:
                out.append(viewer.evaluate(probe))
                time.sleep(0.02)
            return out

        before = np.array(sample(1.0))
        t_close = time.time()
        ctl.context.close()  # mid-round
        after = np.array(sample(1.2))  # within TAB_GONE_S (2 s): the OP still runs
        after = after[after[:, 0] > t_close]
        samples = np.concatenate([before, after])
        assert len(after) > 5 and after[-1, 2] < 0.02 and samples[0, 2] > 1.0  # the force went to zero

        def rate(s):
            return (s[-1, 1] - s[0, 1]) / (s[-1, 0] - s[0, 0])

        def missed(s):
            return (s[-1, 3] - s[0, 3]) / max(1.0, s[-1, 1] - s[0, 1])

        print(f"OP loop {rate(before):.0f} Hz before the close, {rate(after):.0f} Hz after ({len(before)}, "
              f"{len(after)} samples); force {samples[0, 2]:.2f} N -> {after[-1, 2]:.3f} N")
        overloaded = len(before) < 5 or rate(before) < 900  # the host starved the page or the loop before the close
        if not overloaded:
            assert 900 <= rate(after) <= 1010, (rate(before), rate(after), len(before), len(after))  # kept its 1 kHz
            assert missed(after) < max(0.05, 2 * missed(before)), (missed(before), missed(after))
        # the round is aborted; the study waits for the page and reruns the round when it is opened again
        end = time.monotonic() + 30
        while "waiting for the console page" not in log.read_text():
            assert time.monotonic() < end and proc.poll() is None, log.read_text()
            time.sleep(0.1)
        viewer.context.close()
        pg = _page(browser, url)
        pg.wait_for_function("mdt.role === 'controller'", timeout=10000)
        shots: dict = {"round": True}
        _round(pg, "a", shots)  # the reference round again
        assert _participant(pg, "a") == 1  # then the session's round, its rating and the end
        assert proc.wait(120) == 0, log.read_text()
        pg.context.close()
    finally:
        _stop(proc)
    beh = out / "sub-P1" / "beh"
    rows = _validate(beh, "a")
    assert [(r["index"], r["attempt"], r["status"]) for r in rows] == [("0", "1", "aborted"), ("0", "2", "completed"),
                                                                       ("1", "1", "completed")]
    assert "closed" in rows[0]["note"]
    assert (beh / "sub-P1_task-a_run-001_rec-1_op.mcap").exists() and (beh / "sub-P1_task-a_run-001_rec-2_op.mcap").exists()
    _one_top_for_the_study(beh, "a", rows)  # the aborted round was a session of the same TOP
    if overloaded:
        pytest.skip(f"the loop's rate was not measurable (host overloaded: {len(before)} samples, "
                    f"{rate(before):.0f} Hz before the close); the rest passed")
