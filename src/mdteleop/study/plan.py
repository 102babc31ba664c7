"""The seeded plan of one participant's study (paper §4.1.1, §4.2.1).

A plan is every round a participant will run, in order, written to ``plan.json`` before
the first round. It is built from the study's seed and the participant's *number* (their
position in ``participants.tsv``, 0-based), so the same seed and number always give the same
plan, and it reuses the condition generators of the simulated experiments
(:func:`~mdteleop.experiments.protocols.experiment_a_conditions`,
:func:`~mdteleop.experiments.protocols.experiment_b_conditions`) with the participant's
number as the simulated subject: participant *n*'s main rounds are the conditions (with
their seeds and liver draws) of simulated subject *n* of ``mdteleop experiment a|b --seed
SEED``; only their order differs, as follows.

Order. The sessions (one per delay; B: one per delay and pass) are counterbalanced across
participants with a balanced Latin square (Williams design, :func:`balanced_latin_square`):
participant *n* takes row ``n mod rows``; for an even number of delays (B: 4) the square has
4 rows, in which every delay appears once at every position and follows every other delay
once; for an odd number (A: 3) the square has 2 × 3 rows (the second half mirrors the first)
so that the first-order carry-over is balanced over 6 participants while every 3 consecutive
participants already see each delay once at each position. In B the second pass runs the
delays in the reverse of the first pass's order (positions balanced within a participant).
Rounds are shuffled within each session with a generator seeded by the seed, the number and
the session's delay (and pass), so the rounds' order does not depend on the session order.

Phases. A starts with a zero-delay reference round (MMT, 10 cm/s, the surface of the main
rounds: 25 N/cm under a 5 N/cm prior, which at zero delay is measured at once). B starts with
training rounds (MDT at 50 ms, liver draws from the seed) after which the correct stiffnesses
are shown; they are recorded but are not part of the analysis.

Shortened studies: ``rounds`` keeps the first N rounds of each session, ``sessions`` the
first N sessions (for pilots and tests; recorded in the plan).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from mdteleop.experiments.protocols import (
    A_DELAYS_S,
    B_DELAYS_S,
    B_LIMITS_M,
    B_STIFFNESSES_N_PER_M,
    N_LIVER_AREAS,
    experiment_a_conditions,
    experiment_b_conditions,
)
from mdteleop.experiments.sweep import trial_seed

__all__ = ["PLAN_FORMAT", "balanced_latin_square", "build_plan", "latin_row", "session_count"]

PLAN_FORMAT = 1
REFERENCE_VELOCITY_M_PER_S = 0.10  # [m/s] the zero-delay reference round of A
TRAINING_DELAY_S = 0.05  # [s] B's training rounds
TRAINING_ROUNDS = 2


def balanced_latin_square(n: int) -> list[list[int]]:
    """Williams design over ``n`` conditions: ``n`` rows for even ``n``, ``2n`` for odd ``n``.

    Row ``r`` of the first ``n``: ``[0, 1, n-1, 2, n-2, ...] + r (mod n)``; for odd ``n`` the
    rows ``n .. 2n-1`` are the first ``n`` reversed. Every column holds every condition once
    per ``n`` rows, and every ordered pair of distinct conditions is adjacent once (even ``n``)
    or twice (odd ``n``, over the ``2n`` rows)."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"a Latin square needs n >= 1 conditions, got {n!r}")
    base = [0]
    lo, hi = 1, n - 1
    while len(base) < n:
        base.append(lo)
        lo += 1
        if len(base) < n:
            base.append(hi)
            hi -= 1
    rows = [[(c + r) % n for c in base] for r in range(n)]
    if n % 2:
        rows += [list(reversed(row)) for row in rows]
    return rows


def latin_row(n_conditions: int, number: int) -> list[int]:
    """The session order (indices) of participant ``number`` (0-based)."""
    square = balanced_latin_square(n_conditions)
    return square[number % len(square)]


def session_count(experiment: str) -> int:
    return len(A_DELAYS_S) if experiment == "a" else 2 * len(B_DELAYS_S)


def _round_entry(cond: dict[str, Any], phase: str, session: int, rnd: int) -> dict[str, Any]:
    out = {k: v for k, v in cond.items() if k not in ("session", "round")}
    out.update(phase=phase, session=session, round=rnd)
    return out


def _reference_a(seed: int, number: int) -> dict[str, Any]:
    cond = experiment_a_conditions(1, base_seed=seed, delays_s=(A_DELAYS_S[0],),
                                   velocities_m_per_s=(REFERENCE_VELOCITY_M_PER_S,), limits_m=(0.0,),
                                   methods=("mmt",))[0]
    subject_seed = trial_seed(seed, "A", "subject", number)
    return {**cond, "delay_s": 0.0, "subject": number, "repetition": number, "subject_seed": subject_seed,
            "seed": trial_seed(seed, "A", "reference", number)}


