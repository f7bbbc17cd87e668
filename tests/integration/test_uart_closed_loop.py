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


#: seed Table 3.1, hardware column (K, Ti s), Td = 0; position K = 40 (README, docs/firmware.md).
#: Set explicitly: this test is about the ATT loop's gyro feedback, not about the factory set.
TABLE_3_1_HARDWARE = {("YAW", "P"): (1.5, 0.05), ("YAW", "N"): (1.5, 0.05), ("ROLL", "P"): (0.8, 0.05),
                      ("ROLL", "N"): (0.4, 0.05), ("PITCH", "P"): (0.08, 0.01), ("PITCH", "N"): (0.07, 0.01)}


def sine_amplitude(x, freq_hz, ts_s=0.01):
    """Amplitude of the ``freq_hz`` component of ``x`` (least-squares sine + offset fit)."""
    t = np.arange(len(x)) * ts_s
    basis = np.column_stack([np.sin(2 * math.pi * freq_hz * t), np.cos(2 * math.pi * freq_hz * t), np.ones_like(t)])
    (a, b, _), *_ = np.linalg.lstsq(basis, x, rcond=None)
    return math.hypot(a, b)


# With the gyro feedback the ATT loop attenuates the seed's 10 deg base sines by 10.5 / 18.0 /
# 31.3 dB (pitch 5 Hz / roll 2 Hz / yaw 1.215 Hz, true camera attitude, seeds 0, 3, 7, 11 within
# 0.1 dB); without it (encoder-only velocity loop) 8.9 / 16.2 / 14.9 dB.
@pytest.mark.parametrize("axis,index,freq_hz,min_db", [("PITCH", 2, 5.0, 9.8), ("ROLL", 1, 2.0, 17.3),
                                                       ("YAW", 0, 1.215, 30.0)])
def test_att_hold_attenuates_base_sines_by_the_gyro_feedback(client, axis, index, freq_hz, min_db):
    for (ax, d), (k, ti) in TABLE_3_1_HARDWARE.items():
        client.set_gain(GainKey("VEL", ax, d), Gain(k, ti, 0.0))
        client.set_gain(GainKey("POS", ax, d), Gain(40.0, 0.0, 0.0))
    client.calibrate()
    client.set_setpoint("ATT", (0.0, 0.0, 0.0))
    client.wait_ticks(100)
    client.sim_base(axis, math.radians(10.0), freq_hz)
    client.wait_ticks(150)  # the base ramps in over one period; let the loop settle
    data = run(client, 400, lambda d: (d.sim.camera_attitude_rad()[index], d.sim.base_attitude_rad()[index]))
    base_amp = sine_amplitude(data[:, 1], freq_hz)
    cam_amp = sine_amplitude(data[:, 0], freq_hz)
    assert math.degrees(base_amp) == pytest.approx(10.0, abs=0.1)
    attenuation_db = 20 * math.log10(base_amp / cam_amp)
    assert attenuation_db > min_db, (axis, attenuation_db)
