"""Physical and firmware parameters of the simulated gimbal, loaded from TOML.

The schema is that of ``shared/seed/proposed-params.toml`` (same tables and keys) plus one
optional Kardan table, ``[end_stops.<axis>]``, so a tool that reads the shared file reads
ours.  Every other key is required and checked; a bad file raises :class:`ParamsError` naming
the file, the key and the reason.  SI units throughout; frames as seed (2.14)/(2.17)/(2.20)
with z pointing down (ERRATA section 1).

Mechanical end stops (``[end_stops.yaw]``, ``.roll``, ``.pitch``; the seed has none): a stiff,
damped, one-sided contact at ``min_rad`` / ``max_rad``, a little beyond the power-up software
limits of uart-v1.md, so open-loop (DUTY) drive stops against metal as on hardware.  Keys:
``min_rad``, ``max_rad`` (min < 0 < max), ``stiffness_nm_rad`` (>= 0; 0 = no stop on that
axis) and ``damping_nm_s_rad`` (>= 0).  An axis table left out takes :data:`DEFAULT_END_STOPS`:
the software limit widened by :data:`END_STOP_MARGIN_RAD` (0.03 rad, 1.7 deg), 500 N m/rad and
1.0 N m s/rad (a full-duty pitch drive, 0.85 N m at stall, hits it at ~8 rad/s, goes 0.3 deg in
and rests pressed 0.1 deg in).  The contact only pushes:
``tau = -min(0, k (theta - max) + c omega)`` beyond ``max_rad`` and the mirror below ``min_rad``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from assets import asset_path
from protocol.types import DEFAULT_JOINT_LIMITS_RAD

ASSETS_DIR = asset_path()
DEFAULT_PARAMS_PATH = ASSETS_DIR / "gimbal.toml"
SEED_FAITHFUL_PARAMS_PATH = ASSETS_DIR / "gimbal-seed-faithful.toml"
PRESETS: dict[str, Path] = {"physical": DEFAULT_PARAMS_PATH, "seed-faithful": SEED_FAITHFUL_PARAMS_PATH}

AXIS_NAMES = ("yaw", "roll", "pitch")


@dataclass(frozen=True)
class EndStop:
    """A joint's mechanical end stops: contact at min_rad / max_rad, stiffness and damping of the contact."""

    min_rad: float
    max_rad: float
    stiffness_nm_rad: float
    damping_nm_s_rad: float


#: How far beyond the software joint limits the mechanical stops sit by default.
END_STOP_MARGIN_RAD = 0.03
END_STOP_STIFFNESS_NM_RAD = 500.0
END_STOP_DAMPING_NM_S_RAD = 1.0
DEFAULT_END_STOPS: tuple[EndStop, EndStop, EndStop] = tuple(  # type: ignore[assignment]
    EndStop(round(lo - END_STOP_MARGIN_RAD, 9), round(hi + END_STOP_MARGIN_RAD, 9),
            END_STOP_STIFFNESS_NM_RAD, END_STOP_DAMPING_NM_S_RAD)
    for lo, hi in (DEFAULT_JOINT_LIMITS_RAD[a.upper()] for a in AXIS_NAMES)
)


class ParamsError(ValueError):
    """A parameter file that cannot be used.  ``str()`` is one line: file, key, reason."""

    def __init__(self, path: str | Path | None, key: str, reason: str) -> None:
        self.path = str(path) if path is not None else "<params>"
        self.key = key
        self.reason = reason
        # a whole-file problem (missing, unreadable, not TOML) has no key to name
        super().__init__(f"{self.path}: {reason}" if key == "-" else f"{self.path}: {key}: {reason}")


@dataclass(frozen=True)
class Body:
    """A rigid body: mass (kg), centre of mass in its own frame (m), inertia about the CoM (kg m^2)."""

    mass_kg: float
    com_m: tuple[float, float, float]
    inertia_kg_m2: tuple[tuple[float, float, float], ...]

    @property
    def inertia(self) -> np.ndarray:
        return np.array(self.inertia_kg_m2, dtype=float)

    @property
    def com(self) -> np.ndarray:
        return np.array(self.com_m, dtype=float)


@dataclass(frozen=True)
class Friction:
    """Seed Table 2.1: Coulomb level tau_f (N m) and viscous mu (N m s/rad) per direction."""

    tau_f_pos: float
    tau_f_neg: float
    mu_pos: float
    mu_neg: float


