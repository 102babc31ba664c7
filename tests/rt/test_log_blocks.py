"""The runtimes' log entries written by their compiled ticks into a log block (``net.mcaplog.LogBlock``):
OP and TOP over loopback with their process loggers, every logged tick's records in the files,
with the phase the OP had after the tick and the TOP's received commands as they arrived."""

from __future__ import annotations

import os
import time

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.net.mcaplog import ProcessLogger, read_mcap, read_rows
from mdteleop.rt import op as OPR
from mdteleop.rt.common import Reporter
from mdteleop.rt.op import OpRuntime
from mdteleop.rt.top import TopRuntime

KEY = bytes(range(32))
EVERY = 1  # 1 kHz control and log topics: the ticks in which the phase changes are logged ticks


def test_every_logged_tick_is_in_the_files_with_the_phase_after_the_tick(tmp_path):
    sc = Scenario.model_validate({"max_duration_s": 0.6})
    quiet = open(os.devnull, "w")  # noqa: SIM115
    logs = [ProcessLogger(tmp_path / "top.mcap", station="top"), ProcessLogger(tmp_path / "op.mcap", station="op")]
    top = TopRuntime(sc, KEY, "127.0.0.1:0", log=logs[0], log_rate_hz=1000.0, reporter=Reporter("top", logs[0], stream=quiet))
    op = OpRuntime(sc, KEY, top.address, log=logs[1], log_rate_hz=1000.0, reporter=Reporter("op", logs[1], stream=quiet))
    phases: dict[int, int] = {}
    sent_rows: list[np.ndarray] = []
    orig_send = top.link.send_rows

    def send_rows(rows):
        sent_rows.append((k, rows.copy()))
        return orig_send(rows)

    top.link.send_rows = send_rows
    try:
        for k in range(3000):
            t = k * sc.dt_s
            top.tick(t, k)
            keep = op.tick(t, k)
            phases[k] = op.phase
            time.sleep(0.0002)
            if not keep:
                break
        assert op.phase == OPR.PH_DONE and k > 600
    finally:
        op.close()
        top.close()
        for lg in logs:
            lg.close()
    assert all(lg.dropped == 0 for lg in logs)
    decim = [j for j in range(k + 1) if j % EVERY == 0]
    o = read_mcap(tmp_path / "op.mcap")
    tr = o["/op/trace"]
    np.testing.assert_allclose([r["t_station_s"] for r in tr], [j * sc.dt_s for j in decim], rtol=1e-9)  # %.10g
    assert [r["phase"] for r in tr] == [phases[j] for j in decim]  # the phase after the tick, also where it changed
    # the phase changes in the ticks in which the trial starts and ends
    assert [phases[j] for j in decim][-1] == OPR.PH_DONE and OPR.PH_RUNNING in [r["phase"] for r in tr]
    tp = read_mcap(tmp_path / "top.mcap")
    np.testing.assert_allclose([r["t_s"] for r in tp["/top/trace"]], [j * sc.dt_s for j in decim], rtol=1e-9)
    # the TOP's rows: every row it sent on a logged tick, model updates on any tick, as sent (and the
    # telemetry of its first ticks, before the link was established: logged, not sent)
    want = [r for j, rows in sent_rows for r in rows
            if j % EVERY == 0 or r[M.F_TYPE] in (M.MSG_STIFFNESS, M.MSG_PLANE)]
    got = {typ: read_rows(tmp_path / "top.mcap", topic) for typ, topic in
           ((M.MSG_TELEMETRY, "/top/telemetry"), (M.MSG_STIFFNESS, "/model/stiffness"), (M.MSG_PLANE, "/model/plane"))}
    for typ, rows in got.items():
        ref = np.array([r for r in want if r[M.F_TYPE] == typ]).reshape(-1, M.MSG_LEN)
        assert 0 <= len(rows) - len(ref) <= (5 if typ == M.MSG_TELEMETRY else 0)
        np.testing.assert_array_equal(rows[len(rows) - len(ref):], ref)
    assert len(got[M.MSG_TELEMETRY]) > 100
    # the commands the TOP received: those of logged ticks and every one carrying the arm flag
    cmds = read_rows(tmp_path / "top.mcap", "/op/command")
    assert len(cmds) > 100 and np.all(np.diff(cmds[:, M.F_SEQ]) > 0) and (cmds[:, M.C_ARM] != 0).any()
    # the OP's received rows on logged ticks: the telemetry the TOP sent, a subset in order
    tele = read_rows(tmp_path / "op.mcap", "/top/telemetry")
    assert len(tele) > 100 and np.all(np.diff(tele[:, M.F_SEQ]) > 0)
