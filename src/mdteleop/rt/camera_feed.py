"""Camera image frames of the TOP process (``top --camera``), sent on the video stream.

The TOP's video stream has two parts: the frame *records* (``core.messages`` VIDEO rows:
what frame ``i`` shows and its capture time, as DATA rows, which the OP's station, the
simulated operator, the console's 3D scene and the metrics use) and, when an image camera
is selected, the frame *images*: JPEG pictures as chunked VIDEO datagrams
(``net.protocol.split_frame``, ``Link.send_video_chunks``), which the console shows as they are.

One design for every image camera:

* a **camera feed** hands the TOP tick the newest encoded image through ``poll()``, which
  never blocks (older ones are dropped: latest wins), and counts (``frames_in``,
  ``frames_dropped``, ``stats()``); ``close()`` ends it;
* :class:`CameraFeed` is the feed of every camera that captures or renders pictures: the
  capture (or rendering) and the JPEG encoding run in one **camera worker process**
  (``python -m mdteleop.rt.camera_feed``, nice 10, termination signals ignored: it ends
  when the TOP closes its socket), never in the control loop's process, so a grabbing,
  rendering or encoding stall cannot delay a tick and the GIL is not shared. The two ends
  talk over a Unix ``SOCK_SEQPACKET`` pair. A free-running back-end (``pattern``,
  ``opencv:N``, ``package.module:Class``) is paced by the worker at the scenario's frame
  rate (or by the camera itself); a *triggered* back-end (``mujoco``) renders the state
  snapshots the TOP sends with :meth:`CameraFeed.trigger` at each captured frame (never
  blocking: a full socket drops the snapshot; the worker renders the newest and skips the
  others). The back-ends are in :mod:`mdteleop.rt.cameras` and ``mdteleop.mujoco.camera``;
* a ROS 2 robot's camera (``ros2.robot.Ros2Camera``) is a feed of already encoded images;
* :class:`VideoSender` (the one pacing and chunking) sends at most :data:`CHUNKS_PER_TICK`
  VIDEO datagrams per tick (sealing and a loopback ``sendto`` cost about 50 us each), so a
  frame of n chunks goes out over ceil(n / 4) ticks; a newer frame replaces one still being
  sent. Frames up to ``CHUNKS_PER_TICK * 1352 B * rate / fps`` (180 kB at 1 kHz and 30 fps)
  keep up.

Image payload (:func:`encode_image_frame`, little-endian)::

    magic "MDJ1" | frame number u32 | capture time u64 [ns since the epoch, TOP host wall
    clock] | width u16 | height u16 | JPEG bytes

(for ``--camera mujoco`` the frame number is the frame record's index ``V_FRAME``).

Worker messages (one per datagram): TOP -> worker ``C`` + JSON (spec, size, fps, quality,
the scenario), then ``S`` + snapshot bytes (triggered back-ends); worker -> TOP ``R``
(ready) or ``E`` + one line, then ``F`` + skipped u32 (pictures it dropped since the last
frame: renderer busy, socket full, frame above the protocol's 1 MiB) + the image payload.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time

IMAGE_MAGIC = b"MDJ1"
IMAGE_HEAD = struct.Struct("<4sIQHH")
SKIPPED = struct.Struct("<I")
MAX_SIDE = 1920  # [px] largest --camera-size side
MIN_SIDE = 16
CHUNKS_PER_TICK = 4  # VIDEO datagrams sent per control tick at most
WORKER_START_S = 60.0  # [s] the worker must be ready within this (imports, opening a camera, a GL context)
SOCKET_BUF = 1 << 21  # [bytes] socket buffers of the worker pair (the kernel may cap them; bigger frames are dropped)
POLL_MAX = 64  # messages taken per poll at most


def encode_image_frame(frame_no: int, t_capture_ns: int, width: int, height: int, jpeg: bytes) -> bytes:
    """The VIDEO payload of one image frame (see the module docstring)."""
    return IMAGE_HEAD.pack(IMAGE_MAGIC, frame_no & 0xFFFFFFFF, int(t_capture_ns), width, height) + jpeg


def decode_image_header(payload: bytes) -> dict:
    """``{"frame", "t_capture_wall" [s], "width", "height", "offset"}``; ``ValueError`` when not an image frame."""
    if len(payload) < IMAGE_HEAD.size + 4:
        raise ValueError(f"image frame of {len(payload)} bytes is too short")
    magic, no, t_ns, w, h = IMAGE_HEAD.unpack_from(payload)
    if magic != IMAGE_MAGIC:
        raise ValueError("not an image frame (magic)")
    if not (0 < w <= 4096 and 0 < h <= 4096):
        raise ValueError(f"image size {w}x{h} out of range")
    if payload[IMAGE_HEAD.size:IMAGE_HEAD.size + 2] != b"\xff\xd8":
        raise ValueError("image frame does not hold a JPEG")
    return {"frame": no, "t_capture_wall": t_ns * 1e-9, "width": w, "height": h, "offset": IMAGE_HEAD.size}


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> (640, 480); ``ValueError`` naming the value (each side 16..1920 px)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--camera-size {text!r} is not WIDTHxHEIGHT, e.g. 640x480") from None
    if not (MIN_SIDE <= w <= MAX_SIDE and MIN_SIDE <= h <= MAX_SIDE):
        raise ValueError(f"--camera-size {text!r}: each side must be in {MIN_SIDE}..{MAX_SIDE} px")
    return w, h


def encode_jpeg(rgb, quality: int) -> bytes:
    """JPEG bytes of an (h, w, 3) uint8 RGB array (Pillow, libjpeg-turbo)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="JPEG", quality=int(quality), optimize=False)
    return buf.getvalue()


