"""Simulator: determinism, sensors (resolution, noise, frames), base motion."""

import math

import numpy as np
import pytest

from plant import kinematics as kin
from plant.params import load_params
from plant.simulator import Simulator, gyro_lsb_rad_s


def _run(seed, n=300):
    sim = Simulator(seed=seed)
    sim.set_duty_permille((200, -300, 150))
    sim.set_base_motion("ROLL", 0.1, 2.0)
    out = []
    for _ in range(n):
        out.append(sim.step_and_read(10))
    return out, sim.theta_rad


def test_deterministic_for_a_seed():
    a, th_a = _run(3)
    b, th_b = _run(3)
    c, _ = _run(4)
    assert a == b and np.array_equal(th_a, th_b)
    assert a != c  # the noise really depends on the seed


def test_encoder_resolution_offset_and_noise():
    sim = Simulator(noise_scale=0.0)
    assert sim.read_sensors().encoder_counts == (512, 512, 512)  # theta = 0 is 180 deg from count 0
    step = 2 * math.pi / 1024
    sim.set_state((3 * step, -5 * step, 0.4 * step))
    assert sim.read_sensors().encoder_counts == (515, 507, 512)
    sim.set_state((math.pi - step / 4, 0, 0))  # wraps to count 0 at +pi
    assert sim.read_sensors().encoder_counts[0] == 0
    noisy = Simulator(seed=1, noise_scale=1.0)
    noisy.set_state((step / 2 - 1e-4, 0, 0))  # just below a count boundary: noise flips it
    counts = {noisy.read_sensors().encoder_counts[0] for _ in range(300)}
    assert counts == {512, 513}


def test_gyro_quantisation_bias_and_saturation():
    params = load_params()
    lsb = gyro_lsb_rad_s(params)
    assert lsb == pytest.approx(math.radians(2000) / 32768)
    sim = Simulator(params, noise_scale=0.0)
    yaw, roll, pitch = sim.read_sensors().gyro_lsb
    # at rest the clean gyros read their biases (Table 2.2), quantised
    assert roll == round(params.sensors.gyro_roll_bias / lsb)
    assert pitch == round(params.sensors.gyro_pitch_bias / lsb)
    sim.set_state((0, 0, 0), (0, 0, 50.0))  # 2865 deg/s is beyond full scale
    assert sim.read_sensors().gyro_lsb[2] == 32767


def test_gyro_sees_joint_and_base_rates_in_camera_frame():
    sim = Simulator(noise_scale=0.0)
    theta, omega = np.array([0.3, 0.2, -0.4]), np.array([0.5, -0.7, 1.1])
    sim.set_state(theta, omega)
    expected = kin.camera_jacobian(theta) @ omega
    assert np.allclose(sim.camera_rate_rad_s(), expected, atol=1e-12)
    # base pitching at 5 Hz, joints not driven by it (kinematic): the camera turns with the base
    sim = Simulator(noise_scale=0.0, base_coupling="kinematic")
    sim.set_base_motion("PITCH", 0.1745, 5.0)
    sim.step(400)  # ramp-in done, then whole periods: phase 0, the rate is at its peak
    assert np.all(sim.omega_rad_s == 0)
    assert sim.camera_rate_rad_s()[2] == pytest.approx(0.1745 * 2 * math.pi * 5, rel=1e-3)


def test_accelerometer_reads_specific_force_and_follows_base_tilt():
    sim = Simulator(noise_scale=0.0)
    sim.step(5)
    assert np.allclose(sim.read_sensors().accel_m_s2, (0, 0, -9.81), atol=1e-9)  # level, at rest, z down
    sim = Simulator(noise_scale=0.0, base_coupling="kinematic")
    sim.set_base_motion("ROLL", 0.2, 0.05)  # slow: tilt dominates, dynamic acceleration is tiny
    sim.step(25000)  # past the ramp-in period, a quarter period on: base roll at its peak
    base = sim.base_attitude_rad()
    assert base[1] == pytest.approx(0.2, abs=1e-4)
    acc = np.array(sim.read_sensors().accel_m_s2)
    g3 = kin.camera_rotation(sim.theta_rad).T @ kin.gravity_base_from_base_attitude(base)
    assert np.allclose(acc, -g3, atol=5e-3)  # 2.8e-3 m/s^2 of it is the roll's angular acceleration


def test_base_motion_ramps_in_moves_gravity_and_ramps_out():
    sim = Simulator(noise_scale=0.0)
    sim.set_base_motion("PITCH", 0.1, 1.0)
    sim.step(1)
    assert abs(sim.camera_rate_rad_s()[2]) < 1e-3  # no rate step at the start
    sim.step(1249)  # one period of ramp-in, then a quarter period: the peak
    assert sim.base_attitude_rad()[2] == pytest.approx(0.1, abs=1e-6)
    assert np.allclose(sim.gravity_base(), kin.gravity_base_from_base_attitude((0, 0, 0.1)), atol=1e-6)
    sim.set_base_motion("PITCH", 0.0)
    sim.step(500)
    assert sim.base_motion_active()  # ramping out, no jump
    sim.step(501)
    assert not sim.base_motion_active() and np.allclose(sim.base_attitude_rad(), 0, atol=1e-12)


def test_inertial_coupling_isolates_a_frictionless_camera():
    # no friction, no motors, no armature: the bodies keep their attitude while the base yaws
    # under them (with the physical armature the reflected rotor inertia drags them along)
    faithful = load_params("seed-faithful")
    sim = Simulator(faithful, noise_scale=0.0, friction=False, motors=False, gravity_m_s2=0.0)
    sim.set_base_motion("YAW", 0.2, 1.0)
    sim.step(250)
    att = sim.camera_attitude_rad()
    assert abs(att[0]) < 0.03 * abs(sim.base_attitude_rad()[0])
    kinematic = Simulator(faithful, noise_scale=0.0, friction=False, motors=False, gravity_m_s2=0.0,
                          base_coupling="kinematic")
    kinematic.set_base_motion("YAW", 0.2, 1.0)
    kinematic.step(250)
    assert kinematic.camera_attitude_rad()[0] == pytest.approx(kinematic.base_attitude_rad()[0], abs=1e-9)
    assert abs(kinematic.base_attitude_rad()[0]) > 0.02


def test_payload_slows_the_pitch_axis():
    params = load_params()
    free = Simulator(params, noise_scale=0.0, gravity_m_s2=0.0)
    loaded = Simulator(params.with_payload(0.4, (0.0, 0.0, 0.0), box_m=(0.12, 0.08, 0.07)), noise_scale=0.0,
                       gravity_m_s2=0.0)
    for sim in (free, loaded):
        sim.set_duty_permille((0, 0, 500))
        sim.step(10)
    assert loaded.omega_rad_s[2] < 0.8 * free.omega_rad_s[2]
