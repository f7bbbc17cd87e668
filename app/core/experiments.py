"""The scripted test engine: tests driven by device time, test files, replayed runs.

Headless and shared by the CLI (``kardan test``) and the GUI (the Tests dock).  The engine
talks only to a :class:`protocol.client.GimbalClient`: it sends setpoints, calls
``client.wait_ticks(n)`` and reads telemetry from listener events.  It never sleeps, so on
the lock-step simulator a test runs as fast as the CPU allows and the same seed gives the
same numbers.

What a test does is its kind's: one module per kind in :mod:`app.core.testkinds`
(``step``, ``stabilise``, ``sweep``, ``hold``), found through the registry; nothing here
branches on a kind's name.

Every test leaves two marks in the session file when a recorder is attached
(``test_start`` with the kind, the spec and where it starts; ``test_end`` with the
metrics), so :func:`analyse_session` can measure a recorded session again from its
replayed telemetry and reproduce the live metrics exactly.  A run that is cancelled or
stopped leaves ``test_cancelled`` (with the reason) instead of ``test_end``.  Analysis
quantises samples to the telemetry resolution (1e-4 rad) first, so any decoder of the
same frames gives the same numbers bit for bit.

Units: SI inside; :class:`TestResult.metrics` is in the user's units with the unit in
each key (``rise_time_s``, ``overshoot_pct``, ``steady_state_error_deg``, ``iae_deg_s``,
``residual_p2p_deg``, ``residual_peak_deg``, ``attenuation_db``).
"""

from __future__ import annotations

import math
import threading
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.core.jobs import CancelToken, JobCancelled
from app.core.testkinds import (
    DEG,
    TICK_S,
    TestDefinitionError,
    TestResult,
    TestSpec,
    axis_index,
    check_limits,
    get_kind,
    kind_names,
    ticks,
)
from app.core.testkinds.stabilise import analyse_stabilise, at_frequency, settle_time_s
from app.core.testkinds.step import KEEPALIVE_TICKS, LOOPS, analyse_step
from app.core.testkinds.sweep import combine_sweep

__all__ = ["KEEPALIVE_TICKS", "LOOPS", "TICK_S", "Series", "TestDefinitionError", "TestEngine", "TestResult",
           "TestSpec", "analyse_series_with_marks", "analyse_stabilise", "analyse_step", "at_frequency",
           "axis_index", "check_limits", "combine_sweep", "load_run", "load_test_file", "measure_span",
           "metrics_text", "plot_result", "settle_time_s"]

KINDS = kind_names()
_DEG = DEG
Progress = Callable[[float, str], None]


# -- test files ------------------------------------------------------------------------------
_ANGLE_KEYS = {"amplitude_deg": 1.0 / DEG, "amplitude_deg_s": 1.0 / DEG, "amplitude_rad": 1.0,
               "amplitude_rad_s": 1.0}
_NUMBER_KEYS = ("duration_s", "pre_s", "settle_s", "freq_hz")
_TEXT_KEYS = ("kind", "axis", "loop", "name")


def _read_toml(path: Path) -> dict:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise TestDefinitionError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TestDefinitionError(f"{path}: not UTF-8 text (byte {exc.start}); save the test file as UTF-8") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TestDefinitionError(f"{path}: bad TOML: {exc}") from None


