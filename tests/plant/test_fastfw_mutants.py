"""The compiled tick's edges that mutation testing (scripts/mutation.py, target ``fastfw``,
session 5, kernels run as plain Python under ``NUMBA_DISABLE_JIT=1``) found untested: the
IK's clamp of a sine rounded past 1, the motors' clamp of a negative duty beyond a smaller
``pwm_permille_max``, yaw and pitch landing on +pi exactly, a setpoint before the first
sample, and ``warm``."""

import math

import numba
import numpy as np
import pytest

from plant import estimator, fastfw
from plant import fastfw_kernel as k
from plant.fastfw import FastFirmware
from plant.fastmodel import S_DUTY
from plant.firmware import Firmware
from plant.simulator import SensorReading, Simulator
from tests.plant.test_fastfw import assert_same, python_number_readings  # noqa: F401 (autouse: Python-number readings under NUMBA_DISABLE_JIT)


@pytest.mark.parametrize("theta,alpha_des", [
    # the same cases as tests/plant/test_estimator_edges_mutants.py: sin(roll target) rounds
    # to 1 + 2^-52 and -1 - 2^-52
    ((0.03, 0.1, -0.12), (0.88, math.pi / 2, 0.02)),
    ((-0.54, -0.08, 0.29), (-0.92, -math.pi / 2, -0.52)),
    ((0.2, -0.3, 0.4), (0.1, 0.2, 0.3)),
])
def test_the_kernels_joint_target_is_the_references_where_the_sine_rounds_past_one(theta, alpha_des):
    F = np.zeros(k.N_F)
    F[k.F_TH:k.F_TH + 3] = theta
    F[k.F_ALPHA:k.F_ALPHA + 3] = theta
    r_d = estimator.rot_zxy(*alpha_des)
    F[k.F_R_D:k.F_R_D + 9] = r_d
    want = estimator.joint_target_from_attitude(theta, theta, alpha_des, r_d)
    got = tuple(k._joint_target(F))
    assert got == want and repr(got) == repr(want)


def test_the_kernels_duty_write_clamps_both_ways_as_the_simulator():
    """With ``pwm_permille_max`` below 1000 a full duty is beyond it either way."""
    sim = Simulator(seed=0)
    S = sim._S.copy()
    I = np.zeros(k.N_I, dtype=np.int64)
    for duty in ((-1000, 1000, 7), (1000, -1000, -7), (-801, 801, 800)):
        I[k.I_MOTOR:k.I_MOTOR + 3] = duty
        k.set_duty(S, I, 800.0)
        sim._pwm_max = 800.0
        sim.set_duty_permille(duty)
        assert S[S_DUTY:S_DUTY + 3].tolist() == sim._S[S_DUTY:S_DUTY + 3].tolist()
        assert S[S_DUTY:S_DUTY + 3].tolist() == [max(-800.0, min(800.0, float(d))) for d in duty]


def test_warm_runs_each_entry_kernel():
    """``warm`` runs both entry kernels once with the types the firmware uses (compiled or
    loaded from the cache with the JIT on; as plain Python without it), and raises nothing."""
    fastfw.warm()
    if not numba.config.DISABLE_JIT:
        for kernel in fastfw.kernels():
            assert kernel.signatures


def _start_yaw_reaching_pi(lsb: float) -> float:
    """A magnetometer yaw y0 (near pi) with y0 + 0.01 s x 1 LSB == pi exactly in floats."""
    x = math.pi - 0.01 * lsb
    for _ in range(100):
        y1 = estimator.wrap(x) + 0.01 * lsb
        if y1 == math.pi:
            return x
        x = math.nextafter(x, 4.0 if y1 < math.pi else 0.0)
    raise AssertionError("no start yaw found")


