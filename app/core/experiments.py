"""The scripted test engine: step, stabilise and sweep tests driven by device time.

Headless and shared by the CLI (``kardan test``) and the GUI.  The engine talks only to a
:class:`protocol.client.GimbalClient`: it sends setpoints, calls ``client.wait_ticks(n)``
and reads telemetry from listener events.  It never sleeps, so on the lock-step simulator
a test runs as fast as the CPU allows and the same seed gives the same numbers.

Every test leaves two marks in the session file when a recorder is attached
(``test_start`` with the spec and the step tick, ``test_end`` with the metrics), so
:func:`analyse_session` can measure a recorded session again from its replayed
telemetry and reproduce the live metrics exactly.  Analysis quantises samples to the
telemetry resolution (1e-4 rad) first, so any decoder of the same frames gives the same
numbers bit for bit.

Tests
-----
``step``
    From a held start pose, a step of ``amplitude_rad`` on one axis in loop ``pos``
    (joint angle, ``JPOS``), ``vel`` (joint rate, ``JVEL``, re-sent every 0.25 s because
    the device expires it after 0.5 s) or ``att`` (camera attitude, ``ATT``).  Metrics from
    :func:`app.core.metrics.step_metrics` on the encoder angle, encoder rate or IMU
    attitude.
``stabilise``
    Camera held level in ``ATT``; a base sine about one axis (``client.sim_base`` on the
    simulator; on hardware the base is moved by hand); after ``settle_s`` (at least 1.5
    periods: the simulator ramps the sine in over one period) a whole number
    of periods is measured.  The base motion is computed from the IMU attitude and the
    encoders (:func:`app.core.metrics.base_attitude_from_imu`), so no second IMU is used.
``sweep``
    ``stabilise`` over a list of frequencies -> rows (frequency, magnitude dB, phase deg).

Units: SI inside; :class:`TestResult.metrics` is in the user's units with the unit in
each key (``rise_time_s``, ``overshoot_pct``, ``steady_state_error_deg``, ``iae_deg_s``,
``residual_peak_deg``, ``attenuation_db``).
"""

from __future__ import annotations

import functools
import math
import threading
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.core import metrics as M
from protocol.errors import Unsupported
from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD

TICK_S = 0.01
LOOPS = {"pos": "JPOS", "vel": "JVEL", "att": "ATT"}
KINDS = ("step", "stabilise", "sweep", "hold")
#: JVEL setpoints expire after 0.5 s: re-send at half that
KEEPALIVE_TICKS = 25
_DEG = 180.0 / math.pi

Progress = Callable[[float, str], None]


class TestDefinitionError(ValueError):
    """A test file or test parameter that cannot be run (names the file, test and key)."""

    __test__ = False  # not a pytest test class


# -- specs -----------------------------------------------------------------------------------
def axis_index(axis: str) -> int:
    """Index 0..2 of ``yaw``/``roll``/``pitch`` (any case)."""
    name = str(axis).upper()
    if name not in AXES:
        raise TestDefinitionError(f"unknown axis {axis!r}; use yaw, roll or pitch")
    return AXES.index(name)


