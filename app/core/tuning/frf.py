"""Loop frequency response from recorded reference, response and error, and its margins.

The loop is excited by a periodic multisine on its reference (:func:`multisine`: lines on the
grid of one period, Schroeder phases for a low crest factor).  With ``r`` the reference, ``y``
the measured response the loop closes on and ``e = r - y`` the loop error::

    T = S_ry / S_rr,   S = S_re / S_rr,   L = T / S = S_ry / S_re

(cross-spectra by ``scipy.signal.csd`` over whole periods, rectangular window: every
excited line falls on a bin).  Noise entering ``y`` (encoder quantisation) is uncorrelated
with ``r`` and averages out of both.  Bins whose coherence ``|S_ry|^2 / (S_rr S_yy)`` is
below :data:`MIN_COHERENCE` are rejected.  The margins come from python-control:
``control.frd(L, w)`` and ``control.stability_margins``; ``Ms = max |S|``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: bins below this coherence (of reference and response) are not used
MIN_COHERENCE = 0.6


def line_indices(n_period: int, fs_hz: float, f_lo_hz: float, f_hi_hz: float, n_lines: int) -> np.ndarray:
    """Log-spaced distinct FFT-line indices of a period of ``n_period`` samples in f_lo..f_hi."""
    df = fs_hz / n_period
    k = np.unique(np.round(np.geomspace(f_lo_hz / df, f_hi_hz / df, n_lines)).astype(int))
    return k[(k >= 1) & (k < n_period // 2)]


def multisine(n_period: int, lines: np.ndarray, peak: float) -> np.ndarray:
    """One period of equal-amplitude sines on ``lines`` with Schroeder phases, scaled to ``peak``."""
    t = np.arange(n_period)
    m = len(lines)
    x = np.zeros(n_period)
    for j, k in enumerate(lines):
        x += np.cos(2 * np.pi * k * t / n_period - np.pi * j * (j + 1) / m)
    return x * (peak / np.max(np.abs(x)))


@dataclass
class LoopResponse:
    """Estimated open-loop response ``L`` at the kept bins, with S, T, coherence and margins."""

    freq_hz: np.ndarray
    L: np.ndarray
    coherence: np.ndarray
    rejected_hz: list[float] = field(default_factory=list)
    crossover_hz: float = math.nan
    gain_margin_db: float = math.nan
    phase_margin_deg: float = math.nan
    phase_crossover_hz: float = math.nan
    ms: float = math.nan

    @property
    def S(self) -> np.ndarray:
        return 1.0 / (1.0 + self.L)

    @property
    def T(self) -> np.ndarray:
        return self.L / (1.0 + self.L)

    def sensitivity_at(self, f_hz: float) -> float:
        """|S| interpolated (log-frequency) at ``f_hz``; NaN outside the measured band."""
        if not len(self.freq_hz) or not self.freq_hz[0] <= f_hz <= self.freq_hz[-1]:
            return math.nan
        return float(np.interp(np.log(f_hz), np.log(self.freq_hz), np.abs(self.S)))

    def metrics(self) -> dict:
        return {"crossover_hz": self.crossover_hz, "gain_margin_db": self.gain_margin_db,
                "phase_margin_deg": self.phase_margin_deg, "phase_crossover_hz": self.phase_crossover_hz,
                "ms": self.ms, "bins_used": int(len(self.freq_hz)), "bins_rejected": len(self.rejected_hz)}


def estimate_loop(r, y, *, fs_hz: float, n_period: int, lines: np.ndarray,
                  min_coherence: float = MIN_COHERENCE) -> LoopResponse:
    """``L = S_ry / S_re`` at the excited ``lines`` from whole periods of ``r`` and ``y`` (periodic
    apart from a constant: remove a known ramp from both first; or periods of separate legs
    put end to end, each a segment of the average)."""
    from scipy.signal import coherence, csd

    r = np.asarray(r, float)
    y = np.asarray(y, float)
    n = (len(r) // n_period) * n_period
    if n < 2 * n_period:
        raise ValueError(f"need at least two excitation periods, got {len(r) / n_period:.1f}")
    r, y = r[:n] - r[:n].mean(), y[:n] - y[:n].mean()
    e = r - y
    kw = {"fs": fs_hz, "window": "boxcar", "nperseg": n_period, "noverlap": 0, "detrend": "constant"}
    f, s_ry = csd(r, y, **kw)
    _, s_re = csd(r, e, **kw)
    _, coh = coherence(r, y, **kw)
    keep = np.zeros(len(f), bool)
    keep[lines] = True
    ok = keep & (coh >= min_coherence) & (np.abs(s_re) > 0)
    resp = LoopResponse(f[ok], s_ry[ok] / s_re[ok], coh[ok], [float(x) for x in f[keep & ~ok]])
    if len(resp.freq_hz) >= 3:
        margins(resp)
    return resp


def margins(resp: LoopResponse) -> LoopResponse:
    """Crossover, gain and phase margins (python-control on the FRD) and Ms, filled in place."""
    import control

    w = 2 * np.pi * resp.freq_hz
    sys = control.frd(resp.L, w)
    gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(sys)
    resp.gain_margin_db = 20 * math.log10(gm) if gm and math.isfinite(gm) and gm > 0 else math.nan
    resp.phase_margin_deg = float(pm) if pm is not None and math.isfinite(pm) else math.nan
    resp.crossover_hz = float(wgc) / (2 * np.pi) if wgc and math.isfinite(wgc) else math.nan
    resp.phase_crossover_hz = float(wpc) / (2 * np.pi) if wpc and math.isfinite(wpc) else math.nan
    resp.ms = float(np.max(np.abs(resp.S)))
    return resp


def plot_bode(responses: dict[str, LoopResponse] | LoopResponse, fig, title: str = "") -> None:
    """Loop gain (margins marked) and S, T on a matplotlib Figure: one colour per direction
    (``{"+": resp, "-": resp}``; a single response is drawn as ``+``)."""
    if isinstance(responses, LoopResponse):
        responses = {"+": responses}
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    for i, ((d, resp), colour) in enumerate(zip(responses.items(), ("tab:blue", "tab:orange"), strict=False)):
        offset = {"xytext": (4, 6 - 14 * i), "textcoords": "offset points", "fontsize": 8}  # one line per direction
        f = resp.freq_hz
        ax1.semilogx(f, 20 * np.log10(np.abs(resp.L)), "o-", ms=3, color=colour, label=f"|L| {d}")
        ax2.semilogx(f, np.degrees(np.unwrap(np.angle(resp.L))), "o-", ms=3, color=colour)
        if math.isfinite(resp.crossover_hz):
            for ax in (ax1, ax2):
                ax.axvline(resp.crossover_hz, color=colour, ls="--", lw=1)
            ax2.annotate(f"{d} PM {resp.phase_margin_deg:.0f} deg", (resp.crossover_hz, -180), color=colour, **offset)
        if math.isfinite(resp.phase_crossover_hz):
            for ax in (ax1, ax2):
                ax.axvline(resp.phase_crossover_hz, color=colour, ls=":", lw=1)
            ax1.annotate(f"{d} GM {resp.gain_margin_db:.1f} dB", (resp.phase_crossover_hz, 0), color=colour, **offset)
        ax3.semilogx(f, 20 * np.log10(np.abs(resp.S)), "o-", ms=3, color=colour, label=f"|S| {d} (Ms {resp.ms:.2f})")
        ax3.semilogx(f, 20 * np.log10(np.abs(resp.T)), "s--", ms=3, color=colour, alpha=0.7, label=f"|T| {d}")
    ax1.axhline(0, color="k", lw=0.8)
    ax2.axhline(-180, color="k", lw=0.8)
    ax3.axhline(0, color="k", lw=0.8)
    ax1.legend(loc="lower left", fontsize=8)
    ax3.legend(loc="lower left", fontsize=7, ncol=2)
    ax1.set_ylabel("|L| [dB]")
    ax2.set_ylabel("phase L [deg]")
    ax3.set_ylabel("[dB]")
    ax3.set_xlabel("frequency [Hz]")
    for ax in (ax1, ax2, ax3):
        ax.grid(True, which="both", alpha=0.3)
    ax1.set_title(title)
