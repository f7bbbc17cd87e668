"""Metrics against analytic responses with known rise time, overshoot and attenuation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from app.core import metrics as m


def _second_order(t, zeta, wn):
    wd = wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))


def test_first_order_step_matches_closed_form():
    tau = 0.1
    t = np.arange(0, 3.0, 1e-3)  # 30 tau: the final value is 1 to 1e-13
    y = 2.0 * (1 - np.exp(-t / tau))
    res = m.step_metrics(t, y, target=2.0)
    assert res.rise_time_s == pytest.approx(tau * math.log(9), rel=1e-4)
    assert res.settling_time_s == pytest.approx(tau * math.log(50), rel=1e-4)
    assert res.overshoot_pct == pytest.approx(0.0, abs=1e-6)
    assert res.steady_state_error == pytest.approx(0.0, abs=1e-9)
    assert res.iae == pytest.approx(2.0 * tau, rel=1e-4)


def test_second_order_step_overshoot_rise_and_settling():
    zeta, wn = 0.3, 20.0
    t = np.arange(0, 4.0, 1e-4)
    y = _second_order(t, zeta, wn)
    res = m.step_metrics(t, y, target=1.0)
    expected_os = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert res.overshoot_pct == pytest.approx(expected_os, rel=1e-4)
    t10 = brentq(lambda x: _second_order(np.array(x), zeta, wn) - 0.1, 0, 0.2)
    t90 = brentq(lambda x: _second_order(np.array(x), zeta, wn) - 0.9, 0, 0.2)
    assert res.rise_time_s == pytest.approx(t90 - t10, rel=1e-4)
    # Settling: at t_s the error is exactly 2 % and it stays inside afterwards.
    ts = res.settling_time_s
    assert abs(_second_order(np.array(ts), zeta, wn) - 1) == pytest.approx(0.02, rel=1e-3)
    later = t[t > ts + 1e-3]
    assert np.all(np.abs(_second_order(later, zeta, wn) - 1) <= 0.02)
    # ... and it lies under the usual envelope bound.
    assert ts <= math.log(1 / (0.02 * math.sqrt(1 - zeta**2))) / (zeta * wn)


def test_negative_step_with_offset_and_delay():
    tau, t_step = 0.05, 0.5
    t = np.arange(0, 2.0, 1e-3)
    y = np.where(t < t_step, 1.0, 1.0 - 0.5 * (1 - np.exp(-(t - t_step) / tau)))
    res = m.step_metrics(t, y, target=0.5, y0=1.0, t_step_s=t_step)
    assert res.rise_time_s == pytest.approx(tau * math.log(9), rel=1e-3)
    assert res.settling_time_s == pytest.approx(tau * math.log(50), rel=1e-3)
    assert res.iae == pytest.approx(0.5 * tau, rel=1e-3)


def test_steady_state_error_and_unreached_levels():
    t = np.arange(0, 1.0, 1e-3)
    y = 0.8 * (1 - np.exp(-t / 0.05))
    res = m.step_metrics(t, y, target=1.0)
    assert res.steady_state_error == pytest.approx(0.2, abs=1e-6)
    flat = m.step_metrics(t, np.zeros_like(t), target=1.0)
    assert math.isnan(flat.rise_time_s) and math.isnan(flat.settling_time_s)
    with pytest.raises(ValueError, match="zero-size"):
        m.step_metrics(t, y, target=0.0, y0=0.0)


def test_sine_fit_recovers_known_attenuation_and_phase_under_noise():
    rng = np.random.default_rng(1)
    f = 2.0
    t = np.arange(0, 3.13, 0.01)  # not a whole number of periods on purpose
    base = np.deg2rad(10) * np.sin(2 * np.pi * f * t)
    cam = np.deg2rad(0.5) * np.sin(2 * np.pi * f * t - 1.0) + 0.002 + 1e-4 * rng.standard_normal(t.size)
    res = m.stabilise_metrics(t, base, cam, f)
    assert res.attenuation_db == pytest.approx(20 * math.log10(20), abs=0.02)
    assert res.phase_rad == pytest.approx(-1.0, abs=2e-3)
    assert res.magnitude_db == -res.attenuation_db
    assert res.residual_peak == pytest.approx(np.max(np.abs(cam)))
    assert res.residual_rms == pytest.approx(np.sqrt(np.mean(cam**2)))


def test_sine_fit_ignores_linear_drift():
    t = np.arange(0, 2.0, 0.01)
    y = 0.3 * np.sin(2 * np.pi * 1.3 * t + 0.4) + 0.05 * t
    fit = m.fit_sine(t, y, 1.3)
    assert fit.amplitude == pytest.approx(0.3, rel=1e-9)
    assert fit.phase_rad == pytest.approx(0.4, abs=1e-9)
    assert fit.trend_per_s == pytest.approx(0.05, rel=1e-9)


def test_base_attitude_from_imu_inverts_the_joint_chain():
    rng = np.random.default_rng(2)
    base = rng.uniform(-0.5, 0.5, (50, 3))
    theta = rng.uniform(-0.6, 0.6, (50, 3))
    # camera attitude = base attitude composed with the joint chain
    alpha = m.euler_zxy_from_matrix(m.rotation_zxy(base) @ m.rotation_zxy(theta))
    np.testing.assert_allclose(m.base_attitude_from_imu(alpha, theta), base, atol=1e-12)
    # A pure pitch base tilt cancelled by the pitch joint leaves the camera level.
    np.testing.assert_allclose(
        m.base_attitude_from_imu(np.zeros((1, 3)), np.array([[0, 0, -0.2]])), [[0, 0, 0.2]], atol=1e-12
    )
