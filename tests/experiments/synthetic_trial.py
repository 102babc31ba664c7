"""TEST DOUBLE for the simulator's trial function: a deterministic synthetic trial.

Not a model of teleoperation: it only produces metric dicts with the right keys and
plausible magnitudes so the experiment machinery can be tested before the real
simulator exists. Everything is derived from ``cfg["seed"]``.

Test control (outside the condition, so trial ids stay stable across runs): when
``cfg["calls_dir"]`` is set, every call writes one file there (the tests count them), and
the files ``STOP_AFTER`` (an int K: the call raises once K calls were recorded) and
``SLEEP_S`` (seconds to sleep per call) in that directory change its behaviour.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import numpy as np

K_TRUE_N_PER_M = 2500.0
K_INIT_N_PER_M = 500.0
MEASURING_TIME_S = 0.05


class InjectedFailure(RuntimeError):
    """Raised by the double when ``STOP_AFTER`` says so."""


def _control(cfg: dict) -> None:
    calls_dir = cfg.get("calls_dir")
    if not calls_dir:
        return
    calls = Path(calls_dir)
    stop = calls / "STOP_AFTER"
    if stop.exists() and len(list(calls.glob("call-*"))) >= int(stop.read_text()):
        raise InjectedFailure(f"injected failure after {stop.read_text()} calls")
    sleep = calls / "SLEEP_S"
    if sleep.exists():
        time.sleep(float(sleep.read_text()))
    (calls / f"call-{cfg['seed']}-{uuid.uuid4().hex}").write_text("")


def _experiment_a(cfg: dict, rng: np.random.Generator) -> dict:
    delay = cfg["delay_s"]
    velocity = cfg["velocity_m_per_s"] * (1.0 + 0.1 * rng.standard_normal())
    full_shift = velocity * (delay + MEASURING_TIME_S)
    shift = min(full_shift, cfg["limit_m"])
    asynchrony = delay - shift / velocity + 0.002 * rng.standard_normal()
    uncompensated_s = max(0.0, delay + MEASURING_TIME_S - shift / velocity)
    jump = (K_TRUE_N_PER_M - K_INIT_N_PER_M) * velocity * min(uncompensated_s, 0.002)
    peak_master = 2.0 + 0.3 * rng.standard_normal() + jump
    return {
        "asynchrony_s": float(asynchrony),
        "shift_at_contact_m": float(shift),
        "model_jump_n": float(jump),
        "peak_master_force_n": float(peak_master),
        "peak_contact_force_n": float(peak_master * 1.05),
        "contact": True,
    }


def _experiment_b(cfg: dict, rng: np.random.Generator) -> dict:
    delay = cfg["delay_s"]
    mmt = cfg["method"] == "mmt"
    task_time = 9.0 + delay * (6.0 if mmt else 4.5) + rng.normal(0.0, 1.0)
    max_contact = 3.0 + delay * (1.8 if mmt else 0.7) + rng.normal(0.0, 0.8)
    max_master = max_contact * 1.02
    p_error = (0.05 + 0.3 * delay) if mmt else (0.03 + 0.15 * delay)
    stiffness_errors = int(rng.binomial(cfg.get("n_areas", 3), min(p_error, 1.0)))
    return {
        "task_time_s": float(task_time),
        "max_contact_force_n": float(max_contact),
        "peak_master_force_n": float(max_master),
        "force_error": bool(max_master > 4.0),
        "stiffness_errors": stiffness_errors,
        "time_error": bool(task_time > 15.0),
    }


def synthetic_trial(cfg: dict) -> dict:
    """Deterministic metrics for an Experiment-A or -B condition (test double)."""
    _control(cfg)
    rng = np.random.default_rng(cfg["seed"])
    if cfg["experiment"] == "A":
        return _experiment_a(cfg, rng)
    if cfg["experiment"] == "B":
        return _experiment_b(cfg, rng)
    raise ValueError(f"unknown experiment {cfg['experiment']!r}")


def bad_result_trial(cfg: dict) -> dict:
    """Returns a non-scalar metric (the sweep must reject it)."""
    return {"trace": [1.0, 2.0]}


def failing_on_seed_trial(cfg: dict) -> dict:
    """Raises for the condition flagged ``poison=True``, else like :func:`synthetic_trial`."""
    if cfg.get("poison"):
        raise ValueError(f"poisoned condition with seed {cfg['seed']}")
    return synthetic_trial(cfg)


def sometimes_missing_trial(cfg: dict) -> dict:
    """Like :func:`synthetic_trial` but without contact (None metrics) for odd seeds."""
    metrics = synthetic_trial(cfg)
    if cfg["seed"] % 2:
        metrics.update(asynchrony_s=None, shift_at_contact_m=None, contact=None)
    return metrics


def wide_trial(cfg: dict) -> dict:
    """As many float metrics as a real trial returns (~130), from ``cfg["seed"]`` (the
    sweep's memory test: results of this size must not pile up in the parent)."""
    values = np.random.default_rng(cfg["seed"]).random(WIDE_METRICS)
    return {f"metric_{i:03d}": float(v) for i, v in enumerate(values)}


WIDE_METRICS = 130
