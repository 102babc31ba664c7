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
from dataclasses import dataclass, field

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.sim import operator as O
from mdteleop.sim import runner as R
from mdteleop.sim.metrics import compute_metrics
from mdteleop.stations import op as OPS
from mdteleop.stations import top as TOPS

_OP_IDX = {n: i for i, n in enumerate(OPS.OP_STATE.names)}


def _i(name: str) -> int:
    return _OP_IDX[name]


class OpRecorder:
    """Grows an (n, ``R.N_REC``) array of per-tick rows in the simulator's layout.

    :meth:`add` takes the OP state record as a tuple (``op.st[0].item()``, one cheap
    call) plus the device reading, the force sent to the device and, for the simulated
    operator, its state tuple.
    """

    I_XS = (_i("xs_x"), _i("xs_y"), _i("xs_z"))
    I_VX = (_i("video_x"), _i("video_y"), _i("video_z"))
    I_FE, I_SIGMA, I_D, I_K, I_PEN, I_JUMP = _i("fe_n"), _i("sigma_m"), _i("d_m"), _i("k_n_per_m"), _i("pen_m"), _i("jump_n")
    I_VCONTACT, I_DELAY, I_ENERGY = _i("video_contact"), _i("delay_est_s"), _i("energy_j")
    I_VSEQ, I_VCAP, I_LINK = _i("video_seq"), _i("video_t_capture_s"), _i("link_gain")
    I_STATUS, I_VDEPTH = _i("top_status"), _i("video_depth_m")

    def __init__(self, chunk_rows: int = 8192) -> None:
        self._chunk = int(chunk_rows)
        self._done: list[np.ndarray] = []
        self._cur = np.zeros((self._chunk, R.N_REC))
        self._n = 0
        self._prev_t: float | None = None
        self._prev_f = (0.0, 0.0, 0.0)

    def __len__(self) -> int:
        return sum(len(c) for c in self._done) + self._n

    def add(self, t_s: float, x_m, v_m, f_n, s: tuple, operator: np.void | None = None) -> None:
        """Record one tick at trial time ``t_s`` [s]."""
        if self._n == self._chunk:
            self._done.append(self._cur)
            self._cur = np.zeros((self._chunk, R.N_REC))
            self._n = 0
        # the row is built as a Python list and stored with one numpy call: ~40 item
        # assignments into a numpy row cost ~15 µs per tick, the list ~3 µs
        r = [math.nan] * R.N_REC
        r[R.R_T] = t_s
        r[R.R_XM], r[R.R_XM + 1], r[R.R_XM + 2] = x_m[0], x_m[1], x_m[2]
        r[R.R_VM], r[R.R_VM + 1], r[R.R_VM + 2] = v_m[0], v_m[1], v_m[2]
        fx, fy, fz = f_n
        r[R.R_FM], r[R.R_FM + 1], r[R.R_FM + 2] = fx, fy, fz
        r[R.R_FM_NORM] = math.sqrt(fx * fx + fy * fy + fz * fz)
        r[R.R_FM_RATE] = 0.0
        if self._prev_t is not None and t_s > self._prev_t:
            px, py, pz = self._prev_f
            r[R.R_FM_RATE] = math.sqrt((fx - px) ** 2 + (fy - py) ** 2 + (fz - pz) ** 2) / (t_s - self._prev_t)
        self._prev_t, self._prev_f = t_s, (fx, fy, fz)
        a, b, c = self.I_XS
        r[R.R_XS], r[R.R_XS + 1], r[R.R_XS + 2] = s[a], s[b], s[c]
        # R_FE (the contact force vector) and R_TOP_CONTACT, R_K_EST: not seen at the OP (NaN)
        r[R.R_FE_NORM] = s[self.I_FE]
        r[R.R_FN_MEAS] = s[self.I_FE]
        r[R.R_SIGMA] = s[self.I_SIGMA]
        r[R.R_D_RENDER] = s[self.I_D] - s[self.I_SIGMA]
        r[R.R_K] = s[self.I_K]
        r[R.R_PEN] = s[self.I_PEN]
        r[R.R_JUMP] = s[self.I_JUMP]
        r[R.R_VCONTACT] = s[self.I_VCONTACT]
        a, b, c = self.I_VX
        r[R.R_VX], r[R.R_VX + 1], r[R.R_VX + 2] = s[a], s[b], s[c]
        r[R.R_DELAY] = s[self.I_DELAY]
        r[R.R_ENERGY] = s[self.I_ENERGY]
        if operator is not None:
            r[R.R_XH], r[R.R_XH + 1], r[R.R_XH + 2] = operator["xh_x"], operator["xh_y"], operator["xh_z"]
            r[R.R_PHASE] = operator["phase"]
        r[R.R_V_CAPTURE] = s[self.I_VCAP] if s[self.I_VSEQ] >= 0.0 else -1.0
        r[R.R_LINK] = s[self.I_LINK]
        r[R.R_TOP_STATUS] = s[self.I_STATUS]
        r[R.R_SLAVE_PEN] = s[self.I_VDEPTH]
        self._cur[self._n] = r
        self._n += 1

    def array(self) -> np.ndarray:
        """All rows so far, (n, ``R.N_REC``)."""
        return np.concatenate(self._done + [self._cur[: self._n]])


