"""Shared pytest fixtures.

``zenoh_router``
    A real Zenoh router on a free port of 127.0.0.1, in its own process
    (``python -m pickassist.bus.router``), stopped by its PID when the test ends (also on
    failure).  The fixture value has ``port``, ``endpoint`` (``tcp/127.0.0.1:<port>``),
    ``pid``, ``client_config()`` (a ``config/client.json5`` dict pointing at it),
    ``stop()``, ``start()`` and ``restart()`` (same port).  Use it in other services'
    tests as ``def test_x(zenoh_router): Service("x", zenoh_router.client_config())``
    and mark them ``@pytest.mark.router``.

``zenoh_port``
    A free port with no router on it yet (tests that start clients before the router
    take this and call ``RouterProcess(port).start()`` themselves).

``lock_folder``
    ``lock_folder(path)`` makes a folder nobody may write into (``chattr +i`` as root, whom
    mode bits do not stop), undone when the test ends; skips the test where that is impossible.

``arm``
    One :class:`pickassist.robot.UR5eArm` (a pybullet DIRECT client) per test module,
    closed when the module's tests are done.

Hypothesis: the ``pickassist`` profile (loaded here, before any test module makes its
``settings``, which inherit from it) is derandomized: every property test draws the same
examples on every run and machine (a seed derived from the test), and no example
database carries failures from one run into the next.  Each test's own ``max_examples``
stays as it is.  ``--hypothesis-profile explore`` (or ``PICKASSIST_HYPOTHESIS_PROFILE=explore``)
searches randomly instead, for a deliberate hunt; a failure found there prints its
``@reproduce_failure`` blob.

Hang guard: every test marked ``router`` runs under ``faulthandler.dump_traceback_later``
(``ROUTER_TEST_TIMEOUT_S``, default 60 s): a test that hangs prints every thread's stack
and ends the run with a failure instead of blocking CI.
"""

from __future__ import annotations

import faulthandler
import os

import pytest
from hypothesis import settings

from pickassist.bus.testing import REPO, RouterProcess, wait_until  # noqa: F401 - re-exported for tests


ROUTER_TEST_TIMEOUT_S = float(os.environ.get("ROUTER_TEST_TIMEOUT_S", "60"))

settings.register_profile("pickassist", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, database=None, print_blob=True)
settings.load_profile(os.environ.get("PICKASSIST_HYPOTHESIS_PROFILE", "pickassist"))


@pytest.fixture
def lock_folder():
    import subprocess

    locked: list = []

    def lock(path):
        path.chmod(0o555)
        immutable = os.geteuid() == 0 and subprocess.run(["chattr", "+i", str(path)],
                                                         capture_output=True).returncode == 0
        locked.append((path, immutable))
        try:
            (path / ".probe").write_bytes(b"")
        except OSError:
            return path
        (path / ".probe").unlink()
        pytest.skip("cannot make a folder unwritable here")

    try:
        yield lock
    finally:
        for path, immutable in locked:
            if immutable:
                subprocess.run(["chattr", "-i", str(path)], check=True)
            path.chmod(0o755)


@pytest.fixture(scope="module")
def arm():
    from pickassist.robot import UR5eArm
    a = UR5eArm()
    yield a
    a.close()


@pytest.fixture
def zenoh_port():
    from pickassist.bus.session import free_port
    return free_port()


@pytest.fixture(scope="session")
def load_benchmark():
    """Import a script of ``benchmarks/`` by its name (they are scripts, not a package)."""
    import importlib.util

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return load


@pytest.fixture
def zenoh_router(zenoh_port):
    router = RouterProcess(zenoh_port)
    try:
        yield router.start()
    finally:
        router.stop()


@pytest.fixture
def router_process_factory():
    """Make RouterProcess objects that are all stopped when the test ends."""
    made: list[RouterProcess] = []

    def make(port: int, connect: tuple[str, ...] = ()) -> RouterProcess:
        r = RouterProcess(port, connect)
        made.append(r)
        return r

    try:
        yield make
    finally:
        for r in made:
            r.stop()


@pytest.fixture(autouse=True)
def _router_hang_guard(request):
    if request.node.get_closest_marker("router") is None:
        yield
        return
    faulthandler.dump_traceback_later(ROUTER_TEST_TIMEOUT_S, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
