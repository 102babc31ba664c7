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
