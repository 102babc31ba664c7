"""Compromise analysis for Experiment A: which shift limit is perceptually best per delay.

The paper found the compromise from subjective ratings (Fig. 6; 2, 3, 5 cm at 50, 200,
400 ms). Without people, this module predicts it from the objective trial metrics with a
perceptual cost model: each distortion is expressed in multiples of its human perception
threshold and the terms are added with equal weights,

    cost = w_async · max(0, |a| − θ(a)) / θ(a)
         + w_dist  · |σ| / JND_dist
         + w_jump  · |ΔF| / (W_F · max(F_ref, F_min))

with ``a`` = ``asynchrony_s`` (visual − haptic contact time; > 0: haptic leads), θ(a) the
detection threshold for a haptic lead (a > 0) or lag (a < 0), ``σ`` =
``shift_at_contact_m`` (the distance error of paper §3.2), ``ΔF`` = ``model_jump_n``,
``F_ref`` = ``peak_master_force_n`` of the trial (the force level at which a jump is felt)
and ``W_F`` the force Weber fraction. The asynchrony term is zero below its detection
threshold; the distance and jump terms are linear in JND units from zero. Every constant
comes from the literature cited at :class:`PerceptualCostModel`; none is fitted to the
paper's 2/3/5 cm.

The trials must hold one MDT method (with MMT as the limit 0; select them with
:func:`mdteleop.experiments.stats.pair_rows`). The prediction averages the per-trial cost
over trials of each (delay, velocity, limit),
then over velocities with equal weight, and takes the limit with the smallest mean cost
per delay (ties go to the smaller limit: less geometric distortion). Trials whose
metrics are missing (NaN, e.g. no contact) do not enter the means.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import pandas as pd

from .paper import PAPER_COMPROMISE_LIMITS_M, for_delay

__all__ = [
    "COMPROMISE_MODELS",
    "DEFAULT_COST_MODEL",
    "PerceptualCostModel",
    "best_limits",
    "compromise_table",
    "cost_curves",
    "model_parameters",
    "predict_compromise",
    "trial_costs",
]

_SOURCES = {
    "async_lead_threshold_s": (
        "s",
        "visual-haptic asynchrony is detected above ~50 ms (the paper's ref. [7], quoted in "
        "its §1 and §4.1.2)",
    ),
    "async_lag_threshold_s": (
        "s",
        "a haptic lag after vision goes unnoticed up to ~50 ms (Di Luca & Mahnan, "
        "'Perceptual limits of visual-haptic simultaneity in virtual reality interactions', "
        "IEEE World Haptics Conference 2019)",
    ),
    "distance_jnd_m": (
        "m",
        "Weber fraction ~11 % for actively moved arm distances (van Beek, Bergmann Tiest & "
        "Kappers, 'Haptic discrimination of distance', PLoS ONE 9(8):e104769, 2014) times the "
        "paper's 10 cm approach distance (§4.1.1); measured at 25-35 cm, applied at 10 cm",
    ),
    "force_weber_fraction": (
        "1",
        "force JND ~7 % (Jones, 'Matching forces: constant errors and differential "
        "thresholds', Perception 18:681-687, 1989); 5-10 % in other studies",
    ),
    "min_reference_force_n": (
        "N",
        "modelling choice, not a measurement: the Weber fraction was measured at forces of "
        "a few newtons, so forces below 1 N are treated as 1 N (Weber's law overstates "
        "sensitivity near zero)",
    ),
    "w_async": ("1", "equal weights: one threshold unit of each distortion costs the same"),
    "w_dist": ("1", "equal weights: one threshold unit of each distortion costs the same"),
    "w_jump": ("1", "equal weights: one threshold unit of each distortion costs the same"),
}


@dataclass(frozen=True)
class PerceptualCostModel:
    """Perceptual cost of one trial's distortions, in threshold (JND) units.

    Attributes (SI units; sources in :func:`model_parameters`):
      async_lead_threshold_s: detection threshold of a haptic lead (asynchrony > 0) [s],
          0.050 after the paper's ref. [7]; Di Luca & Mahnan (WHC 2019) report leads noticed
          from ~0.015 s, used as the sensitivity variant in :data:`COMPROMISE_MODELS`.
      async_lag_threshold_s: detection threshold of a haptic lag (asynchrony < 0) [s],
          0.050 (Di Luca & Mahnan, WHC 2019).
      distance_jnd_m: distance JND for the extra approach travel [m], 0.11 × 0.10 m
          (van Beek et al. 2014 Weber fraction × the paper's approach distance).
      force_weber_fraction: force JND as a fraction of the felt force [1], 0.07 (Jones 1989).
      min_reference_force_n: floor of the reference force of a model jump [N], 1.0.
      w_async, w_dist, w_jump: weights of the three terms [1], all 1.
    """

    async_lead_threshold_s: float = 0.050
    async_lag_threshold_s: float = 0.050
    distance_jnd_m: float = 0.11 * 0.10
    force_weber_fraction: float = 0.07
    min_reference_force_n: float = 1.0
    w_async: float = 1.0
    w_dist: float = 1.0
    w_jump: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            weight = f.name.startswith("w_")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                math.isfinite(value) and (value >= 0.0 if weight else value > 0.0)
            ):
                bound = ">= 0" if weight else "> 0"
                raise ValueError(f"{f.name} must be a finite number {bound}, got {value!r}")


DEFAULT_COST_MODEL = PerceptualCostModel()

COMPROMISE_MODELS: dict[str, PerceptualCostModel] = {
    "lead threshold 50 ms (ref. [7])": DEFAULT_COST_MODEL,
    "lead threshold 15 ms (Di Luca & Mahnan 2019)": replace(
        DEFAULT_COST_MODEL, async_lead_threshold_s=0.015
    ),
}
"""Default model and its sensitivity variant, as reported side by side."""

_COST_INPUTS = ("asynchrony_s", "shift_at_contact_m", "model_jump_n", "peak_master_force_n")
_GROUPS = ("delay_s", "velocity_m_per_s", "limit_m")
_NEEDED = (*_GROUPS, *_COST_INPUTS)


def model_parameters(model: PerceptualCostModel = DEFAULT_COST_MODEL) -> pd.DataFrame:
    """The model's constants as a table: ``name``, ``value``, ``unit``, ``source``."""
    return pd.DataFrame.from_records(
        [{"name": name, "value": value, "unit": _SOURCES[name][0], "source": _SOURCES[name][1]}
         for name, value in asdict(model).items()]
    )


def trial_costs(
    df_a: pd.DataFrame, model: PerceptualCostModel = DEFAULT_COST_MODEL
) -> pd.DataFrame:
    """``df_a`` with the cost terms added: ``cost_async``, ``cost_dist``, ``cost_jump``,
    ``cost`` (dimensionless, threshold units). Needs the Experiment-A metric columns
    ``asynchrony_s``, ``shift_at_contact_m``, ``model_jump_n`` and ``peak_master_force_n``
    (any trial table with them works, e.g. Experiment B's rounds).
    """
    missing = [c for c in _COST_INPUTS if c not in df_a.columns]
    if missing:
        raise ValueError(f"Experiment-A trials lack column(s) {missing}")
    a = df_a["asynchrony_s"].astype(float)
    threshold = np.where(a > 0.0, model.async_lead_threshold_s, model.async_lag_threshold_s)
    reference = df_a["peak_master_force_n"].astype(float).clip(lower=model.min_reference_force_n)
    out = df_a.copy()
    out["cost_async"] = model.w_async * (a.abs() - threshold).clip(lower=0.0) / threshold
    out["cost_dist"] = (
        model.w_dist * df_a["shift_at_contact_m"].astype(float).abs() / model.distance_jnd_m
    )
    out["cost_jump"] = (
        model.w_jump
        * df_a["model_jump_n"].astype(float).abs()
        / (model.force_weber_fraction * reference)
    )
    out["cost"] = out["cost_async"] + out["cost_dist"] + out["cost_jump"]
    return out


def cost_curves(
    df_a: pd.DataFrame, model: PerceptualCostModel = DEFAULT_COST_MODEL
) -> pd.DataFrame:
    """Mean cost (and terms) per delay and limit, averaged over velocities equally.

    Columns: ``delay_s``, ``limit_m``, ``cost``, ``cost_async``, ``cost_dist``,
    ``cost_jump``, ``n_velocities``.
    """
    terms = ["cost", "cost_async", "cost_dist", "cost_jump"]
    missing = [c for c in _NEEDED if c not in df_a.columns]
    if missing:
        raise ValueError(f"Experiment-A trials lack column(s) {missing}")
    if "method" in df_a.columns and df_a.loc[df_a["limit_m"] > 0.0, "method"].nunique() > 1:
        raise ValueError("the trials hold more than one MDT method; compare one at a time "
                         "(mdteleop.experiments.stats.pair_rows)")
    costs = trial_costs(df_a, model)
    cells = costs.groupby(["delay_s", "limit_m", "velocity_m_per_s"], sort=True)
    per_velocity = cells[terms].mean()
    curves = per_velocity.groupby(["delay_s", "limit_m"], sort=True).agg(
        **{t: (t, "mean") for t in terms}, n_velocities=("cost", "size")
    )
    return curves.reset_index()


def predict_compromise(
    df_a: pd.DataFrame, model: PerceptualCostModel = DEFAULT_COST_MODEL
) -> pd.DataFrame:
    """Best shift limit per delay: ``delay_s``, ``predicted_limit_m``, ``cost``,
    ``paper_limit_m`` (the paper's compromise for that delay, NaN if it has none) and
    ``at_largest_limit`` (the best is the largest limit run: the cost may fall further
    beyond it, so the prediction is a lower bound)."""
    return best_limits(cost_curves(df_a, model))


def best_limits(curves: pd.DataFrame) -> pd.DataFrame:
    """:func:`predict_compromise` from the model's :func:`cost_curves` of the trials, for a
    caller that shows the curves too (they are the expensive part, computed once)."""
    rows = []
    for delay, curve in curves.groupby("delay_s", sort=True):
        best = curve.sort_values(["cost", "limit_m"], kind="mergesort").iloc[0]
        largest = float(curve["limit_m"].max())
        rows.append({"delay_s": delay, "predicted_limit_m": float(best["limit_m"]),
                     "cost": float(best["cost"]),
                     "paper_limit_m": _paper_limit(delay),
                     "at_largest_limit": bool(len(curve) > 1 and float(best["limit_m"]) >= largest)})
    return pd.DataFrame.from_records(rows)


def compromise_table(
    df_a: pd.DataFrame, models: Mapping[str, PerceptualCostModel] | None = None, *,
    predictions: Mapping[str, pd.DataFrame] | None = None,
) -> pd.DataFrame:
    """Predicted limit per delay for each named model, next to the paper's 2/3/5 cm.

    Columns: ``delay_s``, ``paper_limit_m``, then ``predicted_limit_m[<name>]`` per model
    (default: :data:`COMPROMISE_MODELS`), then ``at_largest_limit[<name>]`` per model.
    ``predictions``: model name -> :func:`predict_compromise` of ``df_a`` and that model,
    for the models a caller has predicted already (the others are predicted here).
    """
    predictions = {} if predictions is None else predictions
    models = COMPROMISE_MODELS if models is None else models
    if not models:
        raise ValueError("models must name at least one PerceptualCostModel")
    table = None
    edges: dict[str, np.ndarray] = {}
    for name, model in models.items():
        if not isinstance(model, PerceptualCostModel):
            raise ValueError(f"model {name!r} must be a PerceptualCostModel, got {model!r}")
        prediction = (predictions[name] if name in predictions
                      else predict_compromise(df_a, model))
        if table is None:
            table = prediction[["delay_s", "paper_limit_m"]].copy()
        table[f"predicted_limit_m[{name}]"] = prediction["predicted_limit_m"].to_numpy()
        edges[f"at_largest_limit[{name}]"] = prediction["at_largest_limit"].to_numpy()
    for column, values in edges.items():
        table[column] = values
    return table


def _paper_limit(delay_s: float) -> float:
    limit = for_delay(PAPER_COMPROMISE_LIMITS_M, delay_s)
    return math.nan if limit is None else limit


RATING_LABELS: dict[int, str] = {
    1: "completely distorted (unnatural)",
    2: "disturbing",
    3: "slightly disturbing",
    4: "perceptible degradation",
    5: "no difference with the reference case (natural)",
}
"""The paper's five naturalness labels (§4.1.1)."""

RATING_COST_EDGES: tuple[float, ...] = (0.5, 2.0, 4.0, 8.0)
"""Cost [threshold units] at which the simulated rating drops below 5, 4, 3 and 2."""


def rating_from_cost(cost: float) -> int:
    """The simulated operator's 1-5 naturalness rating of a round with perceptual ``cost``
    (threshold units, :func:`trial_costs`): 5 below half a threshold (nothing noticed), then
    one step down per doubling of the cost from 2 thresholds (4: below 2, 3: below 4, 2: below
    8, 1 beyond); NaN (no contact) rates 1. A modelling choice, not a measurement: it maps the
    JND scale to the paper's labels (:data:`RATING_LABELS`) monotonically: a lower cost never
    rates worse."""
    if not math.isfinite(cost):
        return 1
    return 5 - sum(1 for edge in RATING_COST_EDGES if cost >= edge)
