import math

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.sim import runner as R
from mdteleop.sim import world as W


def _world(**w):
    sc = Scenario.model_validate({"world": w})
    p = R.build_params(sc)["world"]
    return sc, p, W.new_world_state(p, (0.0, 0.0, 0.1))


def test_kelvin_voigt_and_hunt_crossley_contact():
    _, p, _ = _world(stiffness_n_per_m=1000.0, damping_n_s_per_m=5.0)
    k = np.array([1000.0])
    f = W.env_contact(p[0], k, 0.0, 0.0, -0.002, 0.0, 0.0, -0.1)
    assert math.isclose(f[2], 1000 * 0.002 + 5 * 0.1) and math.isclose(f[3], 0.002)
    # leaving fast: KV would pull, the object never does
    assert W.env_contact(p[0], k, 0.0, 0.0, -0.002, 0.0, 0.0, 1.0)[2] == 0.0
    _, ph, _ = _world(contact_model="hunt-crossley", hc_lambda_n_s_per_m2=500.0)
    f = W.env_contact(ph[0], k, 0.0, 0.0, -0.002, 0.0, 0.0, -0.1)
    assert math.isclose(f[2], 1000 * 0.002 + 500 * 0.002 * 0.1)
    assert W.env_contact(p[0], k, 0.0, 0.0, 0.01, 0.0, 0.0, -0.1)[:3] == (0.0, 0.0, 0.0)


def test_areas_have_their_own_stiffness():
    sc, p, _ = _world(stiffness_n_per_m=[100.0, 500.0, 2500.0], area_width_m=0.04)
    k = np.array(sc.world.areas)
    for x, kk in ((-0.05, 100.0), (0.0, 500.0), (0.05, 2500.0)):
        assert W.env_contact(p[0], k, x, 0.0, -0.001, 0, 0, 0)[4] == kk


def test_distance_sensors_range_window_and_rate():
    _, p, st = _world(distance_noise_m=0.0, distance_noise_rel=0.0, distance_rate_hz=50.0)
    geom = W.default_sensor_geometry()
    ranges = np.zeros(geom.shape[0])
    rng = np.random.default_rng(0)
    W.distance_sensors(st[0], p[0], geom, rng, 0, ranges)
    expected = (0.1 + geom[:, 2]) / -geom[:, 5]
    assert np.allclose(ranges, expected)
    W.distance_sensors(st[0], p[0], geom, rng, 1, ranges)  # not a sampling tick at 50 Hz
    assert np.all(np.isnan(ranges))
    st[0]["xs_z"] = 0.01  # too close: below the 4 cm minimum range
    W.distance_sensors(st[0], p[0], geom, rng, 0, ranges)
    assert np.all(np.isnan(ranges))


@pytest.mark.parametrize("ticks", [
    list(range(0, 95)),  # one after another, as the simulator's loop steps them
    list(range(3, 50)) + list(range(57, 90)) + [90, 90, 91] + list(range(35, 61)),  # skipped, repeated, back
])
def test_distance_readings_come_at_the_ticks_of_their_period(ticks):
    """Readings at exactly the ticks with ``tick % ds_period_ticks == 0`` (20 at 50 Hz), however a
    driver steps the ticks (the counted-down period falls back to the division)."""
    _, p, st = _world(distance_noise_m=0.0, distance_noise_rel=0.0, distance_rate_hz=50.0)
    period = int(p[0]["ds_period_ticks"])
    assert period == 20
    geom = W.default_sensor_geometry()
    ranges = np.zeros(geom.shape[0])
    rng = np.random.default_rng(0)
    got = []
    for tick in ticks:
        W.distance_sensors(st[0], p[0], geom, rng, tick, ranges)
        got.append(bool(np.all(np.isfinite(ranges))))
        assert got[-1] or np.all(np.isnan(ranges))
    assert got == [t % period == 0 for t in ticks]
    assert sum(got) >= 4


