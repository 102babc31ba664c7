"""Haptic device back-ends of the OP process (the master side).

A :class:`HapticDevice` gives the OP station the handle's position [m] and velocity
[m/s] in the shared world frame (z up, the master workspace mapped 1:1 onto the slave's)
and takes the force [N] to render. The runtime clamps that force to the device maximum
and replaces a non-finite one by zero before :meth:`HapticDevice.output` sees it.

Back-ends:

* ``sim`` (:class:`SimulatedDevice`, the default): the simulated master device and the
  simulated operator of the scenario (``mdteleop.sim.sides.OperatorSide``, the same
  compiled code as ``mdteleop simulate``).
* ``forcedimension`` (:class:`ForceDimensionDevice`): Force Dimension devices (omega,
  sigma, delta, lambda, Novint Falcon) through the Force Dimension SDK and the
  ``forcedimension-core`` Python bindings.
* ``openhaptics`` (:class:`OpenHapticsDevice`): 3D Systems Touch / Phantom devices
  through OpenHaptics (``libHD``) and the ``pyOpenHaptics`` bindings.
* ``pointer`` (:class:`mdteleop.rt.pointer.PointerDevice`): the operator console's
  pointer and arrow keys (``mdteleop op --console``); the force is shown, not rendered.
* ``package.module:Class``: any class implementing :class:`HapticDevice`, constructed as
  ``Class(scenario)``.

The vendor back-ends import their library only when selected; a missing library raises
:class:`BackendUnavailable` with a one-line message saying what to install.

Real devices are mapped relatively: the handle's pose when the device is opened is the
scenario's start position (10 cm above the object for Experiment A), so hold the handle
where you want to start when launching ``mdteleop op``. The device's first button is
the operator's explicit re-arm request (:meth:`HapticDevice.arm_pressed`).
"""

from __future__ import annotations

import importlib
import math
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core.filters import lowpass_alpha
from mdteleop.sim import runner as R
from mdteleop.sim.sides import OperatorSide

Vec3 = tuple[float, float, float]


class BackendUnavailable(RuntimeError):
    """A device or robot back-end cannot be used (vendor library missing, no device found); one line."""


@dataclass(frozen=True)
class Display:
    """What the operator is shown besides the force (what a GUI or the simulated operator uses).

    ``video_contact``: the newest video frame shows the slave touching the object;
    ``video_x_m`` the slave position it shows [m]; ``link_stale``: no telemetry for the
    OP's ``stale_s`` (the force is ramping to zero); ``top_status`` the TOP status last
    reported (``stations.top.TOP_RUNNING`` / ``TOP_HOLD`` / ``TOP_STOPPED``).
    """

    video_contact: bool
    video_x_m: Vec3
    link_stale: bool
    top_status: int


class HapticDevice(ABC):
    """A master device as the OP runtime drives it; see the module docstring.

    ``name`` identifies the back-end in logs; ``max_force_n`` [N] is the device's maximum
    force (the OP renders at most this; the TOP and OP compare it in the handshake).
    """

    name = "device"
    max_force_n: float = 0.0
    reports_done: bool = False  # True: the device knows when the operator finished the task (:attr:`done`)

    @abstractmethod
    def read(self) -> tuple[Vec3, Vec3]:
        """Handle position [m] and velocity [m/s] in the world frame."""

    @abstractmethod
    def output(self, t_s: float, force_n: Vec3, display: Display) -> None:
        """Render ``force_n`` [N] (finite, at most ``max_force_n``) at trial time ``t_s`` [s]."""

    def start(self, t_s: float) -> None:
        """The trial starts at runtime time ``t_s`` [s] (the TOP is armed). Default: nothing."""

    @property
    def done(self) -> bool:
        """The operator has finished the task (only a device with ``reports_done`` knows; for the
        others the trial ends at the scenario's maximum duration)."""
        return False

    def arm_pressed(self) -> bool:
        """True once per operator action asking the TOP to re-arm (button press edge)."""
        return False

    def forces_off(self) -> None:
        """Stop rendering now (the run ended or failed); the device stays open. Called
        before the final reports are written, so no force outlasts the control loop.
        Default: nothing (a device without persistent force output)."""

    def close(self) -> None:
        """Release the device (forces off)."""


class SimulatedDevice(HapticDevice):
    """The scenario's simulated master device and simulated operator (SPEC §5).

    Before :meth:`start` the device stands still at the start position and the operator
    does nothing, like the simulator before t = 0. Trial time is runtime time minus the
    start time. The operator's per-touch results are in :attr:`touches` (rows of
    ``sim.operator.TR_*`` columns).

    The simulated hand and device advance one scenario ``dt_s`` per control tick that
    runs, in lockstep with the OP station, exactly as in the simulator; a tick the loop
    skipped (missed deadline) pauses them. Integrating the skipped time with the force
    held would be closer to a real hand but turns every scheduling stall of a loaded
    machine into a force pulse; the loop statistics report the missed ticks instead.
    """

    name = "sim"
    reports_done = True

    def __init__(self, sc: Scenario, rng: np.random.Generator | None = None) -> None:
        self.side = OperatorSide(sc, rng)
        self.max_force_n = float(sc.world.device_f_max_n)
        self.t0_s: float | None = None

    def read(self) -> tuple[Vec3, Vec3]:
        return self.side.reading()

    def start(self, t_s: float) -> None:
        self.t0_s = float(t_s)

    def output(self, t_s: float, force_n: Vec3, display: Display) -> None:
        if self.t0_s is None:
            return
        self.side.step(t_s, force_n, display.video_contact, display.video_x_m)

    @property
    def done(self) -> bool:
        return self.side.done

    @property
    def touches(self) -> np.ndarray:
        return self.side.results

    @property
    def operator_state(self) -> np.void:
        return self.side.o_st[0]


