import numpy as np
import pytest

from mdteleop.core import messages as M
from mdteleop.core.filters import lowpass_alpha
from mdteleop.stations.top import TOP_HOLD, TOP_RUNNING, TOP_STOPPED

from .helpers import cmd_row, top_station

NO_F = (0.0, 0.0, 0.0)


def _run_cmds(top, t0, n, seq0, x=(0.0, 0.0, 0.1)):
    for i in range(n):
        t = t0 + i * 0.001
        top.step(t, x, (0, 0, 0), NO_F, [cmd_row(seq0 + i, t, x=x)])
    return t0 + n * 0.001, seq0 + n


def test_watchdog_hold_then_safe_stop_and_explicit_rearm():
    top = top_station()
    t, seq = _run_cmds(top, 0.0, 50, 1)
    assert top.state["status"] == TOP_RUNNING
    for i in range(30):  # link silent for 30 ms > 20 ms watchdog
        top.step(t + i * 0.001, (0, 0, 0.1), (0, 0, 0), NO_F, [])
    assert top.state["status"] == TOP_HOLD
    t += 0.03
    for i in range(250):
        top.step(t + i * 0.001, (0, 0, 0.1), (0, 0, 0), NO_F, [])
    assert top.state["status"] == TOP_STOPPED
    t += 0.25
    # link returns: no motion without re-arm
    t, seq = _run_cmds(top, t, 20, seq, x=(0.05, 0.0, 0.1))
    assert top.state["status"] == TOP_STOPPED
    f, _ = top.step(t, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(seq, t, x=(0.05, 0.0, 0.1))])
    assert f == (0.0, 0.0, 0.0)  # braking only, the slave is at rest
    top.step(t + 0.001, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(seq + 1, t + 0.001, x=(0.05, 0, 0.1), arm=True)])
    assert top.state["status"] == TOP_RUNNING


def test_stale_nonfinite_and_old_commands_are_rejected():
    top = top_station()
    top.step(0.0, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(5, 0.0, x=(0.0, 0.0, 0.08))])
    before = top.state["xr_z"]
    bad = cmd_row(6, 0.001, x=(0.0, 0.0, 0.0))
    bad[M.C_X] = np.nan
    top.step(0.001, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(4, 0.001, x=(0, 0, 0)), bad])
    assert top.state["xr_z"] == before and top.state["rx_stale"] == 1 and top.state["rx_bad"] == 1
    top.step(10.0, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(7, 0.0, x=(0, 0, 0))])  # 10 s old
    assert top.state["rx_old"] == 1 and top.state["xr_z"] == before


def test_telemetry_echoes_newest_command():
    top = top_station()
    top.step(0.0, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(3, -0.1)])
    _, out = top.step(0.002, (0, 0, 0.1), (0, 0, 0), NO_F, [])
    tel = M.decode_row(out[0])
    assert isinstance(tel, M.Telemetry)
    assert tel.echo_seq == 3 and tel.echo_t_s == -0.1 and abs(tel.hold_s - 0.002) < 1e-12


def test_plane_fit_and_stiffness_release_after_measuring_time():
    top = top_station(measuring_time_s=0.05)
    k_true = 2500.0
    geom = top.sensor_geom
    plane_rows = []
    stiff = []
    t = 0.0
    seq = 1
    # hover 5 cm above z = 0 so the distance sensors see the plane
    for _ in range(100):
        x = (0.0, 0.0, 0.05)
        r = []
        for g in geom:
            rng_ = (x[2] + g[2]) / -g[5]
            r.append(rng_)
        _, out = top.step(t, x, (0, 0, 0), NO_F, [cmd_row(seq, t, x=x)], ranges=r)
        plane_rows += [M.decode_row(o) for o in out if o[0] == M.MSG_PLANE]
        t += 0.001
        seq += 1
    assert plane_rows and abs(plane_rows[0].d_m) < 1e-9 and np.allclose(plane_rows[0].normal, (0, 0, 1))
    # press: penetration rising 0..3 mm, force from the true stiffness
    t_contact = None
    for i in range(200):
        pen = min(i * 2e-5, 0.003)
        f = (0.0, 0.0, k_true * pen)
        if t_contact is None and f[2] > 0.05:
            t_contact = t
        _, out = top.step(t, (0, 0, -pen), (0, 0, -0.02 if pen < 0.003 else 0.0), f,
                          [cmd_row(seq, t, x=(0, 0, -pen))])
        stiff += [(t, M.decode_row(o)) for o in out if o[0] == M.MSG_STIFFNESS]
        t += 0.001
        seq += 1
    assert stiff, "no stiffness update released"
    t_rel, first = stiff[0]
    assert abs((t_rel - t_contact) - 0.05) < 0.0015
    assert abs(first.k_n_per_m - k_true) / k_true < 0.02 and first.measured
    # repeated for loss, then quiet: nothing changes beyond the deadband
    assert 3 <= len(stiff) <= 5


