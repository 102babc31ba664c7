"""Camera back-ends of the TOP process (``mdteleop top --camera``): the pictures of image frames.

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
``opencv-python-headless`` package), ``mujoco`` (``mdteleop.mujoco.camera.MujocoRender``,
the MuJoCo robot's scene rendered off screen; needs ``--robot mujoco``) and
``package.module:Class`` (a :class:`CameraBackend` subclass, constructed as
``Class(width, height)``).

They all run in the camera worker process of :mod:`mdteleop.rt.camera_feed` (capture or
rendering, JPEG encoding, pacing), which also holds the image payload format and the
sender that paces the chunks onto the link.
"""

from __future__ import annotations

import importlib.util
import time
from abc import ABC, abstractmethod

import numpy as np

from mdteleop.rt.devices import BackendUnavailable, load_class

PATTERN_BITS = 56  # 16 bits frame number, 40 bits capture time [ms] mod 2^40


def pattern_block(width: int) -> int:
    """Side [px] of one code block of a pattern frame ``width`` px wide (16 px at most, 6 at least)."""
    return max(6, min(16, width // (PATTERN_BITS + 2)))


# ---- back-ends (they run in the worker process)


class CameraBackend(ABC):
    """A source of pictures for the worker: :meth:`capture` returns an (h, w, 3) uint8 RGB
    array of the configured size (the worker resizes others) and the capture time [ns,
    wall clock]; it may block until the next picture is there (a real camera paces itself)."""

    name = "camera"
    paced = False  # True: capture() waits for the camera's own frame clock
    triggered = False  # True: render() draws the TOP's state snapshots instead (see rt.camera_feed)

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)

    @abstractmethod
    def capture(self, frame_no: int) -> tuple[np.ndarray, int]:
        """(RGB image, capture time [ns since the epoch])."""

    def render(self, snapshot: bytes) -> tuple[int, np.ndarray, int]:
        """A triggered back-end: (frame number, RGB image, capture time [ns]) of a snapshot the TOP sent."""
        raise NotImplementedError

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


NAMES = ("sim", "pattern", "opencv:N", "mujoco")


def check_camera_spec(spec: str) -> str:
    """Validate ``--camera`` before anything starts; returns the spec. ``ValueError`` for a bad
    name, :class:`BackendUnavailable` for a missing optional library (both one line)."""
    if spec in ("sim", "pattern", "mujoco"):
        return spec
    if spec.startswith("opencv"):
        _, _, idx = spec.partition(":")
        if idx and not idx.isdigit():
            raise ValueError(f"--camera {spec!r}: the device index must be a number, e.g. opencv:0")
        if importlib.util.find_spec("cv2") is None:
            raise BackendUnavailable(f"--camera {spec}: OpenCV is not installed (pip install opencv-python-headless)")
        return spec
    load_class(spec, CameraBackend, "--camera", NAMES)
    return spec


def make_backend(spec: str, width: int, height: int, scenario: dict | None = None) -> CameraBackend:
    """The back-end of ``spec`` (in the worker process); ``scenario`` (JSON form) for ``mujoco``."""
    if spec == "pattern":
        return PatternCamera(width, height)
    if spec.startswith("opencv"):
        _, _, idx = spec.partition(":")
        return OpenCvCamera(width, height, int(idx or 0))
    if spec == "mujoco":
        from mdteleop.config import Scenario
        from mdteleop.mujoco.camera import MujocoRender

        return MujocoRender(width, height, Scenario.model_validate(scenario or {}))
    return load_class(spec, CameraBackend, "--camera", NAMES)(width, height)
