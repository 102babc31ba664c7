"""Shared test settings: hypothesis profiles that tolerate first-call JIT compilation.

Hypothesis runs derandomized everywhere, locally and in CI: the examples of a property
test are a function of the test itself (and of the Hypothesis version), so every run, on
any machine, tries the same ones and finds the same failures; none depends on the draw,
and there is no example database to differ between machines. A failure prints its
reproduction blob (``print_blob``). To hunt for new failures, ``HYPOTHESIS_PROFILE=explore``
draws fresh examples (10x as many) and keeps failing ones in the local ``.hypothesis/``
database; pin what it finds with ``@example`` so the default run checks it from then on.
See tests/README.md.
"""

import os

# MuJoCo picks its OpenGL back-end when it is first imported, which a test module may do at
# collection: headless EGL for every in-process renderer (the camera workers get it from
# ``mujoco.default_gl``); without it MuJoCo tries GLFW, which needs a display.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from hypothesis import HealthCheck, settings
from hypothesis.database import DirectoryBasedExampleDatabase

settings.register_profile("mdteleop", deadline=None, max_examples=60, derandomize=True, database=None,
                          print_blob=True, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", parent=settings.get_profile("mdteleop"), derandomize=False,
                          max_examples=600, database=DirectoryBasedExampleDatabase(".hypothesis/examples"))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "mdteleop"))

# Tests that run real processes, sockets and loops on the wall clock. The shared 2-core
# virtual machines this project is tested on freeze every process for 20-230 ms now and
# then; the tests measure those stalls and widen their timing tolerances by them, and
# beyond that a wall-clock test is retried once (pytest-rerunfailures) before it fails.
# A deterministic failure fails twice; simulator and core tests are never retried.
WALLCLOCK_DIRS = {"e2e", "rt"}
WALLCLOCK_FILES = {"test_integration.py", "test_relay.py", "test_udp.py", "test_net_cli.py", "test_mcaplog_runtime.py",
                   "test_browser.py", "test_browser_camera.py"}


# Tests that must run with nothing else running (marked ``serial``): every wall-clock test, and the
# tests that time real threads, processes or a browser without being retried (a per-row cost, a
# loopback round trip, frames at a rate, a study paced by its participant; single tests elsewhere carry
# ``@pytest.mark.serial`` themselves). CI runs the rest on all cores (pytest-xdist) and these
# afterwards, one at a time (README, ``.ci/run``).
SERIAL_FILES = {"console/test_cameras.py", "console/test_feed.py", "console/test_server.py", "study/test_browser_study.py",
                "study/test_connect.py", "net/test_link.py", "net/test_logwriter.py", "ros2/test_foxglove.py",
                "mjworld/test_camera.py"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        parts = item.path.parts
        if WALLCLOCK_DIRS.intersection(parts[-3:-1]) or item.path.name in WALLCLOCK_FILES:
            item.add_marker(pytest.mark.wallclock)
            item.add_marker(pytest.mark.flaky(reruns=1, reruns_delay=1))
            if "compiled_stations" not in item.fixturenames:
                item.fixturenames.append("compiled_stations")
        if item.get_closest_marker("wallclock") or "/".join(parts[-2:]) in SERIAL_FILES:
            item.add_marker(pytest.mark.serial)


def _warm_simulator() -> None:
    """The simulator's compiled loop (``sim.runner._loop``, the largest kernel), for the one type
    signature every trial uses: a short trial compiles it as a long one does."""
    from mdteleop.config import Scenario
    from mdteleop.sim.runner import run_trial

    run_trial(Scenario(max_duration_s=0.05))


def _warm_stations() -> None:
    from mdteleop.config import Scenario
    from mdteleop.rt.common import warm_up_stations

    warm_up_stations(Scenario(), op=True, top=True)


def _warm_mujoco() -> None:
    """The MuJoCo remote side's kernels (``mujoco.world``, ``mujoco.control``), when the extra is installed."""
    try:
        import mujoco  # noqa: F401
    except ImportError:  # without the extra its tests skip (tests/mjworld/conftest.py)
        return
    from mdteleop.config import Scenario
    from mdteleop.mujoco.trial import run_mujoco_trial

    run_mujoco_trial(Scenario(max_duration_s=0.05))


# The kernels are compiled into numba's disk cache by whichever process needs them first. Under
# pytest-xdist every worker would compile each of them cold, at the same time, on a fresh machine:
# instead each worker compiles one group under a lock shared by the workers (worker i starts with
# group i), then waits for the others' groups and loads them from the cache. A compile error fails
# every test of the worker, loudly (the fixture is autouse). One process (no xdist) compiles each
# kernel when a test first needs it, as before.
WARM_GROUPS = (("simulator", _warm_simulator), ("stations", _warm_stations), ("mujoco", _warm_mujoco))


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels(tmp_path_factory):
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if not worker:  # one process: each kernel compiles (or loads) when a test first needs it
        return
    import fcntl

    shared = tmp_path_factory.getbasetemp().parent  # the same directory for all workers of this run
    i = int(worker.removeprefix("gw") or 0)
    for name, warm in WARM_GROUPS[i % len(WARM_GROUPS):] + WARM_GROUPS[:i % len(WARM_GROUPS)]:
        with open(shared / f"numba-warm-{name}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # held while this group compiles; then a cache load
            warm()


@pytest.fixture(scope="session")
def compiled_stations():
    """Compile (or load from numba's disk cache) the station and simulated-side code once,
    before any wall-clock test: a first call compiling inside a timed loop or a connect
    window would look like a stall of tens of seconds."""
    _warm_stations()


@pytest.fixture(scope="module")
def browser():
    """A headless Chromium through Playwright, per module (Debian's ``chromium``; ``.ci/run``
    installs it). Missing: skipped, except under ``CI=true`` where the run fails."""
    from mdteleop.console.browser import find_chromium, launch

    exe = find_chromium()
    if exe is None:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail("no Chromium for the browser tests (apt-get install chromium)")
        pytest.skip("no Chromium (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = launch(p, exe)
        yield b
        b.close()