def test_camera_frame_rate_and_latency():
    _, p, st = _world(fps=100.0, camera_latency_s=0.015)
    q = np.zeros((W.CAM_QUEUE, M.MSG_LEN))
    frame = np.zeros(M.MSG_LEN)
    ready = []
    for k in range(100):
        st[0]["xs_z"] = 0.1 - k * 0.001
        st[0]["pen_m"] = -st[0]["xs_z"]
        if W.camera_step(st[0], p[0], q, k, frame):
            ready.append((k, frame[M.V_T_CAPTURE], frame[M.V_X + 2]))
    ks = np.array([r[0] for r in ready])
    caps = np.array([r[1] for r in ready])
    assert np.all(np.diff(ks) == 10)  # 100 fps at 1 kHz
    assert np.allclose(ks * 0.001 - caps, 0.015)  # released 15 ms after capture
    assert np.allclose([r[2] for r in ready], 0.1 - caps)  # shows the slave at capture time


def test_camera_keeps_every_frame_in_flight_and_shows_the_contact_of_its_position():
    """100 fps with 0.8 s latency: 80 frames in flight, more than the default queue; no
    capture is skipped. The contact flag is that of the position in the frame."""
    _, p, st = _world(fps=100.0, camera_latency_s=0.8)
    q = W.camera_queue(p)
    assert q.shape[0] >= 84
    frame = np.zeros(M.MSG_LEN)
    ids, flags = [], []
    for k in range(3000):
        st[0]["xs_z"] = 0.01 - k * 0.00001  # crosses the surface (z = 0) at tick 1000
        if W.camera_step(st[0], p[0], q, k, frame):
            ids.append(frame[M.V_FRAME])
            flags.append((frame[M.V_X + 2] < 0.0) == (frame[M.V_CONTACT] == 1.0))
    assert len(ids) == 220 and np.all(np.diff(ids) == 1)  # (3 s - 0.8 s) x 100 fps
    assert all(flags)


def test_device_force_limit_and_workspace():
    _, p, st = _world(device_f_max_n=3.3, device_mass_kg=0.1, device_b_n_s_per_m=0.0, device_workspace_m=0.05)
    s = st[0]
    W.device_integrate(s, p[0], 0.0, 0.0, 100.0, 0.0, 0.0, 0.0)
    assert math.isclose(s["vd_z"], 3.3 / 0.1 * 0.001)  # saturated to 3.3 N
    W.device_integrate(s, p[0], math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)  # NaN never acts
    assert math.isfinite(s["xd_x"]) and s["vd_x"] == 0.0
    for _ in range(2000):
        W.device_integrate(s, p[0], 0.0, 0.0, 0.0, 0.0, 0.0, 10.0)
    assert s["xd_z"] <= p[0]["dev_z0"] + 0.05 + 1e-12


def test_a_device_at_rest_reports_exactly_zero_velocity():
    """The quantised position stands still: the velocity filter decays to exactly 0.0, not to
    a subnormal that the filter's update rounds back to itself (and that makes every
    multiplication with it slow)."""
    _, p, st = _world(device_resolution_m=1e-5)
    s = st[0]
    s["vm_x"], s["vm_y"], s["vm_z"] = 1e-300, -3e-320, 5e-324  # tiny, the last two subnormal
    for _ in range(200):
        W.device_integrate(s, p[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert (s["vm_x"], s["vm_y"], s["vm_z"]) == (0.0, 0.0, 0.0)
    s["vm_x"] = 1e-3  # a normal velocity still decays through the filter
    W.device_integrate(s, p[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert 0.0 < s["vm_x"] < 1e-3


@pytest.mark.parametrize("method,asynchrony", [("mdt", 0.0), ("mdt-dt", -0.055)])
def test_mdt_plane_does_not_jump_under_jitter(method, asynchrony):
    sc = Scenario.model_validate({"network": {"jitter_s": 0.01, "reorder": True}, "world": {"fps": 1000.0},
                                  "op": {"method": method, "limit_m": 0.12}})
    rec = R.run_trial(sc).rec
    d = rec[:, R.R_D_RENDER]
    free = rec[:, R.R_PHASE] == 3  # approach: shift follows the formula
    step = np.abs(np.diff(d))[free[1:]]
    # the master moves 0.2 mm per tick; the smoothed delay estimate must not add visible jumps
    assert step.max() < 0.001
    assert abs(R.run_trial(sc).metrics["asynchrony_s"] - asynchrony) < 0.02
