"""The operator (OP) process: OP station + haptic device + link + real-time loop + log.

One tick (the simulator's order):

1. receive everything pending from the TOP (telemetry with the command echo, model
   updates, video frame records, heartbeats);
2. read the device; step the OP station (``stations.op.op_step``, the simulator's code):
   local model, delay estimate, MDT displacement, rendering (Eq. 1), link supervision;
3. send the command; render the force (finite, at most the device maximum, checked
   again here); the simulated operator reacts and its device moves.

Phases: ``connecting`` (handshake with the TOP, proposing the scenario as the session's
configuration, :mod:`mdteleop.rt.session`) -> ``arming`` (the operator's explicit re-arm
request travels as an ARM datagram plus the arm flag in the commands until the TOP's
telemetry shows it running) -> ``running`` (the trial: the simulated operator's clock
starts at 0) -> ``settling`` (0.2 s after the operator is done, as in the simulator) ->
``done``. The trial also ends after the scenario's ``max_duration_s``; it is ``aborted``
when the link to the TOP is lost (no datagram for the link's ``peer_timeout_s``), the TOP
ends the session or restarts during it.

Validity: the metrics describe the scenario only when the trial ran to its end with the
TOP running throughout; :attr:`OpRuntime.valid` is False, with the reasons in
:attr:`OpRuntime.invalid_reasons`, when the TOP went to safe stop during the trial, the
link to it was lost, or the operator (a device that reports the end of the task) did not
finish within the maximum duration.

Safety: the station ramps the force to zero when no telemetry arrived for ``stale_s``
(0.5 s), and the runtime tells the operator (``link_stale`` event, stderr line, and the
:class:`~mdteleop.rt.devices.Display` passed to the device). When the TOP reports a safe
stop the operator is told; the OP asks for a re-arm only on an operator action: the
simulated operator's start of the trial, a device button, or, with ``auto_rearm``, the
simulated operator's policy "re-arm as soon as the link is fresh again" (an option for
unattended experiments, documented as such; never the default).
"""

from __future__ import annotations

import math
import time
from time import time_ns
from typing import Callable

import numpy as np

from mdteleop import __version__
from mdteleop.config import Scenario
from mdteleop.net.link import Link
from mdteleop.net.mcaplog import TOPIC_TRIAL, LogBlock, McapLogger, RecordChannel, write_block
from mdteleop.net.udp import UdpEndpoint, parse_hostport
from mdteleop.rt import optick as T
from mdteleop.rt.common import (
    LOG_HANDOFF_TICKS,
    TRIAL_SCHEMA,
    LogWatch,
    LoopDriver,
    Reporter,
    StopSignals,
    clean_json,
    flush_block,
    log_status,
    open_block,
)
from mdteleop.rt.devices import Display, HapticDevice, SimulatedDevice
from mdteleop.rt.loop import LoopStats
from mdteleop.rt.session import op_link_config, parse_info
from mdteleop.rt.trial import LinkTally, ModelTracker, OpRecorder, trial_metrics
from mdteleop.sim import runner as R
from mdteleop.sim.sides import OperatorSide
from mdteleop.stations import op as OPS
from mdteleop.stations import top as TOPS

TOPIC_OP_TRACE = "/op/trace"
TOPIC_OP_STATE = "/op/state"

PHASES = ("connecting", "arming", "running", "settling", "done", "failed", "aborted")
PH_CONNECTING, PH_ARMING, PH_RUNNING, PH_SETTLING, PH_DONE, PH_FAILED, PH_ABORTED = range(7)
PHASES_OVER = (PH_DONE, PH_FAILED, PH_ABORTED)
MAX_DELAY_S = 10.0  # [s] bound of max_delay_s (the scenario's delay bound)

OP_TRACE_FIELDS = (
    "t_s", "t_station_s", "phase",
    "xm_x_m", "xm_y_m", "xm_z_m", "vm_x_m_per_s", "vm_y_m_per_s", "vm_z_m_per_s",
    "fm_x_n", "fm_y_n", "fm_z_n", "fm_n",
    "xs_x_m", "xs_y_m", "xs_z_m", "fe_n",
    "sigma_m", "d_render_m", "k_n_per_m", "pen_m", "jump_n",
    "video_contact", "video_x_m", "video_y_m", "video_z_m",
    "delay_est_s", "energy_j", "link_gain", "link_stale", "top_status", "cell_measured", "arm_request",
)