from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

wild = st.floats(allow_nan=True, allow_infinity=True)


@given(st.lists(st.tuples(*[wild] * 12), min_size=1, max_size=30))
def test_actuator_force_bounded_and_finite_for_any_input(samples):
    top = top_station()
    fmax = float(top.p[0]["f_max_n"])
    for i, v in enumerate(samples):
        t = 0.001 * i
        cmd = cmd_row(i + 1, t, x=v[9:12], v=v[6:9], f=v[3:6])
        f, _ = top.step(t, v[0:3], v[3:6], v[6:9], [cmd], ranges=[v[0], v[1], v[2], v[3]])
        m = float(np.sqrt(sum(c * c for c in f)))
        assert np.isfinite(m) and m <= fmax * (1 + 1e-12)


def _hover_and_fit(top, plane_z_m: float, t: float = 0.0, seq: int = 1):
    """Hover 5 cm above the sensed plane ``z = plane_z_m`` until the TOP has fitted it."""
    x = (0.0, 0.0, 0.05)
    for _ in range(100):
        ranges = [(x[2] - plane_z_m + g[2]) / -g[5] for g in top.sensor_geom]
        top.step(t, x, (0, 0, 0), NO_F, [cmd_row(seq, t, x=x)], ranges=ranges)
        t += 0.001
        seq += 1
    assert top.state["plane_valid"] == 1 and abs(top.state["d_m"] - plane_z_m) < 1e-9
    return t, seq


def _press(top, t, seq, pen_of_i, n, k_true, noise=None):
    """Press the true surface z = 0 with penetration ``pen_of_i(i)`` [m] and stiffness ``k_true``
    [N/m] (or ``k_true(i)``); the stiffness rows sent.

    The force reading goes through the sensor's first-order low-pass (200 Hz), as in the world."""
    sent = []
    prev = pen_of_i(0)
    a = lowpass_alpha(top.p[0]["fs_cutoff_hz"], 0.001)
    f = getattr(top, "_test_f_lp", 0.0)
    for i in range(n):
        pen = pen_of_i(i)
        k = k_true(i) if callable(k_true) else k_true
        f += a * (k * max(pen, 0.0) - f)
        top._test_f_lp = f
        f_read = f + (0.0 if noise is None else noise[i])
        _, out = top.step(t, (0, 0, -pen), (0, 0, -(pen - prev) / 0.001), (0.0, 0.0, f_read), [cmd_row(seq, t, x=(0, 0, -pen))])
        sent += [M.decode_row(o) for o in out if o[0] == M.MSG_STIFFNESS]
        prev = pen
        t += 0.001
        seq += 1
    return t, seq, sent


def test_stiffness_unbiased_when_the_estimated_plane_lies_below_the_surface():
    """A plane estimate 0.3 mm below the true surface makes the estimated penetration negative for
    a light press; the offset term absorbs it (c = k e) because the regressors follow the
    force-detected contact, not the estimated plane."""
    k_true = 2500.0
    top = top_station(measuring_time_s=0.05)
    t, seq = _hover_and_fit(top, -0.0003)
    t, seq, sent = _press(top, t, seq, lambda i: 0.0002 + 0.0001 * np.sin(i * 0.05), 300, k_true)
    assert sent and all(abs(s.k_n_per_m - k_true) / k_true < 0.02 for s in sent)
    assert abs(top.state["k_est_n_per_m"] - k_true) / k_true < 0.02