class CameraFeed:
    """The TOP's end of a camera worker process (see the module docstring): starts it, waits
    until it is ready, hands out the newest encoded frame without blocking (:meth:`poll`) and,
    for a triggered back-end, passes state snapshots to it without blocking (:meth:`trigger`).

    ``spec`` a camera name (``rt.cameras.check_camera_spec``), ``fps`` [1/s] the pacing of a
    free-running back-end (0 < fps <= 240), ``quality`` JPEG quality 1..100, ``scenario``
    what a back-end that draws the simulated world builds it from, ``env`` extra environment
    of the worker. ``BackendUnavailable`` (one line) when the worker cannot start."""

    def __init__(self, spec: str, *, width: int = 640, height: int = 480, fps: float = 30.0, quality: int = 75,
                 scenario=None, env: dict | None = None) -> None:
        from mdteleop.net.protocol import MAX_FRAME_BYTES
        from mdteleop.rt.devices import BackendUnavailable

        if not (math.isfinite(fps) and 0 < fps <= 240):
            raise ValueError(f"camera fps {fps} not in (0, 240]")
        if not 1 <= quality <= 100:
            raise ValueError(f"--camera-quality {quality} not in 1..100")
        self.spec = spec
        self.width, self.height, self.fps, self.quality = int(width), int(height), float(fps), int(quality)
        self.counters = {"captured": 0, "dropped_busy": 0, "skipped": 0, "rendered": 0, "superseded": 0}
        self.error: str | None = None
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        for s in (a, b):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUF)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUF)
        self._sock = a
        self._max = MAX_FRAME_BYTES + IMAGE_HEAD.size + 64
        b.set_inheritable(True)
        penv = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen([sys.executable, "-m", "mdteleop.rt.camera_feed", "--fd", str(b.fileno())],
                                     pass_fds=[b.fileno()], stdin=subprocess.DEVNULL, env=penv)
        b.close()
        conf = {"spec": spec, "width": self.width, "height": self.height, "fps": self.fps, "quality": self.quality,
                "scenario": scenario.model_dump(mode="json") if scenario is not None else None}
        a.settimeout(WORKER_START_S)
        try:
            a.send(b"C" + json.dumps(conf).encode())
            first = a.recv(4096)
        except (TimeoutError, OSError):
            first = b"Eno answer from the camera worker within %d s" % WORKER_START_S
        if first[:1] != b"R":
            self.close()
            why = (first[1:] or b"the camera worker exited").decode(errors="replace")
            raise BackendUnavailable(f"--camera {spec}: {why}" if not why.startswith("--camera") else why)
        a.setblocking(False)

    @property
    def frames_in(self) -> int:
        return self.counters["rendered"]

    @property
    def frames_dropped(self) -> int:
        c = self.counters
        return c["dropped_busy"] + c["skipped"] + c["superseded"]

    def trigger(self, snapshot: bytes) -> None:
        """Hand a state snapshot to a triggered back-end; never blocks (a full socket drops it)."""
        self.counters["captured"] += 1
        try:
            self._sock.send(b"S" + snapshot)
        except (BlockingIOError, OSError):
            self.counters["dropped_busy"] += 1

    def poll(self) -> tuple[int, bytes] | None:
        """The newest frame (frame number, VIDEO payload) that arrived since the last call, or None; never blocks."""
        newest = None
        for _ in range(POLL_MAX):
            try:
                data = self._sock.recv(self._max)
            except (BlockingIOError, OSError):
                break
            if not data:
                break
            if data[:1] == b"F" and len(data) > 1 + SKIPPED.size + IMAGE_HEAD.size:
                self.counters["skipped"] += SKIPPED.unpack_from(data, 1)[0]
                self.counters["rendered"] += 1
                if newest is not None:
                    self.counters["superseded"] += 1
                payload = data[1 + SKIPPED.size:]
                newest = (IMAGE_HEAD.unpack_from(payload)[1], payload)
            elif data[:1] == b"E":
                self.error = data[1:].decode(errors="replace")
        return newest

    def stats(self) -> dict[str, int]:
        return dict(self.counters)

    def close(self) -> None:
        try:
            self._sock.close()  # the worker ends at the closed socket
        except OSError:
            pass
        p = self.proc
        if p.poll() is None:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class VideoSender:
    """Paces a camera feed's images onto a :class:`~mdteleop.net.link.Link`: at most
    ``chunks_per_tick`` VIDEO datagrams per :meth:`tick`; a newer frame replaces the rest of an older one."""

    def __init__(self, camera, chunks_per_tick: int = CHUNKS_PER_TICK) -> None:
        from mdteleop.net.protocol import split_frame

        self._split = split_frame
        self.camera = camera
        self.chunks_per_tick = int(chunks_per_tick)
        self._pending: list = []
        self.frames_sent = 0
        self.frames_superseded = 0
        self.datagrams = 0

    def tick(self, link) -> None:
        new = self.camera.poll()
        if new is not None:
            if self._pending:
                self.frames_superseded += 1
            self._pending = self._split(new[0], new[1])
        if not self._pending or not link.established:
            return
        part, self._pending = self._pending[:self.chunks_per_tick], self._pending[self.chunks_per_tick:]
        self.datagrams += link.send_video_chunks(part)
        if not self._pending:
            self.frames_sent += 1

    def counters(self) -> dict:
        return {"camera_frames_in": self.camera.frames_in, "camera_frames_dropped": self.camera.frames_dropped,
                "camera_frames_sent": self.frames_sent, "camera_frames_superseded": self.frames_superseded,
                "camera_datagrams": self.datagrams}

    def close(self) -> None:
        self.camera.close()


