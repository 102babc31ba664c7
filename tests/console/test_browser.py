"""The console in a real Chromium (Playwright): what a person at the page sees and does.

These tests need a Chromium (Debian's ``chromium``; ``.ci/run`` installs it). Without one
they are skipped, except under ``CI=true`` where a missing browser fails the run.
Screenshots are kept in ``test-artifacts/`` (``MDTELEOP_ARTIFACTS`` overrides).
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

CLI = [sys.executable, "-m", "mdteleop.cli.main"]
ARTIFACTS = Path(os.environ.get("MDTELEOP_ARTIFACTS", "test-artifacts"))
VIEWPORT = {"width": 1280, "height": 800}


def _wait_line(path: Path, pattern: str, proc: subprocess.Popen, timeout_s: float = 120.0) -> re.Match:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = re.search(pattern, path.read_text(errors="replace") if path.exists() else "")
        if m:
            return m
        if proc.poll() is not None:
            raise AssertionError(f"exited ({proc.returncode}) before {pattern!r}: {path.read_text(errors='replace')}")
        time.sleep(0.05)
    raise AssertionError(f"no {pattern!r} within {timeout_s} s")


def _stop(*procs):
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def local_console(tmp_path_factory, compiled_stations):
    """``mdteleop console`` (OP with the pointer, TOP, relay at 200 ms), for the module."""
    tmp = tmp_path_factory.mktemp("console")
    out = tmp / "out.txt"
    proc = subprocess.Popen(CLI + ["console", "--out", str(tmp / "trials")], stdout=open(out, "w"),
                            stderr=open(tmp / "err.txt", "w"), stdin=subprocess.DEVNULL)
    try:
        url = _wait_line(out, r"console: (http\S+)", proc).group(1)
        yield url
    finally:
        _stop(proc)


def _page(browser, url):
    ctx = browser.new_context(viewport=VIEWPORT, bypass_csp=True)  # the harness evaluates code; the page's CSP stays on
    pg = ctx.new_page()
    pg.goto(url)
    pg.wait_for_function("window.mdt && mdt.connected && mdt.role !== 'none'", timeout=30000)
    return pg


def _control(pg):
    """Make ``pg`` the controlling tab: a tab that opened while the last test's tab was still
    closing views until the server has seen the close, then takes the free control. The intro
    (shown to the run's first controlling tab) is closed, so that a test does not depend on the
    intro test having run before it."""
    if pg.evaluate("mdt.role") != "controller":
        pg.wait_for_selector("#takecontrol:not([hidden])", timeout=10000)
        pg.click("#takecontrol")
        pg.wait_for_function("mdt.role === 'controller'", timeout=10000)
    if pg.evaluate("!!(mdt.view && mdt.view.id === 'intro')"):
        pg.click("#viewsubmit")
        pg.wait_for_selector("#view", state="hidden", timeout=10000)
    return pg


def _wait_running(pg, timeout_s=90):
    pg.wait_for_function("mdt.state && mdt.state.phase === 'running' && mdt.state.top === 'running'",
                         timeout=timeout_s * 1000)


def _shot(pg, name: str) -> np.ndarray:
    from PIL import Image

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / name
    pg.screenshot(path=str(path))
    return np.asarray(Image.open(path).convert("RGB"))


def test_page_needs_its_token_and_own_origin_and_shows_the_intro(browser, local_console):
    pg = _page(browser, local_console)
    try:
        assert pg.evaluate("mdt.role") == "controller" and pg.evaluate("mdt.mode") == "local"
        pg.wait_for_selector("#view:not([hidden])", timeout=10000)  # instructions for a new user
        assert "MMT" in pg.inner_text("#viewtitle")
        pg.click("#viewsubmit")
        pg.wait_for_selector("#view", state="hidden", timeout=10000)
        assert pg.evaluate("mdt.view") is None
        base, token = local_console.split("/?token=")
        for url in (base + "/", base + "/?token=wrong", base + "/static/console.js"):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(url, timeout=10)
            assert e.value.code == 403
        host, port = base.removeprefix("http://").split(":")
        for origin in ("http://evil.example", base):
            s = socket.create_connection((host, int(port)), timeout=10)
            s.sendall((f"GET /ws?token={token} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                       f"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                       f"Origin: {origin}\r\n\r\n").encode())
            status = s.recv(200).split(b"\r\n")[0]
            s.close()
            assert (b"403" in status) == (origin != base), status
        assert pg.evaluate("mdt.role") == "controller"  # the other connection only viewed
    finally:
        pg.context.close()


def test_drag_lowers_the_master_until_contact_and_the_delayed_scene_shows_it(browser, local_console):
    pg = _control(_page(browser, local_console))
    try:
        _wait_running(pg)
        box = pg.locator("#video").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] * 0.4
        pg.mouse.move(x, y)
        pg.mouse.down()
        for i in range(1, 200):  # 3 px steps: about 1 mm each at this zoom
            pg.mouse.move(x, y + 3 * i)
            time.sleep(0.02)
            if pg.evaluate("mdt.state && mdt.state.fn > 0.5"):
                break
        assert pg.evaluate("mdt.state.fn") > 0.5  # the OP renders the contact force
        assert float(pg.get_attribute("#forcebar", "data-force")) > 0.5
        bar = "document.getElementById('forcefill').getBoundingClientRect().height / document.getElementById('forcebar').clientHeight"
        pg.wait_for_function(f"{bar} > 0.03", timeout=5000)  # the bar shows it (drawn at the next refresh)
        # the video lags by the round trip: the scene shows the touch after the force
        pg.wait_for_function("mdt.state.video.contact && mdt.sceneContact", timeout=10000)
        img = _shot(pg, "console-contact.png")
        pg.mouse.up()
        video = img[60:560, 10:990]
        assert video.std() > 12 and len(np.unique(video.reshape(-1, 3)[::97], axis=0)) > 50  # a drawn scene, not blank
        assert pg.evaluate("mdt.state.top") == "running"
        n = _current_trial(pg)
        pg.click("#newtrial")
        # the next trial runs (this one listed: it touched) before the next test's tab opens
        assert _current_trial(pg, after=n) == n + 1
    finally:
        pg.context.close()


def _current_trial(pg, after=0, timeout_s=90) -> int:
    """The number of the trial the local console runs (once every earlier trial is listed and
    the number is above ``after``)."""
    return pg.wait_for_function("""(after) => {
        const m = /^trial (\\d+):/.exec(mdt.local && mdt.local.status || "");
        const t = mdt.local ? mdt.local.trials : [];
        const last = t.length ? t[t.length - 1].n : 0;
        return m && +m[1] === last + 1 && +m[1] > after ? +m[1] : null;
    }""", arg=after, timeout=timeout_s * 1000).json_value()


def _press(pg, stop_n=0.3, held=False):
    if not held:
        pg.keyboard.down("ArrowDown")
    pg.wait_for_function(f"mdt.state && mdt.state.fn > {stop_n}", timeout=30000, polling=5)
    pg.keyboard.up("ArrowDown")
    time.sleep(0.8)
    pg.keyboard.down("ArrowUp")
    time.sleep(1.0)
    pg.keyboard.up("ArrowUp")


def test_switching_mmt_to_mdt_dt_starts_a_new_trial_and_lists_both(browser, local_console):
    pg = _control(_page(browser, local_console))
    try:
        rows = {}
        for method in ("mmt", "mdt-dt"):
            pg.click(f"#seg-method button[data-method={method}]")
            held = method == "mdt-dt"
            if held:  # pressed while the switch ends the trial and the next OP starts: the key is kept
                pg.keyboard.down("ArrowDown")
            pg.wait_for_function(f"mdt.config && mdt.config.method === '{method}' && mdt.local.settings.method === '{method}'",
                                 timeout=60000)
            # this trial's number: the console starts a trial once the last one is listed, so the
            # trial running is the one after the last row (a row of the last test's trial may still
            # be on its way when this test starts: counting rows would take it for this one's)
            n = _current_trial(pg)
            _wait_running(pg)
            if not held:
                time.sleep(0.3)
            _press(pg, held=held)
            pg.wait_for_function(f"mdt.local.trials.some((t) => t.n === {n})", timeout=30000)
            rows[method] = pg.evaluate(f"mdt.local.trials.find((t) => t.n === {n})")
        frame = 1 / 30
        mmt, mdt = rows["mmt"], rows["mdt-dt"]
        assert mmt["method"] == "mmt" and mdt["method"] == "mdt-dt"
        assert pg.evaluate("mdt.local.top_starts") == 1  # one TOP for all trials: each negotiated its session
        assert mdt["n"] == mmt["n"] + 1  # the trial aborted by the switch (no touch) is not listed, no number skipped
        numbers = pg.evaluate("mdt.local.trials.map((t) => t.n)")
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
        assert mmt["completed"] and mdt["completed"]
        td = mmt["delay_ms"] / 1e3
        assert td - 0.02 <= mmt["metrics"]["asynchrony_s"] <= td + frame + 0.03  # felt about Td before seen
        want = -(0.05 + 0.005)  # MDT-DT: -(Δt + margin)
        assert want - 0.03 <= mdt["metrics"]["asynchrony_s"] <= want + frame + 0.03
        table = pg.inner_text("#trials tbody")
        assert "MMT" in table and "MDT-DT" in table
        _shot(pg, "console-trials.png")
    finally:
        pg.context.close()


def test_closing_the_tab_mid_trial_keeps_the_loop_and_zeroes_the_pointer_force(browser, local_console):
    ctl = _control(_page(browser, local_console))
    viewer = _page(browser, local_console)
    try:
        assert ctl.evaluate("mdt.role") == "controller" and viewer.evaluate("mdt.role") == "viewer"
        _wait_running(ctl)
        ctl.keyboard.down("ArrowDown")
        ctl.wait_for_function("mdt.state && mdt.state.fn > 1.0", timeout=30000, polling=5)
        ctl.keyboard.up("ArrowDown")
        viewer.wait_for_function("mdt.state && mdt.state.fn > 1.0", timeout=5000)
        viewer.evaluate("""() => { window.__cfg = mdt.config; window.__s = [];
            setInterval(() => { if (mdt.state && mdt.config === window.__cfg)
                window.__s.push([mdt.state.t_wall, mdt.state.loop.ticks, mdt.state.fn, mdt.state.loop.missed]); }, 20); }""")
        time.sleep(1.0)
        t_close = time.time()
        ctl.context.close()  # mid-trial, pressing on the object
        viewer.wait_for_function("mdt.state && mdt.state.fn < 0.02", timeout=3000)
        time.sleep(1.5)
        samples = np.array(viewer.evaluate("window.__s"))
        before, after = samples[samples[:, 0] <= t_close], samples[samples[:, 0] > t_close]
        if len(before) < 15:  # a 20 ms timer that fired fewer than 15 times in 1 s: the page itself was starved
            pytest.skip(f"the viewer sampled {len(before)} times in the second before the close (host overloaded)")
        assert len(after) > 5 and after[-1, 2] < 0.02 and samples[0, 2] > 1.0  # the force went to zero

        def rate(s):
            return (s[-1, 1] - s[0, 1]) / (s[-1, 0] - s[0, 0])

        def missed(s):
            return (s[-1, 3] - s[0, 3]) / max(1.0, s[-1, 1] - s[0, 1])

        if rate(before) < 900:  # the host did not give the loop its 1 kHz before the close: nothing to compare
            pytest.skip(f"the OP loop ran at {rate(before):.0f} Hz before the close (host overloaded)")
        assert 900 <= rate(after) <= 1010, (rate(before), rate(after))  # the loop kept its 1 kHz through the close
        assert missed(after) < max(0.05, 2 * missed(before)), (missed(before), missed(after))  # few missed ticks
        viewer.wait_for_function("document.getElementById('takecontrol').hidden === false", timeout=5000)
    finally:
        viewer.context.close()
