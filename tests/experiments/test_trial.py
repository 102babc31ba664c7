"""The experiments' trial functions against the real simulator (mdteleop.sim.runner)."""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor

import pandas as pd
import pytest

from mdteleop.experiments.protocols import experiment_a_conditions, experiment_b_conditions
from mdteleop.experiments.subjects import draw_subject, planned_velocity, round_velocity
from mdteleop.experiments.sweep import TrialError, run_sweep
from mdteleop.experiments.trial import (
    PACKET_FIELDS,
    STREAMS,
    flatten_metrics,
    run_condition,
    scenario_for,
    touch_areas,
    trial_a,
    trial_b,
)
from mdteleop.sim.runner import run_trial


def same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b and type(a) is type(b)


def a_condition(methods=("mmt", "mdt"), **extra):
    conds = experiment_a_conditions(1, base_seed=11, delays_s=[0.2], velocities_m_per_s=[0.2],
                                    limits_m=[0.0, 0.03], methods=methods, extra=extra or None)
    return {c["limit_m"]: c for c in conds}


def b_conditions(**kw):
    return experiment_b_conditions(1, base_seed=11, delays_s=[0.4], limits_m=[0.05],
                                   repetitions=1, **kw)


def test_trial_a_equals_run_trial_on_the_same_scenario():
    cfg = a_condition()[0.03]
    row = trial_a(dict(cfg))
    scenario, used = scenario_for(cfg)
    metrics = run_trial(scenario).metrics
    expected = {**flatten_metrics(metrics, 1, "press"), **used}
    assert set(row) == set(expected)
    assert all(same(row[k], expected[k]) for k in expected), [
        k for k in expected if not same(row[k], expected[k])]
    # and the values are the simulator's own
    assert row["asynchrony_s"] == metrics["asynchrony_s"]
    assert row["packets_commands_sent"] == metrics["packets"]["commands"]["sent"]
    assert row["max_contact_force_n"] == metrics["peak_contact_force_n"]
    assert row["identified_area0_n_per_m"] == metrics["touches"][0]["identified_k_n_per_m"]


def test_trial_b_equals_run_trial_and_fills_every_area():
    cfg = next(c for c in b_conditions() if c["method"] == "mdt")
    row = trial_b(dict(cfg))
    scenario, used = scenario_for(cfg)
    metrics = run_trial(scenario).metrics
    expected = {**flatten_metrics(metrics, 3, "liver"), **used}
    assert all(same(row[k], expected[k]) for k in expected)
    assert len(metrics["touches"]) == 3
    for i, touch in enumerate(metrics["touches"]):
        assert row[f"perceived_area{i}_n_per_m"] == touch["perceived_k_n_per_m"]
        assert touch["true_k_n_per_m"] == cfg[f"stiffness_area{i}_n_per_m"]
        estimate = metrics["stiffness_estimate_n_per_m"].get(str(i))
        assert same(row[f"stiffness_estimate_area{i}_n_per_m"],
                    math.nan if estimate is None else estimate)
    assert isinstance(row["force_error"], bool) and isinstance(row["stiffness_errors"], int)


def test_scenario_maps_the_condition():
    conds = a_condition(methods=("mmt", "mdt-dt"), jitter_s=0.004, loss=0.02, scene="measured",
                        stiffness_n_per_m=500.0, k_init_n_per_m=100.0)
    mmt, _ = scenario_for(conds[0.0])
    mdt, used = scenario_for(conds[0.03])
    assert (mmt.op.method, mmt.op.limit_m) == ("mmt", 0.0)
    assert (mdt.op.method, mdt.op.limit_m) == ("mdt-dt", 0.03)
    assert mdt.network.delay_s == 0.2 and mdt.network.jitter_s == 0.004
    assert mdt.network.loss == 0.02 and mdt.world.scene == "measured"
    assert mdt.world.stiffness_n_per_m == 500.0 and mdt.op.k_init_n_per_m == 100.0
    assert mdt.seed == conds[0.03]["seed"] and mdt.operator.task == "press"
    subject = draw_subject(conds[0.03]["subject_seed"])
    assert mdt.operator.velocity_m_per_s == round_velocity(
        subject, conds[0.03]["seed"], 0.2 * subject.velocity_gain)
    assert used["operator_velocity_m_per_s"] == mdt.operator.velocity_m_per_s
    assert mdt.operator.rt_haptic_s == subject.rt_haptic_s == used["operator_rt_haptic_s"]
    # method 'mmt' with a limit still runs MMT
    forced, _ = scenario_for({**conds[0.03], "method": "mmt"})
    assert (forced.op.method, forced.op.limit_m) == ("mmt", 0.0)


