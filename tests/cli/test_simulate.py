import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mdteleop.cli.main import app

runner = CliRunner()


def test_simulate_writes_json_with_spec_keys(tmp_path):
    out = tmp_path / "m.json"
    r = runner.invoke(app, ["simulate", "--method", "mmt", "--delay", "200ms", "--velocity", "20cm/s",
                            "--k-init", "5N/cm", "--stiffness", "25N/cm", "--fps", "1000", "--seed", "3",
                            "--json", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert set(data) == {"config", "metrics"}
    assert data["config"]["network"]["delay_s"] == 0.2 and data["config"]["op"]["method"] == "mmt"
    m = data["metrics"]
    for key in ("haptic_contact_time_s", "visual_contact_time_s", "asynchrony_s", "shift_at_contact_m",
                "model_jump_n", "max_force_rate_n_per_s", "peak_master_force_n", "peak_contact_force_n",
                "stiffness_estimate_n_per_m", "estimation_time_s", "rendering_energy_j", "packets"):
        assert key in m
    assert abs(m["asynchrony_s"] - 0.2) < 0.01
    assert set(m["packets"]) == {"commands", "telemetry", "model", "video"}


def test_same_seed_byte_identical_json(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    for p in (a, b):
        r = runner.invoke(app, ["simulate", "--jitter", "3ms", "--loss", "2%", "--seed", "5", "--json", str(p),
                                "--quiet"])
        assert r.exit_code == 0, r.output
    assert a.read_bytes() == b.read_bytes()


def test_compare_and_plot(tmp_path):
    png = tmp_path / "c.png"
    js = tmp_path / "c.json"
    r = runner.invoke(app, ["simulate", "--compare", "--plot", str(png), "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    data = json.loads(js.read_text())
    assert set(data) == {"mmt", "mdt", "mdt-dt"}
    assert {m: data[m]["config"]["op"]["method"] for m in data} == {m: m for m in data}
    assert data["mmt"]["metrics"]["asynchrony_s"] > 0.15 > data["mdt"]["metrics"]["asynchrony_s"]
    # the paper's MDT shifts over T̂d, the extension 55 ms further, so its measured stiffness is
    # there at contact: the model jump the paper's MDT keeps (Δt neglected) is gone
    assert data["mdt-dt"]["metrics"]["shift_at_contact_m"] > data["mdt"]["metrics"]["shift_at_contact_m"]
    assert data["mdt-dt"]["metrics"]["model_jump_n"] < 0.2 * data["mdt"]["metrics"]["model_jump_n"]
    assert "mmt" in r.output and "mdt-dt" in r.output and "asynchrony_s" in r.output


def test_toml_config_and_flag_override(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[network]\ndelay_s = "400 ms"\n[op]\nmethod = "mmt"\n[world]\nfps = 1000\n')
    js = tmp_path / "s.json"
    r = runner.invoke(app, ["simulate", "--config", str(cfg), "--velocity", "10cm/s", "--json", str(js), "--quiet"])
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["config"]["network"]["delay_s"] == 0.4 and d["config"]["operator"]["velocity_m_per_s"] == 0.1
    assert abs(d["metrics"]["asynchrony_s"] - 0.4) < 0.01


@pytest.mark.parametrize("args,needle", [
    (["--delay", "-5ms"], "delay"),
    (["--limit", "-1cm"], "limit"),
    (["--method", "foo"], "foo"),
    (["--method", "mdt_dt"], "mdt_dt"),
    (["--scene", "real"], "real"),
    (["--velocity", "nan"], "nan"),
    (["--stiffness", "0N/cm"], "stiffness"),
    (["--k-init", "0"], "k_init"),
    (["--delay", "200 parsecs"], "parsecs"),
    (["--delay", "200"], "a bare number is in s; give a unit, e.g. '200 ms'"),
    (["--velocity", "fast"], "e.g. '20 cm/s'"),
    (["--config", "/no/such/file.toml"], "no such file"),
    (["--delay", "200ms", "--delay-forward", "300ms"], "delay_forward_s 0.3 s exceeds"),
    (["--delay", "200ms", "--delay-forward", "150ms", "--delay-backward", "100ms"], "differ from the round trip"),
])
def test_bad_input_exits_2_with_one_line(args, needle, tmp_path):
    js = tmp_path / "keep.json"
    js.write_text("precious")
    p = subprocess.run([sys.executable, "-m", "mdteleop.cli.main", "simulate", *args, "--json", str(js)],
                       capture_output=True, text=True)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0]
    assert js.read_text() == "precious"  # nothing already written is touched


@pytest.mark.parametrize("flags,fwd,bwd", [
    ({}, 0.1, 0.1),
    ({"delay": "200ms", "delay_forward": "150ms"}, 0.15, 0.05),  # the other direction: the rest of Td
    ({"delay_backward": "30ms"}, 0.17, 0.03),
    ({"delay_forward": "150ms", "delay_backward": "100ms"}, 0.15, 0.1),  # both: they are Td
])
def test_delay_split_keeps_the_round_trip(flags, fwd, bwd):
    from mdteleop.cli.main import scenario_from_flags

    sc = scenario_from_flags(None, **flags)
    assert sc.network.forward_s == pytest.approx(fwd) and sc.network.backward_s == pytest.approx(bwd)
    assert sc.network.delay_s == pytest.approx(fwd + bwd) == pytest.approx(sc.network.round_trip_s)


def test_margin_flag_moves_the_compensation(tmp_path):
    js = tmp_path / "m.json"
    r = runner.invoke(app, ["simulate", "--method", "mdt-dt", "--limit", "12cm", "--fps", "1000", "--margin", "20ms",
                            "--json", str(js), "--quiet"])
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["config"]["op"]["margin_s"] == 0.02
    assert abs(d["metrics"]["asynchrony_s"] + 0.07) < 0.01  # -(Δt + margin)


def _metrics(args, tmp_path, name):
    js = tmp_path / f"{name}.json"
    p = subprocess.run([sys.executable, "-m", "mdteleop.cli.main", "simulate", *args, "--limit", "12cm", "--fps",
                        "1000", "--json", str(js), "--quiet"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return json.loads(js.read_text()), p.stderr


def test_methods_and_the_deprecated_no_dt(tmp_path):
    mdt, err = _metrics([], tmp_path, "default")
    assert mdt["config"]["op"]["method"] == "mdt" and err == ""
    assert abs(mdt["metrics"]["asynchrony_s"]) < 0.006  # the paper's MDT: over T̂d only
    ext, _ = _metrics(["--method", "mdt-dt"], tmp_path, "ext")
    assert abs(ext["metrics"]["asynchrony_s"] + 0.055) < 0.006  # -(Δt + margin)
    old, err = _metrics(["--no-dt"], tmp_path, "nodt")
    assert old["metrics"] == mdt["metrics"]  # a synonym of the default now
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: --no-dt is deprecated") and "mdt-dt" in lines[0]
    cfg = tmp_path / "old.toml"
    cfg.write_text('[op]\nmethod = "mdt-dt"\n')
    via_config, _ = _metrics(["--config", str(cfg), "--no-dt"], tmp_path, "cfg")  # still means T̂d only
    assert via_config["metrics"] == mdt["metrics"]
    p = subprocess.run([sys.executable, "-m", "mdteleop.cli.main", "simulate", "--no-dt", "--method", "mdt-dt"],
                       capture_output=True, text=True)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --no-dt and --method mdt-dt contradict")


@pytest.mark.parametrize(("include_dt", "method", "expected"), [
    ("true", "mdt", "mdt-dt"), ("false", "mdt", "mdt"), ("false", "mdt-dt", "mdt"), ("true", "mmt", "mmt")])
def test_a_config_of_the_earlier_version_keeps_its_meaning(tmp_path, include_dt, method, expected):
    cfg = tmp_path / "old.toml"
    cfg.write_text(f'[op]\nmethod = "{method}"\ninclude_dt = {include_dt}\n')
    data, err = _metrics(["--config", str(cfg)], tmp_path, "old")
    assert data["config"]["op"]["method"] == expected and "include_dt" not in data["config"]["op"]
    assert err.startswith("warning: op.include_dt is deprecated") and f"read as method '{expected}'" in err


def test_virtual_scene_reports_the_stiffness_at_contact(tmp_path):
    data, _ = _metrics(["--scene", "virtual", "--velocity", "35cm/s", "--delay", "50ms"], tmp_path, "virtual")
    assert data["config"]["world"]["scene"] == "virtual"
    m = data["metrics"]
    assert m["estimation_time_s"] == {"0": 0.0} and m["model_jump_n"] == 0.0
    assert abs(m["asynchrony_s"]) < 0.006


# --- output paths: checked before the trial, one line, exit 2, nothing touched -------------------------

def _no_trial(*a, **k):
    raise AssertionError("a trial ran although the command line was bad")


def _snapshot(root):
    return {p: (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def _bad_paths(tmp):
    (tmp / "out").mkdir()
    (tmp / "out" / "existing.json").write_text("precious json")
    (tmp / "out" / "existing.png").write_bytes(b"\x89PNG precious")
    (tmp / "out" / "trial.json").write_text("a file, not a directory")
    (tmp / "cfgdir").mkdir()


BAD_PATHS = [
    (["--json", "out/existing.json"], "--json", "out/existing.json"),
    (["--plot", "out/existing.png"], "--plot", "out/existing.png"),
    (["--json", "out"], "--json", "out"),
    (["--plot", "out"], "--plot", "out"),
    (["--json", "out/trial.json/x.json"], "--json", "out/trial.json/x.json"),
    (["--plot", "out/x.txt"], "--plot", "out/x.txt"),
    (["--plot", "out/x"], "--plot", "out/x"),
    (["--json", "/proc/x.json"], "--json", "/proc/x.json"),
    (["--config", "cfgdir"], "--config", "cfgdir"),
    (["--config", "no/such.toml"], "--config", "no/such.toml"),
    (["--json", "out/same.png", "--plot", "out/same.png"], "--plot", "out/same.png"),
    (["--compare", "--json", "out/existing.json", "--plot", "out/new.png"], "--json", "out/existing.json"),
]


@pytest.mark.parametrize("args,flag,path", BAD_PATHS, ids=[" ".join(a) for a, _, _ in BAD_PATHS])
def test_bad_output_path_refused_before_the_trial(args, flag, path, tmp_path, monkeypatch):
    if path.startswith("/proc") and not Path("/proc").is_dir():
        pytest.skip("no /proc")
    monkeypatch.setattr("mdteleop.sim.runner.run_trial", _no_trial)
    monkeypatch.chdir(tmp_path)
    _bad_paths(tmp_path)
    before = _snapshot(tmp_path)
    r = runner.invoke(app, ["simulate", *args])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert flag in lines[0] and repr(path) in lines[0], lines[0]
    assert r.stdout == ""
    assert _snapshot(tmp_path) == before  # no file changed, no stray .tmp or probe left


def test_unreadable_config_is_one_line(tmp_path, monkeypatch):
    cfg = tmp_path / "s.toml"
    cfg.write_text("seed = 1\n")
    real = Path.read_text

    def read_text(self, *a, **k):
        if self == cfg:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "read_text", read_text)
    monkeypatch.setattr("mdteleop.sim.runner.run_trial", _no_trial)
    r = runner.invoke(app, ["simulate", "--config", str(cfg)])
    assert r.exit_code == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--config" in lines[0] and str(cfg) in lines[0] and "Permission denied" in lines[0]


def test_force_overwrites_json_and_plot(tmp_path):
    from mdteleop.cli import main

    js, fig = tmp_path / "t.json", tmp_path / "t.svg"
    js.write_text("old")
    fig.write_text("old")
    r = runner.invoke(app, ["simulate", "--fps", "1000", "--json", str(js), "--plot", str(fig), "--force", "--quiet"])
    assert r.exit_code == 0, r.output
    assert set(json.loads(js.read_text())) == {"config", "metrics"}
    assert b"<svg" in fig.read_bytes()[:2000]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.json", "t.svg"]  # no temporary left
    assert main._jit_cache_cold() is False  # the trial just compiled or loaded the loop: cache warm
    assert "compiling" not in r.stderr


@pytest.mark.parametrize("cold,quiet,shown", [(True, False, True), (True, True, False), (False, False, False)])
def test_compile_note_only_when_cache_cold(cold, quiet, shown, monkeypatch):
    from mdteleop.cli import main

    def stop(*a, **k):
        raise RuntimeError("stop before the trial")

    monkeypatch.setattr(main, "_jit_cache_cold", lambda: cold)
    monkeypatch.setattr("mdteleop.sim.runner.run_trial", stop)
    r = runner.invoke(app, ["simulate", *(["--quiet"] if quiet else [])])
    assert isinstance(r.exception, RuntimeError)
    assert ("compiling the simulator" in r.stderr) is shown
