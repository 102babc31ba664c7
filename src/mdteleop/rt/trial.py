"""Metrics of a networked trial, computed at the OP from what the OP knows.

The simulator records every quantity of both sides per tick (``sim.runner`` ``R_*``
columns) and ``sim.metrics.compute_metrics`` turns that into the metrics of SPEC §6. The
networked OP records the same columns from its own state and what arrives from the TOP:

* its own quantities exactly (master position and velocity, rendered force, shift,
  rendered stiffness, model jump, energy, the displayed video frame, delay estimate);
* the slave position and the contact force from TELEMETRY (delayed by T_b, and the
  force as the TOP's sensor measured it: ``peak_contact_force_n`` is the peak of the
  *measured* force norm, sensor noise included);
* stiffness estimates and estimation times from the STIFFNESS updates received (the
  TOP's value as last received, and release time - contact onset of the first measured
  update received, both on the TOP clock).

Columns nobody at the OP knows (the TOP's running estimate, its contact flag, the
contact force vector) are NaN. ``compute_metrics`` then gives the same keys as
``mdteleop simulate``; the packet counters differ in what can be known: see
:class:`StreamCounter`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mdteleop.config import Scenario
from mdteleop.rt.optick import (
    TALLY_FIRST,
    TALLY_LAST,
    TALLY_MODEL,
    TALLY_RECEIVED,
    TALLY_TELEMETRY,
    TALLY_VIDEO,
    new_tally,
    record_row,
    tally_row,
    track_model_row,
)
from mdteleop.sim import operator as O
from mdteleop.sim import runner as R
from mdteleop.sim.metrics import compute_metrics
from mdteleop.stations import op as OPS
from mdteleop.stations import top as TOPS

_OP_IDX = {n: i for i, n in enumerate(OPS.OP_STATE.names)}


def _i(name: str) -> int:
    return _OP_IDX[name]


class OpRecorder:
    """Records the OP's per-tick quantities and gives them as an (n, ``R.N_REC``) array in the
    simulator's layout (:meth:`array`).

    :meth:`add` runs in the control loop, so it only copies: the station record's words of
    the fields the layout needs (one ``take`` from an int64 view of the record, no
    per-field conversion) and the tick's inputs (trial time, device reading, rendered force,
    simulated operator) into preallocated chunks of ``chunk_rows`` rows. The layout, the
    norms and the force rate are computed once for the whole trial in :meth:`array`.
    Building the layout row per tick cost ~8 µs at 4 kHz; the copies cost ~2 µs.
    """

    # the station record's fields the layout needs, in this order (their raw 8-byte words)
    STATE_FIELDS = ("xs_x", "xs_y", "xs_z", "fe_n", "sigma_m", "d_m", "k_n_per_m", "pen_m", "jump_n", "video_contact",
                    "video_x", "video_y", "video_z", "delay_est_s", "energy_j", "video_seq", "video_t_capture_s",
                    "link_gain", "top_status", "video_depth_m")
    # the tick's inputs: trial time, master position and velocity, rendered force, operator hand and phase
    N_IN = 14

    def __init__(self, chunk_rows: int = 8192) -> None:
        if not 1 <= chunk_rows <= 1 << 20:
            raise ValueError(f"chunk_rows={chunk_rows} not in 1..{1 << 20}")
        dt = OPS.OP_STATE
        if any(dt.fields[n][0].itemsize != 8 for n in dt.names) or dt.itemsize != 8 * len(dt.names):
            raise TypeError("the OP state record must consist of 8-byte fields without padding")
        self._idx = np.array([_i(n) for n in self.STATE_FIELDS], dtype=np.intp)
        self._chunk = int(chunk_rows)
        self._done: list[tuple[np.ndarray, np.ndarray]] = []
        self._state: np.ndarray | None = None
        self._state_words = np.zeros(0, dtype=np.int64)
        self.fill = np.zeros(1, dtype=np.int64)  # rows of the current chunk (shared with the compiled OP tick)
        self._new_chunk()

    def _new_chunk(self) -> None:
        self.words = np.zeros((self._chunk, len(self.STATE_FIELDS)), dtype=np.int64)
        self.inputs = np.zeros((self._chunk, self.N_IN))
        self.fill[0] = 0

    def rotate(self) -> None:
        """Keep the current chunk and start a new one (when it is full; the compiled OP tick
        writes into :attr:`words` and :attr:`inputs` at :attr:`fill` and says so)."""
        self._done.append((self.words, self.inputs))
        self._new_chunk()

    @property
    def state_index(self) -> np.ndarray:
        """Word indices in the OP state record of :attr:`STATE_FIELDS`."""
        return self._idx

    def __len__(self) -> int:
        return sum(len(w) for w, _ in self._done) + int(self.fill[0])

    def add(self, t_s: float, x_m, v_m, f_n, state: np.ndarray, operator: np.void | None = None) -> None:
        """Record one tick at trial time ``t_s`` [s]: device position ``x_m`` [m] and velocity
        ``v_m`` [m/s], rendered force ``f_n`` [N], the station's state ``state`` (its (1,)
        ``OP_STATE`` array) and the simulated operator's state record (None: a real device)."""
        if state is not self._state:  # the station keeps its state array: its word view is made once
            self._state, self._state_words = state, state.view(np.int64)
        if operator is None:
            xh0 = xh1 = xh2 = ph = math.nan
        else:
            xh0, xh1, xh2, ph = operator["xh_x"], operator["xh_y"], operator["xh_z"], operator["phase"]
        record_row(self.words, self.inputs, int(self.fill[0]), self._state_words, self._idx, float(t_s),
                   float(x_m[0]), float(x_m[1]), float(x_m[2]), float(v_m[0]), float(v_m[1]), float(v_m[2]),
                   float(f_n[0]), float(f_n[1]), float(f_n[2]), float(xh0), float(xh1), float(xh2), float(ph))
        self.fill[0] += 1
        if self.fill[0] == self._chunk:
            self.rotate()

    def array(self) -> np.ndarray:
        """All rows so far, (n, ``R.N_REC``); the columns the OP cannot know are NaN."""
        n = int(self.fill[0])
        words = np.concatenate([w for w, _ in self._done] + [self.words[:n]])
        inp = np.concatenate([i for _, i in self._done] + [self.inputs[:n]])
        st = {}
        for j, name in enumerate(self.STATE_FIELDS):
            col = np.ascontiguousarray(words[:, j])
            st[name] = col.view(np.float64) if OPS.OP_STATE.fields[name][0].kind == "f" else col.astype(np.float64)
        rec = np.full((len(inp), R.N_REC), math.nan)
        t = inp[:, 0]
        rec[:, R.R_T] = t
        rec[:, R.R_XM : R.R_XM + 3] = inp[:, 1:4]
        rec[:, R.R_VM : R.R_VM + 3] = inp[:, 4:7]
        fx, fy, fz = inp[:, 7], inp[:, 8], inp[:, 9]
        rec[:, R.R_FM : R.R_FM + 3] = inp[:, 7:10]
        rec[:, R.R_FM_NORM] = np.sqrt(fx * fx + fy * fy + fz * fz)
        # backward difference of the rendered force; 0 at the first row and where time did not advance
        rate = np.zeros(len(t))
        if len(t) > 1:
            dt = np.diff(t)
            dx, dy, dz = np.diff(fx), np.diff(fy), np.diff(fz)
            ok = dt > 0
            rate[1:][ok] = np.sqrt(dx * dx + dy * dy + dz * dz)[ok] / dt[ok]
        rec[:, R.R_FM_RATE] = rate
        rec[:, R.R_XS], rec[:, R.R_XS + 1], rec[:, R.R_XS + 2] = st["xs_x"], st["xs_y"], st["xs_z"]
        # R_FE (the contact force vector), R_TOP_CONTACT and R_K_EST are not seen at the OP (NaN)
        rec[:, R.R_FE_NORM] = st["fe_n"]
        rec[:, R.R_FN_MEAS] = st["fe_n"]
        rec[:, R.R_SIGMA] = st["sigma_m"]
        rec[:, R.R_D_RENDER] = st["d_m"] - st["sigma_m"]
        rec[:, R.R_K] = st["k_n_per_m"]
        rec[:, R.R_PEN] = st["pen_m"]
        rec[:, R.R_JUMP] = st["jump_n"]
        rec[:, R.R_VCONTACT] = st["video_contact"]
        rec[:, R.R_VX], rec[:, R.R_VX + 1], rec[:, R.R_VX + 2] = st["video_x"], st["video_y"], st["video_z"]
        rec[:, R.R_DELAY] = st["delay_est_s"]
        rec[:, R.R_ENERGY] = st["energy_j"]
        rec[:, R.R_XH : R.R_XH + 3] = inp[:, 10:13]
        rec[:, R.R_PHASE] = inp[:, 13]
        rec[:, R.R_V_CAPTURE] = np.where(st["video_seq"] >= 0.0, st["video_t_capture_s"], -1.0)
        rec[:, R.R_LINK] = st["link_gain"]
        rec[:, R.R_TOP_STATUS] = st["top_status"]
        rec[:, R.R_SLAVE_PEN] = st["video_depth_m"]
        return rec


