"""Analysis building blocks on synthetic signals with known answers (no simulator)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal as sps

from app.core import metrics as M
from app.core.analysis.buzz import buzz_metrics, step_buzz_metrics
from app.core.analysis.deconvolution import DeconvolutionOptions, estimate_step_response
from app.core.analysis.signals import AnalysisError, from_columns, rest_mask, runs
from app.core.analysis.spectra import SpectrumOptions, find_peaks, welch_masked

FS = 100.0


def _random_steps(n: int, rng, hold=(150, 350), amp_deg=(30, 60)) -> np.ndarray:
    ref = np.zeros(n)
    k, level = 0, 0.0
    while k < n:
        level += math.radians(rng.uniform(*amp_deg)) * rng.choice([-1, 1])
        level = float(np.clip(level, -1.0, 1.0))
        k2 = k + int(rng.integers(*hold))
        ref[k:k2] = level
        k = k2
    return ref


def _second_order(zeta: float, wn: float):
    """Discrete (ZOH) unit-DC-gain second-order loop at FS."""
    num, den, _ = sps.cont2discrete(([wn**2], [1, 2 * zeta * wn, wn**2]), 1 / FS, method="zoh")
    return np.ravel(num), np.ravel(den)


@pytest.mark.parametrize("zeta,wn", [(0.4, 25.0), (0.7, 12.0), (1.0, 8.0)])
def test_deconvolution_recovers_a_linear_loops_step_metrics(zeta, wn):
    rng = np.random.default_rng(1)
    b, a = _second_order(zeta, wn)
    ref = _random_steps(6000, rng)
    y = sps.lfilter(b, a, ref) + rng.normal(0, math.radians(0.2), ref.size)  # sensor noise
    est = estimate_step_response(ref, y, FS)
    t = np.arange(300) / FS
    true = M.step_metrics(t, sps.lfilter(b, a, np.ones(300)), 1.0, y0=0.0)
    assert len(est.windows) > 50
    assert est.metrics["rise_time_s"] == pytest.approx(true.rise_time_s, rel=0.08)
    assert est.metrics["overshoot_pct"] == pytest.approx(true.overshoot_pct, abs=1.5)
    assert est.mean_metrics["overshoot_pct"] == pytest.approx(true.overshoot_pct, abs=1.5)
    truth = sps.lfilter(b, a, np.ones(est.t_s.size))
    assert np.max(np.abs(est.mean - truth)) < 0.03
    assert est.metrics["rise_time_s_p25"] <= est.metrics["rise_time_s"] <= est.metrics["rise_time_s_p75"]


def test_deconvolution_rejects_still_and_late_step_windows():
    ref = np.zeros(1000)
    ref[930:] = 0.5  # one step 0.7 s before the end: its late lags are never seen in full
    y = sps.lfilter(*_second_order(0.7, 12.0), ref)
    est = estimate_step_response(ref, y, FS)
    assert not est.usable and math.isnan(est.metrics["rise_time_s"])
    assert est.rejected["reference_still"] > 0 and est.rejected["lags_unexcited"] > 0
    assert "no usable window" in est.notes[0]


def test_deconvolution_ignores_offsets_and_nan_gaps():
    rng = np.random.default_rng(2)
    b, a = _second_order(0.5, 20.0)
    ref = _random_steps(4000, rng)
    y = sps.lfilter(b, a, ref) + 0.3  # an encoder offset must not matter
    ref_gappy = ref.copy()
    ref_gappy[1000:1040] = np.nan
    est = estimate_step_response(ref_gappy, y, FS)
    true = M.step_metrics(np.arange(200) / FS, sps.lfilter(b, a, np.ones(200)), 1.0, y0=0.0)
    assert est.metrics["overshoot_pct"] == pytest.approx(true.overshoot_pct, abs=1.0)
    assert est.rejected["missing_samples"] >= 0 and all(np.isfinite(w).all() for w in est.windows)


def test_vel_options_are_shorter():
    o = DeconvolutionOptions.for_loop("vel")
    assert o.response_s < DeconvolutionOptions().response_s and o.min_move > DeconvolutionOptions().min_move


def test_rest_mask_needs_one_second_unchanged():
    ref = np.r_[np.zeros(250), np.ones(80), 2 * np.ones(300)]
    m = rest_mask(ref, FS, 1.0)
    assert runs(m) == [(100, 250), (430, 630)]  # the 0.8 s hold of 1.0 is never at rest
    ref[500] = np.nan
    # a sample without a reference is a change: 1 s again after it
    assert runs(rest_mask(ref, FS, 1.0)) == [(100, 250), (430, 500), (601, 630)]


def test_welch_finds_a_sine_in_the_rest_runs_only():
    rng = np.random.default_rng(3)
    t = np.arange(3000) / FS
    x = rng.normal(0, 0.01, t.size)
    mask = np.zeros(t.size, bool)
    mask[200:1400] = mask[1800:2900] = True
    x[mask] += np.sin(2 * math.pi * 8.3 * t[mask])
    got = welch_masked(x, {"rest": mask, "moving": ~mask, "all": np.ones(t.size, bool)}, FS, SpectrumOptions(), "u")
    rest, moving = got["rest"], got["moving"]
    assert rest.segments > 30 and rest.seconds == pytest.approx(23.0)
    # no segment straddles the two: rest + moving segments < all segments
    assert rest.segments + moving.segments < got["all"].segments
    f, p = sps.welch(x, fs=FS, window="hann", nperseg=64, noverlap=32)
    assert np.allclose(got["all"].psd, p)  # "all" is scipy's Welch of the whole record
    top = rest.peaks(1)[0]
    assert abs(top["freq_hz"] - 8.3) < 0.4
    assert rest.level_at(6, 10) > 1e4 * moving.level_at(6, 10)
    # Parseval: the density integrates to the variance of the sine (0.5)
    assert np.sum(rest.psd) * (rest.freq_hz[1] - rest.freq_hz[0]) == pytest.approx(0.5, rel=0.15)


def test_find_peaks_orders_by_level_and_skips_dc():
    f = np.arange(33) * 1.5625
    p = np.full(33, 1e-3)
    p[0] = 10.0
    p[6], p[12] = 1.0, 5.0
    peaks = find_peaks(f, p, 5)
    assert [round(q["freq_hz"]) for q in peaks[:2]] == [19, 9] and peaks[0]["level_db"] == pytest.approx(6.99, abs=0.01)


def test_buzz_counts_flips_rms_and_counts():
    fs = FS
    n = 400
    t = np.arange(n) / fs
    duty = 300 + 200 * np.sign(np.sin(2 * math.pi * 5 * t + 0.1))  # never crosses zero
    theta = (2 * math.pi / 1024) * np.round(3 * np.sin(2 * math.pi * 5 * t))
    rest = np.ones(n, bool)
    m = buzz_metrics(duty, theta, rest, fs)
    assert m["sign_flips_per_s"] == 0 and m["duty_rms_permille"] == pytest.approx(200, rel=0.02)
    assert m["joint_p2p_counts"] == pytest.approx(6.0) and m["rest_s"] == 4.0
    m = buzz_metrics(duty - 300, theta, rest, fs)  # +/-200: flips twice a period at 5 Hz
    assert m["sign_flips_per_s"] == pytest.approx(10, abs=0.5)
    assert math.isnan(buzz_metrics(duty, theta, np.zeros(n, bool), fs)["joint_p2p_counts"])


def test_step_buzz_metrics_take_the_record_after_the_reference_settles():
    t = np.arange(300) / FS
    ref = np.full(300, 0.5)
    duty = np.where(t < 1.0, 900.0, 50 * np.sign(np.sin(2 * math.pi * 10 * t + 0.2)))
    theta = np.full(300, 0.5)
    m = step_buzz_metrics(t, duty, theta, ref)
    assert set(m) == {"buzz_sign_flips_per_s", "buzz_duty_rms_permille", "buzz_joint_p2p_counts"}
    assert m["buzz_sign_flips_per_s"] == pytest.approx(20, abs=1) and m["buzz_joint_p2p_counts"] == 0
    assert m["buzz_duty_rms_permille"] == pytest.approx(50, rel=0.05)


def test_regrid_fills_missing_ticks_and_rejects_empty():
    cols = {"tick": np.array([10, 11, 13, 14])}
    for q, u in (("theta", "rad"), ("omega", "rad_s"), ("gyro", "rad_s"), ("att", "rad"), ("motor", "permille"),
                 ("theta_ref", "rad"), ("omega_ref", "rad_s")):
        for a in ("yaw", "roll", "pitch"):
            cols[f"{q}_{a}_{u}"] = np.array([0.0, 1.0, 3.0, 4.0])
    sig = from_columns(cols)
    assert sig.filled == 1 and sig.axis("theta", "roll").tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert sig.fs_hz == 100.0 and sig.t_s[-1] == pytest.approx(0.04)
    with pytest.raises(AnalysisError, match="fewer than 2"):
        from_columns({k: v[:1] for k, v in cols.items()})


def test_commanded_attitude_changes_are_timed_by_the_reference_jump():
    from app.core.analysis.signals import SessionSignals, _snap_to_reference

    t = np.arange(300) / FS
    ref = np.zeros((300, 3))
    ref[100:, 2] = 0.5 + 0.001 * np.sin(t[100:] * 40)  # the gimbal acted at t = 1.00 s; ATT wobble
    sig = SessionSignals(t, {"theta_ref": ref}, FS)
    # host-timed: the change maps to 1.15 s, its repeats to 1.35 / 1.55 s; a tiny change at 2.5 s
    t_cmd = np.array([0.0, 1.15, 1.35, 1.55, 2.5])
    alpha = np.array([[0, 0, 0], [0, 0, 0.5], [0, 0, 0.5], [0, 0, 0.5], [0, 0, 0.501]], float)
    t_out, a_out = _snap_to_reference(t_cmd, alpha, sig)
    assert a_out[:, 2].tolist() == [0.0, 0.5, 0.501]  # repeats dropped
    assert t_out[1] == pytest.approx(0.995) and t_out[0] == 0.0 and t_out[2] == 2.5
