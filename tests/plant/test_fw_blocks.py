"""Unit tests of the firmware blocks: IQ24, Algorithm 3.1, encoders, IMU filter, kinematics twins."""

import math

import numpy as np
import pytest

from plant import iq24, kinematics
from plant.controller import Pid, PidIQ24
from plant.estimator import (
    AttitudeEstimator,
    EncoderChannel,
    ik_zxy,
    jinv_apply,
    joint_target_from_attitude,
    rot_zxy,
)
from protocol.types import Gain


# -- IQ24 ---------------------------------------------------------------------------------------
def test_iq24_conversion_and_resolution():
    assert iq24.to_iq(1.0) == 1 << 24
    assert iq24.to_iq(-0.5) == -(1 << 23)
    assert iq24.from_iq(iq24.to_iq(math.pi)) == pytest.approx(math.pi, abs=iq24.LSB)
    assert iq24.quantise(1e-9) == 0.0  # below half an LSB


def test_iq24_saturates_instead_of_wrapping():
    assert iq24.to_iq(200.0) == iq24.INT32_MAX
    assert iq24.to_iq(-200.0) == iq24.INT32_MIN
    big = iq24.to_iq(100.0)
    assert iq24.add(big, big) == iq24.INT32_MAX
    assert iq24.sub(-big, big) == iq24.INT32_MIN
    assert iq24.mul(big, iq24.to_iq(2.0)) == iq24.INT32_MAX
    assert iq24.mul_int(big, 100) == iq24.INT32_MAX


def test_iq24_mul_and_div():
    a, b = iq24.to_iq(1.5), iq24.to_iq(-2.25)
    assert iq24.from_iq(iq24.mul(a, b)) == pytest.approx(-3.375)
    assert iq24.mul(1, 1) == 0                      # 2^-48 floors to 0
    assert iq24.mul(-1, 1) == -1                    # floor toward minus infinity
    assert iq24.from_iq(iq24.div(a, b)) == pytest.approx(1.5 / -2.25, abs=2 * iq24.LSB)
    assert iq24.div(a, 0) == iq24.INT32_MAX


# -- Algorithm 3.1 ----------------------------------------------------------------------------------
def test_pid_matches_hand_computed_sequence_with_anti_windup():
    # K = 2, Ti = 0.05, Ts = 0.01: b = K (1 + Ts/Ti) = 2.4, integral step K Ts/Ti = 0.4 e
    pid = Pid(0.01, True, Gain(2.0, 0.05), Gain(2.0, 0.05))
    errors = [0.1, 0.2, 0.5, 0.5, -0.1]
    outputs, integrals = [], []
    for e in errors:
        outputs.append(pid.step(e, True))
        integrals.append(pid.I)
    # by hand: v1 = 0.24 (I 0.04); v2 = 0.04 + 0.48 = 0.52 (I 0.12); v3 = 0.12 + 1.2 -> sat, I held;
    # v4 the same; v5 = 0.12 - 0.24 = -0.12 (I 0.08)
    assert outputs == pytest.approx([0.24, 0.52, 1.0, 1.0, -0.12])
    assert integrals == pytest.approx([0.04, 0.12, 0.12, 0.12, 0.08])


def test_pid_derivative_and_unlimited_position_loop():
    # Td = 0.02 s: kd = K Td/Ts = 2 K; a = I - kd e_prev (pre-computed), b = K + kd + ki
    pid = Pid(0.01, False, Gain(1.0, 0.0, 0.02), Gain(1.0, 0.0, 0.02))
    assert pid.step(1.0, True) == pytest.approx(3.0)   # 1 + 2*(1 - 0)
    assert pid.step(1.0, True) == pytest.approx(1.0)   # derivative gone
    assert pid.step(10.0, True) == pytest.approx(10.0 + 18.0)  # not limited
    pid.reset()
    assert pid.step(0.0, True) == 0.0


def test_pid_picks_the_gain_set_by_direction():
    pid = Pid(0.01, True, Gain(0.5, 0.0), Gain(0.1, 0.0))
    assert pid.step(1.0, True) == pytest.approx(0.5)
    assert pid.step(1.0, False) == pytest.approx(0.1)
    pid.set_gain(False, Gain(0.3, 0.0))
    assert pid.step(-1.0, False) == pytest.approx(-0.3)


def test_pid_iq24_tracks_float_within_quantisation_and_saturates():
    gain = Gain(1.5, 0.05)
    pf, pq = Pid(0.01, True, gain, gain), PidIQ24(0.01, True, gain, gain)
    rng = np.random.default_rng(1)
    for e in rng.uniform(-0.3, 0.3, 200):
        uf = pf.step(float(e), e >= 0)
        uq = iq24.from_iq(pq.step(iq24.to_iq(float(e)), e >= 0))
        assert uq == pytest.approx(uf, abs=1e-5)
    assert pq.step(iq24.to_iq(100.0), True) == iq24.ONE  # huge error: output clamps at +1


# -- encoders -----------------------------------------------------------------------------------
def test_encoder_mapping_has_the_180_degree_offset():
    ch = EncoderChannel()
    ch.update(512)
    assert ch.theta_rad == pytest.approx(0.0)
    ch2 = EncoderChannel()
    ch2.update(0)
    assert ch2.theta_rad == pytest.approx(-math.pi)