class StreamCounter:
    """Rows of one backward stream as the OP saw them: a view of one row of a
    :class:`LinkTally`'s counters (``rt.optick`` ``TALLY_*`` columns).

    ``received`` rows verified and delivered; ``sent`` inferred from the sender's
    contiguous sequence numbers (last - first + 1 over the rows received: what the TOP
    sent while the OP was listening); ``lost`` = sent - received (never negative).
    Duplicates never get here (the replay window refuses them; they are counted as the
    endpoint's ``rejected_replay``).
    """

    __slots__ = ("_c",)

    def __init__(self, counters: np.ndarray) -> None:
        self._c = counters

    @property
    def received(self) -> int:
        return int(self._c[TALLY_RECEIVED])

    @property
    def first(self) -> float:
        return float(self._c[TALLY_FIRST])

    @property
    def last(self) -> float:
        return float(self._c[TALLY_LAST])

    def reset(self) -> None:
        """A new TOP session numbers its rows afresh."""
        self._c[:] = new_tally()[0]

    def as_dict(self) -> dict:
        sent = int(self.last - self.first + 1) if self.received else 0
        return {"sent": sent, "received": self.received, "lost": max(0, sent - self.received), "duplicated": 0, "overflow": 0}


class LinkTally:
    """What the OP knows about the packets of the four streams (``metrics["packets"]`` keys).

    Commands: ``sent`` are the command rows handed to the socket; whether they arrived
    is known only to the TOP (its log's ``rx_commands``), so ``received``/``lost`` are
    None here. The backward streams' counters are the (3, 3) array :attr:`counters`, which
    the compiled OP tick (``rt.optick.op_tick``) counts into with the same ``tally_row``.
    """

    def __init__(self) -> None:
        self.commands_sent = 0
        self.counters = new_tally()
        self.telemetry = StreamCounter(self.counters[TALLY_TELEMETRY])
        self.model = StreamCounter(self.counters[TALLY_MODEL])
        self.video = StreamCounter(self.counters[TALLY_VIDEO])

    def add_rows(self, rows: np.ndarray) -> None:
        """Count received rows (COMMAND rows and unknown types are not counted)."""
        for r in np.asarray(rows, dtype=np.float64):
            tally_row(self.counters, r)

    def reset_backward(self) -> None:
        for c in (self.telemetry, self.model, self.video):
            c.reset()

    def as_dict(self) -> dict:
        return {
            "commands": {"sent": self.commands_sent, "received": None, "lost": None, "duplicated": None, "overflow": 0},
            "telemetry": self.telemetry.as_dict(),
            "model": self.model.as_dict(),
            "video": self.video.as_dict(),
        }


