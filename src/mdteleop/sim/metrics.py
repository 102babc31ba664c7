"""Per-trial metrics (SPEC §6).

JSON keys are stable (other tools read them); values are SI (s, m, N, J). Contact
instants refer to the first touch of the trial.

Two ways in, one assembly:

* the simulator's compiled loop streams the reductions over the ticks into a small
  summary array as it runs (:func:`summary_tick`, layout ``S_*``), so a sweep's trial
  records no time series; :func:`metrics_from_summary` turns it into the metrics;
* a driver that records the time series anyway (the real-time OP, the Python driver
  with any remote world) passes its rows in the ``runner.R_*`` layout to
  :func:`compute_metrics`, which reduces the recorded columns.

Both reduce to the same quantities and share :func:`_assemble`; a test
(``tests/sim/test_streamed_metrics.py``) runs the compiled loop with ``record=True`` and
requires the streamed and the recorded-column metrics to be equal, bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mdteleop.sim import operator as O
from mdteleop.stations import top as TOPS

HAPTIC_THRESHOLD_N = 0.02  # "rendered force > a small threshold" (SPEC §6)
FORCE_LIMIT_N = 4.0  # Experiment B's force limit (paper §4.2)
TIME_LIMIT_S = 15.0  # Experiment B's time limit (paper §4.2)

# streamed summary of a trial (float64 array of S_LEN values)
S_I_HAPTIC = 0  # first tick with |F_m| > HAPTIC_THRESHOLD_N (-1: none)
S_I_VISUAL = 1  # first tick whose displayed frame shows contact (-1: none)
S_SIGMA_HAPTIC = 2  # shift sigma_act at S_I_HAPTIC [m]
S_JUMP_MAX = 3  # largest model-jump force [N]
S_DF2_MAX = 4  # largest |F_m(k) - F_m(k-1)|^2 [N^2]
S_FM2_MAX = 5  # largest |F_m|^2 [N^2]
S_FE2_MAX = 6  # largest |contact force|^2 [N^2]
S_PFX = 7  # 7..9 F_m of the previous tick [N]
S_LEN = 10


def new_summary() -> np.ndarray:
    s = np.zeros(S_LEN)
    s[S_I_HAPTIC] = -1.0
    s[S_I_VISUAL] = -1.0
    s[S_JUMP_MAX] = -math.inf
    s[S_FM2_MAX] = -math.inf
    s[S_FE2_MAX] = -math.inf
    return s


@njit(cache=True, error_model="numpy", inline="always")
def _nan_max(m: float, v: float) -> float:
    """max(m, v) with numpy's NaN propagation (``np.max`` of a column holding a NaN is NaN)."""
    if v > m or v != v:
        return v
    return m


@njit(cache=True, error_model="numpy", inline="always")
def summary_tick(summ: np.ndarray, k: int, fx: float, fy: float, fz: float, video_contact: float,
                 sigma_m: float, jump_n: float, fex: float, fey: float, fez: float) -> None:
    """Fold tick ``k``'s rendered force F_m [N], displayed contact flag, shift [m], model-jump
    force [N] and contact force [N] into the summary (what ``compute_metrics`` reduces from
    the recorded columns R_FM_NORM, R_VCONTACT, R_SIGMA, R_JUMP, R_FM_RATE, R_FE_NORM).

    Maxima of norms are kept as maxima of squared norms: ``sqrt`` is monotone and correctly
    rounded, so ``sqrt(max(s)) == max(sqrt(s))`` exactly and the root is taken once.
    """
    fm2 = fx * fx + fy * fy + fz * fz
    if summ[S_I_HAPTIC] < 0.0 and math.sqrt(fm2) > HAPTIC_THRESHOLD_N:
        summ[S_I_HAPTIC] = k
        summ[S_SIGMA_HAPTIC] = sigma_m
    if summ[S_I_VISUAL] < 0.0 and video_contact > 0.5:
        summ[S_I_VISUAL] = k
    summ[S_JUMP_MAX] = _nan_max(summ[S_JUMP_MAX], jump_n)
    summ[S_FM2_MAX] = _nan_max(summ[S_FM2_MAX], fm2)
    summ[S_FE2_MAX] = _nan_max(summ[S_FE2_MAX], fex * fex + fey * fey + fez * fez)
    if k > 0:
        df2 = (fx - summ[S_PFX]) ** 2 + (fy - summ[S_PFX + 1]) ** 2 + (fz - summ[S_PFX + 2]) ** 2
        summ[S_DF2_MAX] = _nan_max(summ[S_DF2_MAX], df2)
    summ[S_PFX], summ[S_PFX + 1], summ[S_PFX + 2] = fx, fy, fz


