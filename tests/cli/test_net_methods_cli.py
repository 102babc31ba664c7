"""``op``/``top`` select the three methods like ``simulate``; the virtual scene (a stiffness
reported at contact) is proposed by an OP, never pinned by a TOP."""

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


def test_the_top_does_not_pin_the_virtual_scene_and_an_op_may_propose_it(tmp_path, key):
    cfg = tmp_path / "a.toml"
    cfg.write_text('[world]\nscene = "virtual"\n')
    r = runner.invoke(app, ["top", "--key", str(key), "--listen", "127.0.0.1:0", "--config", str(cfg)])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("error: world.scene 'virtual'") and "an OP session proposes it" in r.stderr
    r = runner.invoke(app, ["op", "--key", str(key), "--connect", "127.0.0.1:9", "--config", str(cfg), "--rate", "7"])
    assert r.exit_code == 2 and "world.scene" not in r.stderr and "7" in r.stderr, r.stderr  # the scene passed


@pytest.mark.parametrize("station", ["top", "op"])
def test_method_flag_is_checked_and_no_dt_with_mdt_dt_refused(key, station):
    addr = ["--listen", "127.0.0.1:0"] if station == "top" else ["--connect", "127.0.0.1:9"]
    r = runner.invoke(app, [station, "--key", str(key), *addr, "--method", "mdt-xt"])
    assert r.exit_code == 2 and "mdt-xt" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    r = runner.invoke(app, [station, "--key", str(key), *addr, "--method", "mdt-dt", "--no-dt"])
    assert r.exit_code == 2 and "--no-dt and --method mdt-dt contradict" in r.stderr, r.stderr