@dataclass
class TestSpec:
    """One test.  Angles in rad, rates in rad/s; ``amplitude_rad`` is signed.

    ``kind`` step: ``loop`` pos|vel|att, ``duration_s`` after the step, ``pre_s`` of hold
    before it.  stabilise: ``freq_hz``, ``settle_s`` before the measured ``duration_s``
    (rounded up to whole periods).  sweep: ``freqs_hz``.  hold: just ``duration_s``.
    ``limits`` maps a metric key to ``{"max": x}``, ``{"min": x}`` or ``{"abs_max": x}``.
    """

    __test__ = False  # not a pytest test class

    kind: str
    axis: str = "pitch"
    loop: str = "pos"
    amplitude_rad: float = math.pi / 4
    duration_s: float = 3.0
    pre_s: float = 1.5
    freq_hz: float = 1.0
    freqs_hz: tuple[float, ...] = ()
    settle_s: float = 1.5
    name: str = ""
    limits: dict[str, dict[str, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise TestDefinitionError(f"unknown test kind {self.kind!r}; use {', '.join(KINDS)}")
        axis_index(self.axis)
        self.axis = self.axis.lower()
        self.loop = self.loop.lower()
        if self.kind == "step" and self.loop not in LOOPS:
            raise TestDefinitionError(f"unknown loop {self.loop!r}; use pos, vel or att")
        if self.kind == "step" and self.amplitude_rad == 0:
            raise TestDefinitionError("step amplitude must not be zero")
        if self.kind in ("stabilise", "sweep") and not 0 < abs(self.amplitude_rad) <= 1.0:
            raise TestDefinitionError("base amplitude must be within 0..1 rad (57 deg)")
        if self.kind == "stabilise" and not 0 < self.freq_hz <= 10:
            raise TestDefinitionError("disturbance frequency must be within 0..10 Hz")
        if self.kind == "sweep":
            if not self.freqs_hz or any(not 0 < f <= 10 for f in self.freqs_hz):
                raise TestDefinitionError("a sweep needs frequencies within 0..10 Hz")
        for d in ("duration_s", "pre_s", "settle_s"):
            if not 0 <= getattr(self, d) <= 600:
                raise TestDefinitionError(f"{d} must be within 0..600 s")
        if not self.name:
            self.name = self.default_name()
        self.limits = _parse_limits(self.limits, self.name)

    def default_name(self) -> str:
        if self.kind == "step":
            unit, scale = ("deg/s", _DEG) if self.loop == "vel" else ("deg", _DEG)
            return f"{self.loop} step {self.axis} {self.amplitude_rad * scale:+g} {unit}"
        if self.kind == "stabilise":
            return f"stabilise {self.axis} {abs(self.amplitude_rad) * _DEG:g} deg {self.freq_hz:g} Hz"
        if self.kind == "sweep":
            return f"sweep {self.axis} {abs(self.amplitude_rad) * _DEG:g} deg"
        return f"hold {self.duration_s:g} s"

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["freqs_hz"] = list(self.freqs_hz)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TestSpec:
        d = dict(d)
        d["freqs_hz"] = tuple(d.get("freqs_hz", ()))
        return cls(**d)

    def device_ticks(self) -> int:
        """Device ticks the test takes (for progress and the bench's real-time ratio)."""
        if self.kind == "step":
            return _ticks(self.pre_s) + _ticks(self.duration_s)
        if self.kind == "stabilise":
            return (_ticks(self.pre_s) + _ticks(settle_time_s(self.settle_s, self.freq_hz))
                    + _ticks(_whole_periods(self.duration_s, self.freq_hz)))
        if self.kind == "sweep":
            return sum(_ticks(self.pre_s) + _ticks(settle_time_s(self.settle_s, f))
                       + _ticks(_whole_periods(self.duration_s, f))
                       for f in self.freqs_hz)
        return _ticks(self.duration_s)


def _ticks(t_s: float) -> int:
    return int(round(t_s / TICK_S))


def settle_time_s(settle_s: float, freq_hz: float) -> float:
    """Wait before measuring a base sine: ``settle_s``, but at least 1.5 periods, because the
    simulator ramps the sine in over one period and the loop needs a moment after that."""
    return max(settle_s, 1.5 / freq_hz)


def _whole_periods(duration_s: float, freq_hz: float) -> float:
    return math.ceil(duration_s * freq_hz - 1e-9) / freq_hz


def _parse_limits(limits: dict, where: str) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for key, lim in (limits or {}).items():
        if isinstance(lim, (int, float)) and not isinstance(lim, bool):
            lim = {"max": float(lim)}
        if not isinstance(lim, dict) or not lim or set(lim) - {"max", "min", "abs_max"}:
            raise TestDefinitionError(f"{where}: limit {key!r} must be a number or a table of max/min/abs_max")
        try:
            out[str(key)] = {k: float(v) for k, v in lim.items()}
        except (TypeError, ValueError):
            raise TestDefinitionError(f"{where}: limit {key!r} values must be numbers") from None
    return out


def check_limits(metrics: dict[str, Any], limits: dict[str, dict[str, float]]) -> list[str]:
    """Failed limits as one-line texts (empty when everything passes).  NaN fails any limit."""
    failures = []
    for key, lim in limits.items():
        value = metrics.get(key)
        if value is None:
            failures.append(f"{key}: not measured by this test")
            continue
        v = float(value)
        if math.isnan(v):
            failures.append(f"{key}: not reached (nan)")
            continue
        if "max" in lim and v > lim["max"]:
            failures.append(f"{key} = {v:.4g} > max {lim['max']:g}")
        if "min" in lim and v < lim["min"]:
            failures.append(f"{key} = {v:.4g} < min {lim['min']:g}")
        if "abs_max" in lim and abs(v) > lim["abs_max"]:
            failures.append(f"|{key}| = {abs(v):.4g} > {lim['abs_max']:g}")
    return failures


# -- test files ------------------------------------------------------------------------------
_ANGLE_KEYS = {"amplitude_deg": "amplitude_rad", "amplitude_deg_s": "amplitude_rad"}


def load_test_file(path: str | Path) -> tuple[dict[str, Any], list[TestSpec]]:
    """Read a TOML test definition: ``[meta]`` and a sequence of ``[[test]]`` tables.

    Angles may be given as ``amplitude_deg`` / ``amplitude_deg_s`` (converted) or
    ``amplitude_rad`` / ``amplitude_rad_s``.

    Raises
    ------
    TestDefinitionError
        Unreadable TOML or a bad test, naming the file and the test.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise TestDefinitionError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise TestDefinitionError(f"{path}: bad TOML: {exc}") from None
    meta = data.get("meta", {})
    tests = data.get("test", [])
    if not isinstance(tests, list) or not tests:
        raise TestDefinitionError(f"{path}: no [[test]] tables")
    specs = []
    for i, t in enumerate(tests, 1):
        where = f"{path.name} test {i} ({t.get('name', t.get('kind', '?'))})"
        t = dict(t)
        for src, dst in (*_ANGLE_KEYS.items(), ("amplitude_rad_s", "amplitude_rad")):
            if src in t:
                t[dst] = float(t.pop(src)) * (1.0 / _DEG if src.startswith("amplitude_deg") else 1.0)
        if "freqs_hz" in t:
            t["freqs_hz"] = tuple(float(f) for f in t["freqs_hz"])
        known = set(TestSpec.__dataclass_fields__)
        unknown = set(t) - known
        if unknown:
            raise TestDefinitionError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        try:
            specs.append(TestSpec(**t))
        except TestDefinitionError as exc:
            raise TestDefinitionError(f"{where}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise TestDefinitionError(f"{where}: {exc}") from None
    return meta, specs


# -- results ---------------------------------------------------------------------------------
@dataclass
class TestResult:
    """Outcome of one test: metrics in user units, limit verdict and the series to plot.

    ``series`` holds numpy arrays: ``t_s`` (from the step / window start), ``y`` and
    ``ref`` (step: response and reference; stabilise: camera and base angle), in deg or
    deg/s.  ``rows`` is the sweep table.
    """

    __test__ = False  # not a pytest test class

    spec: TestSpec
    metrics: dict[str, Any]
    failures: list[str]
    series: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    rows: list[dict[str, float]] = field(default_factory=list)
    ticks: tuple[int, int] = (0, 0)

    @property
    def passed(self) -> bool:
        return not self.failures

    def as_json(self) -> dict[str, Any]:
        """A JSON-ready dict: ``name``, ``kind``, metrics at top level, ``passed``, ``failures``."""
        out: dict[str, Any] = {"name": self.spec.name, "kind": self.spec.kind, "axis": self.spec.axis}
        if self.spec.kind == "step":
            out["loop"] = self.spec.loop
        out.update({k: _json_num(v) for k, v in self.metrics.items()})
        if self.rows:
            out["rows"] = [{k: _json_num(v) for k, v in r.items()} for r in self.rows]
        out["passed"] = self.passed
        out["failures"] = list(self.failures)
        out["limits"] = self.spec.limits
        return out


def _json_num(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None  # JSON has no NaN/inf; null means "not reached"
    return v


# -- telemetry collection ---------------------------------------------------------------------
class Series:
    """Telemetry of a span as arrays (ticks unwrapped, values quantised to 1e-4).

    Attributes ``tick`` (n,), ``theta``, ``omega``, ``gyro``, ``att`` (n, 3) SI and
    ``theta_ref``, ``omega_ref`` (n, 3; NaN where no ``$R`` of that tick was seen).
    """

    def __init__(self, tick, theta, omega, gyro, att, theta_ref, omega_ref):
        q = _quantise
        self.tick = np.asarray(tick, np.int64)
        self.theta, self.omega, self.gyro, self.att = q(theta), q(omega), q(gyro), q(att)
        self.theta_ref, self.omega_ref = q(theta_ref), q(omega_ref)

    def __len__(self) -> int:
        return int(self.tick.size)

    def window(self, tick_from: int, tick_to: int) -> Series:
        sel = (self.tick >= tick_from) & (self.tick <= tick_to)
        return Series(self.tick[sel], self.theta[sel], self.omega[sel], self.gyro[sel], self.att[sel],
                      self.theta_ref[sel], self.omega_ref[sel])

    @classmethod
    def from_samples(cls, telemetry: list, references: list) -> Series:
        """From :class:`protocol.types.TelemetrySample` / ``ReferenceSample`` lists (same tick joins)."""
        by_tick: dict[int, Any] = {}
        for t in telemetry:
            by_tick[t.tick] = t  # a repeated tick keeps the newest sample
        ticks = sorted(by_tick)
        refs = {r.tick: r for r in references}
        nan3 = (math.nan,) * 3
        rows = [by_tick[k] for k in ticks]

        def arr(attr):
            return np.array([getattr(r, attr) for r in rows], float).reshape(-1, 3)

        tref = np.array([refs[k].theta_ref_rad if k in refs else nan3 for k in ticks], float).reshape(-1, 3)
        oref = np.array([refs[k].omega_ref_rad_s if k in refs else nan3 for k in ticks], float).reshape(-1, 3)
        return cls(ticks, arr("theta_rad"), arr("omega_rad_s"), arr("gyro_rad_s"), arr("attitude_rad"),
                   tref, oref)

    @classmethod
    def from_telemetry(cls, telem) -> Series:
        """From :class:`app.core.recording.Telemetry` (vectorised session decode)."""
        c = telem.columns

        def trio(q, u):
            return np.column_stack([c[f"{q}_{a}_{u}"] for a in ("yaw", "roll", "pitch")])

        return cls(c["tick"], trio("theta", "rad"), trio("omega", "rad_s"), trio("gyro", "rad_s"),
                   trio("att", "rad"), trio("theta_ref", "rad"), trio("omega_ref", "rad_s"))


def _quantise(x) -> np.ndarray:
    """Round to the telemetry's 1e-4 resolution so every decoder gives identical floats."""
    return np.round(np.asarray(x, float) * 1e4) / 1e4


def _first_at_or_after(samples: list, tick: int) -> int:
    i = len(samples)
    while i > 0 and samples[i - 1].tick >= tick:
        i -= 1
    return i


class _Collector:
    """Client listener that keeps telemetry and reference samples (reader thread appends)."""

    def __init__(self) -> None:
        self.telemetry: list = []
        self.references: list = []
        self.lock = threading.Lock()

    def __call__(self, event: str, payload: Any) -> None:
        if event == "telemetry":
            self.telemetry.append(payload)
        elif event == "reference":
            self.references.append(payload)

    def series(self, tick_from: int | None = None) -> Series:
        tel = list(self.telemetry)
        ref = list(self.references)
        if tick_from is not None:
            # ticks rise (a replay seek aside): walk back from the newest instead of scanning all
            tel = tel[_first_at_or_after(tel, tick_from):]
            ref = ref[_first_at_or_after(ref, tick_from):]
        return Series.from_samples(tel, ref)

    def latest(self):
        return self.telemetry[-1] if self.telemetry else None


# -- analysis (shared by live runs and replays) -------------------------------------------------
def analyse_step(series: Series, spec: TestSpec, tick_step: int, start_value: float) -> TestResult:
    """Step metrics of a span.  ``start_value`` is the commanded value before the step (SI)."""
    i = axis_index(spec.axis)
    pre = series.window(tick_step - _ticks(min(spec.pre_s, 0.3)), tick_step)
    post = series.window(tick_step, tick_step + _ticks(spec.duration_s))
    signal, ref = {
        "pos": (lambda s: s.theta[:, i], lambda s: s.theta_ref[:, i]),
        "vel": (lambda s: s.omega[:, i], lambda s: s.omega_ref[:, i]),
        "att": (lambda s: s.att[:, i], lambda s: np.full(len(s), np.nan)),
    }[spec.loop]
    target = start_value + spec.amplitude_rad
    if len(post) < 3:
        raise ValueError(f"{spec.name}: only {len(post)} telemetry samples after the step (is telemetry on?)")
    y0 = float(np.mean(signal(pre))) if len(pre) else start_value
    t = (post.tick - tick_step) * TICK_S
    y = signal(post)
    sm = M.step_metrics(t, y, target, y0=y0, t_step_s=0.0)
    ang = "deg_s" if spec.loop == "vel" else "deg"
    integ = "deg" if spec.loop == "vel" else "deg_s"
    metrics = {
        "amplitude_" + ang: spec.amplitude_rad * _DEG,
        "rise_time_s": sm.rise_time_s,
        "overshoot_pct": sm.overshoot_pct,
        "settling_time_s": sm.settling_time_s,
        f"steady_state_error_{ang}": sm.steady_state_error * _DEG,
        f"iae_{integ}": sm.iae * _DEG,
        f"final_value_{ang}": sm.final_value * _DEG,
        f"initial_value_{ang}": y0 * _DEG,
        f"peak_value_{ang}": sm.peak_value * _DEG,
    }
    r = ref(post)
    series_out = {"t_s": t, "y": y * _DEG, "ref": np.where(np.isnan(r), np.nan, r * _DEG),
                  "target": np.full(t.size, target * _DEG)}
    return TestResult(spec, metrics, check_limits(metrics, spec.limits), series_out,
                      ticks=(int(tick_step), int(post.tick[-1])))


def analyse_stabilise(series: Series, spec: TestSpec, tick_from: int, tick_to: int, freq_hz: float,
                      camera_ref_rad: float = 0.0) -> TestResult:
    """Residual and attenuation of the camera against the base motion in ``[tick_from, tick_to]``."""
    i = axis_index(spec.axis)
    w = series.window(tick_from, tick_to)
    if len(w) < 10:
        raise ValueError(f"{spec.name}: only {len(w)} telemetry samples in the measuring window")
    t = (w.tick - tick_from) * TICK_S
    base = M.base_attitude_from_imu(w.att, w.theta)[:, i]
    cam = w.att[:, i]
    sm = M.stabilise_metrics(t, base, cam, freq_hz, camera_ref=camera_ref_rad)
    metrics = {
        "freq_hz": freq_hz,
        "base_amplitude_deg": sm.base_amplitude * _DEG,
        "camera_amplitude_deg": sm.camera_amplitude * _DEG,
        "residual_peak_deg": sm.residual_peak * _DEG,
        "residual_rms_deg": sm.residual_rms * _DEG,
        "attenuation_db": sm.attenuation_db,
        "magnitude_db": sm.magnitude_db,
        "phase_deg": sm.phase_rad * _DEG,
    }
    series_out = {"t_s": t, "y": cam * _DEG, "ref": base * _DEG}
    return TestResult(spec, metrics, check_limits(metrics, spec.limits), series_out,
                      ticks=(int(tick_from), int(tick_to)))


def combine_sweep(spec: TestSpec, parts: list[TestResult]) -> TestResult:
    """One sweep result from its per-frequency stabilise results (rows sorted by frequency)."""
    keys = ("freq_hz", "magnitude_db", "phase_deg", "attenuation_db", "residual_peak_deg", "residual_rms_deg",
            "base_amplitude_deg", "camera_amplitude_deg")
    rows = sorted(({k: p.metrics[k] for k in keys} for p in parts), key=lambda r: r["freq_hz"])
    metrics = {
        "freqs_hz": [r["freq_hz"] for r in rows],
        "magnitude_db": [r["magnitude_db"] for r in rows],
        "phase_deg": [r["phase_deg"] for r in rows],
        "min_attenuation_db": min(r["attenuation_db"] for r in rows),
        "max_residual_peak_deg": max(r["residual_peak_deg"] for r in rows),
    }
    failures = check_limits(metrics, spec.limits)
    return TestResult(spec, metrics, failures, {}, rows, ticks=(parts[0].ticks[0], parts[-1].ticks[1]))


# -- the engine ------------------------------------------------------------------------------
class TestEngine:
    """Runs tests on a client by device time.

    Parameters
    ----------
    client
        Any :class:`protocol.client.GimbalClient` (lock-step sim, hardware, ...).
    recorder
        Optional :class:`app.core.recording.SessionRecorder`: test marks go into it.
    progress
        Optional ``callback(fraction 0..1, label)`` called every few ticks (CLI bar, GUI).
    telemetry_rate_hz
        Telemetry rate set before the first test (100 = every tick).
    """

    __test__ = False  # not a pytest test class

    def __init__(self, client, *, recorder=None, progress: Progress | None = None,
                 telemetry_rate_hz: int = 100) -> None:
        self.client = client
        self.recorder = recorder
        self.progress = progress
        self.telemetry_rate_hz = telemetry_rate_hz
        self.collector = _Collector()
        self._prepared = False
        self._done_ticks = 0
        self._total_ticks = 1
        self._label = ""
        self.notes: list[str] = []

    # -- plumbing --------------------------------------------------------------------------
    def _prepare(self) -> None:
        if self._prepared:
            return
        self.client.add_listener(self.collector)
        self.client.set_telemetry_rate(self.telemetry_rate_hz)
        self.client.wait_ticks(2)
        self._prepared = True

    def close(self) -> None:
        """Detach from the client (the gimbal keeps its last setpoint; base motion is stopped by
        each stabilise test itself, also when it fails)."""
        if self._prepared:
            self.client.remove_listener(self.collector)
            self._prepared = False

    def __enter__(self) -> TestEngine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _wait(self, n: int, keepalive: Callable[[], None] | None = None) -> int:
        """Advance ``n`` device ticks in slices (progress, JVEL keepalive); return the last tick."""
        tick = self.client.last_tick or 0
        left = int(n)
        while left > 0:
            step = min(left, KEEPALIVE_TICKS if keepalive else 50)
            tick = self.client.wait_ticks(step)
            left -= step
            self._done_ticks += step
            if keepalive and left > 0:
                keepalive()
            if self.progress:
                self.progress(min(1.0, self._done_ticks / self._total_ticks), self._label)
        return tick

    def _now(self) -> int:
        """Current tick with all telemetry up to it delivered."""
        return self.client.wait_ticks(0) if self.client.last_tick is not None else self.client.wait_ticks(1)

    def _mark(self, type_: str, **fields) -> None:
        if self.recorder is not None:
            self.recorder.write_event(type_, **fields)

    # -- public ----------------------------------------------------------------------------
    def run(self, spec: TestSpec) -> TestResult:
        """Run one test (see the module docstring)."""
        return self.run_all([spec])[0]

    def run_all(self, specs: list[TestSpec]) -> list[TestResult]:
        """Run tests in order; progress covers them all."""
        self._prepare()
        self._total_ticks = max(1, sum(s.device_ticks() for s in specs))
        self._done_ticks = 0
        results = []
        for spec in specs:
            self._label = spec.name
            runner = {"step": self._run_step, "stabilise": self._run_stabilise, "sweep": self._run_sweep,
                      "hold": self._run_hold}[spec.kind]
            results.append(runner(spec))
        if self.progress:
            self.progress(1.0, "done")
        return results

    def _run_hold(self, spec: TestSpec) -> TestResult:
        t0 = self._now()
        t1 = self._wait(_ticks(spec.duration_s))
        return TestResult(spec, {"duration_s": spec.duration_s}, [], ticks=(t0, t1))

    def _start_pose(self, spec: TestSpec) -> np.ndarray:
        """Joint pose the step starts from: level, or for a rate step placed so the travel fits."""
        pose = np.zeros(3)
        if spec.kind == "step" and spec.loop == "vel":
            i = axis_index(spec.axis)
            lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[i]]
            travel = spec.amplitude_rad * spec.duration_s
            start = -travel / 2.0
            pose[i] = float(np.clip(start, lo + 0.05, hi - 0.05))
        return pose

    def _run_step(self, spec: TestSpec) -> TestResult:
        i = axis_index(spec.axis)
        mode = LOOPS[spec.loop]
        pose = self._start_pose(spec)
        if spec.loop == "att":
            self.client.set_setpoint("ATT", (0.0, 0.0, 0.0))
            start = np.zeros(3)
        else:
            self.client.set_setpoint("JPOS", tuple(pose))
            start = pose.copy() if spec.loop == "pos" else np.zeros(3)
        if spec.loop == "vel":
            # Reach the start pose, then hold zero rate in JVEL so the step starts from the
            # rate loop alone (a position loop's own rate reference would be in the record).
            hold = min(_ticks(spec.pre_s), 30)
            self._wait(_ticks(spec.pre_s) - hold)
            zero = functools.partial(self.client.set_setpoint, "JVEL", (0.0, 0.0, 0.0))
            zero()
            tick_step = self._wait(hold, keepalive=zero)
        else:
            tick_step = self._wait(_ticks(spec.pre_s))
        if not _ticks(spec.pre_s):
            tick_step = self._now()  # _wait(0) returns no fresh tick
        target = start.copy()
        target[i] += spec.amplitude_rad
        self._mark("test_start", name=spec.name, spec=spec.as_dict(), tick_step=tick_step,
                   start_value=float(start[i]))
        self.client.set_setpoint(mode, tuple(target))
        keep = functools.partial(self.client.set_setpoint, mode, tuple(target)) if spec.loop == "vel" else None
        self._wait(_ticks(spec.duration_s), keepalive=keep)
        if spec.loop == "vel":
            # stop and hold where it is (the device also does this 0.5 s after the last $SP)
            self.client.set_setpoint("JVEL", (0.0, 0.0, 0.0))
        result = analyse_step(self.collector.series(tick_step - 100), spec, tick_step, float(start[i]))
        self._mark("test_end", name=spec.name, metrics=result.as_json())
        return result

    def _stabilise_once(self, spec: TestSpec, freq_hz: float) -> TestResult:
        axis = AXES[axis_index(spec.axis)]
        amp = abs(spec.amplitude_rad)
        self.client.set_setpoint("ATT", (0.0, 0.0, 0.0))
        self._wait(_ticks(spec.pre_s))
        try:
            self.client.sim_base(axis, amp, freq_hz)
            moved = True
        except Unsupported:
            # Hardware: the operator shakes the base; the base motion is measured anyway.
            moved = False
            note = f"{spec.name}: move the base about {axis.lower()} by hand at {freq_hz:g} Hz now"
            self.notes.append(note)
            if self.progress:
                self.progress(self._done_ticks / self._total_ticks, note)
        try:
            tick_from = self._wait(_ticks(settle_time_s(spec.settle_s, freq_hz)))  # all delivered
            self._mark("test_start", name=spec.name, spec=spec.as_dict(), tick_from=tick_from, freq_hz=freq_hz)
            tick_to = self._wait(_ticks(_whole_periods(spec.duration_s, freq_hz)))
        finally:
            if moved:  # never leave the simulated base shaking, whatever happened
                self.client.sim_base(axis, 0.0, freq_hz)
        one = _at_frequency(spec, freq_hz)
        result = analyse_stabilise(self.collector.series(tick_from - 10), one, tick_from, tick_to, freq_hz)
        self._mark("test_end", name=one.name, metrics=result.as_json(), tick_to=tick_to)
        return result

    def _run_stabilise(self, spec: TestSpec) -> TestResult:
        return self._stabilise_once(spec, spec.freq_hz)

    def _run_sweep(self, spec: TestSpec) -> TestResult:
        parts = [self._stabilise_once(spec, f) for f in spec.freqs_hz]
        result = combine_sweep(spec, parts)
        self._mark("sweep_end", name=spec.name, metrics=result.as_json())
        return result


def _at_frequency(spec: TestSpec, freq_hz: float) -> TestSpec:
    """The stabilise test at one frequency: the spec itself, or one point of a sweep
    (named ``<sweep> <f> Hz``, no limits of its own: the sweep's apply to the whole)."""
    single = spec.kind == "stabilise"
    return TestSpec(kind="stabilise", axis=spec.axis, amplitude_rad=spec.amplitude_rad, freq_hz=freq_hz,
                    duration_s=spec.duration_s, pre_s=spec.pre_s, settle_s=spec.settle_s,
                    name=spec.name if single else f"{spec.name} {freq_hz:g} Hz",
                    limits=spec.limits if single else {})


# -- replayed sessions ------------------------------------------------------------------------
def analyse_series_with_marks(series: Series, events: list[dict]) -> list[tuple[dict, TestResult]]:
    """Re-measure every test recorded in ``events`` on ``series``.

    Pairs each ``test_start`` mark with the next ``test_end`` of the same name; a test the
    session ended in (a crash) has no end and is skipped.  Returns ``(live, result)``
    pairs: the JSON metrics stored at the end mark and the result measured again.
    """
    out: list[tuple[dict, TestResult]] = []
    open_start: dict | None = None
    for ev in events:
        kind = ev.get("type")
        if kind == "test_start":
            open_start = ev
            continue
        if kind != "test_end" or open_start is None:
            continue
        start, open_start = open_start, None
        spec = TestSpec.from_dict(start["spec"])
        if "tick_step" in start:
            result = analyse_step(series, spec, int(start["tick_step"]), float(start["start_value"]))
        else:
            freq = float(start["freq_hz"])
            one = _at_frequency(spec, freq)
            result = analyse_stabilise(series, one, int(start["tick_from"]), int(ev["tick_to"]), freq)
        out.append((ev.get("metrics", {}), result))
    return out


# -- reports ---------------------------------------------------------------------------------
def metrics_text(result: TestResult) -> str:
    """The metrics as ``key = value`` lines and the verdict (plot margins, panels)."""
    lines = []
    for k, v in result.metrics.items():
        if isinstance(v, list):
            continue
        lines.append(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}")
    lines.append("PASS" if result.passed else "FAIL: " + "; ".join(result.failures))
    return "\n".join(lines)


def plot_result(result: TestResult, path: str | Path) -> Path:
    """PNG of the response vs reference (step) or camera vs base (stabilise), metrics annotated;
    a Bode plot (magnitude dB and phase deg vs frequency) for a sweep.  matplotlib Agg, no display."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    path = Path(path)
    spec = result.spec
    if spec.kind == "sweep":
        fig = Figure(figsize=(8, 6), dpi=100)
        ax1, ax2 = fig.subplots(2, 1, sharex=True)
        f = [r["freq_hz"] for r in result.rows]
        ax1.semilogx(f, [r["magnitude_db"] for r in result.rows], "o-")
        ax1.set_ylabel("magnitude camera/base [dB]")
        ax1.grid(True, which="both")
        ax2.semilogx(f, [r["phase_deg"] for r in result.rows], "o-")
        ax2.set_ylabel("phase [deg]")
        ax2.set_xlabel("frequency [Hz]")
        ax2.set_xticks(f, [f"{x:g}" for x in f])  # the tested frequencies, not 2x10^0
        ax2.minorticks_off()
        ax2.grid(True, which="both")
        ax1.set_title(spec.name + ("" if result.passed else "  (FAIL)"))
    else:
        fig = Figure(figsize=(9, 5), dpi=100)
        ax = fig.subplots()
        s = result.series
        unit = "deg/s" if spec.kind == "step" and spec.loop == "vel" else "deg"
        if spec.kind == "step":
            ax.plot(s["t_s"], s["target"], "k--", lw=1, label="setpoint")
            if np.isfinite(s["ref"]).any():
                ax.plot(s["t_s"], s["ref"], "g-", lw=1, label="reference ($R)")
            ax.plot(s["t_s"], s["y"], "b-", lw=1.2, label="response")
            ax.set_xlabel("time since step [s]")
        elif spec.kind == "stabilise":
            ax.plot(s["t_s"], s["ref"], "k-", lw=1, label="base (IMU + encoders)")
            ax.plot(s["t_s"], s["y"], "b-", lw=1.2, label="camera")
            ax.set_xlabel("time in measuring window [s]")
        ax.set_ylabel(f"{spec.axis} [{unit}]")
        ax.grid(True)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="lower right")
        ax.set_title(spec.name)
        ax.text(1.01, 1.0, metrics_text(result), transform=ax.transAxes, va="top", fontsize=8, family="monospace")
        fig.subplots_adjust(right=0.68)
    fig.savefig(path)
    return path


# -- measuring any span (replay window) and loading recorded runs ------------------------------
def _dominant_freq_hz(t: np.ndarray, y: np.ndarray) -> float:
    y = y - np.mean(y)
    spec = np.abs(np.fft.rfft(y * np.hanning(y.size)))
    f = np.fft.rfftfreq(y.size, d=float(np.median(np.diff(t))) if t.size > 1 else TICK_S)
    spec[0] = 0.0
    return float(f[int(np.argmax(spec))])


def measure_span(series: Series, t_from_s: float, t_to_s: float, *, kind: str = "step", axis: str = "pitch",
                 loop: str = "pos", freq_hz: float | None = None) -> TestResult:
    """Test metrics of any span of recorded telemetry (the replay window's "measure").

    ``t_from_s``/``t_to_s`` are device seconds from the first sample of ``series``.  A
    ``step`` takes the step at ``t_from_s``: start and target are the reference (``$R``
    theta_ref for ``pos``, omega_ref for ``vel``) at both ends of the span; for ``att``,
    which ``$R`` does not carry, the target is the span's final value.  ``stabilise``
    fits at ``freq_hz``, or at the base motion's dominant frequency when None.

    Raises
    ------
    ValueError
        An empty span, or a step span whose reference does not change.
    """
    if len(series) == 0:
        raise ValueError("no telemetry to measure")
    k0 = int(series.tick[0])
    tick_from, tick_to = k0 + _ticks(t_from_s), k0 + _ticks(t_to_s)
    if tick_to - tick_from < 3:
        raise ValueError("the span is shorter than 3 samples")
    w = series.window(tick_from, tick_to)
    if len(w) < 3:
        raise ValueError("no telemetry in that span")
    i = axis_index(axis)
    if kind == "stabilise":
        base = M.base_attitude_from_imu(w.att, w.theta)[:, i]
        f = freq_hz or _dominant_freq_hz((w.tick - tick_from) * TICK_S, base)
        if not f > 0:
            raise ValueError("no base motion found in that span")
        spec = TestSpec("stabilise", axis=axis, amplitude_rad=0.1, freq_hz=min(f, 10.0), name=f"span {axis}")
        return analyse_stabilise(series, spec, tick_from, tick_to, f)
    if kind != "step":
        raise ValueError(f"cannot measure a {kind!r} span; use step or stabilise")
    ref = {"pos": w.theta_ref, "vel": w.omega_ref}.get(loop)
    if ref is not None:
        col = ref[:, i]
        ok = np.isfinite(col)
        if ok.sum() < 2:
            raise ValueError("no $R reference in that span")
        start, target = float(col[ok][0]), float(col[ok][-1])
    else:  # att: no reference on the wire; measure towards where it ended
        sig = w.att[:, i]
        n = max(1, sig.size // 10)
        start, target = float(sig[0]), float(np.mean(sig[-n:]))
    if abs(target - start) < 1e-3:  # 10 telemetry LSBs: anything smaller is noise, not a step
        raise ValueError("the reference does not change in that span: start it at a step")
    spec = TestSpec("step", axis=axis, loop=loop, amplitude_rad=target - start,
                    duration_s=(tick_to - tick_from) * TICK_S, pre_s=0.0, name=f"span {loop} {axis}")
    return analyse_step(series, spec, tick_from, start)


def load_run(session_path: str | Path) -> list[TestResult]:
    """The tests recorded in a session, measured again from its frames (fast vectorised decode).

    Gives the same numbers as the live run (see :func:`analyse_series_with_marks`) plus the
    series to plot, e.g. for an A/B overlay of two runs.
    """
    from app.core.recording import decode_telemetry, open_session

    session = open_session(session_path)
    series = Series.from_telemetry(decode_telemetry(session))
    return [r for _live, r in analyse_series_with_marks(series, session.events())]
