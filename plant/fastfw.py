"""``FastFirmware``: the float firmware with its tick compiled (``plant.fastfw_kernel``), bit for bit.

The batch link (``app.core.links.direct.DirectGimbal``) runs this instead of the Python
tick of :class:`plant.firmware.Firmware`, which stays the readable reference and what the
UART device (``kardan sim``) runs.  The command API (``set_mode``, ``set_setpoint``,
``set_gain``, ``calibrate`` ...) is the reference's, inherited unchanged: it works on the
reference's objects (encoder channels, IMU filter, PIDs, references).  The tick works on two
arrays, ``F`` (floats) and ``I`` (integers), with the layout of ``plant.fastfw_kernel``:

* :meth:`push` copies the objects' state into the arrays, :meth:`pull` copies it back;
* :meth:`tick` (same signature as ``Firmware.tick``) pushes, runs one compiled tick and
  pulls, so the objects are current after every tick (tests, any caller);
* a batch loop pushes once, runs many ticks with :func:`sense_tick` (sensor read + firmware
  + duty write in one compiled call), and pulls before it answers a command, runs the
  ``$CAL`` callbacks or hands telemetry over, and when it returns.

IQ24 (``fixed_point``) has no compiled tick; :func:`make_firmware` gives the reference
firmware for it.  ``KARDAN_FASTFW=0`` in the environment makes :func:`make_firmware` give
the reference firmware for float too (old-against-new benchmarks).
"""

from __future__ import annotations

import os

import numpy as np
from numba import njit

from plant import fastfw_kernel as k
from plant.fastmodel import S_OMEGA, S_THETA
from plant.fastsense import sense
from plant.firmware import Firmware
from plant.simulator import _read
from protocol.types import MODES

_MODE_INDEX = {m: i for i, m in enumerate(MODES)}


@njit(cache=True)
def sense_tick(P, S, SP, dt, z, F, I, pwm_max, tlog, ti, rlog, ri):
    """One firmware sample on the simulator's state: ``Simulator.read_sensors`` (noise row
    ``z``), :func:`plant.fastfw_kernel.fw_core`, ``set_duty_permille``.  Returns 1 on the tick
    that finishes a ``$CAL``.

    With ``ti`` >= 0 the tick's telemetry row goes into ``tlog[ti]``: tick, the 18 floats of
    ``F[:F_ROW]`` (joint angles, attitude, angle references, joint rates, gyro, rate
    references), the three duties; with ``ri`` >= 0 its truth row into ``rlog[ri]``: tick,
    true joint angles, camera attitude, base attitude (``Simulator.true_attitudes_rad``), joint
    rates.
    """
    enc, gyro, acc, yaw = _read(P, S, SP, dt, z)
    done = k.fw_core(F, I, enc[0], enc[1], enc[2], gyro[0], gyro[1], gyro[2], acc[0], acc[1], acc[2], yaw)
    k.set_duty(S, I, pwm_max)
    if ti >= 0:
        tlog[ti, 0] = I[k.I_TICK]
        for j in range(k.F_ROW):
            tlog[ti, 1 + j] = F[j]
        for j in range(3):
            tlog[ti, 1 + k.F_ROW + j] = I[k.I_MOTOR + j]
    if ri >= 0:
        true = np.empty(12)
        sense(P, S, dt, z, true)
        rlog[ri, 0] = I[k.I_TICK]
        for j in range(3):
            rlog[ri, 1 + j] = S[S_THETA + j]
            rlog[ri, 10 + j] = S[S_OMEGA + j]
        for j in range(6):
            rlog[ri, 4 + j] = true[6 + j]
    return done


def kernels() -> tuple:
    """The compiled entry points (for ``plant.simulator.load_kernels``)."""
    return (k.fw_core, sense_tick)


def warm() -> None:
    """Run each entry kernel once (compiles or loads it with the types the firmware uses)."""
    from plant.simulator import Simulator

    sim = Simulator(seed=0)
    fw = FastFirmware()
    fw.set_setpoint("JPOS", (0.1, 0.0, 0.0))
    fw.tick(sim.read_sensors())
    fw.push()
    log = np.empty((1, 22))
    sense_tick(sim._P, sim._S, sim._SP, sim.dt_s, sim._z[0], fw.F, fw.I, sim._pwm_max, log, 0, log, 0)


def make_firmware(params=None, *, fixed_point: bool = False, **kw) -> Firmware:
    """A firmware for ``params`` (``Firmware.from_params``; keyword defaults if None): the
    compiled :class:`FastFirmware` in float, the reference in IQ24 or with ``KARDAN_FASTFW=0``."""
    cls = Firmware if fixed_point or os.environ.get("KARDAN_FASTFW", "1") == "0" else FastFirmware
    return cls.from_params(params, fixed_point=fixed_point, **kw)


