"""Every CLI command ends an unexpected error in one line and a defined exit status (never a traceback):
1 for an internal error, 2 for bad input, 130 for an interrupt, 128 + signal number for a signal
(``top`` and ``relay``: 0, a requested stop). Also the bounds and refusals of issue 7 items 6-8."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import time

import pytest

from mdteleop.cli import main as M
from mdteleop.net.protocol import keygen

CLI = [sys.executable, "-m", "mdteleop.cli.main"]


@pytest.fixture
def run(monkeypatch, capsys):
    """Run ``mdteleop ARGS`` in-process through the real entry point; returns (exit status, stdout, stderr)."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}

    def go(*args: str):
        monkeypatch.setattr(sys, "argv", ["mdteleop", *map(str, args)])
        with pytest.raises(SystemExit) as e:
            M.main()
        out = capsys.readouterr()
        for s, h in saved.items():
            signal.signal(s, h)
        return e.value.code, out.out, out.err

    yield go
    for s, h in saved.items():
        signal.signal(s, h)


@pytest.fixture
def key(tmp_path):
    k = tmp_path / "psk.key"
    keygen(k)
    return k


def _boom(exc):
    def f(*a, **k):
        raise exc
    return f


COMMANDS = {  # command -> (the internal function made to raise, its arguments)
    "simulate": ("mdteleop.sim.runner.run_trial", lambda tmp, key: ["simulate", "--quiet"]),
    "experiment a": ("mdteleop.experiments.run.run_experiment",
                     lambda tmp, key: ["experiment", "a", "--out", tmp / "a", "--repetitions", "1", "--quiet", "--no-progress"]),
    "experiment b": ("mdteleop.experiments.run.run_experiment",
                     lambda tmp, key: ["experiment", "b", "--out", tmp / "b", "--subjects", "1", "--quiet", "--no-progress"]),
    "keygen": ("mdteleop.net.protocol.keygen", lambda tmp, key: ["keygen", tmp / "new.key"]),
    "top": ("mdteleop.rt.top.TopRuntime.run", lambda tmp, key: ["top", "--listen", "127.0.0.1:0", "--key", key]),
    "op": ("mdteleop.rt.op.OpRuntime.run", lambda tmp, key: ["op", "--connect", "127.0.0.1:9", "--key", key]),
    "relay": ("mdteleop.net.relay.relay_main",
              lambda tmp, key: ["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--no-realtime"]),
    "log summarize": ("mdteleop.rt.logsummary.summarize_log", lambda tmp, key: ["log", "summarize", tmp / "x.mcap"]),
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_an_internal_error_anywhere_is_one_line_and_exit_1(run, monkeypatch, tmp_path, key, command):
    target, args = COMMANDS[command]
    monkeypatch.setattr(target, _boom(RuntimeError("boom\nwith a second line")))
    code, out, err = run(*args(tmp_path, key))
    assert code == 1, err
    assert err.splitlines()[-1] == f"error: internal error in '{command}': RuntimeError: boom with a second line"
    assert "Traceback" not in err and err.count("error:") == 1


@pytest.mark.parametrize("command", ["simulate", "op", "log summarize"])
@pytest.mark.parametrize("exc,status,line", [
    (MemoryError(), 1, "error: {cmd}: out of memory (a size given on the command line may be too large)"),
    (KeyboardInterrupt(), 130, "{cmd}: interrupted"),
])
def test_out_of_memory_and_interrupts_are_one_line(run, monkeypatch, tmp_path, key, command, exc, status, line):
    target, args = COMMANDS[command]
    monkeypatch.setattr(target, _boom(exc))
    code, out, err = run(*args(tmp_path, key))
    assert code == status and err.splitlines()[-1] == line.format(cmd=command) and "Traceback" not in err


def test_a_second_signal_is_one_line_and_128_plus_the_signal(run, monkeypatch, tmp_path, key):
    from mdteleop.signals import SignalExit

    monkeypatch.setattr("mdteleop.rt.op.OpRuntime.run", _boom(SignalExit(signal.SIGTERM, "(second signal: stopping at once)")))
    code, out, err = run("op", "--connect", "127.0.0.1:9", "--key", key)
    assert code == 128 + signal.SIGTERM and err.splitlines()[-1] == "op: stopped by signal 15 (second signal: stopping at once)"
    monkeypatch.setattr("mdteleop.rt.top.TopRuntime.run", _boom(SignalExit(signal.SIGTERM, "during start-up")))
    code, out, err = run("top", "--listen", "127.0.0.1:0", "--key", key)
    assert code == 0 and err.splitlines()[-1] == "top: stopped by signal 15 during start-up"  # a requested stop


# ---- bad input: one line naming the value, exit 2, before anything runs

@pytest.mark.parametrize("args,text", [
    (["op", "--connect", "127.0.0.1:9", "--max-delay", "1e9s"], "--max-delay: '1e9s' exceeds the bound 10 s"),
    (["op", "--connect", "127.0.0.1:0"], "--connect '127.0.0.1:0': port 0 cannot be sent to"),
    (["op", "--connect", "127.0.0.1:9", "--rate", "2kHz"], "--rate 2kHz: 2000 Hz is not a rate of the real-time runtime"),
    (["top", "--listen", "127.0.0.1:0", "--rate", "2kHz"], "--rate 2kHz: 2000 Hz is not a rate of the real-time runtime"),
    (["op", "--connect", "127.0.0.1:9", "--log-rate", "5kHz"], "--log-rate: '5kHz' exceeds the bound 1000 Hz"),
    (["op", "--connect", "127.0.0.1:9", "--connect-timeout", "7200s"], "--connect-timeout: '7200s' exceeds the bound 3600 s"),
    (["top", "--listen", "127.0.0.1:0", "--arm-window", "1min"], "--arm-window: '1min' exceeds the bound 10 s"),
    (["top", "--listen", "127.0.0.1:0", "--methods", "mmt,xyz"], "--methods 'mmt,xyz': 'xyz' is not one of mmt, mdt"),
    (["top", "--listen", "127.0.0.1:0", "--methods", "mmt", "--method", "mdt"], "--method mdt is not among --methods mmt"),
    (["top", "--listen", "127.0.0.1:0", "--max-force", "5000N"], "--max-force: '5000N' exceeds the bound 1000 N"),
    (["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:0"], "--to '127.0.0.1:0': port 0 cannot be sent to"),
    (["simulate", "--stiffness", "1e30N/m"], "--stiffness 1e30N/m: world.stiffness_n_per_m 1e+30 N/m exceeds 6.7e+05 N/m"),
    (["simulate", "--rate", "200Hz"], "rate_hz 200 Hz is too low for the slave"),
    (["experiment", "a", "--out", "{tmp}/a", "--velocities", "1000m/s"], "--velocities: 1000 m/s exceeds 0.5 m/s"),
    (["experiment", "a", "--out", "{tmp}/a", "--stiffness", "1e7N/m", "--repetitions", "1"],
     "world.stiffness_n_per_m 1e+07 N/m exceeds"),
    (["experiment", "b", "--out", "{tmp}/b", "--subjects", "1000000"], "--subjects: 1000000 exceeds the bound 100000"),
])
def test_bad_values_are_refused_in_one_line_with_exit_2(run, tmp_path, key, args, text):
    args = [a.format(tmp=tmp_path) for a in args]
    if args[0] in ("op", "top"):
        args += ["--key", str(key)]
    code, out, err = run(*args)
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("error: ") and text in err, err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # refused before anything ran


def test_toml_seed_true_is_refused(run, tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text("seed = true\n")
    code, out, err = run("simulate", "--config", cfg, "--quiet")
    assert code == 2 and err == "error: seed: Input should be a valid integer (got True)\n"


@pytest.mark.parametrize("command", ["op", "top"])
def test_a_log_in_a_missing_directory_is_refused_not_created(run, tmp_path, key, command):
    log = tmp_path / "nonexistent" / "dir" / "x.mcap"
    addr = ["--connect", "127.0.0.1:9"] if command == "op" else ["--listen", "127.0.0.1:0"]
    code, out, err = run(command, *addr, "--key", key, "--log", log)
    assert code == 2 and f"directory {str(log.parent)!r} does not exist" in err and err.count("\n") == 1
    assert not (tmp_path / "nonexistent").exists()


def test_a_json_in_a_missing_directory_is_refused_not_created(run, tmp_path):
    out = tmp_path / "nonexistent" / "x.json"
    code, _, err = run("simulate", "--quiet", "--json", out)
    assert code == 2 and "does not exist (create it first)" in err and not out.parent.exists()


def test_a_damaged_log_is_one_line_naming_the_file(run, tmp_path):
    from mdteleop.net.mcaplog import McapLogger

    path = tmp_path / "good.mcap"
    log = McapLogger(path, station="op")
    for i in range(3000):
        log.write_event("hold", f"event {i} " + "x" * 40)
    log.close()
    data = bytearray(path.read_bytes())
    rng = random.Random(3)
    bad = []
    for n in range(6):  # 50 flipped bytes each, anywhere after the magic
        d = bytearray(data)
        for _ in range(50):
            d[rng.randrange(8, len(d))] ^= 0xFF
        p = tmp_path / f"bad{n}.mcap"
        p.write_bytes(bytes(d))
        bad.append(p)
    for p in bad:
        code, out, err = run("log", "summarize", p)
        assert code in (0, 2), err  # a flip inside a payload that still parses is not an error
        assert "Traceback" not in err and "internal error" not in err
        if code == 2:
            assert err.count("\n") == 1 and str(p) in err and "damaged" in err


def test_experiment_workers_are_capped_at_the_cpu_count(run, monkeypatch, tmp_path):
    from mdteleop.cli import experiment_cmds as E

    seen = {}

    def fake_executor(workers=None, dask_address=None):
        seen["workers"] = workers
        raise ValueError("stop here")

    monkeypatch.setattr("mdteleop.experiments.sweep.executor_for", fake_executor)
    code, out, err = run("experiment", "b", "--out", tmp_path / "b", "--subjects", "1", "--workers", "100000", "--quiet")
    assert seen["workers"] == E.cpu_count() <= 100000
    assert f"warning: --workers 100000 capped at {E.cpu_count()}, the number of CPUs available" in err


def test_an_interrupt_while_writing_the_report_says_so(run, monkeypatch, tmp_path):
    monkeypatch.setattr("mdteleop.experiments.run.write_experiment_report", _boom(KeyboardInterrupt()))
    code, out, err = run("experiment", "a", "--out", tmp_path / "a", "--repetitions", "1", "--delays", "50ms",
                         "--velocities", "20cm/s", "--limits", "0cm", "--quiet", "--no-progress")
    assert code == 130
    assert "interrupted while writing the report" in err and "rerun the same command to write it" in err
    assert (tmp_path / "a" / "trials.parquet").exists() and not (tmp_path / "a" / "report.md").exists()


# ---- signals on real processes


def _wait_line(p: subprocess.Popen, path, pattern: str, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pattern in path.read_text():
            return
        if p.poll() is not None:
            raise AssertionError(path.read_text())
        time.sleep(0.02)
    raise AssertionError(f"no {pattern!r}: {path.read_text()}")


@pytest.mark.parametrize("command,status", [("top", 0), ("op", 128 + signal.SIGTERM)])
def test_sigterm_during_start_up_is_a_defined_stop_with_a_line(tmp_path, key, command, status):
    err = tmp_path / "err"
    addr = ["--listen", "127.0.0.1:0"] if command == "top" else ["--connect", "127.0.0.1:9"]
    with open(err, "w") as f:
        p = subprocess.Popen(CLI + [command, *addr, "--key", str(key), "--no-realtime"], stderr=f, stdout=subprocess.DEVNULL)
    try:
        _wait_line(p, err, "listening on" if command == "top" else "connecting to")
        p.send_signal(signal.SIGTERM)  # while it compiles or loads the control code, or just after
        assert p.wait(60) == status, err.read_text()
    finally:
        p.kill() if p.poll() is None else None
    text = err.read_text()
    assert "Traceback" not in text
    assert ("stopped by signal 15" in text) or ("interrupted by signal 15" in text) or command == "top"


def test_two_sigterms_while_connecting_exit_143_without_a_traceback(tmp_path, key):
    err = tmp_path / "err"
    with open(err, "w") as f:
        p = subprocess.Popen(CLI + ["op", "--connect", "127.0.0.1:9", "--key", str(key), "--no-realtime"], stderr=f,
                             stdout=subprocess.DEVNULL)
    try:
        _wait_line(p, err, "connecting to")
        time.sleep(1.5)  # in the loop, waiting for a TOP that is not there
        p.send_signal(signal.SIGTERM)
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 128 + signal.SIGTERM
    finally:
        p.kill() if p.poll() is None else None
    text = err.read_text()
    assert "Traceback" not in text and "AttributeError" not in text
    assert "signal 15" in text.splitlines()[-1]
