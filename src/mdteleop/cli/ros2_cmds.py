"""ROS 2 and live-view commands: ``ros2-sim``, ``log export --ros2``, and the helpers ``top`` and
``op`` use for ``--robot ros2`` and ``--foxglove``. Every optional dependency is imported only
when used; a missing one is one line ``error: ...`` and exit 2."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from mdteleop.cli.net_cmds import SCENARIO_HELP, _address, _Bad, _fail, _positive, _scenario


def ros2_config(config: Path | None):
    """The ``[ros2]`` settings of the scenario file (``_Bad`` for a bad one)."""
    from mdteleop.ros2 import require

    try:
        require()
    except Exception as e:  # BackendUnavailable
        raise _Bad(str(e)) from None
    from mdteleop.ros2.config import load_ros2_config

    try:
        return load_ros2_config(config)
    except ValueError as e:
        raise _Bad(str(e)) from None


def make_ros2_robot(sc, config: Path | None, reporter_line):
    """The ROS 2 back-end, after waiting for its topics: a wrong type or a QoS mismatch is ``_Bad``;
    silent topics are returned (the TOP serves, and refuses to arm until they publish)."""
    cfg = ros2_config(config)  # first: says what to install when the extra is missing
    from mdteleop.ros2.robot import Ros2Robot

    try:
        rb = Ros2Robot(sc, cfg)
    except ValueError as e:
        raise _Bad(str(e)) from None
    reporter_line(f"waiting up to {cfg.wait_s:g} s for the robot's topics on DDS domain {cfg.domain_id} ...")
    problems, silent = rb.wait_ready()
    if problems:
        rb.close()
        raise _Bad(f"--robot ros2: {problems[0]}" + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    return rb, silent


def open_view(enabled: bool, address: str | None, station: str, log):
    """``--foxglove``: a :class:`~mdteleop.net.foxglove.TeeLog` of ``log`` and a live view, or ``log``."""
    if not enabled and address is None:
        return log
    from mdteleop.ros2 import require

    try:
        require("foxglove", "--foxglove")
    except Exception as e:  # BackendUnavailable
        raise _Bad(f"{e}".replace("'mdteleop[ros2]'", "'mdteleop[foxglove]'")) from None
    from mdteleop.net.foxglove import DEFAULT_ADDRESS, FoxgloveView, TeeLog

    host, port = _address(address or DEFAULT_ADDRESS, "--foxglove-address")
    try:
        view = FoxgloveView(host, port, name=f"mdteleop {station}")
    except (OSError, ValueError) as e:
        raise _Bad(str(e)) from None
    tee = TeeLog(log, view)
    tee.station = station
    return tee


def ros2_sim_cmd(
    duration: Optional[str] = typer.Option(None, help="run this long, e.g. '60s' (default: until SIGTERM/Ctrl-C)"),
    silence: list[str] = typer.Option([], help="STREAM:START[:DURATION]: stop publishing STREAM (wrench, pose, twist, "
                                      "ranges, camera_frame, image) START after the TOP first runs in a session, for "
                                      "DURATION (default: for good); repeatable"),
    images: bool = typer.Option(True, "--images/--no-images", help="publish JPEG camera images (at most 30 per second)"),
    keep_world: bool = typer.Option(False, help="do not restart the world at a new operator session"),
    world: str = typer.Option("builtin", help="the world: builtin (the fast compiled one) or mujoco (the arm, wrist "
                              "sensor and liver in MuJoCo: pip install -e '.[mujoco]')"),
    realtime: bool = typer.Option(True, "--realtime/--no-realtime", help="ask for SCHED_FIFO (warns when refused)"),
    quiet: bool = typer.Option(False, help="only warnings and errors on stderr"),
    method: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (unused)"),
    limit: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (unused)"),
    velocity: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (unused)"),
    k_init: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (unused)"),
    stiffness: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    fps: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    rate: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " The world's and the loop's rate."),
    measuring_time: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (unused)"),
    task: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    seed: Optional[int] = typer.Option(None, help=SCENARIO_HELP + " Seeds the sensor noise."),
    config: Optional[Path] = typer.Option(None, help="scenario TOML file (its [ros2] table names the topics); flags override it"),
) -> None:
    """ROS 2 fake robot: the simulated world on DDS topics, obeying the TOP's commands (for 'top --robot ros2')."""
    from mdteleop.rt.common import Reporter, StopSignals
    from mdteleop.rt.loop import RtLoop

    try:
        sc = _scenario(config, dict(method=method, limit=limit, velocity=velocity, k_init=k_init, stiffness=stiffness, fps=fps,
                                    rate=rate, measuring_time=measuring_time, task=task, seed=seed))
        cfg = ros2_config(config)
        serve_s = _positive(duration, "time", "--duration")
        from mdteleop.ros2.sim import Ros2Sim, parse_silence

        try:
            sil = tuple(parse_silence(s) for s in silence)
        except ValueError as e:
            raise _Bad(str(e)) from None
    except _Bad as e:
        _fail(str(e))
    reporter = Reporter("ros2-sim", quiet=quiet)
    from mdteleop.rt.common import warm_up_stations

    warm_up_stations(sc, op=False, top=True)
    from mdteleop.rt.devices import BackendUnavailable

    try:
        sim = Ros2Sim(sc, cfg, reporter=reporter, silences=sil, images=images, keep_world=keep_world, world=world)
    except (ValueError, BackendUnavailable) as e:
        _fail(str(e))
    reporter.line(sim.describe())
    import warnings

    loop = RtLoop(sim.tick, sc.rate_hz, realtime=realtime)
    with warnings.catch_warnings(record=True) as caught, StopSignals(loop.stop):
        warnings.simplefilter("always", RuntimeWarning)
        stats = loop.run(serve_s)
    for w in caught:
        reporter.line(f"warning: {w.message}")
    sim.close()
    reporter.line(stats.summary())
    reporter.line("counters: " + ", ".join(f"{k}={v}" for k, v in sim.counters.items()))


def export_cmd(
    path: Path = typer.Argument(..., help="an MCAP log written by 'op' or 'top'"),
    ros2: Optional[Path] = typer.Option(None, "--ros2", help="write a ROS 2 bag (MCAP storage) into this new directory"),
    distro: str = typer.Option("jazzy", help="ROS 2 distribution of the standard types: humble or jazzy"),
    bag_version: int = typer.Option(8, help="rosbag2 metadata version: 8 (readable by older distributions) or 9"),
) -> None:
    """Export a log: '--ros2 OUT' writes a ROS 2 bag with standard and mdteleop_msgs messages."""
    if ros2 is None:
        _fail("log export: give the output, e.g. --ros2 OUT_DIR (the only format so far)")
    if distro not in ("humble", "jazzy"):
        _fail(f"--distro {distro!r}: expected humble or jazzy")
    if bag_version not in (8, 9):
        _fail(f"--bag-version {bag_version}: expected 8 or 9")
    from mdteleop.ros2 import require

    try:
        require("rosbags", "log export --ros2")
    except Exception as e:  # BackendUnavailable
        _fail(str(e))
    from mdteleop.ros2.export import ExportError, export_ros2

    try:
        counts = export_ros2(path, ros2, distro=distro, version=bag_version)
    except ExportError as e:
        _fail(str(e))
    total = sum(counts.values())
    typer.echo(f"wrote ROS 2 bag {ros2} ({total} messages on {len(counts)} topics, rosbag2 version {bag_version}, "
               f"{distro} types, MCAP storage)")
    for t, n in sorted(counts.items()):
        typer.echo(f"  {t:32s} {n}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use the 'mdteleop' command")
