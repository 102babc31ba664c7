import math

from mdteleop.core.slave import slave_force

G = dict(kp_n_per_m=1000.0, kd_n_s_per_m=50.0, b_ff_n_s_per_m=5.0, f_thresh_n=1.0, f_max_n=40.0)


def _f(xs, vs, xr, vr, fm, contact):
    return slave_force(*xs, *vs, *xr, *vr, *fm, 0.0, 0.0, 1.0, contact, *G.values())


def test_free_space_pd_with_velocity_feed_forward():
    fx, fy, fz = _f((0, 0, 0.1), (0, 0, -0.2), (0, 0, 0.1), (0, 0, -0.2), (0, 0, 0), False)
    # no tracking error: only the friction feed-forward along the reference velocity
    assert fx == 0 and fy == 0 and math.isclose(fz, 5.0 * -0.2)
    fx, _, fz = _f((0, 0, 0.1), (0, 0, 0), (0.01, 0, 0.09), (0, 0, 0), (0, 0, 0), False)
    assert math.isclose(fx, 10.0) and math.isclose(fz, -10.0)


def test_contact_caps_normal_pd_and_applies_operator_force():
    # master 5 cm deeper than the slave, operator pressing with 2 N (F_m = +2 N along n)
    fx, fy, fz = _f((0.002, 0, -0.001), (0, 0, 0), (0, 0, -0.051), (0, 0, 0), (0, 0, 2.0), True)
    assert math.isclose(fz, -1.0 - 2.0)  # capped PD (1 N into the object) minus F_m
    assert math.isclose(fx, 1000.0 * -0.002)  # tangential position control is not capped


def test_output_saturated_and_finite():
    f = _f((0, 0, 0), (0, 0, 0), (10.0, 0, 0), (0, 0, 0), (0, 0, 0), False)
    assert math.isclose(math.sqrt(sum(c * c for c in f)), 40.0)
    assert _f((0, 0, 0), (0, 0, 0), (math.nan, 0, 0), (0, 0, 0), (0, 0, 0), False) == (0.0, 0.0, 0.0)


def test_contact_caps_the_pull_side_too():
    # the master withdrew 5 cm above the slave in contact: the PD would pull with 50 N; capped at
    # F_thresh (1 N out of the object), the operator's force (none: the master left the model) added
    fx, fy, fz = _f((0.002, 0, -0.001), (0, 0, 0), (0, 0, 0.049), (0, 0, 0), (0, 0, 0), True)
    assert math.isclose(fz, 1.0)
    assert math.isclose(fx, 1000.0 * -0.002)
    # with the operator still pressing on the model (F_m = 0.3 N along n) the slave pushes by that
    _, _, fz = _f((0, 0, -0.001), (0, 0, 0), (0, 0, 0.049), (0, 0, 0), (0, 0, 0.3), True)
    assert math.isclose(fz, 1.0 - 0.3)
    # and within the cap both ways the PD is untouched
    _, _, fz = _f((0, 0, -0.001), (0, 0, 0), (0, 0, -0.0005), (0, 0, 0), (0, 0, 0), True)
    assert math.isclose(fz, 0.5)
    _, _, fz = _f((0, 0, -0.001), (0, 0, 0), (0, 0, -0.0015), (0, 0, 0), (0, 0, 0), True)
    assert math.isclose(fz, -0.5)
    # out of contact nothing is capped: the slave follows the master freely
    _, _, fz = _f((0, 0, 0.05), (0, 0, 0), (0, 0, 0.08), (0, 0, 0), (0, 0, 0), False)
    assert math.isclose(fz, 30.0)