def test_estimate_forgets_at_the_configured_rate_within_one_contact():
    """One long press (5 Hz, 1-3 mm) on an object whose stiffness drops from 2500 to 1500 N/m after
    1 s: the TOP's estimator forgets with its lambda (0.999), so 1 s after the change the old second
    keeps the share lambda^m (1 - lambda^n1) / (lambda^m (1 - lambda^n1) + 1 - lambda^m) = 0.27 of
    the weight, and the estimate is 1500 + 1000 * 0.27 (it would be 2000, the mean, without forgetting)."""
    top = top_station()
    lam = float(top.p[0]["rls_lambda"])
    assert lam == 0.999
    t, seq = _hover_and_fit(top, 0.0)
    n1 = 1000
    t, seq, sent = _press(top, t, seq, lambda i: 0.002 + 0.001 * np.sin(2 * np.pi * 5.0 * i * 0.001), 2 * n1,
                          lambda i: 2500.0 if i < n1 else 1500.0)
    assert top.state["in_contact"] == 1  # one contact throughout
    old = lam**n1 * (1.0 - lam**n1)
    share = old / (old + 1.0 - lam**n1)
    assert top.state["k_est_n_per_m"] == pytest.approx(1500.0 + 1000.0 * share, abs=5.0)
    assert abs(sent[-1].k_n_per_m - 2500.0) > 250.0  # the change went out as a deadband update


def test_poorly_excited_recontact_does_not_replace_a_confident_estimate():
    """After a good press, a second touch of the same cell held at constant depth with force noise
    (k and the offset c are not separable) must not overwrite the sent value, however far its
    estimate wanders."""
    k_true = 2500.0
    top = top_station(measuring_time_s=0.05)
    t, seq = _hover_and_fit(top, 0.0)
    t, seq, sent = _press(top, t, seq, lambda i: min(i * 2e-5, 0.003), 300, k_true)
    assert sent and abs(sent[0].k_n_per_m - k_true) / k_true < 0.02
    t, seq, _ = _press(top, t, seq, lambda i: -0.001, 50, k_true)  # lift off: the contact ends
    assert top.state["in_contact"] == 0
    noise = np.random.default_rng(1).normal(0.0, 0.05, 400)
    t, seq, resent = _press(top, t, seq, lambda i: 0.0002, 400, k_true, noise)
    assert top.state["in_contact"] == 1
    k_wander = top.state["k_est_n_per_m"]
    assert abs(k_wander - k_true) / k_true > 0.1  # the re-measurement alone would have been sent
    assert all(abs(s.k_n_per_m - sent[0].k_n_per_m) < 1e-9 for s in resent)  # repeats/refreshes of the old value only


def test_position_step_in_the_commands_is_approached_at_v_max():
    """The velocity limit bounds the reference, not only the commanded velocity: a command
    30 cm away with velocity 0 (a re-arm after the hand moved, a faulty command) moves a
    1 kg point-mass slave at no more than v_max."""
    top = top_station()
    q = top.p[0]
    v_max, dt = float(q["v_max_m_per_s"]), float(q["dt_s"])
    x = np.array([0.0, 0.0, 0.1])
    v = np.zeros(3)
    target = x + np.array([0.3, 0.0, 0.0])
    v_peak = 0.0
    for i in range(1500):
        t = i * dt
        f, _ = top.step(t, tuple(x), tuple(v), NO_F, [cmd_row(i + 1, t, x=tuple(target), arm=True)])
        v = v + dt * np.asarray(f) / 1.0  # explicit Euler, 1 kg, no damping: the worst case for speed
        x = x + dt * v
        v_peak = max(v_peak, float(np.linalg.norm(v)))
    assert top.state["status"] == TOP_RUNNING
    assert v_peak <= 1.1 * v_max  # a little overshoot of the PD, no lunge at the force limit
    assert np.linalg.norm(x - target) < 0.01  # and it gets there


def test_virtual_scene_reports_its_stiffness_at_contact_and_keeps_it():
    """Δt = 0: a virtual environment's stiffness goes out when the commanded position (or the
    slave) comes within the contact margin (1 mm) of the plane, once, exact, and no later
    estimate replaces it."""
    from mdteleop.stations.top import CELL_K_REPORTED, CELL_MEASURED

    top = top_station(measuring_time_s=0.05)
    top.cells[:, CELL_K_REPORTED] = 2500.0
    geom = top.sensor_geom
    t, seq = 0.0, 1
    stiff = []
    for i in range(400):  # approach from 5 cm at 20 cm/s, the command 2 mm ahead of the slave
        z = 0.05 - 2e-4 * i
        if z < -0.003:
            z = -0.003
        zc = z - 0.002
        r = [(z + g[2]) / -g[5] for g in geom] if z > 0.04 else None
        pen = max(0.0, -z)
        _, out = top.step(t, (0, 0, z), (0, 0, -0.2), (0.0, 0.0, 700.0 * pen),
                          [cmd_row(seq, t, x=(0, 0, zc))], ranges=r)
        stiff += [(z, zc, M.decode_row(o)) for o in out if o[0] == M.MSG_STIFFNESS]
        t += 0.001
        seq += 1
    assert stiff
    z0, zc0, first = stiff[0]
    assert first.k_n_per_m == 2500.0 and first.measured and first.rel_std == 0.0
    assert 0.001 - 2e-4 - 1e-9 <= zc0 < 0.001 and z0 > 0.0  # the command 1 mm above: before the slave
    # the force says 700 N/m: a measured scene would send that, the virtual one keeps its value
    assert {s.k_n_per_m for _, _, s in stiff} == {2500.0}
    assert top.cells[0, CELL_MEASURED] == 1.0


