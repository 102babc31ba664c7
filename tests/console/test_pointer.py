"""The pointer device: first-order hold of browser input, exact key velocity, release on disconnect."""

import math

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.console.feed import PointerInput
from mdteleop.rt.devices import Display
from mdteleop.rt.pointer import PointerDevice

DISPLAY = Display(False, (0.0, 0.0, 0.0), False, 0)


class _Feed:
    def __init__(self):
        self.pointer = PointerInput(connected=True)
        self.end_requested = False


def _device(**kw):
    sc = Scenario()
    feed = _Feed()
    dev = PointerDevice(sc, feed, **kw)
    dev.start(0.0)
    return sc, feed, dev


def _drag(feed, target, t):
    p = feed.pointer
    p.seq += 1
    p.dragging, p.keys, p.target_m, p.t_recv_s = True, False, tuple(target), t


def test_drag_target_is_reached_over_one_input_period_with_continuous_position():
    sc, feed, dev = _device()
    x0 = np.array(dev.read()[0])
    target = x0 + (0.0, 0.0, -0.005)
    _drag(feed, target, 0.0)
    xs = [dev.read()[0][2] for _ in range(40)]
    steps = np.diff([x0[2], *xs])
    assert xs[-1] == pytest.approx(target[2])
    assert max(abs(steps)) <= 0.005 / (dev.period_s / sc.dt_s) + 1e-12  # a ramp, not a jump
    n_ramp = int(np.argmax(np.isclose(xs, target[2])))
    assert n_ramp == pytest.approx(dev.period_s / sc.dt_s, abs=2)


def test_drag_speed_is_limited():
    sc, feed, dev = _device(v_max_m_per_s=0.2)
    x0 = np.array(dev.read()[0])
    _drag(feed, x0 + (0.0, 0.0, -0.1), 0.0)
    vz = [dev.read()[1][2] for _ in range(20)]
    assert min(vz) >= -0.2 - 1e-9


def test_keys_move_at_exactly_the_page_velocity_and_stop_when_not_repeated():
    sc, feed, dev = _device()
    z0 = dev.read()[0][2]
    p = feed.pointer
    p.seq += 1
    p.keys, p.velocity_m_per_s = True, (0.0, 0.0, -0.10)
    for _ in range(200):
        z = dev.read()[0][2]
    assert z0 - z == pytest.approx(0.10 * 200 * sc.dt_s, rel=1e-9)
    for _ in range(int(PointerDevice.KEY_HOLD_S / sc.dt_s) + 5):  # no repeat came: the handle stops
        x, v = dev.read()
    assert v == (0.0, 0.0, 0.0)


def _press_keys(dev, feed, velocity, k, ticks, dt):
    """Hold keys at ``velocity`` against a wall z = 0 of stiffness ``k`` [N/m] rendered by the test
    (the page repeats the key state every 100 ms); returns the forces [N] and positions [m]."""
    p = feed.pointer
    p.keys, p.velocity_m_per_s = True, velocity
    forces, xs = [], []
    for i in range(ticks):
        if i % 100 == 0:
            p.seq += 1
        x = dev.read()[0]
        f = max(0.0, -k * x[2])
        dev.output(0.0, (0.0, 0.0, f), DISPLAY)
        forces.append(f)
        xs.append(x)
    return np.array(forces), np.array(xs)


@pytest.mark.parametrize("v, k", [(0.10, 2500.0), (0.35, 2500.0), (0.10, 100.0)])
def test_held_keys_push_with_the_press_force_instead_of_driving_the_handle_into_the_object(v, k):
    sc, feed, dev = _device()
    f_press = sc.operator.f_target_n
    forces, xs = _press_keys(dev, feed, (0.0, 0.0, -v), k, 3000, sc.dt_s)
    assert forces.max() > 0.9 * f_press  # it touched and pressed
    assert forces.max() <= f_press + k * v * sc.dt_s + 1e-9  # no overshoot to the device's 10 N
    assert forces[-1] == pytest.approx(f_press, rel=0.01)  # the press holds at F_press
    # free space before the touch: exactly the key velocity
    z = xs[:, 2]
    assert z[0] - z[50] == pytest.approx(v * 50 * sc.dt_s, rel=1e-9)
    # sliding along the surface while pressing keeps the key speed along it
    fs2, xs2 = _press_keys(dev, feed, (v, 0.0, -v), k, 150, sc.dt_s)  # (within the workspace)
    assert (xs2[-1, 0] - xs2[0, 0]) / (149 * sc.dt_s) == pytest.approx(v, rel=1e-6)
    assert fs2.max() <= f_press + k * v * sc.dt_s + 1e-9
    # the up key lifts at once at the key speed
    fs3, xs3 = _press_keys(dev, feed, (0.0, 0.0, v), k, 200, sc.dt_s)
    assert fs3[-1] == 0.0 and xs3[-1, 2] - xs3[-2, 2] == pytest.approx(v * sc.dt_s)


