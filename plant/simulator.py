"""The simulated gimbal's physics: fixed-step plant + motors + friction + sensors.

Deterministic for a seed and free of wall-clock time: ``step(n)`` advances simulated time by
``n * dt_s`` and nothing else moves it.  Real-time pacing is a separate wrapper
(:mod:`plant.realtime`).  The hot loop runs in compiled kernels (:mod:`plant.fastmodel`);
the numpy reference model is :mod:`plant.dynamics`.

Base (body 0) motion is a prescribed attitude trajectory, one sine per base axis
(yaw about z0, roll about x0, pitch about y0).  It turns gravity in frame 0, adds the base
rates the gyros see, and, with ``base_coupling="inertial"`` (default), drives the bodies
through the joints' friction and the inertial (Coriolis, centrifugal, Euler) terms of a
rotating base.  ``base_coupling="kinematic"`` reproduces the seed's imusim set-up, where the
base motion only reaches the sensors and gravity.

Sensor model (ERRATA "numeric facts", Table 2.2; proposals where the seed is silent):

* encoders: ``encoder_bits`` (10) per turn, theta = 2 pi n / 2^bits - pi (the 180 deg offset),
  Table 2.2 angle bias and variance added before rounding to the nearest count;
* gyros: camera-frame rates, sign + 15 bit over +/-2000 deg/s (1.07e-3 rad/s per LSB),
  Table 2.2 roll/pitch bias and variance; yaw (not in the seed) 1.0e-3 rad/s, 5.0e-6 (rad/s)^2;
* accelerometers: specific force at the IMU in frame 3 (gravity included, z down, so a level
  camera at rest reads (0, 0, -9.81)), std 0.02 m/s^2 (proposed);
* magnetometer: camera yaw with Table 2.2 bias and variance.

``noise_scale`` multiplies every noise standard deviation (biases stay); 0 gives clean,
still-quantised sensors.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

from plant import fastmodel as fm
from plant import fastsense as fs
from plant.kinematics import GRAVITY_M_S2
from plant.params import GimbalParams, load_params

AXIS_INDEX = {"YAW": 0, "ROLL": 1, "PITCH": 2}

# Proposed values for what Table 2.2 does not give.
GYRO_YAW_BIAS_RAD_S = 1.0e-3
GYRO_YAW_VAR = 5.0e-6
ACCEL_STD_M_S2 = 0.02

# sensor parameter vector layout (see _pack_sensors)
_SP_N = 18
_S_T = fm.S_T
_S_DUTY = fm.S_DUTY
_DUTY_INDEX = (fm.S_DUTY, fm.S_DUTY + 1, fm.S_DUTY + 2)


class SensorReading(NamedTuple):
    """What the firmware's ADC/SPI drivers get at one sample."""

    t_s: float
    encoder_counts: tuple[int, int, int]     # 0 .. 2^bits - 1 per joint (yaw, roll, pitch)
    gyro_lsb: tuple[int, int, int]           # camera yaw (z3), roll (x3), pitch (y3), signed 16 bit
    accel_m_s2: tuple[float, float, float]   # specific force, frame 3 (x3, y3, z3)
    mag_yaw_rad: float                       # camera yaw


def gyro_lsb_rad_s(params: GimbalParams) -> float:
    """Gyro resolution: full scale over 2^bits (sign + bits)."""
    s = params.sensors
    return math.radians(s.gyro_full_scale_dps) / (2 ** s.gyro_bits)


def _pack_sensors(params: GimbalParams, noise_scale: float) -> np.ndarray:
    s = params.sensors
    sp = np.zeros(_SP_N)
    sp[0] = 2 ** s.encoder_bits
    sp[1] = s.encoder_offset_rad
    sp[2] = s.encoder_pos_bias
    sp[3] = math.sqrt(s.encoder_pos_var)
    sp[4] = gyro_lsb_rad_s(params)
    sp[5] = 2 ** s.gyro_bits - 1
    sp[6:9] = [GYRO_YAW_BIAS_RAD_S, s.gyro_roll_bias, s.gyro_pitch_bias]
    sp[9:12] = [math.sqrt(GYRO_YAW_VAR), math.sqrt(s.gyro_roll_var), math.sqrt(s.gyro_pitch_var)]
    sp[12] = 0.0
    sp[13] = ACCEL_STD_M_S2
    sp[14] = s.mag_yaw_bias
    sp[15] = math.sqrt(s.mag_yaw_var)
    sp[16] = noise_scale
    return sp


