"""Condition generators for the paper's experiments (paper §4, SPEC §7).

Both generators return a list of flat condition dicts for
:func:`mdteleop.experiments.sweep.run_sweep`, in the order a subject would run them.
All quantities are SI (``delay_s`` [s] round-trip delay, ``velocity_m_per_s`` [m/s],
``limit_m`` [m] shift limit, ``*_n_per_m`` [N/m]). Every default is the paper's value and
every one can be overridden by an argument; ``extra`` fields (e.g. jitter, loss, k_init
policy; JSON scalars) are merged into every condition unchanged.

Methods. ``methods`` selects any of :data:`mdteleop.config.METHODS`: ``mmt``, ``mdt`` (the
paper's: shift over T̂d) and ``mdt-dt`` (mdteleop's extension: over T̂d + Δt + margin); the
default :data:`PAPER_METHODS` is the paper's comparison, :data:`EXTENDED_METHODS` adds the
extension beside it.

Seeds. Each condition's ``seed`` is :func:`~mdteleop.experiments.sweep.trial_seed` of the
base seed and the condition's *identity* (:func:`seed_identity`): every field except the
order fields (``session``, ``round``) and the fields derived from seeds (``seed``,
``subject_seed``, the stiffness draws). A trial's seed therefore does not change when the
randomized order, the list position, the executor, the number of workers or the set of
methods run beside it changes, and an extra field (e.g. a jitter value) gives a new,
independent seed.

Randomized order. As in the paper, the presentation order is random per simulated
subject/session, seeded from the base seed; it is recorded in ``session`` and ``round``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mdteleop.config import METHODS

from .sweep import trial_seed

__all__ = [
    "EXTENDED_METHODS",
    "PAPER_METHODS",
    "A_DELAYS_S",
    "A_LIMITS_M",
    "A_VELOCITIES_M_PER_S",
    "B_DELAYS_S",
    "B_LIMITS_M",
    "B_STIFFNESSES_N_PER_M",
    "N_LIVER_AREAS",
    "ORDER_FIELDS",
    "experiment_a_conditions",
    "experiment_b_conditions",
    "method_for_limit",
    "normalize_methods",
    "seed_identity",
]

# Experiment A (paper §4.1.1)
A_DELAYS_S: tuple[float, ...] = (0.05, 0.2, 0.4)
"""Round-trip delays Td of Experiment A [s]: 50, 200, 400 ms."""
A_VELOCITIES_M_PER_S: tuple[float, ...] = (0.05, 0.10, 0.20, 0.35)
"""Target approach velocities of Experiment A [m/s]: 5, 10, 20, 35 cm/s."""
A_LIMITS_M: tuple[float, ...] = (0.0, 0.02, 0.03, 0.05, 0.08, 0.12)
"""Shift limits x_limit of Experiment A [m]: 0 (MMT), 2, 3, 5, 8, 12 cm."""

# Experiment B (paper §4.2.1)
B_DELAYS_S: tuple[float, ...] = (0.05, 0.2, 0.4, 1.0)
"""Round-trip delays Td of Experiment B [s]: 50, 200, 400, 1000 ms."""
B_LIMITS_M: tuple[float, ...] = (0.02, 0.03, 0.05, 0.05)
"""MDT shift limit per Experiment-B delay [m]: the compromise of Experiment A (2/3/5/5 cm)."""
B_STIFFNESSES_N_PER_M: tuple[float, ...] = (100.0, 500.0, 2500.0)
"""Liver area stiffnesses [N/m]: soft 1, medium 5, hard 25 N/cm."""
N_LIVER_AREAS = 3
"""The artificial liver is divided into three areas of equal size."""

PAPER_METHODS: tuple[str, ...] = ("mmt", "mdt")
"""The paper's comparison: MMT and its MDT, which shifts over T̂d (§3.1, §4)."""
EXTENDED_METHODS: tuple[str, ...] = METHODS
"""The paper's methods and mdteleop's extension ``mdt-dt`` (T̂d + Δt + margin) beside them."""

ORDER_FIELDS = ("session", "round")
"""Fields that record presentation order; they do not enter a trial's seed."""
_DERIVED_FIELDS = ("seed", "subject_seed")


