"""``top --robot mujoco``: the MuJoCo world as the TOP process's robot back-end.

:class:`MujocoRobot` implements ``rt.robots.RobotBackend`` on ``mujoco.world.MujocoWorld``:
the TOP runtime reads its sensors and applies the station's force each tick, in real time,
one MuJoCo step of ``dt_s`` per tick that runs (a missed tick pauses the world, as with the
built-in simulated robot). Each new operator session restarts the trial from the start of
the scenario the session proposed (and the TOP accepted) with its seed (``new_trial``): its
object stiffness, noise, slave and sensor parameters, so a networked run is the trial
``simulate --world mujoco`` runs for that scenario. A session whose scene is the one built
(``scene.scene_key``: the same geometry, start and rate; the stiffness only colours the
areas) reuses the compiled scene; another geometry rebuilds it at the session's start,
while the robot is in safe stop (tens of milliseconds: the loop counts missed ticks); the
camera's worker rebuilds its own copy of the scene from the session's scenario, which every
snapshot carries (``mujoco.camera``). ``safe_stop`` engages the brakes (gravity compensation
and joint damping, whatever is commanded) until the next trial.

Options: a camera (``mujoco.camera.MujocoCamera``) renders the world's captured frames;
``open_viewer()`` opens MuJoCo's passive viewer where a display exists.
"""

from __future__ import annotations

import os
import time

import numpy as np

from mdteleop.config import Scenario
from mdteleop.rt.devices import BackendUnavailable
from mdteleop.rt.robots import RobotBackend, Sensing

VIEWER_HZ = 30.0  # viewer refresh [Hz]


def has_display() -> bool:
    """Whether a window can be opened (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class MujocoRobot(RobotBackend):
    """The scenario's arm, sensors and object in MuJoCo (``mujoco.world``)."""

    name = "mujoco"
    virtual_scene = True  # the session's stiffness map is the MuJoCo object's

    def __init__(self, sc: Scenario, rng: np.random.Generator | None = None) -> None:
        from mdteleop.mujoco import require

        require()
        from mdteleop.mujoco.scene import scene_key
        from mdteleop.mujoco.world import MujocoWorld

        self.sc = sc
        self._scene_key = scene_key(sc)
        scratch = MujocoWorld(sc, np.random.default_rng(0))
        scratch.sense(0)  # compile (or load from numba's cache) the world's code before any real-time loop
        scratch.actuate((0.0, 0.0, 0.0))
        self.world = MujocoWorld(sc, rng, scene=scratch.scene)
        self._tick0 = 0
        self._capture_hook = None
        self.viewer = None
        self._next_view_s = 0.0

    @property
    def sensor_geometry(self) -> np.ndarray:
        return self.world.geom

    def set_capture_hook(self, hook) -> None:
        """Call ``hook(frame_index, t_capture_s, qpos)`` at each camera capture (the renderer)."""
        self._capture_hook = hook
        self.world.on_capture = hook

    def sense(self, tick: int) -> Sensing:
        xs, vs, f, ranges, frame = self.world.sense(tick - self._tick0)
        if self.viewer is not None:
            self._sync_viewer()
        return Sensing(xs, vs, f, ranges, frame)

    def actuate(self, force_n) -> None:
        self.world.actuate(force_n)

    def safe_stop(self) -> None:
        """Engage the brakes: gravity compensation and joint damping only, until the next trial."""
        self.world.brake()

    @property
    def area_stiffness_n_per_m(self) -> list[float]:
        """The object's area stiffness of the current trial [N/m] (the camera colours the areas so)."""
        return [float(k) for k in self.sc.world.areas]

    def new_trial(self, tick: int, sc: Scenario | None = None) -> None:
        """Restart the world from the start of the session's scenario ``sc`` (default: the last
        one): arm at rest in its start configuration, sensors and camera counting from this
        tick, the object's stiffness and the noise (its seed) of that scenario."""
        from mdteleop.mujoco.scene import build_scene, scene_key, set_area_colours
        from mdteleop.mujoco.world import MujocoWorld

        if sc is not None:
            self.sc = sc
        scene = self.world.scene
        key = scene_key(self.sc)
        if key != self._scene_key:  # another geometry: build its scene (the robot is in safe stop)
            scene = build_scene(self.sc)
            self._scene_key = key
            if self.viewer is not None:  # the viewer shows the model it was opened with
                self.viewer.close()
                self.viewer = None
        set_area_colours(scene.model, self.sc.world.areas)
        viewer_data = self.world.data if self.viewer is not None else None
        self.world = MujocoWorld(self.sc, scene=scene)
        if viewer_data is not None:  # the viewer shows the data it was opened with
            self.world.data = viewer_data
            self.world.reset()
        self.world.on_capture = self._capture_hook
        self._tick0 = int(tick)

    # ---- viewer (developers)

    def open_viewer(self) -> None:
        """MuJoCo's passive viewer on this world; ``BackendUnavailable`` without a display."""
        if not has_display():
            raise BackendUnavailable("--viewer needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set); "
                                     "run without --viewer, or use --camera mujoco to see the scene on the operator's side")
        import mujoco.viewer

        try:
            self.viewer = mujoco.viewer.launch_passive(self.world.model, self.world.data)
        except Exception as e:  # no GLFW window system, refused display
            raise BackendUnavailable(f"--viewer: cannot open MuJoCo's viewer ({e})") from None

    def _sync_viewer(self) -> None:
        now = time.monotonic()
        if now < self._next_view_s:
            return
        self._next_view_s = now + 1.0 / VIEWER_HZ
        if self.viewer.is_running():
            self.viewer.sync()

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
            self.viewer = None
