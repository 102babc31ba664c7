"""``op``/``top`` select the three methods like ``simulate``; the virtual scene (a stiffness
reported at contact) exists in the simulator only."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from mdteleop.cli.main import app

runner = CliRunner()


@pytest.fixture
def key(tmp_path):
    p = tmp_path / "k.key"
    assert runner.invoke(app, ["keygen", str(p)]).exit_code == 0
    return p


@pytest.mark.parametrize("station", ["top", "op"])
def test_virtual_scene_is_refused_by_the_networked_stations(tmp_path, key, station):
    cfg = tmp_path / "a.toml"
    cfg.write_text('[world]\nscene = "virtual"\n')
    addr = ["--listen", "127.0.0.1:0"] if station == "top" else ["--connect", "127.0.0.1:9"]
    r = runner.invoke(app, [station, "--key", str(key), *addr, "--config", str(cfg)])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("error: world.scene 'virtual'") and "'simulate' only" in r.stderr


@pytest.mark.parametrize("station", ["top", "op"])
def test_method_flag_is_checked_and_no_dt_with_mdt_dt_refused(key, station):
    addr = ["--listen", "127.0.0.1:0"] if station == "top" else ["--connect", "127.0.0.1:9"]
    r = runner.invoke(app, [station, "--key", str(key), *addr, "--method", "mdt-xt"])
    assert r.exit_code == 2 and "mdt-xt" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    r = runner.invoke(app, [station, "--key", str(key), *addr, "--method", "mdt-dt", "--no-dt"])
    assert r.exit_code == 2 and "--no-dt and --method mdt-dt contradict" in r.stderr, r.stderr
