"""Domain vocabulary shared by the UART and MAVLink protocols, the plant and the app.

Units are in the names (``_rad``, ``_rad_s``, ``_permille``).  Vectors are always ordered
(yaw, roll, pitch) = (joint 1, joint 2, joint 3), as in uart-v1.md and the seed thesis.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

AXES: tuple[str, ...] = ("YAW", "ROLL", "PITCH")
LOOPS: tuple[str, ...] = ("POS", "VEL")
DIRECTIONS: tuple[str, ...] = ("P", "N")
TERMS: tuple[str, ...] = ("K", "Ti", "Td")
MODES: tuple[str, ...] = ("IDLE", "JPOS", "JVEL", "ATT", "RATE", "DUTY")
SETPOINT_MODES: tuple[str, ...] = ("JPOS", "JVEL", "ATT", "RATE", "DUTY")

#: the control loop: one tick (sample) every TICK_S; ``$T``/``$R``/``$S`` carry the tick counter
TICK_HZ = 100
TICK_S = 1.0 / TICK_HZ

# Range checks of uart-v1.md "Rules"; the single source for firmware, clients and GUI.
GAIN_RANGES: dict[str, tuple[float, float]] = {"K": (0.0, 1000.0), "Ti": (0.0, 100.0), "Td": (0.0, 10.0)}
#: smallest non-zero K, Ti or Td (docs/protocol-uart.md): the smallest value with 6 decimals,
#: so that every accepted value reads back with 6 significant digits in a 24-character field
GAIN_MIN_NONZERO = 1e-6
#: ``$SP,DUTY`` values, permille of full voltage
DUTY_MAX_PERMILLE = 1000
#: ``$TRATE``: 0 (off) or 1..TRATE_MAX_HZ; rates that divide the 100 Hz loop, others round to these
TRATE_MAX_HZ = 100
TRATE_DIVISORS_HZ: tuple[int, ...] = (1, 2, 4, 5, 10, 20, 25, 50, 100)
#: ``$SIM,BASE``: 0 <= amp <= SIM_BASE_MAX_AMP_RAD, 0 < hz <= SIM_BASE_MAX_FREQ_HZ (clarification 8)
SIM_BASE_MAX_AMP_RAD = 1.0
SIM_BASE_MAX_FREQ_HZ = 10.0


def sim_base_in_range(amplitude_rad: float, freq_hz: float) -> bool:
    """``$SIM,BASE`` ranges: 0 <= amp <= 1 rad and 0 < hz <= 10, also when amp is 0 (a stop)."""
    return 0.0 <= amplitude_rad <= SIM_BASE_MAX_AMP_RAD and 0.0 < freq_hz <= SIM_BASE_MAX_FREQ_HZ

# Power-up joint limits of uart-v1.md (rad), per axis.
DEFAULT_JOINT_LIMITS_RAD: dict[str, tuple[float, float]] = {
    "YAW": (-3.1, 3.1),
    "ROLL": (-0.9, 0.9),
    "PITCH": (-1.6, 1.0),
}


class NakCode(StrEnum):
    """Reasons a device rejects a command (uart-v1.md NAK codes)."""

    UNKNOWN = "UNKNOWN"
    FIELDS = "FIELDS"
    RANGE = "RANGE"
    MODE = "MODE"
    BUSY = "BUSY"
    UNSUPPORTED = "UNSUPPORTED"


@dataclass(frozen=True, order=True)
class GainKey:
    """One PID gain set: loop ``POS``/``VEL``, axis ``YAW``/``ROLL``/``PITCH``, direction ``P``/``N``."""

    loop: str
    axis: str
    direction: str

    def __post_init__(self) -> None:
        if self.loop not in LOOPS or self.axis not in AXES or self.direction not in DIRECTIONS:
            raise ValueError(f"bad gain key {self.loop}/{self.axis}/{self.direction}")

    def __str__(self) -> str:
        return f"{self.loop}.{self.axis}.{self.direction}"

    @classmethod
    def parse(cls, text: str) -> GainKey:
        """Parse ``POS.PITCH.P`` (case-insensitive; ``+``/``-`` accepted for P/N)."""
        parts = text.replace("/", ".").split(".")
        if len(parts) != 3:
            raise ValueError(f"bad gain key {text!r}: expected LOOP.AXIS.DIR")
        loop, axis, direction = (p.strip().upper() for p in parts)
        direction = {"+": "P", "-": "N", "POS": "P", "NEG": "N"}.get(direction, direction)
        return cls(loop, axis, direction)


def all_gain_keys() -> list[GainKey]:
    """The 12 gain sets in a stable order: loop, axis, direction."""
    return [GainKey(lp, ax, d) for lp in LOOPS for ax in AXES for d in DIRECTIONS]


@dataclass(frozen=True)
class Gain:
    """Ideal (ISA) PID terms u = K [e + (1/Ti) int e + Td de/dt]; Ti = 0 means no integral."""

    K: float
    Ti_s: float
    Td_s: float = 0.0

    def check(self) -> None:
        """Raise ValueError naming the term that is out of range (``GAIN_RANGES``, ``GAIN_MIN_NONZERO``)."""
        for term, value in (("K", self.K), ("Ti", self.Ti_s), ("Td", self.Td_s)):
            lo, hi = GAIN_RANGES[term]
            if not (lo <= value <= hi):
                raise ValueError(f"{term}={value} outside {lo}..{hi}")
            if 0.0 < value < GAIN_MIN_NONZERO:
                raise ValueError(f"{term}={value} below the smallest non-zero value {GAIN_MIN_NONZERO:.6f}")


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class TelemetrySample:
    """One ``$T`` sentence (or its MAVLink equivalent), decoded to SI."""

    tick: int
    theta_rad: Vec3            # joint angles from the encoders
    omega_rad_s: Vec3          # joint rates from the encoders
    gyro_rad_s: Vec3           # camera-frame rates yaw (z3), roll (x3), pitch (y3)
    attitude_rad: Vec3         # camera attitude estimate alpha yaw, roll, pitch
    motor_permille: Vec3       # motor commands -1000..1000


@dataclass(frozen=True)
class ReferenceSample:
    """One ``$R`` sentence: the joint references the cascade is tracking."""

    tick: int
    theta_ref_rad: Vec3
    omega_ref_rad_s: Vec3


@dataclass(frozen=True)
class StatusSample:
    """One ``$S`` sentence (once a second)."""

    tick: int
    mode: str
    motors_on: bool
    vbat_v: float
    rx_bad: int
    tx_drop: int


@dataclass(frozen=True)
class TruthSample:
    """Simulator only: the true state behind one telemetry sample (UART ``$TRUTH``, same tick).

    What the sensors and the estimator try to measure, straight from the simulated plant; a
    real device never sends it.  Attitudes are (yaw, roll, pitch) of the Z-X-Y convention.
    """

    tick: int
    theta_rad: Vec3              # true joint angles (no encoder quantisation or filter)
    omega_rad_s: Vec3            # true joint rates
    camera_attitude_rad: Vec3    # true camera (body 3) attitude w.r.t. ground
    base_attitude_rad: Vec3      # true base (body 0) attitude w.r.t. ground


@dataclass(frozen=True)
class DeviceInfo:
    """What ``$PING`` (or MAVLink discovery) tells about the device."""

    protocol_version: int
    firmware_id: str
    system_id: int | None = None       # MAVLink only
    component_id: int | None = None    # MAVLink only
