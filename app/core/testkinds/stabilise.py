"""``stabilise``: camera held level in ``ATT`` against a base sine about one axis.

The base moves by ``client.sim_base`` on the simulator; on hardware the operator moves it
by hand (a note says so).  After ``settle_s`` (at least 1.5 periods: the simulator ramps
the sine in over one period) a whole number of periods is measured.  The base motion is
computed from the IMU attitude and the encoders
(:func:`app.core.metrics.base_attitude_from_imu`), so no second IMU is used.
"""

from __future__ import annotations

import math

import numpy as np

from app.core import metrics as M
from app.core.testkinds.base import (
    DEG,
    TICK_S,
    TestDefinitionError,
    TestKind,
    TestResult,
    TestSpec,
    axis_index,
    check_limits,
    register,
    ticks,
)
from protocol.errors import Unsupported
from protocol.types import AXES

MAX_FREQ_HZ = 10.0
#: default weight of the new sample in the device's encoder-angle EMA (seed (3.7): a = 1/2;
#: the telemetry's joint angle is that filter's output).  A test's ``theta_ema`` overrides it
#: (1.0: the device sends the unfiltered angle, nothing to undo).
THETA_EMA_WEIGHT = 0.5


def settle_time_s(settle_s: float, freq_hz: float) -> float:
    """Wait before measuring a base sine: ``settle_s``, but at least 1.5 periods, because the
    simulator ramps the sine in over one period and the loop needs a moment after that."""
    return max(settle_s, 1.5 / freq_hz)


def whole_periods(duration_s: float, freq_hz: float) -> float:
    return math.ceil(duration_s * freq_hz - 1e-9) / freq_hz


def sine_ticks(spec: TestSpec, freq_hz: float) -> int:
    """Ticks of one base-sine measurement: hold, settle, whole periods."""
    return (ticks(spec.pre_s) + ticks(settle_time_s(spec.settle_s, freq_hz))
            + ticks(whole_periods(spec.duration_s, freq_hz)))


def check_base_amplitude(spec: TestSpec) -> None:
    if not 0 < abs(spec.amplitude_rad) <= 1.0:
        raise TestDefinitionError("base amplitude must be within 0..1 rad (57 deg)")
    ema = spec.params.get("theta_ema", THETA_EMA_WEIGHT)
    if isinstance(ema, bool) or not isinstance(ema, (int, float)) or not 0 < ema <= 1:
        raise TestDefinitionError(f"theta_ema must be a number within 0 < w <= 1, got {ema!r}")


def at_frequency(spec: TestSpec, freq_hz: float) -> TestSpec:
    """The stabilise test at one frequency: the spec itself, or one point of a sweep
    (named ``<sweep> <f> Hz``, no limits of its own: the sweep's apply to the whole)."""
    single = spec.kind == "stabilise"
    return TestSpec(kind="stabilise", axis=spec.axis, amplitude_rad=spec.amplitude_rad, freq_hz=freq_hz,
                    duration_s=spec.duration_s, pre_s=spec.pre_s, settle_s=spec.settle_s,
                    name=spec.name if single else f"{spec.name} {freq_hz:g} Hz",
                    limits=spec.limits if single else {}, params=dict(spec.params))


def measured_base(series, w, tick_from: int, i: int, ema: float = THETA_EMA_WEIGHT) -> tuple[np.ndarray, bool]:
    """The base angle about axis ``i`` from IMU attitude and encoders over window ``w``,
    with the (3.7) filter on the encoder angle undone (its gain and its delay of about one
    sample), and whether that correction could be made (it needs every tick, one before
    the window too; otherwise the uncorrected base is returned)."""
    if ema >= 1.0:
        return M.base_attitude_from_imu(w.att, w.theta)[:, i], True
    ext = series.window(tick_from - 1, int(w.tick[-1]))
    if len(ext) == len(w) + 1 and np.all(np.diff(ext.tick) == 1):
        theta = M.undo_ema(ext.theta, ema)[1:]
        return M.base_attitude_from_imu(w.att, theta)[:, i], True
    return M.base_attitude_from_imu(w.att, w.theta)[:, i], False


