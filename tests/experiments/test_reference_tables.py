"""The sweep tables of Experiments A and B do not change when the simulator gets faster.

``tests/data/reference_<sweep>.parquet`` hold the trial tables of four reduced sweeps, as
the code wrote them before the speed work (issue 10), for fixed seeds: A and B with the
paper's protocols, and A and B with all three methods, the measured scene, jitter and loss
(so the channels' random draws run too). This test reruns the same sweeps and requires the
tables to be equal value for value (``check_exact``: floats bit for bit) and column for
column. ``reference_recordings.json`` holds SHA-256 digests of the full recorded time series
(``run_trial(record=True).rec``) of three scenarios, so the recording path stays the same too.

A change that must alter a number regenerates both files with
``python tests/experiments/test_reference_tables.py --regenerate`` and says which number
changed and why in its commit message.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pandas as pd
import pytest

from mdteleop.config import Scenario
from mdteleop.experiments.run import ExperimentA, ExperimentB, run_experiment
from mdteleop.sim.runner import run_trial

DATA = Path(__file__).resolve().parents[1] / "data"
RECORDINGS = DATA / "reference_recordings.json"

SWEEPS = {
    "a_paper": ExperimentA(repetitions=2, seed=11),
    "a_extended": ExperimentA(repetitions=1, delays_s=(0.05, 0.4), velocities_m_per_s=(0.05, 0.35),
                              limits_m=(0.0, 0.03, 0.12), methods=("mmt", "mdt", "mdt-dt"),
                              scene="measured", jitter_s=0.005, loss=0.02, seed=12),
    "b_paper": ExperimentB(subjects=3, seed=13),
    "b_extended": ExperimentB(subjects=1, passes=1, methods=("mmt", "mdt", "mdt-dt"),
                              jitter_s=0.005, loss=0.02, seed=14),
}

SCENARIOS = {
    "default": {},
    "mmt_jitter_loss": {"seed": 5, "network": {"delay_s": 0.4, "jitter_s": 0.005, "loss": 0.02,
                                                "duplicate": 0.01},
                        "op": {"method": "mmt"}},
    "liver_mdt_dt": {"seed": 9, "max_duration_s": 12.0,
                     "world": {"stiffness_n_per_m": [100.0, 2500.0, 500.0]},
                     "op": {"method": "mdt-dt", "limit_m": 0.03, "k_init_n_per_m": 500.0},
                     "operator": {"task": "liver", "velocity_m_per_s": 0.08}},
}


def table_path(name: str) -> Path:
    return DATA / f"reference_{name}.parquet"


def sweep_table(name: str, out_dir: Path) -> pd.DataFrame:
    """The trial table of reference sweep ``name`` (serial, into ``out_dir``)."""
    return run_experiment(SWEEPS[name], out_dir / name, None, progress=False).trials


def recording_digest(overrides: dict) -> str:
    rec = run_trial(Scenario.model_validate(overrides), record=True).rec
    return hashlib.sha256(rec.tobytes()).hexdigest() + f":{rec.shape[0]}x{rec.shape[1]}"


@pytest.mark.parametrize("name", list(SWEEPS))
def test_sweep_table_is_the_reference(name: str, tmp_path: Path) -> None:
    expected = pd.read_parquet(table_path(name), use_threads=False)
    got = sweep_table(name, tmp_path)
    assert len(got) == len(SWEEPS[name].conditions()) == len(expected)
    assert list(got.columns) == list(expected.columns)
    pd.testing.assert_frame_equal(got, expected, check_exact=True)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_recording_is_the_reference(name: str) -> None:
    expected = json.loads(RECORDINGS.read_text())[name]
    assert recording_digest(SCENARIOS[name]) == expected


def regenerate() -> None:
    import tempfile

    DATA.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name in SWEEPS:
            sweep_table(name, Path(tmp)).to_parquet(table_path(name), index=False, compression="zstd")
    RECORDINGS.write_text(json.dumps({name: recording_digest(o) for name, o in SCENARIOS.items()},
                                     indent=1) + "\n")
    print(f"wrote the reference tables and {RECORDINGS.name} in {DATA}")


if __name__ == "__main__":
    if sys.argv[1:] != ["--regenerate"]:
        sys.exit("usage: python tests/experiments/test_reference_tables.py --regenerate")
    regenerate()
