"""The session configuration: what the OP proposes in the handshake and the TOP accepts.

One TOP serves many trials. Each OP session (one OP process run, or one
:class:`~mdteleop.rt.op.OpRuntime`) proposes its whole scenario (every section but
``network``: the real network or the relay sets the delay) in its HANDSHAKE
(:func:`session_blob`). The TOP (:class:`SessionPolicy`) accepts it within its own limits
(:class:`TopLimits`: actuator force, velocity, workspace, allowed methods), refuses it with
the reason otherwise, and resets its simulated world and station for it. Values the TOP was
started with explicitly (its scenario flags or ``--config`` file, :func:`pinned_values`)
pin the session: a proposal that differs is refused naming both values, so giving both
sides the same flags keeps working and giving the TOP no scenario flags lets every OP
choose. The OP checks that the TOP's answer echoes the digest of exactly its proposal.

Everything one station relies on from the other is therefore either negotiated (the session
configuration: method, shift limit, Δt policy and margin, measuring time Δt, the stiffness
map's areas, camera, device maximum force, TOP gains and safety times, seeds), checked
(protocol version, control rate, the TOP's limits and pinned values, the digest), or
measured (the clock offset, the round trip); ``docs/protocol.md`` §5 lists them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import ValidationError

from mdteleop.config import Scenario, first_error
from mdteleop.net.link import LinkConfig
from mdteleop.net.protocol import (
    METHOD_CODES,
    REASON_CONFIG,
    REASON_LIMIT,
    REASON_METHOD,
    REASON_MISMATCH,
    REASON_RATE,
    DecodeError,
    Handshake,
    methods_mask,
    pack_session,
    unpack_session,
)

SESSION_EXCLUDE = frozenset({"network"})  # the real network or the relay sets it


def session_config(sc: Scenario) -> dict:
    """The scenario as the OP proposes it (JSON-ready, SI): every section but ``network``."""
    return sc.model_dump(mode="json", exclude=set(SESSION_EXCLUDE))


def session_blob(sc: Scenario) -> bytes:
    """The HANDSHAKE session blob of a scenario; ``ValueError`` (one line) when it does not fit a datagram."""
    return pack_session(session_config(sc))


def scenario_from_session(config: dict) -> Scenario:
    """The scenario of a proposed session configuration (default network); ``ValidationError`` when invalid."""
    return Scenario.model_validate({k: v for k, v in config.items() if k not in SESSION_EXCLUDE})


def op_link_config(sc: Scenario) -> LinkConfig:
    """What an OP brings to the handshake: its rate and its proposal."""
    return LinkConfig(rate_hz=float(sc.rate_hz), session=session_blob(sc))


@dataclass(frozen=True)
class TopLimits:
    """What a TOP accepts, whatever an OP proposes (its own flags, not the scenario's).

    ``f_max_n`` [N] the largest actuator force (the session's ``top.f_max_n`` and the master
    device's maximum force, which the slave passes on, must not exceed it); ``v_max_m_per_s``
    [m/s] the largest reference velocity (the session's ``top.v_max_m_per_s`` and the simulated
    operator's approach velocity must not exceed it); ``workspace_m`` [m] half-width of the cube
    around the world origin the slave may move in (the start position, the task's surface
    points and the master device's workspace must lie inside; the station also clamps the
    reference to it); ``methods`` the methods an operator may use.
    """

    f_max_n: float = 40.0
    v_max_m_per_s: float = 1.0
    workspace_m: float = 0.5
    methods: tuple[str, ...] = tuple(METHOD_CODES)

    def __post_init__(self) -> None:
        for name in ("f_max_n", "v_max_m_per_s", "workspace_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v} must be finite and > 0")
        if not self.methods:
            raise ValueError("at least one method must be allowed")
        methods_mask(self.methods)  # names checked

    def info(self) -> bytes:
        """The HANDSHAKE_ACK info: these limits as JSON."""
        d = {"f_max_n": self.f_max_n, "v_max_m_per_s": self.v_max_m_per_s, "workspace_m": self.workspace_m,
             "methods": list(self.methods)}
        return json.dumps(d, sort_keys=True, separators=(",", ":")).encode()


def parse_info(info: bytes) -> dict | None:
    """The TOP's limits from a HANDSHAKE_ACK info (None when absent or not JSON)."""
    try:
        d = json.loads(bytes(info).decode("utf-8")) if info else None
    except (UnicodeDecodeError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def pinned_values(sc: Scenario, paths) -> dict[str, Any]:
    """{dotted path: value of ``sc`` (JSON form, SI)} for the given scenario paths (e.g. ``op.method``)."""
    d = sc.model_dump(mode="json")
    out = {}
    for path in paths:
        v: Any = d
        for key in path.split("."):
            v = v[key]
        out[path] = v
    return out


def given_paths(data: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths of every leaf of a (TOML or flag) mapping, ``network`` excluded."""
    out = []
    for k, v in data.items():
        path = f"{prefix}{k}"
        if not prefix and k in SESSION_EXCLUDE:
            continue
        if isinstance(v, Mapping):
            out += given_paths(v, path + ".")
        else:
            out.append(path)
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or isinstance(b, str) or a is None or b is None:
        return a == b
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        la = list(a) if isinstance(a, (list, tuple)) else [a]
        lb = list(b) if isinstance(b, (list, tuple)) else [b]
        return len(la) == len(lb) and all(_same(x, y) for x, y in zip(la, lb))
    a, b = float(a), float(b)
    return abs(a - b) <= 1e-9 * max(abs(a), abs(b), 1e-12)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list):
        return ",".join(_fmt(x) for x in v)
    return str(v)


@dataclass
class SessionPolicy:
    """The TOP's judgement of proposed sessions: its rate, its :class:`TopLimits` and the values
    it pins. :meth:`judge` is the link's ``accept_session`` callback; accepted scenarios are
    kept by digest (the last few) for :meth:`scenario`. ``virtual_scene``: the TOP's robot
    simulates its environment (``RobotBackend.virtual_scene``), so a session may use the
    virtual scene (the paper's Experiment A: the stiffness reported at contact, Δt = 0)."""

    rate_hz: float
    limits: TopLimits = field(default_factory=TopLimits)
    pinned: Mapping[str, Any] = field(default_factory=dict)
    max_kept: int = 8
    virtual_scene: bool = False

    def __post_init__(self) -> None:
        self._accepted: dict[bytes, Scenario] = {}

    def judge(self, h: Handshake) -> tuple[int, str] | None:
        """The link's ``accept_session``: None (accepted, kept by digest) or (REASON_* code, reason).
        Never raises: it runs inside the TOP's control tick."""
        try:
            sc = scenario_from_session(unpack_session(h.session))
        except DecodeError as e:
            return REASON_CONFIG, f"invalid session configuration: {e}"
        except ValidationError as e:
            return REASON_CONFIG, f"invalid session configuration: {first_error(e)}"
        except Exception as e:  # noqa: BLE001 - whatever an authenticated peer proposes, the TOP keeps running
            return REASON_CONFIG, f"invalid session configuration ({type(e).__name__}: {' '.join(str(e).split())[:120]})"
        try:
            why = self.check(sc)
        except Exception as e:  # noqa: BLE001
            return REASON_CONFIG, f"cannot check the session configuration ({type(e).__name__}: {e})"
        if why is None:
            if len(self._accepted) >= self.max_kept:
                del self._accepted[next(iter(self._accepted))]
            self._accepted[h.digest] = sc
        return why

    def scenario(self, digest: bytes) -> Scenario | None:
        """The accepted scenario of a session digest."""
        return self._accepted.get(digest)

    def check(self, sc: Scenario) -> tuple[int, str] | None:
        """None when the TOP accepts ``sc``, else (REASON_* code, one-line reason)."""
        lim = self.limits
        if abs(sc.rate_hz - self.rate_hz) > 1e-9 * self.rate_hz:
            return REASON_RATE, (f"rate_hz mismatch: op {sc.rate_hz:g}, top {self.rate_hz:g} "
                                 "(the TOP's loop runs at its own --rate)")
        if sc.world.scene != "measured" and not self.virtual_scene:
            return REASON_CONFIG, (f"world.scene {sc.world.scene}: this TOP's robot touches a real object and measures "
                                   "its stiffness with its force sensor (a virtual scene needs a simulated world: "
                                   "--robot sim or mujoco)")
        if sc.op.method not in lim.methods:
            return REASON_METHOD, f"method {sc.op.method} is not allowed by the TOP (allowed: {', '.join(lim.methods)})"
        mine = sc.model_dump(mode="json")
        for path, want in self.pinned.items():
            have: Any = mine
            for key in path.split("."):
                have = have[key]
            if not _same(have, want):
                return REASON_MISMATCH, f"{path.rsplit('.', 1)[-1]} mismatch: op {_fmt(have)}, top {_fmt(want)}"
        for what, v, limit, flag in (
                ("top.f_max_n", sc.top.f_max_n, lim.f_max_n, "--max-force"),
                ("world.device_f_max_n", sc.world.device_f_max_n, lim.f_max_n, "--max-force"),
                ("top.v_max_m_per_s", sc.top.v_max_m_per_s, lim.v_max_m_per_s, "--max-velocity"),
                ("operator.velocity_m_per_s", sc.operator.velocity_m_per_s, lim.v_max_m_per_s, "--max-velocity")):
            if v > limit * (1 + 1e-9):
                return REASON_LIMIT, f"{what} {v:g} exceeds the TOP's limit {limit:g} ({flag}; propose at most that)"
        from mdteleop.sim.runner import task_geometry

        targets, start = task_geometry(sc)
        w = lim.workspace_m
        dev = sc.world.device_workspace_m
        for name, pts, margin in (("the start position", np.asarray([start]), dev), ("a task surface point", targets, 0.0)):
            for x in pts:
                if np.any(np.abs(x) + margin > w * (1 + 1e-9)):
                    extent = "" if margin == 0.0 else f" with the device workspace of +/- {dev:g} m around it"
                    return REASON_LIMIT, (f"{name} ({', '.join(f'{c:.3g}' for c in x)}) m{extent} leaves the TOP's "
                                          f"workspace of +/- {w:g} m (--workspace)")
        return None


PROBE_TIMEOUT_S = 5.0  # [s] default wait for a TOP's answer to one probe (HANDSHAKE is repeated every 0.25 s)


class ProbeError(RuntimeError):
    """The TOP could not be asked (no answer in time, a link-level mismatch of ours)."""


def probe_session(address: str, psk: bytes, sc: Scenario, *, timeout_s: float = PROBE_TIMEOUT_S) -> str | None:
    """Ask the TOP at ``address`` ("HOST:PORT") whether it would accept the session ``sc``
    (its proposal, :func:`session_blob`), without starting it: the handshake stops at the
    TOP's answer (``Link(confirm=False)``), so the TOP establishes nothing and its world,
    station and current session stay as they are. Returns None (accepted: the answer echoes
    the proposal's digest) or the TOP's one-line reason for refusing it; ``ProbeError``
    when no answer comes within ``timeout_s`` [s] (wrong address or key, TOP not running:
    a datagram of another key is dropped unanswered). Blocks: for tools, never a control loop."""
    import time

    from mdteleop.net.link import Link, LinkState
    from mdteleop.net.udp import UdpEndpoint, parse_hostport

    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"timeout_s={timeout_s} must be > 0")
    host, port = parse_hostport(address, what="TOP address")
    ep = UdpEndpoint(("::", 0) if ":" in host else ("0.0.0.0", 0), psk, "op", peer=(host, port))  # as OpRuntime binds
    try:
        link = Link(ep, op_link_config(sc), confirm=False)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            link.service()
            if link.state is LinkState.ACCEPTED:
                return None
            if link.state is LinkState.REJECTED:
                why = link.reject_reason or "refused"
                return why.removeprefix("peer refused the connection: ")
            ep.wait(0.05)
        raise ProbeError(f"no answer from the TOP at {address} within {timeout_s:g} s (is 'mdteleop top' running "
                         "there, with the same key file?)")
    finally:
        ep.close()
