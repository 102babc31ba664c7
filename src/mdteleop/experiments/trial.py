"""Trial functions of the experiments: one condition dict in, flat metrics out.

:func:`run_condition` (and its two halves :func:`trial_a`, :func:`trial_b`) are
picklable top-level functions for :func:`mdteleop.experiments.sweep.run_sweep`. Each
builds a :class:`mdteleop.config.Scenario` from the condition
(:func:`scenario_for`), runs it with the simulator (:func:`mdteleop.sim.runner.run_trial`)
under the condition's own seed, and returns :func:`flatten_metrics` of the result plus
the simulated subject's operator parameters actually used (``operator_*`` columns).

Condition fields read (SI; those of :mod:`~mdteleop.experiments.protocols`, plus the
optional *extra* fields, whose defaults are in :data:`EXTRA_DEFAULTS`):

* both: ``experiment`` ('A' or 'B'), ``method`` (``mmt``, ``mdt``: the paper's, shift
  over T̂d, or ``mdt-dt``: over T̂d + Δt + margin; see :data:`mdteleop.config.METHODS`),
  ``delay_s`` (round trip Td), ``limit_m`` (x_limit; 0 or ``method == 'mmt'`` runs MMT),
  ``subject_seed``, ``seed``; extras ``jitter_s`` (std per direction), ``loss``
  (fraction), ``scene`` (``WorldConfig.scene``: 'virtual', the stiffness reported at
  contact, Δt = 0, default for A as in the paper's virtual scene; 'measured', by the TOP's
  force sensor after Δt, default for B), ``fps``, ``max_duration_s``.
* A (approach-press-release, ``task='press'``): ``velocity_m_per_s`` (target velocity;
  the subject follows it with its own gain and a round factor,
  :func:`~mdteleop.experiments.subjects.round_velocity`), extras ``stiffness_n_per_m``
  (true stiffness) and ``k_init_n_per_m`` (prior rendered before a measurement).
* B (liver task, ``task='liver'``): ``n_areas``, ``stiffness_area{i}_n_per_m`` (true),
  ``k_init_area{i}_n_per_m`` (priors), extra ``stiffness_set`` (comma list of the
  stiffness categories in N/m the operator chooses from). The approach velocity is the
  subject's plan (:func:`~mdteleop.experiments.subjects.planned_velocity`, from the
  hardest category and the 4 N limit) times a round factor.

Metric columns (SI): the scalar metrics of SPEC §6 (``asynchrony_s``,
``shift_at_contact_m``, ``model_jump_n``, ``peak_master_force_n``,
``peak_contact_force_n``, ``task_time_s``, ``force_error`` (the round's peak master force
> 4 N), ``time_error``, ``stiffness_errors``, ...); ``force_errors`` (touched areas whose
max. rendered force exceeded 4 N, 0..n_areas); ``packets_<stream>_<field>``; per area
``stiffness_estimate_area{i}_n_per_m`` and ``estimation_time_area{i}_s`` (TOP's
estimate; NaN if never measured), ``perceived_area{i}_n_per_m``,
``identified_area{i}_n_per_m`` and ``touch_max_force_area{i}_n`` (the operator's);
``max_contact_force_n`` (see :data:`MAX_CONTACT_FORCE_DEFINITION`). Missing values
(no contact, not finished) are NaN so every column keeps its type.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from mdteleop.config import METHODS, Scenario
from mdteleop.sim.metrics import FORCE_LIMIT_N

from .subjects import draw_subject, planned_velocity, round_velocity

__all__ = [
    "A_DEFAULTS",
    "B_DEFAULTS",
    "EXTRA_DEFAULTS",
    "MAX_CONTACT_FORCE_DEFINITION",
    "PACKET_FIELDS",
    "SCALAR_METRICS",
    "STREAMS",
    "flatten_metrics",
    "parse_stiffness_set",
    "run_condition",
    "scenario_for",
    "touch_areas",
    "trial_a",
    "trial_b",
]

EXTRA_DEFAULTS: dict[str, Any] = {
    "jitter_s": 0.0,
    "loss": 0.0,
    "fps": 30.0,
}
"""Defaults of the optional condition fields shared by both experiments."""

A_DEFAULTS: dict[str, Any] = {
    **EXTRA_DEFAULTS,
    "scene": "virtual",
    "stiffness_n_per_m": 2500.0,
    "k_init_n_per_m": 500.0,
    "max_duration_s": 20.0,
}
"""Experiment A: a 25 N/cm surface under a 5 N/cm prior (an under-estimated stiffness, the
case the paper's Fig. 3 illustrates; the paper does not state Experiment A's values, these
are the ``mdteleop simulate`` defaults). The scene is the paper's virtual environment
(§4.1.1): it reports the stiffness at contact (Δt = 0). The trial ends about 0.2 s after
the release (≈ 3-5 s); 20 s is only a cap."""

B_DEFAULTS: dict[str, Any] = {
    **EXTRA_DEFAULTS,
    "scene": "measured",
    "stiffness_set": "100,500,2500",
    "max_duration_s": 45.0,
}
"""Experiment B: categories 1, 5, 25 N/cm (paper §4.2.1), measured by the TOP's force
sensor (the paper's robot with a JR3 sensor; Δt is the TOP's measuring time). The cap is three times the
paper's 15 s limit, so slow rounds are measured rather than cut (a round over 15 s is a
time error; one still unfinished at the cap has no task time)."""

MAX_CONTACT_FORCE_DEFINITION = (
    "max_contact_force_n = peak_contact_force_n: the largest slave-environment contact "
    "force of the round (true force, no sensor noise). The paper's 'mean max. contact "
    "force' tests its §2.1 hypothesis that unexpected collisions create undesired "
    "collision forces on the slave and the environment, so the slave side is used; the "
    "force error (> 4 N) is about the force applied to the master, "
    "peak_master_force_n, as in the paper."
)

SCALAR_METRICS: tuple[str, ...] = (
    "haptic_contact_time_s", "visual_contact_time_s", "asynchrony_s", "shift_at_contact_m",
    "model_jump_n", "max_force_rate_n_per_s", "peak_master_force_n", "peak_contact_force_n",
    "rendering_energy_j", "task_time_s", "duration_s",
)
"""Float metrics of SPEC §6 copied as they are (None -> NaN)."""
FLAG_METRICS: tuple[str, ...] = ("force_error", "time_error")
COUNT_METRICS: tuple[str, ...] = ("stiffness_errors",)
STREAMS: tuple[str, ...] = ("commands", "telemetry", "model", "video")
PACKET_FIELDS: tuple[str, ...] = ("sent", "received", "lost", "duplicated", "overflow")
_TOUCH_FIELDS = {  # touches[] key -> column template
    "perceived_k_n_per_m": "perceived_area{i}_n_per_m",
    "identified_k_n_per_m": "identified_area{i}_n_per_m",
    "max_force_n": "touch_max_force_area{i}_n",
}


def _float(value: Any) -> float:
    if value is None:
        return math.nan
    value = float(value)
    return value if math.isfinite(value) else math.nan


def touch_areas(task: str, n_areas: int) -> list[int]:
    """Area index of each touch, in touch order (as ``sim.runner.task_geometry`` places
    them): the liver task touches every area in order, the press task the middle one."""
    if n_areas < 1:
        raise ValueError(f"n_areas must be >= 1, got {n_areas!r}")
    if task == "liver":
        return list(range(n_areas))
    if task == "press":
        return [n_areas // 2]
    raise ValueError(f"task must be 'press' or 'liver', got {task!r}")


def flatten_metrics(metrics: Mapping[str, Any], n_areas: int, task: str) -> dict[str, Any]:
    """Flat scalar columns of a ``run_trial(...).metrics`` dict (see the module docstring).

    Every key appears whatever the trial did, so all rows of an experiment share columns.
    """
    out: dict[str, Any] = {name: _float(metrics.get(name)) for name in SCALAR_METRICS}
    for name in FLAG_METRICS:
        out[name] = bool(metrics[name])
    for name in COUNT_METRICS:
        out[name] = int(metrics[name])
    packets = metrics.get("packets") or {}
    for stream in STREAMS:
        counts = packets.get(stream, {})
        for field in PACKET_FIELDS:
            out[f"packets_{stream}_{field}"] = int(counts.get(field, 0))
    estimates = metrics.get("stiffness_estimate_n_per_m") or {}
    times = metrics.get("estimation_time_s") or {}
    for i in range(n_areas):
        out[f"stiffness_estimate_area{i}_n_per_m"] = _float(estimates.get(str(i)))
        out[f"estimation_time_area{i}_s"] = _float(times.get(str(i)))
        for template in _TOUCH_FIELDS.values():
            out[template.format(i=i)] = math.nan
    touches = metrics.get("touches") or []
    areas = touch_areas(task, n_areas)
    if len(touches) > len(areas):
        raise ValueError(f"{len(touches)} touches for a {task} task with {n_areas} areas")
    for area, touch in zip(areas, touches):
        for key, template in _TOUCH_FIELDS.items():
            out[template.format(i=area)] = _float(touch.get(key))
    # the paper's force errors are counted per touched area, like the stiffness errors
    # (its Table-3 rates are multiples of 1/102: 17 subjects x 2 rounds x 3 areas)
    out["force_errors"] = sum(1 for i in range(n_areas) if out[f"touch_max_force_area{i}_n"] > FORCE_LIMIT_N)
    out["max_contact_force_n"] = out["peak_contact_force_n"]
    return out


def parse_stiffness_set(text: str | Sequence[float]) -> list[float]:
    """Stiffness categories [N/m] from a comma list such as ``"100,500,2500"``."""
    values = text.split(",") if isinstance(text, str) else list(text)
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f"stiffness_set must be numbers in N/m, got {text!r}") from None
    if not out or not all(math.isfinite(v) and v > 0.0 for v in out):
        raise ValueError(f"stiffness_set must be positive numbers in N/m, got {text!r}")
    return out


def _get(cfg: Mapping[str, Any], defaults: Mapping[str, Any], key: str) -> Any:
    value = cfg.get(key)
    return defaults[key] if value is None else value


def _method(cfg: Mapping[str, Any]) -> tuple[str, float]:
    limit = float(cfg["limit_m"])
    method = str(cfg.get("method", "mdt"))
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "mmt" or limit == 0.0:
        return "mmt", 0.0
    return method, limit


def scenario_for(cfg: Mapping[str, Any]) -> tuple[Scenario, dict[str, float]]:
    """The scenario of a condition, and the operator parameters used (``operator_*``).

    Raises ValueError for an unknown experiment or invalid values (pydantic's
    ValidationError is a ValueError).
    """
    experiment = cfg.get("experiment")
    if experiment not in ("A", "B"):
        raise ValueError(f"experiment must be 'A' or 'B', got {experiment!r}")
    defaults = A_DEFAULTS if experiment == "A" else B_DEFAULTS
    subject = draw_subject(int(cfg["subject_seed"]))
    method, limit = _method(cfg)
    if experiment == "A":
        task = "press"
        target = float(cfg["velocity_m_per_s"])
        velocity = round_velocity(subject, int(cfg["seed"]), target * subject.velocity_gain)
        stiffness: float | list[float] = float(_get(cfg, defaults, "stiffness_n_per_m"))
        k_init: float | list[float] = float(_get(cfg, defaults, "k_init_n_per_m"))
        categories = parse_stiffness_set(B_DEFAULTS["stiffness_set"])
    else:
        task = "liver"
        n_areas = int(cfg["n_areas"])
        stiffness = [float(cfg[f"stiffness_area{i}_n_per_m"]) for i in range(n_areas)]
        k_init = [float(cfg[f"k_init_area{i}_n_per_m"]) for i in range(n_areas)]
        categories = parse_stiffness_set(_get(cfg, defaults, "stiffness_set"))
        plan = planned_velocity(subject, max(categories))
        velocity = round_velocity(subject, int(cfg["seed"]), plan)
    operator = {"task": task, "velocity_m_per_s": velocity, **subject.operator_fields(),
                "categories_n_per_m": categories}
    scenario = Scenario.model_validate({
        "seed": int(cfg["seed"]),
        "max_duration_s": float(_get(cfg, defaults, "max_duration_s")),
        "network": {"delay_s": float(cfg["delay_s"]),
                    "jitter_s": float(_get(cfg, defaults, "jitter_s")),
                    "loss": float(_get(cfg, defaults, "loss"))},
        "op": {"method": method, "limit_m": limit, "k_init_n_per_m": k_init},
        "world": {"stiffness_n_per_m": stiffness, "fps": float(_get(cfg, defaults, "fps")),
                  "scene": str(_get(cfg, defaults, "scene"))},
        "operator": operator,
    })
    used = {f"operator_{key}": float(value) for key, value in operator.items()
            if isinstance(value, (int, float)) and not isinstance(value, bool)}
    return scenario, used


def run_condition(cfg: Mapping[str, Any], keep=None) -> dict[str, Any]:
    """Run the trial of one Experiment-A or -B condition; flat metrics (SI).

    ``keep``: called with the :class:`~mdteleop.sim.runner.TrialResult`, its time series
    recorded (the study's dry run logs it); None records nothing."""
    from mdteleop.sim.runner import run_trial

    scenario, used = scenario_for(cfg)
    result = run_trial(scenario, record=keep is not None)
    if keep is not None:
        keep(result)
    n_areas = len(scenario.world.areas)
    return {**flatten_metrics(result.metrics, n_areas, scenario.operator.task), **used}


def trial_a(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """Experiment-A trial (approach, press, release); ``cfg['experiment']`` must be 'A'."""
    if cfg.get("experiment") != "A":
        raise ValueError(f"trial_a needs an Experiment-A condition, got {cfg.get('experiment')!r}")
    return run_condition(cfg)


def trial_b(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """Experiment-B round (liver task); ``cfg['experiment']`` must be 'B'."""
    if cfg.get("experiment") != "B":
        raise ValueError(f"trial_b needs an Experiment-B condition, got {cfg.get('experiment')!r}")
    return run_condition(cfg)
