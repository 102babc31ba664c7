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

KEEP = 4  # cache directories of other source versions always kept (the most recently used)
# ... and, up to KEEP_RECENT in all, those used within RECENT_S: several checkouts of different
# versions used side by side (worktrees, branches) would otherwise evict each other's caches and
# each recompile for ~45 s. A version's cache is ~2-20 MB, so the bound is a few hundred MB.
KEEP_RECENT = 16
RECENT_S = 2 * 86400.0
COMPILED = ("core", "stations", "sim")  # the subpackages whose functions numba compiles
# ... and the modules elsewhere that hold compiled functions (the MuJoCo remote side; the real-time
# runtime's compiled ticks, which inline station and simulator kernels, and their force limit):
# keyed by file, so that editing the rest of rt/ does not recompile everything
COMPILED_MODULES = ("rt/common.py", "rt/optick.py", "rt/toptick.py", "mujoco/control.py", "mujoco/world.py",
                    "net/rowcodec.py")


def stale(base: Path, current: Path) -> list[Path]:
    """The cache directories under ``base`` to delete: all but ``current``, the ``KEEP`` most
    recently used others and, up to ``KEEP_RECENT`` others in all, those used within ``RECENT_S``
    (use = the directory's mtime, which ``configure`` touches)."""
    old = sorted(((p.stat().st_mtime, p) for p in base.iterdir() if p.is_dir() and p != current),
                 reverse=True)
    if not old:
        return []
    newest = max(old[0][0], current.stat().st_mtime if current.exists() else old[0][0])
    kept = [p for i, (t, p) in enumerate(old) if i < KEEP or (i < KEEP_RECENT and newest - t <= RECENT_S)]
    return [p for _, p in old if p not in kept]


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
        for p in stale(base, path):
            shutil.rmtree(p, ignore_errors=True)
    except OSError:
        return  # read-only home: numba falls back to its default locations
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    if "numba" in sys.modules:  # numba read its configuration already
        from numba.core import config

        config.CACHE_DIR = str(path)
