"""Sensor processing of the firmware: encoders (seed (3.6)-(3.8)) and the IMU attitude filter.

Everything here runs once per 10 ms control tick on scalars (``math``, no numpy): the
closed-loop simulation must reach 200x real time, i.e. 50 us per tick for everything.

Encoders
    ``theta_raw = 2 pi n / 1024 - pi`` (10-bit, 180 deg offset, ERRATA "encoder mapping").
    Counts are unwrapped across the 0/1023 seam (a step of more than half a turn between
    two samples is taken the short way), so the filtered angle stays continuous across
    +/-pi; telemetry wraps it again.

    Velocity gate (the seed's "if the angular distance ... is large enough", (3.6)):
    ``omega_raw = (n_k - n_k-1) * 2 pi / 1024 * Fs`` when the step is at least
    ``GATE_COUNTS`` = 1 count, else 0: the gate is one quantum (0.614 rad/s per sample), so
    the raw velocity is 0 exactly while the count stands still.  Wider gates were tried
    and rejected (docs/firmware.md): a 2-count gate with an 8-sample window, and
    rejecting one-count reversals as dither, both suppress the +/-0.614 rad/s flicker at
    rest but add lag or hide reversals, and made the 100 Hz yaw loop limit-cycle.
    The EMAs (3.7) ``theta = theta/2 + theta_raw/2`` and (3.8) ``omega = 3/4 omega + 1/4
    omega_raw`` follow (weights from ``params.sensors``).

IMU
    Gyro words are sign + 15 bits at +/-2000 deg/s (1.065e-3 rad/s per LSB), ordered
    (yaw z3, roll x3, pitch y3); a bias measured by ``$CAL`` is subtracted.  The attitude
    alpha = (yaw, roll, pitch) of gR3 = Rz Rx Ry integrates the exact Z-X-Y Euler kinematics
    ``alpha_dot = J^-1(alpha) Phi`` (the (2.37) structure, midpoint rule), then a
    complementary filter pulls roll and pitch toward the accelerometer tilt with gain
    ``K_TILT`` = 1.0 1/s (time constant 1 s) and yaw toward the magnetometer with
    ``K_YAW`` = 0.5 1/s (2 s).  The accelerometer is ignored while its magnitude is more than
    15 % away from g (the camera is accelerating), so base shaking does not tilt the
    estimate.  A residual gyro bias b leaves a steady error b / K: run ``$CAL`` first.
"""

from __future__ import annotations

import math

from plant import iq24
from plant.kinematics import ik_zxy, rot_zxy

__all__ = ["AttitudeEstimator", "EncoderChannel", "ik_zxy", "jinv_apply", "joint_target_from_attitude",
           "rot_zxy", "wrap"]

TWO_PI = 2.0 * math.pi
GATE_COUNTS = 1
K_TILT = 1.0
K_YAW = 0.5
ACCEL_TRUST = 0.15
GRAVITY_M_S2 = 9.81


