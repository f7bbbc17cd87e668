"""Estimator edges that mutation testing (scripts/mutation.py, target ``estimator``, session 5)
found untested: J^-1 at and near gimbal lock, the IK's clamp of a sine rounded past 1, the
power-up and first-sample state, the wrap of yaw and pitch to [-pi, pi) at its ends, and the
encoder's half-turn step.  Expected values from the seed's formulas ((2.37), (3.6)-(3.8)),
written here."""

from __future__ import annotations

import math

import pytest

from plant.estimator import AttitudeEstimator, EncoderChannel, jinv_apply, joint_target_from_attitude
from plant.firmware import Firmware

G = 9.81
LSB = math.radians(2000.0) / 32768
LEVEL = (0.0, 0.0, -G)


def expected_jinv(c2, s2, c3, s3, p_yaw, p_roll, p_pitch):
    w1 = (c3 * p_yaw - s3 * p_roll) / c2
    return w1, s3 * p_yaw + c3 * p_roll, p_pitch - s2 * w1


@pytest.mark.parametrize("roll", [math.pi / 2, -math.pi / 2])
def test_jinv_at_gimbal_lock_divides_by_1e_minus_6(roll):
    """cos(roll) within +/-1e-6 is replaced by 1e-6: large but finite, and exactly that."""
    pitch, p = 0.3, (2e-6, 1e-6, 0.5)
    got = jinv_apply(roll, pitch, *p)
    want = expected_jinv(1e-6, math.sin(roll), math.cos(pitch), math.sin(pitch), *p)
    assert got == pytest.approx(want, rel=1e-12)
    assert abs(got[0]) < 10.0  # (c3 * 2e-6 - s3 * 1e-6) / 1e-6: about 1.6, not / 6e-17


@pytest.mark.parametrize("roll", [2.0, -2.0, 3.0, 1.0])
def test_jinv_away_from_gimbal_lock_uses_the_true_cosine(roll):
    """A negative cos(roll) (the camera past 90 deg) is divided by as it is."""
    pitch, p = -0.4, (0.7, -0.2, 0.1)
    got = jinv_apply(roll, pitch, *p)
    assert got == pytest.approx(expected_jinv(math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                                              *p), rel=1e-12)


@pytest.mark.parametrize("theta,alpha_des,roll", [
    # R(theta) R(alpha)^T R(alpha_des) with alpha = theta: the roll target's sine rounds to
    # 1 + 2^-52 and -1 - 2^-52 (found by search): clamped, asin gives +/-pi/2, not an error
    ((0.03, 0.1, -0.12), (0.88, math.pi / 2, 0.02), math.pi / 2),
    ((-0.54, -0.08, 0.29), (-0.92, -math.pi / 2, -0.52), -math.pi / 2),
])
def test_joint_target_clamps_a_sine_rounded_past_one(theta, alpha_des, roll):
    t = joint_target_from_attitude(theta, theta, alpha_des)
    assert t[1] == roll
    assert all(math.isfinite(v) for v in t)


def test_power_up_state_is_zero_before_the_first_sample():
    est = AttitudeEstimator(LSB)
    assert est.rate_rad_s == [0.0, 0.0, 0.0] and est.alpha_rad == [0.0, 0.0, 0.0]
    for fixed in (False, True):
        ch = EncoderChannel(fixed_point=fixed)
        assert ch.theta_rad == 0 and ch.omega_rad_s == 0
    fw = Firmware()
    assert fw.gyro_rad_s == (0.0, 0.0, 0.0) and fw.attitude_rad == (0.0, 0.0, 0.0)
    assert fw.joint_rates_rad_s == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("fixed", [False, True])
def test_the_first_encoder_sample_starts_at_rest(fixed):
    ch = EncoderChannel(fixed_point=fixed)
    ch.update(700)
    assert ch.omega_rad_s == 0
    assert ch.theta_rad == pytest.approx(700 * 2 * math.pi / 1024 - math.pi, abs=1e-4)  # IQ24 step: 2^-24 x 700


def test_the_first_imu_sample_takes_the_accelerometers_tilt_and_the_magnetometers_yaw():
    roll, pitch = 0.2, -0.3
    # at rest the specific force is -g (-c2 s3, s2, c2 c3) (seed 2.55, z down)
    f = (G * math.cos(roll) * math.sin(pitch), -G * math.sin(roll), -G * math.cos(roll) * math.cos(pitch))
    est = AttitudeEstimator(LSB)
    est.update((0, 0, 0), f, 1.0)
    assert est.alpha_rad == pytest.approx([1.0, roll, pitch], abs=1e-12)
    est = AttitudeEstimator(LSB)
    est.update((0, 0, 0), f, 4.0)  # the yaw is wrapped to [-pi, pi)
    assert est.alpha_rad[0] == pytest.approx(4.0 - 2 * math.pi, abs=1e-12)


