import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.sim.runner import build_params
from mdteleop.stations.op import OP_OUTBOX, OpStation

from .helpers import k_row, op_station, plane_row, tele_row


def test_delay_estimate_from_echoes(linked_op):
    assert abs(linked_op.state["delay_est_s"] - 0.2) < 1e-9
    assert linked_op.state["link_stale"] == 0


def test_command_carries_state_and_sequence(linked_op):
    f, out = linked_op.step(0.4, (0.0, 0.01, 0.05), (0.0, 0.0, -0.1), [])
    assert out.shape == (1, M.MSG_LEN) and out.shape[0] <= OP_OUTBOX
    c = M.decode_row(out[0])
    assert isinstance(c, M.Command) and c.x_m == (0.0, 0.01, 0.05) and c.v_m_per_s == (0.0, 0.0, -0.1)
    assert c.seq == linked_op.state["cmd_seq"]


def test_mmt_renders_prior_then_jumps_on_measured_stiffness():
    op = op_station(method="mmt")
    op.step(0.0, (0, 0, 0.1), (0, 0, 0), [plane_row(), tele_row(1, -1, 0.0)])
    f, _ = op.step(0.001, (0, 0, -0.004), (0, 0, 0), [tele_row(2, -1, 0.0)])
    f, _ = op.step(0.002, (0, 0, -0.004), (0, 0, 0), [tele_row(3, -1, 0.0)])
    link = op.state["link_gain"]
    assert math.isclose(f[2], 500.0 * 0.004 * link)
    f2, _ = op.step(0.003, (0, 0, -0.004), (0, 0, 0), [tele_row(4, -1, 0.0), k_row(1, 2500.0)])
    link = op.state["link_gain"]
    assert math.isclose(f2[2], min(2500.0 * 0.004, 10.0) * link)
    assert op.state["jump_n"] > 7.0  # 10 N - 2 N at full link gain, scaled by the ramp


def test_stale_and_duplicate_updates_are_ignored(linked_op):
    op = linked_op
    op.step(0.4, (0, 0, 0.1), (0, 0, 0), [k_row(5, 2500.0)])
    assert op.kmap[0, 0] == 2500.0
    op.step(0.401, (0, 0, 0.1), (0, 0, 0), [k_row(4, 100.0), k_row(5, 100.0)])  # older and duplicate
    assert op.kmap[0, 0] == 2500.0 and op.state["rx_stale"] >= 2


def test_stale_and_reordered_plane_updates_are_ignored():
    """A plane update older than the newest applied (reordered on the way, or a repeat of an old
    one) changes nothing, whether it comes in a later tick or after the newer one in the same
    tick; the force follows the newest plane only (MMT, master 1 cm above z = 0)."""
    op = op_station(method="mmt")
    op.step(0.0, (0, 0, 0.01), (0, 0, 0), [plane_row(seq=1, d=0.0), tele_row(1, -1, 0.0)])
    op.step(0.001, (0, 0, 0.01), (0, 0, 0), [plane_row(seq=5, d=0.0), tele_row(2, -1, 0.0)])
    stale0 = op.state["rx_stale"]
    for i, rows in enumerate([
        [plane_row(seq=4, d=0.02)],  # older, a later tick
        [plane_row(seq=5, d=0.02)],  # same sequence number, other content
        [plane_row(seq=6, d=0.0), plane_row(seq=3, d=0.02)],  # newer then older in one tick
    ]):
        t = 0.002 + 0.001 * i
        f, _ = op.step(t, (0, 0, 0.01), (0, 0, 0), [*rows, tele_row(3 + i, -1, 0.0)])
        assert op.state["d_m"] == 0.0 and f == (0.0, 0.0, 0.0)  # the stale planes would put the master 1 cm deep
    assert op.state["plane_seq"] == 6 and op.state["rx_stale"] == stale0 + 3
    f, _ = op.step(0.01, (0, 0, 0.01), (0, 0, 0), [plane_row(seq=7, d=0.02), tele_row(10, -1, 0.0)])
    assert op.state["d_m"] == 0.02 and f[2] > 0.0  # a newer one is applied at once


