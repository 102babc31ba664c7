"""Robot back-ends of the TOP process (the slave side).

A :class:`RobotBackend` is what the TOP station controls: each tick the runtime calls
:meth:`RobotBackend.sense` (slave state, force sensor, distance sensors, camera), steps
the station, and passes the actuator force to :meth:`RobotBackend.actuate`. The runtime
guarantees that force is finite and at most the TOP's ``f_max_n``; a back-end for real
hardware adds its own limits (joint torques, workspace) and its own hardware watchdog.

Back-ends: ``sim`` (:class:`SimulatedRobot`, the default: the scenario's simulated
slave, soft environment, sensors and camera, the same compiled code as ``mdteleop
simulate``), ``mujoco`` (``mdteleop.mujoco.robot.MujocoRobot``: the arm, sensors and
object in MuJoCo), ``ros2`` (:class:`mdteleop.ros2.robot.Ros2Robot`, a ROS 2 robot over
DDS), both optional extras imported only when selected, or ``package.module:Class`` for a
class implementing :class:`RobotBackend`, constructed as ``Class(scenario)``.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.rt.devices import load_class
from mdteleop.sim.sides import RemoteWorld

Vec3 = tuple[float, float, float]


@dataclass
class Sensing:
    """One tick of sensor readings (SI, world frame).

    ``x_m`` slave (tool point) position, ``v_m_per_s`` its velocity, ``f_meas_n`` the
    measured contact force on the slave (pushing it out of the object), ``ranges_m`` one
    reading per distance sensor (NaN: none this tick / out of range; the ray geometry is
    :attr:`RobotBackend.sensor_geometry`), ``frame`` a video frame row
    (``core.messages`` VIDEO layout) when the camera produced one this tick, else None;
    its ``V_T_WALL`` is the capture time on this host's wall clock [s] (0: unknown), from
    which the operator console computes the capture -> display latency.
    """

    x_m: Vec3
    v_m_per_s: Vec3
    f_meas_n: Vec3
    ranges_m: np.ndarray
    frame: np.ndarray | None


class RobotBackend(ABC):
    """A slave robot with its sensors, as the TOP runtime drives it."""

    name = "robot"
    virtual_scene = False
    """Whether a session may use the virtual scene (``world.scene = 'virtual'``: the station
    reports the session's stiffness map at contact, Δt = 0, the paper's Experiment A): only
    for a simulated environment, whose stiffness *is* the session's; a real robot touches a
    real object, whose stiffness must be measured."""

    @property
    @abstractmethod
    def sensor_geometry(self) -> np.ndarray:
        """Distance-sensor rays, (n_sensors, 6): offset from the tool point [m] and unit direction."""

    @abstractmethod
    def sense(self, tick: int) -> Sensing:
        """Readings for control tick ``tick`` (ticks may skip when the loop missed deadlines)."""

    @abstractmethod
    def actuate(self, force_n: Vec3) -> None:
        """Apply the actuator force [N] (finite, within the TOP's limit) until the next tick."""

    def safe_stop(self) -> None:
        """Bring the robot to a safe state when the TOP process ends (default: zero force)."""
        self.actuate((0.0, 0.0, 0.0))

    def stale(self) -> str | None:
        """Why the readings of the last :meth:`sense` cannot be trusted (a sensor stream
        older than its limit, or silent), or None when they are fresh (default: always fresh).

        While it is not None the TOP treats the robot like a lost operator link: it holds
        (then safe-stops after ``stop_s``), passes no command to the station, and refuses
        to arm, with this text in the safety event."""
        return None

    def station_state(self, t_s: float, status: int, reference_m: Vec3, session: int) -> None:
        """The TOP station's state at this tick, before :meth:`actuate`: status
        (``stations.top.TOP_RUNNING/HOLD/STOPPED``), the position reference it tracks [m]
        and the operator session number (default: nothing)."""

    def new_trial(self, tick: int, sc: Scenario | None = None) -> None:
        """A new operator session starts a new trial at control tick ``tick``, with the session's
        scenario ``sc`` (what the OP proposed and the TOP accepted).

        Default: nothing (a real robot and its environment stay as they are)."""

    def close(self) -> None:
        """Release the hardware."""


class SimulatedRobot(RobotBackend):
    """The scenario's simulated slave, environment, sensors and camera (SPEC §3).

    The simulated world advances one scenario ``dt_s`` per control tick that runs, in
    lockstep with the TOP station as in the simulator: a skipped tick (missed deadline)
    pauses it rather than integrating the slave over the gap with the force held, which
    on a loaded machine drives the slave centimetres into the object during a stall.
    """

    name = "sim"
    virtual_scene = True  # the session's stiffness map is the simulated object's

    def __init__(self, sc: Scenario, rng: np.random.Generator | None = None) -> None:
        self.sc = sc
        self.world = RemoteWorld(sc, rng)
        self._tick0 = 0

    @property
    def sensor_geometry(self) -> np.ndarray:
        return self.world.geom

    def sense(self, tick: int) -> Sensing:
        xs, vs, f, ranges, frame = self.world.sense(tick - self._tick0)
        if frame is not None:  # captured (tick - tick0) * dt - t_capture ago (the camera's latency)
            frame[M.V_T_WALL] = time.time() - ((tick - self._tick0) * self.sc.dt_s - frame[M.V_T_CAPTURE])
        return Sensing(xs, vs, (float(f[0]), float(f[1]), float(f[2])), ranges, frame)

    def actuate(self, force_n: Vec3) -> None:
        self.world.actuate(force_n)

    def safe_stop(self) -> None:
        """Nothing to do: the simulated slave simply stops being integrated."""

    def new_trial(self, tick: int, sc: Scenario | None = None) -> None:
        """Restart the simulated world from the session scenario's start (``sc``, default the
        last one), its sensors and camera counting from this tick and its noise from that
        scenario's seed: every session of a serving TOP is the trial ``simulate`` runs for the
        scenario the OP proposed (its areas, stiffness, camera, seed)."""
        if sc is not None:
            self.sc = sc
        self.world = RemoteWorld(self.sc)
        self._tick0 = int(tick)

    @property
    def state(self) -> np.void:
        """The simulated world's state record (true slave position, contact force, ...)."""
        return self.world.w_st[0]


ROBOTS = {"sim": SimulatedRobot}
# imported only when selected
LAZY_ROBOTS = {"mujoco": "mdteleop.mujoco.robot:MujocoRobot", "ros2": "mdteleop.ros2.robot:Ros2Robot"}


def make_robot(spec: str, sc: Scenario) -> RobotBackend:
    """The robot back-end named ``spec`` (``sim``, ``mujoco``, ``ros2`` or ``package.module:Class``);
    ``ValueError`` for a bad name, ``BackendUnavailable`` when its library is missing."""
    if spec == "ros2":  # optional extra: says what to install when cyclonedds is missing
        from mdteleop.ros2 import require

        require()
    cls = ROBOTS.get(spec) or load_class(LAZY_ROBOTS.get(spec, spec), RobotBackend, "robot", tuple(ROBOTS) + tuple(LAZY_ROBOTS))
    robot = cls(sc)
    g = np.asarray(robot.sensor_geometry, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 6 or not np.all(np.isfinite(g)):
        raise ValueError(f"robot {spec!r}: sensor_geometry must be a finite (n, 6) array, got shape {g.shape}")
    return robot

