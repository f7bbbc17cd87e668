"""Firmware loop behaviour that mutation testing (scripts/mutation.py, target ``firmware``,
session 5) found untested: the ATT feed-forward with the joints moving, axis by axis.

The firmware runs on synthetic readings (encoders stepping a fixed count per tick, a constant
gyro rate), so each joint has its own rate; every expected number is computed here from the
seed's kinematics (Rz Rx Ry, frame 3 body rates), not from the firmware's helpers.
"""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from plant.firmware import Firmware
from plant.simulator import SensorReading
from protocol.types import Gain, all_gain_keys

COUNTS = 1024  # 10-bit encoders, theta = 2 pi n / 1024 - pi (ERRATA "encoder mapping")
GYRO_LSB_RAD_S = math.radians(2000.0) / 32768  # sign + 15 bits at +/-2000 deg/s


def counts_of(theta) -> list[int]:
    return [round((t + math.pi) * COUNTS / (2 * math.pi)) % COUNTS for t in theta]


def jacobian(theta) -> np.ndarray:
    """Body rates of frame 3 (yaw z3, roll x3, pitch y3) per unit joint rate, by central
    differences of Rz(yaw) Rx(roll) Ry(pitch)."""
    h = 1e-6
    r0 = Rotation.from_euler("ZXY", theta).as_matrix()
    cols = []
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        dr = (Rotation.from_euler("ZXY", np.add(theta, d)).as_matrix()
              - Rotation.from_euler("ZXY", np.subtract(theta, d)).as_matrix()) / (2 * h)
        s = r0.T @ dr
        cols.append((s[1, 0], s[2, 1], s[0, 2]))
    return np.array(cols).T


@pytest.mark.parametrize("fixed_point", [False, True])
def test_att_feed_forward_adds_each_joints_own_rate(fixed_point):
    """ATT's velocity reference with the position loop off is Omega - J^-1(theta) Phi_f per
    axis: with the joints moving at three different rates (and the camera turning), each
    axis' reference carries its own joint's rate, so J (Omega - w_ref) is the measured Phi_f."""
    fw = Firmware(fixed_point=fixed_point)
    for key in all_gain_keys():
        if key.loop == "POS":
            fw.set_gain(key, Gain(0.0, 0.0, 0.0))
    n = counts_of((0.0, 0.3, -0.4))
    phi = (0.5, -0.3, 0.2)  # camera rates yaw (z3), roll (x3), pitch (y3)
    gyro = tuple(round(g / GYRO_LSB_RAD_S) for g in phi)
    step = (2, -3, 5)  # counts per tick: 1.2, -1.8, 3.1 rad/s
    fw.tick(SensorReading(0.0, tuple(n), gyro, (0.0, 0.0, -9.81), 0.0))
    fw.set_mode("ATT")
    for _ in range(12):
        n = [(c + s) % COUNTS for c, s in zip(n, step, strict=True)]
        fw.tick(SensorReading(0.0, tuple(n), gyro, (0.0, 0.0, -9.81), 0.0))
    om = np.array(fw.joint_rates_rad_s)
    w = np.array(fw.omega_ref_rad_s)
    # the joint rates are the steps' (filtered: close to them after 12 ticks) and differ
    assert om == pytest.approx(np.array(step) * 2 * math.pi / COUNTS * 100.0, rel=0.1)
    # the joint limits are far: no clamp on the reference
    assert np.abs(w).max() < 5.0
    assert jacobian(fw.joint_angles_rad) @ (om - w) == pytest.approx(fw.gyro_rad_s, abs=2e-3)
    # and not a mix-up of axes: the reference changes by each joint's own rate
    assert np.abs(om - w - np.linalg.solve(jacobian(fw.joint_angles_rad), fw.gyro_rad_s)).max() < 2e-3


def test_a_reading_of_numpy_arrays_ticks_as_the_same_reading_in_python_numbers():
    """``Firmware.tick`` takes a reading whose fields are numpy arrays (what the plain-Python
    sensor read gives) and computes what it does on the same numbers as tuples."""
    ref, fw = Firmware(), Firmware()
    n = counts_of((0.1, -0.2, 0.3))
    gyro, acc = (120, -40, 75), (0.5, -0.3, -9.7)
    for i in range(30):
        if i == 3:
            for f in (ref, fw):
                f.set_setpoint("ATT", (0.05, 0.1, -0.1))
        n = [(c + s) % COUNTS for c, s in zip(n, (1, -1, 2), strict=True)]
        r = SensorReading(0.01 * i, tuple(n), gyro, acc, 0.2)
        duty_ref = ref.tick(r)
        duty = fw.tick(r._replace(encoder_counts=np.array(n), gyro_lsb=np.array(gyro), accel_m_s2=np.array(acc)))
        assert duty == duty_ref and repr(duty) == repr(duty_ref)
        assert fw.references == ref.references and fw.attitude_rad == ref.attitude_rad
    assert repr(fw.joint_angles_rad) == repr(ref.joint_angles_rad)
    assert any(duty_ref)


@pytest.mark.parametrize("fixed_point", [False, True])
@pytest.mark.parametrize("pitch_d,camera_pitch_rate,limit", [(0.95, -10.0, 1.0), (-1.55, 10.0, -1.6)])
def test_att_pitch_reference_is_clamped_to_the_joint_limits_when_the_base_moves(fixed_point, pitch_d,
                                                                                camera_pitch_rate, limit):
    """Pitch's software limits are -1.6..1.0 rad (assets/gimbal.toml): a camera turned 0.1 rad
    away from a setpoint near a limit needs a joint angle beyond it, clamped (clarification 16)."""
    fw = Firmware(fixed_point=fixed_point)
    r = SensorReading(0.0, tuple(counts_of((0.0, 0.0, 0.0))), (0, 0, 0), (0.0, 0.0, -9.81), 0.0)
    for _ in range(2):
        fw.tick(r)
    fw.set_setpoint("ATT", (0.0, 0.0, pitch_d))
    fw.tick(r)
    assert fw.theta_ref_rad[2] == pytest.approx(pitch_d, abs=1e-3)
    fw.tick(r._replace(gyro_lsb=(0, 0, round(camera_pitch_rate / GYRO_LSB_RAD_S))))
    assert abs(fw.attitude_rad[2]) > 0.09
    assert fw.theta_ref_rad[2] == limit
