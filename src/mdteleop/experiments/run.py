"""Run Experiments A and B end to end: conditions, sweep, ``trials.parquet``, report.

:class:`ExperimentA` and :class:`ExperimentB` hold every setting of a run (SI units;
defaults are the paper's conditions, §4.1.1 and §4.2.1) and produce the condition list.
:func:`run_experiment` runs it with :func:`mdteleop.experiments.sweep.run_sweep` on any
executor and writes ``out_dir/trials.parquet``; :func:`write_experiment_report` writes the
figures and ``out_dir/report.md``. The CLI (``mdteleop experiment a|b``) and the benchmark
call these.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import pandas as pd
from pydantic import ValidationError

from mdteleop.config import METHOD_LABELS, OpConfig, TopConfig, first_error

from . import BATCH_SIZE
from .outdir import prepare_out_dir
from .paper import PAPER_COMPROMISE_LIMITS_M, for_delay
from .protocols import (
    A_DELAYS_S,
    A_LIMITS_M,
    A_VELOCITIES_M_PER_S,
    B_DELAYS_S,
    B_LIMITS_M,
    B_STIFFNESSES_N_PER_M,
    EXTENDED_METHODS,
    N_LIVER_AREAS,
    PAPER_METHODS,
    experiment_a_conditions,
    experiment_b_conditions,
    normalize_methods,
)
from .subjects import parameter_table, subjects_summary
from .sweep import finished_trial_ids, run_sweep, trial_id
from .trial import A_DEFAULTS, B_DEFAULTS, MAX_CONTACT_FORCE_DEFINITION, run_condition, scenario_for

__all__ = [
    "B_PAPER_LIMITS_M",
    "ExperimentA",
    "ExperimentB",
    "ExperimentRun",
    "default_b_limits",
    "method_protocol",
    "run_experiment",
    "warm_up",
    "write_experiment_report",
]

B_PAPER_LIMITS_M: dict[float, float] = {**PAPER_COMPROMISE_LIMITS_M, 1.0: 0.05}
"""MDT limit per Experiment-B delay in the paper (§4.2.1): 2/3/5/5 cm at 50/200/400/1000 ms."""


def default_b_limits(delays_s: Sequence[float]) -> tuple[float, ...]:
    """The paper's MDT limit for each delay [m]; ValueError for a delay it did not run."""
    out = []
    for delay in delays_s:
        limit = for_delay(B_PAPER_LIMITS_M, delay)
        if limit is None:
            raise ValueError(
                f"no default MDT limit for a delay of {delay * 1e3:g} ms (the paper ran "
                f"{', '.join(f'{d * 1e3:g}' for d in B_PAPER_LIMITS_M)} ms); give one "
                "limit per delay")
        out.append(limit)
    return tuple(out)


def _ms(x: float) -> str:
    return f"{x * 1e3:g} ms"


def _cm(x: float) -> str:
    return f"{x * 1e2:g} cm"


def _list(values: Sequence[float], fmt) -> str:
    return ", ".join(fmt(v) for v in values)


def _validate(conditions: list[dict[str, Any]]) -> None:
    """Build the scenario of one condition per (delay, limit, velocity) to reject bad
    settings before any trial runs (ValueError with a one-line message)."""
    seen = set()
    for cond in conditions:
        key = (cond["delay_s"], cond["limit_m"], cond.get("velocity_m_per_s"), cond["method"])
        if key in seen:
            continue
        seen.add(key)
        try:
            scenario_for(cond)
        except ValidationError as exc:
            raise ValueError(first_error(exc)) from None


