"""Hand-written mutants: does each behaviour the tests are meant to guard fail a test when broken?

Each mutant is one behaviour-changing edit of the source (a sign, a comparison, a check removed, a
constant changed) and the tests near it that must fail. For each one in turn this script applies the
edit, runs those tests, restores the file and reports whether the mutant was *killed* (a test failed)
or *SURVIVED* (the tests pass on broken code: a gap). See tests/README.md.

    python tools/mutants.py            # all mutants, a table at the end; exit 1 if any survived
    python tools/mutants.py --list     # names only
    python tools/mutants.py hold-keeps-operator-force replay-window-edge

Compiled code is recompiled for each mutant in a fresh numba cache directory (the package's own
cache is left alone), so a run takes a few minutes; run it alone on a shared machine. Each file is
restored after its mutant, also on Ctrl-C; ``git status`` should be clean afterwards. A mutant
whose fragment is gone (the code was changed) is reported STALE: update it to the new code.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    name: str
    path: str  # relative to the repository
    old: str  # must occur exactly once in the file
    new: str
    tests: tuple[str, ...]  # pytest node ids or files
    behaviour: str


MUTANTS = (
    Mutant("hold-keeps-operator-force", "src/mdteleop/stations/top.py",
           "                                 0.0, 0.0, 0.0, nx, ny, nz, cap,",
           "                                 s.fm_x, s.fm_y, s.fm_z, nx, ny, nz, cap,",
           ("tests/stations/test_top.py",),
           "TOP HOLD holds the slave without the operator's force"),
    Mutant("replay-window-edge", "src/mdteleop/net/protocol.py",
           "        if back >= self.size:", "        if back > self.size:",
           ("tests/net/test_protocol.py",),
           "a counter exactly one window behind the newest is refused"),
    Mutant("plane-duplicate-seq-applied", "src/mdteleop/stations/op.py",
           "            if seq <= s.plane_seq:", "            if seq < s.plane_seq:",
           ("tests/stations/test_op.py",),
           "a plane update not newer than the last applied is ignored"),
    Mutant("plane-seq-not-checked", "src/mdteleop/stations/op.py",
           "            if seq <= s.plane_seq:", "            if seq <= s.plane_seq and False:",
           ("tests/stations/test_op.py",),
           "an older (reordered) plane update is ignored"),
    Mutant("tangential-offset-not-frozen", "src/mdteleop/stations/op.py",
           "        if not in_c:\n            s.tx_m, s.ty_m, s.tz_m = tangential_offset(",
           "        if True:\n            s.tx_m, s.ty_m, s.tz_m = tangential_offset(",
           ("tests/stations/test_op.py", "tests/core/test_displacement.py"),
           "rule 3: the map-lookup offset is frozen in contact"),
    Mutant("rls-no-forgetting", "src/mdteleop/core/estimation.py",
           "    inv = 1.0 / lam\n", "    inv = 1.0\n",
           ("tests/core/test_estimation.py",),
           "RLS forgets at the rate lambda implies"),
    Mutant("top-ignores-lambda", "src/mdteleop/stations/top.py",
           "s.one_f, fn, q.rls_lambda)", "s.one_f, fn, 1.0)",
           ("tests/stations/test_top.py",),
           "the TOP's estimator uses its configured lambda"),
    Mutant("rel-std-doubled", "src/mdteleop/core/estimation.py",
           "    return math.sqrt(v) / abs(k)", "    return 2.0 * math.sqrt(v) / abs(k)",
           ("tests/core/test_estimation.py",),
           "rel_std is the standard deviation of the estimate"),
    Mutant("no-pull-side-cap", "src/mdteleop/core/slave.py",
           "        if fc > f_thresh_n:\n            fc = f_thresh_n\n        elif fc < -f_thresh_n:",
           "        if fc < -f_thresh_n:",
           ("tests/core/test_slave.py",),
           "the slave's PD force is capped at F_thresh on the pull side too"),
    Mutant("delay-decrease-unlimited", "src/mdteleop/core/delay.py",
           "    if target < estimate_s - step:", "    if False:",
           ("tests/core/test_delay.py",),
           "the delay estimate falls no faster than its rate limit"),
    Mutant("ranksum-expected-of-y", "src/mdteleop/experiments/stats.py",
           "    expected = n1 * (n + 1) / 2.0", "    expected = n2 * (n + 1) / 2.0",
           ("tests/experiments/test_experiment_stats.py",),
           "rank-sum statistic with unequal group sizes"),
    Mutant("cohen-d-weights-swapped", "src/mdteleop/experiments/stats.py",
           "((len(xs) - 1) * xs.var(ddof=1) + (len(ys) - 1) * ys.var(ddof=1))",
           "((len(ys) - 1) * xs.var(ddof=1) + (len(xs) - 1) * ys.var(ddof=1))",
           ("tests/experiments/test_experiment_stats.py",),
           "Cohen's d pools the variances by each group's size"),
    Mutant("findings-a-lead-tolerance", "src/mdteleop/experiments/findings.py",
           "<= 0.25 * r.delay_s", "<= 0.3 * r.delay_s",
           ("tests/experiments/test_findings.py",),
           "Experiment A: MMT's lead counts as about Td within a quarter of Td"),
    Mutant("findings-a-jump-ignored", "src/mdteleop/experiments/findings.py",
           "                            and r.model_jump_n_mean <= base.model_jump_n_mean)",
           "                            or r.model_jump_n_mean <= base.model_jump_n_mean)",
           ("tests/experiments/test_findings.py",),
           "Experiment A: MDT must reduce the asynchrony and the jump"),
    Mutant("findings-a-limit-order", "src/mdteleop/experiments/findings.py",
           '        grows = list(known["predicted_limit_m"]) == sorted(known["predicted_limit_m"])',
           "        grows = True",
           ("tests/experiments/test_findings.py",),
           "Experiment A: 'partly' only when the predicted limit grows with the delay"),
    Mutant("handshake-capabilities-16-bit", "src/mdteleop/net/protocol.py",
           "    return dict(version=version, capabilities=caps, rate_hz=rate,",
           "    return dict(version=version, capabilities=caps & 0xFFFF, rate_hz=rate,",
           ("tests/net/test_fuzz.py",),
           "a decoded body carries exactly what its bytes say"),
    Mutant("loop-skips-a-deadline-too-many", "src/mdteleop/rt/loop.py",
           "                    k_next = (now - t0) // period + 1", "                    k_next = (now - t0) // period + 2",
           ("tests/rt/test_loop.py::test_slow_callback_runs_at_its_own_pace",),
           "a slow callback runs at every second deadline, no fewer"),
)


class StaleMutant(Exception):
    """The source changed under a mutant: its fragment is no longer there exactly once."""


def run(m: Mutant, cache_root: Path) -> tuple[bool, float, str]:
    """(killed, seconds, the failing tests or pytest's last line) for one mutant."""
    path = ROOT / m.path
    text = path.read_text()
    if text.count(m.old) != 1:
        raise StaleMutant(f"its fragment occurs {text.count(m.old)} times in {m.path}, not once: update the mutant")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_root / m.name))
    cmd = [sys.executable, "-m", "pytest", "-q", "-rf", "-p", "no:cacheprovider", "-p", "no:rerunfailures",
           "-m", "not slow", *m.tests]
    t0 = time.monotonic()
    try:
        path.write_text(text.replace(m.old, m.new))
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    finally:
        path.write_text(text)
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    failed = [ln.split()[1].split("::")[-1] for ln in lines if ln.startswith("FAILED ")]
    detail = ", ".join(failed) if failed else (lines[-1] if lines else r.stderr.strip()[-200:])
    return r.returncode != 0, time.monotonic() - t0, detail


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="mutants to run (default: all)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    args = ap.parse_args()
    if args.list:
        for m in MUTANTS:
            print(f"{m.name:34s} {m.path}: {m.behaviour}")
        return 0
    known = {m.name for m in MUTANTS}
    unknown = [n for n in args.names if n not in known]
    if unknown:
        print(f"error: unknown mutant(s) {unknown}; see --list", file=sys.stderr)
        return 2
    chosen = [m for m in MUTANTS if not args.names or m.name in args.names]
    survived = []
    with tempfile.TemporaryDirectory(prefix="mdteleop-mutants-") as tmp:
        for m in chosen:
            try:
                killed, secs, last = run(m, Path(tmp))
            except StaleMutant as e:
                print(f"STALE    {m.name:34s} {e}", flush=True)
                survived.append(m.name)
                continue
            print(f"{'killed  ' if killed else 'SURVIVED'} {m.name:34s} {secs:6.1f} s  {last}", flush=True)
            if not killed:
                survived.append(m.name)
    print(f"{len(chosen) - len(survived)} of {len(chosen)} mutants killed"
          + (f"; survived or stale: {survived}" if survived else ""))
    return 1 if survived else 0


if __name__ == "__main__":
    raise SystemExit(main())
