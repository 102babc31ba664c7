"""The TOP runtime's tick kernel (``rt.toptick``) against the station and world it inlines:
the same numbers as ``TopStation.step`` + ``RemoteWorld`` tick for tick, and the runtime's
checks (sensor fault stop, force limit, arm flags outside a window, rows of other types,
outgoing rows with NaN) on the path other robot back-ends take."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.core.messages import Command
from mdteleop.rt import toptick as TT
from mdteleop.sim import runner as R
from mdteleop.sim.sides import RemoteWorld
from mdteleop.stations import top as TOPS

NO_ROWS = np.zeros((0, M.MSG_LEN))


def _command(seq: int, t_s: float, x, arm: bool = False) -> np.ndarray:
    row = Command(seq, t_s, x, (0.0, 0.0, -0.05), (0.0, 0.0, 0.0)).to_row()
    row[M.C_ARM] = 1.0 if arm else 0.0
    return row[None, :]


def _pair(sc: Scenario):
    pr = R.build_params(sc)
    out = []
    for _ in range(2):
        world = RemoteWorld(sc, np.random.default_rng(np.random.SeedSequence(7)))
        station = TOPS.TopStation(pr["top"].copy(), world.geom)
        station.st[0]["status"] = TOPS.TOP_STOPPED
        station.st[0]["armed"] = 0
        out.append((world, station))
    return out, pr["start"]


def test_the_kernel_is_the_station_and_the_world_tick_for_tick():
    sc = Scenario.model_validate({"rate_hz": 1000.0, "world": {"fps": 250}})
    ((w_ref, s_ref), (w_k, s_k)), start = _pair(sc)
    h, io, trace = TT.top_tick_handle(s_k, w_k)
    sent_ref, sent_k, frames = [], [], 0
    for k in range(1500):  # arm, then press down into the object: contact, plane, stiffness, video
        t = k * sc.dt_s
        x = (start[0], start[1], start[2] - 0.11 * min(1.0, k / 1000))  # the surface is at z = 0
        rows = _command(k + 1, t, x, arm=k == 5)
        xs, vs, fm, ranges, frame = w_ref.sense(k)
        frames += frame is not None
        f, out = s_ref.step(t, xs, vs, fm, rows, ranges=ranges, frame=frame)
        w_ref.actuate(f)
        n_out, flags = TT.top_tick_sim(h, rows, True, True, k % 4 == 0, t, k, 0)
        sent_ref.append(out[:, :M.V_T_WALL])  # the kernel also stamps the wall-clock capture time
        sent_k.append(s_k.outbox[:n_out, :M.V_T_WALL].copy())
        assert flags & TT.FLAG_FAULT == 0
        assert (io[TT.IO_FX], io[TT.IO_FY], io[TT.IO_FZ]) == f
        if k % 4 == 0:
            assert trace[0] == t and trace[1] == s_ref.st[0]["status"] and trace[6:9].tolist() == list(xs)
    assert s_ref.st.tobytes() == s_k.st.tobytes()
    assert w_ref.w_st.tobytes() == w_k.w_st.tobytes()
    assert np.array_equal(s_ref.cells, s_k.cells) and np.array_equal(s_ref.rls, s_k.rls)
    assert all(np.array_equal(a, b) for a, b in zip(sent_ref, sent_k))
    # the run did what it should have: armed, in contact with a stiffness sent, frames forwarded
    st = s_k.st[0]
    assert st["status"] == TOPS.TOP_RUNNING and st["in_contact"] == 1 and frames > 100
    assert s_k.cells[:, TOPS.CELL_MEASURED].any()


@pytest.fixture
def ext():
    sc = Scenario()
    pr = R.build_params(sc)
    station = TOPS.TopStation(pr["top"].copy(), np.array([[0.0, 0.0, 0.0, 0.0, 0.0, -1.0]]))
    h, io, trace = TT.top_tick_handle(station)
    return station, h, io, pr["start"]


def _tick_ext(h, station, rows, t, x, v=(0.0, 0.0, 0.0), f=(0.0, 0.0, 0.0), arm_ok=True, check=True):
    return TT.top_tick_ext(h, rows, True, arm_ok, check, False, t, *x, *v, *f, station._no_ranges, station._no_frame, False, 0)


def test_a_non_finite_reading_stops_the_robot_with_zero_force(ext):
    station, h, io, start = ext
    station.st[0]["status"] = TOPS.TOP_RUNNING
    n, flags = _tick_ext(h, station, _command(1, 0.0, (0.0, 0.0, -1.0)), 0.0, start)
    assert flags & TT.FLAG_FAULT == 0 and math.hypot(io[0], io[1], io[2]) > 0.0
    n, flags = _tick_ext(h, station, _command(2, 0.001, (0.0, 0.0, -1.0)), 0.001, (start[0], math.nan, start[2]))
    assert flags & TT.FLAG_FAULT and flags & TT.FLAG_STATUS and io[TT.IO_PREV_STATUS] == TOPS.TOP_RUNNING
    assert station.st[0]["status"] == TOPS.TOP_STOPPED and (io[0], io[1], io[2]) == (0.0, 0.0, 0.0)
    # the telemetry row carries the NaN position: dropped, counted, never in the outbox's first n rows
    assert io[TT.IO_NON_FINITE] >= 1 and flags & TT.FLAG_COUNTS
    assert np.all(np.isfinite(station.outbox[:n]))
    # a stale robot's readings are the runtime's to judge: no fault from the kernel then
    _, flags = _tick_ext(h, station, NO_ROWS, 0.002, (math.nan,) * 3, check=False)
    assert flags & TT.FLAG_FAULT == 0


def test_the_force_is_limited_to_f_max(ext):
    station, h, io, start = ext
    station.st[0]["status"] = TOPS.TOP_RUNNING
    station.p[0]["f_max_n"] = 0.5
    _tick_ext(h, station, _command(1, 0.0, (0.0, 0.0, -5.0)), 0.0, start, v=(3.0, 0.0, 0.0))
    assert math.hypot(io[0], io[1], io[2]) == pytest.approx(0.5, rel=1e-12)


def test_arm_flags_outside_a_window_are_cleared_and_other_rows_dropped(ext):
    station, h, io, start = ext
    station.st[0]["status"] = TOPS.TOP_STOPPED
    other = np.zeros((1, M.MSG_LEN))
    other[0, M.F_TYPE] = M.MSG_TELEMETRY
    rows = np.concatenate([_command(1, 0.0, start, arm=True), other])
    _, flags = _tick_ext(h, station, rows, 0.0, start, arm_ok=False)
    assert station.st[0]["status"] == TOPS.TOP_STOPPED and station.st[0]["cmd_seq"] == 1.0
    assert io[TT.IO_ARM_IGNORED] == 1 and io[TT.IO_UNEXPECTED] == 1 and flags & TT.FLAG_COUNTS
    assert rows[0, M.C_ARM] == 1.0  # the received rows are not changed (they are logged as received)
    _, flags = _tick_ext(h, station, _command(2, 0.001, start, arm=True), 0.001, start, arm_ok=True)
    assert station.st[0]["status"] == TOPS.TOP_RUNNING and flags & TT.FLAG_STATUS
    assert io[TT.IO_ARM_IGNORED] == 0 and flags & TT.FLAG_COUNTS == 0
