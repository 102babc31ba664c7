"""``mdteleop log summarize``: the metrics, loop statistics, counters and events of a log.

Works on the MCAP files of both stations, complete or cut short (a killed process):

* OP logs: the trial metrics written at the end (``/metrics/trial``); for a log without
  them (the OP was killed) the metrics are recomputed from the per-tick trace
  (``/op/trace``, at the log rate) and the model updates logged, with the scenario
  stored in the file's metadata; packet counters are then unknown.
* TOP logs: the final counters (``/metrics``, else the newest ``/top/state``), the
  safety transitions (hold, safe stop, re-arm) with their times, and the stiffness
  values the TOP sent.
* Both: loop statistics (``/rt/stats`` at the end, else the newest ``/rt/progress``),
  event counts and the event list.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections import Counter
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError

from mdteleop.config import Scenario
from mdteleop.net.mcaplog import (
    TOPIC_EVENTS,
    TOPIC_METRICS,
    TOPIC_RT_STATS,
    TOPIC_STIFFNESS,
    TOPIC_TRIAL,
    dict_to_row,
    is_complete,
    read_mcap,
    read_metadata,
)
from mdteleop.rt.common import TOPIC_PROGRESS
from mdteleop.sim import runner as R

# every event kind about the robot's motion state, the link and faults (all but the progress
# kinds: trial_start/trial_end/exit/clock_synced/warning/error)
SAFETY_EVENTS = ("hold", "safe_stop", "armed", "resumed", "disarmed", "arm_request", "arm_expired", "arm_timeout",
                 "link_stale", "link_fresh", "top_hold", "top_stopped", "top_running", "peer_lost", "peer_back",
                 "peer_restarted", "bye", "established", "rejected", "refused", "device_fault", "device_ok",
                 "sensor_fault", "sensor_ok", "session_end_stop", "arm_refused", "auth_failed", "robot_stale", "robot_fresh",
                 "stall", "session", "trial_aborted", "path_probe", "path_migrated", "contact", "contact_end")


def _station(meta: dict, topics: set[str]) -> str:
    if meta.get("station"):
        return meta["station"]
    if "/op/trace" in topics:
        return "op"
    if "/top/trace" in topics:
        return "top"
    return "unknown"


def _recompute_op_metrics(msgs: dict, meta: dict) -> tuple[dict | None, str]:
    from mdteleop.rt.trial import LinkTally, ModelTracker, trial_metrics

    trace = [m for m in msgs.get("/op/trace", []) if m.get("t_s") is not None]
    if not trace or "scenario" not in meta:
        return None, "no trial in the log"
    sc = Scenario.model_validate(json.loads(meta["scenario"]))
    rec = np.full((len(trace), R.N_REC), np.nan)

    def col(name: str) -> np.ndarray:
        return np.array([np.nan if m.get(name) is None else m[name] for m in trace], dtype=np.float64)

    t = col("t_s")
    rec[:, R.R_T] = t
    for i, axis in enumerate("xyz"):
        rec[:, R.R_XM + i] = col(f"xm_{axis}_m")
        rec[:, R.R_FM + i] = col(f"fm_{axis}_n")
        rec[:, R.R_XS + i] = col(f"xs_{axis}_m")
        rec[:, R.R_VX + i] = col(f"video_{axis}_m")
    rec[:, R.R_FM_NORM] = col("fm_n")
    rec[:, R.R_FE_NORM] = col("fe_n")
    rec[:, R.R_SIGMA] = col("sigma_m")
    rec[:, R.R_JUMP] = col("jump_n")
    rec[:, R.R_VCONTACT] = col("video_contact")
    rec[:, R.R_ENERGY] = col("energy_j")
    rate = np.zeros(len(t))
    if len(t) > 1:
        df = np.linalg.norm(np.diff(rec[:, R.R_FM:R.R_FM + 3], axis=0), axis=1)
        dt = np.diff(t)
        rate[1:] = np.where(dt > 0, df / np.where(dt > 0, dt, 1.0), 0.0)
    rec[:, R.R_FM_RATE] = rate
    model = ModelTracker(len(sc.world.areas))
    rows = [dict_to_row(TOPIC_STIFFNESS, m) for m in msgs.get(TOPIC_STIFFNESS, [])]
    if rows:
        model.add_rows(np.array(rows))
    packets = LinkTally().as_dict()
    for v in packets.values():
        for k in v:
            v[k] = None
    m = trial_metrics(sc, rec, touches=None, packets=packets, top_cells=model.cells, operator_done_s=math.nan)
    m["touches"] = []
    m["task_time_s"] = None
    m["time_error"] = None
    m["stiffness_errors"] = None
    return m, f"recomputed from /op/trace ({len(trace)} rows; packets, touches and task time unknown)"


def summarize_log(path: str | os.PathLike[str]) -> dict:
    """Everything ``log summarize`` prints, as a dict (``FileNotFoundError`` / ``ValueError`` for a bad file:
    missing, not MCAP, or damaged so that its records, chunks or messages cannot be decoded)."""
    p = Path(path)
    try:
        return _summarize(p)
    except (FileNotFoundError, _NotMcap):
        raise
    except (ValueError, RuntimeError, EOFError, KeyError, IndexError, TypeError, struct.error, McapError) as e:
        # a damaged file fails inside the MCAP reader, its decompressors (lz4, zstd) or the JSON decoder
        raise ValueError(f"log file {p} is damaged and cannot be read ({type(e).__name__}: "
                         f"{' '.join(str(e).split())[:160]})") from None


class _NotMcap(ValueError):
    pass


def _summarize(p: Path) -> dict:
    if p.is_dir():
        raise FileNotFoundError(f"log file {p} is a directory")
    if not p.is_file():
        raise FileNotFoundError(f"log file {p} does not exist")
    with open(p, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise _NotMcap(f"{p} is not an MCAP file")
    meta = read_metadata(p)
    msgs = read_mcap(p)
    topics = set(msgs)
    station = _station(meta, topics)
    times = [m["log_time_ns"] for v in msgs.values() for m in v]
    out: dict = {
        "path": str(p),
        "station": station,
        "software": meta.get("software"),
        "complete": is_complete(p),
        "span_s": (max(times) - min(times)) * 1e-9 if times else 0.0,
        "messages": {k: len(v) for k, v in sorted(msgs.items())},
    }
    if msgs.get(TOPIC_RT_STATS):
        out["loop"] = {k: v for k, v in msgs[TOPIC_RT_STATS][-1].items() if k != "log_time_ns"}
        out["loop_source"] = "final statistics"
    elif msgs.get(TOPIC_PROGRESS):
        out["loop"] = {k: v for k, v in msgs[TOPIC_PROGRESS][-1].items() if k != "log_time_ns"}
        out["loop_source"] = "last progress record (the process did not finish)"
    events = msgs.get(TOPIC_EVENTS, [])
    out["event_counts"] = dict(Counter(e.get("kind") for e in events))
    t_first = min(times) if times else 0
    out["events"] = [{"t_log_s": (e["log_time_ns"] - t_first) * 1e-9, "kind": e.get("kind"), "text": e.get("text")}
                     for e in events]
    if station == "op":
        if msgs.get(TOPIC_TRIAL):
            trial = msgs[TOPIC_TRIAL][-1]
            out["metrics"] = trial.get("metrics")
            out["metrics_source"] = "final result (/metrics/trial)"
            rt = trial.get("runtime", {})
            out["runtime"] = {k: rt.get(k) for k in ("completed", "phase", "delay_est_s", "endpoint", "link")}
        else:
            out["metrics"], out["metrics_source"] = _recompute_op_metrics(msgs, meta)
        state = msgs.get("/op/state", [])
        if state:
            out["counters"] = {k: v for k, v in state[-1].items() if k != "log_time_ns"}
    elif station == "top":
        if msgs.get(TOPIC_METRICS):
            out["counters"] = {k: v for k, v in msgs[TOPIC_METRICS][-1].items() if k != "log_time_ns"}
            out["counters_source"] = "final counters (/metrics)"
        elif msgs.get("/top/state"):
            out["counters"] = {k: v for k, v in msgs["/top/state"][-1].items() if k != "log_time_ns"}
            out["counters_source"] = "last state record (the process did not finish)"
        sent: dict[str, float] = {}
        for m in msgs.get(TOPIC_STIFFNESS, []):
            if m.get("measured"):
                sent[str(m["cell"])] = m["k_n_per_m"]
        out["stiffness_sent_n_per_m"] = sent
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}={_fmt(x)}" for k, x in v.items()) or "-"
    return "-" if v is None else str(v)


def format_summary(d: dict, max_events: int = 40) -> str:
    """Human-readable text of :func:`summarize_log`'s dict."""
    lines = [f"log {d['path']}: station {d['station']}, {d.get('software') or 'unknown software'}, "
             f"{'complete' if d['complete'] else 'cut short (process killed, or still writing?)'}, {d['span_s']:.3f} s"]
    lines.append("messages: " + ", ".join(f"{k} {n}" for k, n in d["messages"].items()))
    loop = d.get("loop")
    if loop:
        if "jitter_p50_us" in loop:
            lines.append(f"loop ({d['loop_source']}): {loop.get('rate_hz', 0):g} Hz, {loop.get('ticks')} ticks, "
                         f"{loop.get('missed')} missed, {loop.get('overruns')} overruns; period jitter p50 "
                         f"{_fmt(loop.get('jitter_p50_us'))} p99 {_fmt(loop.get('jitter_p99_us'))} p99.9 "
                         f"{_fmt(loop.get('jitter_p999_us'))} max {_fmt(loop.get('jitter_max_us'))} us; step cost p50 "
                         f"{_fmt(loop.get('cost_p50_us'))} p99 {_fmt(loop.get('cost_p99_us'))} us; "
                         f"SCHED_FIFO {'yes' if loop.get('realtime') else 'no'}")
        else:
            lines.append(f"loop ({d['loop_source']}): {loop.get('ticks')} ticks, {loop.get('missed')} missed, "
                         f"{loop.get('overruns')} overruns, max jitter {_fmt(loop.get('jitter_max_us'))} us")
    if "metrics" in d:
        m = d["metrics"]
        lines.append(f"metrics ({d.get('metrics_source')}):")
        if m:
            for k, v in m.items():
                if k in ("touches", "packets"):
                    continue
                lines.append(f"  {k:28s} {_fmt(v)}")
            if m.get("packets"):
                for name, c in m["packets"].items():
                    lines.append(f"  packets.{name:20s} {_fmt(c)}")
    if d.get("counters"):
        c = d["counters"]
        lines.append(f"counters ({d.get('counters_source', 'last state record')}):")
        lines.append("  " + ", ".join(f"{k}={_fmt(v)}" for k, v in c.items()))
    if "stiffness_sent_n_per_m" in d:
        lines.append("stiffness sent [N/m]: " + (_fmt(d["stiffness_sent_n_per_m"]) or "-"))
    lines.append("events: " + (", ".join(f"{k} {n}" for k, n in sorted(d["event_counts"].items())) or "none"))
    listed = SAFETY_EVENTS + ("warning", "error", "trial_start", "trial_end")
    shown = [e for e in d["events"] if e["kind"] in listed]
    for e in shown[:max_events]:
        lines.append(f"  {e['t_log_s']:9.3f} s  {e['kind']:12s} {e['text']}")
    if len(shown) > max_events:
        lines.append(f"  ... {len(shown) - max_events} more")
    return "\n".join(lines)
