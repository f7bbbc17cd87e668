"""Closed-loop step response from ordinary use: ridge-regularised least squares over windows.

Model (a linear closed loop, settled within ``response_s``): the change of the response
per sample is the convolution of the change of the reference with the loop's impulse
response ``h`` of ``L = response_s * fs`` samples::

    dy[k] = sum_{j=0}^{L-1} h[j] dr[k-j] + noise,        step response s = cumsum(h)

Differencing both sides removes offsets and slow drift, and using the reference history
from before a window (the whole record is the regressor) means no edge effects and no
circular wrap, unlike an FFT (Wiener) deconvolution.  Per window of ``window_s`` stepped
by ``step_s`` the estimate is

    h = argmin ||dy - X h||^2 + lam ||h||^2,   lam = ridge * trace(X'X) / L

(ridge regression; ``ridge`` 1e-3 by default), and a window is **used** only when

* its reference moves: the summed ``|dr|`` is at least ``min_move`` (default 2 deg for
  position, 20 deg/s for rate), and
* every lag of the response is excited: each diagonal entry of ``X'X`` is at least
  ``min_lag_excitation`` (0.05) of the largest, i.e. a change of the reference is seen
  for the whole ``response_s`` inside the window (a step near the window's end leaves the
  late lags unobserved and would flatten the estimate), and
* the fit explains the window: ``1 - |dy - Xh|^2 / |dy|^2`` of at least ``min_fit``.

The step responses of the used windows give the mean and its spread (standard deviation
per lag).  Rise time, overshoot, settling time and peak time are measured with
:func:`app.core.metrics.step_metrics` (the same definitions as a scripted step test) on
**each window's** response; the reported value is their median, with the 25-75 %
range as its spread.  A window holds one or two reference changes, so its response is
what a scripted step would record, including an oscillation the change sets off.  The
same metrics of the **mean** response are reported too (``mean_response``): averaging
keeps only what is phase-locked to the reference, so an oscillation that drifts in phase
(a limit cycle, noise) is averaged out of it and its overshoot is smaller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from app.core import metrics as M

METHOD = "ridge-regularised least squares on the differenced signals, sliding windows"


@dataclass(frozen=True)
class DeconvolutionOptions:
    """Window and regularisation settings (seconds, fraction, signal units)."""

    response_s: float = 1.0
    window_s: float = 2.0
    step_s: float = 0.25
    ridge: float = 1e-3
    min_move: float = math.radians(2.0)
    min_lag_excitation: float = 0.05
    min_fit: float = 0.3

    @classmethod
    def for_loop(cls, loop: str, **kw) -> DeconvolutionOptions:
        """Defaults for the position loop (``pos``) or the rate loop (``vel``)."""
        if loop == "vel":
            base = {"response_s": 0.5, "window_s": 1.5, "step_s": 0.2, "min_move": math.radians(20.0)}
            base.update(kw)
            return cls(**base)
        return cls(**kw)


@dataclass
class StepEstimate:
    """The estimated step response of one axis and loop.

    ``t_s`` is time since the reference change (0, 1/fs, ...); ``mean`` / ``std`` the mean
    and spread over the used windows (normalised so a perfect loop ends at 1);
    ``windows`` one array per used window; ``window_starts_s`` their start times.
    ``metrics`` holds rise, overshoot, settling and peak time (medians over the
    windows, ``nan`` when fewer than half of the windows reach them or none was usable)
    and their 25 / 75 % quantiles (``*_p25``, ``*_p75``); ``mean_metrics`` the same
    metrics of the mean response.
    """

    t_s: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    windows: list[np.ndarray]
    window_starts_s: list[float]
    windows_total: int
    rejected: dict[str, int]
    metrics: dict[str, float]
    mean_metrics: dict[str, float]
    options: DeconvolutionOptions
    notes: list[str] = field(default_factory=list)

    @property
    def usable(self) -> bool:
        return bool(self.windows)

    def as_json(self) -> dict:
        o = self.options
        return {
            "method": METHOD,
            "response_s": o.response_s, "window_s": o.window_s, "step_s": o.step_s, "ridge": o.ridge,
            "min_move": o.min_move, "min_lag_excitation": o.min_lag_excitation, "min_fit": o.min_fit,
            "windows_total": self.windows_total, "windows_used": len(self.windows),
            "windows_rejected": dict(self.rejected),
            "window_starts_s": [round(t, 4) for t in self.window_starts_s],
            **self.metrics,
            "mean_response": dict(self.mean_metrics),
            "t_s": self.t_s.round(6).tolist(),
            "mean": self.mean.round(6).tolist(),
            "std": self.std.round(6).tolist(),
            "notes": list(self.notes),
        }


#: windows are solved in blocks of about this many samples (bounds the memory of the sums)
BLOCK_SAMPLES = 20_000


class _WindowSums:
    """Every window's normal equations from running sums, no per-window matrix products.

    With ``X[k, i] = dr[k - i]`` the Gram matrix of rows ``a..b-1`` is
    ``G[i, j] = C_|i-j|[b-1-m] - C_|i-j|[a-1-m]`` (m = min(i, j)) for the running sums
    ``C_d[n] = sum_{q<=n} dr[q] dr[q-d]``, and ``X'dy`` likewise from ``E_i[n] = sum dr[q] dy[q+i]``:
    O(samples x lags) once, then O(lags^2) per window.
    """

    def __init__(self, dr: np.ndarray, dy: np.ndarray, n_lags: int) -> None:
        n = dr.size
        L = n_lags
        self.L = L
        drp = np.concatenate([np.zeros(L), dr, np.zeros(L)])  # dr[q] at drp[q + L]
        dyp = np.concatenate([dy, np.zeros(L)])
        q = np.arange(n)
        c = np.zeros((L, n + 1 + L))  # C_d[n'] at c[d, n' + 1 + L]; zeros before the record
        e = np.zeros((L, n + 1 + L))
        for d in range(L):
            c[d, L + 1:] = np.cumsum(dr * drp[q + L - d])
            e[d, L + 1:] = np.cumsum(dr * dyp[q + d])
        self.c, self.e = c, e
        self.dd = np.concatenate([[0.0], np.cumsum(dy * dy)])
        i = np.arange(L)
        self.m = np.minimum.outer(i, i)
        self.d = np.abs(np.subtract.outer(i, i))
        self.i = i

    def normal(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(G, X'dy, dy'dy) of rows a..b-1 (block-local indices)."""
        off = self.L + 1
        g = self.c[self.d, off + b - 1 - self.m] - self.c[self.d, off + a - 1 - self.m]
        v = self.e[self.i, off + b - 1 - self.i] - self.e[self.i, off + a - 1 - self.i]
        return g, v, float(self.dd[b] - self.dd[a])


