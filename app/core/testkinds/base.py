"""The test-kind interface, its registry and the values every kind shares.

A test kind (``step``, ``stabilise``, ...) is one module in this package holding one
:class:`TestKind` subclass, registered with :func:`register`.  Everything else (the test
file loader, :class:`app.core.experiments.TestEngine`, replay analysis, PNG plots, the
CLI table, the window's Runs and Replay panels) asks the registry instead of branching
on the kind's name.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from protocol.types import AXES, TICK_S

DEG = 180.0 / math.pi


class TestDefinitionError(ValueError):
    """A test file or test parameter that cannot be run (names the file, test and key)."""

    __test__ = False  # not a pytest test class


def axis_index(axis: str) -> int:
    """Index 0..2 of ``yaw``/``roll``/``pitch`` (any case)."""
    name = str(axis).upper()
    if name not in AXES:
        raise TestDefinitionError(f"unknown axis {axis!r}; use yaw, roll or pitch")
    return AXES.index(name)


def ticks(t_s: float) -> int:
    """Device ticks (100 Hz) in ``t_s`` seconds, rounded."""
    return int(round(t_s / TICK_S))


# -- specs and results ------------------------------------------------------------------------
@dataclass
class TestSpec:
    """One test.  Angles in rad, rates in rad/s; ``amplitude_rad`` is signed.

    ``kind`` names a registered :class:`TestKind`, which validates the rest.  Common
    fields: ``axis``, ``amplitude_rad``, ``duration_s``, ``pre_s`` of hold before the
    test, ``name``, ``limits``.  step: ``loop`` pos|vel|att.  stabilise: ``freq_hz``,
    ``settle_s``.  sweep: ``freqs_hz``.  ``params`` holds the keys a kind declares in
    :attr:`TestKind.param_keys` (kinds added later keep their own settings there).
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
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        kind = get_kind(self.kind)
        axis_index(self.axis)
        self.axis = str(self.axis).lower()
        self.loop = str(self.loop).lower()
        if not math.isfinite(self.amplitude_rad):
            raise TestDefinitionError("amplitude must be a finite number")
        for d in ("duration_s", "pre_s", "settle_s"):
            if not 0 <= getattr(self, d) <= 600:
                raise TestDefinitionError(f"{d} must be within 0..600 s")
        self.params = {**kind.param_keys, **dict(self.params or {})}
        kind.validate(self)
        if not self.name:
            self.name = kind.default_name(self)
        self.limits = parse_limits(self.limits, self.name)

    @property
    def test_kind(self) -> TestKind:
        return get_kind(self.kind)

    def default_name(self) -> str:
        return self.test_kind.default_name(self)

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
        return self.test_kind.device_ticks(self)


def parse_limits(limits: dict, where: str) -> dict[str, dict[str, float]]:
    """Limits as ``{key: {"max"|"min"|"abs_max": float}}``; a bare number means max."""
    out: dict[str, dict[str, float]] = {}
    if not isinstance(limits, dict):
        raise TestDefinitionError(f"{where}: limits must be a table of metric = limit")
    for key, lim in limits.items():
        if isinstance(lim, (int, float)) and not isinstance(lim, bool):
            lim = {"max": float(lim)}
        if not isinstance(lim, dict) or not lim or set(lim) - {"max", "min", "abs_max"}:
            raise TestDefinitionError(f"{where}: limit {key!r} must be a number or a table of max/min/abs_max")
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
               for v in lim.values()):
            raise TestDefinitionError(f"{where}: limit {key!r} values must be finite numbers")
        out[str(key)] = {k: float(v) for k, v in lim.items()}
    return out


def check_limits(metrics: dict[str, Any], limits: dict[str, dict[str, float]]) -> list[str]:
    """Failed limits as one-line texts (empty when everything passes).  NaN fails any limit;
    a boolean metric (``limit_cycle``) counts as 0/1 (``max = 0`` forbids it)."""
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


@dataclass
class TestResult:
    """Outcome of one test: metrics in user units, limit verdict and the series to plot.

    ``series`` holds numpy arrays: ``t_s`` (from the step / window start), ``y`` and
    ``ref`` (step: response and reference; stabilise: camera and base angle), in deg or
    deg/s.  ``rows`` is the sweep table.  ``cancelled`` is set when the run was cancelled
    or stopped before the test ended (no metrics then).
    """

    __test__ = False  # not a pytest test class

    spec: TestSpec
    metrics: dict[str, Any]
    failures: list[str]
    series: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    rows: list[dict[str, float]] = field(default_factory=list)
    ticks: tuple[int, int] = (0, 0)
    cancelled: str | None = None

    @property
    def passed(self) -> bool:
        return not self.failures and self.cancelled is None

    def as_json(self) -> dict[str, Any]:
        """A JSON-ready dict: ``name``, ``kind``, metrics at top level, ``passed``, ``failures``."""
        out: dict[str, Any] = {"name": self.spec.name, "kind": self.spec.kind, "axis": self.spec.axis}
        out.update(self.spec.test_kind.json_fields(self.spec))
        out.update({k: json_num(v) for k, v in self.metrics.items()})
        if self.rows:
            out["rows"] = [{k: json_num(v) for k, v in r.items()} for r in self.rows]
        out["passed"] = self.passed
        out["failures"] = list(self.failures)
        out["limits"] = self.spec.limits
        if self.cancelled is not None:
            out["cancelled"] = self.cancelled
        return out


