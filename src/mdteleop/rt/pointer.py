"""The operator console's pointer and arrow keys as the master device (``--device pointer``).

Anyone with a mouse can drive the OP: the console page sends the handle target of a drag
(absolute, world frame [m]) or the velocity of held arrow keys [m/s]; this device turns
them into the position and velocity the OP station reads every control tick. There is no
motor: the force the station renders (Eq. 1) is computed exactly as for a real device and
shown on the page (bar, colour, optional sound), and it is sent to the TOP in the commands
as usual (the slave applies it to the object, Eq. 2).

How browser input (60-240 Hz, irregular) becomes a 1 kHz signal:

* **Drag: first-order hold over the input period.** Each new target starts a straight ramp
  from the handle's current position to the target, lasting the measured input period
  (EWMA of the arrival intervals, clamped to 4..50 ms) or longer if the ramp would exceed
  ``v_max_m_per_s``; after the ramp the handle holds. The position is continuous, the
  velocity is the ramp's (piecewise constant, no differentiation noise), and the added
  lag is one input period (about 16 ms at 60 Hz). Extrapolating instead would overshoot
  into the object at every stop of the hand.
* **Arrow keys: constant velocity in free space, a bounded push in contact.** While keys
  are held the handle moves at exactly the page's velocity (the target speeds of Experiment
  A: 5, 10, 20, 35 cm/s), one ``dt`` per tick, whatever the browser's event timing. The
  page repeats the key state every 100 ms; when no repeat came for
  :attr:`PointerDevice.KEY_HOLD_S` (a frozen page) the handle stops. A key is a hand that
  pushes, not a motor that drives the handle through the object: the part of the key
  velocity that goes into the rendered force ``F`` is scaled by ``1 - |F| / F_press``
  (``key_press_force_n``, default the simulated operator's target force
  ``operator.f_target_n``, 2 N: half of Experiment B's 4 N limit), so the handle slows
  as the force rises, holds where the force is ``F_press`` and backs off when the model
  stiffens under it (at most at the key speed); along the surface it keeps the key
  speed. Without this a key held at 10 cm/s for a human reaction time (0.15-0.3 s) goes
  1.5-3 cm into the object and the force saturates at the device's maximum (10 N). The
  force approaches ``F_press`` with the time constant ``F_press / (k v)`` (8 ms at
  25 N/cm and 10 cm/s), without overshoot while ``k v dt / F_press < 1`` (up to
  57 N/cm at 35 cm/s); it exceeds ``F_press`` by at most ``k v dt`` (the force is that of
  the previous tick). Released keys leave the handle where it is (the press holds), but
  the hand still yields to a force above ``F_press`` (the model stiffening under the
  handle when the TOP's measured stiffness replaces the prior: MMT's and MDT's model jump):
  the handle moves out with ``(|F| - F_press) / release_damping`` until the force is
  ``F_press`` again. A drag is a position (the handle goes where the pointer goes, as a
  mouse does) and is not limited so.
* **Before the trial starts** (the TOP not yet armed) the handle stays at the start
  position whatever the page sends, like the simulated device: a robot that is not following
  yet must not find the master somewhere else (MDT's rule 2 would then hide the surface).
* **Workspace.** Along the object's surface the handle stays within
  ``world.device_workspace_m / 2`` of the start position; along its normal from
  ``depth_below_m`` (15 cm) under the surface to ``device_workspace_m / 2`` above the start.
  The depth lets the hand follow MDT's displaced plane (Experiment A's largest shift limit
  is 12 cm) as a real device's handle does.
* **The page goes away** (tab closed or reloaded, console process gone, no message for
  the feed's ``silence_s``): the handle is *released*. A released handle of a real device
  is pushed out of the virtual wall by the rendered force; here it moves with velocity
  ``F / release_damping`` (at most ``v_max``), so the penetration and with it the force
  decay to zero within tens of milliseconds (time constant ``b / k``: 2 ms at 25 N/cm,
  50 ms at 1 N/cm) and the slave stops pressing on the object.

End of a trial (:attr:`done`): the operator's "end trial" request from the page, or, with
``end_after_release_s`` set, that long after the force returned to zero following a touch
(one approach-press-release per trial, like Experiment A and ``simulate``; with the liver
task, ``operator.task == 'liver'``, after as many touches as the object has areas, like
Experiment B's "touch all three areas").
"""

from __future__ import annotations

import math

import numpy as np