def method_for_limit(limit_m: float, mdt_method: str = "mdt") -> str:
    """``'mmt'`` for a zero shift limit (the original MMT), ``mdt_method`` otherwise."""
    return "mmt" if limit_m == 0.0 else mdt_method


def normalize_methods(methods: Any) -> tuple[str, ...]:
    """``methods`` as a tuple in the order of :data:`~mdteleop.config.METHODS`; ValueError
    naming an unknown, repeated or missing method."""
    if isinstance(methods, str) or not isinstance(methods, Sequence) or not methods:
        raise ValueError(f"methods must be a non-empty list of {', '.join(METHODS)}, got {methods!r}")
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"method {m!r} is not one of {', '.join(METHODS)}")
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods contains duplicates: {list(methods)!r}")
    return tuple(m for m in METHODS if m in methods)


def seed_identity(condition: Mapping[str, Any]) -> dict[str, Any]:
    """The fields a condition's seed derives from.

    Every field except the order fields and those derived from seeds. The method enters as
    the two fields it was before ``mdt-dt`` existed (``method`` 'mmt' or 'mdt', and
    ``include_dt``, the flag that made MDT compensate T̂d + Δt, on by default): 'mdt-dt' as
    ('mdt', True), 'mdt' as ('mdt', False), 'mmt' as ('mmt', True); the default scene
    'measured' is left out, as it was not a field then. So every trial keeps the seed, and
    thereby the numbers, of the same trial run by earlier versions: MMT those of their
    default runs, MDT-DT those of their default MDT, MDT those of their ``--no-dt`` MDT.
    """
    skip = set(ORDER_FIELDS) | set(_DERIVED_FIELDS)
    identity = {k: v for k, v in condition.items() if k not in skip}
    method = identity.get("method")
    if method in METHODS:
        identity["method"] = "mmt" if method == "mmt" else "mdt"
        identity["include_dt"] = method != "mdt"
    if identity.get("scene") == "measured":
        del identity["scene"]
    return identity


# --------------------------------------------------------------------------- validation


def _count(value: Any, name: str) -> int:
    integer = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not integer or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


def _floats(values: Any, name: str, *, positive: bool, unique: bool = True) -> tuple[float, ...]:
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
        raise ValueError(f"{name} must be a non-empty list of numbers, got {values!r}")
    out = []
    for value in values:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
            raise ValueError(f"{name} must contain numbers, got {value!r}")
        value = float(value)
        if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
            bound = "> 0" if positive else ">= 0"
            raise ValueError(f"{name} values must be finite and {bound}, got {value!r}")
        out.append(value)
    if unique and len(set(out)) != len(out):
        raise ValueError(f"{name} contains duplicates: {list(out)!r}")
    return tuple(out)


def _extra(extra: Mapping[str, Any] | None, reserved: set[str]) -> dict[str, Any]:
    if extra is None:
        return {}
    if not isinstance(extra, Mapping):
        raise ValueError(f"extra must be a dict of JSON scalars, got {type(extra).__name__}")
    out = {}
    for key, value in extra.items():
        if not isinstance(key, str):
            raise ValueError(f"extra keys must be str, got {key!r}")
        if key in reserved:
            raise ValueError(
                f"extra field {key!r} clashes with a protocol field; use its argument"
            )
        if isinstance(value, np.generic):
            value = value.item()
        if value is not None and not isinstance(value, (bool, int, float, str)):
            raise ValueError(
                f"extra field {key!r} must be a str, int, float, bool or None, got {value!r}"
            )
        out[key] = value
    return out


def _seeded(base_seed: int, condition: dict) -> dict:
    """Set ``condition['seed']`` from the base seed and the condition's identity.

    Call before adding fields drawn from the seed (they are not part of the identity).
    """
    condition["seed"] = trial_seed(base_seed, seed_identity(condition))
    return condition


# --------------------------------------------------------------------------- experiment A


