"""Markdown report of an experiment run: figures, tables, statistics, parameters.

:func:`write_report` writes ``out_dir/report.md`` and the figures it embeds into
``out_dir/figures/`` (PNG, with SVG links), all referenced by relative paths so the
directory can be moved or published as is. Quantities are shown in the units people read
(ms, cm, N, s, %); the data stay SI.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import gc
import math
import multiprocessing
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mdteleop.config import METHOD_LABELS, METHOD_TITLES
from mdteleop.experiments import cpu_count
from mdteleop.experiments.compromise import (
    COMPROMISE_MODELS,
    DEFAULT_COST_MODEL,
    best_limits,
    compromise_table,
    cost_curves,
    model_parameters,
)
from mdteleop.experiments.findings import (
    findings,
    has_proxy_inputs,
    method_comparison_a,
    preference_proxy,
)
from mdteleop.experiments.paper import (
    PAPER_COMPROMISE_LIMITS_M,
    PAPER_SOURCE,
    PAPER_TABLE2_PREFERENCE_PCT,
    PAPER_TABLE3,
    for_delay,
)
from mdteleop.experiments.stats import (
    EXPERIMENT_B_TESTS,
    METHOD_ORDER,
    compare_methods,
    experiment_b_statistics,
    mdt_methods,
    pair_rows,
    task_performance,
)

from .figures import (
    B_PANEL_METRICS,
    FIGURE_A,
    FIGURE_B,
    FIGURE_COMPROMISE,
    FORMATS,
    draw_compromise,
    draw_experiment_a,
    draw_experiment_b,
    experiment_b_p_values,
    figure_paths,
    figure_stem,
    format_p,
    summary_a,
)

__all__ = ["DEFAULT_ASSUMPTIONS", "FIGURES_DIR", "REPORT_FILE", "markdown_table", "write_report"]

REPORT_FILE = "report.md"
FIGURES_DIR = "figures"
PARAMS_COLUMNS = ("name", "value", "unit", "source")

DEFAULT_ASSUMPTIONS: tuple[str, ...] = (
    "Operators are simulated (SPEC §5); the paper's subjective ratings (Fig. 6, Fig. 8) and "
    "preferences (Table 2) have no simulated counterpart, so Experiment A is judged by its "
    "objective metrics (asynchrony left, distance error, model jump) and a perceptual cost "
    "model; the Table-2 column 'proxy' is the share of sessions in which a method had the "
    "lower perceptual cost, a proxy defined from objective metrics, not a preference.",
    "Experiment A: every repetition is one simulated subject that runs one session per "
    "delay; the rounds of a session (one per velocity, limit and method: 24 with the paper's "
    "methods) come in a seeded random order.",
    "Experiment B: every simulated subject runs the sessions of all delays twice, the "
    "delays in random order per pass and the methods in random order within a session "
    "(16 rounds with the paper's two); by default true and initial area stiffnesses are drawn per round and "
    "area independently from {1, 5, 25} N/cm (see Settings for the run's choice).",
    "Error rates are totals as in Table 3: stiffness errors and force errors (max. master "
    "force > 4 N while touching an area) over all areas (3 per round; the paper's rates are "
    "multiples of 1/102 = 17 subjects x 2 rounds x 3 areas), time errors (> 15 s) over rounds.",
    "Statistics per delay, two-sided, without correction for multiple comparisons: Student's "
    "two-sample t-test for max. contact force and task time, Wilcoxon rank-sum (normal "
    "approximation with the tie correction; equal to scipy.stats.ranksums without ties) for "
    "error counts and flags, per round.",
    "Compromise: every constant of the perceptual cost model comes from the cited "
    "literature; none is fitted to the paper's 2/3/5 cm.",
)
"""Choices of the experiment machinery; callers add those of the simulation."""

_A_COLUMNS = {  # metric -> (header, scale from SI, decimals)
    "asynchrony_s": ("asynchrony left [ms]", 1e3, 1),
    "shift_at_contact_m": ("shift at contact [cm]", 1e2, 2),
    "model_jump_n": ("model jump [N]", 1.0, 3),
}
_TABLE3_ROWS = (  # label, simulated column(s), paper key(s), unit, decimals
    ("total error rate (stiffness)", ("stiffness_error_pct",), ("stiffness_error_pct",), "%", 1),
    ("total error rate (applied force)", ("force_error_pct",), ("force_error_pct",), "%", 1),
    ("total error rate (time > 15 s)", ("time_error_pct",), None, "%", 1),
    ("mean max. contact force [N]", ("max_contact_force_mean_n", "max_contact_force_sd_n"),
     ("max_contact_force_mean_n", "max_contact_force_sd_n"), "", 2),
    ("mean time consumption [s]", ("task_time_mean_s", "task_time_sd_s"),
     ("task_time_mean_s", "task_time_sd_s"), "", 2),
)
_METRIC_LABELS = {
    "stiffness_errors": "stiffness errors per round",
    "force_errors": "force errors (> 4 N) per round",
    "time_error": "time error (> 15 s)",
    "max_contact_force_n": "max. contact force [N]",
    "task_time_s": "task time [s]",
}


# --------------------------------------------------------------------------- formatting


def _num(value: Any, decimals: int) -> str:
    if value is None:
        return "n/a"
    value = float(value)
    return "n/a" if not math.isfinite(value) else f"{value:.{decimals}f}"


def _mean_sd(mean: Any, sd: Any, decimals: int) -> str:
    text = _num(mean, decimals)
    if text == "n/a" or sd is None or not math.isfinite(float(sd)):
        return text
    return f"{text} ± {_num(sd, decimals)}"


def _cell(value: Any) -> str:
    text = "" if value is None else str(value)
    return text.replace("|", "\\|").replace("\r", " ").replace("\n", " ")


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured markdown table (cells escaped, one line per row)."""
    lines = ["| " + " | ".join(_cell(h) for h in headers) + " |",
             "| " + " | ".join("---" for _ in headers) + " |"]
    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"table row {list(row)!r} has {len(row)} cells, expected "
                             f"{len(headers)}")
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
    return "\n".join(lines)


