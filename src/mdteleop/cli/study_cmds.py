"""``mdteleop study a|b`` and ``mdteleop study report``: the paper's user studies with people
(``--device sim``: the dry run with the simulated operator). See ``docs/study.md``.

Bad input (a malformed, duplicate or unknown participant ID, a directory of another study or
plan, a missing device, a TOP that refuses the session): one line ``error: ...``, exit 2, and
nothing in ``--out`` touched.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Optional

import typer

__all__ = ["register", "study_app"]

study_app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                        help="The paper's user studies with people, in the console (--device sim: the dry run).")

DEVICES_HELP = ("master device: pointer (the console page's pointer and arrow keys), sim (the dry run: the simulated "
                "operator), forcedimension, openhaptics or package.module:Class")


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def _run(experiment: str, participant: str, out: Path, device: str, local: bool, connect: Optional[str], seed: int,
         rounds: Optional[int], sessions: Optional[int], resume: bool, console: Optional[str], open_browser: bool,
         quiet: bool, rate: Optional[str], key: Optional[Path] = None) -> None:
    from mdteleop.study.data import StudyError, open_study
    from mdteleop.study.plan import build_plan

    if seed < 0:
        _fail(f"--seed {seed}: must be >= 0")
    for flag, v in (("--rounds", rounds), ("--sessions", sessions)):
        if v is not None and v < 1:
            _fail(f"{flag} {v}: must be >= 1")
    if connect is not None and local:
        _fail("--local and --connect exclude each other (--local is the default; give one)")
    live = device != "sim" or connect is not None
    check = None
    if live:
        from mdteleop.study import live as L
        try:
            check = L.check_live(device, connect, console, key, rate)
        except L.LiveError as e:
            _fail(str(e))

    def plan_fn(number: int) -> dict:
        return build_plan(experiment, seed, number, participant, rounds=rounds, sessions=sessions)

    import json

    try:
        sd0 = open_study(out, experiment, participant, seed=seed, resume=resume, device=device, rounds=rounds,
                         sessions=sessions)  # every check, nothing written
        # the plan the study will run (a bad shortening is refused here, before anything is written)
        plan0 = json.loads(sd0.plan_path.read_text()) if resume else plan_fn(sd0.number)
    except (StudyError, ValueError) as e:
        _fail(str(e))
    if live:
        from mdteleop.study import live as L
        try:
            L.preflight(check, plan0)  # a --connect TOP accepts every round's session (or refuses with a reason)
        except L.LiveError as e:
            _fail(str(e))
    sd = open_study(out, experiment, participant, seed=seed, resume=resume, device=device, rounds=rounds,
                    sessions=sessions, plan_fn=plan_fn)
    plan = json.loads(sd.plan_path.read_text())
    from mdteleop.study.protocol import SimParticipant, StudyStopped, run_study

    t0 = time.monotonic()
    say = (lambda *_: None) if quiet else (lambda m: typer.echo(m, err=True))
    try:
        if not live:
            counts = asyncio.run(run_study(sd, plan, SimParticipant(), log=say))
        else:
            counts = L.run_live(sd, plan, check, open_browser=open_browser, log=say)
    except StudyStopped as e:
        typer.echo(f"study {experiment}: {e}", err=True)
        raise typer.Exit(3) from None
    dt = time.monotonic() - t0
    if not quiet:
        n = len(plan["rounds"])
        typer.echo(f"study {experiment}: participant {participant}: {counts['ran']} round(s) run, {counts['aborted']} "
                   f"aborted, {n} in the plan{'' if counts['complete'] else ' (not complete: --resume continues)'}; "
                   f"{dt:.1f} s; data in {sd.beh}")
    if not counts["complete"]:
        raise typer.Exit(3)


def _command(experiment: str):
    def cmd(
        participant: str = typer.Option(..., help="pseudonymous participant ID (letters and digits, e.g. S01; never a name)"),
        out: Path = typer.Option(..., help="study directory (one per experiment and plan; participants accumulate)"),
        device: str = typer.Option("pointer", help=DEVICES_HELP),
        local: bool = typer.Option(False, "--local", help="OP + simulated TOP + delay emulation here (the default)"),
        connect: Optional[str] = typer.Option(None, help="HOST:PORT of a running 'mdteleop top' (real or simulated; "
                                              "start it first); the delay is then the network's plus the emulated one. "
                                              "Before anything is written the TOP is asked whether it accepts every "
                                              "round's configuration"),
        key: Optional[Path] = typer.Option(None, help="with --connect: the key file of that TOP (from 'mdteleop keygen')"),
        seed: int = typer.Option(0, help="study seed: with the participant number it fixes every order and draw"),
        rounds: Optional[int] = typer.Option(None, help="keep the first N rounds of each session (pilots, tests)"),
        sessions: Optional[int] = typer.Option(None, help="keep the first N sessions (pilots, tests)"),
        resume: bool = typer.Option(False, help="continue this participant's study at the first unfinished round"),
        console: Optional[str] = typer.Option(None, help="console address [HOST][:PORT] (default 127.0.0.1, a free port)"),
        open_browser: bool = typer.Option(False, "--open", help="open the console in a browser"),
        rate: Optional[str] = typer.Option(None, help="control rate of the stations (default 1000 Hz)"),
        quiet: bool = typer.Option(False, help="only errors"),
    ) -> None:
        _run(experiment, participant, out, device, local, connect, seed, rounds, sessions, resume, console,
             open_browser, quiet, rate, key)

    cmd.__doc__ = {"a": "Experiment A (paper §4.1.1): naturalness ratings vs. shift limit, 3 delays x 24 rounds.",
                   "b": "Experiment B (paper §4.2.1): the liver task, MMT vs. MDT, 4 delays x 2 methods x 2 passes."}[
        experiment]
    return cmd


study_app.command("a")(_command("a"))
study_app.command("b")(_command("b"))


@study_app.command("report")
def report_cmd(
    dirs: list[Path] = typer.Argument(..., help="study directories (participants are merged)"),
    out: Optional[Path] = typer.Option(None, help="where report.md and the figures go (default: the first DIR)"),
    no_prediction: bool = typer.Option(False, "--no-prediction", help="leave out the simulated prediction"),
    quiet: bool = typer.Option(False),
) -> None:
    """Fig. 6, Table 2 and Table 3 from people's data, beside the simulated prediction and the paper."""
    from mdteleop.study.report import ReportError, write_study_report

    t0 = time.monotonic()
    try:
        path = write_study_report([Path(d) for d in dirs], out, prediction=not no_prediction)
    except ReportError as e:
        _fail(str(e))
    if not quiet:
        typer.echo(f"report written to {path} ({time.monotonic() - t0:.1f} s)")


def register(app: typer.Typer) -> None:
    app.add_typer(study_app, name="study")
