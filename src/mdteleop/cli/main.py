"""Command-line interface (SPEC §8). ``mdteleop --help`` lists the commands.

Bad input exits with status 2 and one line naming the bad value.
"""

from __future__ import annotations

import math
import os
import sys
import warnings
from pathlib import Path
from typing import Any, Optional

import typer
from pydantic import ValidationError

from mdteleop.config import METHOD_TITLES, METHODS, Scenario, first_error
from mdteleop.signals import SignalExit
from mdteleop.units import EXAMPLES, SI_NAME, parse_quantity


class _Interrupted(Exception):
    """A KeyboardInterrupt inside a command (typer would turn it into a silent exit 130)."""


class _Group(typer.core.TyperGroup):
    def invoke(self, ctx):  # noqa: ANN001, ANN201
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            raise _Interrupted() from None


app = typer.Typer(cls=_Group, add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Model-mediated (MMT) and model-displaced (MDT) teleoperation under delay.")


@app.callback()
def _root() -> None:
    """Model-mediated (MMT) and model-displaced (MDT) teleoperation under delay."""


class UsageError(Exception):
    """Bad user input: reported in one line, exit status 2."""


def fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _set(d: dict, path: str, value: Any) -> None:
    keys = path.split(".")
    for k in keys[:-1]:
        d = d.setdefault(k, {})
    d[keys[-1]] = value


def _q(value: str | None, dim: str, flag: str, allow_list: bool = False):
    if value is None:
        return None
    try:
        if allow_list and "," in value:
            return [parse_quantity(v.strip(), dim, flag) for v in value.split(",")]
        return parse_quantity(value, dim, flag)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


NO_DT_DEPRECATED = ("warning: --no-dt is deprecated and will be removed in the next release: MDT (method mdt) "
                    "compensates T̂d only by default now, as in the paper; T̂d + Δt is method mdt-dt")


def scenario_from_flags(config: Path | None = None, **flags: Any) -> Scenario:
    """Scenario from an optional TOML file plus command-line overrides (flags win)."""
    return scenario_and_given(config, **flags)[0]


def scenario_and_given(config: Path | None = None, **flags: Any) -> tuple[Scenario, dict]:
    """(scenario, the data given explicitly: the TOML file's values with the flags over them)."""
    data: dict = {}
    if config is not None:
        import tomllib
        try:
            data = tomllib.loads(Path(config).read_text())
        except FileNotFoundError:
            raise UsageError(f"--config: no such file {str(config)!r}") from None
        except IsADirectoryError:
            raise UsageError(f"--config: {str(config)!r} is a directory") from None
        except OSError as e:
            raise UsageError(f"--config: cannot read {str(config)!r}: {e.strerror or e}") from None
        except UnicodeDecodeError:
            raise UsageError(f"--config: {str(config)!r} is not UTF-8 text") from None
        except tomllib.TOMLDecodeError as e:
            raise UsageError(f"--config: {config}: {e}") from None
        if isinstance(data.get("ros2"), dict):
            del data["ros2"]  # the ROS 2 back-end's settings: read by mdteleop.ros2.config, not part of the scenario
    mapping = {
        "method": ("op.method", None, False), "limit": ("op.limit_m", "length", False),
        "k_init": ("op.k_init_n_per_m", "stiffness", True), "stiffness": ("world.stiffness_n_per_m", "stiffness", True),
        "delay": ("network.delay_s", "time", False), "delay_forward": ("network.delay_forward_s", "time", False),
        "delay_backward": ("network.delay_backward_s", "time", False), "jitter": ("network.jitter_s", "time", False),
        "loss": ("network.loss", "fraction", False), "velocity": ("operator.velocity_m_per_s", "velocity", False),
        "fps": ("world.fps", "frequency", False), "rate": ("rate_hz", "frequency", False),
        "measuring_time": ("top.measuring_time_s", "time", False), "task": ("operator.task", None, False),
        "margin": ("op.margin_s", "time", False), "scene": ("world.scene", None, False),
        "duration": ("max_duration_s", "time", False),
    }
    given: dict[str, str] = {}  # config path -> the flag that set it, for the error message
    bare: dict[str, str] = {}  # config path -> SI unit, for a flag given as a bare number
    for key, (path, dim, lst) in mapping.items():
        v = flags.get(key)
        if v is None:
            continue
        flag = "--" + key.replace("_", "-")
        if dim is not None:
            v = _q(v, dim, flag, allow_list=lst)
        _set(data, path, v)
        given[path] = f"{flag} {flags[key]}"
        if dim is not None and dim != "fraction" and isinstance(flags[key], str) and _is_number(flags[key]):
            bare[path] = dim
    if flags.get("seed") is not None:
        _set(data, "seed", flags["seed"])
    if flags.get("tilt") is not None:  # the object's plane tilted about the world y axis
        a = _q(flags["tilt"], "angle", "--tilt")
        if not -math.radians(60) <= a <= math.radians(60):
            raise UsageError(f"--tilt {flags['tilt']}: must be within -60..60 deg")
        _set(data, "world.normal", (math.sin(a), 0.0, math.cos(a)))
    if flags.get("no_dt"):
        if flags.get("method") == "mdt-dt":
            raise UsageError("--no-dt and --method mdt-dt contradict each other (mdt-dt compensates T̂d + Δt); "
                             "--no-dt is deprecated: drop it")
        typer.echo(NO_DT_DEPRECATED, err=True)
        if data.get("op", {}).get("method") == "mdt-dt":  # from --config: --no-dt still means T̂d only
            _set(data, "op.method", "mdt")
    if flags.get("reorder"):
        _set(data, "network.reorder", True)
    try:
        with warnings.catch_warnings(record=True) as caught:  # a config file's deprecated keys
            warnings.simplefilter("always", FutureWarning)
            sc = Scenario.model_validate(data)
        for w in caught:
            if issubclass(w.category, FutureWarning):
                typer.echo(f"warning: {w.message}", err=True)
        return sc, data
    except ValidationError as e:
        msg = first_error(e)
        loc = ".".join(str(x) for x in e.errors()[0]["loc"])
        if not loc:  # a check across fields names the field first: name the flag that set it too
            loc = msg.split(" ", 1)[0]
            if loc in given:
                raise UsageError(f"{given[loc]}: {msg}") from None
        if loc in given:  # name the flag the user typed, not only the config field it sets
            msg = f"{given[loc]}: {msg}"
            if loc in bare:
                msg += f" (a bare number is in {SI_NAME[bare[loc]]}; give a unit, e.g. {EXAMPLES[bare[loc]]})"
        raise UsageError(msg) from None


def _metrics_table(results: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    keys = ["haptic_contact_time_s", "visual_contact_time_s", "asynchrony_s", "shift_at_contact_m",
            "model_jump_n", "max_force_rate_n_per_s", "peak_master_force_n", "peak_contact_force_n",
            "rendering_energy_j", "stiffness_errors"]
    tab = Table(title="trial metrics (SI units)")
    tab.add_column("metric")
    for name in results:
        tab.add_column(name, justify="right")
    for k in keys:
        row = []
        for res in results.values():
            v = res.metrics.get(k)
            row.append("—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v)))
        tab.add_row(k, *row)
    row = []
    for res in results.values():
        est = res.metrics["stiffness_estimate_n_per_m"]
        row.append(", ".join(f"{float(v):.0f}" for v in est.values()) or "—")
    tab.add_row("stiffness_estimate_n_per_m", *row)
    Console(stderr=False).print(tab)


PLOT_SUFFIXES = (".png", ".svg", ".pdf")  # plot_trials: matplotlib's savefig picks the format by suffix


def _check_outputs(outputs: dict[str, Path | None], force: bool) -> dict[str, Path]:
    """``paths.check_output`` for each given ``--flag: path``, and no two flags naming one file.
    Raises UsageError naming the flag and the path; writes nothing that stays."""
    from mdteleop.cli import paths

    checked: dict[str, Path] = {}
    for flag, path in outputs.items():
        if path is None:
            continue
        try:
            checked[flag] = paths.check_output(path, flag, force=force,
                                               suffixes=PLOT_SUFFIXES if flag == "--plot" else None)
        except paths.OutputPathError as e:
            raise UsageError(str(e)) from None
    seen: dict[Path, str] = {}
    for flag, p in checked.items():
        key = p.resolve()
        if key in seen:
            raise UsageError(f"{seen[key]} and {flag} name the same file {str(p)!r}")
        seen[key] = flag
    return checked


def _jit_cache_cold() -> bool:
    """True when the compiled trial loop is not in numba's cache for the current sources (the
    first run after an install or a code change compiles for about 30 s). Reads one small index
    file; _jitcache keys the cache directory by a hash of the sources, so a stale one is not found."""
    from mdteleop.sim import runner

    try:
        return not runner._loop._cache._cache_file._load_index()  # numba internals: {} if missing/stale
    except Exception:  # another numba layout: fall back to "the keyed cache directory is empty"
        d = os.environ.get("NUMBA_CACHE_DIR")
        return not d or not any(Path(d).rglob("*.nbi"))


def _clean(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats -> None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


@app.command()
def simulate(
    method: Optional[str] = typer.Option(None, help="mmt, mdt (the paper's: shift over T̂d) or mdt-dt (mdteleop's "
                                         "extension: over T̂d + Δt + margin); default mdt"),
    delay: Optional[str] = typer.Option(None, help="round-trip delay Td, e.g. '200ms' (default 200 ms)"),
    delay_forward: Optional[str] = typer.Option(
        None, help="forward (OP->TOP) delay; default Td/2, or Td minus the backward delay; both given: Td is their sum"),
    delay_backward: Optional[str] = typer.Option(None, help="backward (TOP->OP) delay; default Td/2, or Td minus the forward delay"),
    velocity: Optional[str] = typer.Option(None, help="operator's target velocity, e.g. '20cm/s'"),
    limit: Optional[str] = typer.Option(None, help="MDT shift limit x_limit, e.g. '3cm' (default 5 cm)"),
    k_init: Optional[str] = typer.Option(None, help="prior stiffness, e.g. '5N/cm' (comma list: per area)"),
    stiffness: Optional[str] = typer.Option(None, help="true stiffness, e.g. '25N/cm' (comma list: areas)"),
    fps: Optional[str] = typer.Option(None, help="camera frame rate (default 30)"),
    rate: Optional[str] = typer.Option(None, help="control rate (default 1000 Hz)"),
    jitter: Optional[str] = typer.Option(None, help="delay jitter std per direction, e.g. '5ms'"),
    loss: Optional[str] = typer.Option(None, help="packet loss, e.g. '1%'"),
    reorder: bool = typer.Option(False, help="let jittered packets overtake"),
    measuring_time: Optional[str] = typer.Option(None, help="stiffness measuring time Δt (default 50 ms)"),
    no_dt: bool = typer.Option(False, "--no-dt", help="deprecated: MDT compensates T̂d only by default now"),
    margin: Optional[str] = typer.Option(None, help="added to Δt by method mdt-dt (default 5 ms)"),
    scene: Optional[str] = typer.Option(None, help="measured (the TOP measures the stiffness, Δt; default) or virtual "
                                        "(the stiffness is reported at contact, Δt = 0: the paper's Experiment A)"),
    task: Optional[str] = typer.Option(None, help="press (Experiment A trial) or liver (Experiment B)"),
    duration: Optional[str] = typer.Option(None, help="maximum trial duration (default 20 s)"),
    seed: Optional[int] = typer.Option(None, help="random seed (default 0)"),
    tilt: Optional[str] = typer.Option(None, help="tilt of the object's plane about the y axis, e.g. '20deg' (default 0)"),
    world: str = typer.Option("builtin", help="remote world: builtin (the fast compiled one) or mujoco (the arm, "
                              "sensors and object in MuJoCo: pip install -e '.[mujoco]')"),
    config: Optional[Path] = typer.Option(None, help="scenario TOML file; flags override it"),
    compare: bool = typer.Option(False, help="run mmt, mdt and mdt-dt on the same scenario and seed"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write config and metrics as JSON"),
    plot: Optional[Path] = typer.Option(None, help="write a figure of the trial(s): .png, .svg or .pdf"),
    force: bool = typer.Option(False, help="overwrite existing --json/--plot files (refused otherwise)"),
    quiet: bool = typer.Option(False, help="no table on stdout, and no note on stderr when the simulator "
                                           "is compiled (first run after install or a code change)"),
) -> None:
    """One approach-press-release trial (Experiment A's kind), or MMT vs MDT vs MDT-DT with --compare."""
    from mdteleop.sim.runner import run_trial

    flags = dict(method=method, delay=delay, delay_forward=delay_forward, delay_backward=delay_backward,
                 velocity=velocity, limit=limit, k_init=k_init, stiffness=stiffness, fps=fps, rate=rate,
                 jitter=jitter, loss=loss, reorder=reorder, measuring_time=measuring_time, no_dt=no_dt,
                 margin=margin, scene=scene, task=task, duration=duration, seed=seed, tilt=tilt)
    try:
        if world not in ("builtin", "mujoco"):
            raise UsageError(f"--world {world!r} is not one of builtin, mujoco")
        if compare and method is not None:
            raise UsageError(f"--compare runs all three methods; drop --method {method}")
        sc = scenario_from_flags(config, **flags)
        if compare:
            scs = {m: sc.model_copy(update={"op": sc.op.model_copy(update={"method": m})}) for m in METHODS}
        else:
            scs = {sc.op.method: sc}
        out_paths = _check_outputs({"--json": json_path, "--plot": plot}, force)
    except UsageError as e:
        fail(str(e))
    if world == "mujoco":
        from mdteleop.rt.devices import BackendUnavailable

        try:
            from mdteleop.mujoco.trial import run_mujoco_trial
        except BackendUnavailable as e:
            fail(str(e))
        runner_fn = run_mujoco_trial
    else:
        runner_fn = run_trial
    if not quiet and _jit_cache_cold():
        typer.echo("compiling the simulator (first run after install or a code change, about 30 s)...", err=True)
    results = {name: runner_fn(s) for name, s in scs.items()}
    if not quiet:
        _metrics_table(results)
    if json_path is not None:
        if compare:
            payload = {name: {"config": r.scenario.model_dump(mode="json"), "metrics": r.metrics}
                       for name, r in results.items()}
        else:
            r = next(iter(results.values()))
            payload = {"config": r.scenario.model_dump(mode="json"), "metrics": r.metrics}
        from mdteleop.cli.paths import write_json_atomic

        try:
            write_json_atomic(out_paths["--json"], _clean(payload))
        except OSError as e:  # checked before the run; only a race or a full disk gets here
            fail(f"--json: cannot write {str(json_path)!r}: {e.strerror or e}")
    if plot is not None:
        from mdteleop.report.trial import plot_trials

        try:
            out = plot_trials(list(results.values()), out_paths["--plot"], titles=[METHOD_TITLES[n] for n in results])
        except OSError as e:
            fail(f"--plot: cannot write {str(plot)!r}: {e.strerror or e}")
        if not quiet:
            typer.echo(f"figure written to {out}")


def _register_optional() -> None:
    """Sub-commands of the other layers, when present."""
    import importlib

    for mod in ("mdteleop.cli.experiment_cmds", "mdteleop.cli.net_cmds", "mdteleop.cli.console_cmds",
                "mdteleop.cli.study_cmds"):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise
            continue
        m.register(app)


_register_optional()


def _startup_signals() -> None:
    """SIGTERM, SIGINT and SIGHUP before a command installs its own handlers (during the imports,
    the compilation of the control code, the set-up): a stop at once, reported in one line.
    ``top`` and ``relay`` were asked to stop and exit 0; anything else exits 128 + signal."""
    import signal

    def handler(signum: int, frame: Any) -> None:  # noqa: ARG001
        raise SignalExit(signum, "during start-up")

    for name in ("SIGTERM", "SIGINT", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            try:
                signal.signal(sig, handler)
            except (ValueError, OSError):  # not the main thread
                pass


def _command_name(argv: list[str]) -> str:
    words = [a for a in argv if not a.startswith("-")]
    return " ".join(words[:2]) if words[:1] in (["experiment"], ["log"]) else (words[0] if words else "mdteleop")


def main() -> None:
    """The ``mdteleop`` entry point: every usage error, ours or the option parser's, is one line
    ``error: ...`` on stderr and exit status 2 (no usage box); an unexpected error anywhere is one
    line ``error: internal error ...`` and exit status 1 (never a traceback); a signal is one line
    and exit status 128 + signal number (``top`` and ``relay``: 0, a requested stop)."""
    try:
        from typer._click import exceptions as cx  # recent typer vendors its own click
    except ImportError:
        from click import exceptions as cx
    import click

    cmd = _command_name(sys.argv[1:])
    _startup_signals()
    args = sys.argv[1:]
    if "--console" in args:
        from mdteleop.cli.net_cmds import optional_values

        args = optional_values(args)
    try:
        rc = app(args=args, standalone_mode=False)
    except cx.NoArgsIsHelpError as e:  # bare 'mdteleop' or a group without a command
        typer.echo(e.ctx.get_help() if e.ctx is not None else str(e), err=True)
        sys.exit(2)
    except cx.UsageError as e:  # unknown option, bad value for an int option, ...
        where = e.ctx.command_path if e.ctx is not None else "mdteleop"
        typer.echo(f"error: {' '.join(e.format_message().split())} (see '{where} --help')", err=True)
        sys.exit(2)
    except (typer.Abort, click.exceptions.Abort):  # Ctrl-C at a prompt
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except UsageError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(2)
    except SignalExit as e:
        typer.echo(f"{cmd}: stopped by signal {e.signum}{' ' + e.text if e.text else ''}", err=True)
        sys.exit(0 if cmd in ("top", "relay") else e.code)
    except (KeyboardInterrupt, _Interrupted):
        typer.echo(f"{cmd}: interrupted", err=True)
        sys.exit(130)
    except SystemExit:
        raise
    except MemoryError:
        typer.echo(f"error: {cmd}: out of memory (a size given on the command line may be too large)", err=True)
        sys.exit(1)
    except Exception as e:  # the last resort: one line, never a traceback
        text = " ".join(str(e).split()) or "(no message)"
        typer.echo(f"error: internal error in '{cmd}': {type(e).__name__}: {text[:300]}", err=True)
        sys.exit(1)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
