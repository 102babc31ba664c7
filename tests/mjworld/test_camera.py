"""top --camera mujoco: rendered JPEG images of the scene reach the OP's link; top flag errors."""

import io
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from mdteleop.cli.main import app
from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.mujoco.robot import MujocoRobot
from mdteleop.rt.camera_feed import decode_image_header, make_video
from mdteleop.rt.devices import BackendUnavailable


def test_images_of_the_captured_frames_arrive_without_blocking_the_loop():
    from PIL import Image

    sc = Scenario.model_validate({"operator": {"task": "liver"}, "world": {"stiffness_n_per_m": [100.0, 500.0, 2500.0]}})
    rb = MujocoRobot(sc)
    video = make_video("mujoco", sc, rb, 320, 240)
    cam = video.camera
    records, images, polls = {}, [], []
    try:
        t0 = time.perf_counter()
        for k in range(2000):
            s = rb.sense(k)
            if s.frame is not None:
                records[int(s.frame[M.V_FRAME])] = s.frame.copy()
            rb.actuate((0.0, 0.0, 0.0))
            a = time.perf_counter()
            new = cam.poll()
            polls.append(time.perf_counter() - a)
            if new is not None:
                images.append(new)
            while time.perf_counter() - t0 < (k + 1) * 1e-3:
                pass
        time.sleep(0.5)
        new = cam.poll()
        if new is not None:
            images.append(new)
    finally:
        video.close()
    assert len(records) == 60 and len(images) >= 10
    # poll never waits for the renderer: it reads a pipe without blocking (the median is robust
    # to the host's own stalls, which a shared CI machine has; a wait for a 320x240 render would
    # take milliseconds on every frame)
    assert np.median(polls) < 2e-4 and np.percentile(polls, 90) < 1e-3
    fid, payload = images[-1]
    h = decode_image_header(payload)
    assert h["frame"] == fid and fid in records and (h["width"], h["height"]) == (320, 240)
    assert abs(h["t_capture_wall"] - time.time()) < 30
    img = np.asarray(Image.open(io.BytesIO(payload[h["offset"]:])))
    assert img.shape == (240, 320, 3) and img.std() > 10  # a picture, not a blank
    c = cam.stats()
    assert c["captured"] == 60 and c["rendered"] + c["skipped"] + c["dropped_busy"] >= 59


def test_a_missing_gl_back_end_is_one_line(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "nonexistent")
    sc = Scenario()
    rb = MujocoRobot(sc)
    with pytest.raises(BackendUnavailable) as e:
        make_video("mujoco", sc, rb, 320, 240)
    assert "--camera mujoco" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("args, needle", [
    (["--robot", "mujoco", "--viewer"], "--viewer needs a display"),
    (["--camera", "mujoco"], "needs --robot mujoco"),
    (["--robot", "mujoco", "--camera", "mujoco", "--camera-size", "4000x10"], "--camera-size"),
    (["--camera", "webcam"], "--camera 'webcam'"),
])
def test_top_flags_are_checked_before_anything_starts(tmp_path, monkeypatch, args, needle):
    from mdteleop.net.protocol import keygen

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    key = keygen(tmp_path / "k.key")
    r = CliRunner().invoke(app, ["top", "--listen", "127.0.0.1:0", "--key", str(key), "--duration", "1s", *args])
    assert r.exit_code == 2, r.output
    assert needle in r.output and len(r.output.strip().splitlines()) == 1


def test_the_camera_colours_the_areas_with_the_session_s_stiffness():
    """A session with another object stiffness: the TOP's snapshots carry it and the worker's
    renderer colours the areas so (pale = soft, dark = hard), as the TOP's own scene."""

    from mdteleop.mujoco.camera import MujocoRender, snapshot
    from mdteleop.mujoco.scene import _area_rgba, area_geoms

    sc = Scenario()
    try:
        cam = MujocoRender(160, 120, sc)
    except BackendUnavailable as e:  # pragma: no cover - depends on the machine's OpenGL
        pytest.skip(str(e))
    rb = MujocoRobot(sc)
    q = rb.world.data.qpos[:7].tolist()
    imgs = []
    try:
        for k in (100.0, 2500.0):
            _, img, _ = cam.render(snapshot(1, time.time_ns(), q, [k], sc.model_dump_json().encode()))
            imgs.append(img.astype(float))
            g = area_geoms(cam.model)
            assert len(g) == 1 and np.allclose(cam.model.geom_rgba[g[0]], _area_rgba(k))
    finally:
        cam.close()
    diff = imgs[0] - imgs[1]
    changed = np.abs(diff).sum(axis=2) > 30
    assert changed.sum() > 20  # the area's patch is on the image and changed colour
    assert diff[changed].mean() > 30  # the hard object's patch is darker


