"""Networked-runtime commands: ``keygen``, ``top``, ``op``, ``relay``, ``log summarize``.

Registered on the main ``mdteleop`` app by :func:`register`. Bad input (flags, key file,
log file, address) exits with status 2 and one line ``error: ...`` on stderr, before any
socket is opened. ``op`` and ``top`` take the scenario flags and ``--config`` TOML of
``simulate`` (the network flags excepted: the real network, or ``relay``, sets the delay),
so a networked run and a simulated run of one scenario compare metric by metric.

Exit status of ``op``: 0 the trial ran to its end and is valid; 1 no connection / the TOP
never armed; 2 bad input or the TOP refused the configuration; 3 the trial started but is
invalid (``runtime.invalid_reason``: the TOP safe-stopped or was lost, the operator did not
finish); 128 + signal number when interrupted. ``top`` and ``relay`` exit 0 when asked to
stop (SIGTERM, SIGINT, ``--duration``, ``--once``), also during start-up.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, Optional

import typer

SCENARIO_HELP = "Same meaning as for 'simulate'."
PIN_HELP = ("Same meaning as for 'simulate'; given to top, it pins the sessions: an OP proposing another value is "
            "refused.")


class _Bad(Exception):
    """Bad input: one line, exit 2."""


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _quantity(value: str | None, dim: str, flag: str) -> float | None:
    from mdteleop.units import parse_quantity

    if value is None:
        return None
    try:
        return parse_quantity(value, dim, flag)
    except ValueError as e:
        raise _Bad(str(e)) from None


def _positive(value: str | None, dim: str, flag: str, *, allow_zero: bool = False, most: float | None = None,
              unit: str = "") -> float | None:
    v = _quantity(value, dim, flag)
    if v is not None and not (v > 0 or (allow_zero and v == 0)):
        raise _Bad(f"{flag}: {value!r} must be {'>= 0' if allow_zero else '> 0'}")
    if v is not None and most is not None and v > most:
        raise _Bad(f"{flag}: {value!r} exceeds the bound {most:g} {unit}".rstrip())
    return v


# bounds of the flags that size something or wait for something (documented in docs/runtime.md)
MAX_DELAY_BOUND_S = 10.0  # --max-delay: the scenario's delay bound; the master history is rate x this
CONNECT_TIMEOUT_BOUND_S = 3600.0
ARM_WINDOW_BOUND_S = 10.0
LOG_QUEUE_BOUND_MIB = (1, 1024)  # --log-queue: the log writer's queue [MiB] (mcaplog.LOG_QUEUE_MIN/MAX_BYTES)
LOG_QUEUE_HELP = ("bound of the log's queue to its writer process in MiB (default 16, 1..1024); what does not fit is "
                  "dropped and counted, the control loop never waits for the log")


def _log_queue(value: str | None) -> int:
    """--log-queue MiB -> bytes (default 16 MiB); one-line error naming the value outside 1..1024."""
    if value is None:
        return 16 << 20
    try:
        mib = int(value)
    except ValueError:
        raise _Bad(f"--log-queue: {value!r} is not a whole number of MiB") from None
    lo, hi = LOG_QUEUE_BOUND_MIB
    if not lo <= mib <= hi:
        raise _Bad(f"--log-queue: {value!r} not in {lo}..{hi} MiB")
    return mib << 20


def _scenario(config: Path | None, flags: dict[str, Any], *, given: bool = False, virtual_ok: bool = False):
    """The scenario of a station's flags and ``--config``; ``virtual_ok``: the virtual scene may be
    proposed (the OP's: a TOP with a simulated world accepts it; the TOP itself never pins it)."""
    from mdteleop.cli.main import UsageError, scenario_and_given
    from mdteleop.rt.loop import is_runtime_rate

    try:
        sc, data = scenario_and_given(config, **flags)
    except UsageError as e:
        raise _Bad(str(e)) from None
    if sc.world.scene != "measured" and not virtual_ok:
        raise _Bad(f"world.scene {sc.world.scene!r}: the TOP does not pin a scene that reports its stiffness (the "
                   "paper's Experiment A); an OP session proposes it, and a TOP with a simulated world accepts it")
    if not is_runtime_rate(sc.rate_hz):
        src = f"--rate {flags['rate']}" if flags.get("rate") is not None else "rate_hz"
        raise _Bad(f"{src}: {sc.rate_hz:g} Hz is not a rate of the real-time runtime (use 1000 or 4000 Hz; "
                   "'simulate' takes others)")
    return (sc, data) if given else sc


def _key(path: Path | None) -> bytes:
    from mdteleop.net.protocol import KeyFileError, load_key

    if path is None:
        raise _Bad("--key PATH is required (a pre-shared key file from 'mdteleop keygen PATH'); refusing to run without one")
    try:
        return load_key(path)
    except KeyFileError as e:
        raise _Bad(str(e)) from None


def _address(text: str | None, flag: str, *, destination: bool = False):
    from mdteleop.net.address import parse_hostport

    if text is None:
        raise _Bad(f"{flag} HOST:PORT is required")
    try:
        addr = parse_hostport(text, what=flag)
    except ValueError as e:
        raise _Bad(str(e)) from None
    if destination and addr[1] == 0:
        raise _Bad(f"{flag} {text!r}: port 0 cannot be sent to (give the port the peer listens on)")
    return addr


def _open_log(path: Path | None, station: str, sc, psk: bytes, extra: dict[str, str], queue_bytes: int = 16 << 20):
    from mdteleop.net.mcaplog import ProcessLogger
    from mdteleop.net.protocol import key_fingerprint

    if path is None:
        return None
    meta = {"scenario": json.dumps(sc.model_dump(mode="json"), sort_keys=True), "key_fingerprint": key_fingerprint(psk), **extra}
    parent = Path(path).parent
    if not parent.is_dir():  # never created: a mistyped path must not scatter directories
        what = "is not a directory" if parent.exists() else "does not exist (create it first)"
        raise _Bad(f"--log: cannot write {str(path)!r}: directory {str(parent)!r} {what}")
    try:
        return ProcessLogger(path, station=station, metadata=meta, max_backlog_bytes=queue_bytes)
    except FileExistsError as e:
        raise _Bad(f"--log: {e} (a log is never overwritten: choose another name or remove it)") from None
    except OSError as e:
        raise _Bad(f"--log: cannot write {str(path)!r} ({e.strerror})") from None


def _discard_log(lg) -> None:
    """Close and remove a log opened before a set-up step failed (it would hold nothing)."""
    if lg is not None:
        lg.close()
        path = getattr(lg, "path", None)  # None: a live view without a log file
        if path is not None:
            path.unlink(missing_ok=True)


def _log_rate(value: str | None, rate_hz: float) -> float:
    v = _positive(value, "frequency", "--log-rate", most=rate_hz, unit="Hz (the control rate: a tick is logged at most once)")
    return min(1000.0, rate_hz) if v is None else v


def _limits(max_force: str | None, max_velocity: str | None, workspace: str | None, methods: str | None):
    from mdteleop.net.protocol import METHOD_CODES
    from mdteleop.rt.session import TopLimits

    d = TopLimits()
    f = _positive(max_force, "force", "--max-force", most=1000.0, unit="N")
    v = _positive(max_velocity, "velocity", "--max-velocity", most=10.0, unit="m/s")
    w = _positive(workspace, "length", "--workspace", most=10.0, unit="m")
    ms = d.methods
    if methods is not None:
        ms = tuple(m.strip().lower() for m in methods.split(","))
        bad = [m for m in ms if m not in METHOD_CODES]
        if bad or not ms:
            raise _Bad(f"--methods {methods!r}: {bad[0] if bad else '(none)'!r} is not one of {', '.join(METHOD_CODES)}")
    return TopLimits(f if f is not None else d.f_max_n, v if v is not None else d.v_max_m_per_s,
                     w if w is not None else d.workspace_m, ms)


def keygen_cmd(
    path: Path = typer.Argument(..., help="key file to create (mode 0600)"),
    force: bool = typer.Option(False, "--force", help="replace an existing key file (atomically)"),
) -> None:
    """Write a new random pre-shared key file (mode 0600) for 'top' and 'op'."""
    from mdteleop.net.protocol import key_fingerprint, keygen, load_key

    try:
        p = keygen(path, force=force)
    except FileExistsError as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"cannot write key file {str(path)!r} ({e.strerror})")
    typer.echo(f"wrote key file {p} (fingerprint {key_fingerprint(load_key(p))}); copy it to the other station "
               "over a secure channel and keep it mode 0600")