def estimate_step_response(ref: np.ndarray, y: np.ndarray, fs_hz: float,
                           options: DeconvolutionOptions | None = None, *, t0_s: float = 0.0) -> StepEstimate:
    """Mean step response of ``y`` to ``ref`` (same length, uniform ``fs_hz``).

    A window whose rows or reference history hold a NaN sample is not used (``missing_samples``).
    """
    from scipy.linalg import LinAlgError, cho_factor, cho_solve  # LAPACK without numpy's threaded BLAS calls

    o = options or DeconvolutionOptions()
    ref = np.asarray(ref, float)
    y = np.asarray(y, float)
    n_lags = max(3, int(round(o.response_s * fs_hz)))
    t = np.arange(n_lags) / fs_hz
    nan_est = np.full(n_lags, np.nan)
    rejected = {"reference_still": 0, "lags_unexcited": 0, "poor_fit": 0, "missing_samples": 0}
    if ref.size < n_lags + 2:
        return StepEstimate(t, nan_est, nan_est.copy(), [], [], 0, rejected, _window_metrics(t, []),
                            _metrics(t, nan_est), o, [f"record shorter than the response ({o.response_s:g} s)"])
    dr = np.diff(ref, prepend=ref[0])
    dy = np.diff(y, prepend=y[0])
    bad = ~(np.isfinite(dr) & np.isfinite(dy))
    dr = np.where(bad, 0.0, dr)
    dy = np.where(bad, 0.0, dy)
    # a row is usable if its own sample and the reference history it uses are valid
    bad_rows = np.concatenate([[0], np.cumsum(np.convolve(bad.astype(float), np.ones(n_lags))[: bad.size] > 0)])
    move = np.concatenate([[0.0], np.cumsum(np.abs(dr))])
    win = max(n_lags + 1, int(round(o.window_s * fs_hz)))
    hop = max(1, int(round(o.step_s * fs_hz)))
    starts = list(range(1, max(2, ref.size - win + 2), hop))
    estimates: list[np.ndarray] = []
    used_starts: list[float] = []
    eye = np.eye(n_lags)
    per_block = max(1, (BLOCK_SAMPLES - win) // hop)
    for first in range(0, len(starts), per_block):
        block = starts[first : first + per_block]
        s0 = max(0, block[0] - n_lags)  # the block's sums start one response before its first window
        s1 = min(ref.size, block[-1] + win)
        sums = _WindowSums(dr[s0:s1], dy[s0:s1], n_lags)
        for a in block:
            b = min(ref.size, a + win)
            if bad_rows[b] - bad_rows[a]:
                rejected["missing_samples"] += 1
                continue
            if move[b] - move[a] < o.min_move:
                rejected["reference_still"] += 1
                continue
            xtx, xtd, denom = sums.normal(a - s0, b - s0)
            diag = np.diag(xtx)
            if diag.min() < o.min_lag_excitation * diag.max():
                rejected["lags_unexcited"] += 1
                continue
            lam = o.ridge * float(np.trace(xtx)) / n_lags
            try:
                h = cho_solve(cho_factor(xtx + lam * eye), xtd)
            except LinAlgError:
                rejected["lags_unexcited"] += 1
                continue
            # |dy - X h|^2 = dy'dy - 2 h'X'dy + h'G h
            sse = denom - 2.0 * float(np.sum(h * xtd)) + float(np.sum(h * (xtx * h).sum(axis=1)))
            fit = 1.0 - sse / denom if denom > 0 else 0.0
            if fit < o.min_fit:
                rejected["poor_fit"] += 1
                continue
            estimates.append(np.cumsum(h))
            used_starts.append(t0_s + a / fs_hz)
    notes = []
    if not estimates:
        notes.append("no usable window: the reference must change (steps or ramps) with the response "
                     f"followed for {o.response_s:g} s inside a {o.window_s:g} s window")
        return StepEstimate(t, nan_est, nan_est.copy(), [], [], len(starts), rejected, _window_metrics(t, []),
                            _metrics(t, nan_est), o, notes)
    stack = np.vstack(estimates)
    mean = stack.mean(axis=0)
    std = stack.std(axis=0, ddof=1) if len(estimates) > 1 else np.zeros(n_lags)
    return StepEstimate(t, mean, std, estimates, used_starts, len(starts), rejected,
                        _window_metrics(t, estimates), _metrics(t, mean), o, notes)


def _metrics(t: np.ndarray, s: np.ndarray) -> dict[str, float]:
    """Step metrics of a unit-step response via :func:`app.core.metrics.step_metrics`."""
    out = {"rise_time_s": math.nan, "overshoot_pct": math.nan, "settling_time_s": math.nan,
           "peak_time_s": math.nan, "peak": math.nan, "final_value": math.nan}
    if not np.isfinite(s).all():
        return out
    try:
        sm = M.step_metrics(t, s, 1.0, y0=0.0, t_step_s=0.0)
    except ValueError:
        return out
    out.update(rise_time_s=sm.rise_time_s, overshoot_pct=sm.overshoot_pct, settling_time_s=sm.settling_time_s,
               peak=float(np.max(s)), final_value=sm.final_value,
               peak_time_s=float(t[int(np.argmax(s))]))
    return out


WINDOW_METRICS = ("rise_time_s", "overshoot_pct", "settling_time_s", "peak_time_s")


def _window_metrics(t: np.ndarray, estimates: list[np.ndarray]) -> dict[str, float]:
    """Median and quartiles over the windows of each metric (nan if reached in under half)."""
    per = [_metrics(t, s) for s in estimates]
    out: dict[str, float] = {}
    for key in WINDOW_METRICS:
        v = np.array([m[key] for m in per], float)
        ok = v[np.isfinite(v)]
        if per and ok.size * 2 >= len(per):
            p25, med, p75 = np.percentile(ok, [25, 50, 75])
            out[key], out[key + "_p25"], out[key + "_p75"] = float(med), float(p25), float(p75)
        else:
            out[key] = out[key + "_p25"] = out[key + "_p75"] = math.nan
    return out
