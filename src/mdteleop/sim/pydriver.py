"""A trial driven tick by tick from Python, with any remote world.

``run_trial_with_world(sc, world)`` runs the trial of ``runner.run_trial`` -- the same OP
and TOP station code (``OpStation``/``TopStation`` call ``op_step``/``top_step``), the same
simulated operator and device (``sides.OperatorSide``), the same seeded channels -- but
steps them from a Python loop, so that the remote world can be any object with the
interface of ``sides.RemoteWorld``:

* ``geom``: the distance-sensor rays, (n_sensors, 6) [m, unit vectors], world frame;
* ``sense(tick) -> (x_s, v_s, F_meas, ranges, frame or None)`` as ``RemoteWorld.sense``;
* ``actuate(force_n)``: apply the TOP's actuator force for one tick;
* ``w_st``: a ``world.WORLD_STATE`` record whose ``fe_*`` (contact force [N]) and
  ``pen_m`` (true penetration [m]) fields the recording reads after ``actuate``.

With the built-in ``RemoteWorld`` it reproduces the compiled loop exactly, tick for tick
and metric for metric (``tests/sim/test_reference_driver.py`` checks every recorded
column), so a trial in another world (``mdteleop.mujoco``) differs from ``simulate`` by
the world alone. The order within a tick is the compiled loop's (``runner`` module
docstring); the recorded columns are ``runner.R_*``.
"""

from __future__ import annotations

import math

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.sim import channel as C
from mdteleop.sim import runner as R
from mdteleop.sim.sides import OperatorSide
from mdteleop.stations.op import OpStation
from mdteleop.stations.top import TopStation

_CHANNEL_OF = {M.MSG_COMMAND: R.CH_CMD, M.MSG_TELEMETRY: R.CH_TELE, M.MSG_STIFFNESS: R.CH_MODEL,
               M.MSG_PLANE: R.CH_MODEL, M.MSG_VIDEO: R.CH_VIDEO}