def _synced(top, ref_s=0.1, late_s=0.1):
    """Clock offset known (0 here: OP and TOP times alike), fastest command age ``ref_s``."""
    q = top.p[0]
    q["clock_synced"], q["clock_offset_s"], q["cmd_age_ref_s"], q["max_cmd_late_s"] = 1, 0.0, ref_s, late_s


def _run_on_time(top, n=100, x=(0.0, 0.0, 0.1)):
    """Running on commands sent 100 ms before they arrive (the fastest path), one per tick."""
    for i in range(n):
        t = i * 0.001
        top.step(t, x, (0, 0, 0), NO_F, [cmd_row(i + 1, t - 0.1, x=x, arm=(i == 0))])
    return n * 0.001, n + 1


def test_a_gap_in_the_loop_holds_and_the_freshest_queued_command_resumes():
    top = top_station()
    _synced(top)
    t, seq = _run_on_time(top)
    assert top.state["status"] == TOP_RUNNING
    # the loop did not run for 60 ms; the socket queued the commands of that time, the newest is fresh
    t1 = t + 0.06
    queued = [cmd_row(seq + j, t + j * 0.001 - 0.1) for j in range(60)]
    top.step(t1, (0, 0, 0.1), (0, 0, 0), NO_F, queued)
    s = top.state
    assert s["n_stalls"] == 1 and abs(s["gap_s"] - 0.061) < 1e-9 and s["n_watchdog"] == 1
    assert s["status"] == TOP_RUNNING and s["cmd_seq"] == seq + 59  # held, then resumed on the newest
    assert s["rx_late"] == 0  # all within max_cmd_late_s of the fastest path
    assert np.allclose([s["ref_x"], s["ref_y"], s["ref_z"]], (0.0, 0.0, 0.1))  # restarted from the slave


def test_a_gap_longer_than_watchdog_plus_stop_is_a_safe_stop_whatever_was_queued():
    top = top_station()
    _synced(top)
    t, seq = _run_on_time(top)
    q = top.p[0]
    gap = float(q["watchdog_s"] + q["stop_s"]) + 0.08  # 0.3 s
    # queued commands, even the newest one with an arm flag, must not count as fresh: stop, re-arm needed
    queued = [cmd_row(seq + j, t + j * 0.001 - 0.1, x=(0.02, 0.0, 0.1), arm=True) for j in range(200)]
    f, _ = top.step(t + gap, (0, 0, 0.1), (0, 0, 0.05), NO_F, queued)
    s = top.state
    assert s["status"] == TOP_STOPPED and s["armed"] == 0 and s["n_stalls"] == 1
    assert s["rx_late"] > 0  # the older queued commands were late by their time stamps
    assert np.allclose(f, (0.0, 0.0, -float(q["kd_n_s_per_m"]) * 0.05))  # braking only
    for j in range(20):  # fresh commands again, without an arm flag: stays stopped
        tj = t + gap + (j + 1) * 0.001
        top.step(tj, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(seq + 300 + j, tj - 0.1)])
    assert top.state["status"] == TOP_STOPPED


def test_commands_queued_behind_a_bloated_buffer_are_late_by_their_time_stamp():
    """Arrival says nothing: a steady stream of commands 0.5 s older than the fastest path's is
    rejected (rx_late), so the watchdog holds and then stops although commands keep arriving."""
    top = top_station()
    _synced(top)
    t, seq = _run_on_time(top)
    for j in range(300):
        tj = t + j * 0.001
        top.step(tj, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(seq + j, tj - 0.6)])
    s = top.state
    assert s["rx_late"] == 300 and s["status"] == TOP_STOPPED and s["n_stalls"] == 0