def analyse_stabilise(series, spec: TestSpec, tick_from: int, tick_to: int, freq_hz: float,
                      camera_ref_rad: float = 0.0) -> TestResult:
    """Residual and attenuation of the camera against the base motion in ``[tick_from, tick_to]``:
    measured (IMU + encoders, as on hardware; the base corrected for the (3.7) filter) and,
    when the simulator's truth is in the series, true (``true_*`` keys)."""
    i = axis_index(spec.axis)
    w = series.window(tick_from, tick_to)
    if len(w) < 10:
        raise ValueError(f"{spec.name}: only {len(w)} telemetry samples in the measuring window")
    t = (w.tick - tick_from) * TICK_S
    base, corrected = measured_base(series, w, tick_from, i, float(spec.params.get("theta_ema", THETA_EMA_WEIGHT)))
    raw = M.base_attitude_from_imu(w.att, w.theta)[:, i]
    cam = w.att[:, i]
    sm = M.stabilise_metrics(t, base, cam, freq_hz, camera_ref=camera_ref_rad)
    metrics = {
        "freq_hz": freq_hz,
        "base_amplitude_deg": sm.base_amplitude * DEG,
        "base_amplitude_uncorrected_deg": M.fit_sine(t, raw, freq_hz).amplitude * DEG,
        "base_corrected": corrected,
        "camera_amplitude_deg": sm.camera_amplitude * DEG,
        "residual_peak_deg": sm.residual_peak * DEG,
        "residual_rms_deg": sm.residual_rms * DEG,
        "attenuation_db": sm.attenuation_db,
        "magnitude_db": sm.magnitude_db,
        "phase_deg": sm.phase_rad * DEG,
    }
    series_out = {"t_s": t, "y": cam * DEG, "ref": base * DEG}
    true_base, true_cam = w.true("base"), w.true("camera")
    if true_base is not None and np.isfinite(true_base[:, i]).all() and np.isfinite(true_cam[:, i]).all():
        st = M.stabilise_metrics(t, true_base[:, i], true_cam[:, i], freq_hz, camera_ref=camera_ref_rad)
        metrics.update({
            "true_base_amplitude_deg": st.base_amplitude * DEG,
            "true_camera_amplitude_deg": st.camera_amplitude * DEG,
            "true_residual_peak_deg": st.residual_peak * DEG,
            "true_residual_rms_deg": st.residual_rms * DEG,
            "true_attenuation_db": st.attenuation_db,
            "true_magnitude_db": st.magnitude_db,
            "true_phase_deg": st.phase_rad * DEG,
        })
        series_out.update({"true_y": true_cam[:, i] * DEG, "true_ref": true_base[:, i] * DEG})
    return TestResult(spec, metrics, check_limits(metrics, spec.limits), series_out,
                      ticks=(int(tick_from), int(tick_to)))


def stabilise_once(engine, spec: TestSpec, freq_hz: float) -> TestResult:
    """Run one base-sine measurement at ``freq_hz`` (a stabilise test, or one sweep point)."""
    client = engine.client
    axis = AXES[axis_index(spec.axis)]
    amp = abs(spec.amplitude_rad)
    one = at_frequency(spec, freq_hz)
    client.set_setpoint("ATT", (0.0, 0.0, 0.0))
    engine.wait(ticks(spec.pre_s))
    try:
        client.sim_base(axis, amp, freq_hz)
        moved = True
    except Unsupported:
        # Hardware: the operator shakes the base; the base motion is measured anyway.
        moved = False
        engine.note(f"{spec.name}: move the base about {axis.lower()} by hand at {freq_hz:g} Hz now")
    try:
        tick_from = engine.wait(ticks(settle_time_s(spec.settle_s, freq_hz)))  # all delivered
        engine.mark("test_start", one, tick_from=tick_from, freq_hz=freq_hz)
        tick_to = engine.wait(ticks(whole_periods(spec.duration_s, freq_hz)))
    finally:
        if moved:  # never leave the simulated base shaking, whatever happened (a cancel too)
            client.sim_base(axis, 0.0, freq_hz)
    result = analyse_stabilise(engine.series(tick_from - 10), one, tick_from, tick_to, freq_hz)
    engine.mark("test_end", one, metrics=result.as_json(), tick_to=tick_to)
    return result


