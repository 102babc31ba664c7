"""Networked-runtime commands: ``keygen``, ``top``, ``op``, ``relay``, ``log summarize``.

Registered on the main ``mdteleop`` app by :func:`register`. Bad input (flags, key file,
log file, address) exits with status 2 and one line ``error: ...`` on stderr, before any
socket is opened. ``op`` and ``top`` take the scenario flags and ``--config`` TOML of
``simulate`` (the network flags excepted: the real network, or ``relay``, sets the delay),
so a networked run and a simulated run of one scenario compare metric by metric.

Exit status of ``op``: 0 the trial ran to its end; 1 no connection / the TOP never armed;
2 bad input or the TOP refused the configuration; 128 + signal number when interrupted.
``top`` exits 0 when asked to stop (SIGTERM, SIGINT, ``--duration``, ``--once``).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, Optional

import typer

SCENARIO_HELP = "Same meaning as for 'simulate'."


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


def _positive(value: str | None, dim: str, flag: str, *, allow_zero: bool = False) -> float | None:
    v = _quantity(value, dim, flag)
    if v is not None and not (v > 0 or (allow_zero and v == 0)):
        raise _Bad(f"{flag}: {value!r} must be {'>= 0' if allow_zero else '> 0'}")
    return v


def _scenario(config: Path | None, flags: dict[str, Any]):
    from mdteleop.cli.main import UsageError, scenario_from_flags

    try:
        return scenario_from_flags(config, **flags)
    except UsageError as e:
        raise _Bad(str(e)) from None


def _key(path: Path | None) -> bytes:
    from mdteleop.net.protocol import KeyFileError, load_key

    if path is None:
        raise _Bad("--key PATH is required (a pre-shared key file from 'mdteleop keygen PATH'); refusing to run without one")
    try:
        return load_key(path)
    except KeyFileError as e:
        raise _Bad(str(e)) from None


def _address(text: str | None, flag: str):
    from mdteleop.net.udp import parse_hostport

    if text is None:
        raise _Bad(f"{flag} HOST:PORT is required")
    try:
        return parse_hostport(text, what=flag)
    except ValueError as e:
        raise _Bad(str(e)) from None


def _open_log(path: Path | None, station: str, sc, psk: bytes, extra: dict[str, str]):
    from mdteleop.net.mcaplog import ProcessLogger
    from mdteleop.net.protocol import key_fingerprint

    if path is None:
        return None
    meta = {"scenario": json.dumps(sc.model_dump(mode="json"), sort_keys=True), "key_fingerprint": key_fingerprint(psk), **extra}
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        return ProcessLogger(path, station=station, metadata=meta)
    except FileExistsError as e:
        raise _Bad(f"--log: {e} (a log is never overwritten: choose another name or remove it)") from None
    except OSError as e:
        raise _Bad(f"--log: cannot write {str(path)!r} ({e.strerror})") from None


def _discard_log(lg) -> None:
    """Close and remove a log opened before a set-up step failed (it would hold nothing)."""
    if lg is not None:
        lg.close()
        lg.path.unlink(missing_ok=True)


def _log_rate(value: str | None) -> float:
    v = _positive(value, "frequency", "--log-rate")
    return 1000.0 if v is None else v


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
    robot: str = typer.Option("sim", help="robot back-end: 'sim' or package.module:Class"),
    camera: str = typer.Option("sim", help="video for the operator console: 'sim' (state frames, drawn in 3D), 'pattern' "
                               "(synthetic JPEG frames carrying their number and capture time), 'opencv:N' or "
                               "package.module:Class (a CameraBackend); frame rate: --fps"),
    camera_size: str = typer.Option("640x480", help="image frame size WIDTHxHEIGHT [px]"),
    camera_quality: int = typer.Option(75, help="JPEG quality of image frames, 1..100"),
    arm_window: Optional[str] = typer.Option(None, help="how long an ARM request enables a re-arm (default 1 s)"),
    log_rate: Optional[str] = typer.Option(None, help="rate of the per-tick log topics (default 1000 Hz)"),
    realtime: bool = typer.Option(True, "--realtime/--no-realtime", help="ask for SCHED_FIFO (warns when refused)"),
    quiet: bool = typer.Option(False, help="print only safety events, warnings and errors"),
    method: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    limit: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    velocity: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (unused by the TOP)"),
    k_init: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (unused by the TOP)"),
    stiffness: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    fps: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    rate: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " Control rate, 1000 (default) or 4000 Hz."),
    measuring_time: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    no_dt: bool = typer.Option(False, "--no-dt", help=SCENARIO_HELP + " (unused by the TOP)"),
    task: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    seed: Optional[int] = typer.Option(None, help=SCENARIO_HELP + " Seeds the simulated world's sensor noise."),
    config: Optional[Path] = typer.Option(None, help="scenario TOML file; flags override it"),
) -> None:
    """Teleoperator station: the TOP controller with the simulated robot, environment, sensors and camera."""
    from mdteleop.rt.cameras import CameraFeed, VideoSender, check_camera_spec, parse_size
    from mdteleop.rt.common import Reporter
    from mdteleop.rt.devices import BackendUnavailable
    from mdteleop.rt.robots import make_robot
    from mdteleop.rt.top import TopRuntime, key_line

    try:
        psk = _key(key)
        sc = _scenario(config, dict(method=method, limit=limit, velocity=velocity, k_init=k_init, stiffness=stiffness, fps=fps,
                                    rate=rate, measuring_time=measuring_time, no_dt=no_dt, task=task, seed=seed))
        addr = _address(listen, "--listen")
        serve_s = _positive(duration, "time", "--duration")
        window = _positive(arm_window, "time", "--arm-window")
        lrate = _log_rate(log_rate)
        try:
            check_camera_spec(camera)
            cam_w, cam_h = parse_size(camera_size)
            if not 1 <= camera_quality <= 100:
                raise ValueError(f"--camera-quality {camera_quality} not in 1..100")
            rb = make_robot(robot, sc)
        except (ValueError, BackendUnavailable) as e:
            raise _Bad(str(e)) from None
        video = None
        if camera != "sim":
            try:
                video = VideoSender(CameraFeed(camera, width=cam_w, height=cam_h, fps=sc.world.fps, quality=camera_quality))
            except (ValueError, BackendUnavailable) as e:
                rb.close()
                raise _Bad(str(e)) from None
        lg = _open_log(log, "top", sc, psk, {"listen": f"{addr[0]}:{addr[1]}", "robot": robot, "camera": camera})
        reporter = Reporter("top", lg, quiet=quiet)
        try:
            rt = TopRuntime(sc, psk, addr, robot=rb, log=lg, reporter=reporter, log_rate_hz=lrate,
                            arm_window_s=window or 1.0, once=once, video=video)
        except OSError as e:
            _discard_log(lg)
            if video is not None:
                video.close()
            raise _Bad(str(e.strerror or e)) from None
    except _Bad as e:
        _fail(str(e))
    if video is not None:
        reporter.line(f"camera {camera}: {cam_w}x{cam_h} JPEG q{camera_quality} at {sc.world.fps:g} fps (worker pid "
                      f"{video.camera.proc.pid})")
    reporter.line(f"{rt.describe()}; {key_line(psk)}")
    try:
        stats = rt.run(serve_s, realtime=realtime)
        reporter.line(stats.summary())
        snap = rt.snapshot()
        reporter.line("counters: " + ", ".join(f"{k}={snap[k]}" for k in (
            "status_name", "rx_commands", "rx_stale", "rx_old", "rx_bad", "rt_holds", "rt_safe_stops", "rt_arms",
            "rt_arm_flags_ignored", "endpoint_received", "endpoint_rejected_bad_tag", "endpoint_rejected_replay",
            "endpoint_rejected_malformed", "link_unknown_session")))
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
                                                  "time (default 10 s)"),
    max_delay: Optional[str] = typer.Option(None, help="largest round trip MDT can compensate (default 4 s)"),
    log_rate: Optional[str] = typer.Option(None, help="rate of the per-tick log topics (default 1000 Hz)"),
    realtime: bool = typer.Option(True, "--realtime/--no-realtime", help="ask for SCHED_FIFO (warns when refused)"),
    quiet: bool = typer.Option(False, help="no metrics on stdout; only safety events, warnings and errors on stderr"),
    method: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    limit: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    velocity: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    k_init: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    stiffness: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " (the areas' layout; the TOP holds the truth)"),
    fps: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    rate: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " Control rate, 1000 (default) or 4000 Hz."),
    measuring_time: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    no_dt: bool = typer.Option(False, "--no-dt", help=SCENARIO_HELP),
    margin: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " Added to Δt in the MDT compensation "
                                         "(default 5 ms; over the loopback relay, 10 ms removed the residual model jump "
                                         "when the shift limit did not bind)."),
    task: Optional[str] = typer.Option(None, help=SCENARIO_HELP),
    duration: Optional[str] = typer.Option(None, help=SCENARIO_HELP + " Maximum trial duration (default 20 s)."),
    seed: Optional[int] = typer.Option(None, help=SCENARIO_HELP + " Seeds the simulated operator."),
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
                                    duration=duration, seed=seed))
        addr = _address(connect, "--connect")
        bind_addr = None if bind is None else _address(bind, "--bind")
        timeout = _positive(connect_timeout, "time", "--connect-timeout")
        mdelay = _positive(max_delay, "time", "--max-delay")
        lrate = _log_rate(log_rate)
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
        lg = _open_log(log, "op", sc, psk, {"connect": f"{addr[0]}:{addr[1]}", "device": device})
        if con is not None:
            from mdteleop.console.feed import ConsoleReporter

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
        elif not rt.completed:
            code = 1
        elif not rt.valid:
            stops = ", ".join(f"{t:.3f} s" for t in rt.top_stops_in_trial)
            reporter.line(f"TRIAL INVALID: the TOP went to safe stop during the trial (at {stops}); the metrics "
                          "do not describe the scenario (runtime.valid = false)")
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
        dst = _address(to, "--to")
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

    if realtime:
        import warnings

        from mdteleop.rt.loop import try_realtime

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            try_realtime()
        for w in caught:
            typer.echo(f"relay: warning: {w.message}", err=True)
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
    except (FileNotFoundError, ValueError) as e:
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
    app.add_typer(log_app, name="log")


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use the 'mdteleop' command")
