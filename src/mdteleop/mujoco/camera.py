"""``top --camera mujoco``: rendered, JPEG-encoded images of the MuJoCo scene for the video stream.

The camera is a triggered back-end of the TOP's camera worker (``rt.camera_feed``, one
worker design for every image camera). At each frame the MuJoCo world captures (the
scenario's frame rate, the frame record's index and capture time), :func:`mujoco_feed`'s
hook hands a snapshot of the arm's joint angles to the worker without blocking
(:meth:`~mdteleop.rt.camera_feed.CameraFeed.trigger`); in the worker process (nice 10, one
llvmpipe thread unless ``LP_NUM_THREADS`` says otherwise) :class:`MujocoRender` builds the
same scene as the TOP's MuJoCo robot and renders the fixed scene camera off screen (no
shadows, no reflections) for the newest snapshot; the worker encodes JPEG. Rendering thus
never runs in the control loop's thread nor holds its interpreter lock; when the renderer
cannot keep up it skips snapshots (the newest wins) and a full socket drops the capture:
frames are dropped, control ticks never. Each image carries the frame record's index and
the wall-clock time of its capture. Counters (``CameraFeed.stats``): ``captured``,
``dropped_busy`` (snapshot socket full), ``skipped`` (renderer busy, or a frame dropped in
the worker), ``rendered``, ``superseded`` (a newer image came in the same poll).
"""

from __future__ import annotations

import os
import struct
import time

from mdteleop.rt.cameras import CameraBackend
from mdteleop.rt.devices import BackendUnavailable

JPEG_QUALITY = 80
# frame index, capture time [ns, wall clock], q [rad], number of areas, length of the scene's JSON;
# then the areas' stiffness [N/m] (f64 each) and the session's scenario as JSON (what the scene is built from)
SNAPSHOT = struct.Struct("<IQ7dII")


def snapshot(frame_index: int, t_ns: int, qpos, areas_n_per_m, scene_json: bytes) -> bytes:
    """One snapshot for :meth:`MujocoRender.render` (layout: :data:`SNAPSHOT`)."""
    return (SNAPSHOT.pack(int(frame_index), int(t_ns), *(float(v) for v in qpos[:7]), len(areas_n_per_m), len(scene_json))
            + struct.pack(f"<{len(areas_n_per_m)}d", *areas_n_per_m) + scene_json)


def mujoco_feed(sc, robot, width: int = 640, height: int = 480, quality: int = JPEG_QUALITY):
    """The camera feed of ``robot`` (a ``MujocoRobot``): a worker rendering its captured frames."""
    from mdteleop.mujoco import default_gl
    from mdteleop.rt.camera_feed import CameraFeed

    env = {"MUJOCO_GL": default_gl(), "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}
    feed = CameraFeed("mujoco", width=width, height=height, fps=sc.world.fps, quality=quality, scenario=sc, env=env)

    session = [None, b""]  # the scenario object the JSON was made from, its JSON

    def capture(frame_index: int, t_capture_s: float, qpos) -> None:
        # Every snapshot carries the session's object (the worker colours its areas) and its
        # scenario (a session with another geometry: the worker rebuilds its scene). Sending
        # the ~2 kB scenario with each frame, not once, means a snapshot dropped on a full
        # socket or skipped by a busy renderer cannot lose a scene change.
        if session[0] is not robot.sc:
            session[0], session[1] = robot.sc, robot.sc.model_dump_json().encode()
        feed.trigger(snapshot(frame_index, time.time_ns(), qpos, robot.area_stiffness_n_per_m, session[1]))

    robot.set_capture_hook(capture)
    return feed


class MujocoRender(CameraBackend):
    """Off-screen renderer of the scenario's MuJoCo scene (runs in the camera worker)."""

    name = "mujoco"
    triggered = True

    def __init__(self, width: int, height: int, sc) -> None:
        super().__init__(width, height)
        from mdteleop.mujoco import GL_HINT, INSTALL_HINT, default_gl

        try:
            import mujoco
        except ImportError as e:
            raise BackendUnavailable(f"MuJoCo is not installed ({e}): {INSTALL_HINT}") from None
        self._mj = mujoco
        self.renderer = None
        try:
            self._build(sc)
        except Exception as e:  # noqa: BLE001 - no EGL/OSMesa, no display for GLFW
            raise BackendUnavailable(f"--camera mujoco: cannot render with MUJOCO_GL={default_gl()} "
                                     f"({' '.join(str(e).split())}); {GL_HINT}") from None
        self._scene_json = b""

    def _build(self, sc) -> None:
        """Build the scene of scenario ``sc`` and its off-screen renderer (replacing the last)."""
        from mdteleop.mujoco.scene import area_geoms, build_scene, scene_key

        mujoco = self._mj
        scene = build_scene(sc, self.width, self.height)
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, self.height, self.width)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.cam = self.model.camera(scene.camera).id
        self.scene_key = scene_key(sc)
        self._n_areas = len(area_geoms(self.model))
        self._areas = b""

    def capture(self, frame_no: int):
        raise NotImplementedError("the MuJoCo camera renders the TOP's snapshots (triggered)")

    def render(self, snapshot: bytes):
        idx, t_ns, *q, n_areas, n_json = SNAPSHOT.unpack_from(snapshot)
        areas = snapshot[SNAPSHOT.size:SNAPSHOT.size + 8 * n_areas]
        scene_json = snapshot[SNAPSHOT.size + 8 * n_areas:SNAPSHOT.size + 8 * n_areas + n_json]
        if scene_json and scene_json != self._scene_json:  # a new session: another geometry rebuilds the scene
            from mdteleop.config import Scenario
            from mdteleop.mujoco.scene import scene_key

            sc = Scenario.model_validate_json(scene_json)
            if scene_key(sc) != self.scene_key:
                try:
                    self._build(sc)
                except Exception as e:  # noqa: BLE001 - the worker reports it to the TOP in one line and stops
                    raise BackendUnavailable(f"--camera mujoco: cannot build the session's scene "
                                             f"({' '.join(str(e).split())})") from None
            self._scene_json = scene_json
        if areas != self._areas and len(areas) == 8 * n_areas == 8 * self._n_areas:
            from mdteleop.mujoco.scene import set_area_colours

            self._areas = areas
            set_area_colours(self.model, struct.unpack(f"<{len(areas) // 8}d", areas))
        self.data.qpos[:7] = q
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_camlight(self.model, self.data)  # the camera's pose (mj_kinematics leaves it at the origin)
        self.renderer.update_scene(self.data, camera=self.cam)
        return idx, self.renderer.render(), t_ns

    def close(self) -> None:
        r = getattr(self, "renderer", None)
        if r is not None:
            r.close()