def trial_rngs(sc: Scenario) -> list[np.random.Generator]:
    """The trial's six generators, as ``runner.run_trial`` spawns them: channels 0-3
    (commands, telemetry, model, video), the remote world's sensors (4), the operator (5)."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(sc.seed).spawn(6)]


def run_trial_with_world(sc: Scenario, world, rngs: list[np.random.Generator] | None = None,
                         record: bool = True) -> R.TrialResult:
    """Run one trial with ``world`` as the remote side; returns what ``runner.run_trial`` returns.

    ``world`` must have been made with ``rngs[4]`` (``trial_rngs``) as its sensor noise
    generator for the trial to be the compiled loop's; ``rngs`` default: ``trial_rngs(sc)``
    (then the world's own generator is whatever it was given).
    """
    from mdteleop.sim.metrics import compute_metrics

    rngs = trial_rngs(sc) if rngs is None else rngs
    pr = R.build_params(sc)
    dt = sc.dt_s
    n_ticks = int(round(sc.max_duration_s / dt))
    settle = int(round(0.2 / dt))
    op = OpStation(pr["op"], np.asarray(sc.op.k_init_n_per_m, dtype=np.float64),
                   max_delay_s=sc.network.round_trip_s + sc.top.measuring_time_s + sc.op.margin_s
                   + sc.op.video_extra_s + 0.5, max_inbox=512)
    top = TopStation(pr["top"], world.geom, max_inbox=512)
    top.cells[:] = R.top_cells(sc)  # a virtual scene's reported stiffnesses (runner.top_cells)
    human = OperatorSide(sc, rngs[5])
    chans = [C.ChannelBuffers(p) for p in pr["channels"]]
    inbox = np.zeros((512, M.MSG_LEN))
    rec = np.zeros((n_ticks, R.N_REC))
    ops = op.st[0]
    tps = top.st[0]
    os_ = human.o_st[0]
    ws = world.w_st[0]
    done_tick = -1
    k = 0

    def send(out: np.ndarray, tick: int) -> None:
        for j in range(out.shape[0]):
            ci = _CHANNEL_OF[int(out[j, M.F_TYPE])]
            c = chans[ci]
            C.channel_send(c.p, c.st, c.wheel, c.count, rngs[ci], tick, out, j)

    while k < n_ticks:
        t = k * dt
        n = 0
        for ci in (R.CH_TELE, R.CH_MODEL, R.CH_VIDEO):
            c = chans[ci]
            n = C.channel_deliver(c.st, c.wheel, c.count, k, inbox, n)
        op_in = inbox[:n].copy()
        c = chans[R.CH_CMD]
        n_top = C.channel_deliver(c.st, c.wheel, c.count, k, inbox, 0)
        top_in = inbox[:n_top]
        x_m, v_m = human.reading()
        r = rec[k]
        r[R.R_XM:R.R_XM + 3] = x_m
        r[R.R_VM:R.R_VM + 3] = v_m
        f_m, out = op.step(t, x_m, v_m, op_in)
        send(out, k)
        human.step(t, f_m, ops["video_contact"] != 0, (ops["video_x"], ops["video_y"], ops["video_z"]))
        xs, vs, fmeas, ranges, frame = world.sense(k)
        f_s, out = top.step(t, xs, vs, fmeas, top_in, ranges=ranges, frame=frame)
        send(out, k)
        r[R.R_XS:R.R_XS + 3] = xs
        world.actuate(f_s)
        r[R.R_T] = t
        r[R.R_FM:R.R_FM + 3] = f_m
        r[R.R_FE], r[R.R_FE + 1], r[R.R_FE + 2] = ws["fe_x"], ws["fe_y"], ws["fe_z"]
        r[R.R_SIGMA] = ops["sigma_m"]
        r[R.R_D_RENDER] = ops["d_m"] - ops["sigma_m"]
        r[R.R_K] = ops["k_n_per_m"]
        r[R.R_PEN] = ops["pen_m"]
        r[R.R_JUMP] = ops["jump_n"]
        r[R.R_VCONTACT] = ops["video_contact"]
        r[R.R_VX], r[R.R_VX + 1], r[R.R_VX + 2] = ops["video_x"], ops["video_y"], ops["video_z"]
        r[R.R_DELAY] = ops["delay_est_s"]
        r[R.R_TOP_CONTACT] = tps["in_contact"]
        r[R.R_ENERGY] = ops["energy_j"]
        r[R.R_XH], r[R.R_XH + 1], r[R.R_XH + 2] = os_["xh_x"], os_["xh_y"], os_["xh_z"]
        r[R.R_PHASE] = os_["phase"]
        r[R.R_K_EST] = tps["k_est_n_per_m"]
        r[R.R_FN_MEAS] = tps["fn_meas_n"]
        r[R.R_V_CAPTURE] = ops["video_t_capture_s"] if ops["video_seq"] >= 0.0 else -1.0
        r[R.R_LINK] = ops["link_gain"]
        r[R.R_TOP_STATUS] = tps["status"]
        r[R.R_SLAVE_PEN] = ws["pen_m"]
        r[R.R_FM_NORM] = math.sqrt(f_m[0] * f_m[0] + f_m[1] * f_m[1] + f_m[2] * f_m[2])
        r[R.R_FE_NORM] = math.sqrt(ws["fe_x"] ** 2 + ws["fe_y"] ** 2 + ws["fe_z"] ** 2)
        if k > 0:
            p = rec[k - 1]
            r[R.R_FM_RATE] = math.sqrt((f_m[0] - p[R.R_FM]) ** 2 + (f_m[1] - p[R.R_FM + 1]) ** 2
                                       + (f_m[2] - p[R.R_FM + 2]) ** 2) / dt
        k += 1
        if os_["done"] != 0:
            if done_tick < 0:
                done_tick = k
            elif k - done_tick >= settle:
                break
    rec = rec[:k]
    packets = R.packet_counts(chans)
    targets = human.targets
    res = R.TrialResult(scenario=sc, rec=rec if record else rec[:0], touches=human.results, targets=targets,
                        true_k=R.true_stiffness(sc, targets), packets=packets, top_cells=top.cells.copy(),
                        op_map=op.kmap.copy(),
                        operator_done_s=float(os_["t_done_s"]) if os_["done"] else math.nan)
    res.metrics = compute_metrics(res, rec)
    return res
