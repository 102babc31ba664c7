from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from synthetic_trial import (
    bad_result_trial,
    failing_on_seed_trial,
    sometimes_missing_trial,
    synthetic_trial,
)

from mdteleop.experiments.protocols import experiment_a_conditions, experiment_b_conditions
from mdteleop.experiments.sweep import (
    PARTS_DIR,
    TRIAL_ID,
    TRIALS_FILE,
    TrialError,
    executor_for,
    read_trials,
    run_sweep,
    trial_id,
    trial_seed,
)


def small_conditions(**extra):
    a = experiment_a_conditions(
        2, base_seed=3, delays_s=[0.05, 0.2], velocities_m_per_s=[0.1, 0.35],
        limits_m=[0.0, 0.03], extra=extra or None,
    )
    b = experiment_b_conditions(1, base_seed=3, delays_s=[0.2, 1.0], limits_m=[0.03, 0.05],
                                extra=extra or None)
    return a + b  # 16 A trials + 8 B rounds


def calls(calls_dir: Path) -> int:
    return len(list(calls_dir.glob("call-*")))


def part_ids(out_dir: Path) -> set[str]:
    ids: set[str] = set()
    for part in (out_dir / PARTS_DIR).glob("part-*.parquet"):
        ids.update(read_trials(part)[TRIAL_ID])
    return ids


# ----------------------------------------------------------------------------- seeds, ids


def test_trial_seed_depends_on_keys_only():
    seed = trial_seed(7, "A", {"delay_s": 0.2, "velocity_m_per_s": 0.1})
    assert seed == trial_seed(7, "A", {"velocity_m_per_s": 0.1, "delay_s": 0.2})
    assert 0 <= seed < 2**63
    assert seed != trial_seed(8, "A", {"delay_s": 0.2, "velocity_m_per_s": 0.1})
    assert trial_seed(7, 5) != trial_seed(7, "5")
    assert trial_seed(7, 1, 2) != trial_seed(7, 2, 1)
    assert len({trial_seed(0, "rep", i) for i in range(1000)}) == 1000


@pytest.mark.parametrize("bad", [-1, 1.5, True, "3", None])
def test_trial_seed_rejects_bad_base_seed(bad):
    with pytest.raises(ValueError, match="base_seed"):
        trial_seed(bad, "x")


def test_trial_id_is_canonical():
    base = {"limit_m": 0.0, "velocity_m_per_s": 0.35, "seed": 1}
    assert trial_id(base) == trial_id({"seed": 1, "velocity_m_per_s": 0.35000000000000003,
                                       "limit_m": 0})
    assert trial_id(base) != trial_id({**base, "seed": 2})
    assert trial_id(base) != trial_id({**base, "velocity_m_per_s": 0.36})
    with pytest.raises(ValueError, match="finite"):
        trial_id({**base, "limit_m": float("nan")})


def test_protocol_seeds_do_not_depend_on_order_or_list(tmp_path):
    conds = small_conditions()
    reordered = list(reversed(conds))
    # same trial, same seed, wherever it sits and whatever else is in the list
    by_id = {trial_id(c): c["seed"] for c in conds}
    assert all(by_id[trial_id(c)] == c["seed"] for c in reordered)
    bigger = experiment_a_conditions(3, base_seed=3, delays_s=[0.05, 0.2],
                                     velocities_m_per_s=[0.1, 0.35], limits_m=[0.0, 0.03])
    bigger_ids = {trial_id(c) for c in bigger}
    assert {trial_id(c) for c in conds if c["experiment"] == "A"} <= bigger_ids


# ----------------------------------------------------------------------------- running


def test_serial_sweep_rows_match_direct_calls(tmp_path):
    conds = small_conditions()
    df = run_sweep(conds, synthetic_trial, tmp_path, progress=False)
    assert len(df) == len(conds)
    assert df[TRIAL_ID].is_unique
    stored = read_trials(tmp_path / TRIALS_FILE)
    pd.testing.assert_frame_equal(df, stored, check_exact=True)
    row = df.set_index(TRIAL_ID).loc[trial_id(conds[5])]
    expected = synthetic_trial(dict(conds[5]))
    for key, value in expected.items():
        assert row[key] == value
    for key, value in conds[5].items():
        assert row[key] == value
    # stable order: experiment, subject, repetition, session, round, ...
    a = df[df["experiment"] == "A"]
    assert list(a[["repetition", "session", "round"]].itertuples(index=False)) == sorted(
        a[["repetition", "session", "round"]].itertuples(index=False))
    assert list(df.columns[:1]) == [TRIAL_ID]
    # one compacted part remains
    assert len(list((tmp_path / PARTS_DIR).glob("part-*.parquet"))) == 1


