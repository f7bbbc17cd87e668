"""``kardan sim --uart pty`` with its factory gains: a JPOS step of 0.5 rad on every axis is
held within 0.03 rad within 3 s, and a step past a joint limit settles at the limit (issue 10)."""

import math

import numpy as np
import pytest

from app.core.links import open_client
from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD
from tests.integration.test_uart_e2e_pty import start_sim, stop_sim

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def client():
    proc, path = start_sim("--uart", "pty", "--seed", "2")
    c = open_client(f"uart:{path}", record=False)
    c.set_telemetry_rate(100)
    samples = []
    c.add_listener(lambda e, p: samples.append(p) if e == "telemetry" else None)
    c.samples = samples
    yield c
    c.close()
    stop_sim(proc)


def _theta_after(c, setpoint, wait_s, window_s=1.0):
    """Joint angles over the last ``window_s`` of ``wait_s`` seconds of device time."""
    c.set_setpoint("JPOS", setpoint)
    c.wait_ticks(int(wait_s * 100), timeout_s=30)
    tick = c.last_tick
    return np.array([s.theta_rad for s in list(c.samples) if s.tick > tick - window_s * 100])


@pytest.mark.parametrize("axis", range(3))
def test_factory_gains_hold_a_half_radian_step_within_three_seconds(client, axis):
    _theta_after(client, (0.0, 0.0, 0.0), 2.0)
    target = [0.0, 0.0, 0.0]
    target[axis] = 0.5
    theta = _theta_after(client, tuple(target), 3.0, window_s=0.5)
    assert theta.size and np.all(np.abs(theta[:, axis] - 0.5) < 0.03), AXES[axis]
    assert np.ptp(theta[:, axis]) <= 2 * 2 * math.pi / 1024  # at rest: at most 2 encoder counts


@pytest.mark.parametrize("axis", range(3))
def test_a_step_past_the_joint_limit_settles_at_the_limit(client, axis):
    lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[axis]]
    _theta_after(client, (0.0, 0.0, 0.0), 2.0)
    target = [0.0, 0.0, 0.0]
    target[axis] = hi + 0.5
    theta = _theta_after(client, tuple(target), 4.0)
    assert np.all(np.abs(theta[:, axis] - hi) < 0.03), (AXES[axis], theta[:, axis].min(), theta[:, axis].max())
    assert np.ptp(theta[:, axis]) <= 2 * 2 * math.pi / 1024