def _start_pitch_reaching_pi(lsb: float) -> float:
    """An accelerometer x (camera upside down, z = +9.81) whose pitch atan2(x, -z) plus
    0.01 s x 1 LSB is pi exactly."""
    lo, hi = 0.0, 2 * math.sin(0.01 * lsb) * 9.81  # the pitch falls as x grows: bisect
    for _ in range(200):
        fx = 0.5 * (lo + hi)
        p1 = math.atan2(fx, -9.81) + 0.01 * lsb
        if p1 == math.pi:
            return fx
        lo, hi = (lo, fx) if p1 < math.pi else (fx, hi)
    raise AssertionError("no start pitch found")


def test_the_kernels_wrap_of_exactly_pi_is_the_references():
    """Yaw and pitch that land on +pi exactly are wrapped to -pi ([-pi, pi)), in both ticks."""
    ref, fast = Firmware(), FastFirmware()
    lsb = ref.imu.lsb
    enc = (512, 512, 512)
    y0 = _start_yaw_reaching_pi(lsb)
    fx = _start_pitch_reaching_pi(lsb)
    for reading in (SensorReading(0.0, enc, (0, 0, 0), (0.0, 0.0, -9.81), y0),
                    SensorReading(0.01, enc, (1, 0, 0), (0.0, 0.0, -9.81), math.pi)):
        assert ref.tick(reading) == fast.tick(reading)
        assert_same(ref, fast, "yaw")
    assert ref.attitude_rad[0] == -math.pi
    ref, fast = Firmware(), FastFirmware()
    for reading in (SensorReading(0.0, enc, (0, 0, 0), (fx, 0.0, 9.81), 0.0),
                    SensorReading(0.01, enc, (0, 0, 1), (0.0, 0.0, -30.0), 0.0)):  # 30 m/s^2: not trusted
        assert ref.tick(reading) == fast.tick(reading)
        assert_same(ref, fast, "pitch")
    assert ref.attitude_rad[2] == -math.pi


def test_a_setpoint_before_the_first_sample_is_kept_by_the_kernel():
    """JPOS set before any reading: the first sample starts the encoders (their rates 0)
    and leaves the references alone, in both ticks."""
    ref, fast = Firmware(), FastFirmware()
    for fw in (ref, fast):
        fw.set_setpoint("JPOS", (0.1, 0.2, 0.3))
    reading = SensorReading(0.0, (600, 530, 470), (3, -2, 1), (0.0, 0.0, -9.81), 0.0)
    for _ in range(3):
        assert ref.tick(reading) == fast.tick(reading)
        assert_same(ref, fast, "first samples")
    assert ref.theta_ref_rad == [0.1, 0.2, 0.3]


@pytest.mark.parametrize("mode,setpoint", [("JVEL", (0.4, -0.3, 0.2)), ("RATE", (0.3, 0.1, -0.2))])
def test_a_rate_setpoint_expiring_inside_a_batch_of_compiled_ticks_is_the_reference(monkeypatch, mode, setpoint):
    """No listener, so the batch loop neither pulls nor pushes between its ticks: the expiry
    (clarification 9: hold, position PIDs reset) happens inside the compiled ticks only."""
    from app.core.links.direct import DirectClient

    monkeypatch.setenv("KARDAN_FASTFW", "0")
    ref = DirectClient(seed=4)
    monkeypatch.setenv("KARDAN_FASTFW", "1")
    fast = DirectClient(seed=4)
    assert type(fast.device.firmware) is FastFirmware
    for c in (ref, fast):
        c.set_setpoint("JPOS", (0.3, -0.2, 0.25))
        c.wait_ticks(60)
        c.set_setpoint(mode, setpoint)
        c.wait_ticks(90)  # expires after 50
    assert ref.device.sim._S.tobytes() == fast.device.sim._S.tobytes()
    assert_same(ref.device.firmware, fast.device.firmware, mode)
    assert ref.device.firmware._rate_active is False


def test_fastfirmware_refuses_iq24_with_this_text():
    with pytest.raises(ValueError) as exc:
        FastFirmware(fixed_point=True)
    assert str(exc.value) == "FastFirmware is the float firmware; IQ24 runs plant.firmware.Firmware"