def wrap(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % TWO_PI - math.pi


# -- scalar kinematics (fast twins of plant.kinematics, tested equal) --------------------------
def joint_target_from_attitude(theta, alpha, alpha_des, r_des=None) -> tuple[float, float, float]:
    """Seed 2.2.2 with the exact error 3Re = gR3(alpha)^T gR3(alpha_des): IK(0R3(theta) 3Re).

    ``r_des`` may pass gR3(alpha_des) pre-computed (it changes only with the setpoint).
    """
    # rot(theta) @ rot(alpha)^T @ r_des term by term, in the same order
    # of operations, with only the five entries ik_zxy reads of the final product
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = rot_zxy(alpha[0], alpha[1], alpha[2])
    n0, n1, n2, n3, n4, n5, n6, n7, n8 = r_des if r_des is not None else rot_zxy(*alpha_des)
    e0, e1, e2 = a0 * n0 + a3 * n3 + a6 * n6, a0 * n1 + a3 * n4 + a6 * n7, a0 * n2 + a3 * n5 + a6 * n8
    e3, e4, e5 = a1 * n0 + a4 * n3 + a7 * n6, a1 * n1 + a4 * n4 + a7 * n7, a1 * n2 + a4 * n5 + a7 * n8
    e6, e7, e8 = a2 * n0 + a5 * n3 + a8 * n6, a2 * n1 + a5 * n4 + a8 * n7, a2 * n2 + a5 * n5 + a8 * n8
    t0, t1, t2, t3, t4, t5, t6, t7, t8 = rot_zxy(theta[0], theta[1], theta[2])
    s2 = t6 * e1 + t7 * e4 + t8 * e7
    s2 = 1.0 if s2 > 1.0 else -1.0 if s2 < -1.0 else s2
    return (math.atan2(-(t0 * e1 + t1 * e4 + t2 * e7), t3 * e1 + t4 * e4 + t5 * e7), math.asin(s2),
            math.atan2(-(t6 * e0 + t7 * e3 + t8 * e6), t6 * e2 + t7 * e5 + t8 * e8))


def jinv_apply(roll: float, pitch: float, p_yaw: float, p_roll: float, p_pitch: float):
    """J^-1 (2.37) at (roll, pitch) applied to (yaw, roll, pitch) camera rates ((2.38) order fix)."""
    c2, s2, c3, s3 = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    if -1e-6 < c2 < 1e-6:  # gimbal lock (roll = +/-90 deg): keep the numbers finite
        c2 = 1e-6
    w1 = (c3 * p_yaw - s3 * p_roll) / c2
    return w1, s3 * p_yaw + c3 * p_roll, p_pitch - s2 * w1


# -- encoders ----------------------------------------------------------------------------------
class EncoderChannel:
    """One joint's encoder processing: unwrap, gated backward difference (3.6), the EMAs.

    In ``fixed_point`` mode angle, velocity and both EMAs are IQ24 integers as on the
    target (``theta``/``omega`` are then ints; ``theta_rad``/``omega_rad_s`` are their values).
    """

    __slots__ = (
        "counts", "step_rad", "offset_rad", "fs_hz", "fixed", "w_theta", "w_omega", "_n_prev", "_unw",
        "theta", "omega", "_step_iq", "_offset_iq", "_w_theta_iq", "_w_omega_iq",
    )

    def __init__(self, counts: int = 1024, offset_rad: float = math.pi, fs_hz: float = 100.0,
                 fixed_point: bool = False, ema_theta: float = 0.5, ema_omega: float = 0.25) -> None:
        self.counts = counts
        self.step_rad = TWO_PI / counts
        self.offset_rad = offset_rad
        self.fs_hz = fs_hz
        self.fixed = fixed_point
        self.w_theta = ema_theta
        self.w_omega = ema_omega
        self._step_iq = iq24.to_iq(self.step_rad)
        self._offset_iq = iq24.to_iq(offset_rad)
        self._w_theta_iq = iq24.to_iq(ema_theta)
        self._w_omega_iq = iq24.to_iq(ema_omega)
        self._n_prev: int | None = None
        self._unw = 0        # unwrapped counts
        self.theta = 0
        self.omega = 0

    @property
    def theta_rad(self) -> float:
        return self.theta * iq24.LSB if self.fixed else self.theta

    @property
    def omega_rad_s(self) -> float:
        return self.omega * iq24.LSB if self.fixed else self.omega

    def update(self, n: int) -> None:
        """Process one reading ``n`` (0..counts-1)."""
        if self._n_prev is None:  # first sample: start the filters at the reading
            self._n_prev = self._unw = n
            self.theta = self._theta_of(n)
            self.omega = 0 if self.fixed else 0.0
            return
        dn = n - self._n_prev
        counts = self.counts
        half = counts >> 1
        if dn > half:
            dn -= counts
        elif dn < -half:
            dn += counts
        self._n_prev = n
        unw = self._unw + dn
        self._unw = unw
        d = dn if (dn >= GATE_COUNTS or dn <= -GATE_COUNTS) else 0  # the (3.6) gate
        if self.fixed:
            w_raw = iq24.sat(d * self._step_iq * int(self.fs_hz))
            th = self.theta
            self.theta = iq24.sat(th + ((self._w_theta_iq * (self._theta_of(unw) - th)) >> 24))
            om = self.omega
            self.omega = iq24.sat(om + ((self._w_omega_iq * (w_raw - om)) >> 24))
        else:
            step = self.step_rad
            th = self.theta
            self.theta = th + self.w_theta * (unw * step - self.offset_rad - th)
            om = self.omega
            self.omega = om + self.w_omega * (d * step * self.fs_hz - om)

    def _theta_of(self, unw: int):
        if self.fixed:
            return iq24.sat(unw * self._step_iq - self._offset_iq)
        return unw * self.step_rad - self.offset_rad


# -- IMU ---------------------------------------------------------------------------------------
class AttitudeEstimator:
    """Gyro bias removal, Z-X-Y attitude integration and the complementary filter.

    Attributes
    ----------
    rate_rad_s
        Bias-corrected camera rates (yaw z3, roll x3, pitch y3) of the last sample.
    alpha_rad
        Attitude estimate (yaw, roll, pitch), yaw wrapped to +/-pi.
    bias_rad_s
        The gyro bias subtracted (from ``$CAL``; zero at power-up).
    """

    def __init__(self, gyro_lsb_rad_s: float, ts_s: float = 0.01, k_tilt: float = K_TILT,
                 k_yaw: float = K_YAW, gravity_m_s2: float = GRAVITY_M_S2) -> None:
        self.lsb = gyro_lsb_rad_s
        self.ts_s = ts_s
        self.k_tilt = k_tilt
        self.k_yaw = k_yaw
        self.g = gravity_m_s2
        self.bias_rad_s = [0.0, 0.0, 0.0]
        self.rate_rad_s = [0.0, 0.0, 0.0]
        self.alpha_rad = [0.0, 0.0, 0.0]
        self._started = False
        self._euler_rate = [0.0, 0.0, 0.0]
        self._cal_left = 0
        self._cal_n = 0
        self._cal_sum = [0, 0, 0]

    # calibration ------------------------------------------------------------------------
    @property
    def calibrating(self) -> bool:
        return self._cal_left > 0

    def start_calibration(self, samples: int = 100) -> None:
        """Average the next ``samples`` raw gyro words into the bias (about 1 s at 100 Hz)."""
        self._cal_left = samples
        self._cal_n = samples
        self._cal_sum = [0, 0, 0]

    def tilt_from_accel(self, fx: float, fy: float, fz: float) -> tuple[float, float] | None:
        """(roll, pitch) from the specific force in the camera frame, or None if not trusted.

        At rest the specific force is minus gravity, -gR3^T (0, 0, g) = -g (-c2 s3, s2, c2 c3)
        (2.55 with z down), so roll = asin(-fy/g), pitch = atan2(fx, -fz).
        """
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if abs(norm - self.g) > ACCEL_TRUST * self.g:
            return None
        return math.atan2(-fy, math.sqrt(fx * fx + fz * fz)), math.atan2(fx, -fz)

    def update(self, gyro_lsb, accel_m_s2, mag_yaw_rad: float) -> bool:
        """Process one IMU sample; returns True on the sample that finishes a calibration."""
        g0, g1, g2 = gyro_lsb
        done = False
        if self._cal_left > 0:
            s = self._cal_sum
            s[0] += g0
            s[1] += g1
            s[2] += g2
            self._cal_left -= 1
            if self._cal_left == 0:
                k = self.lsb / self._cal_n
                self.bias_rad_s = [s[0] * k, s[1] * k, s[2] * k]
                done = True
        lsb, b = self.lsb, self.bias_rad_s
        p_yaw, p_roll, p_pitch = g0 * lsb - b[0], g1 * lsb - b[1], g2 * lsb - b[2]
        r = self.rate_rad_s
        r[0], r[1], r[2] = p_yaw, p_roll, p_pitch
        fx, fy, fz = accel_m_s2
        tilt = self.tilt_from_accel(fx, fy, fz)
        a = self.alpha_rad
        if not self._started:
            self._started = True
            if tilt is not None:
                a[1], a[2] = tilt
            a[0] = wrap(mag_yaw_rad)
            return done
        ts = self.ts_s
        # midpoint rule on alpha_dot = J^-1(alpha) Phi; the midpoint is predicted with the last
        # sample's Euler rates, so one J^-1 evaluation a tick suffices
        h = 0.5 * ts
        q = self._euler_rate
        d1, d2, d3 = jinv_apply(a[1] + h * q[1], a[2] + h * q[2], p_yaw, p_roll, p_pitch)
        q[0], q[1], q[2] = d1, d2, d3
        yaw, roll, pitch = a[0] + ts * d1, a[1] + ts * d2, a[2] + ts * d3
        if tilt is not None:
            kt = self.k_tilt * ts
            roll += kt * (tilt[0] - roll)
            pitch += kt * wrap(tilt[1] - pitch)
        yaw += self.k_yaw * ts * wrap(mag_yaw_rad - yaw)
        # one step moves less than a turn: a compare-and-shift wraps, cheaper than a modulo
        pi = math.pi
        if yaw >= pi:
            yaw -= TWO_PI
        elif yaw < -pi:
            yaw += TWO_PI
        if pitch >= pi:
            pitch -= TWO_PI
        elif pitch < -pi:
            pitch += TWO_PI
        a[0], a[1], a[2] = yaw, roll, pitch
        return done