def top_cmd(
    listen: Optional[str] = typer.Option(None, help="UDP address to listen on, HOST:PORT (port 0: any free port)"),
    key: Optional[Path] = typer.Option(None, help="pre-shared key file (from 'mdteleop keygen')"),
    log: Optional[Path] = typer.Option(None, help="write an MCAP log (refused if the file exists)"),
    duration: Optional[str] = typer.Option(None, help="serve this long, e.g. '60s' (default: until SIGTERM/Ctrl-C)"),
    once: bool = typer.Option(False, help="exit when the first operator session is over and the robot is in safe stop"),
    robot: str = typer.Option("sim", help="robot back-end: 'sim', 'mujoco' (the arm, sensors and object in MuJoCo: "
                              "pip install -e '.[mujoco]'), 'ros2' (a ROS 2 robot over DDS, topics in the [ros2] table "
                              "of --config: pip install -e '.[ros2]') or package.module:Class"),
    camera: str = typer.Option("sim", help="video for the operator console: 'sim' (state frames, drawn in 3D), 'pattern' "
                               "(synthetic JPEG frames carrying their number and capture time), 'mujoco' (rendered "
                               "images of the MuJoCo scene; needs --robot mujoco), 'opencv:N' or package.module:Class "
                               "(a CameraBackend); frame rate: --fps; with --robot ros2 the robot's CompressedImage "
                               "topic is the camera"),
    camera_size: str = typer.Option("640x480", help="image frame size WIDTHxHEIGHT, each side 16..1920 px"),
    camera_quality: int = typer.Option(75, help="JPEG quality of image frames, 1..100"),
    viewer: bool = typer.Option(False, help="open MuJoCo's passive viewer (--robot mujoco, needs a display)"),
    foxglove: bool = typer.Option(False, "--foxglove", help="live view for the Foxglove app at --foxglove-address"),
    foxglove_address: Optional[str] = typer.Option(None, help="HOST:PORT of the live view (default 127.0.0.1:8765; "
                                                   "implies --foxglove)"),
    arm_window: Optional[str] = typer.Option(None, help="how long an ARM request enables a re-arm (default 1 s, at most 10 s)"),
    log_rate: Optional[str] = typer.Option(None, help="rate of the per-tick log topics (default 1000 Hz, at most the "
                                           "control rate)"),
    log_queue: Optional[str] = typer.Option(None, help=LOG_QUEUE_HELP),
    realtime: bool = typer.Option(True, "--realtime/--no-realtime", help="ask for SCHED_FIFO (warns when refused)"),
    quiet: bool = typer.Option(False, help="print only safety events, warnings and errors"),
    max_force: Optional[str] = typer.Option(None, help="limit: largest actuator force a session may use, and largest "
                                            "master device force it may pass on (default 40 N, at most 1000 N)"),
    max_velocity: Optional[str] = typer.Option(None, help="limit: largest reference velocity of a session, and of its "
                                               "simulated operator (default 1 m/s, at most 10 m/s)"),
    workspace: Optional[str] = typer.Option(None, help="limit: half-width of the cube around the origin the slave may "
                                            "move in (default 0.5 m, at most 10 m)"),
    methods: Optional[str] = typer.Option(None, help="limit: methods an operator may use, e.g. 'mdt,mdt-dt' (default all: "
                                          "mmt, mdt, mdt-dt)"),
    method: Optional[str] = typer.Option(None, help=PIN_HELP),
    limit: Optional[str] = typer.Option(None, help=PIN_HELP),
    velocity: Optional[str] = typer.Option(None, help=PIN_HELP),
    k_init: Optional[str] = typer.Option(None, help=PIN_HELP),
    stiffness: Optional[str] = typer.Option(None, help=PIN_HELP),
    fps: Optional[str] = typer.Option(None, help=PIN_HELP),
    rate: Optional[str] = typer.Option(None, help="Control rate of this TOP's loop, 1000 (default) or 4000 Hz; "
                                       "sessions must propose the same."),
    measuring_time: Optional[str] = typer.Option(None, help=PIN_HELP),
    no_dt: bool = typer.Option(False, "--no-dt", help=PIN_HELP + " Deprecated."),
    margin: Optional[str] = typer.Option(None, help=PIN_HELP),
    task: Optional[str] = typer.Option(None, help=PIN_HELP),
    seed: Optional[int] = typer.Option(None, help=PIN_HELP),
    tilt: Optional[str] = typer.Option(None, help=PIN_HELP),
    config: Optional[Path] = typer.Option(None, help="scenario TOML file: every value in it pins the sessions (flags "
                                          "override it)"),
) -> None:
    """Teleoperator station: the TOP controller with the simulated robot, environment, sensors and camera.

    Each operator session proposes its scenario; the TOP accepts it within its limits (--max-force,
    --max-velocity, --workspace, --methods) and the values given to it with scenario flags, and
    restarts its simulated world from it. Without scenario flags every OP chooses its own."""
    from mdteleop.rt.cameras import check_camera_spec
    from mdteleop.rt.common import Reporter
    from mdteleop.rt.devices import BackendUnavailable
    from mdteleop.rt.robots import make_robot
    from mdteleop.rt.session import given_paths, pinned_values
    from mdteleop.rt.top import TopRuntime, key_line

    try:
        psk = _key(key)
        sc, data = _scenario(config, dict(method=method, limit=limit, velocity=velocity, k_init=k_init, stiffness=stiffness,
                                          fps=fps, rate=rate, measuring_time=measuring_time, no_dt=no_dt, margin=margin,
                                          task=task, seed=seed, tilt=tilt), given=True)
        pinned = pinned_values(sc, [p for p in given_paths(data) if p != "rate_hz"])
        limits = _limits(max_force, max_velocity, workspace, methods)
        if "op.method" in pinned and pinned["op.method"] not in limits.methods:
            raise _Bad(f"--method {pinned['op.method']} is not among --methods {','.join(limits.methods)}")
        addr = _address(listen, "--listen")
        serve_s = _positive(duration, "time", "--duration")
        from mdteleop.rt.camera_feed import make_video, parse_size

        try:
            cam_w, cam_h = parse_size(camera_size)
            check_camera_spec(camera)
            if not 1 <= camera_quality <= 100:
                raise ValueError(f"--camera-quality {camera_quality} not in 1..100")
        except (ValueError, BackendUnavailable) as e:
            raise _Bad(str(e)) from None
        if camera == "mujoco" and robot != "mujoco":
            raise _Bad(f"--camera mujoco renders the MuJoCo scene: it needs --robot mujoco (got --robot {robot})")
        if viewer and robot != "mujoco":
            raise _Bad(f"--viewer shows the MuJoCo scene: it needs --robot mujoco (got --robot {robot})")
        if viewer:
            from mdteleop.mujoco.robot import has_display

            if not has_display():
                raise _Bad("--viewer needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set); run without --viewer, "
                           "or use --camera mujoco to see the scene on the operator's side")
        window = _positive(arm_window, "time", "--arm-window", most=ARM_WINDOW_BOUND_S, unit="s")
        lrate = _log_rate(log_rate, sc.rate_hz)
        silent: list[str] = []
        try:
            if robot == "ros2":
                from mdteleop.cli.ros2_cmds import make_ros2_robot

                rb, silent = make_ros2_robot(sc, config, Reporter("top", quiet=quiet).line)
            else:
                rb = make_robot(robot, sc)
        except (ValueError, BackendUnavailable) as e:
            raise _Bad(str(e)) from None
        try:
            # sim: the state frames (and a ROS 2 robot's own camera images); others: a camera worker
            video = make_video(camera, sc, rb, cam_w, cam_h, camera_quality)
            if viewer:
                rb.open_viewer()
        except (ValueError, BackendUnavailable) as e:
            rb.close()
            raise _Bad(str(e)) from None
        lg = _open_log(log, "top", sc, psk, {"listen": f"{addr[0]}:{addr[1]}", "robot": robot, "camera": camera},
                       _log_queue(log_queue))
        try:
            from mdteleop.cli.ros2_cmds import open_view

            lg = open_view(foxglove, foxglove_address, "top", lg)
        except _Bad:
            _discard_log(lg)
            if video is not None:
                video.close()
            rb.close()
            raise
        if hasattr(lg, "view") and getattr(rb, "camera", None) is not None:
            rb.camera.view = lg.view
        reporter = Reporter("top", lg, quiet=quiet)
        if hasattr(rb, "reporter"):
            rb.reporter = reporter
        if silent:
            reporter.event("warning", f"warning: robot topic(s) {', '.join(silent)} silent after the wait: the TOP "
                           "refuses to arm until every subscribed stream publishes")
        try:
            rt = TopRuntime(sc, psk, addr, limits=limits, pinned=pinned, robot=rb, log=lg, reporter=reporter,
                            log_rate_hz=lrate, arm_window_s=window or 1.0, once=once, video=video)
        except OSError as e:
            _discard_log(lg)
            if video is not None:
                video.close()
            raise _Bad(str(e.strerror or e)) from None
    except _Bad as e:
        _fail(str(e))
    if video is not None:
        proc = getattr(video.camera, "proc", None)
        reporter.line(f"camera {camera}: {cam_w}x{cam_h} JPEG q{camera_quality} at {sc.world.fps:g} fps"
                      + (f" (worker pid {proc.pid})" if proc is not None else ""))
    reporter.line(f"{rt.describe()}; {key_line(psk)}")
    if hasattr(lg, "view"):
        reporter.line(f"foxglove live view at {lg.view.url}")
    try:
        stats = rt.run(serve_s, realtime=realtime)
        reporter.line(stats.summary())
        if hasattr(rt.robot, "status_line"):
            reporter.line(rt.robot.status_line())
        snap = rt.snapshot()
        reporter.line("counters: " + ", ".join(f"{k}={snap[k]}" for k in (
            "status_name", "rt_sessions", "rt_sessions_refused", "rx_commands", "rx_stale", "rx_old", "rx_late", "rx_bad",
            "rt_holds", "rt_safe_stops", "rt_stalls", "rt_arms",
            "rt_arm_flags_ignored", "endpoint_received", "endpoint_rejected_bad_tag", "endpoint_rejected_replay",
            "endpoint_rejected_malformed", "link_unknown_session", "link_off_path", "link_path_migrations")))
        if "log_dropped" in snap:
            reporter.line(f"log: {snap['log_messages']} messages, {snap['log_dropped']} dropped, writer {snap['log_writer']}")
        if video is not None and hasattr(video.camera, "stats"):
            cam = {**video.counters(), **{f"camera_{k}": v for k, v in video.camera.stats().items()}}
            reporter.line("camera: " + ", ".join(f"{k}={v}" for k, v in cam.items()))
    finally:
        rt.close()
        if lg is not None:
            lg.close()