def test_yaw_and_pitch_stay_in_minus_pi_to_pi():
    """-pi itself is inside the range (kept); past -pi the angle wraps to near +pi; a pitch
    of a normal sample is not shifted by 2 pi."""
    est = AttitudeEstimator(LSB)
    est.update((0, 0, 0), LEVEL, -math.pi)
    assert est.alpha_rad[0] == -math.pi
    est.update((0, 0, 0), LEVEL, -math.pi)
    assert est.alpha_rad[0] == -math.pi
    assert est.alpha_rad[2] == 0.0
    # upside down: the accelerometer's pitch is atan2(-0.0, -g) = -pi, kept at -pi
    est = AttitudeEstimator(LSB)
    est.update((0, 0, 0), (-0.0, 0.0, G), 0.0)
    assert est.alpha_rad[2] == -math.pi
    est.update((0, 0, 0), (-0.0, 0.0, G), 0.0)
    assert est.alpha_rad[2] == -math.pi
    # yaw turning at -10 rad/s from -3.1: one sample later it is past -pi, so near +pi
    est = AttitudeEstimator(LSB)
    est.update((0, 0, 0), LEVEL, -3.1)
    g_yaw = round(-10.0 / LSB)
    est.update((g_yaw, 0, 0), LEVEL, -3.1)
    yaw = -3.1 + 0.01 * g_yaw * LSB
    yaw += 0.5 * 0.01 * (-3.1 - yaw)
    assert yaw < -math.pi
    assert est.alpha_rad[0] == pytest.approx(yaw + 2 * math.pi, abs=1e-12)
    # a pitch rate: the pitch moves and stays in range (no +2 pi shift)
    est = AttitudeEstimator(LSB)
    est.update((0, 0, 0), LEVEL, 0.0)
    est.update((0, 0, round(1.0 / LSB)), LEVEL, 0.0)
    assert 0.0 < est.alpha_rad[2] < 0.02


@pytest.mark.parametrize("fixed", [False, True])
def test_half_a_turn_forward_and_back_returns_to_the_start(fixed):
    """A step of exactly half a turn is taken as +512 and -512 (not both as +512)."""
    ch = EncoderChannel(fixed_point=fixed)
    for n in (0, 512, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0):
        ch.update(n)
    assert ch.theta_rad == pytest.approx(-math.pi, abs=1e-5)


@pytest.mark.parametrize("start,rate", [(3.1, 10.0), (-3.1, -10.0)])
def test_yaw_turning_past_plus_or_minus_pi_wraps_once(start, rate):
    est = AttitudeEstimator(LSB)
    est.update((0, 0, 0), LEVEL, start)
    g_yaw = round(rate / LSB)
    est.update((g_yaw, 0, 0), LEVEL, start)
    yaw = start + 0.01 * g_yaw * LSB
    yaw += 0.5 * 0.01 * (start - yaw)
    assert abs(yaw) > math.pi
    assert est.alpha_rad[0] == pytest.approx(yaw - math.copysign(2 * math.pi, yaw), abs=1e-12)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_pitch_turning_past_plus_or_minus_pi_wraps_once(side):
    """Upside down, 0.05 rad from +/-pi, pitching on at 10 rad/s with an untrusted
    accelerometer (30 m/s^2): one sample later the pitch is past +/-pi, wrapped once."""
    est = AttitudeEstimator(LSB)
    fx = side * 0.05 * G
    est.update((0, 0, 0), (fx, 0.0, G), 0.0)
    p0 = math.atan2(fx, -G)
    assert est.alpha_rad[2] == p0
    g_pitch = round(side * 10.0 / LSB)
    est.update((0, 0, g_pitch), (0.0, 0.0, -30.0), 0.0)
    pitch = p0 + 0.01 * g_pitch * LSB
    assert abs(pitch) > math.pi
    assert est.alpha_rad[2] == pytest.approx(pitch - math.copysign(2 * math.pi, pitch), abs=1e-12)


def test_the_default_calibration_averages_100_samples():
    est = AttitudeEstimator(LSB)
    est.start_calibration()
    done = [est.update((10 + i % 3, -4, 7), LEVEL, 0.0) for i in range(100)]
    assert done == [False] * 99 + [True]
    s0 = sum(10 + i % 3 for i in range(100))
    assert est.bias_rad_s == pytest.approx([s0 * LSB / 100, -4 * LSB, 7 * LSB])


@pytest.mark.parametrize("g_factor,trusted", [(1.1, True), (0.9, True), (1.2, False), (0.8, False)])
def test_the_accelerometer_is_trusted_within_15_percent_of_g(g_factor, trusted):
    est = AttitudeEstimator(LSB)
    assert (est.tilt_from_accel(0.0, 0.0, -g_factor * G) is not None) is trusted


def test_a_float_channel_holds_float_rates_from_the_first_sample():
    ch = EncoderChannel()
    ch.update(700)
    assert type(ch.omega) is float and type(ch.theta) is float
    ch = EncoderChannel(fixed_point=True)
    ch.update(700)
    assert type(ch.omega) is int
