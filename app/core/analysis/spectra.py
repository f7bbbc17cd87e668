"""Power spectra of the gyro rates, encoder rates and motor duty, at rest and moving.

Power spectral density by Welch's method (:func:`scipy.signal.welch`): Hann window of
``nperseg`` samples (default 64 = 0.64 s at 100 Hz, 1.56 Hz resolution), 50 % overlap,
mean removed per segment (``detrend="constant"``), one-sided, density scaling (unit^2/Hz).
A segment never straddles two regimes: the periodograms of all segments come from one
:func:`scipy.signal.spectrogram` call (the segments, window and scaling Welch uses), and
the PSD of "at rest" (the axis's reference constant for at least 1 s) is the mean of the
segments lying entirely at rest, "moving" of those entirely moving, "all" of every
segment (= :func:`scipy.signal.welch` of the whole record).

Peaks are local maxima of the PSD (:func:`scipy.signal.find_peaks`) above 0 Hz, the
largest ``n_peaks`` by level, each with its frequency (refined between bins by a parabola
through the log levels of the peak bin and its neighbours), level and level in dB re
1 unit^2/Hz.

The frequency-over-time map is :func:`scipy.signal.spectrogram` with the same window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal as sps

from app.core.analysis.signals import AXES, SessionSignals

#: analysed quantity -> (SessionSignals quantity, unit of its PSD)
SPECTRA = {
    "gyro": ("gyro", "(rad/s)^2/Hz"),
    "encoder_rate": ("omega", "(rad/s)^2/Hz"),
    "duty": ("duty", "permille^2/Hz"),
}
REGIMES = ("all", "rest", "moving")
WINDOW = "hann"


@dataclass(frozen=True)
class SpectrumOptions:
    nperseg_s: float = 0.64
    overlap: float = 0.5
    n_peaks: int = 5

    def nperseg(self, fs_hz: float) -> int:
        return max(8, int(round(self.nperseg_s * fs_hz)))

    def as_json(self, fs_hz: float) -> dict:
        n = self.nperseg(fs_hz)
        return {"method": "welch", "window": WINDOW, "nperseg": n, "noverlap": int(n * self.overlap),
                "overlap": self.overlap, "detrend": "constant", "scaling": "density", "fs_hz": fs_hz,
                "resolution_hz": fs_hz / n}


@dataclass
class Spectrum:
    """One PSD: ``freq_hz``, ``psd`` (unit^2/Hz), the seconds and segments it averages."""

    freq_hz: np.ndarray
    psd: np.ndarray
    seconds: float
    segments: int
    unit: str

    def peaks(self, n: int = 5) -> list[dict]:
        return find_peaks(self.freq_hz, self.psd, n)

    def level_at(self, f_lo_hz: float, f_hi_hz: float) -> float:
        """Largest PSD value within [f_lo, f_hi] (nan if empty)."""
        sel = (self.freq_hz >= f_lo_hz) & (self.freq_hz <= f_hi_hz)
        return float(self.psd[sel].max()) if sel.any() and self.psd.size else math.nan

    def as_json(self, n_peaks: int) -> dict:
        return {"unit": self.unit, "seconds": round(self.seconds, 4), "segments": self.segments,
                "peaks": self.peaks(n_peaks), "freq_hz": self.freq_hz.round(6).tolist(),
                "psd": [float(f"{v:.6g}") for v in self.psd.tolist()]}


def find_peaks(freq_hz: np.ndarray, psd: np.ndarray, n: int = 5) -> list[dict]:
    """The ``n`` largest local maxima above 0 Hz: ``{"freq_hz", "level", "level_db"}``, largest first."""
    if psd.size < 3:
        return []
    idx, _ = sps.find_peaks(psd)
    idx = idx[freq_hz[idx] > 0]
    idx = idx[np.argsort(psd[idx])[::-1][:n]]
    df = float(freq_hz[1] - freq_hz[0])
    out = []
    for i in idx.tolist():
        f = float(freq_hz[i])
        if psd[i - 1] > 0 and psd[i] > 0 and psd[i + 1] > 0:
            a, b, c = np.log(psd[i - 1 : i + 2])
            denom = a - 2.0 * b + c
            if denom < 0:
                f += 0.5 * (a - c) / denom * df
        out.append({"freq_hz": round(float(f), 4), "level": float(f"{psd[i]:.6g}"),
                    "level_db": round(10.0 * math.log10(psd[i]), 2) if psd[i] > 0 else None})
    return out


def welch_masked(x: np.ndarray, masks: dict[str, np.ndarray], fs_hz: float, options: SpectrumOptions,
                 unit: str) -> dict[str, Spectrum]:
    """Welch PSD of ``x`` per mask, from one :func:`scipy.signal.spectrogram` of the whole record.

    The spectrogram's columns are the Hann-windowed periodograms of the segments Welch
    takes (same window, overlap, detrend and scaling); each mask's PSD is the mean of the
    columns whose segment lies entirely inside the mask (and holds no NaN sample).
    """
    n = options.nperseg(fs_hz)
    nover = int(n * options.overlap)
    hop = n - nover
    finite = np.isfinite(x)
    freq = np.fft.rfftfreq(n, 1.0 / fs_hz)
    if x.size >= n:
        f, _t, cols = sps.spectrogram(np.where(finite, x, 0.0), fs=fs_hz, window=WINDOW, nperseg=n,
                                      noverlap=nover, detrend="constant", scaling="density", mode="psd")
        freq = f
    else:
        cols = np.zeros((freq.size, 0))
    starts = np.arange(cols.shape[1]) * hop
    out = {}
    for name, mask in masks.items():
        inside = np.concatenate([[0], np.cumsum(~(np.asarray(mask, bool) & finite))])
        sel = (inside[starts + n] - inside[starts]) == 0 if starts.size else np.zeros(0, bool)
        k = int(sel.sum())
        psd = cols[:, sel].mean(axis=1) if k else np.full(freq.size, np.nan)
        seconds = float(np.asarray(mask, bool).sum()) / fs_hz
        out[name] = Spectrum(freq, psd, seconds, k, unit)
    return out


def axis_spectra(sig: SessionSignals, axis: str, options: SpectrumOptions | None = None) -> dict:
    """``{quantity: {regime: Spectrum}}`` for one axis (quantities of :data:`SPECTRA`)."""
    o = options or SpectrumOptions()
    rest = sig.rest_mask(axis)
    masks = {"all": np.ones(len(sig), bool), "rest": rest, "moving": ~rest}
    return {name: welch_masked(sig.axis(q, axis), masks, sig.fs_hz, o, unit) for name, (q, unit) in SPECTRA.items()}


def spectrogram(sig: SessionSignals, quantity: str, axis: str, options: SpectrumOptions | None = None):
    """``(t_s, freq_hz, psd[f, t])`` of one signal: frequency over time (NaN samples set to 0)."""
    o = options or SpectrumOptions()
    x = np.nan_to_num(sig.axis(SPECTRA[quantity][0], axis))
    n = min(o.nperseg(sig.fs_hz), x.size)
    f, t, s = sps.spectrogram(x, fs=sig.fs_hz, window=WINDOW, nperseg=n, noverlap=int(n * o.overlap),
                              detrend="constant", scaling="density")
    return t + (float(sig.t_s[0]) if len(sig) else 0.0), f, s


__all__ = ["AXES", "REGIMES", "SPECTRA", "Spectrum", "SpectrumOptions", "axis_spectra", "find_peaks",
           "spectrogram", "welch_masked"]
