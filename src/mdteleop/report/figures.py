"""Figures of the experiments, drawn with matplotlib's Agg canvas and saved as PNG and SVG.

* :func:`figure_experiment_a`: objective counterpart of the paper's Fig. 6: one row per
  delay; columns asynchrony left [ms], distance error (shift at contact) [cm] and model
  jump [N] vs. shift limit [cm]; one line per target velocity, mean ± SD error bars.
* :func:`figure_compromise`: perceptual cost vs. shift limit per delay with the predicted
  and the paper's compromise marked.
* :func:`figure_experiment_b`: counterpart of the paper's Table 3: grouped bars per delay
  for MMT vs MDT: stiffness and force error rates [%], mean max. contact force ± SD [N],
  mean task time ± SD [s], each pair annotated with its p-value.

Each ``figure_*`` function computes what its figure shows from the trials and passes it to
its ``draw_*`` function, which a caller that has computed the same (the report) calls
directly, so nothing is computed twice.

The figures use :class:`matplotlib.figure.Figure` with an explicit Agg canvas, so no
global backend is changed. SVGs keep text as text and carry no date, so reruns of the
same data give equal files.
Each function returns the paths it wrote (PNG first, then SVG); ``formats`` (default
both) lets one process write the PNG while another writes the SVG of the same figure.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image, PngImagePlugin

from mdteleop.config import METHOD_LABELS, METHOD_TITLES
from mdteleop.experiments.compromise import (
    DEFAULT_COST_MODEL,
    PerceptualCostModel,
    best_limits,
    cost_curves,
)
from mdteleop.experiments.stats import (
    EXPERIMENT_A_METRICS,
    experiment_b_statistics,
    group_summary,
    pair_rows,
    task_performance,
)

__all__ = [
    "B_PANEL_METRICS",
    "FIGURE_A",
    "FIGURE_B",
    "FIGURE_COMPROMISE",
    "FIGURE_STEMS",
    "FORMATS",
    "draw_compromise",
    "draw_experiment_a",
    "draw_experiment_b",
    "experiment_b_p_values",
    "figure_compromise",
    "figure_experiment_a",
    "figure_experiment_b",
    "figure_paths",
    "figure_stem",
    "format_p",
    "summary_a",
]

FIGURE_A = "experiment_a"
FIGURE_B = "experiment_b"
FIGURE_COMPROMISE = "compromise"

_A_PANELS = {  # metric -> (column title, y label, scale from SI)
    "asynchrony_s": ("asynchrony left", "visual − haptic contact [ms]", 1e3),
    "shift_at_contact_m": ("distance error", "shift at contact [cm]", 1e2),
    "model_jump_n": ("model jump", "force jump [N]", 1.0),
}
_METHOD_STYLE = {"mmt": ("MMT", "#d62728"), "mdt": ("MDT", "#1f77b4"), "mdt-dt": ("MDT-DT", "#2ca02c")}


def figure_stem(stem: str, method: str = "mdt") -> str:
    """The file stem of a figure for an MDT method: ``stem`` for the paper's MDT,
    ``stem_mdt_dt`` for the extension."""
    return stem if method == "mdt" else f"{stem}_{method.replace('-', '_')}"


FIGURE_STEMS: tuple[str, ...] = tuple(
    figure_stem(stem, m) for stem in ("experiment_a", "compromise", "experiment_b") for m in ("mdt", "mdt-dt"))
"""Every figure file stem the report writes (PNG and SVG each)."""


def format_p(p: float) -> str:
    """``p = 0.012``, ``p < 0.001`` or ``p = n/a`` (NaN)."""
    if p is None or not math.isfinite(p):
        return "p = n/a"
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


FORMATS: tuple[str, ...] = ("png", "svg")
"""The files every figure is saved as, in this order."""


def figure_paths(out_dir, stem: str, formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """The files a figure function writes for ``stem`` in ``out_dir`` (PNG, then SVG)."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise ValueError(f"formats must be some of {FORMATS}, got {formats!r}")
    out = Path(out_dir)
    return [out / f"{stem}.{f}" for f in FORMATS if f in formats]