def test_result_independent_of_list_order_and_batch_size(tmp_path):
    conds = experiment_a_conditions(1, base_seed=5, delays_s=[0.2], limits_m=[0.0, 0.05])
    ref = run_sweep(conds, synthetic_trial, tmp_path / "ref", progress=False)
    other = run_sweep(list(reversed(conds)), synthetic_trial, tmp_path / "rev",
                      progress=False, batch_size=3)
    pd.testing.assert_frame_equal(ref, other, check_exact=True)


def test_missing_metrics_give_the_same_table_for_any_batching(tmp_path):
    conds = experiment_a_conditions(2, base_seed=8, delays_s=[0.2], limits_m=[0.0, 0.05])
    assert {c["seed"] % 2 for c in conds} == {0, 1}
    ref = run_sweep(conds, sometimes_missing_trial, tmp_path / "b1", progress=False)
    assert ref["asynchrony_s"].dtype == np.float64
    assert ref["asynchrony_s"].isna().sum() == sum(c["seed"] % 2 for c in conds)
    for batch_size in (3, 16):
        other = run_sweep(conds, sometimes_missing_trial, tmp_path / f"b{batch_size}",
                          progress=False, batch_size=batch_size)
        pd.testing.assert_frame_equal(ref, other, check_exact=True)
    with ProcessPoolExecutor(2) as pool:
        parallel = run_sweep(conds, sometimes_missing_trial, tmp_path / "pool", pool,
                             progress=False)
    pd.testing.assert_frame_equal(ref, parallel, check_exact=True)


def test_process_pool_gives_identical_trials(tmp_path):
    conds = small_conditions()
    serial = run_sweep(conds, synthetic_trial, tmp_path / "serial", progress=False)
    with ProcessPoolExecutor(2) as pool:
        parallel = run_sweep(conds, synthetic_trial, tmp_path / "pool", pool, progress=False)
    pd.testing.assert_frame_equal(serial, parallel, check_exact=True)
    pd.testing.assert_frame_equal(read_trials(tmp_path / "serial" / TRIALS_FILE),
                                  read_trials(tmp_path / "pool" / TRIALS_FILE),
                                  check_exact=True)


