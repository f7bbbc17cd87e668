"""Closed loop on the lock-step ``sim`` link: UartClient -> SimTransport -> SimulatedGimbal.

Simulated time only (``wait_ticks`` grants ticks), so these run faster than real time and
give the same result every run for a seed.
"""

import math

import numpy as np
import pytest

from app.core.links import open_client
from protocol.types import Gain, GainKey


@pytest.fixture()
def client():
    c = open_client("sim", seed=11, record=False)
    yield c
    c.close()


def run(client, ticks, probe):
    """Advance tick by tick and collect ``probe(device)``."""
    dev = client.transport.device
    out = []
    for _ in range(ticks):
        client.wait_ticks(1)
        out.append(probe(dev))
    return np.array(out)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_jpos_step_of_pi_over_4_settles(client, axis):
    if axis == 2:
        # With the factory pitch PI (Ti = 0.01 s = one sample) and position K = 40 the pitch
        # loop limit-cycles at 100 Hz on this plant (docs/firmware.md); Ti = 0.02 s settles.
        for d in "PN":
            client.set_gain(GainKey("VEL", "PITCH", d), Gain(0.08 if d == "P" else 0.07, 0.02, 0.0))
    target = [0.0, 0.0, 0.0]
    target[axis] = math.pi / 4
    client.set_setpoint("JPOS", target)
    theta = run(client, 300, lambda d: d.sim.theta_rad[axis])
    tail = theta[-100:]
    assert abs(tail.mean() - math.pi / 4) < 0.02          # within 1.2 deg
    assert tail.max() - tail.min() < 0.02                   # and still
    assert theta.max() < math.pi / 4 + 0.15                 # no wild overshoot


def test_att_reaches_the_camera_attitude_within_half_a_degree(client):
    client.calibrate()  # session-start gyro bias, as the seed's firmware does
    target = (0.3, 0.2, -0.3)
    client.set_setpoint("ATT", target)
    client.wait_ticks(300)
    alpha = run(client, 50, lambda d: d.sim.camera_attitude_rad())
    err_deg = np.degrees(np.abs(alpha - np.array(target))).max(axis=0)
    assert (err_deg < 0.5).all(), err_deg


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_rate_moves_the_camera_about_its_own_axes(client, axis):
    client.calibrate()
    client.set_setpoint("JPOS", (0.0, 0.15, -0.2))  # off zero, so joint and camera axes differ
    client.wait_ticks(150)
    phi = [0.0, 0.0, 0.0]
    phi[axis] = 0.4
    rates = []
    for _ in range(3):  # re-sent within the 0.5 s expiry
        client.set_setpoint("RATE", phi)
        rates.append(run(client, 30, lambda d: d.sim.camera_rate_rad_s()))
    mean = np.concatenate(rates)[20:].mean(axis=0)
    expected = np.array(phi)
    assert np.abs(mean - expected).max() < 0.08, mean


@pytest.mark.parametrize("mode,values", [("JVEL", (0.3, -0.3, 0.5)), ("RATE", (0.3, 0.2, 0.4)),
                                         ("DUTY", (250, -250, 150))])
def test_setpoints_expire_half_a_second_after_the_last(client, mode, values):
    client.calibrate()
    client.set_setpoint(mode, values)
    t_sp = client.transport.device.firmware.tick_count
    fw = client.transport.device.firmware
    client.wait_ticks(48)
    moving_ref = list(fw.omega_ref_rad_s) if mode != "DUTY" else list(fw.motor_permille)
    assert any(abs(v) > 0.05 for v in moving_ref)
    client.wait_ticks(60)
    assert fw.tick_count - t_sp == 108
    if mode == "DUTY":
        assert fw.motor_permille == [0, 0, 0]
    else:
        # holding: theta_r frozen at where the joints were, and they stay there
        hold = list(fw.theta_ref_rad)
        theta = run(client, 100, lambda d: d.sim.theta_rad)
        assert np.abs(theta[-50:] - np.array(hold)).max() < 0.03
        assert fw.theta_ref_rad == hold


def test_stop_zeroes_the_motors_within_one_sample(client):
    samples = []
    client.add_listener(lambda ev, p: samples.append(p) if ev == "telemetry" else None)
    client.set_telemetry_rate(100)
    client.set_setpoint("JPOS", (0.6, -0.4, 0.5))
    client.wait_ticks(5)
    assert any(abs(m) > 100 for m in samples[-1].motor_permille)
    before = client.last_tick
    client.stop()
    client.wait_ticks(1)
    after = [s for s in samples if s.tick > before]
    assert after and after[0].tick <= before + 2
    assert after[0].motor_permille == (0.0, 0.0, 0.0) or list(after[0].motor_permille) == [0, 0, 0]


def test_pitch_base_sine_5hz_is_attenuated(client):
    client.calibrate()
    client.set_setpoint("ATT", (0.0, 0.0, 0.0))
    client.wait_ticks(100)
    client.sim_base("PITCH", math.radians(10.0), 5.0)
    data = run(client, 300, lambda d: np.concatenate([d.sim.camera_attitude_rad(), d.sim.base_attitude_rad()]))
    tail = data[100:]
    cam_pitch_err = np.degrees(np.abs(tail[:, 2])).max()
    base_pitch = np.degrees(np.abs(tail[:, 5])).max()
    assert base_pitch == pytest.approx(10.0, abs=0.2)
    assert cam_pitch_err < 0.75 * base_pitch, (cam_pitch_err, base_pitch)
