"""The simulated parts of each side, steppable one tick at a time from Python.

* ``OperatorSide``: the simulated master device and the simulated human holding it
  (what the OP process drives when no real device is attached);
* ``RemoteWorld``: the simulated slave robot, soft environment, force and distance
  sensors and camera (what the TOP process drives when no real robot is attached).

They call the same compiled functions as the simulator's loop (``operator.operator_device_tick``,
``world.sense_all``, ``world.slave_integrate``), on the same records, so a networked run and a
simulated run of one scenario differ only by what the network does. A plain-Python driver of
both sides and both stations (``tests/sim/test_reference_driver.py``) proves the compiled
loop equal to them, tick for tick.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.experimental import structref

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.sim import operator as O
from mdteleop.sim import runner as R
from mdteleop.sim import world as W


@structref.register
class GeneratorHandleType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((n, types.unliteral(t)) for n, t in fields)


class GeneratorHandle(structref.StructRefProxy):
    """A ``np.random.Generator`` as compiled code holds it (field ``rng``): numba converts a
    Generator argument at every call (it reads the bit generator's ctypes function pointers,
    ~8-9 µs, more than the rest of a side's tick), a handle in ~0.5 µs. Draws through the
    handle advance the Generator itself (the same object): the streams are unchanged."""

    def __new__(cls, rng):
        return structref.StructRefProxy.__new__(cls, rng)


structref.define_proxy(GeneratorHandle, GeneratorHandleType, ["rng"])


def generator_handle(rng: np.random.Generator) -> GeneratorHandle:
    """The handle of ``rng`` (the same stream: draws through either advance both)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    return GeneratorHandle(rng)


class OperatorSide:
    """Master device + simulated operator for a scenario (SPEC §5)."""

    def __init__(self, sc: Scenario, rng: np.random.Generator | None = None):
        pr = R.build_params(sc)
        self.sc = sc
        self.w_p = pr["world"]
        self.o_p = pr["operator"]
        start = pr["start"]
        self.w_st = W.new_world_state(self.w_p, start)
        self.o_st = O.new_operator_state(start)
        self.targets = np.ascontiguousarray(pr["targets"], dtype=np.float64)
        self.categories = np.asarray(sc.operator.categories_n_per_m, dtype=np.float64)
        self.results = np.full((self.targets.shape[0], O.TR_COLS), np.nan)
        self.perc_buf = np.zeros(max(2, int(sc.operator.perception_delay_s / sc.dt_s) + 2))
        self.rng = rng if rng is not None else np.random.default_rng(np.random.SeedSequence(sc.seed).spawn(6)[5])
        self._h = generator_handle(self.rng)  # converted once, not at every tick

    def reading(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Device position [m] and velocity [m/s] as the OP reads them."""
        r = _device_reading(self.w_st)
        return (r[0], r[1], r[2]), (r[3], r[4], r[5])

    def step(self, t_s: float, force_n, video_contact: bool, video_x) -> None:
        """The operator reacts to the rendered force and the display; the device moves one tick."""
        _operator_tick(self.o_st, self.o_p, self.targets, self.categories, self.results, self.perc_buf, self._h,
                       self.w_st, self.w_p, float(force_n[0]), float(force_n[1]), float(force_n[2]),
                       bool(video_contact), float(video_x[0]), float(video_x[1]), float(video_x[2]), float(t_s))

    @property
    def done(self) -> bool:
        return bool(self.o_st[0]["done"])


def init_remote_state(side, sc: Scenario, rng: np.random.Generator | None) -> None:
    """The remote side's simulated state, shared by ``RemoteWorld`` and the MuJoCo world:
    world parameters and state, area stiffnesses [N/m], the distance sensors' geometry and
    last ranges [m], the camera queue, a frame buffer (M.MSG_LEN) and the sensors' noise
    generator (default: the scenario seed's fifth stream, as the simulator's runner)."""
    pr = R.build_params(sc)
    side.w_p = pr["world"]
    side.w_st = W.new_world_state(side.w_p, pr["start"])
    side.env_k = np.asarray(sc.world.areas, dtype=np.float64)
    side.geom = W.default_sensor_geometry()
    side.cam_q = W.camera_queue(side.w_p)
    side.ranges = np.full(side.geom.shape[0], np.nan)
    side.frame = np.zeros(M.MSG_LEN)
    side.rng = rng if rng is not None else np.random.default_rng(np.random.SeedSequence(sc.seed).spawn(6)[4])
    side._h = generator_handle(side.rng)  # converted once, not at every tick


class RemoteWorld:
    """Slave robot, environment, sensors and camera for a scenario (SPEC §3)."""

    def __init__(self, sc: Scenario, rng: np.random.Generator | None = None):
        self.sc = sc
        init_remote_state(self, sc, rng)

    def sense(self, tick: int):
        """Sensor readings at ``tick``: (x_s, v_s, F_meas, ranges, frame or None)."""
        r = _sense(self.w_st, self.w_p, self.geom, self._h, int(tick), self.ranges, self.cam_q, self.frame)
        return (r[0], r[1], r[2]), (r[3], r[4], r[5]), (r[6], r[7], r[8]), self.ranges, (self.frame if r[9] else None)

    def actuate(self, force_n) -> None:
        """Apply the actuator force for one tick (slave dynamics and contact)."""
        _actuate(self.w_st, self.w_p, self.env_k, float(force_n[0]), float(force_n[1]), float(force_n[2]))


# One compiled call per side and tick from Python: numba unboxes a structured record at every
# call (~5-10 µs each; a Generator too, hence the handle), so the runtime's per-tick cost is the
# number of crossings. The bodies are the compiled loop's own functions.

@njit(cache=True, error_model="numpy")
def _device_reading(w_st):
    s = w_st[0]
    return s.xm_x, s.xm_y, s.xm_z, s.vm_x, s.vm_y, s.vm_z


@njit(cache=True, error_model="numpy")
def _operator_tick(o_st, o_p, targets, categories, results, perc_buf, h, w_st, w_p, fx, fy, fz, vc, vx, vy, vz, t_s):
    O.operator_device_tick(o_st, o_p, targets, categories, results, perc_buf, h.rng, w_st[0], w_p[0],
                           fx, fy, fz, vc, vx, vy, vz, t_s)


@njit(cache=True, error_model="numpy")
def _sense(w_st, w_p, geom, h, tick, ranges, cam_q, frame):
    s = w_st[0]
    fx, fy, fz, ready = W.sense_all(s, w_p[0], geom, h.rng, tick, ranges, cam_q, frame)
    return s.xs_x, s.xs_y, s.xs_z, s.vs_x, s.vs_y, s.vs_z, fx, fy, fz, ready


@njit(cache=True, error_model="numpy")
def _actuate(w_st, w_p, env_k, fx, fy, fz):
    W.slave_integrate(w_st[0], w_p[0], env_k, fx, fy, fz)
