"""Estimator behaviour that mutation testing (scripts/mutation.py, target ``estimator``)
found untested: the unwrap of big steps both ways across the seam and the exact Z-X-Y
attitude integration.  Encoder mapping and EMA weights from the seed ((3.6)-(3.8), ERRATA)."""

from __future__ import annotations

import math

import pytest
from scipy.spatial.transform import Rotation

from plant.estimator import AttitudeEstimator, EncoderChannel

STEP = 2 * math.pi / 1024


@pytest.mark.parametrize("fixed", [False, True])
@pytest.mark.parametrize("first,second,dn", [
    (100, 400, 300),     # 300 counts forward: less than half a turn, taken as it is
    (400, 100, -300),
    (1020, 3, 7),        # through the seam upwards: the short way, +7
    (3, 1020, -7),       # and downwards, -7
    (0, 511, 511),
    (511, 0, -511),
])
def test_a_step_is_taken_the_short_way(fixed, first, second, dn):
    ch = EncoderChannel(fixed_point=fixed)
    ch.update(first)
    start = ch.theta_rad
    ch.update(second)
    # (3.7): half the step after one sample; (3.8): a quarter of the raw rate
    assert ch.theta_rad - start == pytest.approx(0.5 * dn * STEP, abs=2e-5)  # IQ24: 2^-24 per count
    raw = dn * STEP * 100
    if fixed and abs(raw) >= 128:  # IQ24 holds [-128, 128): the raw rate saturates
        raw = math.copysign(128 - 2**-24, raw)
    assert ch.omega_rad_s == pytest.approx(0.25 * raw, abs=1e-5)


def test_attitude_integrates_a_body_rate_about_a_tilted_axis():
    """Roll and pitch at once: the Euler rates are J^-1(alpha) Phi, not Phi itself."""
    lsb = math.radians(2000.0) / 32768
    est = AttitudeEstimator(lsb, 0.01, k_tilt=0.0, k_yaw=0.0)   # pure integration
    est.update((0, 0, 0), (0.0, 0.0, -9.81), 0.0)
    words = (round(0.4 / lsb), round(0.3 / lsb), round(-0.2 / lsb))   # yaw z3, roll x3, pitch y3
    phi = [w * lsb for w in words]
    for _ in range(100):
        est.update(words, (0.0, 0.0, 0.0), 0.0)   # accel not trusted (0 g): gyro only
    # the same constant body rate applied to gR3 = Rz Rx Ry for 1 s, exactly
    omega_body = (phi[1], phi[2], phi[0])      # (x3, y3, z3)
    r = Rotation.from_rotvec(omega_body)       # body-fixed constant rate: R(t) = R0 exp(t [w])
    yaw, roll, pitch = r.as_euler("ZXY")
    assert est.alpha_rad == pytest.approx([yaw, roll, pitch], abs=2e-4)