def _figure(paths: list[Path], out: Path, alt: str) -> str:
    png, svg = (Path(os.path.relpath(p, out)).as_posix() for p in paths)
    return f"![{alt}]({png})\n\n[{alt} (SVG)]({svg})"


def _ms(delay_s: float) -> str:
    return f"{delay_s * 1e3:g}"


FIGURE_WORKERS = 2
"""Processes that draw a report's figures (at most one per usable core)."""


class _Later:
    """An argument of a figure that :meth:`_Figures.draw` computes after handing the
    figure to a worker: ``compute()`` returns a float array of ``shape``, the figure's
    function gets it as ``name`` (the array, or where it is drawn on a worker a function
    without arguments that waits for it)."""

    def __init__(self, name: str, shape: tuple[int, ...], compute) -> None:
        self.name, self.shape, self.compute = name, tuple(shape), compute

    @property
    def nbytes(self) -> int:
        return 8 * math.prod(self.shape)

    def value(self) -> np.ndarray:
        array = np.ascontiguousarray(self.compute(), dtype=np.float64)
        if array.shape != self.shape:
            raise ValueError(f"{self.name} must have shape {self.shape}, got {array.shape}")
        return array


class _Received:
    """The worker's side of a :class:`_Later`: reads the array from the read end ``fd`` of
    a pipe the worker inherited; the report's end closed before all of it came (the
    report failed or stopped) raises here, so the figure's task fails instead of waiting."""

    def __init__(self, fd: int, shape: tuple[int, ...]) -> None:
        self.fd, self.shape = fd, shape

    def __call__(self) -> np.ndarray:
        wanted = 8 * math.prod(self.shape)
        chunks, got = [], 0
        try:
            while got < wanted:
                chunk = os.read(self.fd, wanted - got)
                if not chunk:
                    raise RuntimeError(f"the report stopped before it sent the figure's values "
                                       f"({got} of {wanted} bytes came)")
                chunks.append(chunk)
                got += len(chunk)
        finally:
            os.close(self.fd)
        return np.frombuffer(b"".join(chunks), dtype=np.float64).reshape(self.shape)


def _close_fds(fds: Sequence[int]) -> None:
    """Pool initializer: close the inherited write ends of the figures' pipes, so that the
    report's end is the only one and a worker sees their end when the report closes it."""
    for fd in fds:
        os.close(fd)


_PIPE_BYTES = 65536
"""What a new pipe holds without a reader on Linux (16 pages): a :class:`_Later` up to this
size (less a page) is written at once, whether its figure's task has started or not."""


