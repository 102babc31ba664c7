"""Benchmark of the operator console's cost to the haptic loop and of its display latency.

Runs, through ``mdteleop relay`` (200 ms round trip), ``mdteleop top`` and ``mdteleop op``
with the simulated operator doing Experiment B's liver task (three areas, about 7 s), each
condition ``--runs`` times:

* ``none``: the OP without a console;
* ``console``: ``op --console``, no browser connected;
* ``browser``: ``op --console`` with a headless Chromium drawing the page (the 3D scene
  from state frames, the force bar and plot).

Prints per condition the OP loop's period jitter p99, missed ticks, step cost p50/p99 and
longest gap (from ``op --json``, median over the runs), and for ``browser`` the console's
added display latency (OP receive -> the frame handed to the browser's compositor, p50/p95
over every frame drawn after the first second, and by stage), the CPU share of the console
process (utime + stime over the run's wall time) and of every process on the machine in each
run (who competes for the two cores), and the page's clock offset estimate
with its bound (half the best ping round trip): page and process share one host's clock.

The end of the display latency is when a task the page posts right after its draw calls
runs: after that frame's style, layout, paint and commit (and, for a WebGL canvas under
software compositing, the read-back), so the frame has reached the compositor. The
compositor's own work and the display's refresh come after it and are not measured.
Target: jitter p99 and missed ticks with a browser within 20 % of ``console``; latency p95 at
most one refresh + 10 ms (26.7 ms at 60 Hz). The stations ask for SCHED_FIFO as ``mdteleop
console`` runs them (``--realtime`` to choose; ``--realtime op,top,relay`` all three); the
TOP's and the relay's own figures are printed at the end (their exit lines), and the TOP
capture -> OP receive time of the drawn frames minus the relay's backward delay shows how well
the relay kept its delay while the browser drew.

    python benchmarks/bench_console.py [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from mdteleop.console.local import REALTIME_STATIONS

CLI = [sys.executable, "-m", "mdteleop.cli.main"]
SCENARIO = ["--task", "liver", "--stiffness", "1N/cm,5N/cm,25N/cm", "--k-init", "5N/cm"]
TICK_S = os.sysconf("SC_CLK_TCK")
TARGET_MS = 1000.0 / 60.0 + 10.0  # [ms] display latency target at p95: one refresh at 60 Hz + 10 ms
PROC_SCAN_S = 2.0  # [s] between two scans of every process's CPU time while the browser draws


def _wait(path: Path, pattern: str, proc, timeout_s=120.0) -> re.Match:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = re.search(pattern, path.read_text(errors="replace") if path.exists() else "")
        if m:
            return m
        if proc.poll() is not None:
            raise SystemExit(f"exited early: {path.read_text(errors='replace')}")
        time.sleep(0.05)
    raise SystemExit(f"no {pattern!r} in {path}")


def _cpu_s(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / TICK_S
    except (OSError, IndexError, ValueError):
        return None


def _cpu_all() -> dict[int, tuple[float, str]]:
    """CPU time [s] and command line of every process."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                cpu = _cpu_s(int(d.name))
            except OSError:
                continue
            if cpu is not None:
                out[int(d.name)] = (cpu, cmd)
    return out


PROC_KINDS = (("mdteleop.console.server", "console"), (" op ", "op"), (" top ", "top"), (" relay ", "relay"),
              ("--type=renderer", "browser: renderer"), ("--type=gpu-process", "browser: GPU process"),
              ("--type=", "browser: other"), ("chrom", "browser: main"), ("playwright", "playwright driver"),
              ("bench_console.py", "this benchmark"))


def _cpu_diff(a: dict, b: dict, wall_s: float) -> dict[str, float]:
    """CPU share [1 = one core] per kind of process between two :func:`_cpu_all` snapshots."""
    agg: dict[str, float] = {}
    for pid, (cpu, cmd) in b.items():
        kind = next((name for key, name in PROC_KINDS if key in cmd), None)
        if kind is None:  # someone else's work on the machine: named, it says why a run is slower
            kind = "other: " + (" ".join(Path(w).name if w.startswith("/") else w for w in cmd.split()[:3])[:40] or "kernel")
        agg[kind] = agg.get(kind, 0.0) + cpu - a.get(pid, (0.0, ""))[0]
    return {k: v / wall_s for k, v in agg.items() if v / wall_s >= 0.005}