def op_cmd(
    connect: Optional[str] = typer.Option(None, help="the TOP's (or the relay's) address, HOST:PORT"),
    key: Optional[Path] = typer.Option(None, help="pre-shared key file (from 'mdteleop keygen')"),
    log: Optional[Path] = typer.Option(None, help="write an MCAP log (refused if the file exists)"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write config, metrics (keys of 'simulate') and runtime "
                                             "(refused if the file exists, unless --force)"),
    force: bool = typer.Option(False, help="overwrite an existing --json file"),
    bind: Optional[str] = typer.Option(None, help="local UDP address (default: any address, any free port)"),
    foxglove: bool = typer.Option(False, "--foxglove", help="live view for the Foxglove app at --foxglove-address"),
    foxglove_address: Optional[str] = typer.Option(None, help="HOST:PORT of the live view (default 127.0.0.1:8765; "
                                                   "implies --foxglove)"),
    device: str = typer.Option("sim", help="haptic device: sim, pointer (the console page's pointer and arrow keys; "
                               "needs --console), forcedimension, openhaptics or package.module:Class"),
    console: Optional[str] = typer.Option(None, "--console", help="serve the operator console in the browser at "
                                          "[HOST][:PORT] (default 127.0.0.1, a free port; the URL with its token is "
                                          "printed); '--console' alone takes the default"),
    console_remote: bool = typer.Option(False, "--console-remote", help="allow --console on a non-loopback address "
                                        "(anyone who reaches it with the token can drive the OP)"),
    console_feed_fd: Optional[int] = typer.Option(None, "--console-feed-fd", hidden=True,
                                                  help="feed socket inherited from 'mdteleop console'"),
    force_limit: Optional[str] = typer.Option(None, help="force limit line of the console (default 4 N, the paper's "
                                              "Experiment B)"),
    auto_rearm: bool = typer.Option(False, help="the simulated operator re-arms the TOP by itself after a safe stop once "
                                    "the link is fresh (for unattended experiments; off by default)"),
    connect_timeout: Optional[str] = typer.Option(None, help="give up when the TOP has not answered and armed in this "
                                                  "time (default 10 s, at most 1 h)"),
    max_delay: Optional[str] = typer.Option(None, help="largest round trip MDT can compensate (default 4 s, at most 10 s)"),
    log_rate: Optional[str] = typer.Option(None, help="rate of the per-tick log topics (default 1000 Hz, at most the "
                                           "control rate)"),
    log_queue: Optional[str] = typer.Option(None, help=LOG_QUEUE_HELP),
    realtime: bool = typer.Option(True, "--realtime/--no-realtime", help="ask for SCHED_FIFO (warns when refused)"),
    quiet: bool = typer.Option(False, help="no metrics on stdout; only safety events, warnings and errors on stderr"),
    method: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " mmt, mdt (the paper's) or mdt-dt; OP and TOP "
                                         "must agree"),
    limit: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    velocity: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    k_init: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    stiffness: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (the areas' layout; the TOP holds the truth)"),
    fps: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    rate: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " Control rate, 1000 (default) or 4000 Hz."),
    measuring_time: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    no_dt: bool = typer.Option(False, "--no-dt", help=SCENARIO_HELP + " Deprecated."),
    margin: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " Added to Δt by method mdt-dt "
                                         "(default 5 ms; over the loopback relay, 10 ms removed the residual model jump "
                                         "when the shift limit did not bind)."),
    task: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    duration: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " Maximum trial duration (default 20 s)."),
    seed: Optional[int] = typer.Option(None, help=SCENARIO_HELP + " Seeds the simulated operator."),
    tilt: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (where the simulated operator's targets are)"),
    config: Optional[Path] = typer.Option(None, help="scenario TOML file; flags override it"),
) -> None:
    """Operator station: the OP controller with the simulated device and operator; runs one trial."""
    from mdteleop.cli.paths import OutputPathError, check_output, write_json_atomic
    from mdteleop.rt.common import Reporter
    from mdteleop.rt.devices import BackendUnavailable, make_device
    from mdteleop.rt.op import OpRuntime

    con = None  # (feed, console process or None, url or None)

    try:
        psk = _key(key)
        sc = _scenario(config, dict(method=method, limit=limit, velocity=velocity, k_init=k_init, stiffness=stiffness, fps=fps,
                                    rate=rate, measuring_time=measuring_time, no_dt=no_dt, margin=margin, task=task,
                                    duration=duration, seed=seed, tilt=tilt), virtual_ok=True)
        addr = _address(connect, "--connect", destination=True)
        bind_addr = None if bind is None else _address(bind, "--bind")
        timeout = _positive(connect_timeout, "time", "--connect-timeout", most=CONNECT_TIMEOUT_BOUND_S, unit="s")
        mdelay = _positive(max_delay, "time", "--max-delay", most=MAX_DELAY_BOUND_S,
                           unit="s (the master history holds rate x this many samples)")
        lrate = _log_rate(log_rate, sc.rate_hz)
        if json_path is not None:
            try:
                check_output(json_path, "--json", force=force)
            except OutputPathError as e:
                raise _Bad(str(e)) from None
            if log is not None and Path(log).resolve() == Path(json_path).resolve():
                raise _Bad(f"--log and --json name the same file {str(json_path)!r}")
        flimit = _positive(force_limit, "force", "--force-limit")
        if device == "pointer" and console is None and console_feed_fd is None:
            raise _Bad("--device pointer needs --console (the console page is the pointer)")
        try:
            dev = make_device(device, sc)
        except (ValueError, BackendUnavailable) as e:
            raise _Bad(str(e)) from None
        try:
            con = _start_console(console, console_remote, console_feed_fd, sc, device, 4.0 if flimit is None else flimit)
        except _Bad:
            dev.close()
            raise
        if device == "pointer":
            dev.attach(con[0])
        lg = _open_log(log, "op", sc, psk, {"connect": f"{addr[0]}:{addr[1]}", "device": device}, _log_queue(log_queue))
        try:
            from mdteleop.cli.ros2_cmds import open_view

            lg = open_view(foxglove, foxglove_address, "op", lg)
        except _Bad:
            _discard_log(lg)
            dev.close()
            raise
        if con is not None:
            from mdteleop.rt.common import ConsoleReporter

            reporter = ConsoleReporter("op", lg, con[0], quiet=quiet)
        else:
            reporter = Reporter("op", lg, quiet=quiet)
        try:
            rt = OpRuntime(sc, psk, addr, bind=bind_addr, device=dev, log=lg, reporter=reporter, log_rate_hz=lrate,
                           auto_rearm=auto_rearm, connect_timeout_s=timeout or 10.0, max_delay_s=mdelay or 4.0,
                           console=None if con is None else con[0])
        except (OSError, ValueError) as e:
            _discard_log(lg)
            dev.close()
            _stop_console(con)
            raise _Bad(str(getattr(e, "strerror", None) or e)) from None
    except _Bad as e:
        _fail(str(e))
    reporter.line(rt.describe())
    if con is not None and con[2] is not None:
        reporter.line(f"console: {con[2]}")
        if console_remote:
            reporter.line("warning: the console listens on a non-loopback address: anyone who reaches it with the "
                          "token can drive the OP")
    if hasattr(lg, "view"):
        reporter.line(f"foxglove live view at {lg.view.url}")
    code = 0
    try:
        stats = rt.run(realtime=realtime)
        payload = rt.result(stats)
        rt.write_final(payload)
        if con is not None:
            from mdteleop.console.launch import result_summary

            con[0].result(result_summary(payload))
        if json_path is not None:
            try:
                write_json_atomic(json_path, payload)
            except OSError as e:  # checked before the trial: only a race or a full disk gets here
                reporter.line(f"error: --json: cannot write {str(json_path)!r}: {e.strerror or e} (the metrics are in the log)")
                code = 1
        ep = rt.endpoint.counters
        if rt.t0_s is not None:  # a run that never started (refused, no TOP) ends with its one error line
            reporter.line(stats.summary())
            reporter.line(f"link: {payload['metrics']['packets']['telemetry']['lost']} telemetry rows lost, endpoint "
                          f"accepted {ep.received}, refused {ep.rejected_total} "
                          f"({', '.join(f'{k} {v}' for k, v in ep.rejected.items() if v) or 'none'})")
        if not quiet and rt.completed:
            m = payload["metrics"]
            for k in ("haptic_contact_time_s", "visual_contact_time_s", "asynchrony_s", "shift_at_contact_m", "model_jump_n",
                      "peak_master_force_n", "peak_contact_force_n", "rendering_energy_j", "stiffness_estimate_n_per_m"):
                v = m.get(k)
                typer.echo(f"{k:28s} {v:.6g}" if isinstance(v, float) else f"{k:28s} {json.dumps(v)}")
        if rt.phase_name == "failed":
            code = rt.fail_code or 1
        elif rt.interrupted_by is not None:
            code = 128 + rt.interrupted_by
            reporter.line(f"interrupted by signal {rt.interrupted_by}: trial not finished")
        elif not rt.started:
            code = 1
        elif not rt.valid:
            reporter.line(f"TRIAL INVALID: {'; '.join(rt.invalid_reasons)}; the metrics do not describe the scenario "
                          "(runtime.valid = false)")
            code = 3
    finally:
        rt.close()
        _stop_console(con)
        if lg is not None:
            lg.close()
    if code:
        raise typer.Exit(code)


