"""``top --camera mujoco``: rendered, JPEG-encoded images of the MuJoCo scene for the video stream.

:class:`MujocoCamera` is a camera feed (``rt.camera_feed``: ``poll()`` gives the newest
image, never blocks; ``frames_in``, ``frames_dropped``, ``close``). At each frame the MuJoCo world
captures (the scenario's frame rate, the frame record's index and capture time) it writes
a snapshot of the arm's joint angles into a non-blocking pipe to a child process
(``python -m mdteleop.mujoco.render_worker``, nice 10, one llvmpipe thread unless
``LP_NUM_THREADS`` says otherwise) that renders the fixed scene camera off screen and
encodes JPEG; :meth:`poll` reads the finished images without blocking. Rendering thus
never runs in the control loop's thread nor holds its interpreter lock; when the renderer
cannot keep up it skips snapshots (the newest wins) and a full pipe drops the capture:
frames are dropped, control ticks never. Each image carries the frame record's index and
the wall-clock time of its capture. Counters (:meth:`stats`): ``captured``,
``dropped_busy`` (snapshot pipe full), ``skipped`` (renderer busy), ``rendered``,
``too_big`` (above the protocol's 1 MiB frame), ``superseded`` (a newer image came in the
same poll).
"""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
import time

from mdteleop.mujoco.render_worker import LEN, SKIPPED, SNAPSHOT
from mdteleop.net.protocol import MAX_FRAME_BYTES
from mdteleop.rt.devices import BackendUnavailable

JPEG_QUALITY = 80
START_TIMEOUT_S = 60.0  # building the scene and the GL context in the child (numba cache cold: tens of seconds)
READ_MAX = 1 << 20  # [bytes] read from the worker per poll


class MujocoCamera:
    """Images of ``robot`` (a ``MujocoRobot``) at ``width`` x ``height`` pixels; see the module docstring."""

    name = "mujoco"

    def __init__(self, sc, robot, width: int = 640, height: int = 480, quality: int = JPEG_QUALITY) -> None:
        from mdteleop.mujoco import default_gl

        self.width, self.height = int(width), int(height)
        env = dict(os.environ)
        env["MUJOCO_GL"] = default_gl()
        env.setdefault("LP_NUM_THREADS", "1")
        self._proc = subprocess.Popen([sys.executable, "-m", "mdteleop.mujoco.render_worker", str(self.width),
                                       str(self.height), str(int(quality))],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, close_fds=True)
        self._in = self._proc.stdin.fileno()
        self._out = self._proc.stdout.fileno()
        body = json.dumps(sc.model_dump(mode="json")).encode()
        os.write(self._in, LEN.pack(len(body)) + body)
        kind, msg = self._wait_ready()
        if kind != b"R":
            self.close()
            raise BackendUnavailable(f"--camera mujoco: {msg}")
        for fd in (self._in, self._out):
            fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_NONBLOCK)
        try:
            fcntl.fcntl(self._out, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        except OSError:
            pass
        self._buf = bytearray()
        self.counters = {"captured": 0, "dropped_busy": 0, "skipped": 0, "rendered": 0, "too_big": 0, "superseded": 0}
        self.error: str | None = None
        robot.set_capture_hook(self.capture)

    def _wait_ready(self) -> tuple[bytes, str]:
        import select

        end = time.monotonic() + START_TIMEOUT_S
        buf = b""
        while time.monotonic() < end:
            r, _, _ = select.select([self._out], [], [], 0.2)
            if r:
                chunk = os.read(self._out, 4096)
                if not chunk:
                    return b"E", "the render process ended before it was ready"
                buf += chunk
                if len(buf) >= LEN.size:
                    n = LEN.unpack_from(buf)[0]
                    if len(buf) >= LEN.size + n:
                        body = buf[LEN.size:LEN.size + n]
                        return body[:1], body[1:].decode(errors="replace")
            elif self._proc.poll() is not None:
                return b"E", f"the render process exited with status {self._proc.returncode}"
        return b"E", f"the render process was not ready within {START_TIMEOUT_S:g} s"

    def capture(self, frame_index: int, t_capture_s: float, qpos) -> None:
        """A frame captured by the world: hand its state to the renderer (never blocks)."""
        self.counters["captured"] += 1
        try:
            os.write(self._in, SNAPSHOT.pack(int(frame_index), time.time_ns(), *(float(v) for v in qpos[:7])))
        except (BlockingIOError, BrokenPipeError):
            self.counters["dropped_busy"] += 1

    @property
    def frames_in(self) -> int:
        return self.counters["rendered"]

    @property
    def frames_dropped(self) -> int:
        c = self.counters
        return c["dropped_busy"] + c["skipped"] + c["too_big"] + c["superseded"]

    def poll(self) -> tuple[int, bytes] | None:
        """The newest image (frame number, payload) finished since the last call, or None; never blocks."""
        try:
            chunk = os.read(self._out, READ_MAX)
        except BlockingIOError:
            chunk = b""
        if chunk:
            self._buf += chunk
        newest = None
        buf = self._buf
        while len(buf) >= LEN.size:
            n = LEN.unpack_from(buf)[0]
            if len(buf) < LEN.size + n:
                break
            kind = bytes(buf[LEN.size:LEN.size + 1])
            body = bytes(buf[LEN.size + 1:LEN.size + n])
            del buf[:LEN.size + n]
            if kind != b"F":
                if kind == b"E":
                    self.error = body.decode(errors="replace")
                continue
            self.counters["skipped"] += SKIPPED.unpack_from(body)[0]
            payload = body[SKIPPED.size:]
            self.counters["rendered"] += 1
            if len(payload) > MAX_FRAME_BYTES:
                self.counters["too_big"] += 1
                continue
            if newest is not None:
                self.counters["superseded"] += 1
            newest = (int.from_bytes(payload[4:8], "little"), payload)
        return newest

    def stats(self) -> dict[str, int | float]:
        return dict(self.counters)

    def close(self) -> None:
        p = getattr(self, "_proc", None)
        if p is None:
            return
        self._proc = None
        try:
            p.stdin.close()
        except OSError:
            pass
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        p.stdout.close()
