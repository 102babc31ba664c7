"""The teleoperator (TOP) process: TOP station + robot back-end + link + real-time loop + log.

One tick (the simulator's order, SPEC §1 and ``sim.runner``):

1. receive everything pending on the link (handshake, heartbeats, commands, ARM);
2. read the robot's sensors (slave state, force sensor, distance sensors, camera);
3. step the TOP station (``stations.top.top_step``, the simulator's code): watchdog,
   plane fit, stiffness estimation, slave control (Eq. 2);
4. send its telemetry, model updates and video records to the OP; apply the actuator
   force (finite and within ``f_max_n``, checked again here).

Sessions: one TOP serves many trials. Each OP session proposes its scenario in the
handshake (:mod:`mdteleop.rt.session`); the TOP accepts it within its own limits
(:class:`~mdteleop.rt.session.TopLimits`) and the values it pins (its scenario flags),
refuses it with the reason otherwise, and starts the session from that scenario: a new
station (its parameters, stiffness map and safety times) and, for the simulated robot, a
new world (`RobotBackend.new_trial`).

Safety (SPEC §3, issue #4):

* The station starts **disarmed** (safe stop, braking) and a new operator session
  always starts disarmed: motion needs an explicit re-arm.
* No valid command for ``watchdog_s`` (20 ms) -> hold position without the operator's
  force; ``stop_s`` (0.2 s) later -> safe stop. Each transition is an event on stderr
  and in the log, with the time since the last valid command.
* A gap in this process's own loop (it was not scheduled, or stopped) counts like missing
  commands: longer than ``watchdog_s`` -> hold, longer than ``watchdog_s + stop_s`` ->
  safe stop, at the first tick after the gap; the reference restarts from the slave's
  position. Commands queued in the socket meanwhile are judged by their send time (their
  age on the synchronised clock against the fastest path's, ``max_cmd_late_s``), not by
  when they were read.
* Re-arm is edge-triggered: an ARM datagram with a new ``request_id`` opens a window of
  ``arm_window_s`` (1 s) in which a valid, fresh command carrying the arm flag re-arms
  the station; each request arms at most once. A command's arm flag outside such a
  window is cleared before the station sees it (counted as ``arm_flags_ignored``), so
  an OP that keeps the flag set cannot make the robot resume by itself when the link
  returns.
* Commands older than ``max_cmd_age_s`` are rejected once the clock offset to the OP
  is estimated (:mod:`mdteleop.rt.clock`); before that only the sequence and watchdog
  checks apply (``clock_synced`` 0 in the station parameters).
* Only authenticated datagrams of the established OP session reach the station
  (``net.link``); anything else is counted and dropped.
"""

from __future__ import annotations

import inspect
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from mdteleop import __version__
from mdteleop.config import Scenario
from mdteleop.core import messages as M
from mdteleop.net.link import Link, LinkConfig
from mdteleop.net.mcaplog import LogBlock, McapLogger, RecordChannel, write_block
from mdteleop.net.protocol import key_fingerprint
from mdteleop.net.udp import UdpEndpoint
from mdteleop.rt import toptick as TT
from mdteleop.rt.clock import ClockOffsetEstimator
from mdteleop.rt.common import (
    LOG_HANDOFF_TICKS,
    LogWatch,
    LoopDriver,
    Reporter,
    StopSignals,
    flush_block,
    log_status,
    open_block,
    warm_up_stations,
)
from mdteleop.rt.loop import LoopStats
from mdteleop.rt.robots import RobotBackend, SimulatedRobot
from mdteleop.rt.session import SessionPolicy, TopLimits, session_config
from mdteleop.sim import runner as R
from mdteleop.stations import top as TOPS

TOPIC_TOP_TRACE = "/top/trace"
TOPIC_TOP_STATE = "/top/state"
TOPIC_TOP_COMMAND_IN = "/op/command"
TOPIC_TOP_RANGES = "/top/ranges"
TOPIC_TOP_SESSION = "/top/session"

TOP_TRACE_FIELDS = (
    "t_s", "status", "armed", "have_cmd", "cmd_seq", "cmd_age_s",
    "xs_x_m", "xs_y_m", "xs_z_m", "xr_x_m", "xr_y_m", "xr_z_m",
    "fs_x_n", "fs_y_n", "fs_z_n", "fn_meas_n", "pen_m", "in_contact", "k_est_n_per_m",
    "plane_valid", "plane_d_m", "clock_offset_s", "clock_synced",
    "ref_x_m", "ref_y_m", "ref_z_m", "ref_valid", "gap_s",
)


