"""Fixtures of the lock-step MAVLink tests (``tests/support/mav_harness.py``)."""

import pytest

from tests.support.mav_harness import MavHarness, connected


@pytest.fixture
def h():
    """A client and the simulated gimbal joined in lock step, nothing exchanged yet."""
    harness = MavHarness()
    yield harness
    harness.close()


@pytest.fixture
def hc():
    """The same, the gimbal discovered and control taken."""
    harness = connected()
    yield harness
    harness.close()