class FastFirmware(Firmware):
    """The float :class:`~plant.firmware.Firmware` whose tick is compiled (module docstring).

    ``F`` and ``I`` are the kernel's state arrays; between :meth:`push` and :meth:`pull`
    they, not the objects, hold the state.
    """

    def __init__(self, **kw) -> None:
        if kw.get("fixed_point"):
            raise ValueError("FastFirmware is the float firmware; IQ24 runs plant.firmware.Firmware")
        super().__init__(**kw)
        self.F = np.zeros(k.N_F)
        self.I = np.zeros(k.N_I, dtype=np.int64)
        self.push()

    def tick(self, reading) -> tuple[int, int, int]:
        """``Firmware.tick``: one compiled sample, the objects updated from it."""
        self.push()
        (n0, n1, n2), (g0, g1, g2), (fx, fy, fz) = reading.encoder_counts, reading.gyro_lsb, reading.accel_m_s2
        done = k.fw_core(self.F, self.I, int(n0), int(n1), int(n2), int(g0), int(g1), int(g2), float(fx), float(fy),
                         float(fz), float(reading.mag_yaw_rad))
        self.pull()
        if done:
            self.run_cal_callbacks()
        return tuple(self.motor_permille)

    def push(self) -> None:
        """Objects -> arrays (one list per array, in the layout's order: cheaper than slices)."""
        e0, e1, e2 = self.enc
        imu = self.imu
        f = [e0.theta, e1.theta, e2.theta, *imu.alpha_rad, *self.theta_ref_rad,
             e0.omega, e1.omega, e2.omega, *imu.rate_rad_s, *self.omega_ref_rad_s,
             *self._phi_f, *self._omega_sp, *self._alpha_d, *self._r_d]
        for lo, hi in self.limits_rad:
            f += (lo, hi)
        f += imu.bias_rad_s
        f += imu._euler_rate
        f += (imu.lsb, imu.ts_s, imu.k_tilt, imu.k_yaw, imu.g, self.gyro_ema)
        for ch in self.enc:
            f += (ch.step_rad, ch.offset_rad, ch.fs_hz, ch.w_theta, ch.w_omega)
        for pid in (*self._pos, *self._vel):
            f += pid.coef_p
            f += pid.coef_n
            f += (pid.I, pid.a)
        self.F[:] = f
        started = [ch._n_prev is not None for ch in self.enc]
        self.I[:] = [self.tick_count, _MODE_INDEX[self.mode], *self._duty_sp, self._rate_active, self._sp_tick,
                     *self.motor_permille, *started, *[ch._n_prev or 0 for ch in self.enc],
                     e0._unw, e1._unw, e2._unw, e0.counts, e1.counts, e2.counts,
                     imu._started, imu._cal_left, imu._cal_n, *imu._cal_sum]

    def pull(self) -> None:
        """Arrays -> objects (what the kernel changes; the rest only commands change)."""
        f = self.F.tolist()
        i = self.I.tolist()
        imu = self.imu
        for c, ch in enumerate(self.enc):
            if i[k.I_ENC_ON + c]:
                ch._n_prev = i[k.I_NPREV + c]
                ch._unw = i[k.I_UNW + c]
                ch.theta = f[k.F_TH + c]
                ch.omega = f[k.F_OM + c]
        imu.alpha_rad[:] = f[k.F_ALPHA:k.F_ALPHA + 3]  # in place: callers hold these lists
        imu.rate_rad_s[:] = f[k.F_RATE:k.F_RATE + 3]
        imu._euler_rate[:] = f[k.F_EULER:k.F_EULER + 3]
        imu.bias_rad_s = f[k.F_BIAS:k.F_BIAS + 3]
        imu._started = bool(i[k.I_IMU_ON])
        imu._cal_left = i[k.I_CAL_LEFT]
        imu._cal_sum = i[k.I_CAL_SUM:k.I_CAL_SUM + 3]
        self.theta_ref_rad = f[k.F_THR:k.F_THR + 3]
        self.omega_ref_rad_s = f[k.F_OMR:k.F_OMR + 3]
        self._phi_f = f[k.F_PHI:k.F_PHI + 3]
        self._omega_sp = f[k.F_OSP:k.F_OSP + 3]
        self._duty_sp = i[k.I_DUTY_SP:k.I_DUTY_SP + 3]
        self._rate_active = bool(i[k.I_RATE_ACTIVE])
        self.motor_permille = i[k.I_MOTOR:k.I_MOTOR + 3]
        self.tick_count = i[k.I_TICK]
        for j, pid in enumerate((*self._pos, *self._vel)):
            c = k.F_PID + k.PID_N * j
            pid.I = f[c + 6]
            pid.a = f[c + 7]