@dataclass
class TopCounters:
    """Runtime-level counters of the TOP (the station's own are in its state record)."""

    ticks: int = 0
    sessions: int = 0  # OP sessions established
    unexpected_rows: int = 0  # verified rows of a type other than COMMAND (dropped)
    dropped_at_session_change: int = 0  # rows and ARMs of the tick in which the OP session changed
    arm_requests: int = 0  # distinct ARM request ids received (each newer than the last)
    arm_too_old: int = 0  # ARM requests refused: older than max_cmd_age_s by the synchronised clock
    arm_flags_ignored: int = 0  # arm flags cleared while in safe stop (no ARM request open)
    arms: int = 0  # transitions safe stop -> running
    holds: int = 0
    safe_stops: int = 0  # watchdog, loop stall or sensor fault
    stalls: int = 0  # gaps of this process's loop longer than watchdog_s while running or holding
    sessions_refused: int = 0  # proposed session configurations refused
    session_end_stops: int = 0  # safe stops because the operator ended the session (BYE)
    resumes: int = 0  # hold -> running (link back within stop_s)
    rows_sent: int = 0
    datagrams_sent: int = 0
    sensor_faults: int = 0  # ticks with a non-finite slave position, velocity or force reading
    rows_non_finite: int = 0  # outgoing rows dropped because they held NaN/Inf (never sent)
    robot_stale_ticks: int = 0  # ticks in which a robot sensor stream was stale (RobotBackend.stale): no command used
    arm_refused_robot: int = 0  # ARM requests refused because a robot sensor stream was stale


