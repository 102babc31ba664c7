"""Drive the MuJoCo world with the TOP station and hand-written commands."""

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core.messages import Command
from mdteleop.mujoco.world import MujocoWorld
from mdteleop.sim import runner as R
from mdteleop.stations.top import TopStation


class Rig:
    """A TOP station driving a MuJoCo world, one tick per :meth:`step`."""

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.world = MujocoWorld(sc, np.random.default_rng(7))
        self.top = TopStation(R.build_params(sc)["top"], self.world.geom)
        self.k = 0
        self.seq = 0
        self.last_ranges = None

    def step(self, x_cmd=None, v_cmd=(0.0, 0.0, 0.0), f_master=(0.0, 0.0, 0.0)):
        t = self.k * self.sc.dt_s
        rows = ()
        if x_cmd is not None:
            self.seq += 1
            rows = np.atleast_2d(Command(self.seq, t, tuple(x_cmd), tuple(v_cmd), tuple(f_master)).to_row())
        xs, vs, fm, ranges, frame = self.world.sense(self.k)
        if np.isfinite(ranges).any():
            self.last_ranges = ranges.copy()
        f, _ = self.top.step(t, xs, vs, fm, rows, ranges=ranges, frame=frame)
        self.world.actuate(f)
        self.k += 1
        return np.array(xs), np.array(vs), np.array(fm)
