"""Metrics edges that mutation testing (scripts/mutation.py, target ``metrics``, session 5)
found untested: first crossings that touch a level, settling after one or two samples, the
peak of a downward step, the residual window's edge, the limit-cycle threshold of exactly two
counts, oscillation verdicts of few crossings, zero amplitudes and the error texts.  Expected
values from the definitions in docs/test-metrics.md, computed here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core import metrics as m

COUNT = 2 * math.pi / 1024
T = np.round(np.arange(0.0, 1.0001, 0.01), 10)


def test_a_first_crossing_that_only_touches_the_level_is_found():
    t = np.array([0.0, 0.1, 0.2])
    assert m._first_crossing(t, np.array([0.0, 0.5, 0.5]), 0.5) == 0.1
    # exactly one sample above: interpolated, not "never"
    assert m._first_crossing(t, np.array([0.0, 0.2, 1.0]), 0.6) == pytest.approx(0.15)
    assert math.isnan(m._first_crossing(t, np.array([0.0, 0.2, 0.3]), 0.6))


def test_settling_after_one_sample_outside_the_band_is_interpolated():
    """Outside the 2 % band only at the first sample: settled where |r - 1| falls to 0.02
    between samples 0 and 1, i.e. 0.98 of the first interval."""
    y = np.ones_like(T)
    y[0] = 0.0
    s = m.step_metrics(T, y, 1.0)
    assert s.settling_time_s == pytest.approx(0.98 * 0.01)
    y[1] = 0.5  # outside at the first two samples: from sample 1 (|r - 1| = 0.5) to 2 (0)
    s = m.step_metrics(T, y, 1.0)
    assert s.settling_time_s == pytest.approx(0.01 + (0.5 - 0.02) / 0.5 * 0.01)


def test_the_peak_of_a_downward_step_is_its_lowest_sample():
    y = np.full_like(T, -0.5)
    y[0], y[5] = 1.0, -0.6  # from 1.0 down to -0.5, undershooting to -0.6
    s = m.step_metrics(T, y, -0.5)
    assert s.peak_value == -0.6
    assert s.overshoot_pct == pytest.approx(0.1 / 1.5 * 100.0)


def test_error_texts_are_the_documented_ones():
    with pytest.raises(ValueError) as exc:
        m.step_metrics([0.0, 0.1], [0.0, 1.0], 1.0)
    assert str(exc.value) == "a step response needs at least 3 samples after the step"
    with pytest.raises(ValueError) as exc:
        m.fit_sine([0.0, 0.1, 0.2], [0.0, 1.0, 0.0], 1.0)
    assert str(exc.value) == "a sine fit needs at least 4 samples of matching t and y"
    with pytest.raises(ValueError) as exc:
        m.fit_sine(T, np.sin(T), 0.0)
    assert str(exc.value) == "the sine frequency must be positive"


def test_residual_window_is_the_last_window_s_exactly():
    """The window is (t[-1] - window_s, t[-1]]: a spike at its open start is left out."""
    t = np.round(np.arange(0.0, 2.0001, 0.01), 10)
    y = np.where(np.arange(t.size) % 2 == 0, 0.0, 0.01)
    y[t.size - 101] = 5.0  # at t[-1] - 1.00 s: outside
    r = m.residual_oscillation(t, y, window_s=1.0)
    assert r.p2p == pytest.approx(0.01)
    y[t.size - 100] = 5.0  # at t[-1] - 0.99 s: inside
    assert m.residual_oscillation(t, y, window_s=1.0).p2p == pytest.approx(5.0)


def test_detrend_of_a_two_sample_window_leaves_nothing():
    t = np.round(np.arange(0.0, 1.0001, 0.01), 10)
    y = 0.3 * t
    y[-1] += 0.05
    r = m.residual_oscillation(t, y, window_s=0.015, detrend=True)  # the last two samples
    assert r.p2p == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("counts,cycle", [(2.0, False), (2.5, True)])
def test_limit_cycle_needs_more_than_two_counts(counts, cycle):
    y = np.where(np.arange(T.size) % 10 < 5, 0.0, counts * COUNT)
    r = m.residual_oscillation(T, y, resolution=COUNT)
    assert r.p2p == pytest.approx(counts * COUNT) and r.crossings >= 2
    assert r.limit_cycle is cycle


def test_crossings_of_few_deviations_and_of_none():
    assert m.residual_oscillation(T, np.full_like(T, 0.2)).crossings == 0
    y = np.zeros_like(T)
    y[-2], y[-1] = 1.0, -1.0  # two deviations from the mean (0), of opposite sign: one crossing
    assert m.residual_oscillation(T, y).crossings == 1


def test_two_crossings_oscillate_at_a_frequency_above_zero():
    """A hump (two crossings of its mean) is an oscillation: its frequency is the lowest bin
    above DC of the zero-padded spectrum (1024 points at 100 Hz), not 0."""
    r = m.residual_oscillation(T, (T - 0.5) ** 2)
    assert r.crossings == 2
    assert r.freq_hz == pytest.approx(100.0 / 1024)


def test_too_few_samples_give_nan_and_no_cycle():
    r = m.residual_oscillation([0.0, 0.01, 0.02], [0.0, 1.0, 0.0])
    assert math.isnan(r.p2p) and math.isnan(r.freq_hz) and r.limit_cycle is False and r.crossings == 0


def test_a_still_camera_is_infinitely_attenuated_and_a_still_base_is_undefined():
    t = np.arange(0.0, 2.0, 0.01)
    base = 0.1 * np.sin(2 * math.pi * 2.0 * t)
    still = np.zeros_like(t)
    assert m.stabilise_metrics(t, base, still, 2.0).attenuation_db == math.inf
    assert math.isnan(m.stabilise_metrics(t, still, still, 2.0).attenuation_db)


def test_undo_ema_of_integer_samples_is_not_truncated():
    x = m.undo_ema(np.array([0, 1, 2]), 0.3)
    assert x == pytest.approx([0.0, 1 / 0.3, (2 - 0.7) / 0.3])


def test_a_four_sample_window_that_oscillates_has_a_frequency():
    r = m.residual_oscillation([0.0, 0.01, 0.02, 0.03], [0.0, 1.0, 0.0, 1.0])
    assert r.crossings == 3 and r.freq_hz > 0.0


def test_a_still_base_under_a_moving_camera_has_no_attenuation():
    t = np.arange(0.0, 2.0, 0.01)
    camera = 0.1 * np.sin(2 * math.pi * 2.0 * t)
    assert math.isnan(m.stabilise_metrics(t, np.zeros_like(t), camera, 2.0).attenuation_db)


def test_a_sine_fit_of_exactly_four_samples_works():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    fit = m.fit_sine(t, 0.5 * np.sin(2 * math.pi * 1.0 * t + 0.3) + 0.1, 1.0, trend=False)
    assert (fit.amplitude, fit.phase_rad, fit.offset) == pytest.approx((0.5, 0.3, 0.1))


def test_detrend_removes_a_line_not_a_parabola():
    """A hump's best line is nearly flat: detrending leaves the hump (p2p about 0.25; a
    fitted parabola would leave nothing)."""
    assert m.residual_oscillation(T, (T - 0.5) ** 2, detrend=True).p2p > 0.2


def test_no_oscillation_reports_a_frequency_of_zero():
    assert m.residual_oscillation(T, np.full_like(T, 0.2)).freq_hz == 0.0
    assert m.residual_oscillation(T, 0.3 * T).freq_hz == 0.0  # a drift: one crossing of its mean


def test_a_response_inside_the_band_from_the_start_has_settled_at_once():
    y = np.ones_like(T)
    y[0] = 0.99
    assert m.step_metrics(T, y, 1.0, y0=0.0).settling_time_s == 0.0
