"""Camera back-ends of the TOP process (``mdteleop top --camera``): image frames for the console.

Two kinds of video reach the operator:

* **state frames** (``--camera sim``, the default): the robot back-end's ``VideoFrame``
  rows (what the frame shows: slave position, contact, deformation); the console draws the
  remote scene in 3D from them;
* **image frames** (every other back-end): JPEG pictures, sent as chunked VIDEO datagrams
  (``docs/protocol.md``) and shown by the console as they are. The state rows are sent as
  well (the metrics and the simulated operator use them).

Back-ends (:func:`check_camera_spec`): ``pattern`` (:class:`PatternCamera`, synthetic frames
that carry their frame number and capture time in black and white blocks, for latency
tests), ``opencv:N`` (:class:`OpenCvCamera`, device N through OpenCV, the optional
``opencv-python-headless`` package) and ``package.module:Class`` (a :class:`CameraBackend`
subclass, constructed as ``Class(width, height)``).

Capture and JPEG encoding (Pillow, libjpeg-turbo) run in a **camera worker process**
(``python -m mdteleop.rt.cameras``), never in the control loop's process: a grabbing or
encoding stall cannot delay a tick, and the GIL is not shared. The worker sends each
encoded frame over a Unix ``SOCK_SEQPACKET`` pair; the TOP loop (:class:`CameraFeed`) takes
the newest frame without blocking (older ones that wait are dropped: latest wins) and
:class:`VideoSender` sends at most :data:`CHUNKS_PER_TICK` VIDEO datagrams per tick (sealing
and a loopback ``sendto`` cost about 50 us each), so a frame of n chunks goes out over
ceil(n / 4) ticks; a newer frame replaces one still being sent. Frames up to
``CHUNKS_PER_TICK * 1352 B * rate / fps`` (180 kB at 1 kHz and 30 fps) keep up.

Image frame payload (:func:`encode_image_frame`, little-endian)::

    magic "MDJ1" | frame number u32 | capture time u64 [ns since the epoch, TOP host wall
    clock] | width u16 | height u16 | JPEG bytes
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import math
import os
import socket
import struct
import subprocess
import sys
import time
from abc import ABC, abstractmethod

import numpy as np

from mdteleop.rt.devices import BackendUnavailable, load_class

IMAGE_MAGIC = b"MDJ1"
IMAGE_HEAD = struct.Struct("<4sIQHH")
CHUNKS_PER_TICK = 4  # VIDEO datagrams sent per control tick at most
MAX_SIDE = 4096  # [px] largest image side accepted
WORKER_START_S = 20.0  # [s] the worker must report ready within this time (imports, opening the camera)
PATTERN_BITS = 56  # 16 bits frame number, 40 bits capture time [ms] mod 2^40


def pattern_block(width: int) -> int:
    """Side [px] of one code block of a pattern frame ``width`` px wide (16 px at most, 6 at least)."""
    return max(6, min(16, width // (PATTERN_BITS + 2)))


def encode_image_frame(frame_no: int, t_capture_ns: int, width: int, height: int, jpeg: bytes) -> bytes:
    """The VIDEO payload of one image frame (see the module docstring)."""
    return IMAGE_HEAD.pack(IMAGE_MAGIC, frame_no & 0xFFFFFFFF, int(t_capture_ns), width, height) + jpeg


def decode_image_header(payload: bytes) -> dict:
    """``{"frame", "t_capture_wall" [s], "width", "height", "offset"}`` (``ValueError`` when not an image frame)."""
    if len(payload) < IMAGE_HEAD.size + 4:
        raise ValueError(f"image frame of {len(payload)} bytes is too short")
    magic, no, t_ns, w, h = IMAGE_HEAD.unpack_from(payload)
    if magic != IMAGE_MAGIC:
        raise ValueError("not an image frame (magic)")
    if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE):
        raise ValueError(f"image size {w}x{h} out of range")
    if payload[IMAGE_HEAD.size:IMAGE_HEAD.size + 2] != b"\xff\xd8":
        raise ValueError("image frame does not hold a JPEG")
    return {"frame": no, "t_capture_wall": t_ns * 1e-9, "width": w, "height": h, "offset": IMAGE_HEAD.size}


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> (640, 480); ``ValueError`` naming the value."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--camera-size {text!r} is not WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= w <= MAX_SIDE and 16 <= h <= MAX_SIDE):
        raise ValueError(f"--camera-size {text!r}: each side must be in 16..{MAX_SIDE} px")
    return w, h


# ---- back-ends (they run in the worker process)


class CameraBackend(ABC):
    """A source of pictures for the worker: :meth:`capture` returns an (h, w, 3) uint8 RGB
    array of the configured size (the worker resizes others) and the capture time [ns,
    wall clock]; it may block until the next picture is there (a real camera paces itself)."""

    name = "camera"
    paced = False  # True: capture() waits for the camera's own frame clock

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)

    @abstractmethod
    def capture(self, frame_no: int) -> tuple[np.ndarray, int]:
        """(RGB image, capture time [ns since the epoch])."""

    def close(self) -> None:
        """Release the camera."""


class PatternCamera(CameraBackend):
    """Synthetic frames for latency tests: a moving gradient and bar (so motion shows), and a row
    of :data:`PATTERN_BITS` black/white blocks (:func:`pattern_block` px) at the top left between
    two white marker blocks: bits 0-15 the frame number, 16-55 the capture time in ms (mod 2^40),
    least significant first. :func:`decode_pattern` reads them back (from a decoded JPEG, a
    canvas or a screenshot)."""

    name = "pattern"

    def __init__(self, width: int, height: int) -> None:
        super().__init__(width, height)
        self.block = pattern_block(width)
        need = (PATTERN_BITS + 2) * self.block
        if width < need or height < 3 * self.block:
            raise ValueError(f"camera 'pattern' needs at least {need}x{3 * self.block} px, got {width}x{height}")
        y, x = np.mgrid[0:height, 0:width]
        self._base = ((x * 255) // max(1, width - 1)).astype(np.uint8), ((y * 255) // max(1, height - 1)).astype(np.uint8)

    def capture(self, frame_no: int) -> tuple[np.ndarray, int]:
        t_ns = time.time_ns()
        gx, gy = self._base
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        img[..., 0] = gx
        img[..., 1] = gy
        img[..., 2] = (frame_no * 4) & 0xFF
        bar = (frame_no * 8) % self.width
        img[3 * self.block:, bar:bar + 12] = 255
        draw_code(img, pattern_bits(frame_no, t_ns // 1_000_000), self.block)
        return img, t_ns


def pattern_bits(frame_no: int, t_ms: int) -> list[int]:
    v = (frame_no & 0xFFFF) | ((t_ms & ((1 << 40) - 1)) << 16)
    return [(v >> i) & 1 for i in range(PATTERN_BITS)]


def draw_code(img: np.ndarray, bits: list[int], b: int) -> None:
    img[0:2 * b, 0:(len(bits) + 2) * b] = 0
    img[b // 2:b // 2 + b, 0:b] = 255  # start marker
    for i, bit in enumerate(bits):
        img[b // 2:b // 2 + b, (i + 1) * b:(i + 2) * b] = 255 if bit else 0
    img[b // 2:b // 2 + b, (len(bits) + 1) * b:(len(bits) + 2) * b] = 255  # end marker


def decode_pattern(rgb: np.ndarray, width: int | None = None) -> tuple[int, int] | None:
    """(frame number, capture time [ms] mod 2^40) from a pattern image, possibly scaled (``width``
    the source frame's width [px], default the image's); None when the markers are not there."""
    src_w = width or rgb.shape[1]
    b = pattern_block(src_w) * rgb.shape[1] / src_w
    y = int(b)  # centre row of the code blocks
    if y >= rgb.shape[0]:
        return None

    def lum(i: int) -> float:
        x = int((i + 0.5) * b)
        if x >= rgb.shape[1]:
            return -1.0
        return float(np.mean(rgb[y, x, :3]))

    if lum(0) < 128 or lum(PATTERN_BITS + 1) < 128:
        return None
    v = 0
    for i in range(PATTERN_BITS):
        if lum(i + 1) >= 128:
            v |= 1 << i
    return v & 0xFFFF, v >> 16


class OpenCvCamera(CameraBackend):
    """Camera ``index`` through OpenCV (``pip install opencv-python-headless``); frames BGR -> RGB."""

    name = "opencv"
    paced = True

    def __init__(self, width: int, height: int, index: int = 0) -> None:
        super().__init__(width, height)
        try:
            import cv2
        except ImportError:
            raise BackendUnavailable("camera 'opencv' needs OpenCV: pip install opencv-python-headless") from None
        self._cv2 = cv2
        self._cap = cv2.VideoCapture(int(index))
        if not self._cap.isOpened():
            raise BackendUnavailable(f"camera 'opencv:{index}': the device could not be opened")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)

    def capture(self, frame_no: int) -> tuple[np.ndarray, int]:
        ok, bgr = self._cap.read()
        t_ns = time.time_ns()
        if not ok:
            raise BackendUnavailable("camera 'opencv': reading a frame failed")
        return bgr[..., ::-1], t_ns

    def close(self) -> None:
        self._cap.release()


def check_camera_spec(spec: str) -> str:
    """Validate ``--camera`` before anything starts; returns the spec. ``ValueError`` for a bad
    name, :class:`BackendUnavailable` for a missing optional library (both one line)."""
    if spec in ("sim", "pattern"):
        return spec
    if spec.startswith("opencv"):
        _, _, idx = spec.partition(":")
        if idx and not idx.isdigit():
            raise ValueError(f"--camera {spec!r}: the device index must be a number, e.g. opencv:0")
        if importlib.util.find_spec("cv2") is None:
            raise BackendUnavailable(f"--camera {spec}: OpenCV is not installed (pip install opencv-python-headless)")
        return spec
    load_class(spec, CameraBackend, "camera", ("sim", "pattern", "opencv:N"))
    return spec


def make_camera(spec: str, width: int, height: int) -> CameraBackend:
    if spec == "pattern":
        return PatternCamera(width, height)
    if spec.startswith("opencv"):
        _, _, idx = spec.partition(":")
        return OpenCvCamera(width, height, int(idx or 0))
    return load_class(spec, CameraBackend, "camera", ("sim", "pattern", "opencv:N"))(width, height)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="JPEG", quality=int(quality), optimize=False)
    return buf.getvalue()


# ---- the worker process


def _worker(fd: int, spec: str, width: int, height: int, fps: float, quality: int) -> int:
    sock = socket.socket(fileno=fd)
    try:
        cam = make_camera(spec, width, height)
        from PIL import Image  # noqa: F401 - fail here, not at the first frame
    except (ValueError, BackendUnavailable, ImportError) as e:
        sock.send(b"E" + str(e).encode()[:1000])
        return 2
    sock.send(b"R")
    sock.setblocking(False)
    period = 1.0 / fps
    nxt = time.monotonic()
    n = 0
    try:
        while True:
            if not cam.paced:
                nxt += period
                wait = nxt - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                else:
                    nxt = time.monotonic()  # fell behind: no burst of catch-up frames
            rgb, t_ns = cam.capture(n)
            if rgb.shape[0] != height or rgb.shape[1] != width:
                from PIL import Image

                rgb = np.asarray(Image.fromarray(np.ascontiguousarray(rgb)).resize((width, height)))
            payload = encode_image_frame(n, t_ns, width, height, encode_jpeg(np.ascontiguousarray(rgb), quality))
            try:
                sock.send(b"F" + payload)
            except BlockingIOError:
                pass  # the TOP has not taken the previous frames: this one is dropped
            except OSError:
                return 0  # the TOP is gone
            n += 1
    except BackendUnavailable as e:
        try:
            sock.send(b"E" + str(e).encode()[:1000])
        except OSError:
            pass
        return 1
    finally:
        cam.close()


class CameraFeed:
    """The TOP's end of a camera worker: starts it, waits until it is ready, and hands out the
    newest encoded frame without blocking (:meth:`poll`)."""

    def __init__(self, spec: str, *, width: int = 640, height: int = 480, fps: float = 30.0, quality: int = 75) -> None:
        if not (math.isfinite(fps) and 0 < fps <= 240):
            raise ValueError(f"camera fps {fps} not in (0, 240]")
        if not 1 <= quality <= 100:
            raise ValueError(f"--camera-quality {quality} not in 1..100")
        self.spec = spec
        self.width, self.height, self.fps, self.quality = width, height, fps, quality
        self.frames_in = 0
        self.frames_dropped = 0  # frames replaced by a newer one before the TOP took them
        self.error: str | None = None
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        for s in (a, b):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self._sock = a
        b.set_inheritable(True)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mdteleop.rt.cameras", "--fd", str(b.fileno()), "--spec", spec, "--size",
             f"{width}x{height}", "--fps", repr(float(fps)), "--quality", str(quality)],
            pass_fds=[b.fileno()], stdin=subprocess.DEVNULL, env=env)
        b.close()
        a.settimeout(WORKER_START_S)
        try:
            first = a.recv(4096)
        except (TimeoutError, OSError):
            first = b"Eno answer from the camera worker within %d s" % WORKER_START_S
        if first[:1] != b"R":
            self.close()
            raise BackendUnavailable(f"camera {spec!r}: {(first[1:] or b'the worker exited').decode(errors='replace')}")
        a.setblocking(False)
        self._max = IMAGE_HEAD.size + 1 + (1 << 20)

    def poll(self) -> tuple[int, bytes] | None:
        """The newest frame (frame number, VIDEO payload) that arrived since the last call, or None."""
        newest = None
        for _ in range(64):
            try:
                data = self._sock.recv(self._max)
            except BlockingIOError:
                break
            except OSError:
                break
            if not data:
                break
            if data[:1] == b"F" and len(data) > IMAGE_HEAD.size + 1:
                if newest is not None:
                    self.frames_dropped += 1
                self.frames_in += 1
                payload = data[1:]
                newest = (IMAGE_HEAD.unpack_from(payload)[1], payload)
            elif data[:1] == b"E":
                self.error = data[1:].decode(errors="replace")
        return newest

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class VideoSender:
    """Paces image frames onto a :class:`~mdteleop.net.link.Link`: at most ``chunks_per_tick``
    VIDEO datagrams per :meth:`tick`; a newer frame replaces the rest of an older one."""

    def __init__(self, camera: CameraFeed, chunks_per_tick: int = CHUNKS_PER_TICK) -> None:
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


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mdteleop.rt.cameras", description="camera worker of 'mdteleop top'")
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--spec", required=True)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--quality", type=int, default=75)
    a = ap.parse_args(argv)
    w, h = parse_size(a.size)
    return _worker(a.fd, a.spec, w, h, a.fps, a.quality)


if __name__ == "__main__":  # pragma: no cover - started by CameraFeed
    sys.exit(_main())
