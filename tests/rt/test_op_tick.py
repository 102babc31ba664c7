"""The OP's compiled tick (``rt.optick.op_tick``) equals the tick made of the Python-callable
pieces it replaces: ``OpStation.step``, the force check, ``OperatorSide.step``, ``LinkTally``,
``ModelTracker`` and ``OpRecorder``, bit for bit, across recorder chunks; and its flags."""

from __future__ import annotations

import math

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.core.messages import Command, PlaneUpdate, StiffnessUpdate, Telemetry, VideoFrame
from mdteleop.core.rendering import limit_force
from mdteleop.rt import optick as T
from mdteleop.rt.trial import LinkTally, ModelTracker, OpRecorder
from mdteleop.sim import runner as R
from mdteleop.sim.sides import OperatorSide
from mdteleop.stations import op as OPS
from mdteleop.stations import top as TOPS


def _parts(sc: Scenario, chunk_rows: int):
    pr = R.build_params(sc)
    n_cells = int(pr["op"][0]["nu"] * pr["op"][0]["nv"])
    station = OPS.OpStation(pr["op"].copy(), np.asarray(sc.op.k_init_n_per_m, dtype=np.float64))
    side = OperatorSide(sc, np.random.default_rng(7))
    return station, side, LinkTally(), ModelTracker(n_cells), OpRecorder(chunk_rows=chunk_rows)


def _rows(k: int, t: float) -> np.ndarray:
    """What a TOP sends at tick ``k``: telemetry (one out of order), the model, video, and a COMMAND
    (a TOP never sends one: dropped)."""
    rows = [Telemetry(k + 1 if k != 30 else 3, t - 0.05, (0.0, 0.0, 0.1 - 1e-4 * k), (0.0, 0.0, 0.5), k, t - 0.1,
                      0.0, 0).to_row()]
    if k == 12:
        rows.append(PlaneUpdate(1, t, (0.0, 0.0, 1.0), 0.0, 0.0).to_row())
    if k in (40, 41, 90):
        rows.append(StiffnessUpdate(k, t, 0 if k < 90 else 1, 800.0 + k, 0.05, k != 40, t - 0.2).to_row())
    if k % 9 == 0:
        rows.append(VideoFrame(k, t, t - 0.01, (0.0, 0.0, 0.1), k > 50, 0.001, 0.0, k).to_row())
    if k == 20:
        rows.append(Command(5, t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).to_row())
    return np.stack(rows)


