"""Shared test settings: hypothesis profiles that tolerate first-call JIT compilation.

Locally every run draws new examples; under CI (``CI`` set) the examples are derandomized,
so a submission's result does not depend on the draw.
"""

import os

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("mdteleop", deadline=None, max_examples=60,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", parent=settings.get_profile("mdteleop"), derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "mdteleop")


# Tests that run real processes, sockets and loops on the wall clock. The shared 2-core
# virtual machines this project is tested on freeze every process for 20-230 ms now and
# then; the tests measure those stalls and widen their timing tolerances by them, and
# beyond that a wall-clock test is retried once (pytest-rerunfailures) before it fails.
# A deterministic failure fails twice; simulator and core tests are never retried.
WALLCLOCK_DIRS = {"e2e", "rt"}
WALLCLOCK_FILES = {"test_integration.py", "test_relay.py", "test_udp.py", "test_net_cli.py", "test_mcaplog_runtime.py",
                   "test_browser.py", "test_browser_camera.py"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        parts = item.path.parts
        if WALLCLOCK_DIRS.intersection(parts[-3:-1]) or item.path.name in WALLCLOCK_FILES:
            item.add_marker(pytest.mark.wallclock)
            item.add_marker(pytest.mark.flaky(reruns=1, reruns_delay=1))
            if "compiled_stations" not in item.fixturenames:
                item.fixturenames.append("compiled_stations")


@pytest.fixture(scope="session")
def compiled_stations():
    """Compile (or load from numba's disk cache) the station and simulated-side code once,
    before any wall-clock test: a first call compiling inside a timed loop or a connect
    window would look like a stall of tens of seconds."""
    from mdteleop.config import Scenario
    from mdteleop.rt.common import warm_up_stations

    warm_up_stations(Scenario(), op=True, top=True)
