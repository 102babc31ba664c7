"""The console with image frames: a pattern camera at the TOP, 150 ms backward delay, in Chromium.

Its own module so that the local console of ``test_browser.py`` (three more real-time
processes) is stopped before it runs.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np

from .test_browser import (
    CLI,
    _page,
    _shot,
    _stop,
    _wait_line,
)


def test_pattern_camera_frames_lag_capture_by_the_backward_delay_and_no_more(browser, tmp_path, compiled_stations):
    # The three stations run at normal priority here: on a two-core machine three SCHED_FIFO loops
    # busy-waiting before each deadline take the cores from the browser, and this test measures
    # the display path (the loops' own timing is measured by test_browser.py and bench_console.py).
    from mdteleop.net.protocol import keygen
    from mdteleop.rt.cameras import decode_pattern

    key = str(keygen(tmp_path / "k.key"))
    logs = {n: tmp_path / f"{n}.err" for n in ("top", "relay", "op")}
    top = subprocess.Popen(CLI + ["top", "--listen", "127.0.0.1:0", "--key", key, "--camera", "pattern", "--duration", "120s",
                                 "--no-realtime"],
                           stderr=open(logs["top"], "w"), stdin=subprocess.DEVNULL)
    procs = [top]
    try:
        tport = _wait_line(logs["top"], r"listening on 127\.0\.0\.1:(\d+)", top).group(1)
        relay = subprocess.Popen(CLI + ["relay", "--listen", "127.0.0.1:0", "--to", f"127.0.0.1:{tport}",
                                        "--delay-backward", "150ms", "--no-realtime"],
                                 stderr=open(logs["relay"], "w"), stdin=subprocess.DEVNULL)
        procs.append(relay)
        rport = _wait_line(logs["relay"], r"relay 127\.0\.0\.1:(\d+) <->", relay).group(1)
        op = subprocess.Popen(CLI + ["op", "--connect", f"127.0.0.1:{rport}", "--key", key, "--console", "--device", "pointer",
                                     "--duration", "60s", "--quiet", "--no-realtime"],
                              stderr=open(logs["op"], "w"), stdin=subprocess.DEVNULL)
        procs.append(op)
        url = _wait_line(logs["op"], r"console: (http\S+)", op).group(1)
        pg = _page(browser, url)
        pg.wait_for_function("mdt.imageMode && mdt.framesPainted > 30", timeout=60000)
        time.sleep(5.0)
        got = pg.evaluate("""() => {
            const r = mdt.imageRect, c = document.getElementById('image');
            const px = c.getContext('2d').getImageData(r.x, r.y, r.w, Math.ceil(40 * r.scale)).data;
            return {paints: mdt.paints.filter(p => p.kind === 'image'), rect: r, px: Array.from(px)};
        }""")
        paints = [p for p in got["paints"] if p["t_paint"] > got["paints"][-1]["t_paint"] - 5000]
        lag = np.array([p["t_paint"] - p["t_capture"] for p in paints])
        fps = 30.0
        period_ms = 1000 / fps
        assert len(paints) > 0.5 * 5 * fps  # most frames shown (a late page drops, never queues)
        # The claim is functional: a frame is shown one backward delay after its capture, plus the
        # display path (TOP encode and chunks, OP, console, the page's decode), and never earlier.
        # A typical frame is shown within one frame period + 30 ms of its network arrival; no frame
        # waits behind others (one image in flight per tab), so even the slow tail stays within a few
        # frame periods. The tail's figures under load are the benchmark's (bench_console.py): on two
        # cores beside three 1 kHz loops and the browser, a p95 bound of one period + 30 ms failed
        # CI runs with no fault in the code (p50 192, p95 229 ms).
        pct = np.percentile(lag, [5, 50, 95])
        assert pct[0] >= 150, pct  # never earlier than the network allows
        assert pct[1] <= 150 + period_ms + 30, pct
        assert pct[2] <= 150 + 4 * period_ms, pct
        # no queue: the display path (OP receipt -> paint) of the frames shown is bounded the same way
        shown_ms = np.array([p["t_paint"] - p["t_op_recv"] for p in paints])
        assert np.percentile(shown_ms, 50) <= period_ms, np.percentile(shown_ms, [50, 95])
        r = got["rect"]
        rgb = np.array(got["px"], dtype=np.uint8).reshape(-1, r["w"], 4)[..., :3]
        shown = decode_pattern(rgb, width=r["width"])
        assert shown is not None and shown[0] == paints[-1]["frame"]  # what is on screen is the frame last painted
        _shot(pg, "console-pattern.png")
        pg.context.close()
    finally:
        _stop(*reversed(procs))
