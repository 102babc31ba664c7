"""TOP camera back-ends: the pattern survives JPEG, the worker paces itself, frames are paced onto the link."""

import io
import time

import numpy as np
import pytest
from PIL import Image

from mdteleop.rt.camera_feed import (
    CameraFeed,
    VideoSender,
    decode_image_header,
    encode_image_frame,
    encode_jpeg,
    parse_size,
)
from mdteleop.rt.cameras import PatternCamera, check_camera_spec, decode_pattern
from mdteleop.rt.devices import BackendUnavailable


def test_pattern_carries_frame_number_and_capture_time_through_jpeg_and_scaling():
    cam = PatternCamera(640, 480)
    img, t_ns = cam.capture(4321)
    jpeg = encode_jpeg(img, 60)
    payload = encode_image_frame(4321, t_ns, 640, 480, jpeg)
    head = decode_image_header(payload)
    assert head["frame"] == 4321 and head["t_capture_wall"] == pytest.approx(t_ns * 1e-9)
    back = np.asarray(Image.open(io.BytesIO(payload[head["offset"]:])))
    assert decode_pattern(back) == (4321, (t_ns // 1_000_000) % (1 << 40))
    shown = np.asarray(Image.fromarray(back).resize((720, 540)))  # as a page scales it
    assert decode_pattern(shown, width=640) == (4321, (t_ns // 1_000_000) % (1 << 40))
    with pytest.raises(ValueError):
        decode_image_header(b"MDJ0" + payload[4:])


def test_camera_specs_and_sizes_are_checked():
    assert check_camera_spec("pattern") == "pattern"
    for bad in ("nosuch", "opencv:x", "os:path"):
        with pytest.raises((ValueError, BackendUnavailable)):
            check_camera_spec(bad)
    assert parse_size("320x240") == (320, 240)
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        parse_size("big")


class _Link:
    established = True

    def __init__(self):
        self.sent = []

    def send_video_chunks(self, chunks):
        self.sent.append(len(chunks))
        return len(chunks)


def test_worker_delivers_frames_at_its_rate_and_the_sender_paces_chunks():
    feed = CameraFeed("pattern", width=640, height=480, fps=50.0, quality=75)
    try:
        sender = VideoSender(feed, chunks_per_tick=4)
        link = _Link()
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            sender.tick(link)
            time.sleep(0.001)
        c = sender.counters()
        assert 40 <= c["camera_frames_in"] + c["camera_frames_dropped"] <= 80  # about 50 fps for 1.5 s
        assert max(link.sent) <= 4 and c["camera_frames_sent"] >= 30
    finally:
        feed.close()
    assert feed.proc.poll() is not None


def test_a_camera_that_cannot_start_is_one_line():
    with pytest.raises(BackendUnavailable, match="camera 'pattern'"):
        CameraFeed("pattern", width=100, height=100)  # too small for the code row
