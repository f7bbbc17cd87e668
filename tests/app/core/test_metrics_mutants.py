"""Metrics behaviour that mutation testing (scripts/mutation.py, target ``metrics``) found
untested.  Expected values are computed here from the definitions in docs/test-metrics.md."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core import metrics as m


def test_undo_ema_recovers_the_input_of_the_encoder_filter():
    rng = np.random.default_rng(15)
    x = rng.normal(size=(50, 3))
    w = 0.25
    y = np.empty_like(x)
    y[0] = x[0]
    for k in range(1, len(x)):
        y[k] = (1 - w) * y[k - 1] + w * x[k]
    assert m.undo_ema(y, w) == pytest.approx(x)


def test_sine_fit_without_trend_reports_no_trend():
    t = np.arange(0.0, 2.0, 0.01)
    y = 0.3 * np.sin(2 * math.pi * 2.0 * t + 0.4) + 0.1
    fit = m.fit_sine(t, y, 2.0, trend=False)
    assert fit.trend_per_s == 0.0
    assert (fit.amplitude, fit.phase_rad, fit.offset) == pytest.approx((0.3, 0.4, 0.1))
    assert fit.rms_residual == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("base_phase,camera_phase", [(-2.5, 2.5), (2.5, -2.5), (0.2, 0.5)])
def test_stabilise_metrics_phase_is_wrapped_to_plus_minus_pi(base_phase, camera_phase):
    t = np.arange(0.0, 2.0, 0.01)
    f = 2.0
    base = 0.2 * np.sin(2 * math.pi * f * t + base_phase)
    camera = 0.01 * np.sin(2 * math.pi * f * t + camera_phase)
    r = m.stabilise_metrics(t, base, camera, f)
    lead = camera_phase - base_phase
    wrapped = math.atan2(math.sin(lead), math.cos(lead))
    assert r.phase_rad == pytest.approx(wrapped)
    assert -math.pi <= r.phase_rad <= math.pi
    assert r.freq_hz == f
    assert r.attenuation_db == pytest.approx(20 * math.log10(20.0))


def test_stabilise_residual_is_measured_from_the_held_attitude():
    t = np.arange(0.0, 1.0, 0.01)
    base = 0.2 * np.sin(2 * math.pi * 1.0 * t)
    camera = 0.5 + 0.01 * np.sin(2 * math.pi * 1.0 * t)
    r = m.stabilise_metrics(t, base, camera, 1.0, camera_ref=0.5)
    assert r.residual_peak == pytest.approx(0.01, rel=1e-3)
    assert r.residual_rms == pytest.approx(0.01 / math.sqrt(2), rel=1e-3)


def test_step_metrics_of_a_ramp_interpolate_exactly():
    t = np.arange(0.0, 2.0 + 1e-9, 0.03)
    y = np.clip(t, 0.0, 1.0)          # reaches exactly 1.0 and stays: final value 1.0
    s = m.step_metrics(t, y, 1.0)
    assert s.final_value == 1.0
    assert s.rise_time_s == pytest.approx(0.8)      # 0.1 -> 0.9, between samples
    assert s.settling_time_s == pytest.approx(0.98)  # |r - 1| <= 2 % from t = 0.98
    assert s.overshoot_pct == 0.0 and s.peak_value == 1.0


def test_step_metrics_peak_and_overshoot_and_an_early_start():
    t = np.arange(0.0, 1.0, 0.01)
    y = np.where(t < 0.2, 0.5, 1.0)   # already half-way at the first sample
    y[30] = 1.25                       # one sample 25 % beyond the final value
    s = m.step_metrics(t, y, 1.0, y0=0.0)
    assert s.peak_value == 1.25 and s.overshoot_pct == pytest.approx(25.0)
    # 10 % is crossed at the first sample (t = 0), 90 % between 0.19 and 0.20
    assert s.rise_time_s == pytest.approx(0.19 + 0.8 * 0.01)


def test_residual_oscillation_definitions():
    t = np.arange(0.0, 1.0, 0.001)
    r = m.residual_oscillation(t, 0.01 * np.sin(2 * math.pi * 7.3 * t))
    assert r.freq_hz == pytest.approx(7.3, abs=0.2)   # zero-padded FFT: finer than the 1 Hz bins
    assert r.limit_cycle
    one = m.residual_oscillation(t, np.cos(2 * math.pi * t), resolution=0.1)
    assert one.crossings == 2 and one.limit_cycle     # two mean crossings are enough
    four = m.residual_oscillation(t[:4], np.array([0.0, 1.0, 0.0, 1.0]))
    assert four.p2p == 1.0                            # four samples are enough for a verdict
    ramp = m.residual_oscillation(t, 3.0 * t)
    assert ramp.p2p == pytest.approx(3.0 * t[-1])     # no detrend unless asked
    assert m.residual_oscillation(t, 3.0 * t, detrend=True).p2p == pytest.approx(0.0, abs=1e-9)


def test_short_records_and_a_step_away_from_the_target():
    assert not m.residual_oscillation(np.arange(3.0), np.array([0.0, 1.0, 0.0])).limit_cycle
    t = np.arange(3.0)
    s = m.step_metrics(t, np.array([0.0, 0.5, 1.0]), 1.0)      # three samples are enough
    assert s.final_value == 1.0
    away = m.step_metrics(np.arange(10.0), -np.arange(10.0), 1.0)  # it moved the wrong way
    assert math.isnan(away.rise_time_s) and math.isnan(away.overshoot_pct)
    with pytest.raises(ValueError, match="^t_s and y must be 1-D arrays of the same length$"):
        m.step_metrics(np.arange(5.0), np.arange(4.0), 1.0)
    # the final value is the mean of the last 10 %: one sample of ten
    assert m.step_metrics(np.arange(10.0), np.r_[np.zeros(9), 1.0] + np.r_[0, np.ones(8) * 0.5, 0], 1.0
                          ).final_value == 1.0