@dataclass(frozen=True)
class Motor:
    """Brushed DC motor (2.66)-(2.70) shared by all axes, plus each axis' gear ratio."""

    Kt: float
    Ke: float
    R: float
    L: float
    J_rotor: float
    gear_efficiency: float
    gear_ratio: tuple[float, float, float]  # yaw, roll, pitch


@dataclass(frozen=True)
class Sensors:
    """Sensor resolution and Table 2.2 noise (bias; variance), plus firmware filter weights."""

    encoder_bits: int
    encoder_offset_rad: float
    ema_theta: float
    ema_omega: float
    gyro_full_scale_dps: float
    gyro_bits: int
    encoder_pos_bias: float
    encoder_pos_var: float
    encoder_vel_bias: float
    encoder_vel_var: float
    mag_yaw_bias: float
    mag_yaw_var: float
    gyro_roll_bias: float
    gyro_roll_var: float
    gyro_pitch_bias: float
    gyro_pitch_var: float


@dataclass(frozen=True)
class Control:
    """Seed chapter 3 controller numbers."""

    Fs: float
    pos_gain: float
    pos_gain_initial: float
    pwm_permille_max: int
    vel_pi_real: dict[str, tuple[float, float]]
    vel_pi_sim: dict[str, tuple[float, float]]


@dataclass(frozen=True)
class GimbalParams:
    """Everything the simulated gimbal needs.  Build with :func:`load_params`."""

    name: str
    gravity_default_base: tuple[float, float, float]
    l1: float
    l2: float
    h1: float
    h3: float
    b2: float
    bodies: tuple[Body, Body, Body]
    friction: tuple[Friction, Friction, Friction]  # yaw, roll, pitch
    armature_kg_m2: tuple[float, float, float]
    motor: Motor
    V_batt: float
    control: Control
    sensors: Sensors
    tests: dict[str, Any] = field(default_factory=dict)
    source: str = "<built-in>"
    payload: dict[str, Any] | None = None
    end_stops: tuple[EndStop, EndStop, EndStop] = DEFAULT_END_STOPS  # yaw, roll, pitch

    def with_payload(
        self,
        mass_kg: float,
        com_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        box_m: tuple[float, float, float] | None = None,
        inertia_kg_m2: Any = None,
    ) -> GimbalParams:
        """Return a copy with a camera payload rigidly added to body 3 (the cradle).

        The payload is a point mass, a uniform box (``box_m`` = edge lengths along x3, y3, z3)
        or a body with a given inertia about its own CoM; ``com_m`` is its CoM in frame 3.
        The combination follows seed (2.59)-(2.63): masses add, the CoM is the mass-weighted
        mean, and each inertia moves to the new CoM by the parallel-axis rule
        I + m (|d|^2 1 - d d^T).  Payload on an already loaded body replaces the old payload.
        """
        if not (math.isfinite(mass_kg) and mass_kg >= 0.0):
            raise ParamsError(self.source, "payload.mass", f"must be >= 0 kg, got {mass_kg}")
        base = self.without_payload()
        if mass_kg == 0.0:
            return base
        cp = np.asarray(com_m, dtype=float).reshape(3)
        if inertia_kg_m2 is not None:
            ip = np.asarray(inertia_kg_m2, dtype=float).reshape(3, 3)
        elif box_m is not None:
            x, y, z = (float(v) for v in box_m)
            if min(x, y, z) < 0:
                raise ParamsError(self.source, "payload.box", "edge lengths must be >= 0")
            ip = mass_kg / 12.0 * np.diag([y * y + z * z, x * x + z * z, x * x + y * y])
        else:
            ip = np.zeros((3, 3))
        _check_inertia(self.source, "payload.inertia", ip)
        b3 = base.bodies[2]
        m3, c3, i3 = b3.mass_kg, b3.com, b3.inertia
        m = m3 + mass_kg
        c = (m3 * c3 + mass_kg * cp) / m
        inertia = _shift_inertia(i3, m3, c3 - c) + _shift_inertia(ip, mass_kg, cp - c)
        new_b3 = Body(m, tuple(c.tolist()), tuple(tuple(r) for r in inertia.tolist()))
        payload = {"mass_kg": mass_kg, "com_m": tuple(cp.tolist()), "inertia_kg_m2": ip.tolist(),
                   "body3_without": b3}
        return replace(base, bodies=(base.bodies[0], base.bodies[1], new_b3), payload=payload)

    def without_payload(self) -> GimbalParams:
        """The parameters without the payload :meth:`with_payload` added (``self`` when there is none)."""
        if self.payload is None:
            return self
        return replace(self, bodies=(self.bodies[0], self.bodies[1], self.payload["body3_without"]),
                       payload=None)

    @property
    def gear_ratio(self) -> np.ndarray:
        return np.array(self.motor.gear_ratio, dtype=float)


