"""Benchmark of the ROS 2 back-end over DDS on loopback (needs the ``ros2`` extra).

1. DDS round trip of a control message: this process publishes a ``WrenchStamped`` (best
   effort, keep last 1, the TOP's command QoS) at 1 kHz; a second process (``--echo``) takes
   each and publishes it back on another topic; p50/p99/max of the round trip over
   ``--samples`` messages (lost ones counted).
2. The TOP's loop at 1 kHz with the ROS 2 back-end: ``mdteleop ros2-sim`` in a second
   process publishes the simulated world (wrench, pose, four ranges, camera frames and
   images at 30 fps); this process runs ``TopRuntime`` with ``Ros2Robot`` for
   ``--seconds`` (no OP connected: the station is in safe stop, still reading every stream
   and publishing its command every tick), then the same with the built-in simulated robot
   for reference. Period jitter, lateness, missed ticks and step cost as ``bench_rt.py``.

    python benchmarks/bench_ros2.py [--seconds 10] [--samples 5000] [--realtime]

Each part uses a DDS domain of its own (``--domain``, default 77). Figures from a shared or
virtual machine include its scheduler stalls; run it alone (the project's CPU lock).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np


def _cfg(domain: int):
    from mdteleop.ros2.config import Ros2Config

    return Ros2Config(domain_id=domain)


def echo(domain: int, seconds: float) -> None:
    from mdteleop.ros2 import msgs as m
    from mdteleop.ros2.dds import Node

    node = Node(_cfg(domain))
    rd = node.reader("/bench/ping", m.WrenchStamped)
    wr = node.publisher("/bench/pong", m.WrenchStamped)
    end = time.monotonic() + seconds
    print("echo ready", flush=True)
    while time.monotonic() < end:
        for s in rd.take(8):
            wr.write(s)
        time.sleep(0.0001)


def round_trip(domain: int, samples: int) -> None:
    from mdteleop.ros2 import msgs as m
    from mdteleop.ros2.dds import Node

    p = subprocess.Popen([sys.executable, __file__, "--echo", "--domain", str(domain), "--seconds", str(samples / 1000 + 30)],
                         stdout=subprocess.PIPE, text=True)
    try:
        p.stdout.readline()
        node = Node(_cfg(domain))
        wr = node.publisher("/bench/ping", m.WrenchStamped)
        rd = node.reader("/bench/pong", m.WrenchStamped)
        end = time.monotonic() + 20
        while (wr.get_publication_matched_status().current_count == 0
               or rd.get_subscription_matched_status().current_count == 0) and time.monotonic() < end:
            time.sleep(0.01)
        msg = m.WrenchStamped(m.Header(frame_id="world"))
        rtt, sent = [], {}
        t_next = time.perf_counter()
        for i in range(samples + 500):
            msg.header.stamp = m.Time(i, 0)
            now = time.perf_counter()
            sent[i] = now
            wr.write(msg)
            t_next += 0.001
            while time.perf_counter() < t_next:
                for s in rd.take(8):
                    k = s.header.stamp.sec
                    if k in sent and k >= 500:  # the first 500: warm-up
                        rtt.append(time.perf_counter() - sent.pop(k))
                time.sleep(0.00005)
        time.sleep(0.1)
        for s in rd.take(64):
            k = s.header.stamp.sec
            if k in sent and k >= 500:
                rtt.append(time.perf_counter() - sent.pop(k))
        a = np.array(rtt) * 1e6
        lost = samples - len(a)
        print(f"DDS round trip of a WrenchStamped on loopback (best effort, depth 1, 1 kHz, {samples} messages): "
              f"p50 {np.percentile(a, 50):.0f} us, p99 {np.percentile(a, 99):.0f} us, max {a.max():.0f} us, lost {lost}")
    finally:
        p.terminate()
        p.wait(10)


def top_loop(domain: int, seconds: float, realtime: bool) -> None:
    from mdteleop.config import Scenario
    from mdteleop.rt.common import Reporter, warm_up_stations
    from mdteleop.rt.loop import RtLoop
    from mdteleop.rt.robots import SimulatedRobot
    from mdteleop.rt.top import TopRuntime

    sc = Scenario()
    warm_up_stations(sc, op=False, top=True)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    sim = subprocess.Popen([sys.executable, "-m", "mdteleop.cli.main", "ros2-sim", "--duration", str(seconds + 40),
                            "--no-realtime" if not realtime else "--realtime", "--quiet"],
                           env=env, stderr=subprocess.PIPE, text=True)
    try:
        while "publishing the simulated world" not in (sim.stderr.readline() or "publishing the simulated world"):
            pass
        from mdteleop.ros2.robot import Ros2Robot

        key = bytes(range(32))
        for name in ("ros2", "sim"):
            robot = Ros2Robot(sc, _cfg(domain)) if name == "ros2" else SimulatedRobot(sc)
            if name == "ros2":
                problems, silent = robot.wait_ready(20)
                assert not problems and not silent, (problems, silent)
            rt = TopRuntime(sc, key, ("127.0.0.1", 0), robot=robot, reporter=Reporter("top", quiet=True))
            loop = RtLoop(rt.tick, 1000.0, realtime=realtime)
            st = loop.run(seconds)
            extra = f"; {robot.status_line()}" if name == "ros2" else ""
            print(f"TOP loop, robot {name}: {st.summary()}{extra}")
            rt.close()
    finally:
        sim.terminate()
        sim.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--domain", type=int, default=77)
    ap.add_argument("--realtime", action="store_true")
    ap.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        echo(a.domain, a.seconds)
        return
    round_trip(a.domain, a.samples)
    top_loop(a.domain + 1, a.seconds, a.realtime)


if __name__ == "__main__":
    main()