class _Canvas(FigureCanvasAgg):
    """Matplotlib's Agg canvas, but the PNG of an opaque figure (every one here: white
    background) is written as RGB instead of RGBA: the same pixels with a quarter fewer
    bytes to filter and compress (the Experiment-A figure's PNG: about 80 -> 58 ms). The
    PNG carries the same metadata and resolution as matplotlib's."""

    def print_png(self, filename_or_obj, *, metadata=None, pil_kwargs=None, **_applied):
        # savefig hands a canvas outside matplotlib its facecolor, edgecolor, orientation
        # and bbox_inches_restore too; it has applied them to the figure already, and
        # matplotlib's print_png leaves them out the same way
        FigureCanvasAgg.draw(self)
        rgba = np.asarray(self.buffer_rgba())
        if not (rgba[..., 3] == 255).all():  # something transparent: matplotlib's RGBA PNG
            matplotlib.image.imsave(filename_or_obj, self.buffer_rgba(), format="png",
                                    origin="upper", dpi=self.figure.dpi, metadata=metadata,
                                    pil_kwargs=pil_kwargs)
            return
        info = PngImagePlugin.PngInfo()
        texts = {"Software": f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/",
                 **(metadata or {})}
        for key, value in texts.items():
            if value is not None:
                info.add_text(key, value)
        Image.fromarray(np.ascontiguousarray(rgba[..., :3])).save(
            filename_or_obj, format="png", dpi=(self.figure.dpi, self.figure.dpi), pnginfo=info,
            **(pil_kwargs or {}))


def _save(fig: Figure, out_dir, stem: str, formats: tuple[str, ...] = FORMATS) -> list[Path]:
    paths = figure_paths(out_dir, stem, formats)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    _Canvas(fig)
    for path in paths:
        if path.suffix == ".png":
            # zlib level 1: the same pixels, 5x faster to encode than the default 6 (the
            # Experiment-A figure's PNG spent ~0.17 s in zlib; the files are 12-15 % larger)
            fig.savefig(path, dpi=150, pil_kwargs={"compress_level": 1})
            # a figure with a layout engine (the study's): an SVG saved next keeps the
            # layout this draw computed, solved once
            fig.set_layout_engine("none")
        else:
            with rc_context({"svg.fonttype": "none", "svg.hashsalt": stem}):
                fig.savefig(path, metadata={"Date": None})
    return paths


def _fixed_layout(fig: Figure, *, left: float, right: float, bottom: float, top: float,
                  wgap: float = 0.0, hgap: float = 0.0, suptitle: str | None = None) -> None:
    """Place ``fig``'s grid of axes by margins and gaps in inches, and ``suptitle`` (if
    any) 0.08 inches below the top edge.

    Fixed instead of matplotlib's constrained layout, which measures every label before
    the draw and costs as much as the draw of the Experiment-A figure; the margins hold
    tick labels of up to five characters (the tests check that no text overlaps another
    or leaves the figure).
    """
    width, height = fig.get_size_inches()
    rows, cols = fig.axes[0].get_subplotspec().get_gridspec().get_geometry()
    axes_w = (width - left - right - (cols - 1) * wgap) / cols
    axes_h = (height - bottom - top - (rows - 1) * hgap) / rows
    fig.subplots_adjust(left=left / width, right=1.0 - right / width, bottom=bottom / height,
                        top=1.0 - top / height, wspace=wgap / axes_w, hspace=hgap / axes_h)
    if suptitle is not None:
        fig.suptitle(suptitle, y=1.0 - 0.08 / height)


_TITLE_Y = 1.0
"""Axes titles at the top edge of their axes (plus matplotlib's pad), where matplotlib puts
them when no tick label is above the axes, as in every figure here: given explicitly, the
draw does not measure every axis' ticks to check (a third of the Experiment-A figure's
draw)."""


