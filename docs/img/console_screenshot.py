"""Makes the README's screenshot of the console (``docs/img/console.png``).

Runs ``mdteleop console`` with its defaults (round trip, shift limit, object and prior as a new
user finds them), drives it from a headless Chromium with the arrow keys as a user would (an MMT trial,
an MDT trial, then a press of the third trial), and takes the picture while the third press
holds the tool on the object (the key pushes with 2 N): the force under the 4 N limit line, the delayed scene showing the
touch, the trial list with the first two trials.

    python docs/img/console_screenshot.py [OUT.png]   (default: docs/img/console.png)

Needs the ``dev`` extra (Playwright) and a Chromium (``mdteleop.console.browser``).
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLI = [sys.executable, "-m", "mdteleop.cli.main"]
OUT = Path(__file__).with_name("console.png")


def _url(log: Path, proc: subprocess.Popen, timeout_s: float = 90.0) -> str:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = re.search(r"console: (http\S+)", log.read_text(errors="replace"))
        if m:
            return m.group(1)
        if proc.poll() is not None:
            raise SystemExit(f"mdteleop console exited: {log.read_text(errors='replace')}")
        time.sleep(0.1)
    raise SystemExit("mdteleop console printed no URL")


def _press(pg, hold_s: float, release: bool = True) -> None:
    """Hold the down arrow until the page shows a force and ``hold_s`` longer (the key pushes with at
    most the pointer device's press force), then, with ``release``, the up arrow until it is gone."""
    pg.wait_for_function("mdt.state && mdt.state.phase === 'running' && mdt.state.top === 'running'", timeout=90000)
    pg.keyboard.down("ArrowDown")
    pg.wait_for_function("mdt.state.fn > 0.3", timeout=20000)
    time.sleep(hold_s)
    if release:
        pg.keyboard.up("ArrowDown")
        pg.keyboard.down("ArrowUp")
        pg.wait_for_function("mdt.state.fn < 0.01", timeout=20000)
        time.sleep(0.4)
        pg.keyboard.up("ArrowUp")


def _trials(pg) -> int:
    return pg.evaluate("mdt.local ? mdt.local.trials.length : 0")


def main(argv: list[str]) -> int:
    from playwright.sync_api import sync_playwright

    from mdteleop.console.browser import launch

    out = Path(argv[0]) if argv else OUT
    tmp = Path(tempfile.mkdtemp(prefix="console-shot-"))
    log = tmp / "console.txt"
    proc = subprocess.Popen(CLI + ["console"], stdout=open(log, "w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        url = _url(log, proc)
        with sync_playwright() as p:
            b = launch(p)
            pg = b.new_page(viewport={"width": 1280, "height": 800}, bypass_csp=True)  # the script evaluates code; the page keeps its CSP
            pg.goto(url)
            pg.wait_for_function("window.mdt && mdt.connected && mdt.role === 'controller' && mdt.local", timeout=30000)
            if pg.evaluate("mdt.view !== null"):
                pg.click("#viewsubmit")  # the intro
            pg.select_option("#speed", "0.05")
            for method in ("mmt", "mdt"):
                n = _trials(pg)
                pg.click(f"#seg-method button[data-method='{method}']")
                pg.wait_for_function(f"mdt.config && mdt.config.method === '{method}' && mdt.state && mdt.state.phase === 'running'",
                                     timeout=90000)
                _press(pg, 1.0)
                pg.wait_for_function(f"mdt.local.trials.length > {n}", timeout=30000)
            _press(pg, 0.0, release=False)
            pg.wait_for_function("mdt.sceneContact && mdt.state.fn > 1.5", timeout=20000)
            time.sleep(1.0)  # the plot shows the press, the scene the touch
            pg.screenshot(path=str(out))
            pg.keyboard.up("ArrowDown")
            b.close()
    finally:
        proc.terminate()
        proc.wait(30)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