def _num(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def metrics_from_summary(res, summ: np.ndarray, n_ticks: int, energy_j: float) -> dict:
    """Metrics of a trial of ``n_ticks`` ticks from its streamed summary and the OP's final
    passivity-observer energy [J]."""
    dt = res.scenario.dt_s
    s = summ.tolist()  # Python floats: the same values, without numpy's per-index cost
    ih, iv = int(s[S_I_HAPTIC]), int(s[S_I_VISUAL])
    if n_ticks == 0:
        return _assemble(res, math.nan, math.nan, None, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return _assemble(res, ih * dt if ih >= 0 else math.nan, iv * dt if iv >= 0 else math.nan,
                     s[S_SIGMA_HAPTIC] if ih >= 0 else None,
                     s[S_JUMP_MAX], math.sqrt(s[S_DF2_MAX]) / dt,
                     math.sqrt(s[S_FM2_MAX]), math.sqrt(s[S_FE2_MAX]),
                     float(energy_j), float((n_ticks - 1) * dt + dt))


def _first(mask: np.ndarray) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else -1


def compute_metrics(res, rec: np.ndarray) -> dict:
    """Metrics of a trial from its recorded rows (``runner.R_*`` columns)."""
    from mdteleop.sim import runner as R

    t = rec[:, R.R_T]
    dt = res.scenario.dt_s
    fm = rec[:, R.R_FM_NORM]
    fe = rec[:, R.R_FE_NORM]
    ih = _first(fm > HAPTIC_THRESHOLD_N)
    iv = _first(rec[:, R.R_VCONTACT] > 0.5)
    rate = rec[:, R.R_FM_RATE]
    return _assemble(res, t[ih] if ih >= 0 else math.nan, t[iv] if iv >= 0 else math.nan,
                     _num(rec[ih, R.R_SIGMA]) if ih >= 0 else None,
                     float(rec[:, R.R_JUMP].max()) if len(rec) else 0.0,
                     float(rate.max()) if rate.size else 0.0,
                     float(fm.max()) if fm.size else 0.0,
                     float(fe.max()) if fe.size else 0.0,
                     float(rec[-1, R.R_ENERGY]) if len(rec) else 0.0,
                     float(t[-1] + dt) if len(t) else 0.0)


def _assemble(res, th: float, tv: float, shift: float | None, jump: float, rate_max: float,
              peak_m: float, peak_e: float, energy: float, duration: float) -> dict:
    """The metrics dict from the trial's reductions over the ticks and its per-trial data."""
    # the few cells and touches as Python floats at once: indexing numpy per value costs more
    # than the arithmetic (the same IEEE operations, so the same values)
    est = {}
    est_t = {}
    for c, cell in enumerate(res.top_cells.tolist()):
        if cell[TOPS.CELL_MEASURED] != 0.0:
            est[str(c)] = cell[TOPS.CELL_K_SENT]
            est_t[str(c)] = cell[TOPS.CELL_EST_TIME]
    touches = res.touches.tolist()
    true_k = res.true_k.tolist()
    errors = sum(1 for touch, k in zip(touches, true_k)
                 if not math.isfinite(touch[O.TR_K_IDENTIFIED]) or abs(touch[O.TR_K_IDENTIFIED] - k) > 1e-6 * k)
    done = math.isfinite(res.operator_done_s)
    task_time = res.operator_done_s - res.scenario.operator.idle_s if done else math.nan
    m = {
        "haptic_contact_time_s": _num(th),
        "visual_contact_time_s": _num(tv),
        "asynchrony_s": _num(tv - th),
        "shift_at_contact_m": _num(shift) if shift is not None else None,
        "model_jump_n": jump,
        "max_force_rate_n_per_s": rate_max,
        "peak_master_force_n": peak_m,
        "peak_contact_force_n": peak_e,
        "stiffness_estimate_n_per_m": est,
        "estimation_time_s": est_t,
        "rendering_energy_j": energy,
        "packets": res.packets,
        "task_time_s": _num(task_time),
        "force_error": bool(peak_m > FORCE_LIMIT_N),
        "time_error": bool((not done) or task_time > TIME_LIMIT_S),
        "stiffness_errors": errors,
        "touches": [
            {"true_k_n_per_m": k,
             "perceived_k_n_per_m": _num(touch[O.TR_K_PERCEIVED]),
             "identified_k_n_per_m": _num(touch[O.TR_K_IDENTIFIED]),
             "max_force_n": _num(touch[O.TR_F_MAX])}
            for touch, k in zip(touches, true_k)
        ],
        "duration_s": duration,
    }
    return m