def make_video(spec: str, sc, robot, width: int = 640, height: int = 480, quality: int = 75) -> VideoSender | None:
    """The image video of camera ``spec`` for the TOP's ``robot`` (None for ``sim`` without a robot
    camera: frame records only). ``ValueError`` for a bad name or combination;
    ``BackendUnavailable`` (one line) when a library is missing or the worker cannot start."""
    if spec == "sim":
        cam = getattr(robot, "camera", None)  # a ROS 2 robot's own camera images
        return VideoSender(cam) if cam is not None else None
    if spec == "mujoco":
        if getattr(robot, "name", "") != "mujoco":
            raise ValueError(f"--camera mujoco renders the MuJoCo scene: it needs --robot mujoco (got --robot {robot.name})")
        from mdteleop.mujoco.camera import mujoco_feed

        return VideoSender(mujoco_feed(sc, robot, width, height, quality))
    from mdteleop.rt.cameras import check_camera_spec

    check_camera_spec(spec)
    return VideoSender(CameraFeed(spec, width=width, height=height, fps=sc.world.fps, quality=quality, scenario=sc))


# ---- the worker process


def _send(sock: socket.socket, data: bytes) -> bool:
    """Send without blocking; False when the message was dropped (socket full or too big)."""
    try:
        sock.send(data, socket.MSG_DONTWAIT)
        return True
    except (BlockingIOError, OSError) as e:
        if isinstance(e, (BrokenPipeError, ConnectionResetError)):
            raise
        return False