def test_a_session_with_another_geometry_rebuilds_the_camera_s_scene():
    """The snapshots carry the session's scenario: when a session moves the object (another
    offset, another number of areas), the worker's renderer rebuilds its scene from it, so the
    operator sees the object the arm presses on; the same scenario again rebuilds nothing."""
    from mdteleop.mujoco.camera import MujocoRender, snapshot
    from mdteleop.mujoco.scene import area_geoms, scene_key

    sc = Scenario()
    try:
        cam = MujocoRender(160, 120, sc)
    except BackendUnavailable as e:  # pragma: no cover - depends on the machine's OpenGL
        pytest.skip(str(e))
    w = sc.world.model_dump()
    w.update(offset_m=sc.world.offset_m - 0.03, stiffness_n_per_m=[100.0, 2500.0])
    moved = Scenario.model_validate({**sc.model_dump(), "world": w})
    assert scene_key(moved) != scene_key(sc)
    q = MujocoRobot(sc).world.data.qpos[:7].tolist()
    try:
        _, before, _ = cam.render(snapshot(1, time.time_ns(), q, sc.world.areas, sc.model_dump_json().encode()))
        model0 = cam.model
        _, same, _ = cam.render(snapshot(2, time.time_ns(), q, sc.world.areas, sc.model_dump_json().encode()))
        assert cam.model is model0  # the same session: no rebuild
        _, after, _ = cam.render(snapshot(3, time.time_ns(), q, moved.world.areas, moved.model_dump_json().encode()))
        assert cam.scene_key == scene_key(moved) and cam.model is not model0
        assert len(area_geoms(cam.model)) == 2
        obj = cam.model.body("object")
        assert np.allclose(cam.model.body_pos[obj.id], np.asarray(moved.world.normal) * moved.world.offset_m)
    finally:
        cam.close()
    assert np.array_equal(before, same)
    assert np.abs(before.astype(float) - after.astype(float)).sum(axis=2).__gt__(30).sum() > 50  # the image shows the move


def test_the_top_s_camera_worker_follows_a_session_s_new_geometry():
    """Through the real worker process: after a TOP session that moves the object (another
    offset and areas), the worker's images are those of the moved scene, not of the scene it
    was started with (what it drew for every session before)."""
    from PIL import Image

    from mdteleop.mujoco.camera import MujocoRender, snapshot

    sc = Scenario()
    w = sc.world.model_dump()
    w.update(offset_m=sc.world.offset_m - 0.03, stiffness_n_per_m=[100.0, 2500.0])
    moved = Scenario.model_validate({**sc.model_dump(), "world": w})
    rb = MujocoRobot(sc)
    video = make_video("mujoco", sc, rb, 160, 120)
    cam = video.camera
    feed_hook, poses = rb._capture_hook, {}

    def hook(frame_index, t_capture_s, qpos):  # the arm's pose of every captured frame
        poses[int(frame_index)] = np.array(qpos[:7])
        feed_hook(frame_index, t_capture_s, qpos)

    rb.set_capture_hook(hook)
    newest = None
    try:
        rb.new_trial(0, moved)
        for k in range(600):
            rb.sense(k)
            rb.actuate((0.0, 0.0, 0.0))
            newest = cam.poll() or newest
            time.sleep(1e-3)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:  # the worker renders the last snapshots
            time.sleep(0.2)
            new = cam.poll()
            if new is None and newest is not None:
                break
            newest = new or newest
    finally:
        video.close()
    assert newest is not None
    fid, payload = newest
    h = decode_image_header(payload)
    img = np.asarray(Image.open(io.BytesIO(payload[h["offset"]:]))).astype(float)
    refs = {}
    for name, s in (("moved", moved), ("start", sc)):
        try:
            r = MujocoRender(160, 120, s)
        except BackendUnavailable as e:  # pragma: no cover - depends on the machine's OpenGL
            pytest.skip(str(e))
        try:
            refs[name] = r.render(snapshot(fid, 0, poses[fid], s.world.areas, s.model_dump_json().encode()))[1].astype(float)
        finally:
            r.close()
    err_moved = np.abs(img - refs["moved"]).mean()
    err_start = np.abs(img - refs["start"]).mean()
    # (the JPEG at quality 80 of a 160x120 image differs from the raw render by ~4 levels on average)
    assert err_moved < 8.0 and err_start > 2 * err_moved, (err_moved, err_start)