@dataclass(frozen=True)
class ExperimentA:
    """Settings of Experiment A (SI units; defaults: the paper's §4.1.1 conditions).

    ``repetitions`` simulated subjects each run every (delay, velocity, limit) once;
    ``stiffness_n_per_m`` / ``k_init_n_per_m``: the surface's true stiffness and the prior
    rendered before the measurement (25 and 5 N/cm: an under-estimated prior, the paper's
    Fig. 3 case; the paper does not state its values). ``methods``: any of ``mmt``,
    ``mdt`` (the paper's, default with ``mmt``) and ``mdt-dt`` (the extension). ``scene``:
    'virtual' (default, the paper's virtual environment: the stiffness is reported at
    contact, Δt = 0) or 'measured' (the TOP measures it with its force sensor, Δt).
    """

    repetitions: int = 20
    delays_s: tuple[float, ...] = A_DELAYS_S
    velocities_m_per_s: tuple[float, ...] = A_VELOCITIES_M_PER_S
    limits_m: tuple[float, ...] = A_LIMITS_M
    methods: tuple[str, ...] = PAPER_METHODS
    scene: str = A_DEFAULTS["scene"]
    stiffness_n_per_m: float = A_DEFAULTS["stiffness_n_per_m"]
    k_init_n_per_m: float = A_DEFAULTS["k_init_n_per_m"]
    jitter_s: float = 0.0
    loss: float = 0.0
    fps: float = 30.0
    max_duration_s: float = A_DEFAULTS["max_duration_s"]
    seed: int = 0
    name: str = field(default="A", init=False)
    COUNT_FIELDS: ClassVar[tuple[str, ...]] = ("repetitions",)
    """Fields that only add trials (see :mod:`~mdteleop.experiments.outdir`)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "methods", normalize_methods(self.methods))
        if self.scene not in SCENES:
            raise ValueError(f"scene must be one of {', '.join(SCENES)}, got {self.scene!r}")

    def extra(self) -> dict[str, Any]:
        return {"scene": str(self.scene), "stiffness_n_per_m": float(self.stiffness_n_per_m),
                "k_init_n_per_m": float(self.k_init_n_per_m),
                "jitter_s": float(self.jitter_s), "loss": float(self.loss),
                "fps": float(self.fps), "max_duration_s": float(self.max_duration_s)}

    def conditions(self) -> list[dict[str, Any]]:
        """The condition list (validated; ValueError names a bad setting)."""
        conditions = experiment_a_conditions(
            self.repetitions, base_seed=self.seed, delays_s=self.delays_s,
            velocities_m_per_s=self.velocities_m_per_s, limits_m=self.limits_m,
            methods=self.methods, extra=self.extra())
        _validate(conditions)
        return conditions

    def settings(self) -> dict[str, str]:
        """Human-readable settings for the report."""
        return {
            "experiment": "A (approach-press-release, paper §4.1)",
            "simulated subjects (repetitions)": str(self.repetitions),
            "round-trip delays": _list(self.delays_s, _ms),
            "target velocities": _list(self.velocities_m_per_s, lambda v: f"{v * 1e2:g} cm/s"),
            "shift limits (0 = MMT)": _list(self.limits_m, _cm),
            "true stiffness / prior k_init": f"{self.stiffness_n_per_m / 100:g} N/cm / "
                                             f"{self.k_init_n_per_m / 100:g} N/cm",
            "stiffness at the TOP (scene)": _scene_text(self.scene),
            **_method_settings(self.methods, self.scene),
            "jitter (std per direction) / loss": f"{_ms(self.jitter_s)} / {self.loss * 100:g} %",
            "camera": f"{self.fps:g} fps",
            "base seed": str(self.seed),
        }

    def assumptions(self) -> list[str]:
        return _common_assumptions(self.methods, self.scene) + [
            "Experiment A trial: the simulated operator starts 10 cm above the plane, "
            "approaches at its round's velocity (target × subject gain × round factor, "
            "paper Table 1's spread), reacts to the first contact cue and presses to its "
            "target force; no visual anticipation and no move-and-wait, as the paper's "
            "subjects followed the reference ball (§4.1.1).",
            "Table 1 shows subjects slower than the 35 cm/s target under delay "
            "(30.9-33.8 cm/s); the simulated velocity gain has mean 1 at every target, so "
            "this undershoot is not reproduced.",
            f"The surface has one stiffness ({self.stiffness_n_per_m / 100:g} N/cm) under a "
            f"prior of {self.k_init_n_per_m / 100:g} N/cm (the paper does not state its "
            "Experiment-A values; an under-estimated prior as in its Fig. 3).",
        ]


@dataclass(frozen=True)
class ExperimentB:
    """Settings of Experiment B (SI units; defaults: the paper's §4.2.1 conditions).

    ``subjects`` simulated subjects run ``passes`` passes over all delays, an MMT and an
    MDT round per delay (2 passes × 4 delays × 2 = 16 rounds); ``limits_m`` the MDT limit
    per delay (default 2/3/5/5 cm). ``stiffnesses_n_per_m`` the categories (1, 5, 25
    N/cm); per round each area's true stiffness is drawn from them
    (``stiffness_draw``) and its prior ``k_init`` too, unless ``k_init_n_per_m`` fixes
    it. ``methods`` as in :class:`ExperimentA`; the paper's Experiment B neglects Δt
    (§4.2), as ``mdt`` does; ``mdt-dt`` compensates it. The TOP measures the stiffness
    (scene 'measured', the paper's robot and force sensor).
    """

    subjects: int = 100
    delays_s: tuple[float, ...] = B_DELAYS_S
    limits_m: tuple[float, ...] = B_LIMITS_M
    stiffnesses_n_per_m: tuple[float, ...] = B_STIFFNESSES_N_PER_M
    passes: int = 2
    k_init_n_per_m: float | None = None
    stiffness_draw: str = "independent"
    methods: tuple[str, ...] = PAPER_METHODS
    jitter_s: float = 0.0
    loss: float = 0.0
    fps: float = 30.0
    max_duration_s: float = B_DEFAULTS["max_duration_s"]
    seed: int = 0
    name: str = field(default="B", init=False)
    COUNT_FIELDS: ClassVar[tuple[str, ...]] = ("subjects", "passes")
    """Fields that only add trials (see :mod:`~mdteleop.experiments.outdir`)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "methods", normalize_methods(self.methods))

    def extra(self) -> dict[str, Any]:
        return {"stiffness_set": ",".join(f"{k:.12g}" for k in self.stiffnesses_n_per_m),
                "k_init_policy": "random" if self.k_init_n_per_m is None else "fixed",
                "jitter_s": float(self.jitter_s), "loss": float(self.loss),
                "fps": float(self.fps), "max_duration_s": float(self.max_duration_s)}

    def conditions(self) -> list[dict[str, Any]]:
        """The condition list (validated; ValueError names a bad setting)."""
        if self.k_init_n_per_m is not None and not (
                math.isfinite(self.k_init_n_per_m) and self.k_init_n_per_m > 0.0):
            raise ValueError(f"k_init must be > 0 N/m, got {self.k_init_n_per_m!r}")
        conditions = experiment_b_conditions(
            self.subjects, base_seed=self.seed, delays_s=self.delays_s,
            limits_m=self.limits_m, repetitions=self.passes,
            stiffnesses_n_per_m=self.stiffnesses_n_per_m, n_areas=N_LIVER_AREAS,
            stiffness_draw=self.stiffness_draw, methods=self.methods, extra=self.extra())
        if self.k_init_n_per_m is not None:
            for cond in conditions:
                for i in range(N_LIVER_AREAS):
                    cond[f"k_init_area{i}_n_per_m"] = float(self.k_init_n_per_m)
        _validate(conditions)
        return conditions

    def settings(self) -> dict[str, str]:
        return {
            "experiment": "B (liver task, MMT vs MDT, paper §4.2)",
            "simulated subjects": str(self.subjects),
            "rounds per subject": f"{self.passes} passes × {len(self.delays_s)} delays × "
                                  f"{len(self.methods)} methods = "
                                  f"{self.passes * len(self.delays_s) * len(self.methods)}",
            "round-trip delays": _list(self.delays_s, _ms),
            "MDT shift limit per delay": _list(self.limits_m, _cm),
            "stiffness categories": _list(self.stiffnesses_n_per_m, lambda k: f"{k / 100:g} N/cm"),
            "true stiffness per area": f"drawn per round ({self.stiffness_draw})",
            "prior k_init per area": ("drawn per round from the categories"
                                      if self.k_init_n_per_m is None
                                      else f"fixed {self.k_init_n_per_m / 100:g} N/cm"),
            "stiffness at the TOP (scene)": _scene_text(B_DEFAULTS["scene"]),
            **_method_settings(self.methods, B_DEFAULTS["scene"]),
            "jitter (std per direction) / loss": f"{_ms(self.jitter_s)} / {self.loss * 100:g} %",
            "camera": f"{self.fps:g} fps",
            "trial cap": f"{self.max_duration_s:g} s (time limit of the task: 15 s)",
            "base seed": str(self.seed),
        }

    def assumptions(self) -> list[str]:
        return _common_assumptions(self.methods, B_DEFAULTS["scene"]) + [
            "Experiment B round: the simulated operator touches the three areas in turn; "
            "before each approach it waits until the video confirms the move "
            "(move-and-wait, Ferrell 1965), slows when the video shows the tool near the "
            "surface, reacts to the first contact cue, regulates its perceived force, and "
            "names each stiffness as the category nearest (log scale) to the slope of felt "
            "force vs. displacement times a Weber factor.",
            "The approach velocity in B is each subject's plan (see the parameter table: "
            "derived from the 4 N limit, its aim, reaction time and hand stiffness for the "
            "hardest area) times a round factor; the paper reports no velocities for B.",
            MAX_CONTACT_FORCE_DEFINITION,
            "Task time runs from the end of the initial idle to the last release; rounds "
            "over 15 s are time errors; rounds unfinished at the trial cap have no task "
            "time (excluded from the mean) and count as time errors.",
            "The master device saturates at 10 N (WorldConfig.device_f_max_n): peak master "
            "forces and model jumps above it are cut there.",
            f"{self.subjects} simulated subjects instead of the paper's 17: p-values shrink "
            "with the number of rounds, effect sizes do not.",
        ]


SCENES = ("virtual", "measured")


def _scene_dt(scene: str) -> float:
    """Δt of a scene [s]: 0 when the stiffness is reported at contact, else the TOP's."""
    return 0.0 if scene == "virtual" else TopConfig().measuring_time_s


def _scene_text(scene: str) -> str:
    if scene == "virtual":
        return ("virtual environment: reported at contact, Δt = 0 (the paper's Experiment A scene, "
                "§4.1.1; --scene virtual)")
    return (f"measured by the force sensor (RLS), first estimate after Δt = {_ms(_scene_dt(scene))} "
            "(the paper's robot in Experiment B; --scene measured in A)")


def method_protocol(method: str, scene: str) -> str:
    """One line: what ``method`` does in ``scene`` (for the settings table)."""
    if method == "mmt":
        return ("plane at its estimated position, the prior k_init rendered until the stiffness "
                "arrives (the paper's baseline, shift limit 0)")
    if method == "mdt":
        return ("plane shifted by the master's motion over T̂d (Eq. 4), up to the shift limit: "
                "the paper's MDT (§3.1; Δt neglected, §4.2)")
    margin = OpConfig().margin_s
    return (f"extension, not the paper's: shift over T̂d + Δt + {_ms(margin)} margin (here "
            f"{_ms(_scene_dt(scene) + margin)} beyond T̂d), so the stiffness is at the OP when "
            "its contact begins")


def _method_settings(methods: Sequence[str], scene: str) -> dict[str, str]:
    label = ("the paper's" if tuple(methods) == PAPER_METHODS else
             "the paper's, and the extension: --extended" if tuple(methods) == EXTENDED_METHODS
             else "chosen with --methods")
    out = {"methods": f"{', '.join(METHOD_LABELS[m] for m in methods)} ({label})"}
    for m in methods:
        out[f"{METHOD_LABELS[m]} ({m})"] = method_protocol(m, scene)
    return out


def _common_assumptions(methods: Sequence[str], scene: str) -> list[str]:
    texts = []
    if "mdt" in methods:
        texts.append(
            "MDT (the paper's) compensates T̂d only, as in both of the paper's experiments "
            "(§4.1: x_shift = ẋm·Td; §4.2: 'the measurement time Δt is neglected'): "
            + ("in the virtual scene the stiffness is there when the contact begins, unless the "
               "limit binds (the contact then comes early, on the prior)."
               if scene == "virtual" else
               "the measured stiffness arrives about Δt after the OP contact, so a model jump "
               "remains."))
    if "mdt-dt" in methods:
        texts.append(
            "MDT-DT is mdteleop's extension, reported apart from the paper's method: it "
            "compensates T̂d + Δt + 5 ms, so the measured stiffness is at the OP when its "
            "contact begins (no model jump) at the price of a haptic lag of Δt + 5 ms behind "
            "the video (SPEC §2.4 rule 5).")
    return [*texts,
            "Simulated subjects differ: each one's operator parameters are drawn from the "
            "distributions in the parameter table (seeded by its subject seed, the same in "
            "every round); nothing is fitted to the paper's Tables 2 and 3.",
            "Network: constant round-trip delay split equally between the directions, plus "
            "the given Gaussian jitter and independent loss; 1 kHz control, 30 fps video."]


@dataclass
class ExperimentRun:
    """Outcome of :func:`run_experiment`: the trial table and run statistics."""

    spec: ExperimentA | ExperimentB
    trials: pd.DataFrame
    out_dir: Path
    n_trials: int
    n_new: int
    wall_s: float

    @property
    def simulated_s(self) -> float:
        """Simulated seconds of all trials in the table [s]."""
        return float(self.trials["duration_s"].sum())

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds of the trials run now per wall second (NaN if none ran)."""
        if self.n_new == 0 or self.wall_s <= 0.0:
            return math.nan
        return self.simulated_s * self.n_new / self.n_trials / self.wall_s


def _done_count(out_dir: Path, conditions: list[dict[str, Any]]) -> int:
    done = finished_trial_ids(out_dir)
    if not done:  # a new run: no condition needs its id (hashing them all costs 25 us each)
        return 0
    return sum(trial_id(c) in done for c in conditions)


def warm_up(condition: dict[str, Any]) -> float:
    """Run one trial here, so the simulator's compiled loop is loaded (or compiled and
    cached on disk) once before workers start; returns the seconds it took.

    Forked process-pool workers inherit the loaded loop; spawned ones (e.g. a Dask
    LocalCluster) load it from the disk cache instead of each compiling it (~30 s each
    on a cold cache).
    """
    t0 = time.perf_counter()
    run_condition(condition)
    return time.perf_counter() - t0


def run_experiment(
    spec: ExperimentA | ExperimentB,
    out_dir: str | os.PathLike,
    executor: cf.Executor | None = None,
    *,
    progress: bool = True,
    batch_size: int | None = None,
    flush_s: float = 0.5,
    force: bool = False,
) -> ExperimentRun:
    """Run (or resume) an experiment into ``out_dir``; returns the trials and timings.

    ``out_dir`` must be new, or hold the same run (``run.json``: the same experiment and
    plan, at most the given repetitions/subjects/passes); another run there raises
    :class:`~mdteleop.experiments.outdir.OutDirError` before any trial, unless ``force``
    removes its files first (see :func:`~mdteleop.experiments.outdir.prepare_out_dir`).
    Trials already in ``out_dir/parts`` are skipped; the table is identical for any
    executor, worker count, ``batch_size`` and ``flush_s`` (see
    :func:`~mdteleop.experiments.sweep.run_sweep`; finished trials are written within
    ``flush_s`` seconds and on any exit). With an executor, one trial first runs in this
    process (:func:`warm_up`); ``wall_s`` includes it. ``batch_size`` None:
    :data:`~mdteleop.experiments.BATCH_SIZE` trials per task with an executor, 1 serially
    (no task to amortize there, and an interrupted batch loses only its running trial).
    """
    out = Path(out_dir)
    conditions = spec.conditions()
    prepare_out_dir(spec, out, force=force, n_trials=len(conditions), flag="out_dir",
                    force_flag="force=True")
    before = _done_count(out, conditions)
    t0 = time.perf_counter()
    if executor is not None and before < len(conditions):
        warm_up(conditions[0])
    if batch_size is None:
        batch_size = 1 if executor is None else BATCH_SIZE
    trials = run_sweep(conditions, run_condition, out, executor, progress,
                       batch_size=batch_size, flush_s=flush_s)
    wall = time.perf_counter() - t0
    return ExperimentRun(spec=spec, trials=trials, out_dir=out, n_trials=len(conditions),
                         n_new=len(conditions) - before, wall_s=wall)


def write_experiment_report(run: ExperimentRun) -> Path:
    """Figures (PNG and SVG in ``out_dir/figures``) and ``out_dir/report.md``."""
    from mdteleop.report.markdown import write_report

    frame = run.trials
    kwargs = {"df_a": frame} if run.spec.name == "A" else {"df_b": frame}
    return write_report(run.out_dir, params_table=parameter_table(),
                        assumptions=run.spec.assumptions(), settings=run.spec.settings(),
                        subjects_table=subjects_summary(frame["subject_seed"]), **kwargs)
