"""Benchmark: Experiments A and B at full size on a process pool.

Runs Experiment A with 20 repetitions (3 delays × 4 velocities × 6 limits × 20 = 1,440
trials) and Experiment B with 100 simulated subjects × 16 rounds (1,600 trials) on
``--workers`` processes (default 2), exactly as ``mdteleop experiment a|b --workers 2``
does, into a fresh temporary directory, and prints for each the wall time of the sweep
(pool start, trials, persistence, consolidation), the simulated seconds, the real-time
factor (simulated seconds / wall seconds), the time to write the figures and the report,
and the totals; for the report also the CPU seconds of this process and of the processes
that draw the figures (forked, two on two cores), whose sum over the wall time says how
busy the cores were. The first report pays the import of matplotlib (about 0.3 s), the
first Experiment-B report that of scipy.stats (about 0.5 s): a CLI run of one experiment
pays them too. Each report is of one experiment alone, as the CLI writes it, so the
Experiment-B line is the case of ``report.markdown._Later``: the B figure's tasks start
building it before scipy.stats is imported and get its p-values through pipes (a report of
B alone measured 1.58 s median with it, 1.76 s with the p-values computed before the tasks
start; 13 alternating runs each). Targets on a 2-core machine: both sweeps together within 4 s wall, both
figures-and-report steps together within 2 s.

``--profile`` also splits the per-trial cost, serially in this process, over a sample of
conditions: scenario construction (pydantic), ``run_trial`` set-up (records, channels,
RNGs), the compiled loop, the metrics, and flattening.

Run: ``python benchmarks/bench_experiments.py [--workers 2] [--profile]`` (after
``pip install -e .``). The first run after a source change compiles the simulator's loop
(about 30 s, cached on disk afterwards); the warm-up line reports it.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from mdteleop.experiments import BATCH_SIZE
from mdteleop.experiments import trial as T
from mdteleop.experiments.run import (
    ExperimentA,
    ExperimentB,
    run_experiment,
    write_experiment_report,
)


def warm_up() -> float:
    """Load (or compile) the simulator's compiled loop in this process; seconds taken."""
    t0 = time.perf_counter()
    T.run_condition(ExperimentA(repetitions=1, delays_s=(0.2,), velocities_m_per_s=(0.2,),
                                limits_m=(0.03,)).conditions()[0])
    return time.perf_counter() - t0


def run_one(spec, root: Path, workers: int, batch_size: int, flush_s: float) -> dict:
    out = root / spec.name
    t0 = time.perf_counter()
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            run = run_experiment(spec, out, pool, progress=False, batch_size=batch_size,
                                 flush_s=flush_s)
    else:
        run = run_experiment(spec, out, None, progress=False, batch_size=batch_size,
                             flush_s=flush_s)
    sweep_s = time.perf_counter() - t0
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0, cpu0 = time.perf_counter(), time.process_time()
    write_experiment_report(run)
    report_s, report_cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)  # the figure workers have ended
    workers_cpu_s = (after.ru_utime + after.ru_stime) - (children.ru_utime + children.ru_stime)
    return {"name": spec.name, "trials": run.n_trials, "sweep_s": sweep_s,
            "sim_s": run.simulated_s, "report_s": report_s, "report_cpu_s": report_cpu_s,
            "workers_cpu_s": workers_cpu_s}


def profile(n: int = 200) -> None:
    """Per-trial cost split, serial, in this process (median over ``n`` trials each)."""
    from mdteleop.sim import metrics as SM
    from mdteleop.sim import runner as R

    timings: dict[str, list[float]] = {}

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                timings.setdefault(name, []).append(time.perf_counter() - t0)
        return wrapper

    originals = (R._loop, SM.metrics_from_summary, T.scenario_for, T.flatten_metrics, R.run_trial)
    R._loop = timed("compiled loop", R._loop)
    SM.metrics_from_summary = timed("metrics", SM.metrics_from_summary)
    T.scenario_for = timed("scenario (pydantic) + subject", T.scenario_for)
    T.flatten_metrics = timed("flatten", T.flatten_metrics)
    R.run_trial = timed("run_trial total", R.run_trial)
    try:
        for spec in (ExperimentA(repetitions=3), ExperimentB(subjects=13)):
            timings.clear()
            conditions = spec.conditions()[:n]
            t0 = time.perf_counter()
            sim = 0.0
            for cond in conditions:
                sim += T.run_condition(cond)["duration_s"]
            wall = time.perf_counter() - t0
            print(f"  Experiment {spec.name}: {len(conditions)} trials serial, "
                  f"{wall / len(conditions) * 1e3:.2f} ms/trial, {sim / len(conditions):.2f} s "
                  f"simulated/trial, real-time factor {sim / wall:.0f}x")
            med = {k: statistics.median(v) * 1e3 for k, v in timings.items()}
            setup = med["run_trial total"] - med["compiled loop"] - med["metrics"]
            for name in ("scenario (pydantic) + subject", "compiled loop",
                         "metrics", "flatten"):
                print(f"    {name:32s} {med[name]:7.3f} ms (median)")
            print(f"    {'run_trial set-up (records, RNGs)':32s} {setup:7.3f} ms (median)")
    finally:
        R._loop, SM.metrics_from_summary, T.scenario_for, T.flatten_metrics, R.run_trial = originals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repetitions", type=int, default=20)
    parser.add_argument("--subjects", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=None,
                        help=f"trials per task (default: the CLI's, {BATCH_SIZE} on workers)")
    parser.add_argument("--flush-every", type=float, default=0.5, help="seconds")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()

    print(f"warm-up (load or compile the simulator): {warm_up():.2f} s")
    results = []
    with tempfile.TemporaryDirectory(prefix="mdteleop-bench-") as tmp:
        root = Path(tmp)
        for spec in (ExperimentA(repetitions=args.repetitions),
                     ExperimentB(subjects=args.subjects)):
            r = run_one(spec, root, args.workers, args.batch_size, args.flush_every)
            results.append(r)
            print(f"Experiment {r['name']}: {r['trials']} trials on {args.workers} workers in "
                  f"{r['sweep_s']:.2f} s wall ({r['sim_s']:.0f} s simulated, real-time factor "
                  f"{r['sim_s'] / r['sweep_s']:.0f}x); figures + report {r['report_s']:.2f} s "
                  f"(CPU: this process {r['report_cpu_s']:.2f} s, figure workers "
                  f"{r['workers_cpu_s']:.2f} s)")
    sweep = sum(r["sweep_s"] for r in results)
    sim = sum(r["sim_s"] for r in results)
    report = sum(r["report_s"] for r in results)
    verdict = "met" if sweep <= 4.0 else "MISSED"
    verdict_report = "met" if report <= 2.0 else "MISSED"
    print(f"total: {sum(r['trials'] for r in results)} trials, sweeps {sweep:.2f} s wall "
          f"(target <= 4 s: {verdict}), aggregate real-time factor {sim / sweep:.0f}x; "
          f"figures and reports {report:.2f} s (target <= 2 s: {verdict_report})")
    if args.profile:
        print("per-trial cost (serial, this process):")
        profile()


if __name__ == "__main__":
    main()
