"""A headless Chromium on the console, for the browser tests, the benchmark and screenshots.

Uses the ``playwright`` package (the ``dev`` extra) with the system's Chromium (Debian's
``chromium`` package; Playwright's own browser downloads are not used), headless and
without a GPU (the page draws its scene on a 2D canvas).

    python -m mdteleop.console.browser URL out.png [--width 1280 --height 800 --wait 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

CHROMIUM_ARGS = ("--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run")
CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")


def find_chromium() -> str | None:
    """Path of a Chromium executable (``MDTELEOP_CHROMIUM`` overrides), or None."""
    env = os.environ.get("MDTELEOP_CHROMIUM")
    if env:
        return env if os.path.exists(env) else None
    for c in CANDIDATES:
        if os.path.exists(c):
            return c
    return shutil.which("chromium")


def launch(playwright, executable: str | None = None):
    """A Chromium browser from a started ``sync_playwright()``."""
    exe = executable or find_chromium()
    if exe is None:
        raise RuntimeError("no Chromium found (apt-get install chromium, or set MDTELEOP_CHROMIUM)")
    return playwright.chromium.launch(executable_path=exe, args=list(CHROMIUM_ARGS))


def screenshot(url: str, out: str, *, width: int = 1280, height: int = 800, wait_s: float = 3.0) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch(p)
        try:
            pg = b.new_page(viewport={"width": width, "height": height})
            pg.goto(url)
            time.sleep(wait_s)
            pg.screenshot(path=out)
        finally:
            b.close()


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mdteleop.console.browser", description=__doc__.splitlines()[0])
    ap.add_argument("url")
    ap.add_argument("out")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=800)
    ap.add_argument("--wait", type=float, default=3.0)
    a = ap.parse_args(argv)
    screenshot(a.url, a.out, width=a.width, height=a.height, wait_s=a.wait)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main())
