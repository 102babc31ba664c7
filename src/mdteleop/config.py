"""Typed, validated configuration (SPEC §1-5), with unit strings converted to SI here.

A ``Scenario`` describes one trial: network, OP, TOP, world (environment, slave,
sensors, camera, master device) and the simulated operator. Every field is SI with the
unit in its name; strings such as ``"200 ms"`` are accepted and converted. Defaults are
documented with their source; where no source exists the value is an engineering choice
and says so. ``Scenario.from_toml(path)`` reads a scenario file (see
``examples/scenario.toml``).
"""

from __future__ import annotations

import math
import tomllib
import warnings
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictInt,
    ValidationError,
    field_validator,
    model_validator,
)

from mdteleop.units import parse_quantity


def _q(dim: str):
    def conv(v: Any) -> float:
        return parse_quantity(v, dim)
    return BeforeValidator(conv)


def _not_bool(v: Any) -> Any:
    if isinstance(v, bool):
        raise ValueError(f"expected a number, got the boolean {v!r}")
    return v


Number = Annotated[float, BeforeValidator(_not_bool)]  # a plain float; true/false are not numbers
Seconds = Annotated[float, _q("time")]
Meters = Annotated[float, _q("length")]
MetersPerSecond = Annotated[float, _q("velocity")]
Newtons = Annotated[float, _q("force")]
NewtonsPerMeter = Annotated[float, _q("stiffness")]
NewtonSecondsPerMeter = Annotated[float, _q("damping")]
Hertz = Annotated[float, _q("frequency")]
Kilograms = Annotated[float, _q("mass")]
Fraction = Annotated[float, _q("fraction")]
Radians = Annotated[float, _q("angle")]


def _positive_stiffness(v: float | list[float], what: str) -> float | list[float]:
    """A stiffness, or one per area, must be > 0 (a zero-stiffness surface renders nothing)."""
    for x in v if isinstance(v, list) else [v]:
        if not x > 0.0:
            raise ValueError(f"{what} must be > 0 N/m, got {x}")
    return v