def test_a_stiffer_model_under_a_held_key_pushes_the_handle_back_to_the_press_force():
    sc, feed, dev = _device(key_press_force_n=1.0)
    _press_keys(dev, feed, (0.0, 0.0, -0.1), 500.0, 3000, sc.dt_s)  # held at 1 N, 2 mm deep
    forces, _ = _press_keys(dev, feed, (0.0, 0.0, -0.1), 2500.0, 500, sc.dt_s)  # the model jumps to 25 N/cm
    assert forces[0] == pytest.approx(5.0, rel=0.01)
    assert forces[-1] == pytest.approx(1.0, rel=0.01)
    assert all(b <= a + 1e-9 for a, b in zip(forces, forces[1:]))  # backs off without oscillating


def test_after_the_keys_are_released_a_stiffening_model_pushes_the_handle_back_to_the_press_force():
    sc, feed, dev = _device()
    f_press = sc.operator.f_target_n
    _press_keys(dev, feed, (0.0, 0.0, -0.1), 500.0, 2000, sc.dt_s)  # pressed with the prior: 5 N/cm
    p = feed.pointer
    p.seq += 1
    p.keys, p.velocity_m_per_s = False, (0.0, 0.0, 0.0)  # the key is released
    z_held = dev.read()[0][2]
    dev.output(0.0, (0.0, 0.0, -500.0 * z_held), DISPLAY)
    for _ in range(200):  # the press holds: the handle stays
        z = dev.read()[0][2]
        dev.output(0.0, (0.0, 0.0, -500.0 * z), DISPLAY)
    assert z == pytest.approx(z_held, abs=1e-6) and -500.0 * z == pytest.approx(f_press, rel=0.01)
    forces = []
    for _ in range(300):  # the measured stiffness replaces the prior: 25 N/cm under the still hand
        z = dev.read()[0][2]
        forces.append(-2500.0 * z)
        dev.output(0.0, (0.0, 0.0, forces[-1]), DISPLAY)
    assert forces[1] > 2 * f_press  # the model jump
    assert forces[-1] == pytest.approx(f_press, rel=0.01)  # and the hand yields to it
    assert all(b <= a + 1e-9 for a, b in zip(forces[1:], forces[2:]))


def test_released_handle_is_pushed_out_and_the_force_decays_to_zero():
    sc, feed, dev = _device()
    k = 2500.0  # [N/m] a wall at z = 0 rendered by the test
    x0 = np.array(dev.read()[0])
    _drag(feed, (x0[0], x0[1], -0.004), 0.0)
    for _ in range(400):
        z = dev.read()[0][2]
        dev.output(0.0, (0.0, 0.0, max(0.0, -k * z)), DISPLAY)
    assert -k * z == pytest.approx(10.0, rel=1e-6)  # pressing 4 mm deep: 10 N
    feed.pointer.connected = False  # the page went away
    forces = []
    for _ in range(100):
        z = dev.read()[0][2]
        f = max(0.0, -k * z)
        dev.output(0.0, (0.0, 0.0, f), DISPLAY)
        forces.append(f)
    assert forces[-1] < 0.02 and all(b <= a + 1e-12 for a, b in zip(forces, forces[1:]))


def test_no_motion_before_the_trial_and_workspace_reaches_below_the_surface():
    sc = Scenario()
    feed = _Feed()
    dev = PointerDevice(sc, feed)
    x0 = dev.read()[0]
    _drag(feed, (x0[0], x0[1], -0.5), 0.0)
    for _ in range(50):
        x = dev.read()[0]
    assert x == x0  # not started: the handle waits at the start
    dev.start(0.0)
    _drag(feed, (x0[0], x0[1], -0.5), 0.1)
    for _ in range(2000):
        x = dev.read()[0]
    assert x[2] == pytest.approx(-0.15)  # 15 cm under the surface (z = 0) at most


def test_done_after_release_following_a_touch():
    sc, feed, dev = _device(end_after_release_s=0.5)
    for f in [0.0] * 10 + [1.0] * 10 + [0.0] * 499:
        dev.read()
        dev.output(0.0, (0.0, 0.0, f), DISPLAY)
    assert not dev.done
    dev.read()
    dev.output(0.0, (0.0, 0.0, 0.0), DISPLAY)
    assert dev.done


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="v_max_m_per_s"):
        PointerDevice(Scenario(), v_max_m_per_s=math.nan)
    with pytest.raises(ValueError, match="key_press_force_n"):
        PointerDevice(Scenario(), key_press_force_n=0.0)