def test_default_conditions_run_the_papers_protocols():
    """Experiment A: the paper's MDT (T̂d only) in its virtual scene (stiffness at contact);
    Experiment B: the paper's MDT (Δt neglected, §4.2) with the TOP's normal measuring time."""
    a = {scenario_for(c)[0].op.method: scenario_for(c)[0] for c in a_condition().values()}
    assert set(a) == {"mmt", "mdt"} and a["mdt"].world.scene == "virtual" == a["mmt"].world.scene
    assert a["mdt"].stiffness_latency_s == 0.0
    b = {scenario_for(c)[0].op.method: scenario_for(c)[0] for c in b_conditions()}
    assert set(b) == {"mmt", "mdt"} and b["mdt"].world.scene == "measured"
    assert b["mdt"].stiffness_latency_s == b["mdt"].top.measuring_time_s == 0.05


def test_scenario_b_areas_priors_and_planned_velocity():
    cfg = b_conditions()[0]
    scenario, _ = scenario_for(cfg)
    assert scenario.world.stiffness_n_per_m == [cfg[f"stiffness_area{i}_n_per_m"]
                                                for i in range(3)]
    assert scenario.op.k_init_n_per_m == [cfg[f"k_init_area{i}_n_per_m"] for i in range(3)]
    assert scenario.operator.task == "liver"
    assert scenario.operator.categories_n_per_m == [100.0, 500.0, 2500.0]
    subject = draw_subject(cfg["subject_seed"])
    plan = planned_velocity(subject, 2500.0)
    assert scenario.operator.velocity_m_per_s == round_velocity(subject, cfg["seed"], plan)
    custom, _ = scenario_for({**cfg, "stiffness_set": "200,1000"})
    assert custom.operator.categories_n_per_m == [200.0, 1000.0]


def test_bad_conditions_are_rejected():
    cfg = a_condition()[0.0]
    with pytest.raises(ValueError, match="trial_b needs an Experiment-B condition"):
        trial_b(cfg)
    with pytest.raises(ValueError, match="trial_a needs an Experiment-A condition"):
        trial_a(b_conditions()[0])
    with pytest.raises(ValueError, match="experiment must be 'A' or 'B', got 'C'"):
        run_condition({**cfg, "experiment": "C"})
    with pytest.raises(ValueError, match="method must be one of mmt, mdt, mdt-dt"):
        scenario_for({**cfg, "method": "xyz"})
    with pytest.raises(ValueError, match="loss"):
        scenario_for({**cfg, "loss": 1.5})