def test_dask_local_cluster_gives_identical_trials(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    conds = small_conditions()
    serial = run_sweep(conds, synthetic_trial, tmp_path / "serial", progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with executor_for(dask_address=cluster.scheduler_address) as executor:
            assert isinstance(executor, distributed.cfexecutor.ClientExecutor)
            dask_df = run_sweep(conds, synthetic_trial, tmp_path / "dask", executor,
                                progress=False)
    pd.testing.assert_frame_equal(serial, dask_df, check_exact=True)
    pd.testing.assert_frame_equal(read_trials(tmp_path / "serial" / TRIALS_FILE),
                                  read_trials(tmp_path / "dask" / TRIALS_FILE),
                                  check_exact=True)


def test_executor_for_cli_options():
    with executor_for() as serial:
        assert serial is None
    with executor_for(workers=1) as serial:
        assert serial is None
    with executor_for(workers=2) as pool:
        assert isinstance(pool, ProcessPoolExecutor)
        assert pool.submit(abs, -3).result() == 3
    with pytest.raises(ValueError, match="workers must be an int >= 1, got 0"):
        with executor_for(workers=0):
            pass
    with pytest.raises(ValueError, match="not both"):
        with executor_for(workers=2, dask_address="tcp://127.0.0.1:8786"):
            pass


def test_rerun_skips_finished_trials(tmp_path):
    calls_dir = tmp_path / "calls"
    calls_dir.mkdir()
    conds = small_conditions(calls_dir=str(calls_dir))
    first = run_sweep(conds, synthetic_trial, tmp_path / "out", progress=False)
    assert calls(calls_dir) == len(conds)
    again = run_sweep(conds, synthetic_trial, tmp_path / "out", progress=False)
    assert calls(calls_dir) == len(conds)
    pd.testing.assert_frame_equal(first, again, check_exact=True)


def test_trials_of_other_sweeps_stay_out_of_the_table_and_on_disk(tmp_path):
    calls_dir = tmp_path / "calls"
    calls_dir.mkdir()
    conds = small_conditions(calls_dir=str(calls_dir))
    run_sweep(conds, synthetic_trial, tmp_path / "out", progress=False)
    subset = run_sweep(conds[:5], synthetic_trial, tmp_path / "out", progress=False)
    assert set(subset[TRIAL_ID]) == {trial_id(c) for c in conds[:5]}
    assert len(read_trials(tmp_path / "out" / TRIALS_FILE)) == 5
    full = run_sweep(conds, synthetic_trial, tmp_path / "out", progress=False)
    assert len(full) == len(conds)
    assert calls(calls_dir) == len(conds)


@pytest.mark.parametrize("batch_size", [1, 4])
def test_interrupted_serial_run_resumes_without_recomputing(tmp_path, batch_size):
    calls_dir = tmp_path / "calls"
    calls_dir.mkdir()
    conds = small_conditions(calls_dir=str(calls_dir))
    stop_after = 6
    (calls_dir / "STOP_AFTER").write_text(str(stop_after))
    with pytest.raises(TrialError, match="injected failure"):
        run_sweep(conds, synthetic_trial, tmp_path / "out", progress=False,
                  batch_size=batch_size)
    # every finished trial was persisted, even those of the batch that failed
    assert len(part_ids(tmp_path / "out")) == stop_after
    (calls_dir / "STOP_AFTER").unlink()
    before = calls(calls_dir)
    resumed = run_sweep(conds, synthetic_trial, tmp_path / "out", progress=False,
                        batch_size=batch_size)
    assert calls(calls_dir) - before == len(conds) - stop_after
    reference = run_sweep(conds, synthetic_trial, tmp_path / "ref", progress=False)
    pd.testing.assert_frame_equal(resumed, reference, check_exact=True)


def test_interrupted_pool_run_keeps_finished_trials(tmp_path):
    calls_dir = tmp_path / "calls"
    calls_dir.mkdir()
    conds = small_conditions(calls_dir=str(calls_dir))
    (calls_dir / "STOP_AFTER").write_text("10")
    with ProcessPoolExecutor(2) as pool, pytest.raises(TrialError):
        run_sweep(conds, synthetic_trial, tmp_path / "out", pool, progress=False)
    kept = part_ids(tmp_path / "out")
    assert 10 <= len(kept) < len(conds)
    (calls_dir / "STOP_AFTER").unlink()
    before = calls(calls_dir)
    with ProcessPoolExecutor(2) as pool:
        resumed = run_sweep(conds, synthetic_trial, tmp_path / "out", pool, progress=False)
    assert calls(calls_dir) - before == len(conds) - len(kept)
    assert set(resumed[TRIAL_ID]) == {trial_id(c) for c in conds}


def test_killed_run_loses_no_finished_trial(tmp_path):
    calls_dir = tmp_path / "calls"
    calls_dir.mkdir()
    (calls_dir / "SLEEP_S").write_text("0.1")
    conds = small_conditions(calls_dir=str(calls_dir))
    out = tmp_path / "out"
    script = textwrap.dedent(f"""
        from synthetic_trial import synthetic_trial
        from mdteleop.experiments.sweep import run_sweep
        from test_sweep import small_conditions
        run_sweep(small_conditions(calls_dir={str(calls_dir)!r}), synthetic_trial,
                  {str(out)!r}, progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parent,
                            env=os.environ.copy())
    deadline = time.monotonic() + 60
    while len(list((out / PARTS_DIR).glob("part-*.parquet"))) < 4:
        assert proc.poll() is None, "the sweep ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = part_ids(out)
    assert 4 <= len(kept) < len(conds)
    # at most the trial running at the kill was lost: calls = kept (+ 1 unfinished)
    assert calls(calls_dir) - len(kept) in (0, 1)
    (calls_dir / "SLEEP_S").unlink()
    before = calls(calls_dir)
    resumed = run_sweep(conds, synthetic_trial, out, progress=False)
    assert calls(calls_dir) - before == len(conds) - len(kept)
    reference = run_sweep(conds, synthetic_trial, tmp_path / "ref", progress=False)
    pd.testing.assert_frame_equal(resumed, reference, check_exact=True)


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize("executor_kind", ["serial", "pool"])
def test_failing_trial_is_reported_with_its_condition(tmp_path, executor_kind):
    conds = experiment_a_conditions(1, delays_s=[0.2], limits_m=[0.0, 0.05])
    poisoned = {**conds[3], "poison": True}
    conds[3] = poisoned
    if executor_kind == "serial":
        with pytest.raises(TrialError) as info:
            run_sweep(conds, failing_on_seed_trial, tmp_path, progress=False)
    else:
        with ProcessPoolExecutor(2) as pool, pytest.raises(TrialError) as info:
            run_sweep(conds, failing_on_seed_trial, tmp_path, pool, progress=False)
    assert info.value.condition == poisoned
    assert info.value.trial_id == trial_id(poisoned)
    message = str(info.value)
    assert "\n" not in message
    assert "ValueError: poisoned condition" in message
    assert f'"seed":{poisoned["seed"]}' in message
    assert "Traceback" in info.value.details
    assert trial_id(poisoned) not in part_ids(tmp_path)


def test_non_scalar_result_is_rejected(tmp_path):
    conds = experiment_a_conditions(1, delays_s=[0.2], limits_m=[0.0])
    with pytest.raises(TrialError, match="'trace' must be a str, int, float, bool or None"):
        run_sweep(conds, bad_result_trial, tmp_path, progress=False)


@pytest.mark.parametrize(
    ("conditions", "match"),
    [
        ([], "conditions is empty"),
        ([{"delay_s": 0.2}], "has no 'seed'"),
        ([{"seed": -3}], "non-negative int"),
        ([{"seed": 1, "x": [1, 2]}], "field 'x' must be a str"),
        ([{"seed": 1, "x": float("inf")}], "must be finite"),
        ([{"seed": 1, "a": 0.1}, {"a": 0.1, "seed": 1}], "describe the same trial"),
        ([{"seed": 1, TRIAL_ID: "x"}], "reserved key"),
        (["not a dict"], "must be a dict"),
    ],
)
def test_bad_conditions_raise_value_error(tmp_path, conditions, match):
    with pytest.raises(ValueError, match=match):
        run_sweep(conditions, synthetic_trial, tmp_path, progress=False)


def test_bad_arguments_raise_value_error(tmp_path):
    conds = [{"seed": 1, "experiment": "A", "delay_s": 0.2, "velocity_m_per_s": 0.1,
              "limit_m": 0.0}]
    with pytest.raises(ValueError, match="batch_size"):
        run_sweep(conds, synthetic_trial, tmp_path, progress=False, batch_size=0)
    with pytest.raises(ValueError, match="concurrent.futures.Executor"):
        run_sweep(conds, synthetic_trial, tmp_path, executor="pool", progress=False)
    with ThreadPoolExecutor(1) as threads, pytest.raises(ValueError, match="picklable"):
        run_sweep(conds, lambda cfg: {"x": 1.0}, tmp_path, threads, progress=False)


def test_no_progress_output_when_disabled_or_not_a_tty(tmp_path, capsys):
    conds = experiment_a_conditions(1, delays_s=[0.2], limits_m=[0.0, 0.05])
    run_sweep(conds, synthetic_trial, tmp_path / "a", progress=False)
    run_sweep(conds, synthetic_trial, tmp_path / "b", progress=True)  # stderr is captured
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out == ""


def test_trial_seeds_drive_results(tmp_path):
    """Different seeds give different synthetic metrics: the seed reaches the trial."""
    conds = experiment_a_conditions(2, delays_s=[0.2], velocities_m_per_s=[0.1],
                                    limits_m=[0.0])
    df = run_sweep(conds, synthetic_trial, tmp_path, progress=False)
    assert df["seed"].nunique() == 2
    assert df["asynchrony_s"].nunique() == 2
    assert np.all(df["seed"].to_numpy() >= 0)


def test_sweep_without_progress_bar_does_not_import_rich(tmp_path):
    # rich costs ~40 ms to import before the first trial; a sweep without a bar needs none
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from synthetic_trial import synthetic_trial
        from mdteleop.experiments.protocols import experiment_a_conditions
        from mdteleop.experiments.sweep import run_sweep
        conds = experiment_a_conditions(1, delays_s=(0.2,), velocities_m_per_s=(0.2,),
                                        limits_m=(0.0, 0.03))
        frame = run_sweep(conds, synthetic_trial, {str(tmp_path)!r}, progress=False)
        assert len(frame) == len(conds), len(frame)
        print("rich" in sys.modules)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