class ModelTracker:
    """Per map cell, the TOP's stiffness as received: the ``stations.top`` CELL_* layout.

    CELL_K_SENT the newest value (by sequence number), CELL_MEASURED 1 once a measured
    value arrived, CELL_EST_TIME the first measured update's send time minus its contact
    onset [s] (the TOP's measuring time when that update was the first send of the
    release). The compiled OP tick applies rows with the same ``track_model_row``.
    """

    def __init__(self, n_cells: int) -> None:
        self.cells = np.zeros((n_cells, TOPS.CELL_COLS))
        self.seq = np.full(n_cells, -1.0)

    def reset_sequences(self) -> None:
        self.seq[:] = -1.0

    def add_rows(self, rows: np.ndarray) -> None:
        """Apply the STIFFNESS rows among ``rows``."""
        for r in np.asarray(rows, dtype=np.float64):
            track_model_row(self.cells, self.seq, r)


@dataclass
class NetTrial:
    """The duck-typed trial result ``sim.metrics.compute_metrics`` reads."""

    scenario: Scenario
    touches: np.ndarray
    true_k: np.ndarray
    packets: dict
    top_cells: np.ndarray
    operator_done_s: float


def trial_metrics(sc: Scenario, rec: np.ndarray, *, touches: np.ndarray | None, packets: dict, top_cells: np.ndarray,
                  operator_done_s: float) -> dict:
    """The metrics of SPEC §6 (the keys of ``mdteleop simulate --json``) for a networked trial.

    ``touches`` the simulated operator's per-touch results (None for a real device: no
    touches known); ``rec`` rows in the ``R_*`` layout from :class:`OpRecorder`.
    """
    if touches is None:
        touches = np.zeros((0, O.TR_COLS))
        true_k = np.zeros(0)
    else:
        targets, _ = R.task_geometry(sc)
        true_k = R.true_stiffness(sc, targets)
    trial = NetTrial(sc, touches, true_k, packets, top_cells, operator_done_s)
    return compute_metrics(trial, rec)
