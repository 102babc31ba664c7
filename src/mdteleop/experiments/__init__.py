"""Experiments of the paper (§4) run with simulated operators.

Modules: :mod:`~mdteleop.experiments.protocols` (condition generators for Experiments A
and B), :mod:`~mdteleop.experiments.sweep` (parallel, resumable sweep runner),
:mod:`~mdteleop.experiments.trial` (trial functions: condition -> scenario -> flat
metrics), :mod:`~mdteleop.experiments.subjects` (simulated subjects' parameter
distributions and sources), :mod:`~mdteleop.experiments.run` (settings and end-to-end
runs, used by ``mdteleop experiment a|b``), :mod:`~mdteleop.experiments.stats` (MMT vs MDT
statistics, Table-3 rates), :mod:`~mdteleop.experiments.compromise` (perceptual-cost
prediction of the shift-limit compromise), :mod:`~mdteleop.experiments.findings` (the
paper's claims against the simulated results, the Table-2 proxy) and
:mod:`~mdteleop.experiments.paper` (the paper's published numbers).
"""

BATCH_SIZE = 16
"""Trials per executor task of ``mdteleop experiment a|b`` and
:func:`~mdteleop.experiments.run.run_experiment`: a trial takes 1-3 ms and each task costs
the parent process ~0.5 ms (pickling, futures, bookkeeping) on the cores the workers need,
so 16 trials per task keep that below 5 %; the last tasks of a sweep leave a worker idle
for at most ~50 ms. Results do not depend on it."""


def cpu_count() -> int:
    """CPUs this process may run on (its affinity mask where the platform has one): the bound
    of ``--workers`` and of the processes that draw a report's figures."""
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)
