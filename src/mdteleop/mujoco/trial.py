"""``simulate --world mujoco``: one trial with the remote side in MuJoCo, faster than real time.

The trial of ``sim.runner.run_trial`` -- same scenario, seeds, stations, simulated operator
and channels -- stepped from Python by ``sim.pydriver`` with :class:`~mdteleop.mujoco.world.MujocoWorld`
as the remote world (no rendering). The same seed gives the same result.
"""

from __future__ import annotations

from mdteleop.config import Scenario
from mdteleop.mujoco import require
from mdteleop.sim.pydriver import run_trial_with_world, trial_rngs
from mdteleop.sim.runner import TrialResult

require()


def run_mujoco_trial(sc: Scenario, record: bool = True) -> TrialResult:
    """Run one trial of ``sc`` in the MuJoCo world; returns what ``runner.run_trial`` returns."""
    from mdteleop.mujoco.world import MujocoWorld

    rngs = trial_rngs(sc)
    return run_trial_with_world(sc, MujocoWorld(sc, rngs[4]), rngs, record=record)
