"""Compiled (numba) float tick of the firmware: ``Firmware.tick`` in floating point, bit for bit.

The same arithmetic as ``plant.firmware``, ``plant.estimator`` and ``plant.controller`` (the
readable reference), operation for operation and in the same order, on the state held in
two arrays: ``F`` (float64) and ``I`` (int64), layout below.  No ``fastmath``: every
``+ - * /`` is the IEEE operation Python does, ``math.sin/cos/atan2/asin/sqrt`` are the C
library's (as CPython's ``math``), ``%`` of floats is Python's floored modulo (numba copies
CPython's ``float_rem``), ``np.rint`` is Python's ``round`` (half to even) and Python's
``min``/``max`` are written as the comparisons they make.  ``plant.fastfw.FastFirmware``
moves the state between these arrays and the reference objects;
``tests/plant/test_fastfw.py`` runs both side by side and compares every value with ``==``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.fastmodel import S_DUTY

# -- F: float state.  The first 18 are a telemetry row's floats in the log's order ------------
F_TH = 0        # 0-2 filtered encoder angles (rad, unwrapped)
F_ALPHA = 3     # 3-5 attitude estimate (yaw, roll, pitch)
F_THR = 6       # 6-8 joint angle references
F_OM = 9        # 9-11 filtered joint rates
F_RATE = 12     # 12-14 bias-corrected gyro rates (yaw, roll, pitch)
F_OMR = 15      # 15-17 joint rate references
F_ROW = 18      # the floats of a telemetry row: F[:F_ROW]
F_PHI = 18      # 18-20 EMA of the gyro for the ATT/RATE velocity error
F_OSP = 21      # 21-23 JVEL / RATE setpoint
F_ALPHA_D = 24  # 24-26 ATT setpoint
F_R_D = 27      # 27-35 gR3(alpha_d), row-major
F_LIM = 36      # 36-41 joint limits lo, hi per axis
F_BIAS = 42     # 42-44 gyro bias
F_EULER = 45    # 45-47 last sample's Euler rates (midpoint prediction)
F_LSB = 48      # gyro rad/s per LSB
F_TS = 49       # sample time
F_K_TILT = 50
F_K_YAW = 51
F_G = 52        # gravity of the accelerometer trust test
F_GYRO_EMA = 53
F_ENC = 54      # 54-68 per channel: step_rad, offset_rad, fs_hz, w_theta, w_omega
F_PID = 69      # 69-116 per PID (position yaw, roll, pitch, then velocity): b, ki, kd of P and N, I, a
N_F = 117
ENC_N = 5
PID_N = 8

# -- I: integer state ------------------------------------------------------------------------
I_TICK = 0       # 32-bit tick counter
I_MODE = 1       # index into protocol.types.MODES
I_DUTY_SP = 2    # 2-4 DUTY setpoint (permille)
I_RATE_ACTIVE = 5
I_SP_TICK = 6    # tick of the last setpoint
I_MOTOR = 7      # 7-9 the duty of the last tick (permille)
I_ENC_ON = 10    # 10-12 1 once a channel has its first sample
I_NPREV = 13     # 13-15 last count
I_UNW = 16       # 16-18 unwrapped count
I_COUNTS = 19    # 19-21 counts per turn
I_IMU_ON = 22
I_CAL_LEFT = 23
I_CAL_N = 24
I_CAL_SUM = 25   # 25-27
N_I = 28

# the modes as protocol.types.MODES orders them
IDLE, JPOS, JVEL, ATT, RATE, DUTY = range(6)

# plant.firmware / plant.estimator constants (tests/plant/test_fastfw.py checks they agree)
U32 = 0xFFFFFFFF
EXPIRY_TICKS = 50
MAX_JOINT_RATE_RAD_S = 10.0
LIMIT_GAIN_1_S = 40.0
TICK_S = 0.01
ACCEL_TRUST = 0.15
TWO_PI = 2.0 * math.pi
PI = math.pi


@njit(cache=True)
def _wrap(a):
    return (a + PI) % TWO_PI - PI


@njit(cache=True)
def _jinv_apply(roll, pitch, p_yaw, p_roll, p_pitch):
    c2, s2, c3, s3 = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    if -1e-6 < c2 < 1e-6:
        c2 = 1e-6
    w1 = (c3 * p_yaw - s3 * p_roll) / c2
    return w1, s3 * p_yaw + c3 * p_roll, p_pitch - s2 * w1


@njit(cache=True)
def _rot(a, b, c):
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return (ca * cc - sa * sb * sc, -sa * cb, ca * sc + sa * sb * cc,
            sa * cc + ca * sb * sc, ca * cb, sa * sc - ca * sb * cc,
            -cb * sc, sb, cb * cc)


@njit(cache=True)
def _joint_target(F):
    """``estimator.joint_target_from_attitude(theta, alpha, alpha_d, r_d)``."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = _rot(F[F_ALPHA], F[F_ALPHA + 1], F[F_ALPHA + 2])
    r = F_R_D
    n0, n1, n2, n3, n4, n5, n6, n7, n8 = (F[r], F[r + 1], F[r + 2], F[r + 3], F[r + 4], F[r + 5], F[r + 6],
                                          F[r + 7], F[r + 8])
    e0, e1, e2 = a0 * n0 + a3 * n3 + a6 * n6, a0 * n1 + a3 * n4 + a6 * n7, a0 * n2 + a3 * n5 + a6 * n8
    e3, e4, e5 = a1 * n0 + a4 * n3 + a7 * n6, a1 * n1 + a4 * n4 + a7 * n7, a1 * n2 + a4 * n5 + a7 * n8
    e6, e7, e8 = a2 * n0 + a5 * n3 + a8 * n6, a2 * n1 + a5 * n4 + a8 * n7, a2 * n2 + a5 * n5 + a8 * n8
    t0, t1, t2, t3, t4, t5, t6, t7, t8 = _rot(F[F_TH], F[F_TH + 1], F[F_TH + 2])
    s2 = t6 * e1 + t7 * e4 + t8 * e7
    s2 = 1.0 if s2 > 1.0 else -1.0 if s2 < -1.0 else s2
    return (math.atan2(-(t0 * e1 + t1 * e4 + t2 * e7), t3 * e1 + t4 * e4 + t5 * e7), math.asin(s2),
            math.atan2(-(t6 * e0 + t7 * e3 + t8 * e6), t6 * e2 + t7 * e5 + t8 * e8))