@njit(cache=True, fastmath=True)
def _read(P, S, SP, dt, z):
    """Sample the sensors (z: 10 standard normals) -> (3 encoder counts, 3 gyro LSB, 3 accel, mag yaw)."""
    true = np.empty(12)
    fs.sense(P, S, dt, z, true)
    ns = SP[16]
    n_counts = SP[0]
    two_pi = 2.0 * math.pi
    enc = np.empty(3, dtype=np.int64)
    for k in range(3):
        th = S[fm.S_THETA + k] + SP[2] + ns * SP[3] * z[k]
        n = math.floor((th + SP[1]) * n_counts / two_pi + 0.5)
        enc[k] = int(n - math.floor(n / n_counts) * n_counts)
    # gyro channels yaw = z3, roll = x3, pitch = y3
    gyro = np.empty(3, dtype=np.int64)
    for k in range(3):
        w = true[(2, 0, 1)[k]] + SP[6 + k] + ns * SP[9 + k] * z[3 + k]
        lsb = math.floor(w / SP[4] + 0.5)
        if lsb > SP[5]:
            lsb = SP[5]
        elif lsb < -SP[5] - 1.0:
            lsb = -SP[5] - 1.0
        gyro[k] = int(lsb)
    a0 = true[3] + SP[12] + ns * SP[13] * z[6]
    a1 = true[4] + SP[12] + ns * SP[13] * z[7]
    a2 = true[5] + SP[12] + ns * SP[13] * z[8]
    yaw = true[6] + SP[14] + ns * SP[15] * z[9]
    yaw = (yaw + math.pi) % two_pi - math.pi
    return ((enc[0], enc[1], enc[2]), (gyro[0], gyro[1], gyro[2]), (a0, a1, a2), yaw)


_kernels_loaded = False


def _entry_kernels() -> tuple:
    """The compiled kernels Python calls (each has its own cache index), the firmware's too."""
    from plant import fastfw

    return (fm.simulate, fm.imu_position_ground, fm.base_motion, fs.sense, _read, *fastfw.kernels())


def _kernels_cached() -> bool:
    try:
        return all(k._cache._cache_file._load_index() for k in _entry_kernels())
    except Exception:  # numba internals moved: fall back to compiling here
        return False


def _warm() -> None:
    """Run every entry kernel once (compiles or loads each, with the types the simulator uses)."""
    global _kernels_loaded
    _kernels_loaded = True
    sim = Simulator(seed=0)
    sim.set_duty_permille((100, -100, 100))
    sim.step(2)
    sim.step_and_read(10)
    sim.true_attitudes_rad()
    sim.gravity_base()
    from plant import fastfw

    fastfw.warm()


def load_kernels() -> None:
    """Make this process run the kernels as numba's on-disk cache holds them, not freshly compiled.

    With ``fastmath`` the machine code of a fresh compile and the code loaded back from the
    cache give results that differ in the last bits (numba optimises the two differently),
    so the first process after a checkout would not repeat the numbers of every later one.
    A cold cache is therefore filled by a child process, and every process, the first one
    included, runs the same cached code: one seed, the same numbers in every process.
    Called by ``Simulator()``, once per process, so a device has its kernels before any
    wall-clock pacing starts (a cold compile in a first tick would hold the device lock).
    """
    if _kernels_loaded:
        return
    if not _kernels_cached():
        root = Path(__file__).resolve().parents[1]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), env.get("PYTHONPATH", "")) if p)
        subprocess.run([sys.executable, "-c", "from plant.simulator import _warm; _warm()"], cwd=root, env=env,
                       stdin=subprocess.DEVNULL, capture_output=True, timeout=1800, check=False)
    _warm()  # loads from the cache the child filled (or, if it could not, compiles here)


