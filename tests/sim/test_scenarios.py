"""The paper's effects, emerging from the simulated system (camera at 1 kHz, so video
quantisation is at most 1 ms)."""

import json
import math

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.sim import runner as R
from mdteleop.sim.runner import run_trial

DT = 0.05  # measuring time Δt
MARGIN = 0.005  # detection margin added to Δt by default


def trial(method="mdt", delay=0.2, v=0.2, limit=0.12, k_init=500.0, k=2500.0, seed=0, **extra):
    d = {"seed": seed, "network": {"delay_s": delay}, "op": {"method": method, "limit_m": limit, "k_init_n_per_m": k_init},
         "world": {"fps": 1000.0, "stiffness_n_per_m": k}, "operator": {"velocity_m_per_s": v},
         "top": {"measuring_time_s": DT}}
    for path, val in extra.items():
        sect, key = path.split("__")
        d.setdefault(sect, {})[key] = val
    return run_trial(Scenario.model_validate(d))


@pytest.mark.parametrize("delay", [0.05, 0.2, 0.4])
def test_mmt_asynchrony_is_round_trip_delay(delay):
    m = trial("mmt", delay=delay).metrics
    assert abs(m["asynchrony_s"] - delay) < 0.006
    assert m["shift_at_contact_m"] == 0.0


@pytest.mark.parametrize("delay,v", [(0.05, 0.1), (0.2, 0.2), (0.4, 0.1)])
def test_mdt_dt_full_compensation_asynchrony_is_minus_dt(delay, v):
    m = trial("mdt-dt", delay=delay, v=v).metrics
    assert abs(m["asynchrony_s"] + DT) < 0.01  # -Δt (and the 5 ms margin)
    assert abs(m["shift_at_contact_m"] - v * (delay + DT + MARGIN)) < 0.002


def test_papers_mdt_is_synchronous_and_keeps_the_measuring_time_jump():
    """The paper's MDT (T̂d only) with a measured stiffness: contact felt when seen, but the
    stiffness arrives Δt later, so a model jump remains (the paper: Δt 'must be taken into
    account when the model-jump effect needs to be completely avoided', §3.1)."""
    m = trial("mdt").metrics
    assert abs(m["asynchrony_s"]) < 0.006
    assert abs(m["shift_at_contact_m"] - 0.2 * 0.2) < 0.001
    assert m["model_jump_n"] > 1.0
    assert trial("mdt-dt").metrics["model_jump_n"] < 0.1 * m["model_jump_n"]


def exp_a_trial(method, delay, v, limit=0.12, **extra):
    """The paper's Experiment-A scene: a virtual environment that reports its stiffness at
    contact (Δt = 0), the operator approaching straight from 10 cm at the target velocity."""
    return trial(method, delay=delay, v=v, limit=limit, world__scene="virtual", **extra)


@pytest.mark.parametrize("v", [0.05, 0.35])
def test_press_task_approaches_straight_from_the_start_at_the_target_velocity(v):
    """Experiment A (§4.1.1): the HIP starts 10 cm above the plane and moves toward it at the
    target velocity; no detour to a hover height at another speed first."""
    res = trial("mmt", v=v)
    rec, dt = res.rec, res.scenario.dt_s
    i0 = int(round(res.scenario.operator.idle_s / dt)) + 1
    ih = int(round(res.metrics["haptic_contact_time_s"] / dt))
    vz = np.diff(rec[i0:ih, R.R_XH + 2]) / dt  # the intended hand position's vertical speed
    np.testing.assert_allclose(vz, -v, rtol=1e-9)
    # it travels the whole 10 cm at that speed: contact after 0.1 m / v (+ the device's lag)
    assert (ih - i0) * dt == pytest.approx(0.1 / v, rel=0.05)


@pytest.mark.parametrize("v,delay", [(0.35, 0.05), (0.2, 0.2), (0.1, 0.4), (0.05, 0.2)])
def test_papers_mdt_at_experiment_a_points(v, delay):
    """§4.1: x_shift = ẋm·Td compensates fully: 1.75 cm at 35 cm/s and 50 ms, 4 cm at
    20 cm/s and 200 ms; with the stiffness known at contact the haptic contact is seen at
    once (asynchrony ≈ 0) and no model jump happens while the limit does not bind."""
    res = exp_a_trial("mdt", delay, v)
    m = res.metrics
    assert abs(m["shift_at_contact_m"] - v * delay) < 3e-4, m["shift_at_contact_m"]
    ih = int(round(m["haptic_contact_time_s"] / res.scenario.dt_s))
    lag = int(round(delay / res.scenario.dt_s))
    travel = res.rec[ih - lag, R.R_XM + 2] - res.rec[ih, R.R_XM + 2]  # Eq. 4 over T̂d = Td
    assert abs(m["shift_at_contact_m"] - travel) < 2e-5
    # camera at 1 kHz; at 5 cm/s the slave slows in the last millimetre (force cap of Eq. 2 and
    # contact damping while the master is not yet in contact), so the video shows it ~10 ms later
    slow = 0.015 if v < 0.1 else 0.006
    assert abs(m["asynchrony_s"]) < slow
    assert m["model_jump_n"] == 0.0
    assert m["estimation_time_s"]["0"] == 0.0  # reported at contact: Δt = 0
    # MMT in the same scene: haptic lead of Td and the prior's jump when the stiffness arrives
    mmt = exp_a_trial("mmt", delay, v).metrics
    assert abs(mmt["asynchrony_s"] - delay) < slow and mmt["model_jump_n"] > 1.0