class _RelativeMapping:
    """World position = start + (device position - device position at open) [m]."""

    def __init__(self, start_m: Vec3) -> None:
        self.start = np.asarray(start_m, dtype=np.float64)
        self.ref: np.ndarray | None = None

    def world(self, p_dev: np.ndarray) -> Vec3:
        if self.ref is None:
            self.ref = p_dev.copy()
        w = self.start + (p_dev - self.ref)
        return float(w[0]), float(w[1]), float(w[2])


class _Button:
    """Rising-edge detector of a device button."""

    def __init__(self) -> None:
        self.prev = False

    def edge(self, pressed: bool) -> bool:
        e = pressed and not self.prev
        self.prev = pressed
        return e


def _start_position(sc: Scenario) -> Vec3:
    return R.task_geometry(sc)[1]


class ForceDimensionDevice(HapticDevice):
    """A Force Dimension device through the SDK's ``dhd`` API (``forcedimension-core`` bindings).

    Opens the first available device, enables forces, reads position [m] and linear
    velocity [m/s] (Force Dimension's frame: x toward the user, z up) and sets forces
    [N]; button 0 is the re-arm request. ``max_force_n`` is the scenario's device
    maximum (keep it within the device's rating).
    """

    name = "forcedimension"

    def __init__(self, sc: Scenario) -> None:
        try:
            dhd = importlib.import_module("forcedimension_core.dhd")
        except Exception as e:  # the bindings raise various errors when the SDK library is absent
            raise BackendUnavailable(
                "device 'forcedimension' needs the Force Dimension SDK (libdhd) and the Python bindings "
                f"'pip install forcedimension-core' ({type(e).__name__}: {e})"
            ) from None
        self._dhd = dhd
        self._id = dhd.open()
        if self._id == -1:
            raise BackendUnavailable(f"device 'forcedimension': no device could be opened ({dhd.errorGetLastStr()})")
        if dhd.enableForce(True, ID=self._id) == -1:
            msg = dhd.errorGetLastStr()
            dhd.close(self._id)
            raise BackendUnavailable(f"device 'forcedimension': forces could not be enabled ({msg})")
        self.max_force_n = float(sc.world.device_f_max_n)
        self._map = _RelativeMapping(_start_position(sc))
        self._pos = [0.0, 0.0, 0.0]
        self._vel = [0.0, 0.0, 0.0]
        self._force = [0.0, 0.0, 0.0]
        self._button = _Button()
        self.read()  # the pose at open is the start position

    def read(self) -> tuple[Vec3, Vec3]:
        d = self._dhd
        if d.getPosition(out=self._pos, ID=self._id) == -1:
            raise BackendUnavailable(f"device 'forcedimension': reading the position failed ({d.errorGetLastStr()})")
        if d.getLinearVelocity(out=self._vel, ID=self._id) == -1:
            raise BackendUnavailable(f"device 'forcedimension': reading the velocity failed ({d.errorGetLastStr()})")
        x = self._map.world(np.asarray(self._pos, dtype=np.float64))
        return x, (float(self._vel[0]), float(self._vel[1]), float(self._vel[2]))

    def output(self, t_s: float, force_n: Vec3, display: Display) -> None:
        self._force[0], self._force[1], self._force[2] = force_n
        if self._dhd.setForce(self._force, ID=self._id) == -1:
            raise BackendUnavailable(f"device 'forcedimension': setting the force failed ({self._dhd.errorGetLastStr()})")

    def arm_pressed(self) -> bool:
        return self._button.edge(self._dhd.getButton(index=0, ID=self._id) == 1)

    def forces_off(self) -> None:
        if self._id is not None and self._id != -1:
            self._force[0] = self._force[1] = self._force[2] = 0.0
            self._dhd.setForce(self._force, ID=self._id)  # best effort: close() stops the device anyway

    def close(self) -> None:
        if self._id is not None and self._id != -1:
            self._dhd.stop(self._id)
            self._dhd.close(self._id)
            self._id = None