def test_tangential_lookup_offset_is_frozen_in_contact():
    """Rule 3, tangential part: on a three-area map (4 cm areas along x, 2.5/25/1 N/cm) an MDT-DT
    master approaching sideways reads the map where the slave is, T = T̂d + Δt + margin behind
    it; in contact the master stops moving sideways, and the lookup point stays where it was at
    the contact (the slave's area), instead of sliding onto the master's area as the formula
    would within T; after the release the offset follows the formula again."""
    sc = Scenario.model_validate({"op": {"method": "mdt-dt", "limit_m": 0.05},
                                  "world": {"stiffness_n_per_m": [250.0, 2500.0, 100.0]}})
    op = OpStation(build_params(sc)["op"], 500.0)
    assert op.kmap.shape[0] == 3  # cells [-6, -2), [-2, 2), [2, 6] cm along x
    rows = [plane_row(), *(k_row(c + 1, k, cell=c) for c, k in enumerate((250.0, 2500.0, 100.0)))]
    t, x, z, seq = 0.0, -0.045, 0.1, 0
    for i in range(400):  # still, while the delay estimate settles (RTT 0.2 s)
        t = i * 0.001
        seq += 1
        op.step(t, (x, 0, z), (0, 0, 0), rows + ([tele_row(seq, seq - 200, t - 0.2)] if i > 200 else []))
        rows = []
    T = 0.2 + 0.05 + 0.005
    vx, vz = 0.1, -0.2
    while op.state["in_contact"] == 0:  # approach: sideways and down, the shift at its 5 cm limit
        t += 0.001
        seq += 1
        x, z = x + vx * 0.001, z + vz * 0.001
        op.step(t, (x, 0, z), (vx, 0, vz), [tele_row(seq, seq - 200, t - 0.2)])
        assert t < 2.0
    t_contact, x_contact = t, x
    offset = op.state["tx_m"]
    assert offset == pytest.approx(vx * T, rel=1e-3)  # the slave is T behind the master sideways
    assert x_contact > 0.02 and -0.02 <= x_contact - offset < 0.02  # master over area 2, slave over area 1
    z_press = z - 0.002  # hold 2 mm into the (displaced) plane, no more sideways motion
    for _ in range(600):  # 0.6 s > T: the formula's offset would have gone to zero
        t += 0.001
        seq += 1
        f, _ = op.step(t, (x, 0, z_press), (0, 0, 0), [tele_row(seq, seq - 200, t - 0.2)])
        assert op.state["in_contact"] == 1
        assert (op.state["tx_m"], op.state["ty_m"], op.state["tz_m"]) == (offset, 0.0, 0.0)
        assert op.state["cell"] == 1 and op.state["k_n_per_m"] == 2500.0
    assert f[2] == pytest.approx(2500.0 * (op.state["pen_m"]), rel=1e-9) and f[2] > 1.0
    for _ in range(400):  # release upward: the offset follows the formula again, to zero (no sideways motion)
        t += 0.001
        seq += 1
        z += 0.0002
        op.step(t, (x, 0, z), (0, 0, 0.2), [tele_row(seq, seq - 200, t - 0.2)])
    assert op.state["in_contact"] == 0 and abs(op.state["tx_m"]) < 1e-12 and op.state["cell"] == 2
    assert t - t_contact > T


def test_stale_link_ramps_force_to_zero():
    op = op_station(method="mmt")
    op.step(0.0, (0, 0, 0.1), (0, 0, 0), [plane_row()])
    for i in range(1, 400):
        op.step(i * 0.001, (0, 0, 0.1), (0, 0, 0), [tele_row(i, -1, 0.0)])
    forces = []
    for i in range(1500):  # no telemetry any more; press into the plane
        f, _ = op.step(0.401 + i * 0.001, (0, 0, -0.002), (0, 0, 0), [])
        forces.append(f[2])
    forces = np.array(forces)
    assert op.state["link_stale"] == 1 and forces[-1] == 0.0
    assert forces[0] > 0.9  # 500 N/m * 2 mm while the link was fresh
    assert np.all(np.diff(forces) <= 1e-12)  # held, then ramped down: never a step up
    ramp = np.flatnonzero((forces > 0) & (forces < forces[0] - 1e-9))
    assert 150 <= ramp.size <= 250  # ramp_s = 0.2 s at 1 kHz


@given(st.lists(st.floats(-0.2, 0.2), min_size=1, max_size=80), st.floats(0.0, 0.12))
def test_shift_change_alone_never_creates_force(motions, limit):
    """Rule 2: with the master held still out of contact, however the shift formula changes
    (any past motion), no force appears."""
    op = op_station(limit_m=limit)
    op.step(0.0, (0, 0, 0.3), (0, 0, 0), [plane_row(), tele_row(1, -1, 0.0)])
    t = 0.0
    z = 0.3
    for i, m in enumerate(motions):  # arbitrary free motion above the plane
        z = max(0.001, z + m * 0.01)
        t += 0.001
        f, _ = op.step(t, (0, 0, z), (0, 0, 0), [tele_row(i + 2, i + 1, t - 0.2)])
    zs = op.state["height_prev_m"]
    for j in range(600):  # hold still: the formula shift relaxes, the plane must not hit the master
        t += 0.001
        f, _ = op.step(t, (0, 0, zs), (0, 0, 0), [tele_row(1000 + j, 999 + j, t - 0.2)])
        assert f == (0.0, 0.0, 0.0)


@given(st.lists(st.tuples(st.floats(-0.2, 0.2), st.booleans(), st.floats(-0.03, 0.03)), min_size=1, max_size=120),
       st.floats(0.0, 0.12))