def _start_console(address, remote: bool, feed_fd, sc, device: str, force_limit_n: float):
    """(feed, console process, url) for ``op --console``; (feed, None, None) for an inherited feed; None without."""
    from mdteleop.console import feed as F
    from mdteleop.console.launch import ConsoleProcess, op_hello, open_feed, require_server_library

    if address is None and feed_fd is None:
        return None
    if address is not None and feed_fd is not None:
        raise _Bad("--console and --console-feed-fd exclude each other")
    proc = url = None
    if feed_fd is not None:
        try:
            feed = open_feed(feed_fd)
        except ValueError as e:
            raise _Bad(str(e)) from None
    else:
        from mdteleop.console.server import ConsoleAddressError, bind_console, console_url, new_token, parse_console_address

        try:
            require_server_library()
            host, port = parse_console_address(address)
            lsock = bind_console(host, port, allow_remote=remote)
        except (ImportError, ConsoleAddressError) as e:
            raise _Bad(str(e)) from None
        token = new_token()
        url = console_url(lsock, token)
        op_end, con_end = F.socket_pair()
        proc = ConsoleProcess(lsock, con_end, token, force_limit_n=force_limit_n, allow_remote=remote)
        feed = F.OpConsoleFeed(op_end)
    feed.hello(op_hello(sc, device, force_limit_n))
    return feed, proc, url


