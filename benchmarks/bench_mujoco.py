"""Benchmark of the MuJoCo remote side (``pip install -e '.[mujoco]'``, ``MUJOCO_GL=egl``).

Prints

* the physics real-time factor at 1 kHz without rendering: the MuJoCo world's tick (wrist
  and distance sensors, contact, operational-space control, one MuJoCo step) with the TOP
  station driving it, and a whole ``simulate --world mujoco`` trial (stations, simulated
  operator and channels stepped from Python);
* render + JPEG encode frames per second at 320x240 and 640x480 on the CPU (Mesa
  llvmpipe, one thread unless ``LP_NUM_THREADS``; no shadows), in one process;
* the TOP-side loop at 1 kHz while rendering: the MuJoCo robot's sense/actuate and the TOP
  station every tick, the camera at the scenario's 30 fps in its child process (640x480),
  images polled every tick: period jitter, missed ticks, images per second.

    python benchmarks/bench_mujoco.py [--seconds 10] [--realtime]

Run it alone (the CPU lock): figures from a shared machine include its other jobs.
"""

from __future__ import annotations

import argparse
import io
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from mdteleop.config import Scenario  # noqa: E402
from mdteleop.core.messages import Command  # noqa: E402
from mdteleop.sim import runner as R  # noqa: E402
from mdteleop.stations.top import TopStation  # noqa: E402

LIVER = {"operator": {"task": "liver"}, "world": {"stiffness_n_per_m": [100.0, 500.0, 2500.0]}}


def world_rtf(n: int = 20000) -> tuple[float, float]:
    """(real-time factor, us per tick) of the world's tick alone (sensors, contact, control, one step)."""
    from mdteleop.mujoco.world import MujocoWorld

    w = MujocoWorld(Scenario.model_validate(LIVER))
    for k in range(200):
        w.sense(k)
        w.actuate((0.0, 0.0, -1.0))
    t = time.perf_counter()
    for k in range(200, n):
        w.sense(k)
        w.actuate((0.0, 0.0, -1.0))
    el = (time.perf_counter() - t) / (n - 200)
    return 1e-3 / el, el * 1e6


def physics_rtf(n: int = 20000) -> tuple[float, float]:
    """(real-time factor, us per tick) of the world + TOP station, holding above the liver then pressing."""
    from mdteleop.mujoco.world import MujocoWorld

    sc = Scenario.model_validate(LIVER)
    w = MujocoWorld(sc)
    top = TopStation(R.build_params(sc)["top"], w.geom)
    x0 = np.array(R.task_geometry(sc)[1])
    rows = np.zeros((1, 16))

    def tick(k):
        x = x0 + np.array([0.0, 0.0, -0.12 * min(1.0, k / n)])
        rows[0] = Command(k + 1, k * 1e-3, tuple(x), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).to_row()
        xs, vs, fm, ranges, frame = w.sense(k)
        f, _ = top.step(k * 1e-3, xs, vs, fm, rows, ranges=ranges, frame=frame)
        w.actuate(f)

    for k in range(200):
        tick(k)
    t = time.perf_counter()
    for k in range(200, n):
        tick(k)
    el = (time.perf_counter() - t) / (n - 200)
    return 1e-3 / el, el * 1e6


def trial_rtf() -> tuple[float, float]:
    """(real-time factor, trial seconds) of a whole simulate --world mujoco trial (MDT, 200 ms)."""
    from mdteleop.mujoco.trial import run_mujoco_trial

    sc = Scenario()
    run_mujoco_trial(sc)
    t = time.perf_counter()
    res = run_mujoco_trial(sc)
    el = time.perf_counter() - t
    dur = len(res.rec) * sc.dt_s
    return dur / el, dur


def render_fps(width: int, height: int, n: int = 60) -> tuple[float, float, float]:
    """(frames per second, render ms, encode ms) at this size, in this process."""
    import mujoco
    from PIL import Image

    from mdteleop.mujoco.scene import build_scene

    s = build_scene(Scenario.model_validate(LIVER), width, height)
    d = mujoco.MjData(s.model)
    d.qpos[:7] = s.q_start
    r = mujoco.Renderer(s.model, height, width)
    r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    tr = te = 0.0
    for i in range(n + 3):
        d.qpos[0] = s.q_start[0] + 0.002 * i
        mujoco.mj_kinematics(s.model, d)
        a = time.perf_counter()
        r.update_scene(d, camera=s.camera)
        img = r.render()
        b = time.perf_counter()
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=80)
        c = time.perf_counter()
        if i >= 3:
            tr += b - a
            te += c - b
    r.close()
    return n / (tr + te), tr / n * 1e3, te / n * 1e3


def loop_while_rendering(seconds: float, realtime: bool, size=(640, 480)) -> tuple[str, dict, float]:
    """The TOP side's loop at 1 kHz with the camera rendering: (loop summary, camera counters, images/s)."""
    from mdteleop.mujoco.robot import MujocoRobot
    from mdteleop.rt.camera_feed import make_video
    from mdteleop.rt.loop import RtLoop

    sc = Scenario.model_validate(LIVER)
    rb = MujocoRobot(sc)
    video = make_video("mujoco", sc, rb, *size)
    top = TopStation(R.build_params(sc)["top"], rb.sensor_geometry)
    x0 = np.array(R.task_geometry(sc)[1])
    rows = np.zeros((1, 16))
    images = []

    def tick(t_s, k):
        x = x0 + np.array([0.03 * np.sin(t_s), 0.0, 0.0])
        rows[0] = Command(k + 1, t_s, tuple(x), (0.03 * np.cos(t_s), 0.0, 0.0), (0.0, 0.0, 0.0)).to_row()
        s = rb.sense(k)
        f, _ = top.step(t_s, s.x_m, s.v_m_per_s, s.f_meas_n, rows, ranges=s.ranges_m, frame=s.frame)
        rb.actuate(f)
        new = video.camera.poll()
        if new is not None:
            images.append(new[0])
        return True

    loop = RtLoop(tick, 1000.0, realtime=realtime)
    try:
        stats = loop.run(seconds)
    finally:
        c = video.camera.stats()
        video.close()
    return stats.summary(), c, len(images) / seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--realtime", action="store_true", help="ask for SCHED_FIFO for the loop")
    a = ap.parse_args()
    import mujoco

    print(f"mujoco {mujoco.__version__}, MUJOCO_GL={os.environ['MUJOCO_GL']}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', '-')}")
    rtf, us = world_rtf()
    print(f"physics (world alone: sensors, contact, control, one step at 1 kHz): {us:.1f} us per tick, real-time factor {rtf:.1f}x")
    rtf, us = physics_rtf()
    print(f"physics (world + TOP station, 1 kHz, no rendering): {us:.1f} us per tick, real-time factor {rtf:.1f}x")
    rtf, dur = trial_rtf()
    print(f"simulate --world mujoco (whole trial, {dur:.2f} s simulated): real-time factor {rtf:.1f}x")
    for w, h in ((320, 240), (640, 480)):
        fps, rm, em = render_fps(w, h)
        print(f"render + JPEG encode {w}x{h}: {fps:.1f} fps (render {rm:.1f} ms, encode {em:.1f} ms)")
    summ, c, ips = loop_while_rendering(a.seconds, a.realtime)
    print(f"TOP loop while rendering 640x480 at 30 fps: {summ}")
    print(f"  camera: {ips:.1f} images/s; {c}")


if __name__ == "__main__":
    main()
