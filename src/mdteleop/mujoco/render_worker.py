"""Child process of :class:`mdteleop.mujoco.camera.MujocoCamera`: renders and encodes frames.

``python -m mdteleop.mujoco.render_worker WIDTH HEIGHT QUALITY`` reads from stdin a
length-prefixed scenario (JSON), builds the same scene as the TOP's MuJoCo robot, and
answers on stdout ``R`` (ready) or ``E`` + one line (cannot render: no MuJoCo, no OpenGL
back-end). Then it reads state snapshots (``SNAPSHOT``: frame index, capture time [ns, wall
clock], the arm's 7 joint angles [rad]) and, for the newest one available each time it is free,
renders the fixed scene camera off screen (no shadows, no reflections), encodes JPEG and
writes ``F`` + the image payload (``rt.camera_feed.encode_image_frame``). Snapshots it had no
time for are skipped (latest wins) and counted in each frame message. Termination
signals are ignored; it ends at end-of-file of its stdin, as the parent's end decides.
Only the parent writes its stdin (a pipe it made), never the network.
"""

from __future__ import annotations

import io
import json
import os
import select
import signal
import struct
import sys

LEN = struct.Struct("<I")
SNAPSHOT = struct.Struct("<IQ7d")  # frame index, capture time [ns, wall clock], q [rad]
SKIPPED = struct.Struct("<I")


def _read_exact(fd: int, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def _send(out, kind: bytes, body: bytes) -> None:
    out.write(LEN.pack(len(body) + 1) + kind + body)
    out.flush()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if s is not None:
            signal.signal(s, signal.SIG_IGN)
    try:
        os.nice(10)  # the control loops come first
    except OSError:
        pass
    width, height, quality = int(args[0]), int(args[1]), int(args[2])
    fd = sys.stdin.fileno()
    out = sys.stdout.buffer
    head = _read_exact(fd, LEN.size)
    if head is None:
        return 0
    body = _read_exact(fd, LEN.unpack(head)[0])
    try:
        from mdteleop.config import Scenario
        from mdteleop.mujoco import GL_HINT, INSTALL_HINT, default_gl

        try:
            import mujoco
        except ImportError as e:
            _send(out, b"E", f"MuJoCo is not installed ({e}): {INSTALL_HINT}".encode())
            return 0
        from PIL import Image

        from mdteleop.mujoco.scene import build_scene
        from mdteleop.rt.camera_feed import encode_image_frame

        sc = Scenario.model_validate(json.loads(body))
        scene = build_scene(sc, width, height)
        model = scene.model
        data = mujoco.MjData(model)
        try:
            renderer = mujoco.Renderer(model, height, width)
        except Exception as e:  # no EGL/OSMesa, no display for GLFW
            _send(out, b"E", f"cannot render with MUJOCO_GL={default_gl()} ({' '.join(str(e).split())}); {GL_HINT}".encode())
            return 0
        flags = renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        cam = model.camera(scene.camera).id
    except Exception as e:  # noqa: BLE001 - anything that stops rendering is one line to the parent
        _send(out, b"E", f"camera worker failed to start: {' '.join(str(e).split())}".encode())
        return 0
    _send(out, b"R", b"")
    pending = b""
    buf = io.BytesIO()
    eof = False
    while not eof:
        if len(pending) < SNAPSHOT.size:
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                return 0
            pending += chunk
        while select.select([fd], [], [], 0)[0]:  # take everything that is there: the newest wins
            more = os.read(fd, 1 << 16)
            if not more:
                eof = True
                break
            pending += more
        n = len(pending) // SNAPSHOT.size
        if n == 0:
            continue
        newest = pending[(n - 1) * SNAPSHOT.size:n * SNAPSHOT.size]
        pending = pending[n * SNAPSHOT.size:]
        idx, t, *q = SNAPSHOT.unpack(newest)
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        renderer.update_scene(data, camera=cam)
        rgb = renderer.render()
        buf.seek(0)
        buf.truncate()
        Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
        try:
            _send(out, b"F", SKIPPED.pack(n - 1) + encode_image_frame(idx, t, width, height, buf.getvalue()))
        except BrokenPipeError:
            return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