def json_num(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None  # JSON has no NaN/inf; null means "not reached"
    return v


# -- the interface --------------------------------------------------------------------------------
class TestKind:
    """One kind of scripted test.  Subclass, set :attr:`name`, override what applies, and
    call :func:`register` on an instance in the module.

    ``engine`` below is the running :class:`app.core.experiments.TestEngine`; a kind uses
    only its small public surface: ``client``, ``wait(n, keepalive=None)`` (device ticks,
    cancellable), ``now()``, ``mark(type, spec, **fields)``, ``series(tick_from)``,
    ``note(text)``.
    """

    __test__ = False  # not a pytest test class

    #: the ``kind = "..."`` of a test file
    name: str = ""
    #: one line for ``--help`` texts and docs
    summary: str = ""
    #: extra test-file keys of this kind and their defaults (stored in ``TestSpec.params``)
    param_keys: dict[str, Any] = {}
    #: keys a test file must give (no silent default for what decides the test)
    required: tuple[tuple[str, ...], ...] = ()
    #: metrics the CLI table shows for this kind, in order
    summary_keys: tuple[str, ...] = ()
    #: whether :meth:`overlay` gives traces (the Runs panel lists the kind's tests for A/B)
    overlays: bool = False
    #: the replay window's "measure a span" choices: ``(label, loop)``
    span_modes: tuple[tuple[str, str], ...] = ()
    #: whether the analysis reads the simulator's truth (``Series.truth``); a batch run
    #: (``kardan robust``) sends ``$TRUTH`` only during the tests of such kinds
    uses_truth: bool = False

    def validate(self, spec: TestSpec) -> None:
        """Raise :class:`TestDefinitionError` (one line, the key named) for a spec this kind cannot run."""

    def check_runnable(self, spec: TestSpec) -> None:
        """Checks beyond :meth:`validate` for a spec about to be run (a measured span skips them)."""

    def default_name(self, spec: TestSpec) -> str:
        return f"{self.name} {spec.axis}"

    def json_fields(self, spec: TestSpec) -> dict[str, Any]:
        """Spec fields repeated in the metrics JSON beside name, kind and axis."""
        return {}

    def device_ticks(self, spec: TestSpec) -> int:
        return ticks(spec.pre_s) + ticks(spec.duration_s)

    def run(self, engine, spec: TestSpec) -> TestResult:
        raise NotImplementedError

    def analyse(self, series, start: dict, end: dict) -> TestResult | None:
        """Measure again from a recorded ``test_start``/``test_end`` mark pair (None: nothing to measure)."""
        return None

    def measure_span(self, series, tick_from: int, tick_to: int, *, axis: str, loop: str,
                     freq_hz: float | None) -> TestResult:
        raise ValueError(f"cannot measure a {self.name!r} span")

    def plot(self, result: TestResult, fig) -> bool:
        """Draw the result on a matplotlib ``Figure``; False when there is nothing to plot."""
        return False

    def overlay(self, result: TestResult) -> list[tuple[str, np.ndarray, np.ndarray, bool]]:
        """Traces for the A/B overlay: ``(label, t_s, y, dashed)``; empty when not overlaid."""
        return []

    def report_lines(self, result: TestResult) -> list[str]:
        """Extra lines under the test's row in the CLI table (e.g. a sweep's rows)."""
        return []


_REGISTRY: dict[str, TestKind] = {}


def register(kind: TestKind) -> TestKind:
    """Add a kind to the registry (its :attr:`TestKind.name` is the key)."""
    if not kind.name:
        raise ValueError("a test kind needs a name")
    _REGISTRY[kind.name] = kind
    return kind


def get_kind(name: str) -> TestKind:
    """The registered kind ``name``; :class:`TestDefinitionError` listing the known ones if none."""
    try:
        return _REGISTRY[str(name)]
    except (KeyError, TypeError):
        raise TestDefinitionError(f"unknown test kind {name!r}; use {', '.join(kind_names())}") from None


def kind_names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def all_kinds() -> tuple[TestKind, ...]:
    return tuple(_REGISTRY.values())
