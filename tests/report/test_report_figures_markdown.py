from __future__ import annotations

import multiprocessing
import re
from pathlib import Path

import pandas as pd
import pytest
from synthetic_trial import synthetic_trial

from mdteleop.experiments.protocols import experiment_a_conditions, experiment_b_conditions
from mdteleop.experiments.sweep import run_sweep
from mdteleop.report import markdown
from mdteleop.report.figures import (
    figure_compromise,
    figure_experiment_a,
    figure_experiment_b,
    format_p,
)
from mdteleop.report.markdown import DEFAULT_ASSUMPTIONS, markdown_table, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweeps")
    df_a = run_sweep(experiment_a_conditions(2, base_seed=1), synthetic_trial, root / "a",
                     progress=False, batch_size=48)
    df_b = run_sweep(experiment_b_conditions(3, base_seed=1), synthetic_trial, root / "b",
                     progress=False, batch_size=16)
    return df_a, df_b


def check_files(paths: list[Path], labels: list[str]) -> None:
    png, svg = paths
    assert png.suffix == ".png" and svg.suffix == ".svg"
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000
    text = svg.read_text()
    assert "<svg" in text
    for label in labels:
        assert label in text, label


def test_figure_a_has_one_row_per_delay_and_units(trials, tmp_path):
    df_a, _ = trials
    paths = figure_experiment_a(df_a, tmp_path)
    check_files(paths, ["asynchrony left, Td = 50 ms", "distance error, Td = 400 ms",
                        "model jump, Td = 200 ms", "[ms]", "shift at contact [cm]",
                        "force jump [N]", "shift limit [cm]", "35 cm/s", "5 cm/s"])


def test_figure_b_and_compromise(trials, tmp_path):
    df_a, df_b = trials
    check_files(figure_experiment_b(df_b, tmp_path),
                ["stiffness identification errors", "force errors (&gt; 4 N)",
                 "max. contact force", "task time", "1000 ms", "MMT", "MDT", "p "])
    paths = figure_compromise(df_a, tmp_path)
    check_files(paths, ["mean perceptual cost", "predicted best", "paper"])
    # the same data give the same SVG (no dates, fixed hash salt)
    first = paths[1].read_bytes()
    figure_compromise(df_a, tmp_path)
    assert paths[1].read_bytes() == first


def test_png_of_an_opaque_figure_is_rgb_with_matplotlibs_pixels(tmp_path):
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from PIL import Image

    from mdteleop.report import figures

    def figure(transparent: bool) -> Figure:
        fig = Figure(figsize=(3, 2))
        ax = fig.subplots()
        ax.plot([0, 1, 2], [1, 0, 2], marker="o", label="line")
        ax.legend()
        if transparent:
            fig.patch.set_alpha(0.0)
            ax.patch.set_alpha(0.0)
        return fig

    for transparent, mode in ((False, "RGB"), (True, "RGBA")):
        ours, theirs = figure(transparent), figure(transparent)
        figures._Canvas(ours)
        FigureCanvasAgg(theirs)
        ours.savefig(tmp_path / "ours.png", dpi=150, pil_kwargs={"compress_level": 1})
        theirs.savefig(tmp_path / "theirs.png", dpi=150, pil_kwargs={"compress_level": 1})
        with Image.open(tmp_path / "ours.png") as a, Image.open(tmp_path / "theirs.png") as b:
            assert (a.mode, b.mode) == (mode, "RGBA")
            assert a.info["dpi"] == b.info["dpi"] and a.info["Software"] == b.info["Software"]
            assert np.array_equal(np.asarray(a.convert("RGBA")), np.asarray(b))


def test_format_p():
    assert format_p(0.01234) == "p = 0.012"
    assert format_p(0.0001) == "p < 0.001"
    assert format_p(float("nan")) == "p = n/a"


