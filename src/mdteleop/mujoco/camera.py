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
SNAPSHOT = struct.Struct("<IQ7d")  # frame index, capture time [ns, wall clock], q [rad]; then the areas' stiffness [N/m]


def mujoco_feed(sc, robot, width: int = 640, height: int = 480, quality: int = JPEG_QUALITY):
    """The camera feed of ``robot`` (a ``MujocoRobot``): a worker rendering its captured frames."""
    from mdteleop.mujoco import default_gl
    from mdteleop.rt.camera_feed import CameraFeed

    env = {"MUJOCO_GL": default_gl(), "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}
    feed = CameraFeed("mujoco", width=width, height=height, fps=sc.world.fps, quality=quality, scenario=sc, env=env)

    def capture(frame_index: int, t_capture_s: float, qpos) -> None:
        ks = robot.area_stiffness_n_per_m  # the session's object: the worker colours its areas
        feed.trigger(SNAPSHOT.pack(int(frame_index), time.time_ns(), *(float(v) for v in qpos[:7]))
                     + struct.pack(f"<{len(ks)}d", *ks))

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
        from mdteleop.mujoco.scene import build_scene

        self._mj = mujoco
        scene = build_scene(sc, width, height)
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        try:
            self.renderer = mujoco.Renderer(self.model, height, width)
        except Exception as e:  # noqa: BLE001 - no EGL/OSMesa, no display for GLFW
            raise BackendUnavailable(f"--camera mujoco: cannot render with MUJOCO_GL={default_gl()} "
                                     f"({' '.join(str(e).split())}); {GL_HINT}") from None
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.cam = self.model.camera(scene.camera).id
        self._areas = b""

    def capture(self, frame_no: int):
        raise NotImplementedError("the MuJoCo camera renders the TOP's snapshots (triggered)")

    def render(self, snapshot: bytes):
        idx, t_ns, *q = SNAPSHOT.unpack_from(snapshot)
        areas = snapshot[SNAPSHOT.size:]
        if areas != self._areas and len(areas) % 8 == 0:  # a session with another object stiffness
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