def test_shift_stays_within_limit_and_zero_limit_is_mmt(steps, limit):
    """SPEC §2.4: 0 <= sigma <= x_limit whatever the motion and the plane re-estimates
    (rule 2 bounds a change of the shift, it does not absorb a model change), and an MDT
    station with x_limit = 0 renders exactly what an MMT station renders."""
    mdt = op_station(limit_m=limit)
    zero = op_station(limit_m=0.0)
    mmt = op_station(method="mmt")
    first = [plane_row(d=0.05), tele_row(1, -1, 0.0)]
    for op in (mdt, zero, mmt):  # the master starts 1 cm above the plane
        op.step(0.0, (0, 0, 0.06), (0, 0, 0), first)
    t, z, seq = 0.0, 0.06, 1
    for i, (m, new_plane, d) in enumerate(steps):
        z = min(0.3, max(0.0, z + m * 0.01))
        t += 0.001
        rows = [tele_row(i + 2, i + 1, t - 0.2)]
        if new_plane:  # a re-estimate of the plane, up or down by up to 3 cm
            seq += 1
            rows.append(plane_row(seq=seq, d=0.05 + d))
        f_mdt, _ = mdt.step(t, (0, 0, z), (0, 0, m), rows)
        f_zero, _ = zero.step(t, (0, 0, z), (0, 0, m), rows)
        f_mmt, _ = mmt.step(t, (0, 0, z), (0, 0, m), rows)
        assert 0.0 <= mdt.state["sigma_m"] <= limit
        assert zero.state["sigma_m"] == 0.0
        assert f_zero == f_mmt


@given(st.integers(0, 10_000), st.floats(100.0, 3000.0), st.floats(0.0, 20.0))
def test_rendering_static_plane_is_passive(seed, k, b):
    """A static plane (MMT, fixed stiffness): the passivity observer stays <= epsilon."""
    rng = np.random.default_rng(seed)
    op = op_station(method="mmt", k_init=k, damping_n_s_per_m=b, ramp_s=0.0)
    op.step(0.0, (0, 0, 0.02), (0, 0, 0), [plane_row(), tele_row(1, -1, 0.0)])
    t = np.arange(1, 3000) * 0.001
    # random smooth trajectory going in and out of the surface
    z = 0.005 * np.sin(2 * np.pi * rng.uniform(0.3, 3.0) * t + rng.uniform(0, 6)) - 0.002
    v = np.gradient(z, 0.001)
    for i in range(t.size):
        op.step(t[i], (0.0, 0.0, z[i]), (0.0, 0.0, v[i]), [tele_row(i + 2, -1, 0.0)])
    # sampled rendering: each crossing of the surface is resolved to one tick, which can
    # leave at most k * dx^2 (dx: the step of that tick) per crossing; nothing else
    dx = np.abs(np.diff(z)).max()
    crossings = np.count_nonzero(np.diff(np.sign(z)) != 0)
    eps = (crossings + 1) * k * dx * dx
    assert op.state["energy_j"] <= eps


wild = st.floats(allow_nan=True, allow_infinity=True)


@given(st.lists(st.tuples(wild, wild, wild, wild, wild, wild, st.floats(10.0, 1e5)), min_size=1, max_size=40),
       st.sampled_from(["mmt", "mdt"]))
def test_station_force_bounded_and_finite_for_any_device_input(samples, method):
    op = op_station(method=method, limit_m=0.05, ramp_s=0.0)
    op.step(0.0, (0, 0, 0.1), (0, 0, 0), [plane_row(), tele_row(1, -1, 0.0)])
    fmax = float(op.p[0]["f_max_n"])
    for i, (x, y, z, vx, vy, vz, k) in enumerate(samples):
        f, out = op.step(0.001 * (i + 1), (x, y, z), (vx, vy, vz), [tele_row(i + 2, -1, 0.0), k_row(i + 1, k)])
        m = math.sqrt(sum(c * c for c in f))
        assert math.isfinite(m) and m <= fmax * (1 + 1e-12)
        assert np.all(np.isfinite(out[0][M.C_F:M.C_F + 3]))
    assert math.isfinite(op.state["energy_j"])


def test_missed_ticks_do_not_shorten_the_mdt_compensation():
    """A real-time OP that misses ticks still displaces the model by the master's travel over the
    last T seconds (Eq. 4), not over the last T/dt samples: approaching at 0.2 m/s with every
    third tick missed, the shift is v (T̂d + Δt + margin) as without misses (method mdt-dt)."""
    shifts = []
    for miss_every in (0, 3):
        op = op_station(method="mdt-dt", limit_m=0.12)
        z0, v = 0.3, 0.2
        k = 0
        for i in range(900):
            t = i * 0.001
            if miss_every and i % miss_every == 1 and 100 < i < 899:
                continue  # the loop slept through this deadline
            rows = [plane_row()] if k == 0 else []
            if i > 200:  # telemetry echoes 0.2 s after: RTT 0.2 s
                rows.append(tele_row(i, i - 200, t - 0.2))
            op.step(t, (0, 0, z0 - v * t), (0, 0, -v), rows)
            k += 1
        assert abs(op.state["delay_est_s"] - 0.2) < 1e-6
        shifts.append(op.state["sigma_m"])
    expected = 0.2 * (0.2 + 0.05 + 0.005)  # v (T̂d + Δt + margin)
    assert math.isclose(shifts[0], expected, rel_tol=1e-3)
    assert math.isclose(shifts[1], expected, rel_tol=1e-3)