from mdteleop.config import Scenario
from mdteleop.core.geometry import plane_basis
from mdteleop.rt.devices import Display, HapticDevice, Vec3, _start_position

CONTACT_FORCE_N = 0.02  # [N] a touch, as the haptic contact metric counts it (sim.metrics)


class PointerDevice(HapticDevice):
    """The console page as the master; see the module docstring.

    ``feed`` the OP's :class:`~mdteleop.console.feed.OpConsoleFeed` (its ``pointer`` input and
    ``end_requested``), attachable later with :meth:`attach`. ``v_max_m_per_s`` [m/s] the
    handle's fastest motion; ``release_damping_n_s_per_m`` [N s/m] of the released handle
    (stable while ``k dt / b < 2``: up to 10^4 N/m at 1 kHz for 5 N s/m);
    ``end_after_release_s`` [s] or None; ``depth_below_m`` [m] how far under the object's
    surface the handle may go; ``key_press_force_n`` [N] the force held arrow keys push with
    at most (None: ``sc.operator.f_target_n``).
    """

    name = "pointer"
    MIN_PERIOD_S = 0.004
    MAX_PERIOD_S = 0.05
    KEY_HOLD_S = 0.3  # [s] held keys not repeated for this long stop the handle

    def __init__(self, sc: Scenario, feed=None, *, v_max_m_per_s: float = 0.5, release_damping_n_s_per_m: float = 5.0,
                 end_after_release_s: float | None = 0.5, depth_below_m: float = 0.15,
                 key_press_force_n: float | None = None) -> None:
        if key_press_force_n is None:
            key_press_force_n = sc.operator.f_target_n
        for name, v in (("v_max_m_per_s", v_max_m_per_s), ("release_damping_n_s_per_m", release_damping_n_s_per_m),
                        ("key_press_force_n", key_press_force_n)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v} must be finite and > 0")
        if end_after_release_s is not None and not (math.isfinite(end_after_release_s) and end_after_release_s >= 0):
            raise ValueError(f"end_after_release_s={end_after_release_s} must be >= 0 or None")
        self.dt_s = sc.dt_s
        self.max_force_n = float(sc.world.device_f_max_n)
        self.start_m = np.array(_start_position(sc), dtype=np.float64)
        half = sc.world.device_workspace_m / 2.0
        n = np.asarray(sc.world.normal, dtype=np.float64)
        e = plane_basis(*sc.world.normal)
        self._basis = np.array([e[:3], e[3:], n])  # rows: e1, e2, n (world -> plane coordinates)
        h_start = float(n @ self.start_m) - sc.world.offset_m  # start height above the surface
        self.lo = np.array([-half, -half, -(h_start + depth_below_m)])  # relative to the start, plane coordinates
        self.hi = np.array([half, half, half])
        self.v_max = float(v_max_m_per_s)
        self.b_release = float(release_damping_n_s_per_m)
        self.f_press = float(key_press_force_n)
        self.end_after_release_s = end_after_release_s
        self.feed = feed
        self.x = self.start_m.copy()
        self.v = np.zeros(3)
        self._force = np.zeros(3)
        self._seq = 0
        self._epoch = -1
        self._t_last_in = -math.inf
        self.period_s = 1.0 / 60.0  # input period estimate [s]
        self._ramp_v = np.zeros(3)
        self._ramp_to = self.x.copy()
        self._ramp_left = 0  # ticks
        self._ticks_since_input = 0
        self._hand_holds = False  # the last input was keys: the hand holds the handle (yields above f_press)
        self._started = False
        self._touched = False
        self._free_ticks = 0
        self._done = False
        self.touches_to_end = len(sc.world.areas) if sc.operator.task == "liver" else 1
        self.touches = 0  # touches ended (force back to zero for end_after_release_s)
        self.released_ticks = 0  # ticks the handle spent released (page gone)

    def attach(self, feed) -> None:
        self.feed = feed

    # ---- HapticDevice

    def read(self) -> tuple[Vec3, Vec3]:
        p = None if self.feed is None else self.feed.pointer
        if not self._started:  # the robot is not following yet: the handle waits at the start
            if p is not None:
                self._seq = p.seq
            self.v[:] = 0.0
        elif p is None or not p.connected:
            self._release()
        else:
            if p.epoch != self._epoch:  # control (re)gained: start from where the handle is
                self._epoch = p.epoch
                self._ramp_left = 0
            if p.seq != self._seq:
                self._ticks_since_input = 0
            else:
                self._ticks_since_input += 1
            if p.keys:
                self._ramp_left = 0
                self._seq = p.seq
                self._hand_holds = True
                if self._ticks_since_input * self.dt_s <= self.KEY_HOLD_S:
                    self._move(self._key_velocity(np.asarray(p.velocity_m_per_s, dtype=np.float64)))
                else:
                    self._yield()
            else:
                if p.seq != self._seq:
                    self._seq = p.seq
                    if p.dragging:
                        self._hand_holds = False
                        self._new_target(np.asarray(p.target_m, dtype=np.float64), p.t_recv_s)
                    else:
                        self._ramp_left = 0
                if self._hand_holds:
                    self._yield()
                else:
                    self._ramp_tick()
        x, v = self.x, self.v
        return (float(x[0]), float(x[1]), float(x[2])), (float(v[0]), float(v[1]), float(v[2]))

    def output(self, t_s: float, force_n: Vec3, display: Display) -> None:
        f = self._force
        f[0], f[1], f[2] = force_n
        if not self._started:
            return
        if self.feed is not None and self.feed.end_requested:
            self._done = True
        fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if fn > CONTACT_FORCE_N:
            self._touched = True
            self._free_ticks = 0
        elif self._touched and self.end_after_release_s is not None:
            self._free_ticks += 1
            if self._free_ticks * self.dt_s >= self.end_after_release_s:
                self.touches += 1
                self._touched = False
                if self.touches >= self.touches_to_end:
                    self._done = True

    def start(self, t_s: float) -> None:
        self._started = True

    @property
    def done(self) -> bool:
        return self._done

    def forces_off(self) -> None:
        """Nothing to turn off (no motor); the force shown on the page is the station's."""

    # ---- motion

    def _clamped(self, x: np.ndarray) -> np.ndarray:
        b = self._basis
        rel = np.clip(b @ (x - self.start_m), self.lo, self.hi)
        return self.start_m + b.T @ rel

    def _clamp(self) -> None:
        self.x = self._clamped(self.x)

    def _move(self, v: np.ndarray) -> None:
        n = float(np.linalg.norm(v))
        if n > self.v_max:
            v = v * (self.v_max / n)
        before = self.x.copy()
        self.x += v * self.dt_s
        self._clamp()
        self.v = (self.x - before) / self.dt_s

    def _key_velocity(self, v: np.ndarray) -> np.ndarray:
        """Key velocity [m/s] after the rendered force's push-back (module docstring: a bounded push)."""
        f = self._force
        fn = float(np.linalg.norm(f))
        if fn <= 0.0:
            return v
        u = f / fn  # out of the object
        v_in = -float(v @ u)  # key speed into the force
        if v_in <= 0.0:
            return v  # moving away or along: the key speed as it is
        return v + u * (v_in * min(fn / self.f_press, 2.0))

    def _yield(self) -> None:
        """Keys released (or not repeated) in contact: the hand holds the handle where it is but
        yields to a force above ``f_press`` (a model that stiffened under it), against the
        release damper, so the force returns to ``f_press`` (time constant ``b / k``)."""
        f = self._force
        fn = float(np.linalg.norm(f))
        if fn > self.f_press:
            self._move(f * ((fn - self.f_press) / (fn * self.b_release)))
        else:
            self.v[:] = 0.0

    def _release(self) -> None:
        """The handle let go: pushed out by the rendered force against a damper."""
        self.released_ticks += 1
        self._ramp_left = 0
        self._move(self._force / self.b_release)

    def _new_target(self, target: np.ndarray, t_recv_s: float) -> None:
        gap = t_recv_s - self._t_last_in
        self._t_last_in = t_recv_s
        if 0.0 < gap < 0.25:
            self.period_s += 0.2 * (min(max(gap, self.MIN_PERIOD_S), self.MAX_PERIOD_S) - self.period_s)
        target = self._clamped(target)
        d = target - self.x
        dist = float(np.linalg.norm(d))
        dur = max(self.period_s, dist / self.v_max, self.dt_s)
        n = max(1, int(math.ceil(dur / self.dt_s - 1e-9)))
        self._ramp_to = target
        self._ramp_v = d / (n * self.dt_s)
        self._ramp_left = n

    def _ramp_tick(self) -> None:
        if self._ramp_left > 0:
            self._ramp_left -= 1
            if self._ramp_left == 0:
                self.x = self._ramp_to.copy()
            else:
                self.x += self._ramp_v * self.dt_s
            self.v = self._ramp_v.copy()
        else:
            self.v[:] = 0.0
