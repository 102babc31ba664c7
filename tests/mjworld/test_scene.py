"""The arm has the LWR 4's published kinematics and limits; the scene follows the scenario."""

import math

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.mujoco import lwr
from mdteleop.mujoco.scene import TOOL_DOWN, build_scene


@pytest.fixture(scope="module")
def scene():
    return build_scene(Scenario())


def test_flange_pose_equals_the_dh_chain(scene):
    import mujoco

    m = scene.model
    d = mujoco.MjData(m)
    base = m.body("lwr_base").pos
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(-1, 1, 7) * np.array(lwr.JOINT_LIMIT_RAD)
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        t = lwr.dh_forward(q)
        np.testing.assert_allclose(d.site("flange").xpos - base, t[:3, 3], atol=1e-9)
        np.testing.assert_allclose(d.site("flange").xmat.reshape(3, 3), t[:3, :3], atol=1e-9)


def test_limits_masses_and_actuators_are_the_lwr_s(scene):
    m = scene.model
    for i in range(7):
        j = m.joint(f"j{i + 1}")
        assert j.range[1] == pytest.approx(lwr.JOINT_LIMIT_RAD[i], abs=1e-3) and j.range[0] == -j.range[1]
        a = m.actuator(f"m{i + 1}")
        assert a.ctrlrange[1] == lwr.TORQUE_LIMIT_NM[i] and a.ctrlrange[0] == -lwr.TORQUE_LIMIT_NM[i]
    arm = sum(m.body(n).mass[0] for n in ("lwr_base", "link1", "link2", "link3", "link4", "link5", "link6", "link7"))
    assert arm == pytest.approx(16.0, abs=0.05)  # the datasheet's weight


def test_start_pose_tool_down_at_the_scenario_start():
    import mujoco

    for sc in (Scenario(), Scenario.model_validate({"operator": {"task": "liver"}, "world": {
            "stiffness_n_per_m": [100.0, 500.0, 2500.0], "normal": [math.sin(0.35), 0.0, math.cos(0.35)]}})):
        s = build_scene(sc)
        assert s.ik_error_m < 1e-6 and s.ik_error_rad < 1e-6
        assert np.all(np.abs(s.q_start) < np.array(lwr.JOINT_LIMIT_RAD) - math.radians(5) + 1e-9)
        d = mujoco.MjData(s.model)
        d.qpos[:7] = s.q_start
        mujoco.mj_kinematics(s.model, d)
        np.testing.assert_allclose(d.site("tip").xmat.reshape(3, 3), TOOL_DOWN, atol=1e-6)
        # the slab's top face is the scenario's plane, one patch per area
        n = np.asarray(sc.world.normal)
        slab = s.model.geom("slab")
        top = d.geom("slab").xpos + d.geom("slab").xmat.reshape(3, 3) @ np.array([0, 0, slab.size[2]])
        assert float(n @ top) == pytest.approx(sc.world.offset_m, abs=1e-9)
        assert sum(1 for g in range(s.model.ngeom) if s.model.geom(g).name.startswith("area")) == len(sc.world.areas)