def test_compiled_tick_equals_the_python_pieces_tick_for_tick():
    sc = Scenario.model_validate({"rate_hz": 4000.0})
    dt, k_start = sc.dt_s, 10
    station_a, side_a, tally_a, model_a, rec_a = _parts(sc, 7)
    station_b, side_b, tally_b, model_b, rec_b = _parts(sc, 7)
    h, arrays = T.make_op_tick(station_b, side_b, tally_b, model_b, rec_b, float(sc.world.device_f_max_n))
    t0 = math.nan
    full = 0
    for k in range(200):
        t = k * dt
        rows = _rows(k, t)
        # the Python pieces, in the runtime's order
        kept = rows[rows[:, M.F_TYPE] != M.MSG_COMMAND]
        tally_a.add_rows(kept)
        model_a.add_rows(kept)
        x, v = side_a.reading()
        f, out_a = station_a.step(t, x, v, kept)
        f = limit_force(float(f[0]), float(f[1]), float(f[2]), side_a.w_p[0]["dev_f_max_n"])
        if k >= k_start:
            s = station_a.state
            side_a.step(t - k_start * dt, f, s["video_contact"] != 0, (s["video_x"], s["video_y"], s["video_z"]))
            rec_a.add(t - k_start * dt, x, v, f, station_a.st, side_a.o_st[0])
        # the compiled tick: the trial starts at k_start (the TOP reports running throughout)
        flags = T.IN_SIM | T.IN_LOG | (T.IN_MAY_START if k == k_start else 0) | (T.IN_RECORD if k > k_start else 0)
        r = T.op_tick(h, rows, t, t0, flags, 0)
        res = r >> T.RES_SHIFT
        if k == k_start:
            assert res & T.RES_STARTED and arrays.out[T.OUT_T0] == t
            t0 = t
        else:
            assert not res & T.RES_STARTED
        assert bool(res & T.RES_MODEL_ROWS) == (k in (12, 40, 41, 90))
        if res & T.RES_REC_FULL:
            full += 1
            rec_b.rotate()
            T.set_recorder_chunk(h, rec_b.words, rec_b.inputs)
        n_out = r & 0xFF
        assert n_out == len(out_a) == 1
        np.testing.assert_array_equal(station_b.outbox[:n_out], out_a)
        assert tuple(arrays.out[T.OUT_FX:T.OUT_FZ + 1]) == f
        assert arrays.trace[T.N_TRACE - 3] == station_a.state["top_status"]
        assert station_b.st.tobytes() == station_a.st.tobytes()
        assert side_b.w_st.tobytes() == side_a.w_st.tobytes() and side_b.o_st.tobytes() == side_a.o_st.tobytes()
    assert full >= 25  # 190 recorded rows in chunks of 7
    np.testing.assert_array_equal(rec_b.array(), rec_a.array())
    np.testing.assert_array_equal(tally_b.counters, tally_a.counters)
    assert tally_b.as_dict() == tally_a.as_dict() and tally_b.telemetry.received == 200
    np.testing.assert_array_equal(model_b.cells, model_a.cells)
    assert model_b.cells[0, TOPS.CELL_K_SENT] == 841.0  # the newest update of cell 0 applied
    assert station_b.st[0]["rx_stale"] == station_a.st[0]["rx_stale"] == 1  # the out-of-order telemetry


def test_a_non_finite_reading_of_a_real_device_renders_zero_force_and_sends_nothing():
    sc = Scenario()
    station, side, tally, model, rec = _parts(sc, 16)
    h, arrays = T.make_op_tick(station, side, tally, model, rec, float(sc.world.device_f_max_n))
    arrays.xin[:] = (0.0, 0.0, 0.1, 0.0, 0.0, 0.0)
    r = T.op_tick(h, np.zeros((0, M.MSG_LEN)), 0.0, math.nan, 0, 0)
    assert r & 0xFF == 1 and r >> T.RES_SHIFT & T.RES_WATCH  # the first tick is supervised
    arrays.xin[2] = math.nan
    r = T.op_tick(h, np.zeros((0, M.MSG_LEN)), 0.001, math.nan, 0, 0)
    res = r >> T.RES_SHIFT
    assert r & 0xFF == 0 and res & T.RES_FAULT and res & T.RES_BAD_ROWS
    assert arrays.ctr[T.CTR_BAD_ROWS] == 1 and tuple(arrays.out[:3]) == (0.0, 0.0, 0.0)
    assert not res & T.RES_WATCH  # nothing of the link changed
    assert side.w_st.tobytes() == OperatorSide(sc, np.random.default_rng(7)).w_st.tobytes()  # a real device: not stepped


def test_rows_beyond_the_inbox_are_counted_not_applied_and_still_tallied():
    sc = Scenario()
    station, side, tally, model, rec = _parts(sc, 16)
    h, arrays = T.make_op_tick(station, side, tally, model, rec, float(sc.world.device_f_max_n))
    cap = station.inbox.shape[0]
    rows = np.stack([Telemetry(i + 1, 0.0, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0), -1, 0.0, 0.0, 0).to_row()
                     for i in range(cap + 44)])
    T.op_tick(h, rows, 0.0, math.nan, T.IN_SIM, 0)
    assert arrays.ctr[T.CTR_INBOX_DROPPED] == 44
    assert station.st[0]["rx_telemetry"] == cap and station.st[0]["tele_seq"] == cap  # the inbox's rows applied
    assert tally.telemetry.received == cap + 44 and tally.telemetry.last == cap + 44  # what arrived, all of it