def _number(value: Any, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise TestDefinitionError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def spec_from_table(table: Any, where: str) -> TestSpec:
    """One ``[[test]]`` table -> :class:`TestSpec`, every key checked (errors name ``where`` and the key)."""
    if not isinstance(table, dict):
        raise TestDefinitionError(f"{where}: a [[test]] must be a table, got {table!r}")
    t = dict(table)
    for key in _TEXT_KEYS:
        if key in t and not isinstance(t[key], str):
            raise TestDefinitionError(f"{where}: {key} must be a string, got {t[key]!r}")
    if "kind" not in t:
        raise TestDefinitionError(f"{where}: kind is missing; use {', '.join(kind_names())}")
    kind = get_kind(t["kind"]) if t["kind"] in kind_names() else None
    if kind is None:
        raise TestDefinitionError(f"{where}: unknown test kind {t['kind']!r}; use {', '.join(kind_names())}")
    allowed = ((set(TestSpec.__dataclass_fields__) - {"params", "amplitude_rad"}) | set(_ANGLE_KEYS)
               | set(kind.param_keys))
    unknown = set(t) - allowed
    if unknown:
        raise TestDefinitionError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    for group in kind.required:
        if not any(k in t for k in group):
            raise TestDefinitionError(f"{where}: {group[0]} is missing (a {kind.name} test needs it)")
    amps = [k for k in _ANGLE_KEYS if k in t]
    if len(amps) > 1:
        raise TestDefinitionError(f"{where}: give one of {', '.join(amps)}")
    for key in amps:
        t["amplitude_rad"] = _number(t.pop(key), where, key) * _ANGLE_KEYS[key]
    for key in _NUMBER_KEYS:
        if key in t:
            t[key] = _number(t[key], where, key)
    if "freqs_hz" in t:
        if not isinstance(t["freqs_hz"], list):
            raise TestDefinitionError(f"{where}: freqs_hz must be a list of numbers")
        t["freqs_hz"] = tuple(_number(f, where, "freqs_hz") for f in t["freqs_hz"])
    params = {k: t.pop(k) for k in list(t) if k in kind.param_keys}
    try:
        spec = TestSpec(**t, params=params)
        kind.check_runnable(spec)
    except (TestDefinitionError, TypeError, ValueError) as exc:
        raise TestDefinitionError(f"{where}: {exc}") from None
    return spec


def load_test_file(path: str | Path) -> tuple[dict[str, Any], list[TestSpec]]:
    """Read a TOML test definition: ``[meta]`` and a sequence of ``[[test]]`` tables.

    Angles are given as ``amplitude_deg`` / ``amplitude_deg_s`` (converted) or
    ``amplitude_rad`` / ``amplitude_rad_s``; a kind's required keys have no default.

    Raises
    ------
    TestDefinitionError
        Unreadable or non-UTF-8 file, bad TOML or a bad test: one line naming the file,
        the test and the key.
    """
    path = Path(path)
    data = _read_toml(path)
    meta = data.get("meta", {})
    if not isinstance(meta, dict):
        raise TestDefinitionError(f"{path}: [meta] must be a table")
    tests = data.get("test", [])
    if not isinstance(tests, list) or not tests:
        raise TestDefinitionError(f"{path}: no [[test]] tables")
    specs = []
    for i, t in enumerate(tests, 1):
        label = t.get("name", t.get("kind", "?")) if isinstance(t, dict) else "?"
        specs.append(spec_from_table(t, f"{path.name} test {i} ({label})"))
    return meta, specs


# -- telemetry collection ---------------------------------------------------------------------
class Series:
    """Telemetry of a span as arrays (ticks unwrapped, values quantised to 1e-4).

    Attributes ``tick`` (n,), ``theta``, ``omega``, ``gyro``, ``att`` (n, 3) SI,
    ``theta_ref``, ``omega_ref`` (n, 3; NaN where no ``$R`` of that tick was seen),
    ``motor`` (n, 3 permille, or None when not given) and ``truth`` (n, 12: the simulator's
    true joint angles, joint rates, camera and base attitude of each tick, in
    :class:`protocol.types.TruthSample` order; NaN where none; None on hardware).
    """

    def __init__(self, tick, theta, omega, gyro, att, theta_ref, omega_ref, motor=None, truth=None):
        q = _quantise
        self.tick = np.asarray(tick, np.int64)
        self.theta, self.omega, self.gyro, self.att = q(theta), q(omega), q(gyro), q(att)
        self.theta_ref, self.omega_ref = q(theta_ref), q(omega_ref)
        self.motor = None if motor is None else np.asarray(motor, float).reshape(-1, 3)
        truth = None if truth is None else q(truth).reshape(-1, 12)
        self.truth = truth if truth is not None and np.isfinite(truth).any() else None

    def true(self, what: str) -> np.ndarray | None:
        """True ``theta``, ``omega``, ``camera`` or ``base`` (n, 3), or None without truth."""
        if self.truth is None:
            return None
        j = ("theta", "omega", "camera", "base").index(what) * 3
        return self.truth[:, j:j + 3]

    def __len__(self) -> int:
        return int(self.tick.size)

    def window(self, tick_from: int, tick_to: int) -> Series:
        sel = (self.tick >= tick_from) & (self.tick <= tick_to)
        return Series(self.tick[sel], self.theta[sel], self.omega[sel], self.gyro[sel], self.att[sel],
                      self.theta_ref[sel], self.omega_ref[sel], None if self.motor is None else self.motor[sel],
                      None if self.truth is None else self.truth[sel])

    @classmethod
    def from_samples(cls, telemetry: list, references: list, truth: list | None = None) -> Series:
        """From :class:`protocol.types.TelemetrySample` / ``ReferenceSample`` / ``TruthSample``
        lists (same tick joins)."""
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
        true = None
        if truth:
            by = {x.tick: x for x in truth}
            nan12 = (math.nan,) * 12
            true = np.array([(*by[k].theta_rad, *by[k].omega_rad_s, *by[k].camera_attitude_rad,
                              *by[k].base_attitude_rad) if k in by else nan12 for k in ticks], float).reshape(-1, 12)
        return cls(ticks, arr("theta_rad"), arr("omega_rad_s"), arr("gyro_rad_s"), arr("attitude_rad"),
                   tref, oref, arr("motor_permille"), true)

    @classmethod
    def from_telemetry(cls, telem, truth: np.ndarray | None = None) -> Series:
        """From :class:`app.core.recording.Telemetry` (vectorised session decode); ``truth``
        (n, 12) aligned to its rows (:func:`session_truth`), else the telemetry's own, if any."""
        c = telem.columns

        def trio(q, u):
            return np.column_stack([c[f"{q}_{a}_{u}"] for a in ("yaw", "roll", "pitch")])

        return cls(c["tick"], trio("theta", "rad"), trio("omega", "rad_s"), trio("gyro", "rad_s"),
                   trio("att", "rad"), trio("theta_ref", "rad"), trio("omega_ref", "rad_s"), trio("motor", "permille"),
                   truth if truth is not None else getattr(telem, "truth", None))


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
        self.truth: list = []  # the simulator's TruthSample of each tick, when it sends them
        self.lock = threading.Lock()

    def __call__(self, event: str, payload: Any) -> None:
        if event == "telemetry":
            self.telemetry.append(payload)
        elif event == "reference":
            self.references.append(payload)
        elif event == "truth":
            self.truth.append(payload)

    def series(self, tick_from: int | None = None) -> Series:
        tel = list(self.telemetry)
        ref = list(self.references)
        tru = list(self.truth)
        if tick_from is not None:
            # ticks rise (a replay seek aside): walk back from the newest instead of scanning all
            tel = tel[_first_at_or_after(tel, tick_from):]
            ref = ref[_first_at_or_after(ref, tick_from):]
            tru = tru[_first_at_or_after(tru, tick_from):]
        return Series.from_samples(tel, ref, tru)

    def latest(self):
        return self.telemetry[-1] if self.telemetry else None



# -- the engine ------------------------------------------------------------------------------
class TestEngine:
    """Runs tests on a client by device time.

    Parameters
    ----------
    client
        Any :class:`protocol.client.GimbalClient` (lock-step sim, hardware, ...), or the
        guarded client a job of :class:`app.core.jobs.JobLane` gets.
    recorder
        Optional :class:`app.core.recording.SessionRecorder`: test marks go into it.
    progress
        Optional ``callback(fraction 0..1, label)`` called every few ticks (CLI bar, GUI).
    telemetry_rate_hz
        Telemetry rate set before the first test (100 = every tick).
    token
        Optional :class:`app.core.jobs.CancelToken`: checked between slices of device time;
        once cancelled the running test ends with a ``test_cancelled`` mark and
        :meth:`run_all` returns the results so far plus that test, marked cancelled.

    The engine itself blocks its caller while tests run; to keep a caller free, run it as
    a job (:func:`app.core.testrun.start_test_run`, ``Session.start_job``).
    """

    __test__ = False  # not a pytest test class

    def __init__(self, client, *, recorder=None, progress: Progress | None = None,
                 telemetry_rate_hz: int = 100, token: CancelToken | None = None) -> None:
        self.client = client
        self.recorder = recorder
        self.progress = progress
        self.telemetry_rate_hz = telemetry_rate_hz
        self.token = token if token is not None else getattr(client, "token", None)
        # a link may bring its own collector (the direct link: no sample objects per tick)
        make_collector = getattr(client, "series_collector", None)
        self.collector = make_collector() if make_collector is not None else _Collector()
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

    # -- what a test kind uses -----------------------------------------------------------------
    def wait(self, n: int, keepalive: Callable[[], None] | None = None) -> int:
        """Advance ``n`` device ticks in slices (progress, JVEL keepalive, cancel); return the last tick."""
        tick = self.client.last_tick or 0
        left = int(n)
        while left > 0:
            if self.token is not None:
                self.token.check()
            step = min(left, KEEPALIVE_TICKS if keepalive else 50)
            tick = self.client.wait_ticks(step)
            left -= step
            self._done_ticks += step
            if keepalive and left > 0:
                keepalive()
            if self.progress:
                self.progress(min(1.0, self._done_ticks / self._total_ticks), self._label)
        if self.token is not None:
            self.token.check()
        return tick

    _wait = wait

    def now(self) -> int:
        """Current tick with all telemetry up to it delivered."""
        return self.client.wait_ticks(0) if self.client.last_tick is not None else self.client.wait_ticks(1)

    def series(self, tick_from: int | None = None) -> Series:
        """Telemetry collected since ``tick_from``."""
        return self.collector.series(tick_from)

    def note(self, text: str) -> None:
        """A note for the user (printed by the CLI, shown by the window)."""
        self.notes.append(text)
        if self.progress:
            self.progress(self._done_ticks / self._total_ticks, text)

    def mark(self, type_: str, spec: TestSpec, **fields) -> None:
        """A mark in the recording, carrying the test's kind, name and spec."""
        if self.recorder is not None:
            self.recorder.write_event(type_, kind=spec.kind, name=spec.name, spec=spec.as_dict(), **fields)

    # -- public ----------------------------------------------------------------------------
    def run(self, spec: TestSpec) -> TestResult:
        """Run one test (see its kind's module)."""
        return self.run_all([spec])[0]

    def run_all(self, specs: list[TestSpec]) -> list[TestResult]:
        """Run tests in order; progress covers them all.  A cancel ends the run after the
        test it interrupts (its result has ``cancelled`` set and no metrics)."""
        for spec in specs:
            spec.test_kind.check_runnable(spec)
        self._prepare()
        self._total_ticks = max(1, sum(s.device_ticks() for s in specs))
        self._done_ticks = 0
        results = []
        for spec in specs:
            self._label = spec.name
            try:
                results.append(spec.test_kind.run(self, spec))
            except JobCancelled as exc:
                tick = self.client.last_tick
                self.mark("test_cancelled", spec, reason=exc.reason, tick=tick)
                results.append(TestResult(spec, {}, [f"cancelled: {exc.reason}"], cancelled=exc.reason,
                                          ticks=(tick or 0, tick or 0)))
                break
        if self.progress:
            if results and results[-1].cancelled is not None:
                self.progress(self._done_ticks / self._total_ticks, f"cancelled: {results[-1].cancelled}")
            else:
                self.progress(1.0, "done")
        return results


# -- replayed sessions ------------------------------------------------------------------------
def mark_kind(start: dict) -> str:
    """Kind of a ``test_start`` mark (older recordings carry none: told by their fields)."""
    if "kind" in start and start.get("kind") in kind_names() and start["kind"] != "sweep":
        return start["kind"]
    return "step" if "tick_step" in start else "stabilise"


def analyse_series_with_marks(series: Series, events: list[dict]) -> list[tuple[dict, TestResult]]:
    """Re-measure every test recorded in ``events`` on ``series``.

    Pairs each ``test_start`` mark with the next ``test_end`` of the same name; a test the
    session ended in (a crash) or that was cancelled has no end and is skipped.  Returns
    ``(live, result)`` pairs: the JSON metrics stored at the end mark and the result
    measured again by the mark's kind.
    """
    out: list[tuple[dict, TestResult]] = []
    open_start: dict | None = None
    for ev in events:
        kind = ev.get("type")
        if kind == "test_start":
            open_start = ev
            continue
        if kind == "test_cancelled":
            open_start = None
            continue
        if kind != "test_end" or open_start is None:
            continue
        start, open_start = open_start, None
        result = get_kind(mark_kind(start)).analyse(series, start, ev)
        if result is not None:
            out.append((ev.get("metrics", {}), result))
    return out


def analyse_session(*args, **kwargs):
    """See :func:`app.core.replay.analyse_session`."""
    from app.core.replay import analyse_session as run

    return run(*args, **kwargs)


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


def plot_result(result: TestResult, path: str | Path) -> Path | None:
    """PNG of the result as its kind draws it (step: response vs reference; stabilise: camera
    vs base; sweep: Bode plot), metrics annotated; None when the kind has nothing to plot.
    matplotlib Agg, no display."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    path = Path(path)
    fig = Figure(figsize=(9, 5), dpi=100)
    if not result.spec.test_kind.plot(result, fig):
        return None
    if len(fig.axes) == 1:  # one time-series panel: legend, grid, metrics in the margin
        ax = fig.axes[0]
        ax.grid(True)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="lower right")
        ax.set_title(result.spec.name)
        ax.text(1.01, 1.0, metrics_text(result), transform=ax.transAxes, va="top", fontsize=8, family="monospace")
        fig.subplots_adjust(right=0.68)
    fig.savefig(path)
    return path


# -- measuring any span (replay window) and loading recorded runs ------------------------------
def span_modes() -> list[tuple[str, str, str]]:
    """``(label, kind, loop)`` of every span measurement the kinds offer (replay window)."""
    return [(label, k.name, loop) for k in _all_kinds() for label, loop in k.span_modes]


def _all_kinds():
    from app.core.testkinds import all_kinds

    return all_kinds()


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
        An empty span, a kind that cannot measure spans, or a step span whose reference
        does not change.
    """
    if len(series) == 0:
        raise ValueError("no telemetry to measure")
    k0 = int(series.tick[0])
    tick_from, tick_to = k0 + ticks(t_from_s), k0 + ticks(t_to_s)
    if tick_to - tick_from < 3:
        raise ValueError("the span is shorter than 3 samples")
    if len(series.window(tick_from, tick_to)) < 3:
        raise ValueError("no telemetry in that span")
    try:
        test_kind = get_kind(kind)
    except TestDefinitionError as exc:
        raise ValueError(str(exc)) from None
    if not test_kind.span_modes:
        raise ValueError(f"cannot measure a {kind!r} span; use "
                         + " or ".join(dict.fromkeys(k for _l, k, _p in span_modes())))
    return test_kind.measure_span(series, tick_from, tick_to, axis=axis, loop=loop, freq_hz=freq_hz)


def load_run(session_path: str | Path) -> list[TestResult]:
    """The tests recorded in a session, measured again from its frames (fast vectorised decode).

    Gives the same numbers as the live run (see :func:`analyse_series_with_marks`) plus the
    series to plot, e.g. for an A/B overlay of two runs.
    """
    from app.core.recording import decode_telemetry, open_session

    session = open_session(session_path)
    telem = decode_telemetry(session)
    series = Series.from_telemetry(telem, truth=session_truth(session, telem.columns["tick"]))
    return [r for _live, r in analyse_series_with_marks(series, session.events())]


def session_truth(session, ticks: np.ndarray) -> np.ndarray | None:
    """The simulator's ``$TRUTH`` of a UART session aligned to ``ticks`` ((n, 12), NaN where
    none), or None when the session has none (hardware, MAVLink)."""
    from app.core.kdlog import KIND_RX
    from app.core.session_telemetry import session_protocol
    from protocol.uart.decode import FrameIndex, decode_frames

    if session_protocol(session, strict=False) != "uart":
        return None
    rx = np.nonzero(session.kind == KIND_RX)[0]
    dec = decode_frames(FrameIndex(session.raw, session.offset[rx], session.length[rx], session.t_s[rx]))
    truth = np.asarray(dec.truth, float)
    if truth.size == 0 or not np.isfinite(truth).any():
        return None
    order = np.argsort(dec.tick, kind="stable")
    known, rows = np.asarray(dec.tick)[order], truth[order]
    ticks = np.asarray(ticks, np.int64)
    at = np.clip(np.searchsorted(known, ticks), 0, known.size - 1)
    out = np.full((ticks.size, rows.shape[1]), np.nan)
    hit = known[at] == ticks
    out[hit] = rows[at[hit]]
    return out