def _stop_console(con) -> None:
    if con is None:
        return
    con[0].close()
    if con[1] is not None:
        con[1].close()


def relay_cmd(
    listen: Optional[str] = typer.Option(None, help="address the OP connects to, HOST:PORT"),
    to: Optional[str] = typer.Option(None, help="the TOP's address, HOST:PORT"),
    delay: Optional[str] = typer.Option(None, help="round trip, split equally (e.g. '200ms'); or give the two below"),
    delay_forward: Optional[str] = typer.Option(None, help="OP -> TOP delay, e.g. '100ms'"),
    delay_backward: Optional[str] = typer.Option(None, help="TOP -> OP delay, e.g. '100ms'"),
    jitter: Optional[str] = typer.Option(None, help="Gaussian delay jitter (std) per direction, e.g. '5ms'"),
    loss: Optional[str] = typer.Option(None, help="datagram loss per direction, e.g. '1%'"),
    burst_len: Optional[float] = typer.Option(None, help="mean loss burst length [datagrams] (Gilbert-Elliott); "
                                              "default: independent losses"),
    duplicate: Optional[str] = typer.Option(None, help="duplication probability, e.g. '0.1%'"),
    reorder: bool = typer.Option(False, help="let jittered datagrams overtake each other"),
    seed: int = typer.Option(0, help="seed of the impairments"),
    duration: Optional[str] = typer.Option(None, help="run this long (default: until SIGTERM/Ctrl-C)"),
    realtime: bool = typer.Option(True, "--realtime/--no-realtime", help="ask for SCHED_FIFO, so that release "
                                  "times are kept under CPU load (warns when refused)"),
) -> None:
    """User-space network emulator between 'op' and 'top' (delay, jitter, loss, duplication, reordering)."""
    import signal

    from mdteleop.net.relay import relay_main

    try:
        lst = _address(listen, "--listen")
        dst = _address(to, "--to", destination=True)
        rt = _quantity(delay, "time", "--delay")
        fwd = _quantity(delay_forward, "time", "--delay-forward")
        bwd = _quantity(delay_backward, "time", "--delay-backward")
        if rt is not None and (fwd is not None or bwd is not None):
            raise _Bad("--delay (round trip) and --delay-forward/--delay-backward exclude each other")
        if rt is not None:
            fwd = bwd = rt / 2.0
        for name, v in (("--delay", rt), ("--delay-forward", fwd), ("--delay-backward", bwd)):
            if v is not None and not 0.0 <= v <= 60.0:
                raise _Bad(f"{name}: {v:g} s not in 0..60 s")
        jit = _quantity(jitter, "time", "--jitter")
        ls = _quantity(loss, "fraction", "--loss")
        dup = _quantity(duplicate, "fraction", "--duplicate")
        dur = _positive(duration, "time", "--duration")
        if burst_len is not None and not (math.isfinite(burst_len) and burst_len >= 1.0):
            raise _Bad(f"--burst-len: {burst_len!r} must be >= 1")
    except _Bad as e:
        _fail(str(e))

    def _term(signum, frame):
        raise KeyboardInterrupt  # relay_main prints its counters and returns

    prev_sched = None
    if realtime:
        import warnings

        from mdteleop.net.relay import RELAY_PRIORITY
        from mdteleop.rt.loop import try_realtime

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            prev_sched = try_realtime(RELAY_PRIORITY)  # below the stations: see RELAY_PRIORITY
        for w in caught:
            typer.echo(f"relay: warning: {w.message}", err=True)
    from mdteleop.rt.loop import TIMER_SLACK_NS, set_timer_slack

    # the relay sleeps until its releases are due: the kernel's default timer slack (50 µs) would
    # make every one that much later
    prev_slack = set_timer_slack(TIMER_SLACK_NS)
    old = signal.signal(signal.SIGTERM, _term)
    try:
        relay_main(f"{lst[0]}:{lst[1]}" if ":" not in lst[0] else f"[{lst[0]}]:{lst[1]}",
                   f"{dst[0]}:{dst[1]}" if ":" not in dst[0] else f"[{dst[0]}]:{dst[1]}",
                   fwd or 0.0, bwd or 0.0, jit or 0.0, ls or 0.0, dup or 0.0, reorder, seed, dur, burst_len=burst_len)
    except ValueError as e:
        _fail(str(e))
    except OSError as e:
        _fail(str(e.strerror or e))
    finally:
        signal.signal(signal.SIGTERM, old)
        if prev_slack is not None:
            set_timer_slack(prev_slack)
        if prev_sched is not None:  # called in-process (tests, a Python caller): the thread's policy as it was
            from mdteleop.rt.loop import restore_scheduler

            restore_scheduler(prev_sched)


