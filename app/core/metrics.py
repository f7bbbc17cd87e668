"""Step and stabilisation metrics: pure functions of time series.

They take arrays, not clients, so the same code measures the simulator, a live gimbal,
a replay or an analytic curve (python-control's ``step_info`` takes "system or array"
for the same reason).  Definitions (see ``docs/test-metrics.md``):

* the **final value** ``y_final`` is the mean of the last 10 % of the record (robust to
  sensor noise, unlike the last sample);
* **rise time** 10-90 % and **settling time** 2 % are relative to the change
  ``y_final - y0``, with linear interpolation between samples so they are not
  quantised to the sample period;
* **overshoot** is the peak beyond ``y_final`` in % of ``y_final - y0``;
* **steady-state error** is ``target - y_final`` and **IAE** is the integral of
  ``|target - y|`` after the step (trapezoid rule), both in the signal's unit;
* the **residual oscillation** is what is left over the last second of a record: its
  peak-to-peak, its dominant frequency (zero-padded FFT of the mean-removed, Hann-windowed
  signal) and ``limit_cycle``: the peak-to-peak is above ``2 x resolution`` and the signal
  crosses its mean at least twice (it oscillates, it does not merely drift);
* the (3.7) encoder filter ``y[k] = (1 - w) y[k-1] + w x[k]`` is undone exactly by
  ``x[k] = (y[k] - (1 - w) y[k-1]) / w`` (:func:`undo_ema`), which needs consecutive samples;
* a **sine fit** is a linear least-squares fit of ``a sin + b cos + c + d t`` at the
  known frequency; attenuation is ``20 log10(A_base / A_camera)`` (positive = the
  camera moves less than the base).

Units: whatever the caller passes (rad, rad/s), seconds for time.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

# the Z-X-Y rotation lives once, in plant.kinematics; re-exported here for the analyses
from plant.kinematics import base_attitude_from_imu, rotation_zxy
from plant.kinematics import euler_zxy_from_rotation as euler_zxy_from_matrix

__all__ = [
    "SineFit",
    "StabiliseMetrics",
    "StepMetrics",
    "base_attitude_from_imu",
    "euler_zxy_from_matrix",
    "fit_sine",
    "rotation_zxy",
    "stabilise_metrics",
    "ResidualOscillation",
    "residual_oscillation",
    "undo_ema",
    "step_metrics",
]


@dataclass(frozen=True)
class StepMetrics:
    """Metrics of one step response, in the units of the signal (rad or rad/s) and s.

    ``nan`` marks a metric that the record does not reach (e.g. never 90 %).
    """

    rise_time_s: float
    overshoot_pct: float
    settling_time_s: float
    steady_state_error: float
    iae: float
    final_value: float
    peak_value: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class ResidualOscillation:
    """Oscillation left at the end of a record (signal units, Hz)."""

    p2p: float
    freq_hz: float
    limit_cycle: bool
    crossings: int


def residual_oscillation(t_s: np.ndarray, y: np.ndarray, *, window_s: float = 1.0,
                         resolution: float = 0.0, detrend: bool = False) -> ResidualOscillation:
    """Peak-to-peak, dominant frequency and limit-cycle verdict over the last ``window_s``.

    ``resolution`` is the sensor's step (an encoder count): a signal that toggles over up to
    two counts (one count and the sensor's noise) is at rest, not limit-cycling.  ``detrend`` removes a
    straight line first (a joint turning at a constant rate).  ``freq_hz`` is 0 when the
    window holds no oscillation (fewer than two mean crossings).
    """
    t = np.asarray(t_s, float)
    y = np.asarray(y, float)
    ok = np.isfinite(y)
    t, y = t[ok], y[ok]
    if t.size < 4:
        return ResidualOscillation(math.nan, math.nan, False, 0)
    sel = t >= t[-1] - window_s + 1e-9
    t, y = t[sel], y[sel]
    if detrend and t.size >= 2:
        y = y - np.polyval(np.polyfit(t - t[0], y, 1), t - t[0])
    p2p = float(np.max(y) - np.min(y))
    d = y - np.mean(y)
    sign = np.sign(d[np.abs(d) > 1e-12])
    crossings = int(np.count_nonzero(np.diff(sign))) if sign.size > 1 else 0
    freq = 0.0
    if crossings >= 2 and t.size >= 4:
        dt = float(np.median(np.diff(t)))
        n = max(1024, 1 << int(math.ceil(math.log2(t.size * 8))))
        spec = np.abs(np.fft.rfft(d * np.hanning(d.size), n))
        f = np.fft.rfftfreq(n, d=dt)
        spec[0] = 0.0
        freq = float(f[int(np.argmax(spec))])
    limit_cycle = bool(crossings >= 2 and p2p > 2.0 * resolution)
    return ResidualOscillation(p2p, freq, limit_cycle, crossings)


def undo_ema(y: np.ndarray, weight: float) -> np.ndarray:
    """The input of an EMA ``y[k] = (1 - weight) y[k-1] + weight x[k]`` from its output, along
    axis 0 (the first row is returned as it is: it has no predecessor)."""
    y = np.asarray(y, float)
    x = y.copy()
    x[1:] = (y[1:] - (1.0 - weight) * y[:-1]) / weight
    return x


@dataclass(frozen=True)
class SineFit:
    """``y ~ amplitude sin(2 pi f t + phase_rad) + offset + trend_per_s t``."""

    amplitude: float
    phase_rad: float
    offset: float
    trend_per_s: float
    rms_residual: float


@dataclass(frozen=True)
class StabiliseMetrics:
    """Residual camera motion against a sinusoidal base disturbance (signal units, s, dB)."""

    freq_hz: float
    base_amplitude: float
    camera_amplitude: float
    residual_peak: float
    residual_rms: float
    attenuation_db: float
    phase_rad: float           # camera sine phase minus base sine phase, wrapped to (-pi, pi]

    @property
    def magnitude_db(self) -> float:
        """Base-to-camera gain in dB (= -attenuation_db), the Bode magnitude."""
        return -self.attenuation_db


def _first_crossing(t: np.ndarray, r: np.ndarray, level: float) -> float:
    """Time where ``r`` first reaches ``level`` (``r`` rising), linearly interpolated; nan if never."""
    above = np.nonzero(r >= level)[0]
    if above.size == 0:
        return math.nan
    i = int(above[0])
    if i == 0:
        return float(t[0])
    r0, r1 = r[i - 1], r[i]
    frac = (level - r0) / (r1 - r0) if r1 != r0 else 1.0
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def step_metrics(
    t_s: np.ndarray,
    y: np.ndarray,
    target: float,
    *,
    y0: float | None = None,
    t_step_s: float | None = None,
    settling_band: float = 0.02,
    final_fraction: float = 0.1,
) -> StepMetrics:
    """Rise time, overshoot, settling time, steady-state error and IAE of a step response.

    Parameters
    ----------
    t_s, y
        The response, samples at or after the step (earlier samples are ignored).
    target
        The commanded final value (absolute, same unit as ``y``).
    y0
        The value before the step; default ``y[0]`` at ``t_step_s``.
    t_step_s
        When the step was commanded; default ``t_s[0]``.  Times are measured from it.
    settling_band
        Settling band as a fraction of the change (0.02 = 2 %).
    final_fraction
        Trailing fraction of the record averaged into the final value.

    Raises
    ------
    ValueError
        Fewer than 3 samples, mismatched lengths, or a zero-size step.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.ndim != 1:
        raise ValueError("t_s and y must be 1-D arrays of the same length")
    t_step = float(t[0]) if t_step_s is None else float(t_step_s)
    keep = t >= t_step
    t, y = t[keep], y[keep]
    if t.size < 3:
        raise ValueError("a step response needs at least 3 samples after the step")
    start = float(y[0]) if y0 is None else float(y0)
    if target == start:
        raise ValueError("zero-size step: target equals the initial value")
    n_final = max(1, int(round(final_fraction * t.size)))
    y_final = float(np.mean(y[-n_final:]))
    change = y_final - start
    # Normalise so the response rises from 0 towards 1 whatever the sign of the step.
    # A response that never moved towards the target has no meaningful normalisation.
    if change == 0.0 or np.sign(change) != np.sign(target - start):
        rise = settle = overshoot = math.nan
        r = None
    else:
        r = (y - start) / change
        t10 = _first_crossing(t, r, 0.1)
        t90 = _first_crossing(t, r, 0.9)
        rise = t90 - t10
        overshoot = max(0.0, float(np.max(r)) - 1.0) * 100.0
        outside = np.nonzero(np.abs(r - 1.0) > settling_band)[0]
        if outside.size == 0:
            settle = 0.0
        else:
            i = int(outside[-1])
            if i == t.size - 1:
                settle = math.nan  # still outside the band at the end of the record
            else:
                # Interpolate where |r - 1| falls back to the band between samples i, i+1.
                e0, e1 = abs(r[i] - 1.0), abs(r[i + 1] - 1.0)
                frac = (e0 - settling_band) / (e0 - e1) if e0 != e1 else 0.0
                settle = float(t[i] + frac * (t[i + 1] - t[i]) - t_step)
    err = np.abs(target - y)
    iae = float(np.sum(0.5 * (err[1:] + err[:-1]) * np.diff(t)))
    peak = float(y[np.argmax((y - start) * np.sign(target - start))])
    return StepMetrics(
        rise_time_s=float(rise),
        overshoot_pct=float(overshoot),
        settling_time_s=float(settle),
        steady_state_error=float(target - y_final),
        iae=iae,
        final_value=y_final,
        peak_value=peak,
    )


def fit_sine(t_s: np.ndarray, y: np.ndarray, freq_hz: float, *, trend: bool = True) -> SineFit:
    """Least-squares sine of known frequency (with offset and optional linear trend).

    The trend column absorbs slow drift of an attitude estimate, which would otherwise
    leak into the amplitude when the record is not a whole number of periods.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.size < 4:
        raise ValueError("a sine fit needs at least 4 samples of matching t and y")
    if not freq_hz > 0:
        raise ValueError("the sine frequency must be positive")
    w = 2.0 * math.pi * freq_hz
    tc = t - t.mean()  # centred time keeps the design matrix well conditioned
    cols = [np.sin(w * t), np.cos(w * t), np.ones_like(t)]
    if trend:
        cols.append(tc)
    a = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    s, c = float(coef[0]), float(coef[1])
    resid = y - a @ coef
    return SineFit(
        amplitude=math.hypot(s, c),
        phase_rad=math.atan2(c, s),
        offset=float(coef[2]),
        trend_per_s=float(coef[3]) if trend else 0.0,
        rms_residual=float(np.sqrt(np.mean(resid**2))),
    )


def _wrap_pi(x: float) -> float:
    return float(math.pi - (math.pi - x) % (2.0 * math.pi))


def stabilise_metrics(
    t_s: np.ndarray,
    base: np.ndarray,
    camera: np.ndarray,
    freq_hz: float,
    *,
    camera_ref: float = 0.0,
) -> StabiliseMetrics:
    """Residual and attenuation of the camera angle against a base sine at ``freq_hz``.

    Parameters
    ----------
    t_s
        Sample times (s) of a steady stretch (transients already cut off).
    base, camera
        Base and camera angle about the disturbed axis (same unit).
    camera_ref
        The camera attitude being held; the residual is ``camera - camera_ref``.
    """
    t = np.asarray(t_s, dtype=float)
    base = np.asarray(base, dtype=float)
    camera = np.asarray(camera, dtype=float)
    fb = fit_sine(t, base, freq_hz)
    fc = fit_sine(t, camera, freq_hz)
    resid = camera - camera_ref
    if fc.amplitude > 0 and fb.amplitude > 0:
        att = 20.0 * math.log10(fb.amplitude / fc.amplitude)
    else:
        att = math.inf if fb.amplitude > 0 else math.nan
    return StabiliseMetrics(
        freq_hz=float(freq_hz),
        base_amplitude=fb.amplitude,
        camera_amplitude=fc.amplitude,
        residual_peak=float(np.max(np.abs(resid))),
        residual_rms=float(np.sqrt(np.mean(resid**2))),
        attenuation_db=float(att),
        phase_rad=_wrap_pi(fc.phase_rad - fb.phase_rad),
    )