def experiment_a_conditions(
    repetitions: int = 1,
    *,
    base_seed: int = 0,
    delays_s: Sequence[float] = A_DELAYS_S,
    velocities_m_per_s: Sequence[float] = A_VELOCITIES_M_PER_S,
    limits_m: Sequence[float] = A_LIMITS_M,
    methods: Sequence[str] = PAPER_METHODS,
    extra: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Conditions of Experiment A: approach-press-release trials (paper §4.1.1).

    ``repetitions`` simulated subjects each run one session per delay (in the order of
    ``delays_s``); a session holds one round per (velocity, limit, method), 4 × 6 = 24 with
    the defaults, in an order drawn at random per subject and session, as in the paper.
    ``limit_m == 0`` is the original MMT (``method='mmt'``, run when ``methods`` holds it);
    every other limit runs once per MDT method of ``methods`` (default the paper's ``mdt``;
    with :data:`EXTENDED_METHODS` also ``mdt-dt``: 4 × (1 + 5 × 2) = 44 rounds).

    Fields: ``experiment='A'``, ``method``, ``delay_s`` [s], ``velocity_m_per_s`` [m/s],
    ``limit_m`` [m], ``repetition`` and ``subject`` (the same index: one simulated subject
    per repetition, as each of the paper's subjects ran each condition once),
    ``subject_seed`` (for per-subject operator traits), ``session`` (index of the delay
    session), ``round`` (position within the session), ``seed``, plus ``extra``.
    The paper's 10 cm start height is left to the trial function's default.
    """
    n = _count(repetitions, "repetitions")
    delays = _floats(delays_s, "delays_s", positive=True)
    velocities = _floats(velocities_m_per_s, "velocities_m_per_s", positive=True)
    limits = _floats(limits_m, "limits_m", positive=False)
    chosen = normalize_methods(methods)
    shifting = [m for m in chosen if m != "mmt"]
    if 0.0 in limits and "mmt" not in chosen:
        raise ValueError("the shift limit 0 is MMT: add mmt to the methods or drop 0 from the limits")
    if any(x > 0.0 for x in limits) and not shifting:
        raise ValueError(f"the methods ({', '.join(chosen)}) have no MDT method for the non-zero limits")
    fields = {"experiment", "method", "delay_s", "velocity_m_per_s", "limit_m", "repetition",
              "subject", "subject_seed", "session", "round", "seed"}
    extras = _extra(extra, fields)
    rounds = [(v, x, m) for v in velocities for x in limits
              for m in (("mmt",) if x == 0.0 else shifting)]
    conditions = []
    for rep in range(n):
        subject_seed = trial_seed(base_seed, "A", "subject", rep)
        for session, delay in enumerate(delays):
            order_rng = np.random.default_rng(trial_seed(base_seed, "A", "order", rep, delay))
            for rnd, index in enumerate(order_rng.permutation(len(rounds))):
                velocity, limit, method = rounds[index]
                condition = {
                    "experiment": "A",
                    "method": method,
                    "delay_s": delay,
                    "velocity_m_per_s": velocity,
                    "limit_m": limit,
                    "repetition": rep,
                    "subject": rep,
                    "subject_seed": subject_seed,
                    "session": session,
                    "round": rnd,
                    **extras,
                }
                conditions.append(_seeded(base_seed, condition))
    return conditions


# --------------------------------------------------------------------------- experiment B


def _area_keys(prefix: str, n_areas: int) -> list[str]:
    return [f"{prefix}_area{i}_n_per_m" for i in range(n_areas)]


def experiment_b_conditions(
    subjects: int = 17,
    *,
    base_seed: int = 0,
    delays_s: Sequence[float] = B_DELAYS_S,
    limits_m: Sequence[float] = B_LIMITS_M,
    repetitions: int = 2,
    stiffnesses_n_per_m: Sequence[float] = B_STIFFNESSES_N_PER_M,
    n_areas: int = N_LIVER_AREAS,
    stiffness_draw: str = "independent",
    methods: Sequence[str] = PAPER_METHODS,
    extra: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Conditions of Experiment B: the liver task, MMT vs MDT (paper §4.2.1).

    Each simulated subject performs the sessions of all delays ``repetitions`` times
    (the paper's "(4 sessions × 2 rounds) × 2 = 16 rounds"): in each pass the delays come
    in a random order, and each session holds one round per method of ``methods`` (default
    the paper's: an MMT round, ``limit_m = 0``, and an MDT round, ``limit_m`` = the delay's
    entry of ``limits_m``, default 2/3/5/5 cm; with ``mdt-dt`` a third round at the same
    limit) in a random order. Orders are drawn per subject from the base seed.

    Per round the generator draws, from ``stiffnesses_n_per_m`` (default 1, 5, 25 N/cm),
    the true stiffness of every area (``stiffness_draw='independent'``: each area
    uniformly and independently; ``'permutation'``: the set shuffled over the areas, needs
    as many values as areas) and the initial stiffness ``k_init`` rendered before a
    measurement arrives (each area independently, as the paper states). The draws are
    recorded as ``stiffness_area{i}_n_per_m`` and ``k_init_area{i}_n_per_m`` [N/m]; they
    come from the trial's seed, so they are part of neither the identity nor the seed.

    Fields: ``experiment='B'``, ``method``, ``delay_s`` [s], ``limit_m`` [m], ``subject``,
    ``subject_seed``, ``repetition`` (pass index), ``session`` (0 .. repetitions·delays-1),
    ``round`` (0 .. len(methods)·sessions-1), ``n_areas``, ``seed``, the draws, plus ``extra``.
    """
    n_subjects = _count(subjects, "subjects")
    n_passes = _count(repetitions, "repetitions")
    n_area = _count(n_areas, "n_areas")
    delays = _floats(delays_s, "delays_s", positive=True)
    limits = _floats(limits_m, "limits_m", positive=True, unique=False)
    if len(limits) != len(delays):
        raise ValueError(
            f"limits_m needs one MDT limit per delay ({len(delays)}), got {list(limits_m)!r}"
        )
    stiffnesses = _floats(stiffnesses_n_per_m, "stiffnesses_n_per_m", positive=True)
    chosen = normalize_methods(methods)
    if stiffness_draw not in ("independent", "permutation"):
        raise ValueError(
            f"stiffness_draw must be 'independent' or 'permutation', got {stiffness_draw!r}"
        )
    if stiffness_draw == "permutation" and len(stiffnesses) != n_area:
        raise ValueError(
            f"stiffness_draw='permutation' needs {n_area} stiffnesses, got {list(stiffnesses)!r}"
        )
    true_keys = _area_keys("stiffness", n_area)
    init_keys = _area_keys("k_init", n_area)
    fields = {"experiment", "method", "delay_s", "limit_m", "subject", "subject_seed",
              "repetition", "session", "round", "n_areas", "seed", *true_keys, *init_keys}
    extras = _extra(extra, fields)
    conditions = []
    for subject in range(n_subjects):
        subject_seed = trial_seed(base_seed, "B", "subject", subject)
        order_rng = np.random.default_rng(trial_seed(base_seed, "B", "order", subject))
        session = 0
        rnd = 0
        for rep in range(n_passes):
            for d in order_rng.permutation(len(delays)):
                session_rounds = [(m, 0.0 if m == "mmt" else limits[d]) for m in chosen]
                for m in order_rng.permutation(len(session_rounds)):
                    method, limit = session_rounds[m]
                    condition = {
                        "experiment": "B",
                        "method": method,
                        "delay_s": delays[d],
                        "limit_m": limit,
                        "subject": subject,
                        "subject_seed": subject_seed,
                        "repetition": rep,
                        "session": session,
                        "round": rnd,
                        "n_areas": n_area,
                        **extras,
                    }
                    _seeded(base_seed, condition)
                    draw_rng = np.random.default_rng(trial_seed(condition["seed"], "liver"))
                    if stiffness_draw == "independent":
                        true_k = draw_rng.choice(stiffnesses, size=n_area)
                    else:
                        true_k = draw_rng.permutation(stiffnesses)
                    k_init = draw_rng.choice(stiffnesses, size=n_area)
                    condition.update(zip(true_keys, map(float, true_k)))
                    condition.update(zip(init_keys, map(float, k_init)))
                    conditions.append(condition)
                    rnd += 1
                session += 1
    return conditions