def test_report_embeds_figures_tables_and_parameters(trials, tmp_path):
    df_a, df_b = trials
    params = pd.DataFrame([
        {"name": "reaction_time_haptic_s", "value": 0.15, "unit": "s",
         "source": "test value | with a pipe"},
        {"name": "hand_stiffness_n_per_m", "value": 300.0, "unit": "N/m", "source": "test"},
    ])
    path = write_report(tmp_path, df_a, df_b, params_table=params,
                        assumptions=["Δt is neglected in Experiment B (paper §4.2)."])
    assert path == tmp_path / "report.md"
    text = path.read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)]+)\)", text)
    expected = {f"figures/{stem}.{ext}" for stem in ("experiment_a", "experiment_b",
                                                     "compromise") for ext in ("png", "svg")}
    assert expected <= set(links)
    for link in links:
        assert not link.startswith("/") and (tmp_path / link).is_file(), link
    assert str(tmp_path) not in text
    # Table-3 counterpart with the paper's numbers side by side
    assert "(7 %)" in text and "(38 %)" in text and "(4.8 ± 1.4)" in text
    assert "(15.6 ± 1.0)" in text and "(–)" in text
    # statistics with p-values, compromise next to the paper's limits
    assert re.search(r"\| 400 \| max\. contact force \[N\] \| ttest \|", text)
    assert re.search(r"p (=|<) 0\.\d{3}", text)
    assert re.search(r"\| 200 \| 3 \| (≥ )?\d+ \| (≥ )?\d+ \|", text)
    assert "van Beek" in text and "Jones" in text
    # paper's Table 2, parameters (escaped pipe), assumptions
    assert "| 400 | 3 % | 97 % |" in text
    assert "| reaction_time_haptic_s | 0.15 | s | test value \\| with a pipe |" in text
    assert "- Δt is neglected in Experiment B (paper §4.2)." in text
    assert all(f"- {a}" in text for a in DEFAULT_ASSUMPTIONS)


def test_report_with_one_experiment_only(trials, tmp_path):
    _, df_b = trials
    text = write_report(tmp_path, df_b=df_b).read_text(encoding="utf-8")
    assert "Experiment B" in text and "## Experiment A" not in text
    assert "No parameter table was given." in text
    assert not (tmp_path / "figures" / "experiment_a.png").exists()
    assert (tmp_path / "figures" / "experiment_b.svg").is_file()


def test_report_rejects_bad_input(trials, tmp_path):
    df_a, _ = trials
    with pytest.raises(ValueError, match="needs df_a or df_b"):
        write_report(tmp_path)
    with pytest.raises(ValueError, match=r"lacks \['source'\]"):
        write_report(tmp_path, df_a, params_table=[{"name": "x", "value": 1, "unit": "s"}])
    with pytest.raises(ValueError, match="assumptions must be a list of str"):
        write_report(tmp_path, df_a, assumptions="one string")
    with pytest.raises(ValueError, match="df_b must be a non-empty DataFrame"):
        write_report(tmp_path, df_a, df_b=pd.DataFrame())


def test_markdown_table_escapes_and_checks_width():
    table = markdown_table(["a", "b"], [["x|y", "line\nbreak"]])
    assert table.splitlines() == ["| a | b |", "| --- | --- |", "| x\\|y | line break |"]
    with pytest.raises(ValueError, match="has 1 cells, expected 2"):
        markdown_table(["a", "b"], [["only"]])


