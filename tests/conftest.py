"""Shared test set-up.  Qt must never need a real display unless a test starts Xvfb itself,
and no test may write into the user's real config or data folders."""

import os
import tempfile

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("KARDAN_TESTING", "1")
# sessions are recorded by default: keep the suite's recordings and settings out of $HOME
_tmp = tempfile.mkdtemp(prefix="kardan-tests-")
os.environ.setdefault("KARDAN_DATA_DIR", os.path.join(_tmp, "data"))
os.environ.setdefault("KARDAN_CONFIG_DIR", os.path.join(_tmp, "config"))

# property tests explore the same examples every run: a CI failure is reproducible, never luck
from hypothesis import settings  # noqa: E402

from tests.support.mavlink import LockStep, free_udp_port  # noqa: E402

settings.register_profile("kardan", derandomize=True, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "kardan"))


def pytest_sessionstart(session):
    """Fill numba's cache before the first test, outside every test's timeout: on a fresh
    clone the simulator's and the compiled firmware's kernels take 20-40 s to compile, and in
    random order any test that opens a simulated gimbal may be the first (CI once saw a
    session fixture's 20 s ``wait_idle`` spent on the compile)."""
    from plant.simulator import load_kernels

    load_kernels()


@pytest.fixture
def make_mavlink_gimbal():
    """Factory: ``make(seed)`` serves a real-time simulated gimbal on ``udpin:127.0.0.1:<port>``
    and returns ``(port, device, server)``; everything started is stopped after the test."""
    import socket

    started = []

    def make(seed: int = 0):
        from plant.device import SimulatedGimbal
        from plant.mavlink_device import MavlinkGimbalServer
        from plant.realtime import RealtimeRunner

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        device = SimulatedGimbal(seed=seed)
        server = MavlinkGimbalServer(device, f"udpin:127.0.0.1:{port}").start()
        runner = RealtimeRunner(device).start()
        started.append((runner, server))
        return port, device, server

    yield make
    for runner, server in started:
        runner.stop()
        server.close()


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()


@pytest.fixture
def lockstep():
    ls = LockStep()
    ls.device.advance_ticks(20)  # let the estimator settle a little
    yield ls
    ls.close()


@pytest.fixture(scope="module")
def live_gimbal():
    """A simulated gimbal in real time behind ``udpin:127.0.0.1:<port>``: (port, device, server)."""
    from plant.device import SimulatedGimbal
    from plant.mavlink_device import MavlinkGimbalServer
    from plant.realtime import RealtimeRunner

    port = free_udp_port()
    device = SimulatedGimbal(seed=2)
    server = MavlinkGimbalServer(device, f"udpin:127.0.0.1:{port}").start()
    runner = RealtimeRunner(device).start()
    yield port, device, server
    runner.stop()
    server.close()
