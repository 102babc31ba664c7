"""Numba's on-disk cache, keyed by the package source.

Numba invalidates a cached function only when *its own* file changes, not when a
function it calls (and compiled in) changes in another file. Pointing the cache at a
directory named after a hash of the sources of compiled code (``core``, ``stations``,
``sim`` and the modules in ``COMPILED_MODULES``) makes every edit, upgrade or checkout of
compiled code start from a clean cache, while unchanged code loads compiled loops in
milliseconds. ``tests/test_jitcache.py`` finds every module with compiled functions and
requires it in the key. A user-set ``NUMBA_CACHE_DIR`` is respected.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

KEEP = 4  # cache directories of other source versions kept (newest first)
COMPILED = ("core", "stations", "sim")  # the subpackages whose functions numba compiles
# ... and the modules elsewhere that hold compiled functions (the MuJoCo remote side; the real-time
# runtime's compiled ticks, which inline station and simulator kernels, and rt.common.limit_force):
# keyed by file, so that editing the rest of rt/ does not recompile everything
COMPILED_MODULES = ("rt/common.py", "rt/optick.py", "rt/toptick.py", "mujoco/control.py", "mujoco/world.py",
                    "net/rowcodec.py")


def configure() -> None:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    files = ([root / "_jitcache.py"] + [p for sub in COMPILED for p in sorted((root / sub).rglob("*.py"))]
             + [root / m for m in COMPILED_MODULES])
    for p in files:
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mdteleop" / "numba"
    path = base / h.hexdigest()[:16]
    try:
        path.mkdir(parents=True, exist_ok=True)
        os.utime(path)
        old = sorted((p for p in base.iterdir() if p.is_dir() and p != path),
                     key=lambda p: p.stat().st_mtime, reverse=True)
        for p in old[KEEP:]:
            shutil.rmtree(p, ignore_errors=True)
    except OSError:
        return  # read-only home: numba falls back to its default locations
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    if "numba" in sys.modules:  # numba read its configuration already
        from numba.core import config

        config.CACHE_DIR = str(path)
