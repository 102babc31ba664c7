"""Benchmark: OP station step time and the simulator's real-time factor.

Prints
  (a) the OP station's step time, median and p99, called from Python through
      ``OpStation.step`` as the real-time runtime does (target: <= 5 µs median, so the
      loop can run at 4 kHz), and the same ``op_step`` inside compiled code;
  (b) the real-time factor of a 5 s trial after warm-up: simulated seconds per wall
      second of ``run_trial`` (all of it: setup, compiled loop, metrics), as a sweep runs it
      (``record=False``; target >= 4000x) and with the full time series (``record=True``,
      what ``simulate --plot`` uses); and the compiled loop's time per tick (the loop call's
      wall time, argument passing included, over the ticks run; target <= 150 ns);
  (c) how many ticks of that trial carry a subnormal master velocity (the device's
      velocity filter decays to the smallest subnormals when the quantised position stands
      still, and stays there: each multiplication with such a value takes a ~100-cycle
      microcode assist on this class of CPU), and the compiled loop's time per tick for the
      same trial without position quantisation (``device_resolution_m = 0``: no stuck
      velocity), which is the loop's cost without those assists.

Run: ``python benchmarks/bench_sim.py`` (after ``pip install -e .``).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from numba import njit

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.sim import runner as R
from mdteleop.stations import op as OPS


def bench_op_step(n: int = 50_000) -> tuple[float, float, float]:
    sc = Scenario()
    op = OPS.OpStation(R.build_params(sc)["op"], 500.0)
    plane = M.PlaneUpdate(seq=1, t_send_s=0.0, normal=(0.0, 0.0, 1.0), d_m=0.0, rms_m=0.0).to_row()
    op.step(0.0, (0, 0, 0.1), (0, 0, 0), [plane])
    tele = M.Telemetry(seq=1, t_send_s=0.0, x_m=(0, 0, 0.1), f_n=(0, 0, 0), echo_seq=1, echo_t_s=0.0,
                       hold_s=0.0, status=0).to_row()
    times = np.empty(n)
    z = 0.05
    for i in range(n):
        # approach and press a plane, with one telemetry row per tick, as in the runtime
        z = 0.05 - 0.06 * (i / n)
        tele[M.F_SEQ] = i + 2
        tele[M.T_ECHO_SEQ] = i + 1
        tele[M.T_ECHO_T] = i * 0.001 - 0.2
        t0 = time.perf_counter_ns()
        op.step(i * 0.001, (0.0, 0.0, z), (0.0, 0.0, -0.06), (tele,))
        times[i] = time.perf_counter_ns() - t0
    times = times[1000:] / 1e3

    @njit
    def compiled(n, st, p, kmap, hist, inbox, outbox):
        for i in range(n):
            OPS.op_step(st, p, kmap, hist, inbox, 0, outbox, 0.0, 0.0, 0.05 - 0.06 * i / n, 0.0, 0.0, -0.06,
                        60.0 + i * 0.001)
        return st[0].fz

    compiled(10, op.st, op.p, op.kmap, op.hist, op.inbox, op.outbox)
    t0 = time.perf_counter()
    compiled(200_000, op.st, op.p, op.kmap, op.hist, op.inbox, op.outbox)
    per_compiled = (time.perf_counter() - t0) / 200_000 * 1e6
    return float(np.median(times)), float(np.percentile(times, 99)), per_compiled


# a trial that lasts 5 s of simulated time: slow approach (10 cm/s) and a long press
TRIAL = {"max_duration_s": 5.0, "operator": {"velocity_m_per_s": 0.1, "press_time_s": 3.0}}


def bench_trial(record: bool, reps: int = 101, world: dict | None = None) -> tuple[float, float, float]:
    """(simulated seconds, real-time factor of run_trial, compiled loop ns per tick);
    ``world``: WorldConfig fields to change."""
    sc = Scenario.model_validate({**TRIAL, "world": world or {}})
    R.run_trial(sc, record=record)  # warm-up: compile or load the cached loop
    walls = []
    loop_walls = []
    orig = R._loop

    def timed(*a):
        t0 = time.perf_counter()
        n = orig(*a)
        loop_walls.append(time.perf_counter() - t0)
        return n

    for _ in range(reps):
        t0 = time.perf_counter()
        R._loop = timed
        try:
            res = R.run_trial(sc, record=record)
        finally:
            R._loop = orig
        walls.append(time.perf_counter() - t0)
    sim_s = res.metrics["duration_s"]
    ticks = round(sim_s / sc.dt_s)
    return sim_s, sim_s / statistics.median(walls), statistics.median(loop_walls) / ticks * 1e9


def subnormal_ticks() -> tuple[int, int]:
    """(ticks whose recorded master velocity has a subnormal component, ticks) of the trial."""
    rec = R.run_trial(Scenario.model_validate(TRIAL), record=True).rec
    vm = rec[:, R.R_VM:R.R_VM + 3]
    sub = (vm != 0.0) & (np.abs(vm) < np.finfo(np.float64).tiny)
    return int(np.any(sub, axis=1).sum()), rec.shape[0]


def main() -> None:
    med, p99, comp = bench_op_step()
    print(f"OP step (OpStation.step from Python): median {med:.2f} µs, p99 {p99:.2f} µs  (target <= 5 µs median)")
    print(f"OP step (op_step inside compiled code): {comp * 1e3:.0f} ns")
    for record in (False, True):
        sim_s, rtf, ns_tick = bench_trial(record)
        what = "record=True (full time series)" if record else "record=False (as in a sweep)"
        target = "" if record else "  (targets: >= 4000x, <= 150 ns per tick)"
        print(f"trial of {sim_s:.2f} s simulated, {what}: real-time factor {rtf:.0f}x for run_trial, "
              f"compiled loop {ns_tick:.0f} ns per tick{target}")
    n_sub, n = subnormal_ticks()
    _, _, ns_exact = bench_trial(False, world={"device_resolution_m": 0.0})
    print(f"ticks with a subnormal master velocity: {n_sub} of {n}; the same trial without position "
          f"quantisation (no stuck velocity): compiled loop {ns_exact:.0f} ns per tick")


if __name__ == "__main__":
    main()