def _dominant_freq_hz(t: np.ndarray, y: np.ndarray) -> float:
    y = y - np.mean(y)
    spec = np.abs(np.fft.rfft(y * np.hanning(y.size)))
    f = np.fft.rfftfreq(y.size, d=float(np.median(np.diff(t))) if t.size > 1 else TICK_S)
    spec[0] = 0.0
    return float(f[int(np.argmax(spec))])


class StabiliseKind(TestKind):
    name = "stabilise"
    summary = "camera held level against a base sine"
    required = (("amplitude_deg", "amplitude_rad"), ("freq_hz",))
    summary_keys = ("base_amplitude_deg", "residual_peak_deg", "attenuation_db", "phase_deg",
                    "true_base_amplitude_deg", "true_residual_peak_deg", "true_attenuation_db")
    overlays = True
    uses_truth = True  # true_* metrics (analyse_stabilise)
    span_modes = (("stabilise (base sine)", "pos"),)
    param_keys = {"theta_ema": THETA_EMA_WEIGHT}

    def validate(self, spec: TestSpec) -> None:
        check_base_amplitude(spec)
        if not 0 < spec.freq_hz <= MAX_FREQ_HZ:
            raise TestDefinitionError("disturbance frequency must be within 0..10 Hz")

    def default_name(self, spec: TestSpec) -> str:
        return f"stabilise {spec.axis} {abs(spec.amplitude_rad) * DEG:g} deg {spec.freq_hz:g} Hz"

    def device_ticks(self, spec: TestSpec) -> int:
        return sine_ticks(spec, spec.freq_hz)

    def run(self, engine, spec: TestSpec) -> TestResult:
        return stabilise_once(engine, spec, spec.freq_hz)

    def analyse(self, series, start: dict, end: dict) -> TestResult:
        freq = float(start["freq_hz"])
        spec = TestSpec.from_dict(start["spec"])
        one = at_frequency(spec, freq)  # marks written before test kinds carried the sweep's spec
        return analyse_stabilise(series, one, int(start["tick_from"]), int(end["tick_to"]), freq)

    def measure_span(self, series, tick_from, tick_to, *, axis, loop, freq_hz=None) -> TestResult:
        w = series.window(tick_from, tick_to)
        i = axis_index(axis)
        base = M.base_attitude_from_imu(w.att, w.theta)[:, i]
        f = freq_hz or _dominant_freq_hz((w.tick - tick_from) * TICK_S, base)
        if not f > 0:
            raise ValueError("no base motion found in that span")
        spec = TestSpec("stabilise", axis=axis, amplitude_rad=0.1, freq_hz=min(f, MAX_FREQ_HZ), name=f"span {axis}")
        return analyse_stabilise(series, spec, tick_from, tick_to, f)

    def plot(self, result: TestResult, fig) -> bool:
        s = result.series
        ax = fig.subplots()
        ax.plot(s["t_s"], s["ref"], "k-", lw=1, label="base (IMU + encoders)")
        ax.plot(s["t_s"], s["y"], "b-", lw=1.2, label="camera")
        ax.set_xlabel("time in measuring window [s]")
        ax.set_ylabel(f"{result.spec.axis} [deg]")
        return True

    def overlay(self, result: TestResult):
        s = result.series
        return [("camera", s["t_s"], s["y"], False), ("base", s["t_s"], s["ref"], True)]


STABILISE = register(StabiliseKind())