def _console_pid(op_pid: int) -> int | None:
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if f"PPid:\t{op_pid}\n" in (d / "status").read_text() and b"mdteleop.console.server" in (d / "cmdline").read_bytes():
                    return int(d.name)
            except OSError:
                continue
    return None


def _rt_flag(station: str, realtime: set[str]) -> list[str]:
    return [] if station in realtime else ["--no-realtime"]


def run_op(tmp: Path, key: str, port: int, cond: str, i: int, browser, realtime: set[str]) -> dict:
    js = tmp / f"{cond}-{i}.json"
    err = tmp / f"{cond}-{i}.err"
    args = ["op", "--connect", f"127.0.0.1:{port}", "--key", key, "--json", str(js), "--quiet", *SCENARIO,
            *_rt_flag("op", realtime)]
    if cond != "none":
        args.append("--console")
    op = subprocess.Popen(CLI + args, stderr=open(err, "w"), stdin=subprocess.DEVNULL)
    out = {"cond": cond}
    page = None
    cpu0 = t0 = cpid = None
    if cond != "none":
        url = _wait(err, r"console: (http\S+)", op).group(1)
        end = time.monotonic() + 30.0
        while cpid is None and op.poll() is None and time.monotonic() < end:
            cpid = _console_pid(op.pid)
            time.sleep(0.02)
        if browser is not None:
            page = browser.new_page(viewport={"width": 1280, "height": 800}, bypass_csp=True)
            page.goto(url)
        else:  # the console answers: its start-up (imports, binding) is over
            urllib.request.urlopen(url, timeout=30).read()
        if cpid is not None:
            # CPU share from here on (serving), start-up CPU apart: the start-up is a one-off cost of
            # each OP start, and counted in the share of a 7 s trial it looked like a busy poll
            cpu0, t0 = _cpu_s(cpid), time.monotonic()
            out["console_start_cpu_s"] = cpu0
    procs0 = (_cpu_all(), time.monotonic())
    last = None
    t_scan = time.monotonic()
    while op.poll() is None:
        if cpid is not None and _cpu_s(cpid) is not None:
            last = (_cpu_s(cpid), time.monotonic())
        if time.monotonic() - t_scan >= PROC_SCAN_S or "procs" not in out:
            # a scan of every process costs about 6 ms of CPU: every 2 s, not at each poll, so that
            # the benchmark's own sampling stays out of the two cores it measures (0.3 % of a core)
            t_scan = time.monotonic()
            out["procs"] = _cpu_diff(procs0[0], _cpu_all(), t_scan - procs0[1])
        time.sleep(0.5)
    if page is not None:
        # read once, after the trial: the page keeps its last 600 frames (20 s at 30 fps, the trial
        # is about 7 s), and reading them while it draws would take the page's main thread from
        # the frames being measured
        out["paints"], out["offset"], out["draw_ms"] = page.evaluate(
            "[mdt.paints.slice(), [mdt.offsetMs, mdt.rttMs], [mdt.renderMs.slice(), mdt.plotMs ? mdt.plotMs.slice() : []]]")
        page.close()
    if cpid is not None and last is not None and cpu0 is not None:
        out["console_cpu"] = (last[0] - cpu0) / (last[1] - t0)
    loop = json.loads(js.read_text())["runtime"]["loop"]
    out.update({k: loop[k] for k in ("jitter_p99_us", "missed", "ticks", "cost_p50_us", "cost_p99_us", "gap_max_ms")})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None, help="write every run's figures and the page's frame records here")
    ap.add_argument("--top-nice", type=int, default=0,
                    help="nice value of a TOP at normal priority, -20..19 (negative values need privileges)")
    ap.add_argument("--conditions", default="none,console,browser",
                    help="conditions run, in this order, each --runs times (comma list of none, console, browser)")
    ap.add_argument("--realtime", default=",".join(sorted(REALTIME_STATIONS)),
                    help="stations that ask for SCHED_FIFO (comma list of op, top, relay; 'none'); default: as "
                         "'mdteleop console' runs them (console.local.REALTIME_STATIONS)")
    a = ap.parse_args()
    realtime = set() if a.realtime == "none" else set(a.realtime.split(","))
    conds = a.conditions.split(",")
    if not -20 <= a.top_nice <= 19:
        print(f"bench_console: --top-nice {a.top_nice} not in -20..19", file=sys.stderr)
        sys.exit(2)
    if not realtime <= {"op", "top", "relay"} or not 1 <= a.runs <= 100 or not set(conds) <= {"none", "console", "browser"}:
        print(f"bench_console: --realtime {a.realtime!r} must name op, top, relay (or none), --conditions "
              f"{a.conditions!r} none, console, browser; --runs {a.runs} in 1..100", file=sys.stderr)
        sys.exit(2)
    print(f"SCHED_FIFO for: {', '.join(sorted(realtime)) or 'none'}", flush=True)
    from playwright.sync_api import sync_playwright

    from mdteleop.console.browser import launch
    from mdteleop.net.protocol import keygen

    tmp = Path(tempfile.mkdtemp(prefix="bench-console-"))
    key = str(keygen(tmp / "k.key"))
    top = subprocess.Popen(CLI + ["top", "--listen", "127.0.0.1:0", "--key", key, *SCENARIO,
                                 *_rt_flag("top", realtime)], stderr=open(tmp / "top.err", "w"))
    if a.top_nice:  # the TOP's loop runs in its main thread (Linux: the nice value of that thread)
        os.setpriority(os.PRIO_PROCESS, top.pid, a.top_nice)
        print(f"TOP nice {a.top_nice}", flush=True)
    tport = _wait(tmp / "top.err", r"listening on 127\.0\.0\.1:(\d+)", top).group(1)
    relay = subprocess.Popen(CLI + ["relay", "--listen", "127.0.0.1:0", "--to", f"127.0.0.1:{tport}", "--delay", "200ms",
                                   *_rt_flag("relay", realtime)],
                             stderr=open(tmp / "relay.err", "w"))
    rport = int(_wait(tmp / "relay.err", r"relay 127\.0\.0\.1:(\d+) <->", relay).group(1))
    results = []
    try:
        with sync_playwright() as p:
            b = launch(p)
            for i in range(a.runs):
                for cond in conds:
                    r = run_op(tmp, key, rport, cond, i, b if cond == "browser" else None, realtime)
                    results.append(r)
                    print(f"{cond:8s} run {i}: jitter p99 {r['jitter_p99_us']:.1f} us, missed {r['missed']}, cost p50 "
                          f"{r['cost_p50_us']:.1f} p99 {r['cost_p99_us']:.1f} us, gap {r['gap_max_ms']:.1f} ms"
                          + (f", console CPU {100 * r['console_cpu']:.1f} % (start-up {r['console_start_cpu_s']:.2f} s)"
                             if "console_cpu" in r else ""), flush=True)
            b.close()
    finally:
        for pr in (relay, top):
            pr.terminate()
            pr.wait()
        # the TOP's loop statistics (all conditions and the pauses between them) and the relay's counters
        for name in ("top.err", "relay.err"):
            for ln in (tmp / name).read_text(errors="replace").splitlines():
                if " Hz: " in ln or ln.startswith(("forward ", "backward ")):
                    print(ln)
    if a.json is not None:
        a.json.write_text(json.dumps({"realtime": sorted(realtime), "top_nice": a.top_nice, "runs": results}))
    print("\ncondition  jitter p99 [us]  missed  cost p50/p99 [us]  gap max [ms]  console CPU (serving; start-up)")
    for cond in conds:
        rs = [r for r in results if r["cond"] == cond]
        med = {k: statistics.median(r[k] for r in rs) for k in ("jitter_p99_us", "missed", "cost_p50_us", "cost_p99_us", "gap_max_ms")}
        cpu = [r["console_cpu"] for r in rs if "console_cpu" in r]
        st = [r["console_start_cpu_s"] for r in rs if "console_start_cpu_s" in r]
        print(f"{cond:9s}  {med['jitter_p99_us']:15.1f}  {med['missed']:6.0f}  {med['cost_p50_us']:7.1f}/{med['cost_p99_us']:<9.1f}"
              f"  {med['gap_max_ms']:12.1f}  {'%.1f %%; %.2f s' % (100 * statistics.median(cpu), statistics.median(st)) if cpu else '-'}")
    meds = {}
    for cond in conds:
        rs = [r for r in results if r["cond"] == cond]
        meds[cond] = {k: statistics.median(r[k] for r in rs) for k in ("jitter_p99_us", "missed")}
    lat = []
    for r in results:
        ps = [q for q in r.get("paints", []) if q.get("t_op_recv")]
        if ps:
            t_first = ps[0]["t_paint"]
            lat += [q["t_presented"] - q["t_op_recv"] for q in ps if q["t_paint"] > t_first + 1000 and q.get("t_presented")]
    if lat:
        lat = np.array(lat)
        print(f"\nconsole added display latency (OP receive -> frame at the compositor), {len(lat)} frames: "
              f"p50 {np.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms (target <= 26.7 ms)")
        stages(results)
    emulated_delay(results)
    # the two targets, each with its verdict (medians over the runs; the spread between runs of one
    # condition is printed above)
    if "browser" in meds and "console" in meds:
        b, c = meds["browser"], meds["console"]
        for k, name in (("jitter_p99_us", "OP loop jitter p99"), ("missed", "missed ticks")):
            ok = b[k] <= 1.2 * c[k]
            print(f"target: {name} with a browser {b[k]:.1f} vs {c[k]:.1f} without (<= +20 %): {'met' if ok else 'NOT met'}")
    if len(lat):
        p95 = float(np.percentile(lat, 95))
        print(f"target: display latency p95 {p95:.1f} ms <= 26.7 ms: {'met' if p95 <= TARGET_MS else 'NOT met'}")
    for r in results:
        if "procs" in r:
            print(f"\nCPU share, {r['cond']} (100 % = one of {os.cpu_count()} cores): "
                  + ", ".join(f"{k} {100 * v:.0f} %" for k, v in sorted(r["procs"].items(), key=lambda kv: -kv[1])))
        if r.get("draw_ms"):
            sc, pl = r["draw_ms"]
            print("page's draw calls (last 120 of each): "
                  + ", ".join(f"{name} p50 {np.median(v):.2f} p95 {np.percentile(v, 95):.2f} ms"
                              for name, v in (("scene", sc), ("force plot", pl)) if v))
        if r.get("offset") and r["offset"][1] is not None:
            print(f"page clock offset estimate {r['offset'][0]:+.2f} ms (bound +-{r['offset'][1] / 2:.2f} ms)")