class TopRuntime:
    """The TOP process's state and its tick; see the module docstring.

    ``sc`` the TOP's own scenario: its control rate, and the station and world it holds
    before the first session (each OP session brings its own, accepted by ``policy``).
    ``psk`` the 32-byte pre-shared key, ``listen`` the UDP address ("HOST:PORT", port 0:
    any). ``limits`` what the TOP accepts (:class:`~mdteleop.rt.session.TopLimits`, default
    ones), ``pinned`` {scenario path: value} a session must match (the TOP's own scenario
    flags). ``robot`` defaults to the simulated one. ``log`` an open
    :class:`~mdteleop.net.mcaplog.McapLogger` (None: no log), ``log_rate_hz`` the rate of
    the per-tick topics (trace, commands, telemetry, video); model updates and events are
    always logged. ``arm_window_s`` [s] see the module docstring. ``once``: stop after the
    first OP session has ended and the station is in safe stop. ``clock`` the link clock.
    ``video`` a camera's image sender (:class:`~mdteleop.rt.camera_feed.VideoSender`: the images of a
    camera worker or of a ROS 2 robot, paced a few VIDEO datagrams per tick); None: state frames only.
    """

    def __init__(
        self,
        sc: Scenario,
        psk: bytes,
        listen: str | tuple[str, int],
        *,
        limits: TopLimits | None = None,
        pinned: dict | None = None,
        robot: RobotBackend | None = None,
        log: McapLogger | None = None,
        reporter: Reporter | None = None,
        log_rate_hz: float = 1000.0,
        arm_window_s: float = 1.0,
        once: bool = False,
        clock: Callable[[], float] = time.monotonic,
        video=None,
    ) -> None:
        if not (math.isfinite(log_rate_hz) and log_rate_hz > 0):
            raise ValueError(f"log_rate_hz={log_rate_hz} must be > 0")
        if not (math.isfinite(arm_window_s) and arm_window_s > 0):
            raise ValueError(f"arm_window_s={arm_window_s} must be > 0")
        self.sc = sc
        self.session_sc = sc  # the scenario of the current (or last) OP session
        self.dt_s = sc.dt_s
        self.limits = limits if limits is not None else TopLimits()
        self.robot = robot if robot is not None else SimulatedRobot(sc)
        self.policy = SessionPolicy(float(sc.rate_hz), self.limits, dict(pinned or {}),
                                    virtual_scene=bool(getattr(self.robot, "virtual_scene", False)))
        try:
            self._robot_takes_scenario = len(inspect.signature(self.robot.new_trial).parameters) >= 2
        except (TypeError, ValueError):
            self._robot_takes_scenario = True
        self.station = self._new_station(sc)
        st = self.station.st[0]
        st["status"] = TOPS.TOP_STOPPED  # start disarmed: motion needs an explicit re-arm
        st["armed"] = 0
        self.f_max_n = float(self.station.p[0]["f_max_n"])
        self.endpoint = UdpEndpoint(listen, psk, "top")
        self.link = Link(self.endpoint, LinkConfig(rate_hz=float(sc.rate_hz), info=self.limits.info()),
                         accept_session=self._judge_session, clock=clock)
        self.clock = clock
        self.clock_est = ClockOffsetEstimator()
        self.log = log
        self.reporter = reporter if reporter is not None else Reporter("top", log)
        self.log_every = max(1, int(round(sc.rate_hz / min(log_rate_hz, sc.rate_hz))))
        self.arm_window_s = float(arm_window_s)
        self.once = once
        self.video = video
        self.counters = TopCounters()
        self.t_s = 0.0
        self._k = 0  # tick index of the current tick
        self._arm_pending: int | None = None
        self._arm_until_s = -math.inf
        self._arm_used: int | None = None
        self._auth_seen = 0  # bad_tag rejections already reported
        self._auth_next_s = -math.inf
        self._had_session = False
        self._session_over = False
        self._next_clock_s = 0.0
        self._next_state_s = 0.0
        self._stop = False
        self._fault_active = False
        self._robot_stale: str | None = None
        self._robot_wants_state = type(self.robot).station_state is not RobotBackend.station_state
        self._robot_may_stale = type(self.robot).stale is not RobotBackend.stale
        # the simulated robot's world is stepped inside the tick kernel (the same compiled sensors
        # and slave integration as its sense and actuate), unless a subclass changes what they do
        self._sim_inline = isinstance(self.robot, SimulatedRobot) and all(
            getattr(type(self.robot), m) is getattr(SimulatedRobot, m) for m in ("sense", "actuate", "new_trial", "stale", "station_state"))
        self._sim_world = None
        self._robot_told = False  # the current staleness was reported (hold or robot_stale event)
        self._robot_note_s = -math.inf
        self._trace: RecordChannel | None = None
        self._ranges: RecordChannel | None = None
        self._log_watch = LogWatch(self.reporter, log)
        self._block: LogBlock | None = None
        self._log_ch: tuple[int, int, int] | None = None
        if log is not None:
            self._trace = RecordChannel(log, TOPIC_TOP_TRACE, TOP_TRACE_FIELDS, title="mdteleop.TopTrace",
                                        description="TOP station per tick: status (0 running, 1 hold, 2 safe stop), "
                                        "slave position x_s, commanded position x_r and the rate-limited reference it "
                                        "tracks ref [m], actuator force [N], measured normal force [N], penetration [m], "
                                        "stiffness estimate [N/m], clock offset to the OP [s], gap since the last tick [s].")
            n_rays = int(np.asarray(self.robot.sensor_geometry).shape[0])
            self._ranges = RecordChannel(log, TOPIC_TOP_RANGES, ("t_s", *(f"range_{i}_m" for i in range(n_rays))),
                                         title="mdteleop.TopRanges", description="distance-sensor readings [m] of a "
                                         "tick that had any (null: none from that sensor), at most at the log rate")
            # the tick kernel writes the per-tick entries (rows sent, commands received, trace,
            # ranges) into the block; the tick hands it to the log every LOG_HANDOFF_TICKS ticks
            self._block = open_block(log)
            self._log_ch = (self._block.record(self._trace), self._block.record(self._ranges),
                            self._block.row_topic(TOPIC_TOP_COMMAND_IN))
        self._bind_station()

    def _bind_station(self) -> None:
        """The tick kernel's handle of the current station (and simulated world)."""
        self._sim_world = self.robot.world if self._sim_inline else None
        old = getattr(self, "_io", None)
        self._tt, self._io, _ = TT.top_tick_handle(self.station, self._sim_world, self._block, self._log_ch)
        self._io[TT.IO_OW_BUCKET_S] = self.clock_est.bucket_s
        if old is not None:  # the clock samples carry over (a new session resets them after this)
            self._io[TT.IO_OW_PENDING:TT.IO_OW_BUCKET_MIN + 1] = old[TT.IO_OW_PENDING:TT.IO_OW_BUCKET_MIN + 1]
        self._outbox = self.station.outbox

    def _new_station(self, sc: Scenario) -> TOPS.TopStation:
        """A station for scenario ``sc``: its parameters with the runtime's clock handling (no
        age check until the offset to the OP clock is known) and the TOP's workspace bound."""
        params = R.build_params(sc)["top"]
        params[0]["clock_synced"] = 0
        params[0]["clock_offset_s"] = 0.0
        params[0]["cmd_age_ref_s"] = -1.0
        params[0]["ws_half_m"] = self.limits.workspace_m
        station = TOPS.TopStation(params, self.robot.sensor_geometry)
        station.cells[:] = R.top_cells(sc)  # the virtual scene's reported stiffnesses (the simulator's, runner.top_cells)
        return station

    def _judge_session(self, h):
        why = self.policy.judge(h)
        if why is not None:
            self.counters.sessions_refused += 1
        return why

    # ---- information

    @property
    def address(self) -> tuple[str, int]:
        """The bound UDP address."""
        return self.endpoint.address

    @property
    def status(self) -> int:
        return int(self.station.st[0]["status"])

    def snapshot(self) -> dict:
        """Counters and safety state (station, runtime, link, endpoint) as a flat dict."""
        s = self.station.st[0]
        d = {
            "t_s": self.t_s,
            "status": int(s["status"]),
            "status_name": TOPS.TOP_STATUS_NAMES[int(s["status"])],
            "armed": int(s["armed"]),
            "rx_commands": int(s["rx_commands"]),
            "rx_stale": int(s["rx_stale"]),
            "rx_old": int(s["rx_old"]),
            "rx_bad": int(s["rx_bad"]),
            "rx_late": int(s["rx_late"]),
            "n_watchdog": int(s["n_watchdog"]),
            "n_stalls": int(s["n_stalls"]),
            "cmd_seq": float(s["cmd_seq"]),
            "clock_synced": int(self.station.p[0]["clock_synced"]),
            "clock_offset_s": float(self.station.p[0]["clock_offset_s"]),
            "link_state": self.link.state.value,
        }
        d.update({f"rt_{k}": v for k, v in self.counters.__dict__.items()})
        if self.video is not None:
            d.update(self.video.counters())
        lg = log_status(self.log)
        if lg is not None:
            d.update({f"log_{k}": v for k, v in lg.items()})
        d.update({f"endpoint_{k}": v for k, v in self.endpoint.counters.as_dict().items()})
        d.update({f"link_{k}": v for k, v in self.link.counters.as_dict().items()})
        return d

    # ---- the tick

    def request_stop(self) -> None:
        self._stop = True

    def tick(self, t_s: float, k: int) -> bool:
        """One control tick at station time ``t_s`` [s] (tick index ``k``); False when the run should end.

        The per-tick arithmetic (inbox, sensors, station, force limit, slave integration of the
        simulated world, outgoing finite check, trace record) is one compiled call
        (:mod:`mdteleop.rt.toptick`); the Python here acts on what changed."""
        if self._stop:
            return False
        self.t_s = t_s
        self._k = k
        c = self.counters
        c.ticks += 1
        ib = self.link.service(self.clock())
        session_changed = False
        if ib.events:
            for ev in ib.events:
                session_changed |= self._on_link_event(ev, t_s)
        if ib.rtt_s is not None:
            self.clock_est.add_rtt(t_s, ib.rtt_s)
        if ib.arms:
            if session_changed:  # an ARM of the old session must not open a window in the new one
                c.dropped_at_session_change += len(ib.arms)
            else:
                for a in ib.arms:
                    self._on_arm(a, t_s)
        decim = k % self.log_every == 0
        rows = ib.rows
        n_rows = len(rows)
        if n_rows and session_changed:  # rows of the old and the new session may be mixed in this tick
            c.dropped_at_session_change += n_rows
            rows = _NO_ROWS
            n_rows = 0
        # an arm flag counts only inside the window an ARM request opened, and only once the clock
        # offset is known, so the command that re-arms passed the age check (the kernel clears it otherwise)
        arm_ok = (self._arm_pending is not None and t_s <= self._arm_until_s
                  and self.station.p[0]["clock_synced"] != 0)
        if t_s >= self._next_clock_s:
            self._next_clock_s = t_s + 0.1
            self._update_clock()
            self._check_auth_failures(t_s)

        if self._sim_world is not None:  # its streams are never stale
            robot = self.robot
            if robot.world is not self._sim_world:  # a new trial of the simulated robot
                self._bind_station()
            n_out, flags = TT.top_tick_sim(self._tt, rows, True, arm_ok, decim, t_s, k - robot._tick0, time.time_ns())
        else:
            n_out, flags = self._tick_robot(k, t_s, rows, arm_ok, decim)
        if flags & TT.FLAG_CLOCK:  # a new minimum among the commands' one-way clock samples (see TT.IO_OW_*)
            self._clock_sample(t_s)
        if flags & TT.FLAG_FAULT:
            self._sensor_fault(t_s)
        elif self._fault_active:
            self._fault_active = False
            self.reporter.event("sensor_ok", "sensor readings finite again (robot stays in safe stop until re-armed)", t_s=t_s)
        if flags & TT.FLAG_COUNTS:
            io = self._io
            c.unexpected_rows += int(io[TT.IO_UNEXPECTED])
            c.arm_flags_ignored += int(io[TT.IO_ARM_IGNORED])  # flags that would have re-armed the robot
            c.rows_non_finite += int(io[TT.IO_NON_FINITE])
            self.station.dropped += int(io[TT.IO_INBOX_DROPPED])
        if n_out and self.link.established:
            # a view of the station's outbox: the link seals it now (rewritten only at the next tick)
            c.datagrams_sent += self.link.send_rows(self._outbox[:n_out])
            c.rows_sent += n_out
        if self.video is not None:
            self.video.tick(self.link)
        if flags & (TT.FLAG_CONTACT | TT.FLAG_STALL | TT.FLAG_STATUS):
            self._on_change(flags, t_s)
        if self._arm_pending is not None:
            if int(self.station.st[0]["status"]) == TOPS.TOP_RUNNING:
                self._arm_used, self._arm_pending = self._arm_pending, None
            elif t_s > self._arm_until_s:
                self.reporter.event("arm_expired", f"re-arm request {self._arm_pending} expired without a valid armed command",
                                    request_id=self._arm_pending)
                self._arm_used, self._arm_pending = self._arm_pending, None
        if self.log is not None:
            if k & (LOG_HANDOFF_TICKS - 1) == 0 or flags & TT.FLAG_LOG_FULL:
                write_block(self.log, self._block)
            if t_s >= self._next_state_s:
                self._next_state_s = t_s + 0.1
                self.log.write_json(TOPIC_TOP_STATE, self.snapshot())
                self._log_watch.check(t_s)
        if self.once and self._session_over and int(self.station.st[0]["status"]) == TOPS.TOP_STOPPED:
            self.reporter.event("exit", "operator session over and robot in safe stop: exiting (--once)")
            return False
        return True

    def _tick_robot(self, k: int, t_s: float, rows: np.ndarray, arm_ok: bool, decim: bool) -> tuple[int, int]:
        """The tick of a robot back-end other than the simulated one: its readings (unless
        stale) into the tick kernel, the limited force it computed to :meth:`RobotBackend.actuate`."""
        sense = self.robot.sense(k)
        stale = self.robot.stale() if self._robot_may_stale else None
        take = True
        if stale is not None or self._robot_stale is not None:
            take = self._robot_freshness(stale, t_s)
        x, v, f = sense.x_m, sense.v_m_per_s, sense.f_meas_n
        st = self.station
        rg = st._no_ranges if sense.ranges_m is None else np.asarray(sense.ranges_m, dtype=np.float64)
        fr = st._no_frame if sense.frame is None else np.asarray(sense.frame, dtype=np.float64)
        n_out, flags = TT.top_tick_ext(self._tt, rows, take, arm_ok, stale is None, decim, t_s,
                                       float(x[0]), float(x[1]), float(x[2]), float(v[0]), float(v[1]), float(v[2]),
                                       float(f[0]), float(f[1]), float(f[2]), rg, fr, sense.frame is not None,
                                       time.time_ns() if self.log is not None else 0)
        if self._robot_wants_state:
            s = st.st[0]
            status = int(s["status"])
            ref = ((float(s["ref_x"]), float(s["ref_y"]), float(s["ref_z"])) if status == TOPS.TOP_RUNNING and s["ref_valid"]
                   else (float(s["hold_x"]), float(s["hold_y"]), float(s["hold_z"])) if status == TOPS.TOP_HOLD
                   else sense.x_m)
            self.robot.station_state(t_s, status, ref, self.counters.sessions)
        io = self._io
        self.robot.actuate((float(io[TT.IO_FX]), float(io[TT.IO_FY]), float(io[TT.IO_FZ])))
        return n_out, flags

    def _on_change(self, flags: int, t_s: float) -> None:
        """Events of a tick in which the station's contact, stall count or status changed."""
        st = self.station.st[0]
        if flags & TT.FLAG_CONTACT:
            if int(st["in_contact"]):
                self.reporter.event("contact", f"slave in contact (measured normal force {float(st['fn_meas_n']):.3f} N "
                                    f"above {float(self.station.p[0]['contact_force_n']):g} N)", t_s=t_s)
            else:
                self.reporter.event("contact_end", "slave out of contact", t_s=t_s)
        stall = bool(flags & TT.FLAG_STALL)
        if stall:
            self.counters.stalls += 1
        if flags & TT.FLAG_STATUS:
            self._on_status(int(self._io[TT.IO_PREV_STATUS]), int(st["status"]), t_s, bool(flags & TT.FLAG_FAULT), stall)
        elif stall:  # held and resumed within the tick: the newest queued command was fresh
            gap = float(st["gap_s"])
            self.reporter.event("stall", f"TOP loop did not run for {gap * 1e3:.1f} ms (watchdog "
                                f"{self.station.p[0]['watchdog_s'] * 1e3:g} ms): reference restarted from the slave, "
                                "resumed on a fresh command", t_s=t_s, gap_s=gap)

    def _robot_freshness(self, stale: str | None, t_s: float) -> bool:
        """A stale robot stream is handled like a lost operator link: no command reaches the
        station (it holds at once, safe stop ``stop_s`` later; commands again within that time
        resume); the hold or stop event names the stream. Returns whether this tick's commands
        reach the station."""
        st = self.station.st[0]
        if stale is None:
            if self._robot_told:
                self.reporter.event("robot_fresh", "robot streams fresh again" + (
                    "" if int(st["status"]) == TOPS.TOP_STOPPED else ": commands resume"), t_s=t_s)
            self._robot_stale = None
            return True
        self.counters.robot_stale_ticks += 1
        if self._robot_stale is None:
            self._robot_stale = stale
            self._robot_told = True
            if int(st["status"]) == TOPS.TOP_RUNNING and st["have_cmd"]:
                # the station's watchdog: the last command counts as older than watchdog_s -> hold now
                wd = float(self.station.p[0]["watchdog_s"])
                st["t_cmd_recv_s"] = min(float(st["t_cmd_recv_s"]), t_s - wd - self.dt_s)
            elif t_s >= self._robot_note_s:  # not moving: said at most every 5 s
                self._robot_note_s = t_s + 5.0
                self.reporter.event("robot_stale", f"ROBOT STALE: {stale}: no command reaches the robot", t_s=t_s)
            else:
                self._robot_told = False
        return False

    def _sensor_fault(self, t_s: float) -> None:
        self.counters.sensor_faults += 1
        if not self._fault_active:
            self._fault_active = True
            self.reporter.event("sensor_fault", "SENSOR FAULT: non-finite slave position, velocity or force reading: "
                                "zero force, safe stop", t_s=t_s)

    def _clock_sample(self, t_s: float) -> None:
        """The tick kernel's one-way clock samples to the estimator: the new minimum and every sample
        counted since; the kernel then compares with the estimator's minimum of the current bucket."""
        io = self._io
        self.clock_est.add_one_way_min(t_s, float(io[TT.IO_OW_MIN]), int(io[TT.IO_OW_PENDING]))
        io[TT.IO_OW_PENDING] = 0.0
        io[TT.IO_OW_BUCKET] = math.floor(t_s / self.clock_est.bucket_s)
        io[TT.IO_OW_BUCKET_MIN] = self.clock_est.one_way_min(t_s)

    def _reset_clock(self) -> None:
        """Forget the offset to the OP clock (a new session), in the estimator and the tick kernel's io."""
        self.clock_est.reset()
        io = self._io
        io[TT.IO_OW_PENDING] = 0.0
        io[TT.IO_OW_BUCKET], io[TT.IO_OW_BUCKET_MIN] = math.nan, math.inf
        io[TT.IO_OW_BUCKET_S] = self.clock_est.bucket_s

    def _update_clock(self) -> None:
        io = self._io
        if io[TT.IO_OW_PENDING]:  # samples the kernel only counted: the estimator's validity counts them
            self.clock_est.count_one_way(int(io[TT.IO_OW_PENDING]))
            io[TT.IO_OW_PENDING] = 0.0
        p = self.station.p[0]
        if self.clock_est.valid:
            p["clock_offset_s"] = self.clock_est.offset_s
            p["cmd_age_ref_s"] = self.clock_est.uncertainty_s  # the fastest command's age: min(rtt) / 2
            if p["clock_synced"] == 0:
                p["clock_synced"] = 1
                if self._arm_pending is not None and self._arm_until_s == math.inf:
                    self._arm_until_s = self.t_s + self.arm_window_s  # a request that waited for the clock
                self.reporter.event("clock_synced", f"clock offset to the OP {self.clock_est.offset_s * 1e3:.3f} ms "
                                    f"(+/- {self.clock_est.uncertainty_s * 1e3:.1f} ms): commands older than "
                                    f"{p['max_cmd_age_s']:g} s, or more than {p['max_cmd_late_s'] * 1e3:g} ms later "
                                    "than the fastest path, are now rejected",
                                    offset_s=self.clock_est.offset_s, uncertainty_s=self.clock_est.uncertainty_s)
        else:
            p["clock_synced"] = 0
            p["cmd_age_ref_s"] = -1.0

    def _check_auth_failures(self, t_s: float) -> None:
        """Tell the operator (at most every 5 s) when datagrams fail authentication: the usual
        cause is an OP started with another key file, which otherwise just never connects."""
        n = self.endpoint.counters.rejected.get("bad_tag", 0)
        if n > self._auth_seen and t_s >= self._auth_next_s:
            last = self.endpoint.last_errors[-1] if self.endpoint.last_errors else ""
            self.reporter.event("auth_failed", f"{n - self._auth_seen} datagram(s) failed authentication (a peer using "
                                f"another key file, or forged traffic); last: {last}", t_s=t_s, count=n - self._auth_seen)
            self._auth_seen = n
            self._auth_next_s = t_s + 5.0

    def _start_session(self) -> None:
        """A new operator session is a new trial, from the scenario it proposed and the TOP
        accepted: a new station (nothing of the last trial's model, commands or clock carries
        over; the station's counters and outgoing sequence numbers continue) in safe stop
        until that operator re-arms, and the robot's new trial (the simulated world restarts)."""
        h = self.link.peer_config
        sc = self.policy.scenario(h.digest) if h is not None else None
        if sc is None:  # cannot happen: the link establishes only accepted proposals
            sc = self.session_sc
        was = int(self.station.st[0]["status"])
        old = self.station.st[0].copy()
        self.station = self._new_station(sc)
        st = self.station.st[0]
        for f in TOPS.TopStation.SESSION_KEEP:
            st[f] = old[f]
        st["status"] = TOPS.TOP_STOPPED
        st["armed"] = 0
        self.session_sc = sc
        self.f_max_n = float(self.station.p[0]["f_max_n"])
        if self._robot_takes_scenario:
            self.robot.new_trial(self._k, sc)
        else:  # a back-end written for new_trial(tick)
            self.robot.new_trial(self._k)
        self._bind_station()
        self._arm_pending = None
        self._arm_used = None
        self._reset_clock()
        if self.log is not None:
            self.log.write_json(TOPIC_TOP_SESSION, {"t_s": self.t_s, "digest": h.digest.hex() if h is not None else None,
                                                    "scenario": session_config(sc)})
        self.reporter.event("session", f"session: method {sc.op.method}, limit {sc.op.limit_m * 100:g} cm, "
                            f"measuring time {sc.top.measuring_time_s * 1e3:g} ms, {len(sc.world.areas)} area(s), "
                            f"task {sc.operator.task}, seed {sc.seed}", method=sc.op.method, seed=sc.seed)
        if was != TOPS.TOP_STOPPED:
            self.reporter.event("disarmed", "new operator session: safe stop until it re-arms")

    def _on_link_event(self, ev, t_s: float) -> bool:
        kind = ev.kind
        changed = False
        stop_now = False
        if kind == "peer_restarted":
            changed = True  # the "established" event of the new session follows
        elif kind == "established":
            changed = True
            self.counters.sessions += 1
            self._had_session = True
            self._session_over = False
            self.reporter.event(kind, ev.text, t_s=t_s)
            self._start_session()
            return changed
        elif kind == "bye":
            self._session_over = True
            st = self.station.st[0]
            if int(st["status"]) != TOPS.TOP_STOPPED:
                # the operator ended the session: stop now, as a stop and not as a watchdog fault
                # (the station brakes from this tick on; a new session must re-arm)
                st["status"] = TOPS.TOP_STOPPED
                st["armed"] = 0
                self.counters.session_end_stops += 1
                stop_now = True
        elif kind == "peer_lost":
            self._session_over = True
        elif kind == "peer_back":
            self._session_over = False
        self.reporter.event(kind, ev.text, t_s=t_s)
        if stop_now:
            self.reporter.event("session_end_stop", "operator ended the session: safe stop (braking) until an "
                                "operator re-arms", t_s=t_s)
        return changed

    def _on_arm(self, a, t_s: float) -> None:
        rid = int(a.request_id)
        last = max(-1 if self._arm_used is None else self._arm_used, -1 if self._arm_pending is None else self._arm_pending)
        if rid <= last:
            return  # a repeat of a request already seen, or an older one delayed or reordered
        p = self.station.p[0]
        why = self.robot.stale()
        if why is not None:  # nothing reaches the robot unless every stream it publishes is fresh
            self.counters.arm_refused_robot += 1
            self._arm_used = max(rid, -1 if self._arm_used is None else self._arm_used)
            self.reporter.event("arm_refused", f"re-arm request {rid} refused: {why}", request_id=rid, t_s=t_s)
            return
        synced = p["clock_synced"] != 0
        age = t_s - (float(a.t_send_s) + float(p["clock_offset_s"]))
        late = float(p["cmd_age_ref_s"]) >= 0 and age - float(p["cmd_age_ref_s"]) > float(p["max_cmd_late_s"])
        if synced and (age > float(p["max_cmd_age_s"]) or late):
            self.counters.arm_too_old += 1
            why = (f"older than {float(p['max_cmd_age_s']):g} s" if age > float(p["max_cmd_age_s"]) else
                   f"{(age - float(p['cmd_age_ref_s'])) * 1e3:.0f} ms later than the fastest path (queued)")
            self.reporter.event("arm_refused", f"re-arm request {rid} refused: {why}", request_id=rid, t_s=t_s)
            return
        self.counters.arm_requests += 1
        self._arm_pending = rid
        # the window opens when the command age can be checked (the clock offset is known)
        self._arm_until_s = t_s + self.arm_window_s if synced else math.inf
        self.reporter.event("arm_request", f"operator re-arm request {rid}", request_id=rid, t_s=t_s)

    def _on_status(self, prev: int, status: int, t_s: float, fault: bool = False, stall: bool = False) -> None:
        st = self.station.st[0]
        q = self.station.p[0]
        age = t_s - float(st["t_cmd_recv_s"])
        gap = float(st["gap_s"])
        c = self.counters
        robot = self._robot_stale
        if stall:  # the time without commands is this process's own gap (commands read after it are newer)
            age = gap
        if status == TOPS.TOP_HOLD:
            c.holds += 1
            if robot:
                why, cause = robot, "robot_stale"
            elif stall:
                why, cause = f"TOP loop did not run for {gap * 1e3:.1f} ms (watchdog {q['watchdog_s'] * 1e3:g} ms)", "stall"
            else:
                why, cause = f"no valid command for {age * 1e3:.1f} ms (watchdog {q['watchdog_s'] * 1e3:g} ms)", "watchdog"
            self.reporter.event("hold", f"HOLD: {why}: holding position", t_s=t_s, since_last_command_s=age, cause=cause)
        elif status == TOPS.TOP_STOPPED:
            c.safe_stops += 1
            if fault:
                why, cause = "sensor fault", "sensor_fault"
            elif robot:
                why, cause = robot, "robot_stale"
            elif stall:
                why, cause = (f"TOP loop did not run for {gap * 1e3:.1f} ms (more than watchdog + stop "
                              f"{(q['watchdog_s'] + q['stop_s']) * 1e3:g} ms)"), "stall"
            else:
                why, cause = f"no valid command for {age * 1e3:.1f} ms", "watchdog"
            self.reporter.event("safe_stop", f"SAFE STOP: {why}; braking, motion resumes only after the operator "
                                "re-arms", t_s=t_s, since_last_command_s=age, cause=cause)
        elif status == TOPS.TOP_RUNNING and prev == TOPS.TOP_STOPPED:
            c.arms += 1
            self.reporter.event("armed", f"armed by operator request {self._arm_pending}: running",
                                t_s=t_s, request_id=self._arm_pending)
        elif status == TOPS.TOP_RUNNING and prev == TOPS.TOP_HOLD:
            c.resumes += 1
            self.reporter.event("resumed", "valid commands again within the hold time: running", t_s=t_s)

    # ---- whole run

    def run(self, duration_s: float | None = None, *, realtime: bool = True) -> LoopStats:
        """Serve until ``duration_s`` [s] (None: until a signal or, with ``once``, the end of the session)."""
        geom = None if self._sim_world is not None else self.robot.sensor_geometry  # which tick kernel to warm up
        drv = LoopDriver("top", self.sc.rate_hz, self.reporter, self.log, realtime=realtime)
        self._signals = StopSignals(drv.stop)  # a signal while compiling is a requested stop too
        with self._signals:
            try:
                took = warm_up_stations(self.sc, op=False, top=True, sensor_geometry=geom)
                if took > 1.0:
                    self.reporter.line(f"compiled the control code in {took:.1f} s (first run after an install or upgrade)")
                stats = drv.run(self.tick, duration_s, on_end=self.flush_log)
            finally:
                self.shutdown()
        return stats

    def flush_log(self) -> None:
        """Hand the log entries the ticks gathered to the log (at the loop's end; the ticks do it every
        ``LOG_HANDOFF_TICKS``)."""
        flush_block(self.log, self._block)

    def shutdown(self) -> None:
        """Stop the robot, say BYE to the OP, record the final counters (idempotent)."""
        if getattr(self, "_shut", False):
            return
        self._shut = True
        try:
            self.robot.safe_stop()
        finally:
            self.link.close("top shutting down")
            if self.log is not None and not self.log.closed:
                self.flush_log()
                self.log.write_metrics({k: v for k, v in self.snapshot().items() if not isinstance(v, str)})

    def close(self) -> None:
        self.shutdown()
        if self.video is not None:
            self.video.close()
        self.robot.close()
        self.endpoint.close()

    def describe(self) -> str:
        """One line: where it listens and with which configuration."""
        h, p = self.address
        lim = self.limits
        pins = f", pinned {', '.join(sorted(self.policy.pinned))}" if self.policy.pinned else ""
        return (f"listening on {h}:{p} (mdteleop {__version__}, rate {self.sc.rate_hz:g} Hz, robot {self.robot.name}; "
                f"limits {lim.f_max_n:g} N, {lim.v_max_m_per_s:g} m/s, workspace +/- {lim.workspace_m:g} m, methods "
                f"{','.join(lim.methods)}{pins})")


_NO_ROWS = np.zeros((0, M.MSG_LEN))
assert len(TOP_TRACE_FIELDS) == TT.TRACE_LEN  # the tick kernel fills the trace record in this order


def key_line(psk: bytes) -> str:
    """A non-secret identifier of the key for the status output."""
    return f"key fingerprint {key_fingerprint(psk)}"
