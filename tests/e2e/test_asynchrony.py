"""The networked runtime reproduces the simulator: real ``top``, ``relay`` (100 ms + 100 ms) and
``op`` processes on loopback give asynchrony ~ Td for MMT and ~ -(Δt + 5 ms) for MDT-DT (the
Δt-aware extension, SPEC §2.4 rule 5), metric by metric consistent with ``mdteleop simulate`` on
the same scenario.

On a shared machine the processes can be stopped for tens of milliseconds at a time; the
tolerances of the timing metrics grow by the stalls measured in the stations' own logs
(``harness.stall_s``), up to a cap per check: beyond it the test is skipped with the measured
stall (``harness.capped``), since a tolerance that grows without bound accepts anything."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mdteleop.cli.main import app
from mdteleop.net.mcaplog import is_complete, read_mcap

from .harness import capped, stall_s

SCENARIO = ("--fps", "1000", "--seed", "3")
TOL_S = 0.015  # loop ticks (1 ms each way), the relay's timer; plus the measured stalls (conftest.stall_s)
STALL_CAP_S = 0.05  # timing tolerances grow by at most this: MDT (-55 ms) and MMT (+200 ms) stay far apart
TRIAL_STALL_CAP_S = 0.1  # stalls over the whole trial (10-60 ms measured on a shared 2-core machine) for the press


def _simulate(tmp_path, method: str) -> dict:
    out = tmp_path / f"sim_{method}.json"
    r = CliRunner().invoke(app, ["simulate", "--method", method, "--delay", "200ms", *SCENARIO, "--json", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    return json.loads(out.read_text())


def _networked(cluster, method: str) -> dict:
    flags = ("--method", method, *SCENARIO)
    top, port = cluster.top(*flags)
    relay, rport = cluster.relay(port, "--delay-forward", "100ms", "--delay-backward", "100ms", "--duration", "60")
    op = cluster.op(rport, *flags)
    assert op.wait(60) == 0, op.stderr
    assert top.wait(20) == 0, top.stderr  # --once: exits after the session, in safe stop
    relay.stop()
    return cluster.result()


def _check_common(net: dict, sim: dict, cluster) -> None:
    m, s = net["metrics"], sim["metrics"]
    assert set(s) <= set(m)  # the keys of 'simulate'
    assert net["runtime"]["completed"] is True
    assert net["config"]["network"]["delay_s"] == pytest.approx(0.2, abs=0.01)  # the OP's estimate of the relay's Td
    # the shift is the master's travel over the compensation window before the contact; OP stalls
    # in that window take lockstep travel out of it (0.2 m/s approach)
    t_h = m["haptic_contact_time_s"]
    window_stall = capped(stall_s(cluster, t_h - 0.3, t_h), STALL_CAP_S, "shift at contact")
    assert m["shift_at_contact_m"] == pytest.approx(s["shift_at_contact_m"], abs=0.005 + 0.2 * window_stall)
    # the press: stiffness estimate and peak force. Stalls thin out the TOP's data and pause the simulated
    # operator; measured on a shared machine with 10-60 ms of stalls per trial, the estimate is within 0.3 %
    # and the peak force within 3.5 % of the simulator's (MDT and MMT, 18 trials)
    capped(stall_s(cluster, 0.0, m["duration_s"]), TRIAL_STALL_CAP_S, "the press")
    k_sim, k_net = s["stiffness_estimate_n_per_m"], m["stiffness_estimate_n_per_m"]
    assert set(k_net) == set(k_sim)
    assert all(k_net[c] == pytest.approx(k_sim[c], rel=0.02) for c in k_sim)
    assert m["peak_master_force_n"] == pytest.approx(s["peak_master_force_n"], rel=0.15)
    assert m["packets"]["telemetry"]["received"] > 1000 and m["packets"]["telemetry"]["lost"] == 0
    ep = net["runtime"]["endpoint"]
    assert ep["rejected_bad_tag"] == 0 and ep["rejected_malformed"] == 0
    # both logs are complete MCAP files with the trial in them
    for name in ("op.mcap", "top.mcap"):
        assert is_complete(cluster.tmp / name)
    op_log = read_mcap(cluster.tmp / "op.mcap", ["/metrics/trial", "/op/trace"])
    assert op_log["/metrics/trial"][-1]["metrics"]["asynchrony_s"] == m["asynchrony_s"]
    assert len(op_log["/op/trace"]) > 2000


def _trace(cluster) -> list[dict]:
    return [r for r in read_mcap(cluster.tmp / "op.mcap", ["/op/trace"])["/op/trace"] if r["t_s"] is not None]


def _jump_at_contact(cluster, window_s: float = 0.02) -> float:
    """Largest model-jump force within ``window_s`` of the haptic contact, from the OP's trace."""
    trace = _trace(cluster)
    t_h = next(r["t_s"] for r in trace if r["fm_n"] > 0.02)
    return max(r["jump_n"] for r in trace if t_h <= r["t_s"] <= t_h + window_s)


def _pen_span(trace: list[dict], t_from_s: float, t_to_s: float) -> float:
    """Range of the master's rendered penetration between two OP trial times [m] (OP trace)."""
    pens = [r["pen_m"] for r in trace if t_from_s <= r["t_s"] <= t_to_s]
    return max(pens) - min(pens)