def summarize_cmd(
    path: Path = typer.Argument(..., help="an MCAP log written by 'op' or 'top'"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
    max_events: int = typer.Option(40, help="events listed at most"),
) -> None:
    """Print the metrics, loop statistics, counters and events of a log."""
    from mdteleop.rt.common import clean_json
    from mdteleop.rt.logsummary import format_summary, summarize_log

    try:
        d = summarize_log(path)
    except (FileNotFoundError, ValueError) as e:  # missing, not MCAP, damaged
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps(clean_json(d), indent=2, sort_keys=True))
    else:
        typer.echo(format_summary(d, max_events=max_events))


OPTIONAL_VALUE = {"--console": "auto"}  # options whose value may be left out ('op --console')


def optional_values(args: list[str]) -> list[str]:
    """``--console`` without a value (last, or followed by another option) becomes ``--console=auto``:
    click has no options with an optional value."""
    out = []
    for i, a in enumerate(args):
        if a in OPTIONAL_VALUE and (i + 1 == len(args) or args[i + 1].startswith("-")):
            out.append(f"{a}={OPTIONAL_VALUE[a]}")
        else:
            out.append(a)
    return out


def register(app: typer.Typer) -> None:
    """Add the networked-runtime commands to the ``mdteleop`` app."""
    app.command("keygen")(keygen_cmd)
    app.command("top")(top_cmd)
    app.command("op")(op_cmd)
    app.command("relay")(relay_cmd)
    log_app = typer.Typer(no_args_is_help=True, help="Inspect MCAP logs of networked runs.")
    log_app.command("summarize")(summarize_cmd)
    from mdteleop.cli.ros2_cmds import export_cmd, ros2_sim_cmd

    log_app.command("export")(export_cmd)
    app.add_typer(log_app, name="log")
    app.command("ros2-sim")(ros2_sim_cmd)


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use the 'mdteleop' command")
