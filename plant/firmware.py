"""The gimbal control unit's firmware: seed chapter 3 at 100 Hz, the control tick and its API.

One :meth:`Firmware.tick` per 10 ms sample: encoders and IMU (``plant.estimator``), the
mode's references, the cascade position P -> velocity PI per axis (``plant.controller``,
Algorithm 3.1), PWM permille out.  Commands arrive between ticks through the Python API
(``set_mode``, ``set_setpoint`` ...), which raises :class:`protocol.errors.CommandRejected`
exactly where the UART answers NAK; the UART command layer (``plant.fw_uart``) and the
MAVLink server (``plant.mavlink_device``) both call it.  The gain sets and the simulated
flash are in ``plant.fw_gains``.

Modes (see docs/firmware.md for the whole story)

* ``IDLE``  motors off.
* ``JPOS``  joint angles; the references are clamped to the joint limits.
* ``JVEL``  joint rates, clamped to :data:`MAX_JOINT_RATE_RAD_S`; the position loop is off
  (seed: "the angular position control output is ... set to 0"); theta_r integrates the
  setpoint for ``$R``.  0.5 s after the last ``$SP`` the joints hold where they are.
* ``ATT``   camera attitude: every tick theta_r = IK(0R3(theta) gR3(alpha)^T gR3(alpha_d))
  (exact error rotation) and the velocity feed-forward Omega - J^-1 Phi cancels the base
  motion the gyro sees ((3.4) with Phi_d = 0).
* ``RATE``  camera rates: Omega_d = J^-1 (Phi_d - Phi) + Omega ((3.4), (2.38) order fix);
  expires like JVEL.
* ``DUTY``  open-loop permille, expires to zero output.

Mode switches start from the present state (theta_r = theta, alpha_d = alpha, zero rates,
integrators cleared).  ``$STOP`` sets IDLE, so the very next sample outputs zero.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from plant import iq24
from plant.controller import Pid, PidIQ24
from plant.estimator import (
    AttitudeEstimator,
    EncoderChannel,
    jinv_apply,
    joint_target_from_attitude,
    rot_zxy,
)
from plant.fw_gains import NvStore, factory_gains, seed_simulation_gains
from protocol.errors import CommandRejected
from protocol.types import (
    AXES,
    DEFAULT_JOINT_LIMITS_RAD,
    DUTY_MAX_PERMILLE,
    MODES,
    SETPOINT_MODES,
    TICK_HZ,
    TICK_S,
    TRATE_MAX_HZ,
    Gain,
    GainKey,
    NakCode,
    sim_base_in_range,
)
from protocol.uart.messages import round_trate_hz

FIRMWARE_ID = "kardan-sim-1.0"
#: JVEL/RATE/DUTY setpoints expire this many ticks (0.5 s) after the last one.
EXPIRY_TICKS = 50
#: JVEL setpoints, RATE setpoints and RATE joint-rate references are clamped to this
#: (clarification 8): a bit above the fastest axis's no-load speed (pitch, 8.8 rad/s).
MAX_JOINT_RATE_RAD_S = 10.0
#: gain of the joint-limit barrier on the velocity reference: near a limit the joint may
#: approach it no faster than LIMIT_GAIN * (distance left), like a P loop on the limit.
LIMIT_GAIN_1_S = 40.0
CAL_TICKS = 100
#: weight of the new sample in the EMA of the gyro rates the ATT/RATE velocity loop uses
GYRO_EMA = 0.5
DEFAULT_TRATE_HZ = 50
U32 = 0xFFFFFFFF


def _reject(command: str, code: NakCode, detail: str = "") -> CommandRejected:
    return CommandRejected(command, code.value, detail)


class Firmware:
    """The 100 Hz controller.  Not thread-safe: the owner (``SimulatedGimbal``) serialises.

    Parameters
    ----------
    fixed_point
        Run the encoder filters and the PID cascade in IQ24 (seed 3.2.1).  The kinematics
        (IK, Jacobian) and the IMU filter stay in floating point; their results are
        quantised to IQ24 on the way into the controller.
    nv_store
        The non-volatile gain memory (a fresh empty one if None).
    sim
        The simulator back end for ``$SIM`` (``set_base_motion(axis, amp, hz)`` and
        ``base_moving() -> bool``), or None on "hardware" (``NAK,SIM,UNSUPPORTED``).
    gyro_lsb_rad_s, vbat_v, encoder_counts, encoder_offset_rad, ema_theta, ema_omega
        Sensor, filter and supply constants (see :meth:`from_params`).
    gyro_ema
        Weight of the new sample in the EMA of the gyro rates that the ATT and RATE
        velocity error uses (``GYRO_EMA`` = 0.5; 1.0 is the raw gyro of (3.4)).  The raw
        gyro closes the yaw velocity loop with no filter at all, and its gain at the
        Nyquist frequency (K Gp (1 + Ts/Ti) about 1.04) limit-cycles: duty sign flips on
        every sample in ATT hold.  The one-sample EMA, like (3.7), keeps it stable.
    tick0
        Initial value of the 32-bit tick counter (tests of the wrap).
    """

    def __init__(self, *, fixed_point: bool = False, nv_store: NvStore | None = None, sim: Any = None,
                 gyro_lsb_rad_s: float = math.radians(2000.0) / 32768, vbat_v: float = 17.0,
                 encoder_counts: int = 1024, encoder_offset_rad: float = math.pi,
                 ema_theta: float = 0.5, ema_omega: float = 0.25, gyro_ema: float = GYRO_EMA,
                 limits_rad: dict[str, tuple[float, float]] | None = None, tick0: int = 0,
                 firmware_id: str = FIRMWARE_ID) -> None:
        self.fixed_point = fixed_point
        #: EMA weight of the gyro rates in the ATT/RATE velocity error (1.0 = raw, as (3.4))
        self.gyro_ema = gyro_ema
        self.nv = nv_store if nv_store is not None else NvStore()
        self.sim = sim
        self.vbat_mv = int(round(vbat_v * 1000))
        self.firmware_id = firmware_id + ("-iq24" if fixed_point else "")
        limits = limits_rad or DEFAULT_JOINT_LIMITS_RAD
        self.limits_rad = [tuple(limits[a]) for a in AXES]
        self.tick_count = tick0 & U32
        self.enc = [EncoderChannel(encoder_counts, encoder_offset_rad, TICK_HZ, fixed_point, ema_theta, ema_omega)
                    for _ in AXES]
        self.imu = AttitudeEstimator(gyro_lsb_rad_s, TICK_S)
        self.mode = "IDLE"
        self.trate_hz = DEFAULT_TRATE_HZ
        self.rx_bad = 0
        self.tx_drop = 0
        self.motor_permille = [0, 0, 0]
        self.theta_ref_rad = [0.0, 0.0, 0.0]
        self.omega_ref_rad_s = [0.0, 0.0, 0.0]
        self._omega_sp = [0.0, 0.0, 0.0]       # JVEL rad/s, RATE Phi_d rad/s
        self._phi_f = [0.0, 0.0, 0.0]          # filtered gyro for the ATT/RATE velocity error
        self._alpha_d = [0.0, 0.0, 0.0]
        self._r_d = rot_zxy(0.0, 0.0, 0.0)       # gR3(alpha_d), cached per setpoint
        self._duty_sp = [0, 0, 0]
        self._rate_active = False              # JVEL/RATE: a live setpoint (else: hold)
        self._sp_tick = 0
        self._cal_callbacks: list[Callable[[], None]] = []
        self._pid_cls = PidIQ24 if fixed_point else Pid
        stored = self.nv.read()
        self._gains = stored if stored is not None else factory_gains()
        self._build_pids()
        self._limit_gain_iq = iq24.to_iq(LIMIT_GAIN_1_S)
        self._limits_iq = [(iq24.to_iq(lo), iq24.to_iq(hi)) for lo, hi in self.limits_rad]

    @classmethod
    def from_params(cls, params, **kw) -> Firmware:
        """A firmware for a ``plant.params.GimbalParams`` (gyro scale, supply, encoder); with
        ``params`` None, the keyword defaults."""
        if params is None:
            return cls(**kw)
        s = params.sensors
        kw.setdefault("gyro_lsb_rad_s", math.radians(s.gyro_full_scale_dps) / (1 << s.gyro_bits))
        kw.setdefault("vbat_v", params.V_batt)
        kw.setdefault("encoder_counts", 1 << s.encoder_bits)
        kw.setdefault("encoder_offset_rad", s.encoder_offset_rad)
        kw.setdefault("ema_theta", s.ema_theta)
        kw.setdefault("ema_omega", s.ema_omega)
        return cls(**kw)

    # ------------------------------------------------------------------ state getters
    @property
    def motors_on(self) -> bool:
        return self.mode != "IDLE"

    @property
    def calibrating(self) -> bool:
        return self.imu.calibrating

    @property
    def joint_angles_rad(self) -> tuple[float, float, float]:
        """Filtered encoder angles (unwrapped: continuous across +/-pi)."""
        return tuple(ch.theta_rad for ch in self.enc)

    @property
    def joint_rates_rad_s(self) -> tuple[float, float, float]:
        return tuple(ch.omega_rad_s for ch in self.enc)

    @property
    def attitude_rad(self) -> tuple[float, float, float]:
        return tuple(self.imu.alpha_rad)

    @property
    def gyro_rad_s(self) -> tuple[float, float, float]:
        return tuple(self.imu.rate_rad_s)

    @property
    def gyro_bias_rad_s(self) -> tuple[float, float, float]:
        return tuple(self.imu.bias_rad_s)

    @property
    def references(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return tuple(self.theta_ref_rad), tuple(self.omega_ref_rad_s)

    # ------------------------------------------------------------------ the 100 Hz tick
    def tick(self, reading) -> tuple[int, int, int]:
        """One control sample from a ``SensorReading``; returns the duty in permille."""
        self.tick_count = (self.tick_count + 1) & U32
        enc, gyro, acc = reading.encoder_counts, reading.gyro_lsb, reading.accel_m_s2
        if hasattr(enc, "tolist"):  # numpy scalars are slow in scalar arithmetic
            enc, gyro, acc = enc.tolist(), gyro.tolist(), acc.tolist()
        e0, e1, e2 = self.enc
        e0.update(enc[0])
        e1.update(enc[1])
        e2.update(enc[2])
        imu = self.imu
        if imu.update(gyro, acc, float(reading.mag_yaw_rad)):
            self.run_cal_callbacks()
        # the camera rate the velocity loop sees in ATT/RATE: (3.8)-style EMA of the gyro
        g, f, w = imu.rate_rad_s, self._phi_f, self.gyro_ema
        f0, f1, f2 = f
        f[0] = f0 + w * (g[0] - f0)
        f[1] = f1 + w * (g[1] - f1)
        f[2] = f2 + w * (g[2] - f2)
        mode = self.mode
        if mode == "IDLE":
            if self.fixed_point:
                self.theta_ref_rad = [e0.theta_rad, e1.theta_rad, e2.theta_rad]
            else:
                self.theta_ref_rad = [e0.theta, e1.theta, e2.theta]
            self.omega_ref_rad_s = [0.0, 0.0, 0.0]
            duty = (0, 0, 0)
        elif mode == "DUTY":
            if self.tick_age() >= EXPIRY_TICKS:
                self._duty_sp = [0, 0, 0]
            duty = tuple(self._duty_sp)
        else:
            duty = self._closed_loop(mode)
        self.motor_permille = list(duty)
        return duty

    def run_cal_callbacks(self) -> None:
        """Run (once) what waits for the calibration that finished on this sample."""
        callbacks, self._cal_callbacks = self._cal_callbacks, []
        for cb in callbacks:
            cb()

    def tick_age(self) -> int:
        """Ticks since the last setpoint (32-bit safe)."""
        return (self.tick_count - self._sp_tick) & U32

    def _closed_loop(self, mode: str) -> tuple[int, int, int]:
        e0, e1, e2 = self.enc
        if self.fixed_point:
            th = [e0.theta_rad, e1.theta_rad, e2.theta_rad]
            om = [e0.omega_rad_s, e1.omega_rad_s, e2.omega_rad_s]
        else:  # the float channels hold rad and rad/s: skip the property calls
            th = [e0.theta, e1.theta, e2.theta]
            om = [e0.omega, e1.omega, e2.omega]
        th_r = self.theta_ref_rad
        lim = self.limits_rad
        rated = mode == "JVEL" or mode == "RATE"
        if rated and self._rate_active and (self.tick_count - self._sp_tick) & U32 >= EXPIRY_TICKS:
            self._hold(th)  # clarification 9: zero rate, hold the present position
            th_r = self.theta_ref_rad
        if mode == "JPOS" or (rated and not self._rate_active):
            ff = (0.0, 0.0, 0.0)
            pos_on = True
        elif mode == "JVEL":
            ff = self._omega_sp
            pos_on = False
        elif mode == "RATE":
            p = self._phi_f
            sp = self._omega_sp
            w1, w2, w3 = jinv_apply(th[1], th[2], sp[0] - p[0], sp[1] - p[1], sp[2] - p[2])
            m = MAX_JOINT_RATE_RAD_S
            ff = [w1 + om[0], w2 + om[1], w3 + om[2]]
            for i in range(3):
                if ff[i] > m:
                    ff[i] = m
                elif ff[i] < -m:
                    ff[i] = -m
            pos_on = False
        else:  # ATT
            t0, t1, t2 = joint_target_from_attitude(th, self.imu.alpha_rad, self._alpha_d, self._r_d)
            # min(hi, max(lo, t)) as comparisons (what min/max return, NaN included)
            (lo0, hi0), (lo1, hi1), (lo2, hi2) = lim
            t0 = t0 if t0 > lo0 else lo0
            t1 = t1 if t1 > lo1 else lo1
            t2 = t2 if t2 > lo2 else lo2
            th_r = [t0 if t0 < hi0 else hi0, t1 if t1 < hi1 else hi1, t2 if t2 < hi2 else hi2]
            self.theta_ref_rad = th_r
            p = self._phi_f
            w1, w2, w3 = jinv_apply(th[1], th[2], p[0], p[1], p[2])
            ff = (om[0] - w1, om[1] - w2, om[2] - w3)
            pos_on = True
        if not pos_on:
            # $R shows theta_r = the integral of the rate reference, within the limits
            th_r = [min(lim[i][1], max(lim[i][0], th_r[i] + TICK_S * ff[i])) for i in range(3)]
            self.theta_ref_rad = th_r
        if self.fixed_point:
            return self._cascade_iq(th_r, ff, pos_on)
        return self._cascade(th_r, ff, pos_on, th, om)

    def _cascade(self, th_r, ff, pos_on, th, om) -> tuple[int, int, int]:
        duty = [0, 0, 0]
        w_ref = self.omega_ref_rad_s
        pos, vel, limits = self._pos, self._vel, self.limits_rad
        for i in (0, 1, 2):
            w_r = ff[i]
            th_i = th[i]
            if pos_on:
                e = th_r[i] - th_i
                w_r += pos[i].step(e, e >= 0.0)
            lo, hi = limits[i]
            top = LIMIT_GAIN_1_S * (hi - th_i)
            if w_r > top:
                w_r = top
            else:
                bottom = LIMIT_GAIN_1_S * (lo - th_i)
                if w_r < bottom:
                    w_r = bottom
            w_ref[i] = w_r
            duty[i] = round(vel[i].step(w_r - om[i], w_r >= 0.0) * 1000.0)
        return duty[0], duty[1], duty[2]

    def _cascade_iq(self, th_r, ff, pos_on) -> tuple[int, int, int]:
        to_iq, sat = iq24.to_iq, iq24.sat
        duty = [0, 0, 0]
        w_ref = self.omega_ref_rad_s
        for i in range(3):
            ch = self.enc[i]
            th, om = ch.theta, ch.omega
            w_r = to_iq(ff[i])
            if pos_on:
                e = sat(to_iq(th_r[i]) - th)
                w_r = sat(w_r + self._pos[i].step(e, e >= 0))
            lo, hi = self._limits_iq[i]
            top = sat((self._limit_gain_iq * sat(hi - th)) >> 24)
            bottom = sat((self._limit_gain_iq * sat(lo - th)) >> 24)
            if w_r > top:
                w_r = top
            elif w_r < bottom:
                w_r = bottom
            w_ref[i] = w_r * iq24.LSB
            u = self._vel[i].step(sat(w_r - om), w_r >= 0)
            duty[i] = (u * 1000 + (1 << 23)) >> 24  # rounded permille of the IQ24 output
        return duty[0], duty[1], duty[2]

    # ------------------------------------------------------------------ mode machinery
    def _build_pids(self) -> None:
        g = self._gains
        cls = self._pid_cls
        self._pos = [cls(TICK_S, False, g[GainKey("POS", a, "P")], g[GainKey("POS", a, "N")]) for a in AXES]
        self._vel = [cls(TICK_S, True, g[GainKey("VEL", a, "P")], g[GainKey("VEL", a, "N")]) for a in AXES]

    def _reset_pids(self) -> None:
        for pid in (*self._pos, *self._vel):
            pid.reset()

    def _hold(self, th) -> None:
        self._rate_active = False
        self._omega_sp = [0.0, 0.0, 0.0]
        self.theta_ref_rad = [min(hi, max(lo, v)) for v, (lo, hi) in zip(th, self.limits_rad, strict=True)]
        for pid in self._pos:
            pid.reset()

    def _enter(self, mode: str) -> None:
        """Switch to ``mode`` from the present state: no reference jump, no integrator carried."""
        self._reset_pids()
        th = list(self.joint_angles_rad)
        self.theta_ref_rad = [min(hi, max(lo, v)) for v, (lo, hi) in zip(th, self.limits_rad, strict=True)]
        self.omega_ref_rad_s = [0.0, 0.0, 0.0]
        self._omega_sp = [0.0, 0.0, 0.0]
        self._rate_active = False
        self._alpha_d = list(self.imu.alpha_rad)
        self._r_d = rot_zxy(*self._alpha_d)
        self._duty_sp = [0, 0, 0]
        self._sp_tick = self.tick_count
        self.mode = mode
        if mode == "IDLE":
            self.motor_permille = [0, 0, 0]

    def _check_busy(self, command: str) -> None:
        if self.imu.calibrating:
            raise _reject(command, NakCode.BUSY, "calibration running")

    # ------------------------------------------------------------------ Python API
    def set_mode(self, mode: str) -> None:
        """Switch mode (``$MODE``); the present mode again changes nothing."""
        self._check_busy("MODE")
        mode = str(mode).upper()
        if mode not in MODES:
            raise _reject("MODE", NakCode.FIELDS, f"unknown mode {mode}")
        if mode != self.mode:
            self._enter(mode)

    def set_setpoint(self, mode: str, values: Sequence[float]) -> None:
        """``$SP``: SI values (JPOS/ATT rad, JVEL/RATE rad/s, DUTY permille); switches mode."""
        self._check_busy("SP")
        mode = str(mode).upper()
        if mode not in SETPOINT_MODES:
            raise _reject("SP", NakCode.FIELDS, f"no setpoint for mode {mode}")
        try:
            v = [float(x) for x in values]
        except (TypeError, ValueError):
            raise _reject("SP", NakCode.FIELDS, "values must be numbers") from None
        if len(v) != 3 or not all(math.isfinite(x) for x in v):
            raise _reject("SP", NakCode.FIELDS, "three finite values needed")
        if mode == "DUTY" and any(abs(x) > DUTY_MAX_PERMILLE for x in v):
            raise _reject("SP", NakCode.RANGE, "duty outside -1000..1000 permille")
        if mode == "ATT":
            # clarification 16: check the joint solution against the base attitude now
            t = joint_target_from_attitude(self.joint_angles_rad, self.imu.alpha_rad, v)
            for axis, x, (lo, hi) in zip(AXES, t, self.limits_rad, strict=True):
                if not lo <= x <= hi:
                    raise _reject("SP", NakCode.RANGE, f"{axis} would need {x:.4f} rad, limits {lo}..{hi}")
        if mode != self.mode:
            self._enter(mode)
        self._sp_tick = self.tick_count
        m = MAX_JOINT_RATE_RAD_S
        if mode == "JPOS":
            self.theta_ref_rad = [min(hi, max(lo, x)) for x, (lo, hi) in zip(v, self.limits_rad, strict=True)]
        elif mode in ("JVEL", "RATE"):
            if not self._rate_active:
                for pid in self._pos:
                    pid.reset()
            self._omega_sp = [max(-m, min(m, x)) for x in v]
            self._rate_active = True
        elif mode == "ATT":
            self._alpha_d = v
            self._r_d = rot_zxy(*v)
        else:
            self._duty_sp = [round(x) for x in v]

    def stop(self) -> None:
        """Emergency stop: IDLE, motors off from this sample on (allowed during CAL)."""
        self._enter("IDLE")

    def get_gain(self, key: GainKey) -> Gain:
        self._check_busy("GAIN?")
        return self._gains[key]

    def set_gain(self, key: GainKey, gain: Gain) -> None:
        """Set one PID (live, in every mode); RANGE if a term is out of its range."""
        self._check_busy("GAIN")
        try:
            gain.check()
        except ValueError as exc:
            raise _reject("GAIN", NakCode.RANGE, str(exc)) from None
        self._gains[key] = gain
        pids = self._pos if key.loop == "POS" else self._vel
        pids[AXES.index(key.axis)].set_gain(key.direction == "P", gain)

    def all_gains(self) -> dict[GainKey, Gain]:
        return dict(self._gains)

    def _apply_gains(self, gains: dict[GainKey, Gain]) -> None:
        for key, gain in gains.items():
            self._gains[key] = gain
            pids = self._pos if key.loop == "POS" else self._vel
            pids[AXES.index(key.axis)].set_gain(key.direction == "P", gain)

    def save_gains(self) -> None:
        """Store the gains in the non-volatile memory; :class:`protocol.errors.StorageFailed`
        (a ``CommandRejected`` with code ``UNSUPPORTED``) when the memory cannot be written."""
        self._check_busy("SAVE")
        self.nv.write(self._gains)

    def load_gains(self) -> None:
        """Restore the stored set; with nothing stored, the factory set (clarification 12)."""
        self._check_busy("LOAD")
        stored = self.nv.read()
        self._apply_gains(stored if stored is not None else factory_gains())

    def default_gains(self) -> None:
        self._check_busy("DEFAULTS")
        self._apply_gains(factory_gains())

    def set_telemetry_rate(self, hz: int) -> int:
        """``$TRATE``; returns the rate used (nearest divisor of 100, ties to the lower)."""
        self._check_busy("TRATE")
        if isinstance(hz, bool) or not isinstance(hz, int):
            raise _reject("TRATE", NakCode.FIELDS, "integer Hz needed")
        if not 0 <= hz <= TRATE_MAX_HZ:
            raise _reject("TRATE", NakCode.RANGE, f"0..{TRATE_MAX_HZ} Hz")
        self.trate_hz = round_trate_hz(hz)
        return self.trate_hz

    def calibrate(self, on_done: Callable[[], None] | None = None) -> None:
        """Start the ~1 s gyro bias calibration (IDLE and no base motion, else MODE)."""
        self._check_busy("CAL")
        if self.mode != "IDLE" or (self.sim is not None and self.sim.base_moving()):
            raise _reject("CAL", NakCode.MODE, "needs IDLE and a still base")
        self.imu.start_calibration(CAL_TICKS)
        if on_done is not None:
            self._cal_callbacks.append(on_done)

    def get_limits(self, axis: str) -> tuple[float, float]:
        self._check_busy("LIM?")
        axis = str(axis).upper()
        if axis not in AXES:
            raise _reject("LIM?", NakCode.FIELDS, f"unknown axis {axis}")
        return self.limits_rad[AXES.index(axis)]

    def sim_base(self, axis: str, amplitude_rad: float, freq_hz: float) -> None:
        """``$SIM,BASE``: base sine about one axis (simulator only)."""
        if self.sim is None:
            raise _reject("SIM", NakCode.UNSUPPORTED, "not a simulator")
        self._check_busy("SIM")
        axis = str(axis).upper()
        if axis not in AXES:
            raise _reject("SIM", NakCode.FIELDS, f"unknown axis {axis}")
        if not sim_base_in_range(amplitude_rad, freq_hz):  # a stop (amp 0) needs a valid hz too
            raise _reject("SIM", NakCode.RANGE, "0 <= amp <= 1 rad, 0 < hz <= 10")
        self.sim.set_base_motion(axis, amplitude_rad, freq_hz if amplitude_rad > 0.0 else 0.0)

__all__ = [
    "CAL_TICKS", "EXPIRY_TICKS", "FIRMWARE_ID", "Firmware", "MAX_JOINT_RATE_RAD_S", "NvStore", "factory_gains",
    "seed_simulation_gains",
]