class _Base(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class NetworkConfig(_Base):
    """Channels between OP and TOP (SPEC §4). ``delay_s`` is the round trip Td, split
    equally unless ``delay_forward_s``/``delay_backward_s`` are given. One direction given:
    the other is the rest of ``delay_s``. Both given: they are the round trip, and
    ``delay_s`` is set to their sum (an explicit ``delay_s`` must agree with it)."""

    delay_s: Seconds = Field(0.2, ge=0.0, le=10.0)
    delay_forward_s: Seconds | None = Field(None, ge=0.0, le=10.0)
    delay_backward_s: Seconds | None = Field(None, ge=0.0, le=10.0)
    jitter_s: Seconds = Field(0.0, ge=0.0, le=1.0)
    reorder: StrictBool = False
    loss: Fraction = Field(0.0, ge=0.0, lt=1.0)
    burst: StrictBool = False
    burst_len: Number = Field(5.0, ge=1.0, le=1e6, description="mean burst length [packets] of the Gilbert-Elliott model")
    duplicate: Fraction = Field(0.0, ge=0.0, lt=1.0)

    @model_validator(mode="after")
    def _split(self):
        f, b = self.delay_forward_s, self.delay_backward_s
        if f is not None and b is not None:
            if "delay_s" in self.model_fields_set and abs(f + b - self.delay_s) > 1e-9:
                raise ValueError(f"delay_forward_s {f:g} s + delay_backward_s {b:g} s differ from the round "
                                 f"trip delay_s {self.delay_s:g} s (give the round trip or both directions)")
            self.__dict__["delay_s"] = f + b  # the round trip the channels have (no re-validation loop)
        elif f is not None or b is not None:
            name, v = ("delay_forward_s", f) if f is not None else ("delay_backward_s", b)
            if v > self.delay_s + 1e-12:
                raise ValueError(f"{name} {v:g} s exceeds the round trip delay_s {self.delay_s:g} s")
        return self

    def _direction(self, own: float | None, other: float | None) -> float:
        if own is not None:
            return own
        if other is not None:
            return max(0.0, self.delay_s - other)
        return self.delay_s / 2.0

    @property
    def forward_s(self) -> float:
        return self._direction(self.delay_forward_s, self.delay_backward_s)

    @property
    def backward_s(self) -> float:
        return self._direction(self.delay_backward_s, self.delay_forward_s)

    @property
    def round_trip_s(self) -> float:
        return self.forward_s + self.backward_s


METHODS: tuple[str, ...] = ("mmt", "mdt", "mdt-dt")
"""The OP's methods (``OpConfig.method``):

* ``mmt``: model-mediated teleoperation, the plane rendered where it was estimated (x_limit = 0);
* ``mdt``: the paper's model-displaced teleoperation, the plane shifted by the master's motion
  over the estimated round trip T̂d (Eq. 4, §3.1; Experiments A and B, §4);
* ``mdt-dt``: mdteleop's extension, the shift taken over T̂d + Δt + ``margin_s`` so that the
  measured stiffness is at the OP when its contact begins (the paper notes Δt "must be taken
  into account when the model-jump effect needs to be completely avoided", §3.1, but neglects
  it in its experiments, §4.2).
"""

METHOD_LABELS: dict[str, str] = {"mmt": "MMT", "mdt": "MDT", "mdt-dt": "MDT-DT"}
"""Short names of the methods in tables and figures."""
METHOD_TITLES: dict[str, str] = {"mmt": "MMT", "mdt": "MDT (the paper's: shift over T̂d)",
                                 "mdt-dt": "MDT-DT (extension: shift over T̂d + Δt + margin)"}
"""One-line titles of the methods (figure panels)."""


class OpConfig(_Base):
    """Operator station (SPEC §2). ``method``: one of :data:`METHODS`.

    A scenario file of an earlier version may still say ``include_dt`` (the flag that made MDT
    compensate T̂d + Δt, on by default): accepted for one release with a FutureWarning,
    ``include_dt = true`` with ``method = "mdt"`` is ``method = "mdt-dt"``, ``include_dt = false``
    with ``"mdt-dt"`` is ``"mdt"``.
    """

    method: Literal["mmt", "mdt", "mdt-dt"] = "mdt"
    limit_m: Meters = Field(0.05, ge=0.0, le=1.0, description="x_limit, maximum plane shift")
    video_extra_s: Seconds = Field(0.0, ge=0.0, le=1.0, description="extra video latency to compensate")
    margin_s: Seconds = Field(0.005, ge=0.0, le=0.5, description=(
        "added to Δt by method mdt-dt: covers the TOP's contact detection and force-sensor lag, so the "
        "measured stiffness is at the OP when its contact begins (engineering choice, 5 ms)"))
    k_init_n_per_m: NewtonsPerMeter | list[NewtonsPerMeter] = Field(
        500.0, description="prior stiffness per area (scalar: all areas); paper: k_p(init)")
    damping_n_s_per_m: NewtonSecondsPerMeter = Field(0.0, ge=0.0, le=100.0)
    delay_alpha: Number = Field(0.02, gt=0.0, le=1.0, description="EWMA weight per round-trip sample")
    delay_max_rate: Number = Field(0.5, gt=0.0, description="max change of the delay estimate [s/s]")
    stale_s: Seconds = Field(0.5, gt=0.0, description="link stale after this long without telemetry")
    ramp_s: Seconds = Field(0.2, ge=0.0, description="force ramp on link loss and return")

    @field_validator("k_init_n_per_m")
    @classmethod
    def _k_pos(cls, v):
        return _positive_stiffness(v, "k_init")

    @model_validator(mode="before")
    @classmethod
    def _legacy_include_dt(cls, data: Any) -> Any:
        """``include_dt`` of an earlier version, folded into ``method`` (one release)."""
        if not isinstance(data, dict) or "include_dt" not in data:
            return data
        data = dict(data)
        include = data.pop("include_dt")
        if not isinstance(include, bool):
            raise ValueError(f"include_dt (deprecated) must be true or false, got {include!r}")
        method = data.get("method", "mdt")
        if method == "mdt" and include:
            data["method"] = "mdt-dt"
        elif method == "mdt-dt" and not include:
            data["method"] = "mdt"
        warnings.warn(f"op.include_dt is deprecated and will be removed in the next release: MDT compensates "
                      f"T̂d only (method 'mdt', the paper's); T̂d + Δt is method 'mdt-dt'; read as method "
                      f"{data.get('method', 'mdt')!r}", FutureWarning, stacklevel=2)
        return data

    @property
    def displaced(self) -> bool:
        """The plane is displaced (``mdt`` or ``mdt-dt``)."""
        return self.method != "mmt"

    @property
    def shift_limit_m(self) -> float:
        """x_limit as the OP applies it [m]: 0 for MMT."""
        return self.limit_m if self.displaced else 0.0


class TopConfig(_Base):
    """Teleoperator station (SPEC §3). Gains are engineering choices for a 1 kg slave."""

    kp_n_per_m: NewtonsPerMeter = Field(4000.0, gt=0.0)
    kd_n_s_per_m: NewtonSecondsPerMeter = Field(126.0, ge=0.0, description="critical damping for 1 kg")
    kd_contact_n_s_per_m: NewtonSecondsPerMeter = Field(30.0, ge=0.0)
    f_thresh_n: Newtons = Field(0.5, ge=0.0, description="F_thresh of Eq. (2), cap of the normal PD force")
    f_max_n: Newtons = Field(40.0, gt=0.0)
    v_max_m_per_s: MetersPerSecond = Field(1.0, gt=0.0)
    contact_force_n: Newtons = Field(0.05, gt=0.0, description="measured force that means contact")
    contact_margin_m: Meters = Field(0.001, ge=0.0)
    measuring_time_s: Seconds = Field(0.05, gt=0.0, le=2.0, description="Δt, stiffness measuring time")
    min_samples: StrictInt = Field(10, ge=3, le=100000)
    release_rel_std: Number = Field(0.0, ge=0.0, description="early release at this relative std (0: off)")
    deadband_rel: Fraction = Field(0.10, ge=0.0, description="update deadband, about the stiffness JND")
    update_rel_std: Number = Field(0.02, gt=0.0, description="a sent estimate is replaced only at this relative std or better")
    rls_lambda: Number = Field(0.999, gt=0.5, le=1.0)
    k_min_n_per_m: NewtonsPerMeter = Field(10.0, gt=0.0)
    k_max_n_per_m: NewtonsPerMeter = Field(1e5, gt=0.0)
    repeat_count: StrictInt = Field(3, ge=1, le=100, description="sends of each model update (against loss)")
    repeat_interval_s: Seconds = Field(0.01, gt=0.0)
    refresh_s: Seconds = Field(0.25, ge=0.0, description="periodic resend of the whole model (0: off)")
    update_min_interval_s: Seconds = Field(0.02, ge=0.0)
    plane_deadband_m: Meters = Field(0.0005, ge=0.0)
    plane_deadband_rad: Radians = Field(0.01, ge=0.0)
    min_fit_points: StrictInt = Field(12, ge=3, le=64, description="the fit uses the last 64 hits")
    watchdog_s: Seconds = Field(0.02, gt=0.0, description="no valid command this long: hold")
    stop_s: Seconds = Field(0.2, ge=0.0, description="hold this long: safe stop until re-armed")
    max_cmd_age_s: Seconds = Field(2.5, gt=0.0, le=60.0, description="commands older than this by the synchronised "
                                   "clock are rejected")
    max_cmd_late_s: Seconds = Field(0.1, gt=0.0, le=10.0, description=(
        "a command whose age exceeds the fastest path's by more than this is late and rejected "
        "(freshness by the send time: commands queued behind a stall never count as fresh); "
        "engineering choice, well above the jitter of the links the runtime is meant for"))


class WorldConfig(_Base):
    """Remote environment, slave, sensors, camera and the master device (SPEC §3.2-3.4, §5)."""

    normal: tuple[Number, Number, Number] = (0.0, 0.0, 1.0)
    offset_m: Meters = 0.0
    stiffness_n_per_m: NewtonsPerMeter | list[NewtonsPerMeter] = Field(
        2500.0, description="per area along the plane's first axis (scalar: one area)")
    area_width_m: Meters = Field(0.04, gt=0.0)
    area_depth_m: Meters = Field(0.12, gt=0.0)
    damping_n_s_per_m: NewtonSecondsPerMeter = Field(2.0, ge=0.0)
    contact_model: Literal["kelvin-voigt", "hunt-crossley"] = "kelvin-voigt"
    scene: Literal["measured", "virtual"] = Field("measured", description=(
        "how the TOP gets the stiffness: 'measured' by its force sensor (RLS, first estimate after "
        "Δt = top.measuring_time_s); 'virtual': a virtual environment reports the stiffness of the area "
        "the slave touches at contact, Δt = 0 (the paper's Experiment A, §4.1.1; simulator only)"))
    hc_lambda_n_s_per_m2: Number = Field(500.0, ge=0.0)
    slave_mass_kg: Kilograms = Field(1.0, gt=0.0)
    slave_b_n_s_per_m: NewtonSecondsPerMeter = Field(5.0, ge=0.0)
    force_noise_n: Newtons = Field(0.01, ge=0.0, description="JR3-class sensor noise (engineering value)")
    force_bias_n: tuple[Number, Number, Number] = (0.0, 0.0, 0.0)
    force_cutoff_hz: Hertz = Field(200.0, ge=0.0)
    distance_noise_m: Meters = Field(0.0005, ge=0.0)
    distance_noise_rel: Fraction = Field(0.005, ge=0.0)
    distance_min_m: Meters = Field(0.04, ge=0.0, description="Phidgets IR range 4-30 cm (paper)")
    distance_max_m: Meters = Field(0.30, gt=0.0)
    distance_rate_hz: Hertz = Field(50.0, gt=0.0)
    fps: Hertz = Field(30.0, gt=0.0, le=10000.0)
    camera_latency_s: Seconds = Field(0.0, ge=0.0, le=1.0)
    device_mass_kg: Kilograms = Field(0.15, gt=0.0, description="device plus hand effective mass")
    device_b_n_s_per_m: NewtonSecondsPerMeter = Field(0.5, ge=0.0)
    device_f_max_n: Newtons = Field(10.0, gt=0.0)
    device_resolution_m: Meters = Field(1e-5, ge=0.0)
    device_workspace_m: Meters = Field(0.25, gt=0.0)
    device_vel_cutoff_hz: Hertz = Field(100.0, ge=0.0)

    @field_validator("stiffness_n_per_m")
    @classmethod
    def _k_pos(cls, v):
        return _positive_stiffness(v, "stiffness")

    @field_validator("normal")
    @classmethod
    def _unit(cls, v):
        n = math.sqrt(sum(c * c for c in v))
        if not n > 1e-9 or not all(math.isfinite(c) for c in v):
            raise ValueError(f"normal must be a non-zero finite vector, got {v}")
        return tuple(c / n for c in v)

    @property
    def areas(self) -> list[float]:
        return list(self.stiffness_n_per_m) if isinstance(self.stiffness_n_per_m, list) else [self.stiffness_n_per_m]


class OperatorConfig(_Base):
    """Simulated operator (SPEC §5). Each default names its source.

    * hand impedance ~300 N/m, 5 N s/m: order of the stiffness and damping of a hand
      holding a stylus (Hajian & Howe 1997, fingertip impedance; Kuchenbecker et al. 2003).
    * reaction times: simple reaction to a touch cue ~0.15 s, to a visual cue ~0.19 s
      (classic simple-RT values, e.g. Welford 1980; touch faster than vision).
    * force detection threshold 0.05 N (absolute force thresholds of the hand are tens
      of mN; Jones & Lederman 2006).
    * Weber fraction for force 0.07 (Jones 1989: 7 %); for stiffness 0.2 (Jones & Hunter
      1990: ~23 %; Tan et al. 1995: 22 %).
    * sensorimotor delay of force regulation 0.1 s (long-latency response, 50-100+ ms).
    * target force 2 N and press time 0.8 s: the task asks to stay below 4 N (paper §4.2);
      half the limit is a plausible aim. Engineering choice.
    * visual anticipation (slow to 40 % when the seen gap < 1.5 cm), move-and-wait and
      hover 2 cm: task strategy (Ferrell 1965 for move-and-wait). Engineering choices.
    """

    task: Literal["press", "liver"] = "press"
    hand_k_n_per_m: NewtonsPerMeter = Field(300.0, gt=0.0)
    hand_b_n_s_per_m: NewtonSecondsPerMeter = Field(5.0, ge=0.0)
    velocity_m_per_s: MetersPerSecond = Field(0.20, gt=0.0, le=2.0, description=(
        "approach velocity; default 20 cm/s, one of Experiment A's target velocities (paper §4.1)"))
    rt_haptic_s: Seconds = Field(0.15, ge=0.0, le=2.0)
    rt_visual_s: Seconds = Field(0.19, ge=0.0, le=2.0)
    react_visual: StrictBool = True
    f_detect_n: Newtons = Field(0.05, gt=0.0)
    weber_force: Fraction = Field(0.07, ge=0.0)
    weber_stiffness: Fraction = Field(0.2, ge=0.0)
    f_target_n: Newtons = Field(2.0, gt=0.0)
    force_gain_m_per_s_per_n: Number = Field(0.02, gt=0.0)
    perception_delay_s: Seconds = Field(0.1, ge=0.0, le=1.0)
    press_time_s: Seconds = Field(0.8, gt=0.0)
    v_release_m_per_s: MetersPerSecond = Field(0.15, gt=0.0)
    release_height_m: Meters = Field(0.05, gt=0.0)
    start_height_m: Meters = Field(0.10, gt=0.0, description="Experiment A: start 10 cm above the plane")
    anticipate: StrictBool | None = Field(None, description="default: True for the liver task, False for press")
    slow_gap_m: Meters = Field(0.015, ge=0.0)
    slow_factor: Number = Field(0.4, gt=0.0, le=1.0)
    move_and_wait: StrictBool | None = Field(None, description="default: True for the liver task, False for press")
    wait_tol_m: Meters = Field(0.005, gt=0.0)
    hover_height_m: Meters = Field(0.02, gt=0.0)
    v_move_m_per_s: MetersPerSecond = Field(0.15, gt=0.0)
    idle_s: Seconds = Field(0.5, ge=0.0)
    categories_n_per_m: list[NewtonsPerMeter] = Field(default_factory=lambda: [100.0, 500.0, 2500.0])


# The simulator integrates the slave and the master device with semi-implicit (symplectic)
# Euler at the control period dt (sim.world). For a mass m with stiffness k and damping b the
# one-step map x' = x + dt v', v' = v + dt (-k x - b v) / m has its eigenvalues inside the unit
# circle iff b dt < 2 m and k dt^2 + 2 b dt < 4 m. Stable is not truthful: near the limit the
# simulated contact rings at the Nyquist frequency. The simulator accepts a quarter of the
# limit, k dt^2 + 2 b dt <= m (undamped: omega dt <= 1, the simulated frequency
# 2 asin(omega dt / 2) / dt then within 5 % of the true one); a stiffer object needs a higher
# rate or a heavier slave.
INTEGRATOR_FRACTION = 0.25  # of the semi-implicit Euler stability limit


def integrator_stiffness_bound(mass_kg: float, damping_n_s_per_m: float, dt_s: float, other_n_per_m: float = 0.0) -> float:
    """The largest stiffness [N/m] (besides ``other_n_per_m`` acting in parallel) that the
    simulator integrates truthfully on a mass [kg] with total damping [N s/m] at time step
    ``dt_s`` [s]: ``(k + other) dt^2 + 2 b dt <= m``; negative when the damping alone is too much."""
    return (4.0 * INTEGRATOR_FRACTION * mass_kg - 2.0 * damping_n_s_per_m * dt_s) / dt_s**2 - other_n_per_m


class Scenario(_Base):
    """One trial."""

    rate_hz: Hertz = Field(1000.0, ge=100.0, le=10000.0)
    max_duration_s: Seconds = Field(20.0, gt=0.0, le=600.0)
    seed: StrictInt = Field(0, ge=0, lt=2**64, description="random seed (an integer; true/false are refused)")
    network: NetworkConfig = Field(default_factory=NetworkConfig)
    op: OpConfig = Field(default_factory=OpConfig)
    top: TopConfig = Field(default_factory=TopConfig)
    world: WorldConfig = Field(default_factory=WorldConfig)
    operator: OperatorConfig = Field(default_factory=OperatorConfig)

    @model_validator(mode="after")
    def _consistent(self):
        n = len(self.world.areas)
        k = self.op.k_init_n_per_m
        if isinstance(k, list) and len(k) != n:
            raise ValueError(f"k_init has {len(k)} values but the world has {n} areas")
        self._check_integrator()
        return self

    def _check_integrator(self) -> None:
        """Refuse what the simulator cannot integrate truthfully (see INTEGRATOR_FRACTION)."""
        dt, w, t, o = self.dt_s, self.world, self.top, self.operator
        rate = f"{self.rate_hz:g} Hz"
        why = "(k + k_parallel) dt^2 + 2 b dt <= m, a quarter of the semi-implicit Euler stability limit"
        b_slave = w.slave_b_n_s_per_m + t.kd_n_s_per_m + t.kd_contact_n_s_per_m + w.damping_n_s_per_m
        k_slave = integrator_stiffness_bound(w.slave_mass_kg, b_slave, dt, t.kp_n_per_m)
        if k_slave <= 0.0:
            raise ValueError(f"rate_hz {rate} is too low for the slave: a {w.slave_mass_kg:g} kg slave with "
                             f"{b_slave:g} N s/m of damping and kp {t.kp_n_per_m:g} N/m is not integrated truthfully ({why})")
        k_env = max(w.areas)
        if k_env > k_slave:
            raise ValueError(f"world.stiffness_n_per_m {k_env:g} N/m exceeds {k_slave:.3g} N/m, the largest the simulator "
                             f"integrates truthfully at {rate} with a {w.slave_mass_kg:g} kg slave ({why}); use a "
                             "higher rate_hz or a heavier slave")
        b_dev = w.device_b_n_s_per_m + self.op.damping_n_s_per_m + o.hand_b_n_s_per_m
        k_dev = integrator_stiffness_bound(w.device_mass_kg, b_dev, dt, o.hand_k_n_per_m)
        k_init = max(self.op.k_init_n_per_m) if isinstance(self.op.k_init_n_per_m, list) else self.op.k_init_n_per_m
        if k_init > k_dev or min(t.k_max_n_per_m, k_env) > k_dev:
            what = (f"op.k_init_n_per_m {k_init:g} N/m" if k_init > k_dev else
                    f"the largest stiffness the OP may render, min(top.k_max_n_per_m, world.stiffness_n_per_m) = "
                    f"{min(t.k_max_n_per_m, k_env):g} N/m,")
            raise ValueError(f"{what} exceeds {k_dev:.3g} N/m, the largest the simulated master device "
                             f"({w.device_mass_kg:g} kg with the hand) integrates truthfully at {rate} ({why})")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def stiffness_latency_s(self) -> float:
        """Δt [s]: how long after the slave's contact the TOP has the stiffness, the Δt that
        method ``mdt-dt`` compensates: ``top.measuring_time_s``, 0 in the virtual scene."""
        return 0.0 if self.world.scene == "virtual" else self.top.measuring_time_s

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> "Scenario":
        data = tomllib.loads(Path(path).read_text())
        _deep_update(data, overrides)
        return cls.model_validate(data)


def _deep_update(base: dict, upd: dict) -> dict:
    for k, v in upd.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _deep_update(base[k], v)
        else:
            base[k] = v
    return base


def first_error(exc: ValidationError) -> str:
    """One line naming the bad field and value."""
    e = exc.errors()[0]
    loc = ".".join(str(x) for x in e["loc"])
    inp = e.get("input")
    msg = e["msg"].removeprefix("Value error, ")
    if not loc:  # a check across fields: its message names them
        return msg
    if isinstance(inp, dict) or "got" in msg:
        return f"{loc}: {msg}"
    return f"{loc}: {msg} (got {inp!r})"
