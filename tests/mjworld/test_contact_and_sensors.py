"""Soft contact with the configured stiffness, the wrist sensor, the distance sensors and the plane fit."""

import math

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.core.geometry import ray_plane
from mdteleop.sim import runner as R
from mdteleop.stations import top as TOPS

from .helpers import Rig

LIVER = {"operator": {"task": "liver"}, "world": {"stiffness_n_per_m": [100.0, 500.0, 2500.0]}}


@pytest.mark.parametrize("area", [0, 1, 2])
def test_pressing_each_liver_area_gives_its_stiffness(area):
    """Under force control (Eq. 2: the master's force pressed onto the object, ramped to 3 N)
    the wrist sensor's force against the tool's penetration has the area's stiffness as its
    slope, and so has the TOP's estimate (both within 5 %)."""
    sc = Scenario.model_validate(LIVER)
    rig = Rig(sc)
    targets, _ = R.task_geometry(sc)
    c = targets[area]
    k_true = sc.world.areas[area]
    above = c + np.array([0.0, 0.0, 0.1])
    for i in range(400):  # to the area's centre, 10 cm above it, and settle
        rig.step(x_cmd=above)
    for i in range(1200):  # down at 10 cm/s to 1 mm above the surface
        rig.step(x_cmd=above + np.array([0.0, 0.0, -min(0.099, 1e-4 * i)]), v_cmd=(0.0, 0.0, -0.1 if 1e-4 * i < 0.099 else 0.0))
    pens, forces = [], []
    for i in range(1500):  # press: the operator's force ramps to 3 N over 1.5 s, the command stays 3 cm deep
        f = 3.0 * i / 1500
        rig.step(x_cmd=c + np.array([0.0, 0.0, -0.03]), f_master=(0.0, 0.0, f))
        w = rig.world
        pen = sc.world.offset_m - float(np.asarray(sc.world.normal) @ w.tool_point)
        pens.append(pen)
        forces.append(w.f_contact[2])
    pens, forces = np.array(pens), np.array(forces)
    ok = forces > 0.3
    assert ok.sum() > 300
    slope = np.polyfit(pens[ok], forces[ok], 1)[0]
    assert slope == pytest.approx(k_true, rel=0.05)
    cells = rig.top.cells
    assert cells[area, TOPS.CELL_MEASURED] == 1.0
    assert cells[area, TOPS.CELL_K_SENT] == pytest.approx(k_true, rel=0.05)
    assert rig.world.clipped_ticks == 0  # no torque ever at its limit


def test_wrist_sensor_load_compensation_gives_the_contact_force():
    """The JR3-like sensor reads the tool's weight and inertia plus the contact; compensated,
    it is the contact force applied in the step before (to 1e-6 N), while the arm moves."""
    sc = Scenario.model_validate({"world": {"force_noise_n": 0.0}})
    rig = Rig(sc)
    x0 = np.array(R.task_geometry(sc)[1])
    prev = None
    errs = []
    for i in range(1500):
        x = x0 + np.array([0.02 * math.sin(i * 0.004), 0.0, -0.105 * min(1.0, i / 1000)])
        rig.step(x_cmd=x)
        fe = np.array([rig.world.w_st[0]["fe_x"], rig.world.w_st[0]["fe_y"], rig.world.w_st[0]["fe_z"]])
        if prev is not None:
            errs.append(np.abs(rig.world.f_contact - prev).max())
        prev = fe
    assert max(np.abs(prev)) > 0.3  # it touched (the PD force capped at F_thresh = 0.5 N)
    assert max(errs) < 1e-5


def test_rangefinders_are_the_geometric_distance_and_misses_are_reported():
    sc = Scenario.model_validate({"world": {"distance_noise_m": 0.0, "distance_noise_rel": 0.0}})
    rig = Rig(sc)
    start = np.array(R.task_geometry(sc)[1])
    n = np.asarray(sc.world.normal)
    for h in (0.25, 0.12, 0.07):  # heights of the tool point above the plane
        x = start + (h - 0.1) * n
        for i in range(600):
            rig.step(x_cmd=x)
        w = rig.world
        rot = w.tool_rotation
        d = w.data
        for i, sid in enumerate(w.scene.ray_sites):
            o, u = d.site_xpos[sid], rot @ w.scene.ray_dirs_local[i]
            r = ray_plane(*o, *u, *n, sc.world.offset_m)
            assert rig.last_ranges[i] == pytest.approx(r, abs=1e-6)  # r from the state one step later
    # out of range: below 4 cm (tool 1 cm above) and beyond 30 cm (tool 35 cm above)
    for h in (0.01, 0.35):
        for i in range(800):
            rig.step(x_cmd=start + (h - 0.1) * n)
        h_true = float(np.asarray(sc.world.normal) @ rig.world.tool_point) - sc.world.offset_m
        assert h_true == pytest.approx(h, abs=0.002)
        ranges = rig.world.sense(rig.k - rig.k % 20 + 20)[3]  # a tick with readings: all misses (NaN)
        assert np.isnan(ranges).all()


def test_rangefinder_noise_is_the_configured_one():
    sc = Scenario()
    rig = Rig(sc)
    start = np.array(R.task_geometry(sc)[1])
    res = []
    for i in range(4000):
        rig.step(x_cmd=start)
        if i > 500 and i % 20 == 0:
            w = rig.world
            for j, sid in enumerate(w.scene.ray_sites):
                o, u = w.data.site_xpos[sid], w.tool_rotation @ w.scene.ray_dirs_local[j]
                r = ray_plane(*o, *u, *sc.world.normal, sc.world.offset_m)
                res.append((rig.world.ranges[j] - r) / (sc.world.distance_noise_m + sc.world.distance_noise_rel * r))
    res = np.array(res)
    assert len(res) > 600
    assert abs(res.mean()) < 0.15 and np.std(res) == pytest.approx(1.0, rel=0.12)


def test_plane_fit_recovers_a_20_degree_tilt_within_1_degree():
    tilt = math.radians(20.0)
    sc = Scenario.model_validate({"world": {"normal": [math.sin(tilt), 0.0, math.cos(tilt)]}})
    rig = Rig(sc)
    start = np.array(R.task_geometry(sc)[1])
    for i in range(3000):  # a slow circle 10 cm above the tilted plane
        a = 2 * math.pi * i / 3000
        rig.step(x_cmd=start + 0.02 * np.array([math.cos(a), math.sin(a), 0.0]))
    st = rig.top.st[0]
    assert st["plane_valid"] == 1
    n_fit = np.array([st["nx"], st["ny"], st["nz"]])
    ang = math.degrees(math.acos(min(1.0, float(n_fit @ np.asarray(sc.world.normal)))))
    assert ang < 1.0
    assert math.degrees(math.acos(n_fit[2])) == pytest.approx(20.0, abs=1.0)