def _delay_label(delay_s: float) -> str:
    return f"Td = {delay_s * 1e3:g} ms"


def summary_a(df_a: pd.DataFrame) -> pd.DataFrame:
    """Mean, SD and n of the Experiment-A metrics per delay, target velocity and shift limit
    (:func:`~mdteleop.experiments.stats.group_summary`): what the Fig.-6 counterpart and the
    report's table of Experiment A show."""
    return group_summary(df_a, EXPERIMENT_A_METRICS, by=("delay_s", "velocity_m_per_s", "limit_m"))


def figure_experiment_a(df_a: pd.DataFrame, out_dir, stem: str = FIGURE_A,
                        method: str = "mdt", formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """Fig.-6 counterpart from Experiment-A trials (columns of SPEC §6) of MMT and one MDT
    method (``method``; the other one's rows are left out); returns the paths."""
    if "method" in df_a.columns:
        df_a = pair_rows(df_a, method)
    return draw_experiment_a(summary_a(df_a), out_dir, stem=stem, method=method, formats=formats)


def draw_experiment_a(summary: pd.DataFrame, out_dir, stem: str = FIGURE_A,
                      method: str = "mdt", formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """:func:`figure_experiment_a` from the :func:`summary_a` of the trials."""
    delays = sorted(summary["delay_s"].unique())
    velocities = sorted(summary["velocity_m_per_s"].unique())
    limits = sorted(summary["limit_m"].unique())
    spacing = min(np.diff(limits)) if len(limits) > 1 else 0.01
    # one line per (delay, velocity, metric), its points by limit: split once (a boolean
    # mask over the summary per line cost a tenth of the figure's construction)
    lines = {key: part.sort_values("limit_m", kind="mergesort") for key, part in
             summary.groupby(["delay_s", "velocity_m_per_s", "metric"], sort=False)}
    fig = Figure(figsize=(12, 3.0 * len(delays) + 0.8))
    axes = fig.subplots(len(delays), len(_A_PANELS), squeeze=False, sharex=True)
    for row, delay in enumerate(delays):
        for col, (metric, (title, ylabel, scale)) in enumerate(_A_PANELS.items()):
            ax = axes[row][col]
            for i, velocity in enumerate(velocities):
                part = lines.get((delay, velocity, metric), summary.iloc[:0])
                dodge = (i - (len(velocities) - 1) / 2) * 0.08 * spacing
                # numpy arrays, not Series: matplotlib's unit handling of a Series is a
                # third of an errorbar call
                ax.errorbar(((part["limit_m"] + dodge) * 1e2).to_numpy(),
                            (part["mean"] * scale).to_numpy(),
                            yerr=(part["sd"].fillna(0.0) * scale).to_numpy(), marker="o", ms=4,
                            capsize=3, label=f"{velocity * 1e2:g} cm/s")
            ax.axhline(0.0, color="0.6", lw=0.8, zorder=0)
            ax.set_ylabel(ylabel)
            ax.set_title(f"{title}, {_delay_label(delay)}", y=_TITLE_Y)
            ax.grid(alpha=0.3)
            if row == len(delays) - 1:
                ax.set_xlabel("shift limit [cm] (0 = MMT)")
    # the axes share x, so one call sets the ticks of all (each call updates every sibling)
    axes[0][0].set_xticks([x * 1e2 for x in limits])
    axes[0][0].legend(title="target velocity", fontsize="small")
    _fixed_layout(fig, left=0.8, right=0.12, bottom=0.55, top=0.65, wgap=0.85, hgap=0.4,
                  suptitle="Experiment A: objective counterparts of Fig. 6 (mean ± SD), "
                           f"MMT (limit 0) and {METHOD_TITLES[method]}")
    return _save(fig, out_dir, stem, formats)


def figure_compromise(
    df_a: pd.DataFrame,
    out_dir,
    model: PerceptualCostModel = DEFAULT_COST_MODEL,
    stem: str = FIGURE_COMPROMISE,
    method: str = "mdt",
    formats: tuple[str, ...] = FORMATS,
) -> list[Path]:
    """Mean perceptual cost vs. shift limit per delay, predicted and paper compromise
    marked, for MMT (limit 0) and one MDT method (``method``)."""
    if "method" in df_a.columns:
        df_a = pair_rows(df_a, method)
    curves = cost_curves(df_a, model)
    return draw_compromise(curves, out_dir, best=best_limits(curves), stem=stem, method=method,
                           formats=formats)


def draw_compromise(curves: pd.DataFrame, out_dir, best: pd.DataFrame,
                    stem: str = FIGURE_COMPROMISE, method: str = "mdt",
                    formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """:func:`figure_compromise` from the trials' :func:`cost_curves` under the model and
    their :func:`best_limits`."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    for delay, curve in curves.groupby("delay_s", sort=True):
        line, = ax.plot(curve["limit_m"] * 1e2, curve["cost"], marker="o",
                        label=_delay_label(delay))
        pick = best[best["delay_s"] == delay].iloc[0]
        ax.plot(pick["predicted_limit_m"] * 1e2, pick["cost"], marker="*", ms=14,
                color=line.get_color(), ls="none")
        if math.isfinite(pick["paper_limit_m"]):
            ax.axvline(pick["paper_limit_m"] * 1e2, color=line.get_color(), ls="--", lw=1)
    ax.plot([], [], marker="*", ms=12, ls="none", color="0.3", label="predicted best")
    ax.plot([], [], ls="--", color="0.3", label="paper's compromise")
    ax.set_xlabel("shift limit [cm] (0 = MMT)")
    ax.set_ylabel("mean perceptual cost [threshold units]")
    ax.set_title(f"Experiment A: compromise under the perceptual cost model, {METHOD_LABELS[method]}", y=_TITLE_Y)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    _fixed_layout(fig, left=0.8, right=0.12, bottom=0.55, top=0.35)
    return _save(fig, out_dir, stem, formats)


_B_PANELS = (  # (table column, sd column, stats metric, title, y label)
    ("stiffness_error_pct", None, "stiffness_errors", "stiffness identification errors",
     "total error rate [%]"),
    ("force_error_pct", None, "force_errors", "force errors (> 4 N)", "total error rate [%]"),
    ("max_contact_force_mean_n", "max_contact_force_sd_n", "max_contact_force_n",
     "max. contact force", "mean ± SD [N]"),
    ("task_time_mean_s", "task_time_sd_s", "task_time_s", "task time", "mean ± SD [s]"),
)
B_PANEL_METRICS: tuple[str, ...] = tuple(panel[2] for panel in _B_PANELS)
"""The statistics' metrics of the Experiment-B figure's panels, in order (the rows of
:func:`experiment_b_p_values`)."""


def figure_experiment_b(
    df_b: pd.DataFrame,
    out_dir,
    statistics: pd.DataFrame | None = None,
    stem: str = FIGURE_B,
    method: str = "mdt",
    formats: tuple[str, ...] = FORMATS,
) -> list[Path]:
    """Table-3 counterpart from Experiment-B trials of MMT and one MDT method
    (``method``); ``statistics`` defaults to
    :func:`~mdteleop.experiments.stats.experiment_b_statistics` of that pair."""
    df_b = pair_rows(df_b, method)
    if statistics is None:
        statistics = experiment_b_statistics(df_b, methods=("mmt", method))
    table = task_performance(df_b)
    return draw_experiment_b(table, out_dir, experiment_b_p_values(table, statistics),
                             stem=stem, method=method, formats=formats)


def experiment_b_p_values(table: pd.DataFrame, statistics: pd.DataFrame) -> np.ndarray:
    """The p-values the Experiment-B figure shows: one row per panel (stiffness errors,
    force errors, max. contact force, task time), one column per delay of ``table`` (the
    :func:`~mdteleop.experiments.stats.task_performance`) in ascending order; NaN where
    ``statistics`` has no test."""
    delays = sorted(table["delay_s"].unique())
    # with numpy on the columns (a pandas mask per panel and delay cost a tenth of the figure)
    stat_metric = statistics["metric"].to_numpy()
    stat_delay = statistics["delay_s"].to_numpy(dtype=float)
    stat_p = statistics["p_value"].to_numpy(dtype=float)
    out = np.full((len(_B_PANELS), len(delays)), math.nan)
    for row, (_, _, metric, _, _) in enumerate(_B_PANELS):
        for i, delay in enumerate(delays):
            hit = np.flatnonzero((stat_metric == metric) & np.isclose(stat_delay, delay))
            if len(hit):
                out[row, i] = stat_p[hit[0]]
    return out


def draw_experiment_b(table: pd.DataFrame, out_dir, p_values,
                      stem: str = FIGURE_B, method: str = "mdt",
                      formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """:func:`figure_experiment_b` from the trials'
    :func:`~mdteleop.experiments.stats.task_performance` and the
    :func:`experiment_b_p_values` of their statistics, or a function without arguments
    that returns them: it is called once the bars are drawn, so a report can compute the
    statistics while a worker builds the figure."""
    methods = ("mmt", method)
    delays = sorted(table["delay_s"].unique())
    x = np.arange(len(delays))
    width = 0.38
    # each method's rows picked out once for all panels
    per_method = {m: table[table["method"] == m].set_index("delay_s").reindex(delays)
                  for m in methods}
    fig = Figure(figsize=(11, 7.5))
    axes = fig.subplots(2, 2, squeeze=False).ravel()
    label_at = []  # per panel: where its p-values go (data coordinates)
    for ax, (column, sd_column, metric, title, ylabel) in zip(axes, _B_PANELS):
        tops = np.zeros(len(delays))
        for j, shown in enumerate(methods):
            label, color = _METHOD_STYLE[shown]
            rows = per_method[shown]
            heights = np.nan_to_num(rows[column].to_numpy(dtype=float))
            errors = (np.nan_to_num(rows[sd_column].to_numpy(dtype=float)) if sd_column
                      else np.zeros(len(delays)))
            ax.bar(x + (j - 0.5) * width, heights, width, label=label, color=color,
                   yerr=errors if sd_column else None, capsize=4)
            tops = np.maximum(tops, heights + errors)
        span = max(tops.max(), 1e-9)
        label_at.append(tops + 0.04 * span)
        ax.set_ylim(0, 1.2 * span)
        ax.set_xticks(x, [f"{d * 1e3:g} ms" for d in delays])
        ax.set_xlabel("round-trip delay")
        ax.set_ylabel(ylabel)
        ax.set_title(title, y=_TITLE_Y)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize="small")
    # the p-values last: the legend finds its place ("best") when drawn, among every artist
    # of its axes, so the order in which they were added does not change the figure
    p_values = np.asarray(p_values() if callable(p_values) else p_values, dtype=float)
    if p_values.shape != (len(_B_PANELS), len(delays)):
        raise ValueError(f"p_values must have shape {(len(_B_PANELS), len(delays))}, "
                         f"got {p_values.shape}")
    for ax, ys, ps in zip(axes, label_at, p_values):
        for i, (y, p) in enumerate(zip(ys, ps)):
            ax.text(x[i], y, format_p(float(p)), ha="center", va="bottom", fontsize="small")
    _fixed_layout(fig, left=0.8, right=0.12, bottom=0.55, top=0.65, wgap=0.85, hgap=0.75,
                  suptitle=f"Experiment B: task performance, MMT vs {METHOD_TITLES[method]} "
                           "(counterpart of Table 3)")
    return _save(fig, out_dir, stem, formats)
