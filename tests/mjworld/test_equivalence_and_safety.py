"""simulate --world mujoco against the built-in world; torque/joint limits; safe stop; CLI errors."""

import json
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from mdteleop.cli.main import app
from mdteleop.config import Scenario
from mdteleop.mujoco import lwr
from mdteleop.mujoco.trial import run_mujoco_trial
from mdteleop.sim import runner as R
from mdteleop.stations import top as TOPS

from .helpers import Rig


@pytest.mark.parametrize("delay_s", [0.05, 0.2, 0.4])
def test_mujoco_world_gives_the_built_in_world_s_trial(delay_s):
    jumps = {}
    for method in ("mmt", "mdt", "mdt-dt"):
        sc = Scenario.model_validate({"seed": 3, "op": {"method": method}, "network": {"delay_s": delay_s}})
        b, m = R.run_trial(sc).metrics, run_mujoco_trial(sc).metrics
        assert m["asynchrony_s"] == pytest.approx(b["asynchrony_s"], abs=0.010)
        assert m["shift_at_contact_m"] == pytest.approx(b["shift_at_contact_m"], abs=0.002)
        k_b, k_m = b["stiffness_estimate_n_per_m"], m["stiffness_estimate_n_per_m"]
        assert set(k_b) == set(k_m) and all(k_m[c] == pytest.approx(k_b[c], rel=0.05) for c in k_b)
        jumps[method] = (b["model_jump_n"], m["model_jump_n"])
    print(delay_s, jumps)
    # each MDT variant's jump is the same fraction of MMT's in both worlds (MMT's jumps agree
    # within 5 %); the Δt-compensating one removes most of it (the paper's MDT, shifting over
    # T̂d only in this measured scene, meets the stiffness Δt after contact)
    assert jumps["mmt"][1] == pytest.approx(jumps["mmt"][0], rel=0.05)
    for method in ("mdt", "mdt-dt"):
        frac_b, frac_m = jumps[method][0] / jumps["mmt"][0], jumps[method][1] / jumps["mmt"][1]
        assert frac_m == pytest.approx(frac_b, abs=0.03)
    assert jumps["mdt-dt"][0] / jumps["mmt"][0] < 0.7


def test_same_seed_same_trial():
    sc = Scenario.model_validate({"seed": 5})
    a, b = run_mujoco_trial(sc), run_mujoco_trial(sc)
    np.testing.assert_array_equal(a.rec, b.rec)


def test_torque_limits_hold_under_any_force_and_joint_limits_under_any_command():
    sc = Scenario()
    rig = Rig(sc)
    w = rig.world
    for _ in range(200):  # far beyond the runtime's 40 N: the torques stay within the LWR's limits
        rig.world.sense(rig.k)
        w.actuate((0.0, 0.0, -5000.0))
        assert np.all(np.abs(w.data.actuator_force) <= np.array(lwr.TORQUE_LIMIT_NM) + 1e-9)
        rig.k += 1
    assert w.clipped_ticks > 0
    rig = Rig(sc)
    for _ in range(3000):  # a command out of reach, 1.5 m away: the joints stop at their limits
        rig.step(x_cmd=(1.5, 0.8, 0.5))
        # MuJoCo's limit constraint is stiff but soft: a joint driven into it goes at most 2 deg beyond
        assert np.all(np.abs(rig.world.data.qpos[:7]) <= np.array(lwr.JOINT_LIMIT_RAD) + np.radians(2.0))


def test_safe_stop_brakes_the_arm():
    sc = Scenario()
    rig = Rig(sc)
    x0 = np.array(R.task_geometry(sc)[1])
    for i in range(300):  # moving at 20 cm/s along x
        rig.step(x_cmd=x0 + np.array([2e-4 * i, 0.0, 0.0]), v_cmd=(0.2, 0.0, 0.0))
    assert np.linalg.norm(rig.world.w_st[0]["vs_x"]) > 0.15
    rig.top.st[0]["status"] = TOPS.TOP_STOPPED  # the station's safe stop: braking only, whatever is commanded
    for i in range(100):
        rig.step(x_cmd=x0 + np.array([0.3, 0.0, 0.0]))
    v = np.array([rig.world.w_st[0][f] for f in ("vs_x", "vs_y", "vs_z")])
    assert np.linalg.norm(v) < 1e-3 and np.abs(rig.world.data.qvel).max() < 0.05
    p = rig.world.tool_point
    for i in range(1000):  # stays: gravity compensated, no drift
        rig.step()
    assert np.linalg.norm(rig.world.tool_point - p) < 1e-3
    # the robot's safe stop (process end): the brakes hold whatever force comes
    rig.world.brake()
    q = rig.world.joint_positions
    for i in range(500):
        rig.world.sense(rig.k)
        rig.world.actuate((0.0, 0.0, -30.0))
        rig.k += 1
    assert np.abs(rig.world.joint_positions - q).max() < 1e-3


def test_cli_simulate_world_mujoco_json_and_bad_input(tmp_path):
    out = tmp_path / "m.json"
    r = CliRunner().invoke(app, ["simulate", "--world", "mujoco", "--tilt", "10deg", "--json", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    assert d["config"]["world"]["normal"][0] == pytest.approx(np.sin(np.radians(10)))
    assert d["metrics"]["asynchrony_s"] is not None
    r = CliRunner().invoke(app, ["simulate", "--world", "gazebo"])
    assert r.exit_code == 2 and "--world 'gazebo'" in r.output
    r = CliRunner().invoke(app, ["simulate", "--tilt", "80deg"])
    assert r.exit_code == 2 and "--tilt" in r.output


def test_missing_mujoco_is_one_line_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)
    monkeypatch.delitem(sys.modules, "mdteleop.mujoco.trial", raising=False)
    r = CliRunner().invoke(app, ["simulate", "--world", "mujoco"])
    assert r.exit_code == 2
    assert "pip install -e '.[mujoco]'" in r.output and len(r.output.strip().splitlines()) == 1
