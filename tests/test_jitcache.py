"""The numba cache key covers every module that holds compiled code."""

from pathlib import Path

import mdteleop
from mdteleop import _jitcache


def test_every_module_with_compiled_code_is_in_the_cache_key():
    root = Path(mdteleop.__file__).parent
    compiled = {p.relative_to(root).as_posix() for p in root.rglob("*.py")
                if "@njit" in p.read_text() or "structref.register" in p.read_text()}
    keyed = {m for m in compiled if m.split("/")[0] in _jitcache.COMPILED} | set(_jitcache.COMPILED_MODULES)
    assert compiled, "no compiled module found: the scan is wrong"
    assert compiled <= keyed, f"compiled modules missing from the numba cache key: {sorted(compiled - keyed)}"
    assert all((root / m).is_file() for m in _jitcache.COMPILED_MODULES)


def test_stale_keeps_recent_versions_up_to_the_bound_and_the_newest_always(tmp_path):
    import os

    now = 1_000_000_000.0
    current = tmp_path / "current"
    current.mkdir()
    os.utime(current, (now, now))
    ages_s = [10.0 * (i + 1) for i in range(_jitcache.KEEP_RECENT + 3)]  # all recent, too many
    ages_s += [_jitcache.RECENT_S + 100.0 * (i + 1) for i in range(_jitcache.KEEP + 2)]  # old ones
    dirs = []
    for i, age in enumerate(ages_s):
        d = tmp_path / f"v{i:02d}"
        d.mkdir()
        os.utime(d, (now - age, now - age))
        dirs.append(d)
    stale = set(_jitcache.stale(tmp_path, current))
    kept = [d for d in dirs if d not in stale]
    assert current not in stale
    # the KEEP_RECENT most recently used survive; every older one goes, recent or not
    assert kept == dirs[:_jitcache.KEEP_RECENT]
    assert stale == set(dirs[_jitcache.KEEP_RECENT:])


def test_stale_always_keeps_the_newest_few_even_when_old(tmp_path):
    import os

    now = 1_000_000_000.0
    current = tmp_path / "current"
    current.mkdir()
    os.utime(current, (now, now))
    dirs = []
    for i in range(_jitcache.KEEP + 3):
        d = tmp_path / f"v{i}"
        d.mkdir()
        t = now - _jitcache.RECENT_S - 1000.0 * (i + 1)
        os.utime(d, (t, t))
        dirs.append(d)
    stale = set(_jitcache.stale(tmp_path, current))
    assert stale == set(dirs[_jitcache.KEEP:])
    assert _jitcache.stale(tmp_path / "v0", tmp_path / "v0") == []  # an empty base: nothing to delete
