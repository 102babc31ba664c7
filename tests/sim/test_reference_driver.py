"""The compiled whole-trial loop equals the plain-Python driver of the same station and
world code (``sim.pydriver``, the way the real-time runtime and the MuJoCo world call
them), tick for tick, in every recorded column and every metric."""

import json

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.sim import runner as R
from mdteleop.sim.pydriver import run_trial_with_world, trial_rngs
from mdteleop.sim.sides import RemoteWorld


def _both(sc: Scenario):
    fast = R.run_trial(sc)
    rngs = trial_rngs(sc)
    slow = run_trial_with_world(sc, RemoteWorld(sc, rngs[4]), rngs)
    return fast, slow


@pytest.mark.parametrize("method,scene", [("mdt", "measured"), ("mdt-dt", "virtual")])
def test_compiled_loop_equals_python_driver(method, scene):
    sc = Scenario.model_validate({"seed": 4, "max_duration_s": 2.0, "network": {"jitter_s": 0.002, "loss": 0.05},
                                  "op": {"method": method}, "world": {"scene": scene},
                                  "operator": {"velocity_m_per_s": 0.35}})
    fast, slow = _both(sc)
    assert np.abs(fast.rec[:, R.R_FM + 2]).max() > 1.0  # the window includes contact
    np.testing.assert_array_equal(fast.rec, slow.rec)
    assert json.dumps(fast.metrics, sort_keys=True) == json.dumps(slow.metrics, sort_keys=True)


def test_python_driver_ends_the_trial_like_the_compiled_loop():
    """A whole trial to the operator's end (plus the settle time), MMT, and the liver task."""
    for sc in (Scenario.model_validate({"seed": 2, "op": {"method": "mmt"}}),
               Scenario.model_validate({"seed": 5, "operator": {"task": "liver"},
                                        "world": {"stiffness_n_per_m": [100.0, 500.0, 2500.0]}})):
        fast, slow = _both(sc)
        assert len(fast.rec) == len(slow.rec) < int(sc.max_duration_s / sc.dt_s)
        np.testing.assert_array_equal(fast.rec, slow.rec)
        assert json.dumps(fast.metrics, sort_keys=True) == json.dumps(slow.metrics, sort_keys=True)