@pytest.mark.parametrize("fixed", [False, True])
def test_encoder_unwraps_across_the_seam(fixed):
    ch = EncoderChannel(fixed_point=fixed)
    counts = [1018, 1020, 1022, 0, 2, 4, 6, 8, 10, 12]  # 2 counts a sample through 1023 -> 0
    for n in counts:
        ch.update(n)
    step = 2 * math.pi / 1024
    assert ch.theta_rad > math.pi  # continuous, not wrapped back to -pi
    assert ch.theta_rad == pytest.approx((1024 + 12) * step - math.pi, abs=2.5 * step)
    assert ch.omega_rad_s == pytest.approx(2 * step * 100, rel=0.1)


def test_encoder_ema_weights_are_one_half_and_one_quarter():
    ch = EncoderChannel()
    ch.update(512)
    ch.update(522)  # 10 counts: past the gate at once
    step = 2 * math.pi / 1024
    assert ch.theta_rad == pytest.approx(0.5 * 10 * step)
    assert ch.omega_rad_s == pytest.approx(0.25 * 10 * step * 100)


def test_velocity_gate_is_one_count_and_zero_when_still():
    ch = EncoderChannel()
    ch.update(512)
    ch.update(513)  # one count passes the gate: 0.614 rad/s raw, a quarter of it after (3.8)
    quantum = 2 * math.pi / 1024 * 100
    assert ch.omega_rad_s == pytest.approx(0.25 * quantum)
    for _ in range(60):
        ch.update(513)  # standing still: raw 0, the EMA decays by 3/4 a sample
    assert abs(ch.omega_rad_s) < 1e-7


def test_slow_motion_averages_to_the_true_rate():
    ch = EncoderChannel()
    rates = []
    for k in range(400):
        ch.update(512 + k // 4)  # one count every 4 samples: 0.153 rad/s
        rates.append(ch.omega_rad_s)
    assert np.mean(rates[100:]) == pytest.approx(2 * math.pi / 1024 * 25, rel=0.02)


# -- kinematics twins and the IMU filter -------------------------------------------------------------
def test_scalar_kinematics_equal_plant_kinematics():
    rng = np.random.default_rng(7)
    for _ in range(50):
        th = rng.uniform([-3, -0.8, -1.5], [3, 0.8, 1.0])
        al, ad = rng.uniform(-0.7, 0.7, 3), rng.uniform(-0.7, 0.7, 3)
        assert np.allclose(np.reshape(rot_zxy(*th), (3, 3)), kinematics.camera_rotation(th), atol=1e-14)
        assert np.allclose(ik_zxy(rot_zxy(*th)), th, atol=1e-12)
        assert np.allclose(joint_target_from_attitude(th, al, ad),
                           kinematics.joint_target_from_attitude(th, al, ad), atol=1e-12)
        phi = rng.normal(size=3)
        assert np.allclose(jinv_apply(th[1], th[2], *phi), kinematics.joint_rates_from_camera_rates(th, phi),
                           atol=1e-12)


def test_tilt_from_accelerometer_inverts_gravity():
    est = AttitudeEstimator(1e-3)
    for roll, pitch in [(0.0, 0.0), (0.3, -0.5), (-0.6, 0.9)]:
        g_cam = 9.81 * np.array([-math.cos(roll) * math.sin(pitch), math.sin(roll), math.cos(roll) * math.cos(pitch)])
        assert est.tilt_from_accel(*(-g_cam)) == pytest.approx((roll, pitch), abs=1e-12)
    assert est.tilt_from_accel(0.0, 0.0, -20.0) is None  # accelerating: not trusted


def test_attitude_integrates_a_constant_body_rate_exactly_enough():
    lsb = 1e-4
    est = AttitudeEstimator(lsb, k_tilt=0.0, k_yaw=0.0)
    est.update((0, 0, 0), (0.0, 0.0, -9.81), 0.0)
    for _ in range(100):  # 1 s at 0.5 rad/s about the camera z axis (yaw)
        est.update((5000, 0, 0), (0.0, 0.0, -9.81), 0.0)
    assert est.alpha_rad == pytest.approx([0.5, 0.0, 0.0], abs=1e-9)


def test_complementary_filter_pulls_toward_accel_and_mag():
    est = AttitudeEstimator(1e-4)
    est.update((0, 0, 0), (0.0, 0.0, -9.81), 0.0)
    roll = 0.2
    acc = (0.0, -9.81 * math.sin(roll), -9.81 * math.cos(roll))
    for _ in range(500):  # 5 s = 5 time constants of K_TILT = 1/s
        est.update((0, 0, 0), acc, 0.4)
    assert est.alpha_rad[1] == pytest.approx(roll, abs=0.002)
    assert est.alpha_rad[0] == pytest.approx(0.4, abs=0.04)   # K_YAW = 0.5/s: 2.5 time constants


def test_gyro_calibration_averages_the_bias():
    est = AttitudeEstimator(1e-3)
    est.start_calibration(100)
    done = [est.update((10 + k % 3, -4, 7), (0.0, 0.0, -9.81), 0.0) for k in range(100)]
    assert done[-1] and not any(done[:-1])
    assert not est.calibrating
    assert est.bias_rad_s == pytest.approx([1e-3 * (10 + 99 / 100), -4e-3, 7e-3])
    est.update((10, -4, 7), (0.0, 0.0, -9.81), 0.0)
    assert est.rate_rad_s == pytest.approx([-0.99e-3, 0.0, 0.0], abs=1e-12)