class OpenHapticsDevice(HapticDevice):
    """A 3D Systems Touch / Phantom device through OpenHaptics HDAPI (``pyOpenHaptics`` bindings).

    OpenHaptics runs its own 1 kHz servo thread: a scheduler callback reads the handle
    transform (translation in mm; OpenHaptics frame y up, z toward the user) and the
    buttons, and sends the newest force [N] this object holds; the runtime exchanges
    them under a lock. World frame: x = x_hd, y = -z_hd, z = y_hd (z up). The velocity
    is the filtered finite difference of the positions the runtime reads (100 Hz
    first-order low-pass).
    """

    name = "openhaptics"
    VEL_CUTOFF_HZ = 100.0

    def __init__(self, sc: Scenario) -> None:
        try:
            hd = importlib.import_module("pyOpenHaptics.hd")
            hd_device = importlib.import_module("pyOpenHaptics.hd_device")
            hd_callback = importlib.import_module("pyOpenHaptics.hd_callback")
        except Exception as e:  # OSError when libHD.so is missing, ImportError without the bindings
            raise BackendUnavailable(
                "device 'openhaptics' needs OpenHaptics (libHD) and the Python bindings 'pip install pyOpenHaptics' "
                f"({type(e).__name__}: {e})"
            ) from None
        self._hd = hd
        self.max_force_n = float(sc.world.device_f_max_n)
        self._lock = threading.Lock()
        self._pos_mm = (0.0, 0.0, 0.0)
        self._buttons = 0
        self._force = [0.0, 0.0, 0.0]
        self._have = False

        def servo() -> None:  # runs in the OpenHaptics scheduler thread, inside a frame
            tr = hd.get_transform()
            b = hd.get_buttons()
            with self._lock:
                self._pos_mm = (float(tr[3][0]), float(tr[3][1]), float(tr[3][2]))
                self._buttons = int(b)
                self._have = True
                f = list(self._force)
            hd.set_force(f)

        self._callback = hd_callback.hd_callback(servo)  # keep a reference: ctypes must not free it
        self._dev = hd_device.HapticDevice(callback=self._callback, scheduler_type="async")
        if getattr(self._dev, "id", None) is None:
            raise BackendUnavailable("device 'openhaptics': no device could be initialised")
        self._map = _RelativeMapping(_start_position(sc))
        self._prev: np.ndarray | None = None
        self._prev_t: float | None = None
        self._vel = np.zeros(3)
        self._button = _Button()
        self._dt_s = sc.dt_s

    def _world_dev(self) -> np.ndarray:
        with self._lock:
            x, y, z = self._pos_mm
        return np.array([x, -z, y]) * 1e-3

    def read(self) -> tuple[Vec3, Vec3]:
        p = self._world_dev()
        if self._prev is not None:
            raw = (p - self._prev) / self._dt_s
            a = lowpass_alpha(self.VEL_CUTOFF_HZ, self._dt_s)
            self._vel += a * (raw - self._vel)
        self._prev = p
        x = self._map.world(p)
        return x, (float(self._vel[0]), float(self._vel[1]), float(self._vel[2]))

    def output(self, t_s: float, force_n: Vec3, display: Display) -> None:
        fx, fy, fz = force_n
        with self._lock:  # world -> OpenHaptics frame
            self._force = [fx, fz, -fy]

    def arm_pressed(self) -> bool:
        with self._lock:
            b = self._buttons
        return self._button.edge(bool(b & 1))

    def forces_off(self) -> None:
        with self._lock:  # the servo thread sends this from its next cycle on
            self._force = [0.0, 0.0, 0.0]

    def close(self) -> None:
        self.forces_off()
        if self._dev is not None:
            self._dev.close()
            self._dev = None


DEVICES = {"sim": SimulatedDevice, "forcedimension": ForceDimensionDevice, "openhaptics": OpenHapticsDevice}


def load_class(spec: str, base: type, what: str, builtin: tuple[str, ...] = ()) -> type:
    """The class named by ``"package.module:Class"``, checked to subclass ``base`` (``what`` names it in errors)."""
    mod_name, _, cls_name = spec.partition(":")
    if not mod_name or not cls_name:
        raise ValueError(f"{what} {spec!r} is not one of {', '.join(builtin)} or 'package.module:Class'")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise BackendUnavailable(f"{what} {spec!r}: cannot import {mod_name!r} ({e})") from None
    cls = getattr(mod, cls_name, None)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise ValueError(f"{what} {spec!r}: {cls_name!r} is not a {base.__name__} subclass in {mod_name}")
    return cls


def make_device(spec: str, sc: Scenario) -> HapticDevice:
    """The device back-end named ``spec`` (``sim``, ``pointer``, ``forcedimension``, ``openhaptics`` or
    ``module:Class``).

    ``ValueError`` for an unknown name; :class:`BackendUnavailable` when the back-end's
    library or device is missing.
    """
    if spec == "pointer":
        from mdteleop.rt.pointer import PointerDevice

        cls = PointerDevice
    else:
        cls = DEVICES.get(spec) or load_class(spec, HapticDevice, "device", (*DEVICES, "pointer"))
    dev = cls(sc)
    if not (math.isfinite(dev.max_force_n) and dev.max_force_n > 0):
        raise ValueError(f"device {spec!r}: max_force_n={dev.max_force_n} must be finite and > 0")
    return dev
