"""The factory gains (Table 3.1 hardware column retuned on yaw Ti and pitch, position K = 40).

On the seed-faithful preset (no armature) every axis settles a pi/4 position step with the
factory set untouched, as on the physical preset (test_uart_closed_loop.py); the seed's own
hardware column is ``assets/gains/seed-hardware.toml`` (docs/test-metrics.md, README).
"""

import math

import numpy as np
import pytest

from app.core.links import open_client
from plant.firmware import factory_gains
from protocol.types import all_gain_keys


@pytest.fixture(scope="module")
def faithful_client():
    c = open_client("sim", seed=5, record=False, params_path="seed-faithful")
    yield c
    c.close()


def test_factory_gains_are_the_stable_set(faithful_client):
    gains = faithful_client.get_all_gains()
    assert gains == factory_gains()
    for key in all_gain_keys():
        if key.loop == "POS":
            assert (gains[key].K, gains[key].Ti_s, gains[key].Td_s) == (40.0, 0.0, 0.0)
    pitch = gains[next(k for k in gains if str(k) == "VEL.PITCH.P")]
    assert (pitch.K, pitch.Ti_s) == (0.2, 0.05)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1, -1])
def test_seed_faithful_position_step_settles_with_factory_gains(faithful_client, axis, sign):
    c = faithful_client
    c.set_setpoint("JPOS", (0.0, 0.0, 0.0))
    c.wait_ticks(150)
    target = [0.0, 0.0, 0.0]
    target[axis] = sign * math.pi / 4 * (0.8 if axis == 1 else 1.0)  # roll: within its +/-0.9 rad limit
    c.set_setpoint("JPOS", target)
    dev = c.transport.device
    theta = []
    for _ in range(300):
        c.wait_ticks(1)
        theta.append(dev.sim.theta_rad[axis])
    tail = np.array(theta[-100:])
    assert abs(tail.mean() - target[axis]) < 0.02
    assert tail.max() - tail.min() < 0.02