def test_mdt_dt_asynchrony_through_relay_matches_simulate(cluster, tmp_path):
    sim = _simulate(tmp_path, "mdt-dt")
    sim_mmt = _simulate(tmp_path, "mmt")
    net = _networked(cluster, "mdt-dt")
    assert net["config"]["op"]["method"] == "mdt-dt"
    m, s = net["metrics"], sim["metrics"]
    assert s["asynchrony_s"] == pytest.approx(-0.055, abs=0.006)  # -(Δt + 5 ms margin), 1 ms video frames
    t_h, t_v = m["haptic_contact_time_s"], m["visual_contact_time_s"]
    # stalls of the machine from the approach (the commands the remote contact answers) to the contact
    stall = capped(stall_s(cluster, min(t_h, t_v) - 0.6, max(t_h, t_v) + 0.05), STALL_CAP_S, "asynchrony")
    assert m["asynchrony_s"] == pytest.approx(s["asynchrony_s"], abs=TOL_S + stall)
    assert m["asynchrony_s"] < 0.1 + stall  # MDT-DT: felt just after it is seen, not about Td before (MMT)
    before = capped(stall_s(cluster, 0.0, t_h), 2 * STALL_CAP_S, "haptic contact time")
    assert t_h == pytest.approx(s["haptic_contact_time_s"], abs=0.05 + before)
    mmt_jump = sim_mmt["metrics"]["model_jump_n"]
    assert mmt_jump > 3.0
    # the measured stiffness is there when the contact begins (SPEC §2.4 rule 5): it arrives within the loops'
    # timing of the haptic contact (0-4 ms after it, measured over 15 trials; with MMT Td + Δt after), later
    # by at most the stalls between the remote contact's commands and the OP's contact
    near = capped(stall_s(cluster, t_h - 0.3, t_h + 0.02), STALL_CAP_S, "stiffness arrival")
    trace = _trace(cluster)
    i_meas = next((i for i, r in enumerate(trace) if i and r["cell_measured"]), None)
    assert i_meas is not None, "the measured stiffness never reached the OP"
    late_s = 0.010 + near
    assert trace[i_meas]["t_s"] - t_h <= late_s
    # and the jump at contact is no more than that lateness explains: the stiffness change times the
    # penetration by then (the master slows as it feels the contact: 0.3-1.9 N measured, MMT's ~5 N)
    dk = trace[i_meas]["k_n_per_m"] - trace[i_meas - 1]["k_n_per_m"]
    pen = max(r["pen_m"] for r in trace if t_h <= r["t_s"] <= t_h + late_s)
    assert _jump_at_contact(cluster) <= dk * pen * (1 + 1e-6)
    assert m["model_jump_n"] < mmt_jump
    _check_common(net, sim, cluster)


@pytest.mark.slow
def test_mmt_asynchrony_through_relay_matches_simulate(cluster, tmp_path):
    sim = _simulate(tmp_path, "mmt")
    net = _networked(cluster, "mmt")
    m, s = net["metrics"], sim["metrics"]
    assert s["asynchrony_s"] == pytest.approx(0.2, abs=0.003)
    t_h, t_v = m["haptic_contact_time_s"], m["visual_contact_time_s"]
    stall = capped(stall_s(cluster, t_h - 0.3, t_v + 0.05), STALL_CAP_S, "asynchrony")
    assert m["asynchrony_s"] == pytest.approx(0.2, abs=TOL_S + stall)
    assert m["asynchrony_s"] == pytest.approx(s["asynchrony_s"], abs=TOL_S + stall)
    assert m["asynchrony_s"] > 0.1 - stall  # MMT: felt about Td before it is seen
    # prior 5 N/cm -> measured, Td after contact: within 2.2 % of the simulator's (6 trials). The jump is the
    # stiffness change times the penetration when the update arrives, which stalls shift by up to their
    # length: the allowance grows by the stiffness change times how much the penetration moved over that
    # long before the arrival (after it, the jump itself pushes the hand out), up to half the jump
    trace = _trace(cluster)
    hit = next((i for i, r in enumerate(trace) if i and r["jump_n"] > 0.5 * s["model_jump_n"]), None)
    assert hit is not None, f"no model jump of half the simulator's {s['model_jump_n']:.2f} N in the OP's trace"
    t_j, dk = trace[hit]["t_s"], trace[hit]["k_n_per_m"] - trace[hit - 1]["k_n_per_m"]
    shifted = dk * _pen_span(trace, t_j - stall, t_j)
    if shifted > 0.4 * s["model_jump_n"]:
        pytest.skip(f"model jump: the host stalled the loops for {stall * 1e3:.1f} ms around the stiffness' arrival, "
                    f"which could move the jump by {shifted:.2f} N, beyond 40 % of it")
    tol = 0.1 * s["model_jump_n"] + shifted
    assert m["model_jump_n"] == pytest.approx(s["model_jump_n"], abs=tol)
    assert _jump_at_contact(cluster, 0.5) == pytest.approx(s["model_jump_n"], abs=tol)
    _check_common(net, sim, cluster)