def test_the_lateness_check_is_off_until_the_fastest_age_is_known():
    top = top_station()
    q = top.p[0]
    q["clock_synced"], q["cmd_age_ref_s"] = 1, -1.0  # the simulator's setting
    t, seq = _run_on_time(top)
    top.step(t, (0, 0, 0.1), (0, 0, 0), NO_F, [cmd_row(seq, t - 1.0)])  # 1 s old, under max_cmd_age_s
    assert top.state["rx_late"] == 0 and top.state["cmd_seq"] == seq


def test_the_reference_never_leaves_the_workspace():
    top = top_station()
    top.p[0]["ws_half_m"] = 0.2
    x = (0.19, 0.0, 0.1)
    for i in range(200):
        top.step(i * 0.001, x, (0, 0, 0), NO_F, [cmd_row(i + 1, i * 0.001, x=(0.6, 0.0, 0.1), arm=True)])
    assert top.state["ref_x"] == 0.2 and top.state["xr_x"] == 0.6


class _PointSlave:
    """A 1 kg slave (viscous friction 5 N s/m) on the vertical axis above an object z < 0 of
    stiffness 2500 N/m, explicit Euler at 1 kHz; the force sensor reads the contact force."""

    def __init__(self, z: float):
        self.z, self.v = z, 0.0

    def contact_n(self) -> float:
        return 2500.0 * max(-self.z, 0.0)

    def step(self, top, t, rows):
        f, _ = top.step(t, (0.0, 0.0, self.z), (0.0, 0.0, self.v), (0.0, 0.0, self.contact_n()), rows)
        self.v += 0.001 * (f[2] + self.contact_n() - 5.0 * self.v)
        self.z += 0.001 * self.v
        return f


def test_hold_in_free_space_drops_the_operator_force():
    """The commands carry a nonzero operator force (the MDT operator touches the displaced model
    before the slave reaches the object): the running slave applies it, sitting F_m / kp below
    the reference. When the link is lost, HOLD keeps the slave where it was, without that force."""
    top = top_station()
    kp = float(top.p[0]["kp_n_per_m"])
    slave = _PointSlave(0.1)
    t = 0.0
    for i in range(300):
        t = i * 0.001
        slave.step(top, t, [cmd_row(i + 1, t, x=(0.0, 0.0, 0.1), f=(0.0, 0.0, 2.0))])
    assert top.state["status"] == TOP_RUNNING
    assert slave.z == pytest.approx(0.1 - 2.0 / kp, abs=2e-5)  # the operator's 2 N reached the slave
    forces = []
    for i in range(150):  # link lost: hold from 20 ms on, safe stop only after 220 ms
        forces.append(slave.step(top, t + (i + 1) * 0.001, []))
        if top.state["status"] == TOP_HOLD:
            z_hold = float(top.state["hold_z"])
            assert abs(slave.z - z_hold) < 2e-6  # where the link was lost, to a micrometre
    assert top.state["status"] == TOP_HOLD and z_hold == pytest.approx(0.1 - 2.0 / kp, abs=2e-5)
    assert np.linalg.norm(forces[-1]) < 1e-3  # at rest at the hold point: no force at all


def test_hold_in_contact_stops_pressing_with_the_operator_force():
    """In contact the running slave presses with the operator's force plus at most F_thresh
    (Eq. 2, 2 N + 0.5 N); when the link is lost, HOLD drops the operator's force: the PD toward
    the hold point is capped at F_thresh in contact, so the object pushes the slave back out until
    it presses with at most F_thresh (here it lifts off first), and it never goes deeper."""
    top = top_station()
    f_thresh = float(top.p[0]["f_thresh_n"])
    t, seq = _hover_and_fit(top, 0.0)
    slave = _PointSlave(0.05)
    for _ in range(600):  # the master 3 mm into the object, the operator pressing with 2 N
        slave.step(top, t, [cmd_row(seq, t, x=(0.0, 0.0, -0.003), f=(0.0, 0.0, 2.0))])
        t += 0.001
        seq += 1
    assert top.state["status"] == TOP_RUNNING and top.state["in_contact"] == 1
    assert slave.contact_n() == pytest.approx(2.0 + f_thresh, abs=0.02)
    z_loss, contacts = slave.z, []
    for _ in range(150):
        slave.step(top, t, [])
        contacts.append(slave.contact_n())
        t += 0.001
    assert top.state["status"] == TOP_HOLD
    assert max(contacts) <= 2.0 + f_thresh + 0.02 and slave.z >= z_loss - 1e-6  # never deeper
    assert contacts[-1] <= f_thresh  # eased off (would stay at 2.5 N with the operator's force)
