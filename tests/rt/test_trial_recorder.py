"""The OP's trial recorder: what it copies per tick comes out in the simulator's layout."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mdteleop.rt.trial import OpRecorder
from mdteleop.sim import operator as O
from mdteleop.sim import runner as R
from mdteleop.stations import op as OPS


def _layout_row(t, x, v, f, s, op, prev):
    """The R_* row of one tick written out field by field (the test's oracle); ``prev`` the
    previous tick's (t, f) or None."""
    r = np.full(R.N_REC, math.nan)
    r[R.R_T] = t
    r[R.R_XM : R.R_XM + 3] = x
    r[R.R_VM : R.R_VM + 3] = v
    r[R.R_FM : R.R_FM + 3] = f
    r[R.R_FM_NORM] = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    r[R.R_FM_RATE] = 0.0
    if prev is not None and t > prev[0]:
        d = [f[i] - prev[1][i] for i in range(3)]
        r[R.R_FM_RATE] = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) / (t - prev[0])
    r[R.R_XS : R.R_XS + 3] = (s["xs_x"], s["xs_y"], s["xs_z"])
    r[R.R_FE_NORM] = r[R.R_FN_MEAS] = s["fe_n"]
    r[R.R_SIGMA] = s["sigma_m"]
    r[R.R_D_RENDER] = s["d_m"] - s["sigma_m"]
    r[R.R_K], r[R.R_PEN], r[R.R_JUMP] = s["k_n_per_m"], s["pen_m"], s["jump_n"]
    r[R.R_VCONTACT] = s["video_contact"]
    r[R.R_VX : R.R_VX + 3] = (s["video_x"], s["video_y"], s["video_z"])
    r[R.R_DELAY], r[R.R_ENERGY] = s["delay_est_s"], s["energy_j"]
    if op is not None:
        r[R.R_XH : R.R_XH + 3] = (op["xh_x"], op["xh_y"], op["xh_z"])
        r[R.R_PHASE] = op["phase"]
    r[R.R_V_CAPTURE] = s["video_t_capture_s"] if s["video_seq"] >= 0 else -1.0
    r[R.R_LINK], r[R.R_TOP_STATUS], r[R.R_SLAVE_PEN] = s["link_gain"], s["top_status"], s["video_depth_m"]
    return r


@pytest.mark.parametrize("with_operator", [True, False])
def test_recorded_rows_equal_the_layout_of_each_tick_across_chunks(with_operator):
    rng = np.random.default_rng(3)
    rec = OpRecorder(chunk_rows=7)  # several chunks: the force rate must span their borders
    st = np.zeros(1, OPS.OP_STATE)
    op = np.zeros(1, O.OPERATOR_STATE)[0] if with_operator else None
    expected, prev = [], None
    times = [0.0, 0.00025, 0.0005, 0.0005, 0.001] + [0.001 + 0.00025 * k for k in range(1, 20)]  # one repeated time
    for k, t in enumerate(times):
        for name in OPS.OP_STATE.names:
            st[0][name] = rng.integers(-1, 3) if OPS.OP_STATE.fields[name][0].kind == "i" else rng.normal()
        st[0]["video_seq"] = -1.0 if k % 5 == 0 else float(k)
        if op is not None:
            op["xh_x"], op["xh_y"], op["xh_z"], op["phase"] = rng.normal(), rng.normal(), rng.normal(), k % 3
        x, v, f = tuple(rng.normal(size=3)), tuple(rng.normal(size=3)), tuple(rng.normal(size=3))
        rec.add(t, x, v, f, st, op)
        expected.append(_layout_row(t, x, v, f, st[0], op, prev))
        prev = (t, f)
    got = rec.array()
    assert len(rec) == len(times)
    assert got.shape == (len(times), R.N_REC)
    np.testing.assert_array_equal(got, np.array(expected))  # NaN where the OP cannot know the value
    assert np.isnan(got[:, R.R_K_EST]).all() and np.isnan(got[:, R.R_TOP_CONTACT]).all()
    assert got[3, R.R_FM_RATE] == 0.0  # time did not advance
    assert got[7, R.R_FM_RATE] > 0.0  # the first row of the second chunk differs from the last of the first


def test_an_empty_recorder_gives_no_rows_and_the_chunk_size_is_bounded():
    assert OpRecorder().array().shape == (0, R.N_REC)
    with pytest.raises(ValueError, match="chunk_rows=0"):
        OpRecorder(chunk_rows=0)