def _training_b(seed: int, number: int) -> list[dict[str, Any]]:
    out = []
    for i in range(TRAINING_ROUNDS):
        s = trial_seed(seed, "B", "training", number, i)
        rng = np.random.default_rng(s)
        cond = {"experiment": "B", "method": "mdt", "delay_s": TRAINING_DELAY_S, "limit_m": B_LIMITS_M[0],
                "subject": number, "subject_seed": trial_seed(seed, "B", "subject", number), "repetition": 0,
                "n_areas": N_LIVER_AREAS, "seed": s}
        cond.update({f"stiffness_area{a}_n_per_m": float(k) for a, k in
                     enumerate(rng.choice(B_STIFFNESSES_N_PER_M, size=N_LIVER_AREAS))})
        cond.update({f"k_init_area{a}_n_per_m": float(k) for a, k in
                     enumerate(rng.choice(B_STIFFNESSES_N_PER_M, size=N_LIVER_AREAS))})
        out.append(cond)
    return out


def _subject_conditions(experiment: str, seed: int, number: int) -> list[dict[str, Any]]:
    """Simulated subject ``number``'s main conditions (of ``mdteleop experiment`` with ``seed``)."""
    if experiment == "a":
        conds = experiment_a_conditions(number + 1, base_seed=seed)
    else:
        conds = experiment_b_conditions(number + 1, base_seed=seed)
    return [c for c in conds if c["subject"] == number]


def build_plan(experiment: str, seed: int, number: int, participant: str, *, rounds: int | None = None,
               sessions: int | None = None) -> dict[str, Any]:
    """The plan of participant ``participant`` (number ``number``): ``{"rounds": [...], ...}``.

    Each round entry is a condition of the simulated experiments (SI fields: ``method``,
    ``delay_s``, ``limit_m``, ``velocity_m_per_s`` or the liver's ``stiffness_area{i}_n_per_m``
    and ``k_init_area{i}_n_per_m``, ``seed``, ``subject_seed``) plus ``phase`` (``reference``,
    ``training`` or ``main``), ``session`` (-1 before the main sessions) and ``round`` (within
    the session), ``index`` (position in the plan) and ``delay_index`` (the session's delay)."""
    if experiment not in ("a", "b"):
        raise ValueError(f"experiment must be a or b, got {experiment!r}")
    for name, v in (("rounds", rounds), ("sessions", sessions)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"--{name} must be a whole number >= 1, got {v!r}")
    conds = _subject_conditions(experiment, seed, number)
    delays: Sequence[float] = A_DELAYS_S if experiment == "a" else B_DELAYS_S
    row = latin_row(len(delays), number)
    blocks: list[tuple[int, int]] = [(0, d) for d in row]  # (pass, delay index)
    if experiment == "b":
        blocks += [(1, d) for d in reversed(row)]
    if sessions is not None:
        if sessions > len(blocks):
            raise ValueError(f"--sessions {sessions}: the protocol has {len(blocks)} sessions")
        blocks = blocks[:sessions]
    entries: list[dict[str, Any]] = []
    if experiment == "a":
        entries.append(_round_entry(_reference_a(seed, number), "reference", -1, 0))
    else:
        entries += [_round_entry(c, "training", -1, i) for i, c in enumerate(_training_b(seed, number))]
    for s, (rep, d) in enumerate(blocks):
        block = [c for c in conds if math.isclose(c["delay_s"], delays[d]) and (experiment == "a" or c["repetition"] == rep)]
        block.sort(key=lambda c: (c["method"], c.get("velocity_m_per_s", 0.0), c["limit_m"]))
        rng = np.random.default_rng(trial_seed(seed, experiment, "study-order", number, d, rep))
        order = rng.permutation(len(block))
        if rounds is not None:
            order = order[:rounds]
        for r, i in enumerate(order):
            e = _round_entry(block[int(i)], "main", s, r)
            e["delay_index"] = d
            e["pass"] = rep
            entries.append(e)
    for i, e in enumerate(entries):
        e["index"] = i
    return {"format": PLAN_FORMAT, "experiment": experiment, "participant_id": participant, "number": number,
            "seed": seed, "rounds_per_session": rounds, "sessions": sessions, "session_order": [d for _, d in blocks],
            "latin_square_row": number % len(balanced_latin_square(len(delays))), "rounds": entries}