def _shift_inertia(inertia_cm: np.ndarray, mass: float, d: np.ndarray) -> np.ndarray:
    """Parallel-axis rule (2.63): inertia about a point displaced by -d from the CoM."""
    return inertia_cm + mass * (float(d @ d) * np.eye(3) - np.outer(d, d))


def _check_inertia(path: Any, key: str, inertia: np.ndarray) -> None:
    if not np.all(np.isfinite(inertia)):
        raise ParamsError(path, key, "inertia has non-finite entries")
    if not np.allclose(inertia, inertia.T, rtol=1e-9, atol=1e-12):
        raise ParamsError(path, key, "inertia tensor must be symmetric")
    ev = np.linalg.eigvalsh(inertia)
    if ev.min() < -1e-12:
        raise ParamsError(path, key, f"inertia tensor must be positive semi-definite (eigenvalues {ev})")
    # principal moments of a real body obey the triangle inequality
    if ev.sum() > 0 and (2.0 * ev.max() > ev.sum() * (1 + 1e-6) + 1e-12):
        raise ParamsError(path, key, "principal moments violate the triangle inequality (not a real body)")


class _Reader:
    """Walks a parsed TOML document, checking types and ranges, and collecting unknown keys."""

    def __init__(self, path: Any, doc: dict[str, Any]) -> None:
        self.path = path
        self.doc = doc
        self.seen: set[str] = set()

    def table(self, dotted: str) -> dict[str, Any]:
        node: Any = self.doc
        for part in dotted.split("."):
            if not isinstance(node, dict) or part not in node:
                raise ParamsError(self.path, dotted, "missing table")
            node = node[part]
        if not isinstance(node, dict):
            raise ParamsError(self.path, dotted, "must be a table")
        return node

    def get(self, dotted: str) -> Any:
        table_name, _, key = dotted.rpartition(".")
        table = self.table(table_name) if table_name else self.doc
        if key not in table:
            raise ParamsError(self.path, dotted, "missing key")
        self.seen.add(dotted)
        return table[key]

    def num(self, dotted: str, lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False) -> float:
        value = self.get(dotted)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParamsError(self.path, dotted, f"must be a number, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ParamsError(self.path, dotted, f"must be finite, got {value}")
        if value < lo or value > hi or (lo_open and value == lo):
            bound = f"> {lo}" if lo_open else f">= {lo}"
            raise ParamsError(self.path, dotted, f"{value} out of range (must be {bound} and <= {hi})")
        return value

    def integer(self, dotted: str, lo: int, hi: int) -> int:
        value = self.get(dotted)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(self.path, dotted, f"must be an integer, got {value!r}")
        if not lo <= value <= hi:
            raise ParamsError(self.path, dotted, f"{value} out of range {lo}..{hi}")
        return value

    def vec(self, dotted: str, n: int) -> tuple[float, ...]:
        value = self.get(dotted)
        if not isinstance(value, list) or len(value) != n:
            raise ParamsError(self.path, dotted, f"must be a list of {n} numbers, got {value!r}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ParamsError(self.path, f"{dotted}[{i}]", f"must be a finite number, got {v!r}")
            out.append(float(v))
        return tuple(out)

    def matrix3(self, dotted: str) -> np.ndarray:
        value = self.get(dotted)
        if not isinstance(value, list) or len(value) != 3 or any(
            not isinstance(r, list) or len(r) != 3 for r in value
        ):
            raise ParamsError(self.path, dotted, "must be a 3x3 list of lists")
        try:
            m = np.array(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ParamsError(self.path, dotted, f"must hold numbers ({exc})") from None
        return m

    def check_unknown(self, tables: list[str]) -> None:
        """Reject keys the schema does not know (typos must not silently fall back)."""
        for name in tables:
            table = self.table(name)
            for key, value in table.items():
                dotted = f"{name}.{key}"
                if isinstance(value, dict) and any(s.startswith(dotted + ".") for s in self.seen):
                    continue
                if dotted not in self.seen:
                    raise ParamsError(self.path, dotted, "unknown key")
        for key in self.doc:
            if key not in {t.split(".")[0] for t in tables}:
                raise ParamsError(self.path, key, "unknown table")


def _gain_table(r: _Reader, dotted: str) -> dict[str, tuple[float, float]]:
    value = r.get(dotted)
    if not isinstance(value, dict):
        raise ParamsError(r.path, dotted, "must be an inline table of axis_dir = [K, Ti]")
    out: dict[str, tuple[float, float]] = {}
    expected = {f"{a}_{d}" for a in AXIS_NAMES for d in ("pos", "neg")}
    for key in expected:
        if key not in value:
            raise ParamsError(r.path, f"{dotted}.{key}", "missing key")
    for key, pair in value.items():
        if key not in expected:
            raise ParamsError(r.path, f"{dotted}.{key}", "unknown key")
        if not isinstance(pair, list) or len(pair) != 2 or any(
            isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0 for v in pair
        ):
            raise ParamsError(r.path, f"{dotted}.{key}", f"must be [K, Ti] with K, Ti >= 0, got {pair!r}")
        out[key] = (float(pair[0]), float(pair[1]))
    return out


def _end_stops(r: _Reader) -> tuple[EndStop, EndStop, EndStop]:
    """``[end_stops.<axis>]`` tables; an axis left out takes its entry of :data:`DEFAULT_END_STOPS`."""
    present = r.doc.get("end_stops")
    if present is None:
        return DEFAULT_END_STOPS
    if not isinstance(present, dict):
        raise ParamsError(r.path, "end_stops", "must be a table")
    out = []
    for i, ax in enumerate(AXIS_NAMES):
        t = f"end_stops.{ax}"
        if ax not in present:
            out.append(DEFAULT_END_STOPS[i])
            continue
        lo = r.num(f"{t}.min_rad", -100.0, 0.0)
        hi = r.num(f"{t}.max_rad", 0.0, 100.0)
        if not lo < 0.0 < hi:
            raise ParamsError(r.path, t, f"needs min_rad < 0 < max_rad, got {lo}..{hi}")
        out.append(EndStop(lo, hi, r.num(f"{t}.stiffness_nm_rad", 0.0, 1e6), r.num(f"{t}.damping_nm_s_rad", 0.0, 1e4)))
    return tuple(out)  # type: ignore[return-value]


def params_from_dict(doc: dict[str, Any], source: str | Path = "<dict>") -> GimbalParams:
    """Validate a parsed parameter document and build :class:`GimbalParams`."""
    r = _Reader(source, doc)
    name = r.get("meta.name")
    if not isinstance(name, str) or not name:
        raise ParamsError(source, "meta.name", "must be a non-empty string")
    gravity = r.vec("meta.gravity_default_base", 3)
    geom = {k: r.num(f"geometry.{k}", 0.0, 10.0) for k in ("l1", "l2", "h1", "h3", "b2")}

    bodies = []
    for i in (1, 2, 3):
        mass = r.num(f"body{i}.mass", 0.0, 1000.0, lo_open=True)
        com = r.vec(f"body{i}.com", 3)
        inertia = r.matrix3(f"body{i}.inertia")
        _check_inertia(source, f"body{i}.inertia", inertia)
        bodies.append(Body(mass, com, tuple(tuple(row) for row in inertia.tolist())))

    friction = tuple(
        Friction(*(r.num(f"friction.{ax}.{k}", 0.0, 100.0) for k in ("tau_f_pos", "tau_f_neg", "mu_pos", "mu_neg")))
        for ax in AXIS_NAMES
    )
    armature = tuple(r.num(f"armature.{ax}", 0.0, 100.0) for ax in AXIS_NAMES)

    mc = "motor.common"
    motor = Motor(
        Kt=r.num(f"{mc}.Kt", 0.0, 100.0, lo_open=True),
        Ke=r.num(f"{mc}.Ke", 0.0, 100.0, lo_open=True),
        R=r.num(f"{mc}.R", 0.0, 1e6, lo_open=True),
        L=r.num(f"{mc}.L", 0.0, 10.0),
        J_rotor=r.num(f"{mc}.J_rotor", 0.0, 1.0),
        gear_efficiency=r.num(f"{mc}.gear_efficiency", 0.0, 1.0, lo_open=True),
        gear_ratio=tuple(r.num(f"motor.{ax}.gear_ratio", 0.0, 1e5, lo_open=True) for ax in AXIS_NAMES),
    )
    v_batt = r.num("supply.V_batt", 0.0, 1000.0, lo_open=True)

    control = Control(
        Fs=r.num("control.Fs", 0.0, 100000.0, lo_open=True),
        pos_gain=r.num("control.pos_gain", 0.0, 1000.0),
        pos_gain_initial=r.num("control.pos_gain_initial", 0.0, 1000.0),
        pwm_permille_max=r.integer("control.pwm_permille_max", 1, 1000000),
        vel_pi_real=_gain_table(r, "control.vel_pi_real"),
        vel_pi_sim=_gain_table(r, "control.vel_pi_sim"),
    )

    s = "sensors"
    sensors = Sensors(
        encoder_bits=r.integer(f"{s}.encoder_bits", 4, 24),
        encoder_offset_rad=r.num(f"{s}.encoder_offset_rad", -2 * math.pi, 2 * math.pi),
        ema_theta=r.num(f"{s}.ema_theta", 0.0, 1.0, lo_open=True),
        ema_omega=r.num(f"{s}.ema_omega", 0.0, 1.0, lo_open=True),
        gyro_full_scale_dps=r.num(f"{s}.gyro_full_scale_dps", 0.0, 1e5, lo_open=True),
        gyro_bits=r.integer(f"{s}.gyro_bits", 4, 31),
        **{
            k: (r.num(f"{s}.{k}", 0.0, 1e3) if k.endswith("_var") else r.num(f"{s}.{k}", -1e3, 1e3))
            for k in (
                "encoder_pos_bias", "encoder_pos_var", "encoder_vel_bias", "encoder_vel_var",
                "mag_yaw_bias", "mag_yaw_var", "gyro_roll_bias", "gyro_roll_var",
                "gyro_pitch_bias", "gyro_pitch_var",
            )
        },
    )

    tests = r.table("tests")
    for key in ("amplitude_deg", "pitch_hz", "roll_hz", "yaw_hz"):
        r.num(f"tests.{key}", 0.0, 1e4)
    steps = r.get("tests.step_voltage")
    if not isinstance(steps, dict) or set(steps) != set(AXIS_NAMES):
        raise ParamsError(source, "tests.step_voltage", "must map yaw, roll, pitch to [from_V, to_V]")

    end_stops = _end_stops(r)
    stop_tables = ["end_stops", *(f"end_stops.{ax}" for ax in AXIS_NAMES if ax in doc["end_stops"])] \
        if "end_stops" in doc else []
    r.check_unknown([*stop_tables,
        "meta", "geometry", "body1", "body2", "body3", "friction.yaw", "friction.roll", "friction.pitch",
        "armature", "motor.common", "motor.yaw", "motor.roll", "motor.pitch", "supply", "control",
        "sensors", "tests",
    ])
    return GimbalParams(
        name=name, gravity_default_base=gravity, bodies=tuple(bodies), friction=friction,  # type: ignore[arg-type]
        armature_kg_m2=armature, motor=motor, V_batt=v_batt, control=control, sensors=sensors,
        tests=dict(tests), source=str(source), end_stops=end_stops, **geom,
    )


def load_params(path: str | Path | None = None) -> GimbalParams:
    """Load and validate a parameter file (default ``assets/gimbal.toml``).

    ``path`` may also be a preset name: ``physical`` or ``seed-faithful``.
    Raises :class:`ParamsError` (one line: file, key, reason) for any problem, including a
    missing file or a TOML syntax error.
    """
    if path is None:
        path = DEFAULT_PARAMS_PATH
    elif str(path) in PRESETS:
        path = PRESETS[str(path)]
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ParamsError(path, "-", "file not found") from None
    except OSError as exc:
        raise ParamsError(path, "-", f"cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ParamsError(path, "-", f"not UTF-8 text (a binary or UTF-16 file?), byte {exc.start}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParamsError(path, "-", f"not valid TOML ({exc})") from None
    return params_from_dict(doc, path)