@njit(cache=True)
def _encoder(F, I, k, n):
    """``EncoderChannel.update(n)`` (float) of channel ``k``."""
    c = F_ENC + ENC_N * k
    step, offset, fs, w_theta, w_omega = F[c], F[c + 1], F[c + 2], F[c + 3], F[c + 4]
    if I[I_ENC_ON + k] == 0:
        I[I_ENC_ON + k] = 1
        I[I_NPREV + k] = n
        I[I_UNW + k] = n
        F[F_TH + k] = n * step - offset
        F[F_OM + k] = 0.0
        return
    dn = n - I[I_NPREV + k]
    counts = I[I_COUNTS + k]
    half = counts >> 1
    if dn > half:
        dn -= counts
    elif dn < -half:
        dn += counts
    I[I_NPREV + k] = n
    unw = I[I_UNW + k] + dn
    I[I_UNW + k] = unw
    d = dn if (dn >= 1 or dn <= -1) else 0
    th = F[F_TH + k]
    F[F_TH + k] = th + w_theta * (unw * step - offset - th)
    om = F[F_OM + k]
    F[F_OM + k] = om + w_omega * (d * step * fs - om)


@njit(cache=True)
def _imu(F, I, g0, g1, g2, fx, fy, fz, mag):
    """``AttitudeEstimator.update``; returns 1 on the sample that finishes a calibration."""
    done = 0
    if I[I_CAL_LEFT] > 0:
        I[I_CAL_SUM] += g0
        I[I_CAL_SUM + 1] += g1
        I[I_CAL_SUM + 2] += g2
        I[I_CAL_LEFT] -= 1
        if I[I_CAL_LEFT] == 0:
            k = F[F_LSB] / I[I_CAL_N]
            F[F_BIAS] = I[I_CAL_SUM] * k
            F[F_BIAS + 1] = I[I_CAL_SUM + 1] * k
            F[F_BIAS + 2] = I[I_CAL_SUM + 2] * k
            done = 1
    lsb = F[F_LSB]
    p_yaw, p_roll, p_pitch = g0 * lsb - F[F_BIAS], g1 * lsb - F[F_BIAS + 1], g2 * lsb - F[F_BIAS + 2]
    F[F_RATE], F[F_RATE + 1], F[F_RATE + 2] = p_yaw, p_roll, p_pitch
    g = F[F_G]
    if I[I_IMU_ON] == 0:
        I[I_IMU_ON] = 1
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if not abs(norm - g) > ACCEL_TRUST * g:
            F[F_ALPHA + 1] = math.atan2(-fy, math.sqrt(fx * fx + fz * fz))
            F[F_ALPHA + 2] = math.atan2(fx, -fz)
        F[F_ALPHA] = _wrap(mag)
        return done
    ts = F[F_TS]
    h = 0.5 * ts
    a0, a1, a2 = F[F_ALPHA], F[F_ALPHA + 1], F[F_ALPHA + 2]
    d1, d2, d3 = _jinv_apply(a1 + h * F[F_EULER + 1], a2 + h * F[F_EULER + 2], p_yaw, p_roll, p_pitch)
    F[F_EULER], F[F_EULER + 1], F[F_EULER + 2] = d1, d2, d3
    yaw, roll, pitch = a0 + ts * d1, a1 + ts * d2, a2 + ts * d3
    if not abs(math.sqrt(fx * fx + fy * fy + fz * fz) - g) > ACCEL_TRUST * g:
        kt = F[F_K_TILT] * ts
        roll += kt * (math.atan2(-fy, math.sqrt(fx * fx + fz * fz)) - roll)
        pitch += kt * _wrap(math.atan2(fx, -fz) - pitch)
    yaw += F[F_K_YAW] * ts * _wrap(mag - yaw)
    if yaw >= PI:
        yaw -= TWO_PI
    elif yaw < -PI:
        yaw += TWO_PI
    if pitch >= PI:
        pitch -= TWO_PI
    elif pitch < -PI:
        pitch += TWO_PI
    F[F_ALPHA], F[F_ALPHA + 1], F[F_ALPHA + 2] = yaw, roll, pitch
    return done


