"""Starting the console for an OP process (``mdteleop op --console`` and ``mdteleop console``)."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys

from mdteleop import __version__
from mdteleop.config import METHOD_LABELS, Scenario
from mdteleop.console import feed as F

CONSOLE_STOP_S = 3.0  # [s] the console process gets to finish when the OP exits


def require_server_library() -> None:
    """``ImportError`` with one line when the console's server library is missing."""
    try:
        import aiohttp  # noqa: F401
    except ImportError:
        raise ImportError("the console needs aiohttp: pip install 'aiohttp>=3.9'") from None


def op_hello(sc: Scenario, device: str, force_limit_n: float) -> dict:
    """What the page needs to know about the OP and the scene (SI units)."""
    from mdteleop.sim import runner as R

    _, start = R.task_geometry(sc)
    w = sc.world
    return {
        "station": "op", "software": f"mdteleop {__version__}", "device": device,
        "method": sc.op.method, "method_label": METHOD_LABELS[sc.op.method], "limit_m": sc.op.shift_limit_m,
        "margin_s": sc.op.margin_s, "measuring_time_s": sc.top.measuring_time_s,
        "rate_hz": sc.rate_hz, "fps": w.fps, "f_max_n": w.device_f_max_n, "force_limit_n": force_limit_n,
        "workspace_m": w.device_workspace_m, "start_m": list(start), "task": sc.operator.task,
        "world": {"normal": list(w.normal), "offset_m": w.offset_m, "area_width_m": w.area_width_m,
                  "area_depth_m": w.area_depth_m, "n_areas": len(w.areas)},
        "k_init_n_per_m": sc.op.k_init_n_per_m, "max_duration_s": sc.max_duration_s,
    }


def result_summary(payload: dict) -> dict:
    """The part of the OP's ``--json`` result the console lists (scalar metrics, runtime flags)."""
    m = payload.get("metrics", {})
    rt = payload.get("runtime", {})
    cfg = payload.get("config", {})
    scal = {k: v for k, v in m.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
            and (not isinstance(v, float) or math.isfinite(v))}
    return {"metrics": scal, "completed": rt.get("completed"), "valid": rt.get("valid"), "failure": rt.get("failure"),
            "method": cfg.get("op", {}).get("method"), "delay_est_s": rt.get("delay_est_s"),
            "loop": {k: (rt.get("loop") or {}).get(k) for k in ("ticks", "missed", "jitter_p99_us", "gap_max_ms")}}


class ConsoleProcess:
    """The console server as a child process of the OP: a listening socket and the console end of
    the feed are inherited; the token travels in the environment (not on the command line,
    which other users can read)."""

    def __init__(self, listen: socket.socket, feed_end: socket.socket, token: str, *, force_limit_n: float,
                 allow_remote: bool) -> None:
        from mdteleop.console.server import TOKEN_ENV

        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env[TOKEN_ENV] = token
        feed_end.set_inheritable(True)
        listen.set_inheritable(True)
        args = [sys.executable, "-m", "mdteleop.console.server", "--listen-fd", str(listen.fileno()),
                "--feed-fd", str(feed_end.fileno()), "--force-limit", repr(float(force_limit_n))]
        if allow_remote:
            args.append("--allow-remote")
        self.proc = subprocess.Popen(args, pass_fds=[listen.fileno(), feed_end.fileno()], stdin=subprocess.DEVNULL, env=env)
        feed_end.close()
        listen.close()  # the child serves it; the parent keeps no copy

    def close(self) -> None:
        p = self.proc
        if p.poll() is None:
            try:
                p.wait(CONSOLE_STOP_S)  # it exits by itself shortly after the feed closed
            except subprocess.TimeoutExpired:
                p.terminate()
                try:
                    p.wait(CONSOLE_STOP_S)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def open_feed(fd: int) -> F.OpConsoleFeed:
    """The OP end of a feed inherited as file descriptor ``fd`` (``mdteleop console`` starts the OP so)."""
    try:
        sock = socket.socket(fileno=fd)
    except OSError as e:
        raise ValueError(f"--console-feed-fd {fd}: not an open socket ({e.strerror})") from None
    if sock.family != socket.AF_UNIX or sock.type != socket.SOCK_SEQPACKET:
        sock.detach()
        raise ValueError(f"--console-feed-fd {fd}: not a Unix SOCK_SEQPACKET socket")
    return F.OpConsoleFeed(sock)
