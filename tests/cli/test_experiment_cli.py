"""``mdteleop experiment a|b`` end to end with the real simulator (small runs)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

import mdteleop.sim.runner as sim_runner
from mdteleop.cli import experiment_cmds
from mdteleop.cli.main import app
from mdteleop.experiments.sweep import PARTS_DIR, read_trials

runner = CliRunner()
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
A_SMALL = ["experiment", "a", "--repetitions", "1", "--delays", "200ms",
           "--velocities", "10cm/s,35cm/s", "--limits", "0cm,3cm"]  # 4 trials
B_SMALL = ["experiment", "b", "--subjects", "1", "--passes", "1",
           "--delays", "50ms,400ms"]  # 4 rounds


def invoke(args: list[str]):
    return runner.invoke(app, args)


def check_figures(out: Path, stems: list[str]) -> None:
    for stem in stems:
        png, svg = out / "figures" / f"{stem}.png", out / "figures" / f"{stem}.svg"
        assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000, png
        assert "<svg" in svg.read_text(), svg


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    out = tmp_path_factory.mktemp("a") / "serial"
    result = invoke([*A_SMALL, "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, result


def test_experiment_help_lists_both_commands():
    result = subprocess.run([sys.executable, "-m", "mdteleop.cli.main", "experiment", "--help"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "Experiment A" in result.stdout and "Experiment B" in result.stdout
    help_b = invoke(["experiment", "b", "--help"])
    assert help_b.exit_code == 0 and "--subjects" in help_b.output and "--dask" in help_b.output


def test_experiment_a_writes_trials_figures_and_report(run_a):
    out, result = run_a
    df = read_trials(out / "trials.parquet")
    assert len(df) == 4
    config = ["experiment", "method", "delay_s", "velocity_m_per_s", "limit_m", "subject",
              "seed", "jitter_s", "loss", "scene", "stiffness_n_per_m", "k_init_n_per_m"]
    metrics = ["asynchrony_s", "shift_at_contact_m", "model_jump_n", "peak_master_force_n",
               "packets_commands_sent", "stiffness_estimate_area0_n_per_m",
               "identified_area0_n_per_m", "operator_velocity_m_per_s", "duration_s"]
    assert set(config + metrics) <= set(df.columns)
    assert set(df["method"]) == {"mmt", "mdt"} and (df["delay_s"] == 0.2).all()
    assert (df["scene"] == "virtual").all()  # the paper's virtual scene: stiffness at contact
    assert (df.loc[df["method"] == "mdt", "estimation_time_area0_s"] == 0.0).all()
    mmt = df[df["method"] == "mmt"]
    assert mmt["asynchrony_s"].between(0.15, 0.3).all()  # haptic leads by about Td
    assert (mmt["shift_at_contact_m"] == 0.0).all()
    check_figures(out, ["experiment_a", "compromise"])
    report = (out / "report.md").read_text(encoding="utf-8")
    for section in ("## Settings", "## Experiment A", "### MMT vs MDT per delay",
                    "### Compromise: predicted best shift limit vs. the paper",
                    "## What the simulation shows", "## Operator-model parameters",
                    "## Assumptions"):
        assert section in report, section
    assert str(out) not in report
    assert "Experiment A: MMT vs MDT" in result.stdout and "4 trials (4 run now)" in result.stdout
    assert "## Extension" not in report and "MDT-DT" not in report


def test_process_pool_gives_identical_trials(run_a):
    serial, _ = run_a
    pooled = serial.parent / "pool"
    result = invoke([*A_SMALL, "--out", str(pooled), "--workers", "2", "--batch-size", "3",
                     "--flush-every", "0", "--quiet"])
    assert result.exit_code == 0, result.output
    assert result.stdout == ""
    pd.testing.assert_frame_equal(read_trials(serial / "trials.parquet"),
                                  read_trials(pooled / "trials.parquet"), check_exact=True)
    # byte for byte, and so is the report
    assert (serial / "trials.parquet").read_bytes() == (pooled / "trials.parquet").read_bytes()
    assert (serial / "report.md").read_text() == (pooled / "report.md").read_text()


def test_dask_cluster_gives_identical_trials(run_a):
    distributed = pytest.importorskip("dask.distributed")
    serial, _ = run_a
    out = serial.parent / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        result = invoke([*A_SMALL, "--out", str(out), "--dask", cluster.scheduler_address,
                         "--quiet"])
    assert result.exit_code == 0, result.output
    pd.testing.assert_frame_equal(read_trials(serial / "trials.parquet"),
                                  read_trials(out / "trials.parquet"), check_exact=True)
    assert (serial / "trials.parquet").read_bytes() == (out / "trials.parquet").read_bytes()


def test_rerun_skips_finished_trials_and_extends(run_a, monkeypatch):
    out, _ = run_a
    before = read_trials(out / "trials.parquet")
    calls = []
    real = sim_runner.run_trial

    def counting(scenario, record=True):
        calls.append(scenario.seed)
        return real(scenario, record)

    monkeypatch.setattr(sim_runner, "run_trial", counting)
    again = invoke([*A_SMALL, "--out", str(out)])
    assert again.exit_code == 0, again.output
    assert calls == [] and "4 trials (0 run now)" in again.stdout
    pd.testing.assert_frame_equal(before, read_trials(out / "trials.parquet"), check_exact=True)
    more = invoke([*A_SMALL[:3], "2", *A_SMALL[4:], "--out", str(out), "--quiet"])
    assert more.exit_code == 0, more.output
    assert len(calls) == 4  # only the second subject's trials
    extended = read_trials(out / "trials.parquet")
    assert len(extended) == 8 and set(before["trial_id"]) <= set(extended["trial_id"])


def test_experiment_b_options_reach_the_trials(tmp_path):
    out = tmp_path / "b"
    result = invoke([*B_SMALL, "--no-dt", "--jitter", "2ms", "--loss", "1%", "--seed", "7",
                     "--k-init", "5N/cm", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert result.stderr.startswith("warning: --no-dt is deprecated")
    df = read_trials(out / "trials.parquet")
    assert len(df) == 4 and sorted(df["delay_s"].unique()) == [0.05, 0.4]
    assert set(df["method"]) == {"mmt", "mdt"} and (df["jitter_s"] == 0.002).all()
    assert (df["loss"] == 0.01).all() and (df["k_init_policy"] == "fixed").all()
    assert (df[[f"k_init_area{i}_n_per_m" for i in range(3)]] == 500.0).all().all()
    assert df.loc[df["method"] == "mdt", "limit_m"].tolist() == [0.02, 0.05] or \
        sorted(df.loc[df["method"] == "mdt", "limit_m"]) == [0.02, 0.05]
    assert df["packets_commands_lost"].sum() > 0  # 1 % loss over thousands of commands
    for column in ("task_time_s", "max_contact_force_n", "stiffness_errors", "force_error",
                   "identified_area2_n_per_m", "operator_velocity_m_per_s"):
        assert column in df.columns
    check_figures(out, ["experiment_b"])
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "Task performance: simulation (paper's Table 3 in parentheses)" in report
    assert "| MDT (mdt) | plane shifted by the master's motion over T̂d (Eq. 4)" in report
    assert "simulated PROXY" in report
    assert "Table-3 counterpart" in result.stdout


def test_experiment_b_default_priors_are_drawn(tmp_path):
    out = tmp_path / "b"
    result = invoke([*B_SMALL, "--subjects", "2", "--quiet", "--out", str(out)])
    assert result.exit_code == 0, result.output
    df = read_trials(out / "trials.parquet")
    assert len(df) == 8 and (df["k_init_policy"] == "random").all()
    priors = df[[f"k_init_area{i}_n_per_m" for i in range(3)]].to_numpy().ravel()
    assert set(priors) <= {100.0, 500.0, 2500.0} and len(set(priors)) > 1


@pytest.mark.parametrize(("args", "bad"), [
    (["a", "--delays", "50xs"], "50xs"),
    (["a", "--velocities", "fast"], "fast"),
    (["a", "--limits", "0cm,,3cm"], "0cm,,3cm"),
    (["a", "--delays", "50ms,50ms"], "duplicates"),
    (["a", "--repetitions", "0"], "--repetitions"),
    (["a", "--workers", "0"], "--workers"),
    (["a", "--workers", "2", "--dask", "tcp://127.0.0.1:1"], "--dask"),
    (["a", "--loss", "150%"], "150%"),
    (["a", "--jitter", "-3ms"], "-3ms"),
    (["a", "--k-init", "0N/cm"], "0N/cm"),
    (["a", "--flush-every", "soon"], "soon"),
    (["b", "--delays", "50ms,300ms"], "300 ms"),
    (["b", "--limits", "2cm"], "2cm"),
    (["b", "--k-init", "soft"], "soft"),
    (["b", "--stiffness-draw", "sorted"], "sorted"),
    (["b", "--stiffness", "1N/cm,5N/cm", "--stiffness-draw", "permutation"], "permutation"),
    (["b", "--subjects", "-1"], "--subjects"),
    (["b", "--max-duration", "0s"], "0s"),
    (["a", "--methods", "mmt,foo"], "'foo'"),
    (["a", "--methods", "mdt"], "the shift limit 0 is MMT"),
    (["a", "--scene", "real"], "real"),
    (["b", "--methods", "mdt,mdt"], "repeated"),
    (["b", "--no-dt", "--extended"], "--no-dt contradicts mdt-dt"),
    (["a", "--no-dt", "--methods", "mmt,mdt-dt"], "--no-dt contradicts mdt-dt"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, bad):
    result = invoke(["experiment", *args, "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert bad in lines[0]
    assert not (tmp_path / "out" / "trials.parquet").exists()


def test_out_must_be_a_directory(tmp_path):
    path = tmp_path / "file"
    path.write_text("x")
    result = invoke([*A_SMALL, "--out", str(path)])
    assert result.exit_code == 2 and result.stderr.startswith("error: --out:")


def test_interrupt_keeps_finished_trials_and_rerun_resumes(tmp_path, monkeypatch):
    out = tmp_path / "b"
    real = sim_runner.run_trial
    calls = []

    def interrupted(scenario, record=True):
        calls.append(scenario.seed)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(scenario, record)

    monkeypatch.setattr(sim_runner, "run_trial", interrupted)
    # collected writes (100 s): the two finished rounds are written on the way out
    result = invoke([*B_SMALL, "--flush-every", "100s", "--out", str(out)])
    assert result.exit_code == 130
    assert "interrupted" in result.stderr and "rerun" in result.stderr
    kept = pd.concat([read_trials(p) for p in (out / PARTS_DIR).glob("part-*.parquet")])
    assert len(kept) == 2 and not (out / "trials.parquet").exists()
    monkeypatch.setattr(sim_runner, "run_trial", real)
    resumed = invoke([*B_SMALL, "--out", str(out)])
    assert resumed.exit_code == 0, resumed.output
    assert "4 trials (2 run now)" in resumed.stdout


def test_sigterm_becomes_an_interrupt_and_the_handler_is_restored():
    before = signal.getsignal(signal.SIGTERM)
    started = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        with experiment_cmds._terminate_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises before this ends
    assert time.monotonic() - started < 4
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.slow
def test_sigterm_on_a_real_run_keeps_finished_trials(tmp_path):
    out = tmp_path / "b"
    # 100 subjects x 16 rounds: ~15 s of work, so the signal comes mid-run
    cmd = [sys.executable, "-m", "mdteleop.cli.main", *B_SMALL[:3], "100", "--flush-every",
           "1000s", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / PARTS_DIR).is_dir():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(4.0)  # the simulator loads and some rounds finish; none written yet
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    kept = sum(len(read_trials(p)) for p in (out / PARTS_DIR).glob("part-*.parquet"))
    assert 0 < kept < 1600
    resumed = invoke([*B_SMALL[:3], "100", "--workers", "2", "--out", str(out)])
    assert resumed.exit_code == 0, resumed.output
    assert f"1600 trials ({1600 - kept} run now)" in resumed.stdout


# --------------------------------------------------------------------------- --out safety


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def run_b(tmp_path_factory):
    """A finished small Experiment-B run (copy it before changing it)."""
    out = tmp_path_factory.mktemp("b") / "b"
    result = invoke([*B_SMALL, "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


def copy_of(run: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(run, out)
    return out


def refused(result, *words: str) -> str:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --out: "), result.stderr
    assert "choose another --out or pass --force to replace it" in lines[0]
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def counting_trials(monkeypatch) -> list:
    calls = []
    real = sim_runner.run_trial

    def counting(scenario, record=True):
        calls.append(scenario.seed)
        return real(scenario, record)

    monkeypatch.setattr(sim_runner, "run_trial", counting)
    return calls


def test_run_json_records_experiment_plan_and_counts(run_b):
    manifest = json.loads((run_b / "run.json").read_text(encoding="utf-8"))
    assert manifest["experiment"] == "B" and manifest["counts"] == {"subjects": 1, "passes": 1}
    assert manifest["plan"]["delays_s"] == [0.05, 0.4] and manifest["plan"]["seed"] == 0
    assert manifest["n_trials"] == 4 and len(manifest["plan_hash"]) == 20
    assert manifest["mdteleop_version"] and str(run_b) not in (run_b / "run.json").read_text()


def test_another_experiment_in_out_is_refused_and_nothing_changes(run_b, tmp_path, monkeypatch):
    out = copy_of(run_b, tmp_path)
    before = snapshot(out)
    calls = counting_trials(monkeypatch)
    line = refused(invoke([*A_SMALL, "--out", str(out)]), "holds a different run",
                   "experiment b, 1 subject, 1 pass, 4 trials, seed 0", "differs in: experiment")
    assert repr(str(out)) in line
    assert calls == [] and snapshot(out) == before


@pytest.mark.parametrize(("extra", "differs"), [
    (["--seed", "1"], {"seed"}),
    (["--delays", "50ms,200ms"], {"delays", "limits"}),  # B's default limits follow
    (["--seed", "2", "--extended", "--jitter", "1ms"], {"methods", "jitter", "seed"}),
    (["--no-dt"], None),  # deprecated, the default now: the same plan
])
def test_same_experiment_other_plan_is_refused(run_b, tmp_path, monkeypatch, extra, differs):
    out = copy_of(run_b, tmp_path)
    before = snapshot(out)
    calls = counting_trials(monkeypatch)
    args = B_SMALL[:-2] if "--delays" in extra else B_SMALL
    if differs is None:
        result = invoke([*args, *extra, "--out", str(out)])
        assert result.exit_code == 0 and "4 trials (0 run now)" in result.stdout, result.output
        return
    line = refused(invoke([*args, *extra, "--out", str(out)]), "experiment b")
    assert calls == [] and snapshot(out) == before
    assert set(line.split("differs in: ")[1].split(")")[0].split(", ")) == differs


def test_same_plan_resumes_without_running_trials(run_b, tmp_path, monkeypatch):
    out = copy_of(run_b, tmp_path)
    trials = (out / "trials.parquet").read_bytes()
    manifest = (out / "run.json").read_bytes()
    calls = counting_trials(monkeypatch)
    result = invoke([*B_SMALL, "--workers", "1", "--batch-size", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert calls == [] and "4 trials (0 run now)" in result.stdout
    assert (out / "trials.parquet").read_bytes() == trials
    assert (out / "run.json").read_bytes() == manifest
    # fewer subjects than the directory holds would replace its table by a subset
    more = invoke([*B_SMALL[:3], "2", *B_SMALL[4:], "--out", str(out), "--quiet"])
    assert more.exit_code == 0 and len(calls) == 4  # only the new subject's rounds
    before = snapshot(out)
    refused(invoke([*B_SMALL, "--out", str(out)]), "2 subjects", "subjects (1 asked, 2 held)")
    assert snapshot(out) == before


def test_force_replaces_only_our_files(run_b, tmp_path):
    out = copy_of(run_b, tmp_path)
    (out / "notes.txt").write_text("mine")
    (out / "figures" / "sketch.png").write_bytes(b"not ours")
    old_trials = set(read_trials(out / "trials.parquet")["trial_id"])
    result = invoke([*A_SMALL, "--out", str(out), "--force", "--quiet"])
    assert result.exit_code == 0, result.output
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "figures" / "sketch.png").read_bytes() == b"not ours"
    assert not (out / "figures" / "experiment_b.png").exists()
    assert not (out / "figures" / "experiment_b.svg").exists()
    check_figures(out, ["experiment_a", "compromise"])
    df = read_trials(out / "trials.parquet")
    assert len(df) == 4 and set(df["experiment"]) == {"A"}
    parts = pd.concat([read_trials(p) for p in (out / PARTS_DIR).glob("part-*.parquet")])
    assert set(parts["trial_id"]) == set(df["trial_id"]) and not old_trials & set(parts["trial_id"])
    assert json.loads((out / "run.json").read_text())["experiment"] == "A"
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "## Experiment A" in report and "## Experiment B" not in report


def test_older_layout_without_manifest_is_refused(run_b, tmp_path):
    out = copy_of(run_b, tmp_path)
    (out / "run.json").unlink()
    before = snapshot(out)
    refused(invoke([*B_SMALL, "--out", str(out)]), "older layout", "run.json")
    assert snapshot(out) == before


def test_unrelated_files_alone_do_not_block_a_run(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    result = invoke([*B_SMALL, "--quiet", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert (out / "notes.txt").read_text() == "mine" and (out / "run.json").is_file()


def test_out_and_force_help_explain_the_rules():
    result = invoke(["experiment", "a", "--help"])
    assert result.exit_code == 0
    text = " ".join(result.output.split())
    assert "--force" in text and "resumes" in text and "refused" in text


def test_extended_runs_mdt_dt_beside_the_papers_methods(tmp_path):
    out_a, out_b = tmp_path / "a", tmp_path / "b"
    result = invoke([*A_SMALL, "--extended", "--out", str(out_a)])
    assert result.exit_code == 0, result.output
    df = read_trials(out_a / "trials.parquet")
    assert sorted(df["method"]) == ["mdt", "mdt", "mdt-dt", "mdt-dt", "mmt", "mmt"]
    assert "MMT vs MDT vs MDT-DT" in result.stdout and "predicted MDT-DT [cm]" in result.stdout
    check_figures(out_a, ["experiment_a", "compromise", "experiment_a_mdt_dt", "compromise_mdt_dt"])
    report = (out_a / "report.md").read_text(encoding="utf-8")
    paper_part, ext_part = report.split("## Extension: MDT-DT beside the paper's MDT")
    assert "MDT-DT" not in paper_part.split("## Settings")[1].split("## Experiment A")[1]
    for heading in ("### Experiment A: what MDT-DT changes", "### Experiment A: compromise limits, MDT and MDT-DT",
                    "### The paper's claims with MDT-DT in place of MDT"):
        assert heading in ext_part
    assert "| MDT-DT (mdt-dt) | extension, not the paper's: shift over T̂d + Δt + 5 ms margin (here 5 ms" in report
    result = invoke([*B_SMALL, "--methods", "mdt-dt,mmt,mdt", "--out", str(out_b), "--quiet"])
    assert result.exit_code == 0, result.output
    df = read_trials(out_b / "trials.parquet")
    assert len(df) == 6 and sorted(set(df["method"])) == ["mdt", "mdt-dt", "mmt"]
    assert json.loads((out_b / "run.json").read_text())["plan"]["methods"] == ["mmt", "mdt", "mdt-dt"]
    check_figures(out_b, ["experiment_b", "experiment_b_mdt_dt"])
    report = (out_b / "report.md").read_text(encoding="utf-8")
    for heading in ("### Experiment B: Table 3 with MDT-DT", "### Experiment B statistics: MMT vs MDT-DT",
                    "### Experiment B statistics: MDT vs MDT-DT", "### Experiment B: preference PROXY, MMT vs MDT-DT"):
        assert heading in report
    # --extended is the same plan as naming all three
    again = invoke([*B_SMALL, "--extended", "--out", str(out_b)])
    assert again.exit_code == 0 and "6 trials (0 run now)" in again.stdout, again.output


def test_a_run_of_the_earlier_version_is_refused_with_the_flags_that_rerun_it(run_b, tmp_path):
    out = copy_of(run_b, tmp_path)
    manifest = json.loads((out / "run.json").read_text())
    manifest["format"] = 1
    manifest["plan"].pop("methods")
    manifest["plan"]["include_dt"] = True
    (out / "run.json").write_text(json.dumps(manifest))
    before = snapshot(out)
    line = refused(invoke([*B_SMALL, "--out", str(out)]), "holds a run of an earlier mdteleop",
                   "rerun it with --methods mmt,mdt-dt")
    assert "experiment b, 1 subject, 1 pass, 4 trials, seed 0" in line and snapshot(out) == before