@pytest.mark.parametrize("v,delay,limit", [(0.35, 0.4, 0.05), (0.2, 0.2, 0.03)])
def test_papers_mdt_with_a_binding_limit_in_the_virtual_scene(v, delay, limit):
    """x_act = min(x_shift, x_limit) (§4): the limit binds, the contact comes early by
    (v·Td − x_limit)/v and the prior is felt until the stiffness arrives."""
    m = exp_a_trial("mdt", delay, v, limit=limit).metrics
    assert math.isclose(m["shift_at_contact_m"], limit, rel_tol=1e-9)
    assert abs(m["asynchrony_s"] - (delay - limit / v)) < 0.008
    assert m["model_jump_n"] > 0.5


def test_mdt_dt_in_the_virtual_scene_adds_only_the_margin():
    """Δt = 0 when the stiffness is reported: mdt-dt shifts over T̂d + 5 ms."""
    m = exp_a_trial("mdt-dt", 0.2, 0.2).metrics
    assert abs(m["shift_at_contact_m"] - 0.2 * (0.2 + MARGIN)) < 3e-4
    assert abs(m["asynchrony_s"] + MARGIN) < 0.003 and m["model_jump_n"] == 0.0


@pytest.mark.parametrize("delay,v,limit", [(0.4, 0.2, 0.03), (0.2, 0.35, 0.02), (0.4, 0.1, 0.02)])
def test_binding_limit_leaves_td_minus_limit_over_v(delay, v, limit):
    m = trial("mdt", delay=delay, v=v, limit=limit).metrics
    assert math.isclose(m["shift_at_contact_m"], limit, rel_tol=1e-9)
    assert abs(m["asynchrony_s"] - (delay - limit / v)) < 0.008


def test_model_jump_clear_for_mmt_and_absent_for_compensated_mdt():
    mmt = trial("mmt", k_init=500.0, k=2500.0).metrics
    mdt = trial("mdt-dt", k_init=500.0, k=2500.0).metrics
    assert mmt["model_jump_n"] > 3.0
    assert mdt["model_jump_n"] < 0.1 * mmt["model_jump_n"]
    # the prior matched: no jump for MMT either
    assert trial("mmt", k_init=2500.0, k=2500.0).metrics["model_jump_n"] < 0.3
    # MMT's jump is an active (energy-creating) event; MDT stays passive
    assert mmt["rendering_energy_j"] > 1e-3 and mdt["rendering_energy_j"] < 1e-4


def test_stiffness_estimated_after_measuring_time():
    m = trial("mdt-dt", k=500.0).metrics
    assert abs(m["stiffness_estimate_n_per_m"]["0"] - 500.0) / 500.0 < 0.05
    assert abs(m["estimation_time_s"]["0"] - DT) < 0.003


@pytest.mark.parametrize("model", ["kelvin-voigt", "hunt-crossley"])
@pytest.mark.parametrize("method", ["mmt", "mdt", "mdt-dt"])
def test_stiffness_sent_stays_right_over_seeds(method, model):
    """The value the OP ends up with is the true stiffness for every seed: the plane estimate's
    error (a few tenths of a mm) and the MDT slave resting at F_thresh after the press (a
    poorly excited re-contact) must not corrupt it."""
    for seed in range(16):
        m = trial(method, seed=seed, world__contact_model=model).metrics
        k = m["stiffness_estimate_n_per_m"]["0"]
        assert abs(k - 2500.0) / 2500.0 < 0.03, (seed, k)


@pytest.mark.parametrize("method", ["mmt", "mdt", "mdt-dt"])
def test_slave_force_follows_master_force_in_contact(method):
    res = trial(method, k_init=2500.0)
    rec = res.rec
    fm = np.linalg.norm(rec[:, R.R_FM:R.R_FM + 3], axis=1)
    fe = np.linalg.norm(rec[:, R.R_FE:R.R_FE + 3], axis=1)
    lag = int(round(res.scenario.network.forward_s / res.scenario.dt_s))
    # steady pressing phase: slave contact force = master force (delayed by T_f) + at most F_thresh
    press = np.flatnonzero(rec[:, R.R_PHASE] == 5)
    idx = press[press.size // 2: press.size - lag]
    err = fe[idx + lag] - fm[idx]
    f_thresh = res.scenario.top.f_thresh_n
    assert fm[idx].mean() > 1.0
    assert np.all(err > -0.3) and np.all(err < f_thresh + 0.3)


def test_same_seed_gives_byte_identical_json():
    sc = Scenario.model_validate({"seed": 11, "network": {"jitter_s": 0.003, "loss": 0.05}})
    a = json.dumps(run_trial(sc).metrics, sort_keys=True)
    b = json.dumps(run_trial(sc).metrics, sort_keys=True)
    c = json.dumps(run_trial(sc.model_copy(update={"seed": 12})).metrics, sort_keys=True)
    assert a == b and a != c


def test_liver_task_touches_three_areas_and_identifies_them():
    sc = Scenario.model_validate({"op": {"method": "mdt", "limit_m": 0.05, "k_init_n_per_m": [500.0, 500.0, 500.0]},
                                  "network": {"delay_s": 0.05},
                                  "world": {"stiffness_n_per_m": [100.0, 500.0, 2500.0]},
                                  "operator": {"task": "liver", "velocity_m_per_s": 0.1}})
    m = run_trial(sc).metrics
    assert len(m["touches"]) == 3
    assert [t["true_k_n_per_m"] for t in m["touches"]] == [100.0, 500.0, 2500.0]
    assert len(m["stiffness_estimate_n_per_m"]) == 3
    assert m["task_time_s"] is not None and m["task_time_s"] < 15.0
    assert m["stiffness_errors"] == 0