# The largest snapshot a triggered back-end takes [bytes]: a MuJoCo snapshot carries the session's
# scenario as JSON (~2 kB; a handshake's scenario fits one datagram, < 64 kB).
TRIGGER_MAX = 1 << 17


def _worker(fd: int) -> int:
    from mdteleop.rt.devices import BackendUnavailable

    sock = socket.socket(fileno=fd)
    try:
        conf = json.loads(sock.recv(1 << 20)[1:])
        from mdteleop.rt.cameras import make_backend

        cam = make_backend(conf["spec"], conf["width"], conf["height"], conf.get("scenario"))
    except (ValueError, KeyError, BackendUnavailable, ImportError) as e:
        sock.send(b"E" + " ".join(str(e).split()).encode()[:1000])
        return 2
    except Exception as e:  # noqa: BLE001 - anything that stops the camera is one line to the TOP
        sock.send(b"E" + f"camera worker failed to start: {' '.join(str(e).split())}".encode()[:1000])
        return 2
    sock.send(b"R")
    width, height, quality = conf["width"], conf["height"], conf["quality"]
    period = 1.0 / conf["fps"]
    nxt = time.monotonic()
    n = 0
    skipped = 0
    try:
        while True:
            if cam.triggered:
                msgs = [sock.recv(TRIGGER_MAX)]
                if not msgs[0]:
                    return 0
                while True:  # take every snapshot that waits: the newest wins
                    try:
                        m = sock.recv(TRIGGER_MAX, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        break
                    if not m:
                        return 0
                    msgs.append(m)
                snaps = [m[1:] for m in msgs if m[:1] == b"S"]
                if not snaps:
                    continue
                skipped += len(snaps) - 1
                frame_no, rgb, t_ns = cam.render(snaps[-1])
            else:
                if not cam.paced:
                    nxt += period
                    wait = nxt - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    else:
                        nxt = time.monotonic()  # fell behind: no burst of catch-up frames
                rgb, t_ns = cam.capture(n)
                frame_no = n
                n += 1
            if rgb.shape[0] != height or rgb.shape[1] != width:
                import numpy as np
                from PIL import Image

                rgb = np.asarray(Image.fromarray(np.ascontiguousarray(rgb)).resize((width, height)))
            payload = encode_image_frame(frame_no, t_ns, width, height, encode_jpeg(rgb, quality))
            if _send(sock, b"F" + SKIPPED.pack(skipped) + payload):
                skipped = 0
            else:
                skipped += 1  # the TOP has not taken the last frames, or the frame is too big: dropped
    except (BrokenPipeError, ConnectionResetError):
        return 0  # the TOP is gone
    except BackendUnavailable as e:
        try:
            sock.send(b"E" + str(e).encode()[:1000], socket.MSG_DONTWAIT)
        except OSError:
            pass
        return 1
    finally:
        cam.close()


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mdteleop.rt.camera_feed", description="camera worker of 'mdteleop top'")
    ap.add_argument("--fd", type=int, required=True)
    a = ap.parse_args(argv)
    for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if s is not None:
            signal.signal(s, signal.SIG_IGN)  # it ends when the TOP closes the socket
    try:
        os.nice(10)  # the control loops come first
    except OSError:
        pass
    return _worker(a.fd)


if __name__ == "__main__":  # pragma: no cover - started by CameraFeed
    sys.exit(_main())
