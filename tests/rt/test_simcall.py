"""The runtime's calls into the simulated operator and world (rt.simcall, a Generator handle
converted once) give what sim.sides gives (the Generator passed at every call), tick for tick."""

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.rt import simcall
from mdteleop.rt.devices import Display, SimulatedDevice
from mdteleop.rt.robots import SimulatedRobot
from mdteleop.sim.sides import OperatorSide, RemoteWorld


def test_operator_tick_equals_sides_step():
    sc = Scenario()
    dev, ref = SimulatedDevice(sc), OperatorSide(sc)
    dev.start(0.0)
    for k in range(3000):  # the operator approaches, touches and presses (forces from a stiff wall)
        t = k * sc.dt_s
        x_dev, _ = dev.read()
        x_ref, _ = ref.reading()
        assert x_dev == x_ref
        f = (0.0, 0.0, max(0.0, -2000.0 * (x_ref[2] - 0.0)))
        contact = k % 50 < 10
        dev.output(t, f, Display(contact, x_dev, False, 0))
        ref.step(t, f, contact, x_ref)
    assert dev.side.o_st.tobytes() == ref.o_st.tobytes()
    assert dev.side.w_st.tobytes() == ref.w_st.tobytes()
    # the same random stream was drawn from: the next draw of both Generators agrees
    assert dev.side.rng.random() == ref.rng.random()


def test_sense_equals_remote_world():
    sc = Scenario.model_validate({"world": {"fps": 1000}})
    robot, ref = SimulatedRobot(sc), RemoteWorld(sc)
    frames = 0
    for k in range(2000):
        s = robot.sense(k)
        xs, vs, fm, ranges, frame = ref.sense(k)
        assert s.x_m == xs and s.v_m_per_s == vs and s.f_meas_n == tuple(float(v) for v in fm)
        np.testing.assert_array_equal(s.ranges_m, ranges)
        assert (s.frame is None) == (frame is None)
        frames += frame is not None
        f = (0.0, 0.0, -1.0 if k < 1000 else 1.0)
        robot.actuate(f)
        ref.actuate(f)
    assert frames > 0
    assert robot.world.w_st.tobytes() == ref.w_st.tobytes()
    assert robot.world.rng.random() == ref.rng.random()


def test_handle_refuses_other_than_a_generator():
    with pytest.raises(TypeError, match="RandomState"):
        simcall.handle(np.random.RandomState(0))