@njit(cache=True)
def _pid_step(F, j, limited, e, positive):
    """``controller.Pid.step`` of PID ``j`` (0-2 position, 3-5 velocity)."""
    c = F_PID + PID_N * j
    o = c if positive else c + 3
    b, ki, kd = F[o], F[o + 1], F[o + 2]
    v = F[c + 7] + b * e
    if limited:
        if v >= 1.0:
            u = 1.0
        elif v <= -1.0:
            u = -1.0
        else:
            u = v
            F[c + 6] += ki * e
    else:
        u = v
        F[c + 6] += ki * e
    F[c + 7] = F[c + 6] - kd * e
    return u


@njit(cache=True)
def _clamp_refs(F):
    """theta_r = min(hi, max(lo, theta)) per axis, the comparisons Python's min/max make."""
    for i in range(3):
        lo, hi = F[F_LIM + 2 * i], F[F_LIM + 2 * i + 1]
        v = F[F_TH + i]
        v = v if v > lo else lo
        F[F_THR + i] = v if v < hi else hi


@njit(cache=True)
def _closed_loop(F, I, mode):
    """``Firmware._closed_loop`` + ``_cascade`` (float); the duty goes to ``I[I_MOTOR:]``."""
    ff = np.zeros(3)
    rated = mode == JVEL or mode == RATE
    if rated and I[I_RATE_ACTIVE] != 0 and ((I[I_TICK] - I[I_SP_TICK]) & U32) >= EXPIRY_TICKS:
        I[I_RATE_ACTIVE] = 0  # Firmware._hold
        for i in range(3):
            F[F_OSP + i] = 0.0
        _clamp_refs(F)
        for j in range(3):
            F[F_PID + PID_N * j + 6] = 0.0
            F[F_PID + PID_N * j + 7] = 0.0
    if mode == JPOS or (rated and I[I_RATE_ACTIVE] == 0):
        pos_on = True
    elif mode == JVEL:
        for i in range(3):
            ff[i] = F[F_OSP + i]
        pos_on = False
    elif mode == RATE:
        p, sp = F_PHI, F_OSP
        w1, w2, w3 = _jinv_apply(F[F_TH + 1], F[F_TH + 2], F[sp] - F[p], F[sp + 1] - F[p + 1],
                                 F[sp + 2] - F[p + 2])
        m = MAX_JOINT_RATE_RAD_S
        ff[0], ff[1], ff[2] = w1 + F[F_OM], w2 + F[F_OM + 1], w3 + F[F_OM + 2]
        for i in range(3):
            if ff[i] > m:
                ff[i] = m
            elif ff[i] < -m:
                ff[i] = -m
        pos_on = False
    else:  # ATT
        t = _joint_target(F)
        for i in range(3):
            lo, hi = F[F_LIM + 2 * i], F[F_LIM + 2 * i + 1]
            ti = t[i] if t[i] > lo else lo
            F[F_THR + i] = ti if ti < hi else hi
        w1, w2, w3 = _jinv_apply(F[F_TH + 1], F[F_TH + 2], F[F_PHI], F[F_PHI + 1], F[F_PHI + 2])
        ff[0], ff[1], ff[2] = F[F_OM] - w1, F[F_OM + 1] - w2, F[F_OM + 2] - w3
        pos_on = True
    if not pos_on:
        for i in range(3):
            lo, hi = F[F_LIM + 2 * i], F[F_LIM + 2 * i + 1]
            v = F[F_THR + i] + TICK_S * ff[i]
            v = v if v > lo else lo
            F[F_THR + i] = v if v < hi else hi
    for i in range(3):
        w_r = ff[i]
        th_i = F[F_TH + i]
        if pos_on:
            e = F[F_THR + i] - th_i
            w_r += _pid_step(F, i, False, e, e >= 0.0)
        lo, hi = F[F_LIM + 2 * i], F[F_LIM + 2 * i + 1]
        top = LIMIT_GAIN_1_S * (hi - th_i)
        if w_r > top:
            w_r = top
        else:
            bottom = LIMIT_GAIN_1_S * (lo - th_i)
            if w_r < bottom:
                w_r = bottom
        F[F_OMR + i] = w_r
        I[I_MOTOR + i] = int(np.rint(_pid_step(F, 3 + i, True, w_r - F[F_OM + i], w_r >= 0.0) * 1000.0))