assert len(OP_TRACE_FIELDS) == T.N_TRACE


class OpRuntime:
    """The OP process's state and its tick; see the module docstring.

    ``sc`` the scenario (operator, priors, method, limit; the same flags as
    ``simulate``), ``psk`` the pre-shared key, ``connect`` the TOP's (or relay's)
    "HOST:PORT". ``bind`` the local address (default: any address, any port, of the
    peer's family). ``device`` defaults to the simulated device and operator. Times in
    seconds: ``connect_timeout_s`` for the handshake and the first arming,
    ``arm_timeout_s`` for one re-arm request, ``settle_s`` after the operator is done,
    ``max_delay_s`` the largest round trip the MDT shift can compensate (master history
    length). ``log_rate_hz`` the rate of the per-tick log topics. ``console`` an
    :class:`~mdteleop.console.feed.OpConsoleFeed` (the operator console's non-blocking,
    latest-wins feed; None: no console): polled and published to once per tick.
    """

    def __init__(
        self,
        sc: Scenario,
        psk: bytes,
        connect: str | tuple[str, int],
        *,
        bind: str | tuple[str, int] | None = None,
        device: HapticDevice | None = None,
        log: McapLogger | None = None,
        reporter: Reporter | None = None,
        log_rate_hz: float = 1000.0,
        auto_rearm: bool = False,
        connect_timeout_s: float = 10.0,
        arm_timeout_s: float = 2.0,
        settle_s: float = 0.2,
        max_delay_s: float = 4.0,
        clock: Callable[[], float] = time.monotonic,
        console=None,
    ) -> None:
        for name, v in (("log_rate_hz", log_rate_hz), ("connect_timeout_s", connect_timeout_s),
                        ("arm_timeout_s", arm_timeout_s), ("max_delay_s", max_delay_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v} must be finite and > 0")
        if not (math.isfinite(settle_s) and settle_s >= 0):
            raise ValueError(f"settle_s={settle_s} must be >= 0")
        if max_delay_s > MAX_DELAY_S:
            raise ValueError(f"max_delay_s={max_delay_s:g} exceeds {MAX_DELAY_S:g} s (the master history holds "
                             "rate x max_delay_s samples)")
        self.sc = sc
        self.dt_s = sc.dt_s
        self.device = device if device is not None else SimulatedDevice(sc)
        self._sim_device = isinstance(self.device, SimulatedDevice)  # checked once, not per tick
        pr = R.build_params(sc)
        if abs(float(pr["op"][0]["f_max_n"]) - self.device.max_force_n) > 1e-9 * self.device.max_force_n:
            raise ValueError(f"device maximum force {self.device.max_force_n:g} N differs from the scenario's "
                             f"world.device_f_max_n {float(pr['op'][0]['f_max_n']):g} N")
        self.f_max_n = self.device.max_force_n
        n_cells = int(pr["op"][0]["nu"] * pr["op"][0]["nv"])
        self.station = OPS.OpStation(pr["op"], np.asarray(sc.op.k_init_n_per_m, dtype=np.float64), max_delay_s=max_delay_s)
        host, port = parse_hostport(connect, what="--connect address")
        if bind is None:
            bind = ("::", 0) if ":" in host else ("0.0.0.0", 0)
        self.connect = (host, port)
        cfg = op_link_config(sc)  # ValueError when the scenario does not fit a HANDSHAKE
        self.endpoint = UdpEndpoint(bind, psk, "op", peer=(host, port))
        self.link = Link(self.endpoint, cfg, clock=clock)
        self.clock = clock
        self.log = log
        self.reporter = reporter if reporter is not None else Reporter("op", log)
        self.log_every = max(1, int(round(sc.rate_hz / min(log_rate_hz, sc.rate_hz))))
        self.auto_rearm = auto_rearm
        self.console = console
        self.loop_driver: LoopDriver | None = None
        self.connect_timeout_s = float(connect_timeout_s)
        self.arm_timeout_s = float(arm_timeout_s)
        self.settle_s = float(settle_s)
        self.phase = PH_CONNECTING
        self.fail_reason: str | None = None
        self.fail_code = 0
        self.top_stops_in_trial: list[float] = []  # trial times [s] of TOP safe stops while the trial ran
        self.invalid_reasons: list[str] = []  # why the trial's metrics do not describe the scenario
        self.top_info: dict | None = None  # the TOP's limits, from its HANDSHAKE_ACK
        self.t_s = 0.0
        self.t0_s: float | None = None  # station time at which the trial began
        self.t_done_s: float | None = None
        self.recorder = OpRecorder()
        self.tally = LinkTally()
        self.model = ModelTracker(n_cells)
        self.arm_requests = 0
        self._arm_id = 0
        self._arm_pending = False
        self._arm_t_s = 0.0
        self._arm_cmd_seq = 0.0
        self._arm_next_send_s = 0.0
        self._next_auto_arm_s = 0.0
        self._prev_stale = 0
        self._stale_reported = False
        self._prev_status = -1
        self._next_state_s = 0.0
        self._stop = False
        self._fault_active = False
        self.device_faults = 0  # ticks with a non-finite device reading
        self.rows_non_finite = 0  # outgoing rows dropped for NaN/Inf
        self._stats: LoopStats | None = None
        self._auto_watch = False  # auto re-arm: the TOP is stopped and the link fresh (checked per tick then)
        self._t0 = math.nan  # t0_s as a float (NaN before the trial), for the compiled tick
        # the simulated operator's side steps inside the compiled tick; a real device gets a scratch side
        side = self.device.side if self._sim_device else OperatorSide(sc, np.random.default_rng(0))
        self._trace: RecordChannel | None = None
        self._block: LogBlock | None = None
        trace_ch = 0
        if log is not None:
            self._trace = RecordChannel(log, TOPIC_OP_TRACE, OP_TRACE_FIELDS, title="mdteleop.OpTrace",
                                        description="OP per tick: t_s trial time (NaN before the trial), master position "
                                        "[m] and velocity [m/s], rendered force [N], slave position and measured contact "
                                        "force from telemetry, MDT shift sigma [m], rendered plane offset [m], stiffness "
                                        "[N/m], penetration [m], model jump [N], displayed video frame, delay estimate "
                                        "[s], passivity energy [J], link gain, TOP status (0 running, 1 hold, 2 stop).")
            log.register_topic(TOPIC_TRIAL, TRIAL_SCHEMA)
            # the compiled tick writes the received rows and the trace record into the block; the
            # tick hands it to the log every LOG_HANDOFF_TICKS ticks
            self._block = open_block(log)
            trace_ch = self._block.record(self._trace)
        self._h, arrays = T.make_op_tick(self.station, side, self.tally, self.model, self.recorder, self.f_max_n,
                                         self._block, trace_ch)
        self._tick_flags = T.IN_SIM if self._sim_device else 0
        self._xin, self._ctr, self._out = arrays.xin, arrays.ctr, arrays.out
        self._out1 = self.station.outbox[:1]  # the usual one command, without a slice per tick
        # a device without a button of its own (the default method) is not asked at every tick
        self._has_button = type(self.device).arm_pressed is not HapticDevice.arm_pressed
        self._t_last = sc.max_duration_s - 1e-9  # [s] a trial whose next tick reaches this is over
        self._plain_advance = self._sim_device and console is None  # nothing but the two tests above ends a trial
        self._log_watch = LogWatch(self.reporter, log)

    # ---- information

    @property
    def address(self) -> tuple[str, int]:
        return self.endpoint.address

    @property
    def phase_name(self) -> str:
        """``connecting``, ``arming``, ``running``, ``settling``, ``done`` or ``failed``."""
        return PHASES[self.phase]

    @property
    def completed(self) -> bool:
        """The trial ran to its end (operator done, or the scenario's maximum duration)."""
        return self.phase == PH_DONE

    @property
    def started(self) -> bool:
        """The trial began (the TOP was armed)."""
        return self.t0_s is not None

    @property
    def valid(self) -> bool:
        """Completed with nothing in :attr:`invalid_reasons`: the TOP never went to safe stop
        while the trial ran (a stalled link or machine, a sensor fault), the link to it was never
        lost, and the operator finished the task. Otherwise the metrics describe something else
        than the scenario, even when the trial ran to its end (re-armed or not)."""
        return self.completed and not self.invalid_reasons

    def _invalid(self, reason: str) -> None:
        if reason not in self.invalid_reasons:
            self.invalid_reasons.append(reason)

    def snapshot(self) -> dict:
        """Phase, station counters, link and endpoint counters as a flat dict."""
        s = self.station.st[0]
        d = {
            "t_s": self.t_s,
            "phase": PHASES[self.phase],
            "link_state": self.link.state.value,
            "link_stale": int(s["link_stale"]),
            "link_gain": float(s["link_gain"]),
            "top_status": int(s["top_status"]),
            "delay_est_s": float(s["delay_est_s"]),
            "rx_telemetry": int(s["rx_telemetry"]),
            "rx_model": int(s["rx_model"]),
            "rx_video": int(s["rx_video"]),
            "rx_stale": int(s["rx_stale"]),
            "n_updates": int(s["n_updates"]),
            "cmd_seq": int(s["cmd_seq"]),
            "arm_requests": self.arm_requests,
            "commands_sent": self.tally.commands_sent,
        }
        d.update({f"endpoint_{k}": v for k, v in self.endpoint.counters.as_dict().items()})
        d.update({f"link_{k}": v for k, v in self.link.counters.as_dict().items()})
        return d

    # ---- arming

    def request_arm(self, t_s: float, why: str) -> None:
        """Ask the TOP to re-arm (an explicit operator action): ARM datagrams and the arm flag until armed."""
        self._arm_id += 1
        self.arm_requests += 1
        st = self.station.st[0]
        st["arm_request"] = 1
        self._arm_pending = True
        self._arm_t_s = t_s
        self._arm_cmd_seq = float(st["cmd_seq"]) + 1.0  # the next command carries the flag
        self._arm_next_send_s = t_s
        self.reporter.event("arm_request", f"re-arm request {self._arm_id} ({why})", request_id=self._arm_id, t_s=t_s)

    def _arm_tick(self, t_s: float) -> None:
        st = self.station.st[0]
        if st["top_status"] == TOPS.TOP_RUNNING and st["echo_seq"] >= self._arm_cmd_seq and st["tele_seq"] >= 0:
            st["arm_request"] = 0
            self._arm_pending = False
            self.reporter.event("armed", f"TOP armed (request {self._arm_id})", request_id=self._arm_id, t_s=t_s)
            return
        if t_s - self._arm_t_s > self.arm_timeout_s:
            if self.phase == PH_ARMING:  # the start of the trial is still the operator's pending action
                self.request_arm(t_s, "operator starts the trial, repeated")
            else:
                st["arm_request"] = 0
                self._arm_pending = False
                self.reporter.event("arm_timeout", f"re-arm request {self._arm_id} not confirmed within "
                                    f"{self.arm_timeout_s:g} s", request_id=self._arm_id, t_s=t_s)
                return
        if t_s >= self._arm_next_send_s and self.link.established:
            self.link.send_arm(self._arm_id & 0xFFFFFFFF, t_s)
            self._arm_next_send_s = t_s + 0.1

    # ---- the tick

    def request_stop(self) -> None:
        self._stop = True

    def _fail(self, code: int, reason: str) -> None:
        self.phase = PH_FAILED
        self.fail_code = code
        self.fail_reason = reason
        self.reporter.event("error", f"error: {reason}")

    def _abort(self, t_s: float, reason: str) -> None:
        """End a running trial early: the TOP is gone (the metrics are kept, marked invalid)."""
        t_trial = t_s - self.t0_s
        self._invalid(f"{reason} at trial time {t_trial:.3f} s")
        self.phase = PH_ABORTED
        self.reporter.event("trial_aborted", f"TRIAL ABORTED: {reason} at trial time {t_trial:.3f} s", t_s=t_s)

    def _on_link_event(self, ev, t_s: float) -> bool:
        if ev.kind == "rejected":  # one line: the failure's own "error: ..." says it
            self._fail(2, self.link.reject_reason or ev.text)
            return False
        self.reporter.event(ev.kind, ev.text, t_s=t_s)
        if ev.kind == "established" and self.link.peer_config is not None:
            self.top_info = parse_info(getattr(self.link.peer_config, "info", b""))
        in_trial = self.phase in (PH_RUNNING, PH_SETTLING)
        if in_trial and ev.kind in ("peer_lost", "bye", "peer_restarted"):
            self._abort(t_s, {"peer_lost": "the link to the TOP was lost", "bye": "the TOP ended the session",
                              "peer_restarted": "the TOP restarted"}[ev.kind])
        if ev.kind == "peer_restarted":
            self._reset_peer_sequences()
            return True
        return False

    def _reset_peer_sequences(self) -> None:
        """A restarted TOP numbers its rows from 0 again: forget the old sequence numbers."""
        self.station.reset_receive_sequences()
        self.model.reset_sequences()
        self.tally.reset_backward()

    def tick(self, t_s: float, k: int) -> bool:
        """One control tick at station time ``t_s`` [s]; False when the run should end.

        The arithmetic (rows, station, force check, simulated operator, recorder and log
        rows) is one compiled call (:func:`mdteleop.rt.optick.op_tick`); Python handles the
        link, and phases and events only when the call's flags say something changed."""
        if self._stop:
            return False
        self.t_s = t_s
        ib = self.link.service(self.clock())
        rows = ib.rows
        if ib.events:
            changed = False
            for ev in ib.events:
                changed |= self._on_link_event(ev, t_s)
            if changed:
                rows = rows[:0]
        if self.phase in (PH_FAILED, PH_ABORTED):
            return False
        if ib.frames and self.log is not None:  # camera images from the TOP: to a live view, if one is attached
            write_image = getattr(self.log, "write_image", None)
            if write_image is not None:
                self._view_images(ib.frames, write_image)
        con = self.console
        if con is not None:
            con.poll()
            if con.take_arm():
                self.request_arm(t_s, "console button")
        if self._has_button and self.device.arm_pressed():
            self.request_arm(t_s, "device button")
        if self._arm_pending:
            self._arm_tick(t_s)

        ph = self.phase
        flags = self._tick_flags | (ph << T.IN_PHASE_SHIFT)
        if ph == PH_RUNNING or ph == PH_SETTLING:
            flags |= T.IN_RECORD
        elif ph == PH_ARMING and not self._arm_pending:
            flags |= T.IN_MAY_START
        log = self.log
        decim = log is not None and k % self.log_every == 0
        if decim:
            flags |= T.IN_LOG
        if not self._sim_device:
            x, v = self.device.read()
            self._xin[:] = (x[0], x[1], x[2], v[0], v[1], v[2])
        r = T.op_tick(self._h, rows, t_s, self._t0, flags, time_ns() if log is not None else 0)
        n_out = r & 0xFF
        if n_out and self.link.established:
            self.link.send_rows(self._out1 if n_out == 1 else self.station.outbox[:n_out])
            self.tally.commands_sent += n_out
        res = r >> T.RES_SHIFT
        if res or self._fault_active:
            self._on_flags(t_s, res)
        started = self.t0_s is not None
        t_trial = t_s - self._t0 if started else math.nan
        if not self._sim_device:
            self._output_external(t_trial if started else 0.0)
        if con is not None:
            o = self._out.tolist()
            con.publish_runtime(self, k, t_s, t_trial, o[T.OUT_XM:T.OUT_XM + 3], o[T.OUT_VM:T.OUT_VM + 3],
                                (o[T.OUT_FX], o[T.OUT_FY], o[T.OUT_FZ]), self.station.st.item(), rows, ib.frames)
        if res & T.RES_WATCH:
            self._supervise(t_s)
        if self._auto_watch:
            self._auto_rearm(t_s)
        # a running trial with the simulated operator changes phase only when the operator is done or at
        # the trial's end (the same test as _advance's); anything else goes through _advance
        if not (ph == PH_RUNNING and self._plain_advance and not res & T.RES_DONE
                and t_trial + self.dt_s < self._t_last):
            if ph != PH_DONE:
                self._advance(t_s, t_trial, (res & T.RES_DONE) != 0 if self._sim_device else self.device.done)
        if log is not None:
            if decim and self.phase != ph and self._ctr[T.CTR_TRACE_AT] >= 0:  # the trace has the phase after the tick
                self._block.buf[self._ctr[T.CTR_TRACE_AT] + 2] = self.phase
            if k & (LOG_HANDOFF_TICKS - 1) == 0 or res & T.RES_LOG_FULL:
                write_block(log, self._block)
            if t_s >= self._next_state_s:
                self._next_state_s = t_s + 0.1
                log.write_json(TOPIC_OP_STATE, self.snapshot())
                self._log_watch.check(t_s)
        return self.phase not in PHASES_OVER

    def _on_flags(self, t_s: float, res: int) -> None:
        """What the compiled tick flagged (rare): a device fault, dropped rows, the trial's start,
        a full recorder chunk."""
        if res & T.RES_FAULT:
            self._device_fault(t_s)
        elif self._fault_active:
            self._fault_active = False
            self.reporter.event("device_ok", "device readings finite again", t_s=t_s)
        if res & T.RES_BAD_ROWS:
            self.rows_non_finite = int(self._ctr[T.CTR_BAD_ROWS])
        if res & T.RES_STARTED:
            self.t0_s = self._t0 = t_s
            self.phase = PH_RUNNING
            self.device.start(t_s)
            self.reporter.event("trial_start", f"trial started (method {self.sc.op.method}, round trip estimate "
                                f"{float(self.station.st[0]['delay_est_s']) * 1e3:.1f} ms)", t_s=t_s)
        if res & T.RES_REC_FULL:
            self.recorder.rotate()
            T.set_recorder_chunk(self._h, self.recorder.words, self.recorder.inputs)

    def _output_external(self, t_trial: float) -> None:
        """The force and the display to a device that is not the simulated one."""
        s = self.station.st[0]
        o = self._out
        display = Display(bool(s["video_contact"]), (float(s["video_x"]), float(s["video_y"]), float(s["video_z"])),
                          bool(s["link_stale"]), int(s["top_status"]))
        self.device.output(t_trial, (float(o[T.OUT_FX]), float(o[T.OUT_FY]), float(o[T.OUT_FZ])), display)

    @property
    def inbox_dropped(self) -> int:
        """Received rows beyond the station's inbox capacity of a tick (counted, not applied)."""
        return int(self._ctr[T.CTR_INBOX_DROPPED])

    @staticmethod
    def _view_images(frames, write_image) -> None:
        from mdteleop.rt.camera_feed import decode_image_header

        for _fid, payload in frames:
            try:
                off = decode_image_header(payload)["offset"]
            except ValueError:
                continue  # not an image frame
            write_image("/camera/image", payload[off:])

    def _device_fault(self, t_s: float) -> None:
        self.device_faults += 1
        if not self._fault_active:
            self._fault_active = True
            self.reporter.event("device_fault", "DEVICE FAULT: non-finite position or velocity reading: no commands "
                                "sent (the TOP holds), zero force", t_s=t_s)

    def _supervise(self, t_s: float) -> None:
        """Events of the link's and the TOP's state; called when one of them changed (``RES_WATCH``)."""
        s = self.station.st[0]
        stale = int(s["link_stale"])
        status = int(s["top_status"])
        ever = s["ever_linked"]
        if stale != self._prev_stale and ever:
            if stale:
                self._stale_reported = True
                self.reporter.event("link_stale", f"link stale: no telemetry for {self.station.p[0]['stale_s'] * 1e3:g} ms, "
                                    f"force ramping to zero over {self.station.p[0]['ramp_s'] * 1e3:g} ms", t_s=t_s)
            elif self._stale_reported:
                self._stale_reported = False
                self.reporter.event("link_fresh", "telemetry again: force ramping back", t_s=t_s)
        self._prev_stale = stale
        if status != self._prev_status and s["tele_seq"] >= 0:
            if self._prev_status >= 0 or status != TOPS.TOP_STOPPED:
                if status == TOPS.TOP_STOPPED:
                    if self.phase in (PH_RUNNING, PH_SETTLING) and self.t0_s is not None:
                        self.top_stops_in_trial.append(t_s - self.t0_s)
                        self._invalid(f"the TOP went to safe stop at trial time {t_s - self.t0_s:.3f} s")
                    self.reporter.event("top_stopped", "TOP in safe stop: motion resumes only after a re-arm "
                                        f"({'auto re-arm on' if self.auto_rearm else 'operator action needed'})", t_s=t_s)
                elif status == TOPS.TOP_HOLD:
                    self.reporter.event("top_hold", "TOP holding position (commands late or missing)", t_s=t_s)
                else:
                    self.reporter.event("top_running", "TOP running", t_s=t_s)
            self._prev_status = status
        # the auto re-arm policy waits while the TOP is stopped and the link fresh (checked per tick then)
        self._auto_watch = self.auto_rearm and status == TOPS.TOP_STOPPED and not stale

    def _auto_rearm(self, t_s: float) -> None:
        if (self.phase in (PH_RUNNING, PH_SETTLING) and not self._arm_pending and t_s >= self._next_auto_arm_s
                and self.link.established):
            self._next_auto_arm_s = t_s + self.arm_timeout_s
            self.request_arm(t_s, "--auto-rearm: simulated operator action")

    def _advance(self, t_s: float, t_trial: float, done: bool) -> None:
        """Phase changes: handshake and arming deadlines, the operator done (``done``), the end of the trial."""
        ph = self.phase
        if ph == PH_CONNECTING:
            if self.link.established:
                self.phase = PH_ARMING
                self.request_arm(t_s, "operator starts the trial")
            elif t_s > self.connect_timeout_s:
                h, p = self.connect
                self._fail(1, f"no handshake with the TOP at {h}:{p} within {self.connect_timeout_s:g} s (is "
                           "'mdteleop top' running there, with the same key file? A TOP drops what it cannot "
                           "authenticate without an answer)")
        elif ph == PH_ARMING:
            if t_s > self.connect_timeout_s + self.arm_timeout_s:
                self._fail(1, f"the TOP did not confirm the re-arm within {self.connect_timeout_s + self.arm_timeout_s:g} s")
        elif ph == PH_RUNNING:
            if done or (self.console is not None and self.console.end_requested):
                self.phase = PH_SETTLING
                self.t_done_s = t_trial
            elif t_trial + self.dt_s >= self._t_last:
                self.phase = PH_DONE
                self.reporter.event("trial_end", f"trial ended at its maximum duration {self.sc.max_duration_s:g} s")
                if self.device.reports_done:
                    self._invalid(f"the operator did not finish the task within the maximum duration "
                                  f"{self.sc.max_duration_s:g} s")
        elif ph == PH_SETTLING:
            if t_trial - self.t_done_s >= self.settle_s - 1e-9 or t_trial + self.dt_s >= self.sc.max_duration_s - 1e-9:
                self.phase = PH_DONE
                self.reporter.event("trial_end", f"operator done at {self.t_done_s:.3f} s; trial over")

    # ---- whole run

    def run(self, *, realtime: bool = True) -> LoopStats:
        """Connect, arm, run the trial; returns the loop statistics (see :attr:`completed`)."""
        drv = LoopDriver("op", self.sc.rate_hz, self.reporter, self.log, realtime=realtime)
        self.loop_driver = drv
        self._signals = StopSignals(drv.stop)  # a signal while compiling is a requested stop too
        with self._signals:
            try:
                took = T.warm_up_op_tick(self.sc)  # the station and the simulated operator run inside it
                if took > 1.0:
                    self.reporter.line(f"compiled the control code in {took:.1f} s (first run after an install or upgrade)")
                self._stats = drv.run(self.tick, on_end=self.flush_log)
            finally:
                self.shutdown()
        return self._stats

    @property
    def interrupted_by(self) -> int | None:
        """The signal number that stopped the run early, if any."""
        sig = getattr(self, "_signals", None)
        return None if sig is None else sig.signum

    def flush_log(self) -> None:
        """Hand the log entries the ticks gathered to the log (at the loop's end; the ticks do it every
        ``LOG_HANDOFF_TICKS``)."""
        flush_block(self.log, self._block)

    def shutdown(self) -> None:
        """Forces off and BYE to the TOP (idempotent), at the end of the loop however it ended
        (trial done, failure, signal); :meth:`close` releases the device."""
        if getattr(self, "_shut", False):
            return
        self._shut = True
        self.flush_log()
        try:
            self.device.forces_off()
        except Exception as e:  # noqa: BLE001 - a failing device must not keep the BYE from the TOP
            self.reporter.event("device_error", f"device: turning the force off failed: {e}")
        self.link.close("op finished" if self.completed else "op stopped")

    def result(self, stats: LoopStats | None = None) -> dict:
        """The ``--json`` payload: ``config`` (scenario), ``metrics`` (SPEC §6 keys), ``runtime``."""
        stats = stats or self._stats
        sc = self.sc
        st = self.station.st[0]
        dev = self.device
        touches = dev.touches if isinstance(dev, SimulatedDevice) else None
        done_s = float(dev.operator_state["t_done_s"]) if isinstance(dev, SimulatedDevice) and dev.done else math.nan
        metrics = trial_metrics(sc, self.recorder.array(), touches=touches, packets=self.tally.as_dict(),
                                top_cells=self.model.cells, operator_done_s=done_s)
        config = sc.model_dump(mode="json")
        scenario_network = dict(config["network"])
        delay = float(st["delay_est_s"]) if st["delay_n"] > 0 else math.nan
        config["network"].update(delay_s=delay, delay_forward_s=None, delay_backward_s=None)
        runtime = {
            "station": "op",
            "software": f"mdteleop {__version__}",
            "completed": self.completed,
            "valid": self.valid,
            "invalid_reasons": list(self.invalid_reasons),
            "invalid_reason": "; ".join(self.invalid_reasons) if self.invalid_reasons else None,
            "top_safe_stops_in_trial_s": list(self.top_stops_in_trial),
            "phase": PHASES[self.phase],
            "failure": self.fail_reason,
            "device": dev.name,
            "connect": f"{self.connect[0]}:{self.connect[1]}",
            "rate_hz": sc.rate_hz,
            "trial_start_station_s": self.t0_s,
            "delay_est_s": delay,
            "rtt_heartbeat_s": self.link.rtt_s,
            "top_status_final": TOPS.TOP_STATUS_NAMES[int(st["top_status"])] if st["tele_seq"] >= 0 else None,
            "top_limits": self.top_info,
            "arm_requests": self.arm_requests,
            "device_faults": self.device_faults,
            "rows_non_finite": self.rows_non_finite,
            "events": dict(self.reporter.counts),
            "endpoint": self.endpoint.counters.as_dict(),
            "link": self.link.counters.as_dict(),
            "link_state": self.link.state.value,
            "station_counters": {k: int(st[k]) for k in ("rx_telemetry", "rx_model", "rx_video", "rx_stale", "n_updates")},
            "loop": stats.as_dict() if stats is not None else None,
            "log": log_status(self.log),
            "scenario_network": scenario_network,
            "note": "config.network.delay_s is the round trip the OP measured (its delay estimate at the end); "
                    "the scenario's own network section is runtime.scenario_network (not used: the real network "
                    "or the relay sets the delay)",
        }
        return clean_json({"config": config, "metrics": metrics, "runtime": runtime})

    def write_final(self, payload: dict) -> None:
        """Put the final result into the log (``/metrics`` flat, ``/metrics/trial`` whole)."""
        if self.log is None or self.log.closed:
            return
        self.flush_log()
        self.log.write_json(TOPIC_TRIAL, payload)
        flat = {k: v for k, v in payload["metrics"].items() if isinstance(v, (int, float, bool)) or v is None}
        flat.update({f"rt_{k}": v for k, v in self.snapshot().items() if not isinstance(v, str)})
        self.log.write_metrics(flat)

    def close(self) -> None:
        self.shutdown()
        self.device.close()
        self.endpoint.close()

    def describe(self) -> str:
        h, p = self.address
        op = self.sc.op
        limit = f", limit {op.limit_m * 100:g} cm" if op.method != "mmt" else ""
        return (f"bound to {h}:{p}, connecting to {self.connect[0]}:{self.connect[1]} (mdteleop {__version__}, method "
                f"{op.method}{limit}, rate {self.sc.rate_hz:g} Hz, device {self.device.name})")
