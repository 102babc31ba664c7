"""``mdteleop experiment a|b``: the paper's Experiments A and B with simulated operators.

Each command builds the condition list from its options (defaults: the paper's
conditions, SPEC §7), runs it on the chosen executor (serial, ``--workers N`` processes,
or ``--dask ADDRESS``), and writes ``--out DIR``: ``trials.parquet`` (one row per trial:
condition + metrics, SI), ``figures/*.png|svg`` and ``report.md``; then prints a short
summary. ``DIR/run.json`` records the experiment and its plan: a rerun of the same run
resumes (finished trials are skipped; more repetitions/subjects/passes add only the new
ones), another run there is refused before anything runs unless ``--force`` replaces it
(see :mod:`mdteleop.experiments.outdir`). Bad input: one line ``error: ...`` naming the
bad value on stderr, exit status 2 (SPEC §8).
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Optional

import typer

from mdteleop.experiments import BATCH_SIZE, cpu_count
from mdteleop.units import parse_quantity

__all__ = ["experiment_app", "register"]

experiment_app = typer.Typer(
    add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
    help="The paper's Experiments A and B with simulated operators (SPEC §7).")


class _BadInput(Exception):
    """Bad user input: one line on stderr, exit status 2."""


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def _one(text: str, dimension: str, flag: str) -> float:
    try:
        return parse_quantity(text.strip(), dimension, flag)
    except ValueError as exc:
        raise _BadInput(str(exc)) from None


def _positive(text: str, dimension: str, flag: str) -> float:
    value = _one(text, dimension, flag)
    if not value > 0.0:
        raise _BadInput(f"{flag}: must be > 0, got {text!r}")
    return value


def _many(text: Optional[str], dimension: str, flag: str) -> Optional[tuple[float, ...]]:
    if text is None:
        return None
    items = [item for item in text.split(",")]
    if not items or any(not item.strip() for item in items):
        raise _BadInput(f"{flag}: empty entry in {text!r} (use e.g. '50ms,200ms')")
    return tuple(_one(item, dimension, flag) for item in items)


def _count(value: int, flag: str, most: int | None = None) -> int:
    if value < 1:
        raise _BadInput(f"{flag}: must be >= 1, got {value}")
    if most is not None and value > most:
        raise _BadInput(f"{flag}: {value} exceeds the bound {most}")
    return value


# bounds of the flags that size a run (docs/experiments.md)
MAX_REPETITIONS = 10_000  # Experiment A: 72 trials each
MAX_SUBJECTS = 100_000
MAX_PASSES = 100
MAX_BATCH = 10_000
MAX_A_VELOCITY_M_PER_S = 0.5  # target x subject gain x round factor stays within the operator model's 2 m/s


def _workers(workers: Optional[int]) -> Optional[int]:
    """``--workers`` capped at the CPU count, with a warning: more processes than CPUs only cost memory."""
    if workers is None:
        return None
    n = cpu_count()
    if workers > n:
        typer.echo(f"warning: --workers {workers} capped at {n}, the number of CPUs available", err=True)
        return n
    return workers


def _validate_conditions(spec) -> int:
    """Build the scenario of every distinct condition before any trial runs, so that a value the
    simulator cannot honour is refused in one line (exit 2) instead of failing in a worker;
    returns the number of trials."""
    from mdteleop.experiments.trial import scenario_for

    per_trial = {"repetition", "subject", "subject_seed", "session", "round", "seed"}
    seen: set = set()
    conditions = spec.conditions()
    for cfg in conditions:
        key = tuple(sorted((k, v) for k, v in cfg.items() if k not in per_trial))
        if key in seen:
            continue
        seen.add(key)
        try:
            scenario_for(cfg)
        except ValueError as exc:
            from pydantic import ValidationError

            from mdteleop.config import first_error

            text = first_error(exc) if isinstance(exc, ValidationError) else str(exc)
            named = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in key
                              if k in ("method", "delay_s", "velocity_m_per_s", "limit_m"))
            raise _BadInput(f"condition {named}: {text}") from None
    return len(conditions)


@contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into KeyboardInterrupt so the sweep writes its finished trials."""
    def handler(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (e.g. a test runner): leave it alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _execute(spec, out: Path, workers: Optional[int], dask: Optional[str], batch_size: Optional[int],
             flush: float, progress: bool, quiet: bool, summary: Callable,
             force: bool) -> None:
    from mdteleop.experiments.outdir import OutDirError, prepare_out_dir
    from mdteleop.experiments.run import run_experiment, write_experiment_report
    from mdteleop.experiments.sweep import TrialError, executor_for

    try:
        n_trials = _validate_conditions(spec)  # validate before starting workers
    except _BadInput as exc:
        _fail(str(exc))
    except ValueError as exc:
        _fail(str(exc))
    workers = _workers(workers)
    try:  # before any work: refuse another run in --out, or replace it with --force
        prepare_out_dir(spec, out, force=force, n_trials=n_trials)
    except OutDirError as exc:
        _fail(str(exc))
    except OSError as exc:
        _fail(f"--out: cannot write {str(out)!r}: {exc}")
    with ExitStack() as stack:
        try:
            executor = stack.enter_context(executor_for(workers=workers, dask_address=dask))
        except (OSError, ValueError) as exc:
            _fail(f"--dask: cannot use the scheduler at {dask!r}: {exc}" if dask else str(exc))
        stack.enter_context(_terminate_as_interrupt())
        try:
            run = run_experiment(spec, out, executor, progress=progress and not quiet,
                                 batch_size=batch_size, flush_s=flush)
        except KeyboardInterrupt:
            typer.echo(f"interrupted: finished trials are kept in {out}; rerun the same "
                       "command to resume", err=True)
            raise typer.Exit(130) from None
        except TrialError as exc:
            typer.echo(f"error: {exc}", err=True)
            if exc.details:
                typer.echo(exc.details, err=True)
            raise typer.Exit(1) from None
        except OSError as exc:
            _fail(f"--out: cannot write {str(out)!r}: {exc}")
        try:
            report = write_experiment_report(run)
        except KeyboardInterrupt:
            typer.echo(f"interrupted while writing the report: every trial is in {out / 'trials.parquet'}; "
                       f"{out / 'report.md'} is written whole or not at all; rerun the same command to write it "
                       "(no trial runs again)", err=True)
            raise typer.Exit(130) from None
        except OSError as exc:
            _fail(f"--out: cannot write the report in {str(out)!r}: {exc}")
    if not quiet:
        summary(run)
        rtf = run.real_time_factor
        typer.echo(f"{run.n_trials} trials ({run.n_new} run now) in {run.wall_s:.1f} s"
                   + (f", real-time factor {rtf:.0f}x" if rtf == rtf else "")
                   + f"; wrote {out / 'trials.parquet'}, {out / 'figures'}, {report}")


def _network(jitter: str, loss: str, fps: str) -> tuple[float, float, float]:
    jitter_s = _one(jitter, "time", "--jitter")
    if not 0.0 <= jitter_s <= 1.0:
        raise _BadInput(f"--jitter: must be between 0 and 1 s, got {jitter!r}")
    loss_f = _one(loss, "fraction", "--loss")
    if not 0.0 <= loss_f < 1.0:
        raise _BadInput(f"--loss: must be at least 0 % and below 100 %, got {loss!r}")
    fps_hz = _one(fps, "frequency", "--fps")
    if not 0.0 < fps_hz <= 10000.0:
        raise _BadInput(f"--fps: must be above 0 and at most 10 kHz, got {fps!r}")
    return jitter_s, loss_f, fps_hz


def _methods(methods: Optional[str], extended: bool, no_dt: bool) -> tuple[str, ...]:
    """The methods of ``--methods``/``--extended`` (``--no-dt``: deprecated, the default)."""
    from mdteleop.config import METHODS
    from mdteleop.experiments.protocols import PAPER_METHODS, normalize_methods

    if methods is None:
        chosen = list(PAPER_METHODS)
    else:
        chosen = [m.strip().lower() for m in methods.split(",")]
        for m in chosen:
            if m not in METHODS:
                raise _BadInput(f"--methods: {m!r} is not one of {', '.join(METHODS)} (in {methods!r})")
        if len(set(chosen)) != len(chosen):
            raise _BadInput(f"--methods: a method is repeated in {methods!r}")
    if extended and "mdt-dt" not in chosen:
        chosen.append("mdt-dt")
    if no_dt:
        if "mdt-dt" in chosen:
            raise _BadInput("--no-dt contradicts mdt-dt (--extended or --methods); --no-dt is "
                            "deprecated: drop it")
        typer.echo("warning: --no-dt is deprecated and will be removed in the next release: MDT "
                   "compensates T̂d only by default now, as in the paper; --extended adds mdt-dt "
                   "(T̂d + Δt)", err=True)
    return normalize_methods(chosen)


def _common(out, workers, dask, seed, batch_size, flush_every):
    if workers is not None:
        _count(workers, "--workers")  # capped at the CPU count (with a warning) once the run is valid
    if dask is not None and workers is not None:
        raise _BadInput(f"--workers {workers} and --dask {dask}: give one of them")
    if seed < 0:
        raise _BadInput(f"--seed: must be >= 0, got {seed}")
    if batch_size is not None:
        _count(batch_size, "--batch-size", MAX_BATCH)
    flush = _one(flush_every, "time", "--flush-every")
    if flush < 0:
        raise _BadInput(f"--flush-every: must be >= 0, got {flush_every!r}")
    if out.exists() and not out.is_dir():
        raise _BadInput(f"--out: {str(out)!r} exists and is not a directory")
    return flush


# --------------------------------------------------------------------------- summaries


def _table(title: str, headers: list[str], rows: list[list[str]]) -> None:
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    console = Console()
    if not console.is_terminal:  # files and pipes: wide enough for one line per row
        console = Console(width=140)
    table = Table(title=Text(title))  # Text: "[ms]" etc. are units, not rich markup
    for i, header in enumerate(headers):
        table.add_column(Text(header), justify="left" if i == 0 else "right")
    for row in rows:
        table.add_row(*(Text(cell) for cell in row))
    console.print(table)


def _fmt(mean: float, sd: float, scale: float, decimals: int) -> str:
    if mean != mean:
        return "—"
    text = f"{mean * scale:.{decimals}f}"
    return text if sd != sd else f"{text} ± {sd * scale:.{decimals}f}"


def _summary_a(run) -> None:
    from mdteleop.config import METHOD_LABELS
    from mdteleop.experiments.compromise import predict_compromise
    from mdteleop.experiments.findings import method_comparison_a
    from mdteleop.experiments.stats import mdt_methods, pair_rows

    methods = mdt_methods(run.trials) or ["mdt"]
    rows = []
    for method in methods:
        for _, r in method_comparison_a(run.trials, method=method).iterrows():
            if r["variant"] == "MMT" and method != methods[0]:
                continue  # MMT once
            rows.append([f"{r['delay_s'] * 1e3:g} ms", r["variant"], f"{r['limit_m'] * 1e2:g}",
                         _fmt(r["asynchrony_s_mean"], r["asynchrony_s_sd"], 1e3, 0),
                         _fmt(r["shift_at_contact_m_mean"], r["shift_at_contact_m_sd"], 1e2, 2),
                         _fmt(r["model_jump_n_mean"], r["model_jump_n_sd"], 1.0, 2)])
    rows.sort(key=lambda row: float(row[0].split()[0]))
    labels = " vs ".join(["MMT", *(METHOD_LABELS[m] for m in methods)])
    _table(f"Experiment A: {labels} (all velocities)",
           ["delay", "variant", "limit [cm]", "asynchrony [ms]", "shift at contact [cm]",
            "model jump [N]"], rows)
    preds = {m: predict_compromise(pair_rows(run.trials, m)) for m in methods}
    first = preds[methods[0]]
    rows = []
    for i, r in first.iterrows():
        cells = [f"{r['delay_s'] * 1e3:g} ms"]
        for m in methods:
            q = preds[m].iloc[i]
            cells.append(("≥ " if q["at_largest_limit"] else "") + f"{q['predicted_limit_m'] * 1e2:g}")
        cells.append("—" if r["paper_limit_m"] != r["paper_limit_m"] else f"{r['paper_limit_m'] * 1e2:g}")
        rows.append(cells)
    _table("Experiment A: compromise (perceptual cost model)",
           ["delay", *(f"predicted {METHOD_LABELS[m]} [cm]" for m in methods), "paper [cm]"], rows)


def _summary_b(run) -> None:
    from mdteleop.config import METHOD_LABELS
    from mdteleop.experiments.stats import experiment_b_statistics, mdt_methods, task_performance

    perf = task_performance(run.trials)
    stats = {m: experiment_b_statistics(run.trials, methods=("mmt", m)) for m in mdt_methods(run.trials)}

    def p_of(method, delay, metric):
        table = stats[method]
        hit = table[(table["metric"] == metric) & (abs(table["delay_s"] - delay) < 1e-12)]
        p = float(hit["p_value"].iloc[0]) if len(hit) else float("nan")
        return "—" if p != p else ("<0.001" if p < 0.001 else f"{p:.3f}")

    rows = []
    for _, r in perf.iterrows():
        d = r["delay_s"]
        method = r["method"]

        def cell(text: str, metric: str, d=d, method=method) -> str:
            return f"{text} (p {p_of(method, d, metric)})" if method in stats else text

        rows.append([f"{d * 1e3:g} ms", METHOD_LABELS.get(method, method), str(r["n_rounds"]),
                     cell(f"{r['stiffness_error_pct']:.1f}", "stiffness_errors"),
                     cell(f"{r['force_error_pct']:.1f}", "force_errors"),
                     cell(_fmt(r["max_contact_force_mean_n"], r["max_contact_force_sd_n"], 1.0,
                               2), "max_contact_force_n"),
                     cell(_fmt(r["task_time_mean_s"], r["task_time_sd_s"], 1.0, 2),
                          "task_time_s")])
    _table("Experiment B: Table-3 counterpart (MDT rows: p vs MMT; rank-sum for rates, "
           "t-test for force and time)",
           ["delay", "method", "rounds", "stiffness err [%]", "force err [%]",
            "max contact force [N]", "task time [s]"], rows)


# --------------------------------------------------------------------------- commands

_OUT = typer.Option(..., "--out", help="output directory (created); a rerun of the same "
                    "run (experiment and settings, same or more repetitions/subjects) "
                    "resumes, another run there is refused (see --force)")
_FORCE = typer.Option(False, "--force", help="replace another run in --out: remove its "
                      "run.json, trials.parquet, part files, report.md and figures first "
                      "(no other file), then run fresh")
_WORKERS = typer.Option(None, help="run on N worker processes (default: serial; at most the number of CPUs)")
_DASK = typer.Option(None, help="run on the Dask scheduler at ADDRESS, e.g. tcp://host:8786")
_SEED = typer.Option(0, help="base seed; every trial's seed derives from it and its condition")
_JITTER = typer.Option("0ms", help="delay jitter, Gaussian std per direction, e.g. '5ms'")
_LOSS = typer.Option("0%", help="independent packet loss per stream, e.g. '1%'")
_NO_DT = typer.Option(False, "--no-dt", help="deprecated, removed in the next release: MDT "
                                              "compensates T̂d only by default now (the paper's)")
_METHODS = typer.Option(None, help="methods to run, any of mmt,mdt,mdt-dt (default the paper's "
                                   "mmt,mdt; mdt-dt: the extension, T̂d + Δt + margin)")
_EXTENDED = typer.Option(False, "--extended", help="add mdteleop's extension mdt-dt (shift over "
                                                   "T̂d + Δt + margin) beside the paper's methods")
_FPS = typer.Option("30", help="camera frame rate, e.g. '30fps'")
_BATCH = typer.Option(None, help=f"trials per executor task [default: {BATCH_SIZE} on workers, 1 serially]",
                      show_default=False)
_FLUSH = typer.Option("0.5s", help="write finished trials at least this often (0: after "
                                   "every trial); all are written on exit or Ctrl-C")
_NO_PROGRESS = typer.Option(False, "--no-progress", help="no progress bar")
_QUIET = typer.Option(False, "--quiet", help="no summary on stdout")


@experiment_app.command("a")
def experiment_a(
    out: Path = _OUT,
    repetitions: int = typer.Option(20, help="simulated subjects, each runs every condition"),
    delays: Optional[str] = typer.Option(
        None, help="round-trip delays (default 50ms,200ms,400ms)"),
    velocities: Optional[str] = typer.Option(
        None, help="target velocities (default 5cm/s,10cm/s,20cm/s,35cm/s)"),
    limits: Optional[str] = typer.Option(
        None, help="shift limits, 0 = MMT (default 0cm,2cm,3cm,5cm,8cm,12cm)"),
    k_init: str = typer.Option("5N/cm", help="prior stiffness rendered before the measurement"),
    stiffness: str = typer.Option("25N/cm", help="true stiffness of the surface"),
    methods: Optional[str] = _METHODS,
    extended: bool = _EXTENDED,
    scene: str = typer.Option("virtual", help="'virtual': the paper's virtual environment reports the "
                                              "stiffness at contact (Δt = 0); 'measured': the TOP "
                                              "measures it (Δt), as in Experiment B"),
    jitter: str = _JITTER,
    loss: str = _LOSS,
    no_dt: bool = _NO_DT,
    fps: str = _FPS,
    workers: Optional[int] = _WORKERS,
    dask: Optional[str] = _DASK,
    seed: int = _SEED,
    batch_size: Optional[int] = _BATCH,
    flush_every: str = _FLUSH,
    no_progress: bool = _NO_PROGRESS,
    quiet: bool = _QUIET,
    force: bool = _FORCE,
) -> None:
    """Experiment A: approach-press-release over delays × velocities × shift limits."""
    from mdteleop.experiments.run import ExperimentA

    try:
        flush = _common(out, workers, dask, seed, batch_size, flush_every)
        kwargs = {}
        for name, text, dim, flag in (("delays_s", delays, "time", "--delays"),
                                      ("velocities_m_per_s", velocities, "velocity",
                                       "--velocities"),
                                      ("limits_m", limits, "length", "--limits")):
            values = _many(text, dim, flag)
            if values is not None:
                if name == "velocities_m_per_s" and max(values) > MAX_A_VELOCITY_M_PER_S:
                    raise _BadInput(f"--velocities: {max(values):g} m/s exceeds {MAX_A_VELOCITY_M_PER_S:g} m/s (the "
                                    "approach velocity is the target x the subject's gain x a round factor, and the "
                                    "operator model moves at most 2 m/s)")
                kwargs[name] = values
        jitter_s, loss_f, fps_hz = _network(jitter, loss, fps)
        if scene not in ("virtual", "measured"):
            raise _BadInput(f"--scene: use 'virtual' or 'measured', got {scene!r}")
        spec = ExperimentA(
            repetitions=_count(repetitions, "--repetitions", MAX_REPETITIONS),
            stiffness_n_per_m=_positive(stiffness, "stiffness", "--stiffness"),
            k_init_n_per_m=_positive(k_init, "stiffness", "--k-init"),
            methods=_methods(methods, extended, no_dt), scene=scene,
            jitter_s=jitter_s, loss=loss_f, fps=fps_hz, seed=seed, **kwargs)
    except _BadInput as exc:
        _fail(str(exc))
    _execute(spec, out, workers, dask, batch_size, flush, not no_progress, quiet, _summary_a,
             force)


@experiment_app.command("b")
def experiment_b(
    out: Path = _OUT,
    subjects: int = typer.Option(100, help="simulated subjects (the paper had 17)"),
    passes: int = typer.Option(2, help="passes over all delays (2: the paper's 16 rounds)"),
    delays: Optional[str] = typer.Option(
        None, help="round-trip delays (default 50ms,200ms,400ms,1000ms)"),
    limits: Optional[str] = typer.Option(
        None, help="MDT shift limit per delay (default the paper's 2cm,3cm,5cm,5cm)"),
    stiffness: Optional[str] = typer.Option(
        None, help="stiffness categories (default 1N/cm,5N/cm,25N/cm)"),
    k_init: str = typer.Option("random", help="prior per area: 'random' (drawn from the "
                                              "categories each round, the paper) or a value"),
    stiffness_draw: str = typer.Option("independent", help="true stiffness per area: "
                                                           "'independent' or 'permutation'"),
    methods: Optional[str] = _METHODS,
    extended: bool = _EXTENDED,
    jitter: str = _JITTER,
    loss: str = _LOSS,
    no_dt: bool = _NO_DT,
    fps: str = _FPS,
    max_duration: str = typer.Option("45s", help="cap of one round (task limit: 15 s)"),
    workers: Optional[int] = _WORKERS,
    dask: Optional[str] = _DASK,
    seed: int = _SEED,
    batch_size: Optional[int] = _BATCH,
    flush_every: str = _FLUSH,
    no_progress: bool = _NO_PROGRESS,
    quiet: bool = _QUIET,
    force: bool = _FORCE,
) -> None:
    """Experiment B: the liver task, MMT vs MDT per delay, with Table-3 statistics."""
    from mdteleop.experiments.protocols import B_DELAYS_S
    from mdteleop.experiments.run import ExperimentB, default_b_limits

    try:
        flush = _common(out, workers, dask, seed, batch_size, flush_every)
        delays_s = _many(delays, "time", "--delays") or B_DELAYS_S
        limits_m = _many(limits, "length", "--limits")
        if limits_m is None:
            try:
                limits_m = default_b_limits(delays_s)
            except ValueError as exc:
                raise _BadInput(f"--limits: {exc}") from None
        elif len(limits_m) != len(delays_s):
            raise _BadInput(f"--limits: give one MDT limit per delay ({len(delays_s)}), "
                            f"got {limits!r}")
        kwargs = {}
        categories = _many(stiffness, "stiffness", "--stiffness")
        if categories is not None:
            kwargs["stiffnesses_n_per_m"] = categories
        if stiffness_draw not in ("independent", "permutation"):
            raise _BadInput(f"--stiffness-draw: use 'independent' or 'permutation', "
                            f"got {stiffness_draw!r}")
        prior = None if k_init.strip().lower() == "random" else _positive(k_init, "stiffness",
                                                                           "--k-init")
        jitter_s, loss_f, fps_hz = _network(jitter, loss, fps)
        cap = _one(max_duration, "time", "--max-duration")
        if not 0.0 < cap <= 600.0:
            raise _BadInput(f"--max-duration: must be above 0 and at most 600 s, "
                            f"got {max_duration!r}")
        spec = ExperimentB(
            subjects=_count(subjects, "--subjects", MAX_SUBJECTS), passes=_count(passes, "--passes", MAX_PASSES),
            delays_s=delays_s, limits_m=limits_m, k_init_n_per_m=prior,
            stiffness_draw=stiffness_draw, methods=_methods(methods, extended, no_dt),
            jitter_s=jitter_s, loss=loss_f, fps=fps_hz, max_duration_s=cap, seed=seed, **kwargs)
    except _BadInput as exc:
        _fail(str(exc))
    _execute(spec, out, workers, dask, batch_size, flush, not no_progress, quiet, _summary_b,
             force)


def register(app: typer.Typer) -> None:
    """Add the ``experiment`` sub-command group to the main CLI app."""
    app.add_typer(experiment_app, name="experiment")
