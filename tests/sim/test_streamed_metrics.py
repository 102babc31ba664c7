"""The metrics the compiled loop streams (``metrics.summary_tick``) equal the metrics of the
recorded columns (``metrics.compute_metrics``, the path of the real-time OP and the Python
driver), bit for bit, and a trial run without recording has the same metrics."""

import json

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.sim import metrics as SM
from mdteleop.sim import runner as R

SCENARIOS = {
    "default": {},
    "mmt": {"seed": 3, "op": {"method": "mmt"}},
    "mdt_dt_virtual_fast": {"seed": 4, "op": {"method": "mdt-dt"}, "world": {"scene": "virtual"},
                            "operator": {"velocity_m_per_s": 0.35}},
    "jitter_reorder_loss_duplicate": {"seed": 6, "network": {"delay_s": 0.4, "jitter_s": 0.01, "reorder": True,
                                                             "loss": 0.05, "duplicate": 0.05}},
    "bursty_loss": {"seed": 7, "network": {"delay_s": 1.0, "loss": 0.1, "burst": True}},
    "liver": {"seed": 8, "world": {"stiffness_n_per_m": [100.0, 2500.0, 500.0]},
              "operator": {"task": "liver"}},
    "hunt_crossley_damped": {"seed": 9, "world": {"contact_model": "hunt-crossley"},
                             "op": {"damping_n_s_per_m": 2.0, "limit_m": 0.12}},
    "no_contact": {"seed": 10, "max_duration_s": 0.4},
    "one_tick": {"seed": 11, "max_duration_s": 0.001},
    "stiff_prior_high_force": {"seed": 12, "op": {"k_init_n_per_m": 20000.0},
                               "operator": {"f_target_n": 8.0, "velocity_m_per_s": 0.5}},
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_streamed_metrics_equal_recorded_columns(name):
    sc = Scenario.model_validate(SCENARIOS[name])
    res = R.run_trial(sc, record=True)
    assert res.rec.shape[0] == round(res.metrics["duration_s"] / sc.dt_s)
    from_columns = SM.compute_metrics(res, res.rec)
    assert json.dumps(res.metrics, sort_keys=True) == json.dumps(from_columns, sort_keys=True)
    if name not in ("no_contact", "one_tick"):
        assert res.metrics["haptic_contact_time_s"] is not None  # the trial has a contact to measure
    unrecorded = R.run_trial(sc, record=False)
    assert unrecorded.rec.shape == (0, R.N_REC)
    assert json.dumps(unrecorded.metrics, sort_keys=True) == json.dumps(res.metrics, sort_keys=True)


def test_summary_maxima_propagate_nan_like_numpy():
    summ = SM.new_summary()
    values = [(1.0, 0.0, 0.0), (np.nan, 0.0, 0.0), (3.0, 0.0, 0.0)]
    for k, (fx, fy, fz) in enumerate(values):
        SM.summary_tick(summ, k, fx, fy, fz, 0.0, 0.0, fx, fx, 0.0, 0.0)
    assert np.isnan(summ[SM.S_JUMP_MAX]) and np.isnan(summ[SM.S_FM2_MAX]) and np.isnan(summ[SM.S_FE2_MAX])
    assert np.isnan(summ[SM.S_DF2_MAX])
    assert np.isnan(np.max([v[0] for v in values]))