@njit(cache=True)
def fw_core(F, I, n0, n1, n2, g0, g1, g2, fx, fy, fz, mag):
    """``Firmware.tick`` (float) on one reading; the duty in ``I[I_MOTOR:I_MOTOR+3]``.

    Returns 1 on the tick that finishes a ``$CAL`` (the caller runs the callbacks).
    """
    I[I_TICK] = (I[I_TICK] + 1) & U32
    _encoder(F, I, 0, n0)
    _encoder(F, I, 1, n1)
    _encoder(F, I, 2, n2)
    done = _imu(F, I, g0, g1, g2, fx, fy, fz, mag)
    w = F[F_GYRO_EMA]
    for i in range(3):
        f = F[F_PHI + i]
        F[F_PHI + i] = f + w * (F[F_RATE + i] - f)
    mode = I[I_MODE]
    if mode == IDLE:
        for i in range(3):
            F[F_THR + i] = F[F_TH + i]
            F[F_OMR + i] = 0.0
            I[I_MOTOR + i] = 0
    elif mode == DUTY:
        if ((I[I_TICK] - I[I_SP_TICK]) & U32) >= EXPIRY_TICKS:
            for i in range(3):
                I[I_DUTY_SP + i] = 0
        for i in range(3):
            I[I_MOTOR + i] = I[I_DUTY_SP + i]
    else:
        _closed_loop(F, I, mode)
    return done


@njit(cache=True)
def set_duty(S, I, pwm_max):
    """``Simulator.set_duty_permille(I[I_MOTOR:])``: the duty held by the motors, clamped."""
    for k in range(3):
        v = float(I[I_MOTOR + k])
        S[S_DUTY + k] = pwm_max if v > pwm_max else (-pwm_max if v < -pwm_max else v)
