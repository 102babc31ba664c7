"""Camera image frames of the TOP process (``top --camera``), sent on the video stream.

The TOP's video stream has two parts: the frame *records* (``core.messages`` VIDEO rows:
what frame ``i`` shows and its capture time, as DATA rows, which the OP's station, the
simulated operator and the metrics use) and, when an image camera is selected, the frame
*images*: JPEG pictures as chunked VIDEO datagrams (``net.protocol.split_frame``,
``Link.send_frame``).

A camera feed produces encoded images outside the control loop's thread (a child process)
and hands them over through ``poll()``, which the TOP tick calls and which never blocks:
the newest image since the last call, or None (older ones are dropped: latest wins). A
camera that cannot keep up drops frames, never control ticks. :class:`VideoSender` sends
what ``poll`` gives.

Image payload (:func:`encode_image_frame`, little-endian)::

    magic "MDJ1" | frame number u32 | capture time u64 [ns since the epoch, TOP host wall
    clock] | width u16 | height u16 | JPEG bytes

(for ``--camera mujoco`` the frame number is the frame record's index ``V_FRAME``).

Back-ends: ``sim`` (default: frame records only), ``mujoco``
(``mdteleop.mujoco.camera.MujocoCamera``, the MuJoCo robot's scene rendered off screen;
needs ``--robot mujoco``).
"""

from __future__ import annotations

import struct

IMAGE_MAGIC = b"MDJ1"
IMAGE_HEAD = struct.Struct("<4sIQHH")
MAX_SIDE = 1920  # [px] largest --camera-size side
MIN_SIDE = 16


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


class VideoSender:
    """Sends a camera feed's newest image on a link each tick (all its chunks at once), and counts."""

    def __init__(self, camera) -> None:
        self.camera = camera
        self.frames_sent = 0
        self.datagrams = 0

    def tick(self, link) -> None:
        new = self.camera.poll()
        if new is None or not link.established:
            return
        self.datagrams += link.send_frame(new[0], new[1])
        self.frames_sent += 1

    def counters(self) -> dict:
        return {"camera_frames_in": self.camera.frames_in, "camera_frames_dropped": self.camera.frames_dropped,
                "camera_frames_sent": self.frames_sent, "camera_datagrams": self.datagrams}

    def close(self) -> None:
        self.camera.close()


def make_video(spec: str, sc, robot, width: int = 640, height: int = 480) -> VideoSender | None:
    """The image video of camera ``spec`` for the TOP's ``robot`` (None for ``sim``: records only).
    ``ValueError`` for a bad name or combination; ``BackendUnavailable`` when a library is missing."""
    if spec == "sim":
        return None
    if spec == "mujoco":
        if getattr(robot, "name", "") != "mujoco":
            raise ValueError(f"--camera mujoco renders the MuJoCo scene: it needs --robot mujoco (got --robot {robot.name})")
        from mdteleop.mujoco.camera import MujocoCamera

        return VideoSender(MujocoCamera(sc, robot, width, height))
    raise ValueError(f"--camera {spec!r} is not one of sim, mujoco")
