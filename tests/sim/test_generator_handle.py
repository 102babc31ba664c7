"""The sides' per-tick calls with the Generator in a handle (converted once, sim.sides) give what
the same compiled functions give with the Generator passed at every call, tick for tick."""

import numpy as np
import pytest
from numba import njit

from mdteleop.config import Scenario
from mdteleop.sim import operator as O
from mdteleop.sim import world as W
from mdteleop.sim.sides import OperatorSide, RemoteWorld, generator_handle


@njit(cache=False, error_model="numpy")
def _operator_tick_rng(o_st, o_p, targets, categories, results, perc_buf, rng, w_st, w_p, fx, fy, fz, vc, vx, vy, vz, t_s):
    O.operator_device_tick(o_st, o_p, targets, categories, results, perc_buf, rng, w_st[0], w_p[0],
                           fx, fy, fz, vc, vx, vy, vz, t_s)


@njit(cache=False, error_model="numpy")
def _sense_rng(w_st, w_p, geom, rng, tick, ranges, cam_q, frame):
    s = w_st[0]
    fx, fy, fz, ready = W.sense_all(s, w_p[0], geom, rng, tick, ranges, cam_q, frame)
    return s.xs_x, s.xs_y, s.xs_z, s.vs_x, s.vs_y, s.vs_z, fx, fy, fz, ready


def test_operator_side_step_equals_the_generator_passed_at_every_call():
    sc = Scenario()
    side, ref = OperatorSide(sc), OperatorSide(sc)
    for k in range(3000):  # the operator approaches, touches and presses (forces from a stiff wall)
        t = k * sc.dt_s
        x, _ = side.reading()
        x_ref, _ = ref.reading()
        assert x == x_ref
        f = (0.0, 0.0, max(0.0, -2000.0 * (x_ref[2] - 0.0)))
        contact = k % 50 < 10
        side.step(t, f, contact, x)
        _operator_tick_rng(ref.o_st, ref.o_p, ref.targets, ref.categories, ref.results, ref.perc_buf, ref.rng,
                           ref.w_st, ref.w_p, f[0], f[1], f[2], contact, x_ref[0], x_ref[1], x_ref[2], t)
    assert side.o_st.tobytes() == ref.o_st.tobytes()
    assert side.w_st.tobytes() == ref.w_st.tobytes()
    # the same random stream was drawn from: the next draw of both Generators agrees
    assert side.rng.random() == ref.rng.random()


def test_remote_world_sense_equals_the_generator_passed_at_every_call():
    sc = Scenario.model_validate({"world": {"fps": 1000}})
    world, ref = RemoteWorld(sc), RemoteWorld(sc)
    frames = 0
    for k in range(2000):
        xs, vs, fm, ranges, frame = world.sense(k)
        r = _sense_rng(ref.w_st, ref.w_p, ref.geom, ref.rng, k, ref.ranges, ref.cam_q, ref.frame)
        assert xs == r[0:3] and vs == r[3:6] and fm == r[6:9]
        np.testing.assert_array_equal(ranges, ref.ranges)
        assert (frame is None) == (not r[9])
        if frame is not None:
            np.testing.assert_array_equal(frame, ref.frame)
        frames += frame is not None
        f = (0.0, 0.0, -1.0 if k < 1000 else 1.0)
        world.actuate(f)
        ref.actuate(f)
    assert frames > 0
    assert world.w_st.tobytes() == ref.w_st.tobytes()
    assert world.rng.random() == ref.rng.random()


def test_handle_refuses_other_than_a_generator():
    with pytest.raises(TypeError, match="RandomState"):
        generator_handle(np.random.RandomState(0))