class _Figures:
    """Draws the report's figures in ``directory`` on forked processes while this one
    builds the tables.

    Drawing and saving the figures (PNG and SVG) is most of a report's time and needs
    nothing the tables compute, so with two or more cores it runs on up to
    :data:`FIGURE_WORKERS` processes forked from this one: their imports and data are
    inherited, nothing is loaded twice. A figure's PNG and its SVG are two tasks, so the
    largest figure is drawn on two cores (each task builds the figure, cheaper than the
    other file's draw; the layout is fixed, so both files show the same one). :meth:`draw` returns the paths the figure will
    have at once; :meth:`wait` returns when every figure is written and raises the first
    error of a figure here, the same exception it would raise in this process, so the
    report is written only after all its figures. Without ``fork`` (Windows, macOS'
    default) or with one core the figures are drawn here, in order.

    The workers are forked at the first figure. A figure drawn first can take an argument
    computed afterwards (:class:`_Later`): its tasks start building the figure while this
    process computes the argument (the Experiment-B figure is built during the import of
    scipy.stats that its p-values need, with a core idle otherwise) and get it through a
    pipe each, created before the fork.
    """

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        workers = min(FIGURE_WORKERS, cpu_count())
        self._workers = workers if workers > 1 and "fork" in multiprocessing.get_all_start_methods() else 0
        self._pool: cf.ProcessPoolExecutor | None = None
        self._pending: list[cf.Future] = []

    def draw(self, function, frame: pd.DataFrame, stem: str, *, later: _Later | None = None,
             **kwargs: Any) -> list[Path]:
        """``function(frame, directory, stem=stem, **kwargs)`` here or on a worker; its paths.
        ``later``: one more argument, computed here after the figure's tasks started when
        they are the first ones (else before)."""
        if not self._workers:
            if later is not None:
                kwargs[later.name] = later.value()
            return function(frame, self.directory, stem=stem, **kwargs)
        deferred = (later is not None and self._pool is None and sys.platform == "linux"
                    and later.nbytes <= _PIPE_BYTES - 4096)
        if later is not None and not deferred:
            kwargs[later.name] = later.value()
        pipes = [os.pipe() for _ in FORMATS] if deferred else []
        submitted = 0
        try:
            if self._pool is None:
                self._pool = cf.ProcessPoolExecutor(
                    self._workers, mp_context=multiprocessing.get_context("fork"),
                    initializer=_close_fds, initargs=([w for _, w in pipes],))
            for i, fmt in enumerate(FORMATS):
                extra = {later.name: _Received(pipes[i][0], later.shape)} if deferred else {}
                # the fork context starts every worker in the first submit: the pipes exist
                self._pending.append(self._pool.submit(function, frame, self.directory, stem=stem,
                                                       formats=(fmt,), **kwargs, **extra))
                submitted += 1
        finally:
            for r, _ in pipes:
                os.close(r)
            if pipes and submitted < len(pipes):  # a submit failed: nothing to send
                for _, w in pipes:
                    os.close(w)
                pipes = []
        if pipes:
            try:
                data = memoryview(later.value().tobytes())
                for _, w in pipes:  # fits into the empty pipe: never waits for the worker
                    sent = 0
                    while sent < len(data):
                        sent += os.write(w, data[sent:])
            finally:  # on an error the tasks read the end of their pipe and fail
                for _, w in pipes:
                    os.close(w)
        return figure_paths(self.directory, stem)

    def wait(self) -> None:
        try:
            for future in self._pending:
                future.result()
        finally:
            self.close()

    def close(self) -> None:
        """Stop the workers (figures not yet started are dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._workers = 0


@contextlib.contextmanager
def _frozen_heap():
    """Keep the objects that exist on entry out of the cyclic garbage collector until exit
    (:func:`gc.freeze`, :func:`gc.unfreeze`).

    A report is written by a process that holds the whole run (trial tables, pandas, the
    simulator): every full collection during the report walked all of it, in this process
    (about 0.08 s, during the import of scipy.stats) and in each forked figure worker,
    which inherits the heap and walked it on its first full collection (0.12-0.15 s
    each, on the Experiment-A figure's critical path), touching its pages too. Frozen, the
    collections see only the objects the report makes; none of the frozen ones becomes
    garbage meanwhile, as they were all alive before. A caller that froze objects itself
    keeps its freeze (nothing is frozen or unfrozen here then).
    """
    if gc.get_freeze_count():
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


_DEFAULT_MODEL_NAME = next(name for name, model in COMPROMISE_MODELS.items()
                           if model == DEFAULT_COST_MODEL)


class _Results:
    """Analyses that more than one section or figure of a report shows, each computed once
    per report and MDT method: of Experiment A the cost curves under the default cost
    model, the compromise they predict and the MMT-vs-MDT comparison; of Experiment B the
    task performance (Table 3), the statistics and the preference proxy (the sections and
    figures show them, the findings judge them).
    """

    def __init__(self, df_a: pd.DataFrame | None, df_b: pd.DataFrame | None) -> None:
        self._df_a, self._df_b = df_a, df_b
        self._done: dict[tuple[str, str], Any] = {}

    def _once(self, name: str, method: str, compute) -> Any:
        key = (name, method)
        if key not in self._done:
            self._done[key] = compute()
        return self._done[key]

    def curves_a(self, method: str) -> pd.DataFrame:
        """:func:`cost_curves` of MMT and ``method`` under the default cost model."""
        return self._once("curves_a", method, lambda: cost_curves(pair_rows(self._df_a, method),
                                                                   DEFAULT_COST_MODEL))

    def compromise_a(self, method: str) -> pd.DataFrame:
        """The predicted compromise (:func:`best_limits`) of :meth:`curves_a`."""
        return self._once("compromise_a", method, lambda: best_limits(self.curves_a(method)))

    def comparison_a(self, method: str) -> pd.DataFrame:
        """:func:`method_comparison_a` of MMT vs ``method``."""
        return self._once("comparison_a", method, lambda: method_comparison_a(
            self._df_a, method=method, compromise=self.compromise_a(method)))

    def compromise_table_a(self, method: str) -> pd.DataFrame:
        """:func:`compromise_table` of MMT and ``method``."""
        return self._once("compromise_table_a", method, lambda: compromise_table(
            pair_rows(self._df_a, method),
            predictions={_DEFAULT_MODEL_NAME: self.compromise_a(method)}))

    def performance_b(self, method: str) -> pd.DataFrame:
        """:func:`task_performance` of MMT and ``method``."""
        return self._once("performance_b", method,
                          lambda: task_performance(pair_rows(self._df_b, method)))

    def statistics_b(self, method: str) -> pd.DataFrame:
        """:func:`experiment_b_statistics` of MMT vs ``method``."""
        return self._once("statistics_b", method, lambda: experiment_b_statistics(
            pair_rows(self._df_b, method), methods=("mmt", method)))

    def proxy_b(self, method: str) -> pd.DataFrame:
        """:func:`preference_proxy` of MMT vs ``method``; empty without its inputs."""
        def compute() -> pd.DataFrame:
            if not has_proxy_inputs(self._df_b):
                return pd.DataFrame()
            return preference_proxy(pair_rows(self._df_b, method), method=method)
        return self._once("proxy_b", method, compute)


# --------------------------------------------------------------------------- sections


def _section_a(df_a: pd.DataFrame, out: Path, figures: _Figures, results: _Results,
               method: str = "mdt") -> list[str]:
    """Experiment A for MMT (limit 0) and one MDT method (rows of the other one left out)."""
    label = METHOD_LABELS[method]
    df_a = pair_rows(df_a, method)
    lines = ["## Experiment A: asynchrony, distance error, model jump"
             + ("" if method == "mdt" else f" ({label}, the extension)"), ""]
    n_reps = df_a["repetition"].nunique() if "repetition" in df_a else "n/a"
    lines += [f"{len(df_a)} trials, {n_reps} repetitions (simulated subjects); MMT and "
              f"{METHOD_TITLES[method]}.", ""]
    summary = summary_a(df_a)
    lines += [_figure(figures.draw(draw_experiment_a, summary, figure_stem(FIGURE_A, method),
                                   method=method), out,
                      f"Experiment A, objective counterpart of Fig. 6 ({label})"), ""]
    rows = []
    for (delay, velocity, limit), group in summary.groupby(
            ["delay_s", "velocity_m_per_s", "limit_m"], sort=True):
        by_metric = group.set_index("metric")
        cells = [_ms(delay), f"{velocity * 1e2:g}", f"{limit * 1e2:g}",
                 "MMT" if limit == 0 else label, int(by_metric["n"].max())]
        for metric, (_, scale, decimals) in _A_COLUMNS.items():
            cells.append(_mean_sd(by_metric.at[metric, "mean"] * scale,
                                  by_metric.at[metric, "sd"] * scale, decimals))
        rows.append(cells)
    lines += _section_methods_a(results, method)
    lines += _section_compromise(out, figures, results, method)
    lines += [f"### Mean ± SD per delay, target velocity and shift limit ({label})", "",
              markdown_table(["Td [ms]", "velocity [cm/s]", "limit [cm]", "method", "n",
                              *(h for h, _, _ in _A_COLUMNS.values())], rows), ""]
    return lines


def _methods_a_rows(table: pd.DataFrame) -> list[list[Any]]:
    rows = []
    for _, r in table.iterrows():
        cells = [_ms(r["delay_s"]), r["variant"], f"{r['limit_m'] * 1e2:g}", int(r["n"])]
        for metric, (_, scale, decimals) in _A_COLUMNS.items():
            cells.append(_mean_sd(r[f"{metric}_mean"] * scale, r[f"{metric}_sd"] * scale,
                                  decimals))
        rows.append(cells)
    return rows


def _section_methods_a(results: _Results, method: str = "mdt") -> list[str]:
    label = METHOD_LABELS[method]
    table = results.comparison_a(method)
    return [f"### MMT vs {label} per delay (all velocities pooled)", "",
            f"MMT is the shift limit 0; {label} at the paper's compromise limit for the delay and "
            "at the limit the perceptual cost model predicts (below).", "",
            markdown_table(["Td [ms]", "variant", "limit [cm]", "n",
                            *(h for h, _, _ in _A_COLUMNS.values())], _methods_a_rows(table)), ""]


def _compromise_cells(table: pd.DataFrame, delay: float, names: Sequence[str]) -> list[str]:
    hit = table[np.isclose(table["delay_s"], delay)]
    if hit.empty:
        return ["n/a" for _ in names]
    r = hit.iloc[0]
    return [("≥ " if r[f"at_largest_limit[{n}]"] else "") + _num(r[f"predicted_limit_m[{n}]"] * 1e2, 0)
            for n in names]


def _section_compromise(out: Path, figures: _Figures, results: _Results,
                        method: str = "mdt") -> list[str]:
    label = METHOD_LABELS[method]
    lines = [f"### Compromise: predicted best shift limit vs. the paper ({label})", "",
             "Per trial, cost = w_async · max(0, |asynchrony| − θ)/θ + w_dist · |shift at "
             "contact|/JND_dist + w_jump · |model jump|/(W_F · max(peak master force, F_min)), "
             "θ the detection threshold of a haptic lead (asynchrony > 0) or lag (< 0). "
             "The cost is averaged per (delay, velocity, limit), then over velocities; the "
             "limit with the smallest mean cost is the prediction.", ""]
    table = results.compromise_table_a(method)
    names = list(COMPROMISE_MODELS)
    rows = [[_ms(r["delay_s"]), _num(r["paper_limit_m"] * 1e2, 0),
             *_compromise_cells(table, r["delay_s"], names)] for _, r in table.iterrows()]
    lines += [markdown_table(["Td [ms]", "paper [cm]",
                              *(f"predicted, {n} [cm]" for n in names)], rows), ""]
    if table[[f"at_largest_limit[{n}]" for n in names]].to_numpy().any():
        lines += [_AT_LARGEST, ""]
    curves = results.curves_a(method)
    lines += _cost_curves_lines(curves)
    params = model_parameters(DEFAULT_COST_MODEL)
    lines += ["Cost-model constants (default model; the variant changes only the lead "
              "threshold to 0.015 s):", "",
              markdown_table(["name", "value", "unit", "source"],
                             [[r["name"], f"{r['value']:g}", r["unit"], r["source"]]
                              for _, r in params.iterrows()]), ""]
    lines += [_figure(figures.draw(draw_compromise, curves, figure_stem(FIGURE_COMPROMISE, method),
                                   best=results.compromise_a(method), method=method),
                      out, f"Experiment A, perceptual cost vs shift limit ({label})"), ""]
    return lines


_AT_LARGEST = ("≥: the best limit is the largest one run; the cost may still fall beyond it, so "
               "the prediction is a lower bound (run larger limits with `--limits`).")


def _cost_curves_lines(curves: pd.DataFrame) -> list[str]:
    """The table of :func:`cost_curves` (default cost model)."""
    return ["Mean cost and its terms (default model; threshold units, velocities weighted "
            "equally):", "",
            markdown_table(["Td [ms]", "limit [cm]", "cost", "asynchrony", "distance",
                            "model jump"],
                           [[_ms(r["delay_s"]), f"{r['limit_m'] * 1e2:g}", _num(r["cost"], 2),
                             _num(r["cost_async"], 2), _num(r["cost_dist"], 2),
                             _num(r["cost_jump"], 2)] for _, r in curves.iterrows()]), ""]


def _table3_cell(sim: pd.Series | None, paper: Mapping[str, float] | None, spec) -> str:
    _, sim_cols, paper_keys, unit, decimals = spec
    if sim is None:
        sim_text = "n/a"
    elif len(sim_cols) == 1:
        sim_text = _num(sim[sim_cols[0]], decimals) + (f" {unit}" if unit else "")
    else:
        sim_text = _mean_sd(sim[sim_cols[0]], sim[sim_cols[1]], decimals)
    if paper is None or paper_keys is None:
        return f"{sim_text} (–)"
    if len(paper_keys) == 1:
        paper_text = f"{paper[paper_keys[0]]:g}" + (f" {unit}" if unit else "")
    else:
        paper_text = f"{paper[paper_keys[0]]:.1f} ± {paper[paper_keys[1]]:.1f}"
    return f"{sim_text} ({paper_text})"


def _table3_lines(table: pd.DataFrame, methods: Sequence[str], title: str) -> list[str]:
    """Table 3 per delay for ``methods`` from their :func:`task_performance`; the paper's
    MMT and MDT in parentheses (none for the extension, which the paper did not run)."""
    delays = sorted(table["delay_s"].unique())
    headers = ["factor"] + [f"{_ms(d)} ms {METHOD_LABELS[m]}" for d in delays for m in methods]
    # one row per (delay, method), found by key instead of a pandas mask per cell
    by_key: dict[tuple[float, str], pd.Series] = {}
    for _, r in table.iterrows():
        by_key.setdefault((r["delay_s"], r["method"]), r)
    rows = []
    for spec in _TABLE3_ROWS:
        cells = [spec[0]]
        for delay in delays:
            paper_delay = for_delay(PAPER_TABLE3, delay) or {}
            for method in methods:
                cells.append(_table3_cell(by_key.get((delay, method)), paper_delay.get(method),
                                          spec))
        rows.append(cells)
    return [title, "", markdown_table(headers, rows), "",
            f"Paper values: {PAPER_SOURCE}. Rounds per delay and method: "
            + ", ".join(f"{_ms(r['delay_s'])} ms {METHOD_LABELS[r['method']]} {r['n_rounds']}"
                        for _, r in table.iterrows()) + ".", ""]


def _statistics_lines(statistics: pd.DataFrame, methods: tuple[str, str], title: str) -> list[str]:
    a, b = methods
    la, lb = METHOD_LABELS[a], METHOD_LABELS[b]
    stat_rows = []
    for _, r in statistics.iterrows():
        stat_rows.append([
            _ms(r["delay_s"]), _METRIC_LABELS.get(r["metric"], r["metric"]), r["test"],
            f"{r[f'n_{a}']} / {r[f'n_{b}']}",
            _mean_sd(r[f"mean_{a}"], r[f"sd_{a}"], 3), _mean_sd(r[f"mean_{b}"], r[f"sd_{b}"], 3),
            _num(r["statistic"], 3), _num(r["df"], 1), format_p(r["p_value"]),
            f"{_num(r['effect_size'], 3)} ({r['effect_size_name']})",
        ])
    return [title, "", f"Positive statistics and effect sizes mean larger values under {la}.", "",
            markdown_table(["Td [ms]", "metric", "test", f"n {la} / {lb}", f"{la} mean ± SD",
                            f"{lb} mean ± SD", "statistic", "df", "p", "effect size"],
                           stat_rows), ""]


def _proxy_lines(results: _Results, method: str, title: str) -> list[str]:
    label = METHOD_LABELS[method]
    proxy = results.proxy_b(method)
    if len(proxy):
        proxy = proxy.set_index("delay_s")
    else:  # e.g. a table without the contact metrics: the paper's numbers only
        proxy = pd.DataFrame(columns=["mmt_pct", "mdt_pct", "n_sessions", "p_value"])
    delays_pref = sorted(set(PAPER_TABLE2_PREFERENCE_PCT) | set(proxy.index))
    pref_rows = []
    for d in delays_pref:
        paper = for_delay(PAPER_TABLE2_PREFERENCE_PCT, d)
        hit = proxy[[abs(x - d) < 1e-12 for x in proxy.index]]
        cells = [_ms(d), f"{paper['mmt']:g} %" if paper else "–",
                 f"{paper['mdt']:g} %" if paper else "–"]
        if len(hit):
            r = hit.iloc[0]
            cells += [f"{_num(r['mmt_pct'], 0)} %", f"{_num(r['mdt_pct'], 0)} %",
                      int(r["n_sessions"]), format_p(r["p_value"])]
        else:
            cells += ["–", "–", 0, "p = n/a"]
        pref_rows.append(cells)
    return [title, "",
            "Simulated operators state no preference. The proxy calls the round of a "
            f"session (one subject, one delay, one pass: an MMT and an {label} round) with the "
            "lower perceptual cost (the Experiment-A cost model: asynchrony beyond its "
            "detection threshold + distance error + model jump, in threshold units) the "
            "preferred one; ties count half. p: exact binomial test against 50 %.", "",
            markdown_table(["Td [ms]", "paper MMT", "paper MDT", "proxy MMT", f"proxy {label}",
                            "sessions", "p (proxy)"], pref_rows), ""]


def _section_b(df_b: pd.DataFrame, out: Path, figures: _Figures, results: _Results,
               method: str = "mdt") -> list[str]:
    """Experiment B for MMT and one MDT method (rows of the other one left out)."""
    label = METHOD_LABELS[method]
    methods = ("mmt", method)
    df_b = pair_rows(df_b, method)
    lines = [f"## Experiment B: liver task, MMT vs {label}"
             + ("" if method == "mdt" else " (the extension)"), ""]
    n_subjects = df_b["subject"].nunique() if "subject" in df_b else "n/a"
    lines += [f"{len(df_b)} rounds, {n_subjects} simulated subjects.", ""]
    performance = results.performance_b(method)
    # the figure first: its workers build it while the statistics (and the import of
    # scipy.stats) are computed here
    p_values = _Later("p_values", (len(B_PANEL_METRICS), len(performance["delay_s"].unique())),
                      lambda: experiment_b_p_values(performance, results.statistics_b(method)))
    lines += [_figure(figures.draw(draw_experiment_b, performance, figure_stem(FIGURE_B, method),
                                   later=p_values, method=method),
                      out, f"Experiment B, counterpart of Table 3 ({label})"), ""]
    statistics = results.statistics_b(method)
    lines += _table3_lines(performance, methods, "### Task performance: simulation (paper's Table 3 in "
                                          "parentheses)" + ("" if method == "mdt" else f", {label}"))
    lines += _statistics_lines(statistics, methods, f"### Statistics per delay (MMT vs {label})")
    lines += _section_both_tests(df_b, statistics, method)
    lines += _proxy_lines(results, method, f"### Preference: paper's Table 2 and a simulated PROXY ({label})")
    return lines


def _section_both_tests(df_b: pd.DataFrame, statistics: pd.DataFrame,
                        method: str = "mdt") -> list[str]:
    """p-values of both of the paper's tests for every Table-3 metric (robustness);
    ``statistics``: the report's :func:`experiment_b_statistics` of the pair, which has
    the paper's test of each metric already, so only the other test is run here."""
    metrics = [m for m in _METRIC_LABELS if m in df_b.columns]
    if not metrics:
        return []
    methods = ("mmt", method)
    rows_b = df_b[df_b["method"].isin(methods)]
    other = {m: "ranksums" if EXPERIMENT_B_TESTS[m] == "ttest" else "ttest" for m in metrics}
    extra = compare_methods(rows_b, other, methods=methods)
    # p-value by (metric, test, delay), the first row of each, instead of a pandas mask per cell
    found: dict[tuple[str, str, float], float] = {}
    for frame in (statistics, extra):
        for key, p in zip(zip(frame["metric"], frame["test"], frame["delay_s"]), frame["p_value"]):
            found.setdefault(key, float(p))
    rows = []
    for delay in sorted(rows_b["delay_s"].unique()):
        cells = [_ms(delay)]
        for metric in metrics:
            p_t, p_w = (found.get((metric, test, delay), math.nan) for test in ("ttest", "ranksums"))
            cells.append(f"{format_p(p_t)} / {format_p(p_w)}")
        rows.append(cells)
    return ["### Both tests for every metric", "",
            "Two-sample t-test (scipy.stats.ttest_ind) / Wilcoxon rank-sum "
            f"(tie-corrected normal approximation), MMT vs {METHOD_LABELS[method]} per delay; the "
            "table above uses the paper's choice per metric.", "",
            markdown_table(["Td [ms]", *(_METRIC_LABELS[m] for m in metrics)], rows), ""]


def _findings_table(df_a: pd.DataFrame | None, df_b: pd.DataFrame | None, results: _Results,
                    method: str) -> str:
    items = findings(df_a, df_b, method=method,
                     comparison_a=None if df_a is None else results.comparison_a(method),
                     statistics_b=None if df_b is None else results.statistics_b(method),
                     proxy_b=None if df_b is None else results.proxy_b(method),
                     compromise_a=None if df_a is None else results.compromise_a(method),
                     performance_b=None if df_b is None else results.performance_b(method))
    return markdown_table(["claim", "paper", "simulation", "verdict"],
                          [[item["claim"], item["paper"], item["simulation"], item["verdict"]]
                           for item in items])


_VERDICT_RULES = ("Verdicts follow rules fixed in `mdteleop.experiments.findings` before any "
                  "result was seen: 'agrees' = the paper's direction and size (and p < 0.05 "
                  "where the claim is about significance), 'partly' = the direction only, "
                  "'disagrees' = the opposite direction. Nothing in the operator model was "
                  "tuned to these numbers.")


def _section_findings(df_a: pd.DataFrame | None, df_b: pd.DataFrame | None, results: _Results,
                      method: str = "mdt") -> list[str]:
    intro = (f"The paper-protocol numbers: MMT and {METHOD_TITLES[method]}. "
             if method == "mdt" else
             f"No run of the paper's MDT here: {METHOD_TITLES[method]} stands in for it. ")
    return ["## What the simulation shows against the paper's claims", "",
            intro + _VERDICT_RULES, "", _findings_table(df_a, df_b, results, method), ""]


def _section_extension(df_a: pd.DataFrame | None, df_b: pd.DataFrame | None, out: Path,
                       figures: _Figures, results: _Results) -> list[str]:
    """What mdteleop's extension MDT-DT changes against the paper's MDT, same statistics."""
    ext, paper = "mdt-dt", "mdt"
    le, lp = METHOD_LABELS[ext], METHOD_LABELS[paper]
    lines = [f"## Extension: {le} beside the paper's {lp}", "",
             f"{le} is mdteleop's extension, not the paper's method: it shifts the plane by the "
             "master's motion over T̂d + Δt + a 5 ms margin instead of over T̂d, so that the "
             "measured stiffness is at the OP when its contact begins. It ran in the same "
             "sessions, with the same simulated subjects, and is analysed with the same "
             f"statistics; the sections above use only MMT and the paper's {lp}.", ""]
    if df_a is not None:
        comparison = pd.concat([results.comparison_a(paper), results.comparison_a(ext)])
        comparison = comparison[~((comparison["variant"] == "MMT")
                                  & comparison.duplicated(["delay_s", "variant"]))]
        comparison = comparison.sort_values("delay_s", kind="mergesort")
        lines += [f"### Experiment A: what {le} changes (all velocities pooled)", "",
                  markdown_table(["Td [ms]", "variant", "limit [cm]", "n",
                                  *(h for h, _, _ in _A_COLUMNS.values())],
                                 _methods_a_rows(comparison)), ""]
        names = list(COMPROMISE_MODELS)
        tables = {m: results.compromise_table_a(m) for m in (paper, ext)}
        delays = sorted(set(tables[paper]["delay_s"]) | set(tables[ext]["delay_s"]))
        rows = []
        for delay in delays:
            known = for_delay(PAPER_COMPROMISE_LIMITS_M, delay)
            rows.append([_ms(delay), "n/a" if known is None else _num(known * 1e2, 0),
                         *_compromise_cells(tables[paper], delay, names),
                         *_compromise_cells(tables[ext], delay, names)])
        lines += [f"### Experiment A: compromise limits, {lp} and {le}", "",
                  markdown_table(["Td [ms]", "paper [cm]",
                                  *(f"{lp} predicted, {n} [cm]" for n in names),
                                  *(f"{le} predicted, {n} [cm]" for n in names)], rows), ""]
        if any(t[[f"at_largest_limit[{n}]" for n in names]].to_numpy().any() for t in tables.values()):
            lines += [_AT_LARGEST, ""]
        ext_curves = _cost_curves_lines(results.curves_a(ext))
        lines += [f"{le}: " + ext_curves[0], *ext_curves[1:]]
        lines += [_figure(figures.draw(draw_experiment_a, summary_a(pair_rows(df_a, ext)),
                                       figure_stem(FIGURE_A, ext), method=ext), out,
                          f"Experiment A, objective counterpart of Fig. 6 ({le})"), "",
                  _figure(figures.draw(draw_compromise, results.curves_a(ext),
                                       figure_stem(FIGURE_COMPROMISE, ext),
                                       best=results.compromise_a(ext), method=ext),
                          out, f"Experiment A, perceptual cost vs shift limit ({le})"), ""]
    if df_b is not None:
        lines += _table3_lines(task_performance(df_b[df_b["method"].isin(METHOD_ORDER)]),
                               METHOD_ORDER,
                               f"### Experiment B: Table 3 with {le} (paper's values in parentheses)")
        lines += _statistics_lines(results.statistics_b(ext), ("mmt", ext),
                                   f"### Experiment B statistics: MMT vs {le} (the paper's comparison)")
        lines += _statistics_lines(experiment_b_statistics(df_b, methods=(paper, ext)), (paper, ext),
                                   f"### Experiment B statistics: {lp} vs {le} (what the extension changes)")
        lines += [_figure(figures.draw(draw_experiment_b, results.performance_b(ext),
                                       figure_stem(FIGURE_B, ext),
                                       p_values=experiment_b_p_values(results.performance_b(ext),
                                                                      results.statistics_b(ext)),
                                       method=ext),
                          out, f"Experiment B, counterpart of Table 3 ({le})"), ""]
        lines += _proxy_lines(results, ext, f"### Experiment B: preference PROXY, MMT vs {le}")
    lines += [f"### The paper's claims with {le} in place of {lp}", "",
              f"The same claims and verdict rules as above, with the extension's trials in place of "
              f"the paper's {lp}.", "", _findings_table(df_a, df_b, results, ext), ""]
    return lines


def _params_rows(params_table: Any) -> list[list[str]]:
    if isinstance(params_table, pd.DataFrame):
        records = params_table.to_dict("records")
    elif isinstance(params_table, Sequence) and not isinstance(params_table, (str, bytes)):
        records = list(params_table)
    else:
        raise ValueError(
            "params_table must be a DataFrame or a list of dicts, "
            f"got {type(params_table).__name__}"
        )
    rows = []
    for i, record in enumerate(records):
        if not isinstance(record, Mapping):
            raise ValueError(f"params_table row {i} must be a dict, got {record!r}")
        missing = [c for c in PARAMS_COLUMNS if c not in record]
        if missing:
            raise ValueError(f"params_table row {i} lacks {missing}: {dict(record)!r}")
        rows.append([record[c] for c in PARAMS_COLUMNS])
    return rows


def write_report(
    out_dir: str | os.PathLike,
    df_a: pd.DataFrame | None = None,
    df_b: pd.DataFrame | None = None,
    params_table: pd.DataFrame | Sequence[Mapping[str, Any]] | None = None,
    assumptions: Sequence[str] | None = None,
    *,
    settings: Mapping[str, Any] | None = None,
    subjects_table: pd.DataFrame | None = None,
    with_findings: bool = True,
) -> Path:
    """Write ``out_dir/report.md`` (and ``out_dir/figures/``) and return its path.

    ``df_a``/``df_b``: trial tables of Experiments A/B (as from
    :func:`~mdteleop.experiments.sweep.run_sweep`); at least one is required.
    ``params_table``: operator-model parameters, a DataFrame or list of dicts with
    ``name``, ``value``, ``unit``, ``source``. ``assumptions``: extra assumption lines,
    listed after :data:`DEFAULT_ASSUMPTIONS`. ``settings``: the run's settings (name ->
    text), printed first. ``subjects_table``: the drawn traits of the simulated subjects
    (columns ``name``, ``n``, ``mean``, ``sd``, ``min``, ``max``, as from
    :func:`mdteleop.experiments.subjects.subjects_summary`). ``with_findings``: add the
    section setting the results against the paper's claims
    (:func:`mdteleop.experiments.findings.findings`).
    """
    if df_a is None and df_b is None:
        raise ValueError("write_report needs df_a or df_b")
    for name, frame in (("df_a", df_a), ("df_b", df_b)):
        if frame is not None and (not isinstance(frame, pd.DataFrame) or frame.empty):
            raise ValueError(f"{name} must be a non-empty DataFrame, got {frame!r:.80}")
    if assumptions is not None and (isinstance(assumptions, str)
                                    or not all(isinstance(a, str) for a in assumptions)):
        raise ValueError(f"assumptions must be a list of str, got {assumptions!r:.80}")
    params_rows = None if params_table is None else _params_rows(params_table)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if settings is not None and not isinstance(settings, Mapping):
        raise ValueError(f"settings must be a dict, got {type(settings).__name__}")
    lines = ["# mdteleop experiment report", "",
             "Objective, simulated counterparts of the MDT paper's Experiments A and B "
             "(paper §4). Data in `trials.parquet` are SI; tables show ms, cm, N, s.", ""]
    if settings:
        lines += ["## Settings", "",
                  markdown_table(["setting", "value"], [[k, v] for k, v in settings.items()]),
                  ""]
    present = [m for f in (df_a, df_b) if f is not None for m in mdt_methods(f)]
    main = "mdt" if "mdt" in present or not present else present[0]
    with _frozen_heap():
        figures = _Figures(out / FIGURES_DIR)
        results = _Results(df_a, df_b)
        try:
            if df_a is not None:
                lines += _section_a(df_a, out, figures, results, main)
            if df_b is not None:
                lines += _section_b(df_b, out, figures, results, main)
            if with_findings:
                lines += _section_findings(df_a, df_b, results, main)
            if main == "mdt" and "mdt-dt" in present:
                lines += _section_extension(df_a, df_b, out, figures, results)
            figures.wait()
        finally:  # an error here: the figures still drawing are finished, the queued dropped
            figures.close()
    lines += ["## Operator-model parameters", ""]
    if params_rows is None:
        lines += ["No parameter table was given.", ""]
    else:
        lines += [markdown_table(list(PARAMS_COLUMNS), params_rows), ""]
    if subjects_table is not None:
        lines += ["### Drawn traits of the simulated subjects of this run", "",
                  markdown_table(["trait", "n", "mean", "SD", "min", "max"],
                                 [[r["name"], int(r["n"]), f"{r['mean']:.4g}",
                                   f"{r['sd']:.4g}" if math.isfinite(r["sd"]) else "n/a",
                                   f"{r['min']:.4g}", f"{r['max']:.4g}"]
                                  for _, r in subjects_table.iterrows()]), ""]
    lines += ["## Assumptions", ""]
    lines += [f"- {a}" for a in (*DEFAULT_ASSUMPTIONS, *(assumptions or ()))] + [""]
    path = out / REPORT_FILE
    tmp = out / f".{REPORT_FILE}.{os.getpid()}.tmp"
    try:  # atomically: a reader (or an interrupt) never sees a half-written report
        tmp.write_text("\n".join(lines), encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