STAGES = (("OP receive -> console process", "t_op_recv", "t_feed"), ("console process -> WebSocket send", "t_feed", "t_send"),
          ("WebSocket send -> page receive", "t_send", "t_page_recv"), ("page receive -> next frame", "t_page_recv", "t_paint"),
          ("frame -> draw calls issued", "t_paint", "t_drawn"), ("draw calls -> compositor", "t_drawn", "t_presented"))


BACKWARD_DELAY_MS = 100.0  # the relay's TOP -> OP delay (half of --delay 200ms)


def emulated_delay(results: list[dict]) -> None:
    """How well the relay keeps its delay while the browser draws: TOP capture -> OP receive of
    each drawn video frame minus the relay's backward delay (the TOP's tick, the relay's release
    and the OP's next tick; a relay or TOP starved of CPU shows here)."""
    d = [q["t_op_recv"] - q["t_capture"] - BACKWARD_DELAY_MS for r in results for q in r.get("paints", [])
         if q.get("t_op_recv") and q.get("t_capture")]
    if d:
        print(f"emulated delay error (TOP capture -> OP receive - {BACKWARD_DELAY_MS:g} ms), {len(d)} frames: "
              f"p50 {np.median(d):.2f} ms, p95 {np.percentile(d, 95):.2f} ms, max {np.max(d):.2f} ms")


def stages(results: list[dict]) -> None:
    """Where the display latency goes: p50/p95 of each stage (host wall clock, one host)."""
    print("stage                                   p50 [ms]  p95 [ms]")
    for name, a, b in STAGES:
        d = []
        for r in results:
            ps = [q for q in r.get("paints", []) if q.get("t_op_recv")]
            if ps:
                t_first = ps[0]["t_paint"]
                d += [q[b] - q[a] for q in ps if q["t_paint"] > t_first + 1000 and q.get(a) and q.get(b)]
        if d:
            print(f"{name:38s}  {np.median(d):8.1f}  {np.percentile(d, 95):8.1f}")


if __name__ == "__main__":
    main()