def _written(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _svg_texts(svg: bytes) -> list[str]:
    return sorted(re.findall(r">([^<>]+)</text>", svg.decode()))


class _CountedReceived(markdown._Received):
    """markdown._Received, counting the figure tasks that wait for a value."""

    made = 0

    def __init__(self, fd, shape):
        type(self).made += 1
        super().__init__(fd, shape)


@pytest.mark.skipif(markdown.cpu_count() < 2 or "fork" not in multiprocessing.get_all_start_methods(),
                    reason="figures are drawn on forked workers only with fork and two cores")
def test_figures_drawn_on_workers_equal_those_drawn_here(trials, tmp_path, monkeypatch):
    df_a, df_b = trials
    forked = markdown._Figures(tmp_path / "probe")
    assert forked._workers > 1  # this run really draws on workers
    forked.close()
    monkeypatch.setattr(markdown, "_Received", _CountedReceived)
    write_report(tmp_path / "forked", df_a, df_b)
    assert _CountedReceived.made == 0  # B's figure after A's: its p-values known before
    # B alone: its figure is drawn first, its p-values sent to both tasks afterwards
    write_report(tmp_path / "forked_b", df_b=df_b)
    assert _CountedReceived.made == 2
    monkeypatch.setattr(markdown, "FIGURE_WORKERS", 1)
    serial = markdown._Figures(tmp_path / "probe")
    assert serial._workers == 0
    write_report(tmp_path / "here", df_a, df_b)
    write_report(tmp_path / "here_b", df_b=df_b)
    for forked_dir, here_dir in (("forked", "here"), ("forked_b", "here_b")):
        forked_files, here_files = _written(tmp_path / forked_dir), _written(tmp_path / here_dir)
        assert sorted(forked_files) == sorted(here_files)
        assert "figures/experiment_b.png" in forked_files
        for name, data in forked_files.items():
            assert data == here_files[name], name
            if name.endswith(".svg"):
                assert len(_svg_texts(data)) >= 10, name
    forked_files = _written(tmp_path / "forked")
    assert {"figures/experiment_a.png", "figures/compromise.svg"} <= set(forked_files)
    # a worker's SVG is the one this process draws when asked for the SVG alone
    alone = figure_experiment_a(df_a, tmp_path / "alone", formats=("svg",))
    assert [p.name for p in alone] == ["experiment_a.svg"]
    assert alone[0].read_bytes() == forked_files["figures/experiment_a.svg"]
    with pytest.raises(ValueError, match="formats must be some of"):
        figure_experiment_a(df_a, tmp_path / "alone", formats=("pdf",))


def _write_values(frame, out_dir, stem, formats, values):
    """A figure task that writes what it got as ``values`` (and whether it waited for it)."""
    waited = callable(values)
    values = values() if waited else values
    path = Path(out_dir) / f"{stem}.{formats[0]}"
    path.write_text(f"{waited} {values.tolist()}")
    return [path]


@pytest.mark.skipif(markdown.cpu_count() < 2 or "fork" not in multiprocessing.get_all_start_methods(),
                    reason="figures are drawn on forked workers only with fork and two cores")
def test_an_argument_computed_after_the_first_figure_reaches_its_workers(tmp_path):
    import numpy as np

    computed = []

    def compute(offset):
        computed.append(offset)
        return np.arange(6.0).reshape(2, 3) + offset

    figures = markdown._Figures(tmp_path)
    figures.draw(_write_values, pd.DataFrame(), "first",
                 later=markdown._Later("values", (2, 3), lambda: compute(0.0)))
    # the workers run now: a later figure's argument is computed before its tasks start
    figures.draw(_write_values, pd.DataFrame(), "second",
                 later=markdown._Later("values", (2, 3), lambda: compute(10.0)))
    figures.wait()
    assert computed == [0.0, 10.0]
    for fmt in ("png", "svg"):
        assert (tmp_path / f"first.{fmt}").read_text() == "True [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]"
        assert (tmp_path / f"second.{fmt}").read_text().startswith("False [[10.0, 11.0")
    # a value of the wrong shape, or an error while computing it, is raised here and the
    # figure's tasks end (they read the end of their pipe) instead of waiting
    for bad, error in ((lambda: np.zeros(3), "values must have shape"),
                       (lambda: 1 / 0, "division by zero")):
        figures = markdown._Figures(tmp_path)
        with pytest.raises((ValueError, ZeroDivisionError), match=error):
            figures.draw(_write_values, pd.DataFrame(), "broken",
                         later=markdown._Later("values", (2, 3), bad))
        with pytest.raises(RuntimeError, match="report stopped before it sent"):
            figures.wait()


@pytest.mark.parametrize("workers", [1, 2])
def test_figure_error_is_raised_here_and_no_report_is_written(trials, tmp_path, monkeypatch, workers):
    df_a, df_b = trials
    monkeypatch.setattr(markdown, "FIGURE_WORKERS", workers)
    (tmp_path / "figures").write_text("a file where the figures go")
    with pytest.raises(FileExistsError) as info:
        write_report(tmp_path, df_a, df_b)
    assert str(tmp_path / "figures") in str(info.value)
    assert not (tmp_path / "report.md").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figures"]


def _layout_texts(fig) -> list:
    """The texts a layout places: the suptitle, and per axes its title, axis labels and
    the tick labels drawn (those of ticks inside the view limits)."""
    from matplotlib.text import Text

    texts = [t for t in fig.findobj(Text) if t.get_text() and t.get_text() == fig.get_suptitle()]
    for ax in fig.axes:
        texts += [ax.title, ax.xaxis.label, ax.yaxis.label]
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            span = hi - lo
            texts += [tick.label1 for tick in axis.get_major_ticks()
                      if lo - 1e-9 * span <= tick.get_loc() <= hi + 1e-9 * span]
    return [t for t in texts if t.get_visible() and t.get_text().strip()]


@pytest.mark.parametrize("which", ["a", "b", "compromise"])
def test_fixed_layouts_keep_every_text_inside_and_apart(trials, tmp_path, monkeypatch, which):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from mdteleop.report import figures

    df_a, df_b = trials
    drawn = []
    monkeypatch.setattr(figures, "_save", lambda fig, *args, **kwargs: drawn.append(fig) or [])
    {"a": lambda: figure_experiment_a(df_a, tmp_path),
     "b": lambda: figure_experiment_b(df_b, tmp_path),
     "compromise": lambda: figure_compromise(df_a, tmp_path)}[which]()
    (fig,) = drawn
    assert fig.get_layout_engine() is None  # the layout is the fixed one
    fig.set_dpi(150)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    page = fig.bbox
    texts = _layout_texts(fig)
    assert len(texts) >= 15
    boxes = []
    for t in texts + [t for ax in fig.axes for t in ax.texts]:  # and the p-values of B
        box = t.get_window_extent(renderer)
        assert (box.x0 >= page.x0 - 0.5 and box.y0 >= page.y0 - 0.5 and box.x1 <= page.x1 + 0.5
                and box.y1 <= page.y1 + 0.5), f"{t.get_text()!r} leaves the figure: {box}"
        if t in texts:
            boxes.append((t, box.shrunk(0.98, 0.98)))
    for i, (t, box) in enumerate(boxes):
        for u, other in boxes[i + 1:]:
            assert not box.overlaps(other), f"{t.get_text()!r} overlaps {u.get_text()!r}"
        for ax in fig.axes:  # and no label lies on a plotting area
            assert not box.overlaps(ax.bbox), f"{t.get_text()!r} lies on an axes: {box}"


def test_report_keeps_the_heap_before_it_out_of_the_collector_and_restores_it(trials, tmp_path, monkeypatch):
    import gc

    df_a, _ = trials
    seen = []
    monkeypatch.setattr(markdown, "FIGURE_WORKERS", 1)  # figures drawn here, where we look
    real = markdown.draw_compromise
    monkeypatch.setattr(markdown, "draw_compromise",
                        lambda *a, **k: seen.append(gc.get_freeze_count()) or real(*a, **k))
    assert gc.get_freeze_count() == 0
    write_report(tmp_path / "a", df_a)
    assert seen and seen[0] > 1000 and gc.get_freeze_count() == 0
    gc.freeze()  # a caller's own freeze is left as it is
    try:
        write_report(tmp_path / "b", df_a)
        assert gc.get_freeze_count() > 1000  # still frozen: not unfrozen by the report
    finally:
        gc.unfreeze()