class Simulator:
    """Fixed-step simulation of the gimbal plant and its sensors.

    Parameters
    ----------
    params : GimbalParams, optional
        Default: ``assets/gimbal.toml``.
    dt_s : float
        Integration step (default 1 ms = 1 kHz).
    seed : int
        Seed of the sensor noise; the same seed and inputs give the same run, bit for bit.
    noise_scale : float
        Multiplies every noise standard deviation.
    friction : bool
        Table 2.1 friction on (default) or off (energy checks).
    base_coupling : ``"inertial"`` or ``"kinematic"``
        Whether base motion drives the bodies (default) or only the sensors and gravity.
    motors : bool
        False leaves the motor terminals open: no torque and no back-EMF braking (energy checks).
    end_stops : bool
        The mechanical end stops of ``params.end_stops`` (default) or free joints (energy checks).
    """

    def __init__(
        self,
        params: GimbalParams | None = None,
        *,
        dt_s: float = 1e-3,
        seed: int = 0,
        noise_scale: float = 1.0,
        friction: bool = True,
        base_coupling: str = "inertial",
        gravity_m_s2: float = GRAVITY_M_S2,
        motors: bool = True,
        end_stops: bool = True,
    ) -> None:
        load_kernels()
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if base_coupling not in ("inertial", "kinematic"):
            raise ValueError("base_coupling must be 'inertial' or 'kinematic'")
        self.params = params if params is not None else load_params()
        self.dt_s = float(dt_s)
        self.friction = bool(friction)
        self.motors = bool(motors)
        self.end_stops = bool(end_stops)
        self._P = self._pack(self.params)
        self._S = np.zeros(fm.N_STATE)
        self._S[fm.S_KINEMATIC] = 1.0 if base_coupling == "kinematic" else 0.0
        self._S[fm.S_GRAVITY] = gravity_m_s2
        self._noise_scale = float(noise_scale)
        self._SP = _pack_sensors(self.params, self._noise_scale)
        self._rng = np.random.default_rng(seed)
        self._z = self._rng.standard_normal((1024, 10))
        self._zi = 0
        self._true_out = np.empty(12)
        self._pwm_max = float(self.params.control.pwm_permille_max)
        self._init_history()

    def _pack(self, params: GimbalParams) -> np.ndarray:
        p = fm.pack_params(params)
        if not self.motors:
            p[59] = 0.0  # Kt = 0: an open circuit carries no current
        if not self.end_stops:
            p[70:80:4] = 0.0  # zero contact stiffness and damping: free joints
            p[71:80:4] = 0.0
        return p

    # -- state ------------------------------------------------------------------------
    def _init_history(self) -> None:
        pos = np.empty(3)
        fm.imu_position_ground(self._P, self._S, self._S[0:3].copy(), self._S[fm.S_T], pos,
                               np.empty((3, 3, 3)), np.empty((3, 3)))
        for k in range(3):
            self._S[fm.S_POS_HIST + 3 * k:fm.S_POS_HIST + 3 * k + 3] = pos
        self._S[fm.S_HIST_N] = 3.0  # at rest: the history is the present position

    @property
    def t_s(self) -> float:
        return float(self._S[fm.S_T])

    @property
    def theta_rad(self) -> np.ndarray:
        return self._S[fm.S_THETA:fm.S_THETA + 3].copy()

    @property
    def omega_rad_s(self) -> np.ndarray:
        return self._S[fm.S_OMEGA:fm.S_OMEGA + 3].copy()

    @property
    def duty_permille(self) -> np.ndarray:
        return self._S[fm.S_DUTY:fm.S_DUTY + 3].copy()

    @property
    def stuck(self) -> np.ndarray:
        """True where a joint was held by stiction in the last step."""
        return self._S[fm.S_STUCK:fm.S_STUCK + 3] != 0.0

    def set_state(self, theta_rad, omega_rad_s=(0.0, 0.0, 0.0)) -> None:
        """Place the joints (rad) and set their rates (rad/s)."""
        self._S[fm.S_THETA:fm.S_THETA + 3] = np.asarray(theta_rad, dtype=float)
        self._S[fm.S_OMEGA:fm.S_OMEGA + 3] = np.asarray(omega_rad_s, dtype=float)
        self._init_history()

    @property
    def noise_scale(self) -> float:
        return self._noise_scale

    @noise_scale.setter
    def noise_scale(self, value: float) -> None:
        if not (value >= 0 and math.isfinite(value)):
            raise ValueError(f"noise_scale must be >= 0, got {value}")
        self._noise_scale = float(value)
        self._SP[16] = self._noise_scale

    def set_params(self, params: GimbalParams) -> None:
        """Swap the physical parameters (e.g. a payload added) keeping the present state."""
        self.params = params
        self._P = self._pack(params)
        self._SP = _pack_sensors(params, self._noise_scale)
        self._pwm_max = float(params.control.pwm_permille_max)

    # -- inputs -------------------------------------------------------------------------
    def set_duty_permille(self, duty) -> None:
        """PWM command per motor in permille of V_batt, held until changed (clamped to +/-max)."""
        m = self._pwm_max
        S = self._S
        for k in _DUTY_INDEX:
            v = float(duty[k - _S_DUTY])
            S[k] = m if v > m else (-m if v < -m else v)

    def set_base_motion(self, axis, amplitude_rad: float, freq_hz: float = 0.0) -> None:
        """Sinusoidal attitude of body 0 about one base axis, starting now at phase 0.

        The amplitude ramps in over the first period (raised cosine), and amplitude 0 ramps
        the axis out over one period back to level: a real platform cannot jump in rate.
        A new command on a moving axis starts that axis afresh.
        """
        k = AXIS_INDEX[axis.upper()] if isinstance(axis, str) else int(axis)
        if not (0 <= k <= 2):
            raise ValueError(f"bad axis {axis!r}")
        S = self._S
        t = S[fm.S_T]
        if amplitude_rad == 0.0:
            if S[fm.S_BASE_AMP + k] != 0.0 and S[fm.S_BASE_STOP + k] == 0.0:
                S[fm.S_BASE_STOP + k] = max(t, 1e-12)
            return
        if not (freq_hz > 0 and math.isfinite(freq_hz) and math.isfinite(amplitude_rad)):
            raise ValueError("base motion needs a finite amplitude and a frequency > 0")
        S[fm.S_BASE_AMP + k] = float(amplitude_rad)
        S[fm.S_BASE_FREQ + k] = float(freq_hz)
        S[fm.S_BASE_T0 + k] = t
        S[fm.S_BASE_STOP + k] = 0.0

    def base_motion_active(self) -> bool:
        return bool(np.any(self._S[fm.S_BASE_AMP:fm.S_BASE_AMP + 3] != 0.0))

    # -- time -------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance n integration steps."""
        fm.simulate(self._P, self._S, int(n), self.dt_s, self.friction)

    # -- outputs ----------------------------------------------------------------------
    def _true(self, out: np.ndarray | None = None) -> np.ndarray:
        """The true camera rate, ..., camera and base attitude (``fastsense.sense``'s 12), in ``out``."""
        out = np.empty(12) if out is None else out
        fs.sense(self._P, self._S, self.dt_s, self._z[0], out)
        return out

    def camera_rate_rad_s(self) -> np.ndarray:
        """True camera angular velocity in frame 3, ordered (yaw z3, roll x3, pitch y3)."""
        t = self._true()
        return np.array([t[2], t[0], t[1]])

    def camera_attitude_rad(self) -> np.ndarray:
        """True camera attitude alpha (yaw, roll, pitch) w.r.t. ground."""
        return self._true()[6:9].copy()

    def base_attitude_rad(self) -> np.ndarray:
        """Platform attitude (yaw, roll, pitch) w.r.t. ground."""
        return self._true()[9:12].copy()

    def true_attitudes_rad(self) -> tuple[list[float], list[float]]:
        """(camera attitude, base attitude), each (yaw, roll, pitch) w.r.t. ground, from one evaluation."""
        t = self._true(self._true_out).tolist()  # reused: this runs with every sample that carries truth
        return t[6:9], t[9:12]

    def joint_state_lists(self) -> tuple[list[float], list[float]]:
        """(theta, omega) of the joints as lists of floats (``theta_rad``/``omega_rad_s`` without the arrays)."""
        S = self._S
        return S[fm.S_THETA:fm.S_THETA + 3].tolist(), S[fm.S_OMEGA:fm.S_OMEGA + 3].tolist()

    def gravity_base(self) -> np.ndarray:
        """Gravity acceleration in frame 0 now."""
        return np.array(fm.base_motion(self._S, self._S[fm.S_T])[9:12])

    def read_sensors(self) -> SensorReading:
        """Sample every sensor now, with noise (seeded) and quantisation."""
        S = self._S
        enc, gyro, acc, yaw = _read(self._P, S, self._SP, self.dt_s, self.noise_row())
        return SensorReading(S.item(_S_T), enc, gyro, acc, yaw)

    def noise_row(self) -> np.ndarray:
        """The standard normals of the next sensor sample (what ``read_sensors`` takes), consumed."""
        i = self._zi
        if i >= len(self._z):
            self._z = self._rng.standard_normal((1024, 10))
            i = 0
        self._zi = i + 1
        return self._z[i]

    def step_and_read(self, n: int) -> SensorReading:
        """``step(n)`` then ``read_sensors()``: one sample period of the firmware in one call."""
        fm.simulate(self._P, self._S, int(n), self.dt_s, self.friction)
        return self.read_sensors()

    def energy(self) -> tuple[float, float]:
        """(kinetic, potential) J of the present state with the present gravity (reference model)."""
        from plant.dynamics import energy

        return energy(self.params, self.theta_rad, self.omega_rad_s, self.gravity_base())