def test_flatten_metrics_of_a_synthetic_result():
    metrics = {
        "haptic_contact_time_s": 1.0, "visual_contact_time_s": None, "asynchrony_s": None,
        "shift_at_contact_m": 0.01, "model_jump_n": 0.5, "max_force_rate_n_per_s": 3.0,
        "peak_master_force_n": 2.0, "peak_contact_force_n": 2.5, "rendering_energy_j": 0.0,
        "task_time_s": None, "duration_s": 4.0, "force_error": False, "time_error": True,
        "stiffness_errors": 2,
        "packets": {"commands": {"sent": 5, "received": 4, "lost": 1, "duplicated": 0,
                                 "overflow": 0}},
        "stiffness_estimate_n_per_m": {"2": 2400.0}, "estimation_time_s": {"2": 0.05},
        "touches": [{"true_k_n_per_m": 100.0, "perceived_k_n_per_m": 90.0,
                     "identified_k_n_per_m": 100.0, "max_force_n": 1.5},
                    {"true_k_n_per_m": 500.0, "perceived_k_n_per_m": None,
                     "identified_k_n_per_m": None, "max_force_n": 0.0}],
    }
    row = flatten_metrics(metrics, 3, "liver")
    assert math.isnan(row["asynchrony_s"]) and math.isnan(row["task_time_s"])
    assert row["shift_at_contact_m"] == 0.01 and row["time_error"] is True
    assert row["packets_commands_lost"] == 1 and row["packets_video_sent"] == 0
    assert len([k for k in row if k.startswith("packets_")]) == len(STREAMS) * len(PACKET_FIELDS)
    assert math.isnan(row["stiffness_estimate_area0_n_per_m"])
    assert row["stiffness_estimate_area2_n_per_m"] == 2400.0
    assert row["estimation_time_area2_s"] == 0.05
    assert row["perceived_area0_n_per_m"] == 90.0 and math.isnan(row["perceived_area1_n_per_m"])
    assert math.isnan(row["identified_area2_n_per_m"])  # third area never touched
    assert row["max_contact_force_n"] == 2.5
    # the press task touches the middle area
    assert touch_areas("press", 3) == [1] and touch_areas("liver", 3) == [0, 1, 2]
    press = flatten_metrics({**metrics, "touches": metrics["touches"][:1]}, 3, "press")
    assert press["perceived_area1_n_per_m"] == 90.0 and math.isnan(press["perceived_area0_n_per_m"])
    with pytest.raises(ValueError, match="2 touches for a press task"):
        flatten_metrics(metrics, 3, "press")


def test_real_trials_identical_serial_and_process_pool(tmp_path):
    conds = [*a_condition().values(), *b_conditions()]
    serial = run_sweep(conds, run_condition, tmp_path / "serial", progress=False)
    with ProcessPoolExecutor(2) as pool:
        pooled = run_sweep(conds, run_condition, tmp_path / "pool", pool, progress=False,
                           flush_s=10.0)
    pd.testing.assert_frame_equal(serial, pooled, check_exact=True)
    assert serial["asynchrony_s"].notna().all()
    assert set(serial["method"]) == {"mmt", "mdt"}
    b = serial[serial["experiment"] == "B"]
    assert b[[f"identified_area{i}_n_per_m" for i in range(3)]].notna().all().all()
    a = serial[serial["experiment"] == "A"]
    assert a[["identified_area1_n_per_m", "identified_area2_n_per_m"]].isna().all().all()


@pytest.mark.slow  # the CLI test runs the same on a LocalCluster; this one is the API level
def test_real_trials_identical_on_a_dask_local_cluster(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    from mdteleop.experiments.sweep import executor_for

    conds = [*a_condition().values(), *b_conditions()]
    serial = run_sweep(conds, run_condition, tmp_path / "serial", progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with executor_for(dask_address=cluster.scheduler_address) as executor:
            dask_df = run_sweep(conds, run_condition, tmp_path / "dask", executor,
                                progress=False)
    pd.testing.assert_frame_equal(serial, dask_df, check_exact=True)


def test_same_condition_same_result_different_seed_different_result():
    cfg = a_condition()[0.03]
    first, again = run_condition(cfg), run_condition(dict(cfg))
    assert all(same(first[k], again[k]) for k in first)
    other = run_condition({**cfg, "seed": cfg["seed"] + 1})
    assert other["operator_velocity_m_per_s"] != first["operator_velocity_m_per_s"]
    assert other["haptic_contact_time_s"] != first["haptic_contact_time_s"]


def test_a_failing_real_trial_names_its_condition(tmp_path):
    cfg = {**a_condition()[0.0], "loss": 2.0}
    with pytest.raises(TrialError, match='"loss":2'):
        run_sweep([cfg], run_condition, tmp_path, progress=False)
    assert not list((tmp_path / "parts").glob("*.parquet"))