class StreamCounter:
    """Rows of one backward stream as the OP saw them.

    ``received`` rows verified and delivered; ``sent`` inferred from the sender's
    contiguous sequence numbers (last - first + 1 over the rows received: what the TOP
    sent while the OP was listening); ``lost`` = sent - received (never negative).
    Duplicates never get here (the replay window refuses them; they are counted as the
    endpoint's ``rejected_replay``).
    """

    __slots__ = ("received", "first", "last")

    def __init__(self) -> None:
        self.received = 0
        self.first = math.inf
        self.last = -math.inf

    def add(self, seq: float) -> None:
        self.received += 1
        if seq < self.first:
            self.first = seq
        if seq > self.last:
            self.last = seq

    def reset(self) -> None:
        """A new TOP session numbers its rows afresh."""
        self.__init__()

    def as_dict(self) -> dict:
        sent = int(self.last - self.first + 1) if self.received else 0
        return {"sent": sent, "received": self.received, "lost": max(0, sent - self.received), "duplicated": 0, "overflow": 0}


@dataclass
class LinkTally:
    """What the OP knows about the packets of the four streams (``metrics["packets"]`` keys).

    Commands: ``sent`` are the command rows handed to the socket; whether they arrived
    is known only to the TOP (its log's ``rx_commands``), so ``received``/``lost`` are
    None here.
    """

    commands_sent: int = 0
    telemetry: StreamCounter = field(default_factory=StreamCounter)
    model: StreamCounter = field(default_factory=StreamCounter)
    video: StreamCounter = field(default_factory=StreamCounter)

    def add_rows(self, rows: np.ndarray) -> None:
        # two plain-Python columns: indexing numpy rows one by one costs microseconds per tick
        for t, seq in zip(rows[:, M.F_TYPE].tolist(), rows[:, M.F_SEQ].tolist()):
            if t == M.MSG_TELEMETRY:
                self.telemetry.add(seq)
            elif t == M.MSG_STIFFNESS or t == M.MSG_PLANE:
                self.model.add(seq)
            elif t == M.MSG_VIDEO:
                self.video.add(seq)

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
    release).
    """

    def __init__(self, n_cells: int) -> None:
        self.cells = np.zeros((n_cells, TOPS.CELL_COLS))
        self._seq = np.full(n_cells, -1.0)

    def reset_sequences(self) -> None:
        self._seq[:] = -1.0

    def add_rows(self, rows: np.ndarray) -> None:
        if M.MSG_STIFFNESS not in rows[:, M.F_TYPE].tolist():
            return  # most ticks: telemetry only (no numpy row indexing)
        n = self.cells.shape[0]
        for r in rows:
            if int(r[M.F_TYPE]) != M.MSG_STIFFNESS:
                continue
            c = int(r[M.K_CELL])
            k = float(r[M.K_VALUE])
            if not (0 <= c < n and math.isfinite(k) and k > 0.0) or r[M.F_SEQ] <= self._seq[c]:
                continue
            self._seq[c] = r[M.F_SEQ]
            self.cells[c, TOPS.CELL_K_SENT] = k
            self.cells[c, TOPS.CELL_REL_STD] = r[M.K_REL_STD]
            if r[M.K_MEASURED] != 0.0:
                if self.cells[c, TOPS.CELL_MEASURED] == 0.0:
                    self.cells[c, TOPS.CELL_EST_TIME] = r[M.F_T_SEND] - r[M.K_T_CONTACT]
                    self.cells[c, TOPS.CELL_T_CONTACT] = r[M.K_T_CONTACT]
                self.cells[c, TOPS.CELL_MEASURED] = 1.0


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
