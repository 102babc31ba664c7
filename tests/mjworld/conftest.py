"""MuJoCo tests: skipped when the optional extra is not installed, except in CI (``CI`` set),
which installs it (``.ci/run``): there a missing MuJoCo or OpenGL back-end fails them."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    import mujoco  # noqa: F401
except ImportError:  # pragma: no cover - depends on the environment
    if os.environ.get("CI"):
        raise
    pytest.skip("MuJoCo is not installed (pip install -e '.[mujoco]')", allow_module_level=True)
