"""``mdteleop console``: OP (pointer device), TOP (simulated world) and a delay emulator on this
machine at real time, driven from the browser. Registered by :func:`register`."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def console_cmd(
    listen: str = typer.Option("127.0.0.1:0", "--listen", help="address of the web page, HOST:PORT (port 0: a free one)"),
    remote: bool = typer.Option(False, "--remote", help="allow a non-loopback --listen address (anyone who reaches it "
                                "with the URL's token can use the console)"),
    open_browser: bool = typer.Option(False, "--open", help="open the console in the default browser"),
    method: str = typer.Option("mmt", help="first trial's method: mmt, mdt or mdt-dt (switch in the page)"),
    delay: str = typer.Option("200ms", help="first trial's round-trip delay Td (split equally)"),
    limit: str = typer.Option("5cm", help="MDT shift limit x_limit"),
    stiffness: str = typer.Option("25N/cm", help="the object's stiffness"),
    k_init: str = typer.Option("5N/cm", help="prior stiffness rendered until the measured one arrives"),
    world: str = typer.Option("sim", help="the remote world: sim (built in) or mujoco (a 7-DoF arm in MuJoCo, its "
                              "camera's rendered images shown in the page; pip install -e '.[mujoco]')"),
    camera: Optional[str] = typer.Option(None, help="the TOP's camera: sim (the scene drawn from state frames) or pattern; "
                                         "with --world mujoco: mujoco (default) or sim"),
    force_limit: str = typer.Option("4N", help="force limit line of the page (the paper's Experiment B: 4 N)"),
    out: Optional[Path] = typer.Option(None, help="keep each trial's JSON result and MCAP logs in this directory "
                                       "(default: a temporary directory, removed at exit)"),
    intro: bool = typer.Option(True, "--intro/--no-intro", help="show the short instructions when the page opens"),
    quiet: bool = typer.Option(False, help="no status lines (the URL is always printed)"),
) -> None:
    """Try MMT and MDT in the browser: drag (or hold the arrow keys) to touch a simulated object
    through a delayed link; every press is a trial, its metrics are listed in the page."""
    import asyncio

    from mdteleop.console.launch import require_server_library
    from mdteleop.console.local import LocalConsole, Settings, cleanup, free_workdir, serve
    from mdteleop.console.server import bind_console, console_url, new_token, parse_console_address
    from mdteleop.rt.cameras import check_camera_spec
    from mdteleop.rt.devices import BackendUnavailable
    from mdteleop.units import parse_quantity

    try:
        require_server_library()
        vals = {}
        for flag, text, dim, scale in (("--delay", delay, "time", 1e3), ("--limit", limit, "length", 100.0),
                                       ("--stiffness", stiffness, "stiffness", 0.01), ("--k-init", k_init, "stiffness", 0.01),
                                       ("--force-limit", force_limit, "force", 1.0)):
            vals[flag] = parse_quantity(text, dim, flag) * scale
        settings = Settings.checked({"method": method, "delay_ms": vals["--delay"], "limit_cm": vals["--limit"],
                                     "stiffness_n_per_cm": vals["--stiffness"], "prior_n_per_cm": vals["--k-init"]})
        if not 0 < vals["--force-limit"] <= 100:
            raise ValueError(f"--force-limit {force_limit!r} not in (0, 100] N")
        if world not in ("sim", "mujoco"):
            raise ValueError(f"--world {world!r} is not sim or mujoco")
        if world == "mujoco":
            from mdteleop.mujoco import require

            try:
                require()
            except BackendUnavailable as e:
                raise ValueError(f"--world mujoco: {e}") from None
        camera = camera or ("mujoco" if world == "mujoco" else "sim")
        offered = ("sim", "pattern", "mujoco") if world == "mujoco" else ("sim", "pattern")
        if camera not in offered:
            raise ValueError(f"--camera {camera!r}: the local console offers {', '.join(offered)} with --world {world}")
        check_camera_spec(camera)
        host, port = parse_console_address(listen, "--listen")
        lsock = bind_console(host, port, allow_remote=remote, flag="--listen", remote_flag="--remote")
    except (ValueError, ImportError, BackendUnavailable) as e:
        _fail(str(e))
    if out is not None and out.exists() and not out.is_dir():
        _fail(f"--out {str(out)!r} is a file, not a directory")
    workdir, keep = free_workdir(out)
    token = new_token()
    url = console_url(lsock, token)
    lc = LocalConsole(settings, workdir=workdir, keep=keep, camera=camera, quiet=quiet,
                      top_args=("--robot", "mujoco") if world == "mujoco" else (),
                      log=lambda s: typer.echo(s, err=True))

    def ready() -> None:
        typer.echo(f"console: {url}")
        sys.stdout.flush()
        if remote:
            typer.echo("warning: the console listens on a non-loopback address: anyone who reaches it with the "
                       "token can use it", err=True)
        if open_browser:
            import webbrowser

            webbrowser.open(url)

    try:
        asyncio.run(serve(lc, lsock, token, allow_remote=remote, force_limit_n=vals["--force-limit"], intro=intro,
                          on_ready=ready))
    except KeyboardInterrupt:
        pass
    finally:
        cleanup(workdir, keep)
    if not quiet:
        typer.echo(f"console: {len(lc.trials)} trial(s)" + (f"; results and logs in {workdir}" if keep else ""), err=True)


def register(app: typer.Typer) -> None:
    app.command("console")(console_cmd)
