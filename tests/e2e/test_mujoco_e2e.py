"""Networked trial with the remote side in MuJoCo: ``top --robot mujoco --camera mujoco`` +
``relay`` (100 ms + 100 ms) + ``op`` give the metrics of ``simulate --world mujoco`` on the
same scenario, while the TOP renders and sends camera images. Tolerances as in
``test_asynchrony`` (loop ticks, relay timer, measured stalls)."""

from __future__ import annotations

import json
import os
import re

import pytest
from typer.testing import CliRunner

from mdteleop.cli.main import app

from .harness import stall_s

try:
    import mujoco  # noqa: F401
except ImportError:  # pragma: no cover - CI installs the extra (.ci/run)
    if os.environ.get("CI"):
        raise
    pytest.skip("MuJoCo is not installed (pip install -e '.[mujoco]')", allow_module_level=True)

SCENARIO = ("--method", "mdt", "--fps", "30", "--seed", "3")


def test_networked_mujoco_trial_matches_simulate_world_mujoco(cluster, tmp_path):
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = tmp_path / "sim.json"
    r = CliRunner().invoke(app, ["simulate", "--world", "mujoco", "--delay", "200ms", *SCENARIO, "--json", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    s = json.loads(out.read_text())["metrics"]
    top, port = cluster.top(*SCENARIO, extra=("--robot", "mujoco", "--camera", "mujoco", "--camera-size", "320x240"))
    relay, rport = cluster.relay(port, "--delay-forward", "100ms", "--delay-backward", "100ms", "--duration", "60")
    op = cluster.op(rport, *SCENARIO)
    assert op.wait(90) == 0, op.stderr
    assert top.wait(30) == 0, top.stderr
    relay.stop()
    net = cluster.result()
    m = net["metrics"]
    assert net["runtime"]["completed"] is True
    t_h = m["haptic_contact_time_s"]
    tol = 0.015 + stall_s(cluster, t_h - 0.5, t_h + 0.5)
    assert m["asynchrony_s"] == pytest.approx(s["asynchrony_s"], abs=tol + 1 / 30)  # one frame period more: 30 fps
    assert m["shift_at_contact_m"] == pytest.approx(s["shift_at_contact_m"], abs=0.005)
    k_s, k_n = s["stiffness_estimate_n_per_m"], m["stiffness_estimate_n_per_m"]
    assert set(k_n) == set(k_s) and all(k_n[c] == pytest.approx(k_s[c], rel=0.25) for c in k_s)
    err = top.stderr
    sent = int(re.search(r"camera_frames_sent=(\d+)", err).group(1))
    assert sent >= 10  # images went out on the video stream while the loop ran
    ticks, missed = (int(v) for v in re.search(r"(\d+) ticks, (\d+) missed", err).groups())
    assert ticks > 3000
