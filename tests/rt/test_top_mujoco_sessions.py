"""A serving TOP with the MuJoCo robot takes each OP session's scenario: the object's stiffness
(the contact force the arm measures, the areas' colours) is the session's, not the TOP's own."""

from __future__ import annotations

import numpy as np
import pytest

from mdteleop.config import Scenario

from .peers import ScriptedOp
from .test_top_runtime import Harness, arm

pytest.importorskip("mujoco", reason="MuJoCo is not installed (pip install -e '.[mujoco]')")


def _sc(k_n_per_cm: float) -> Scenario:
    return Scenario.model_validate({"world": {"stiffness_n_per_m": k_n_per_cm * 100.0}})


def _press(h: Harness, start, depth_m: float = 0.002) -> tuple[float, float]:
    """Approach and press ``depth_m`` into the object (surface z = 0): the contact force [N] and depth [m]."""
    h.tick(1500, lambda t: h.op.command(t, x=(start[0], start[1], max(start[2] - 0.2 * t, -depth_m))))
    w = h.top.robot.world
    return float(np.linalg.norm(w.f_contact)), -float(w.tool_point[2])


def test_each_session_brings_its_object_stiffness_to_the_mujoco_world():
    from mdteleop.mujoco.robot import MujocoRobot
    from mdteleop.mujoco.scene import _area_rgba, area_geoms

    top_sc = _sc(5.0)
    robot = MujocoRobot(top_sc)
    h = Harness(top_sc, robot=robot)
    try:
        scene = robot.world.scene
        for k_cm in (25.0, 1.0):
            h.op.close()
            h.op = ScriptedOp(_sc(k_cm), h.top.address)  # the next trial's OP proposes this object
            h.connect()
            w = robot.world
            assert w.env_k.tolist() == [k_cm * 100.0]  # the world's contact law is the session's
            assert w.scene is scene  # the same geometry: the compiled scene is reused
            g = area_geoms(scene.model)
            assert len(g) == 1 and np.allclose(scene.model.geom_rgba[g[0]], _area_rgba(k_cm * 100.0))
            arm(h)
            start = robot.world.tool_point
            f, pen = _press(h, start)
            assert pen > 0.0001
            assert f / pen == pytest.approx(k_cm * 100.0, rel=0.25)  # the arm feels the session's stiffness
    finally:
        h.close()
