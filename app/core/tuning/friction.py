"""Friction identification (seed (2.65)-(2.71), Table 2.1's form) from recorded runs.

The experiment (``app/core/testkinds/friction.py``) drives one joint at constant rate (JVEL)
back and forth over the same angles at several speeds, then ramps the duty slowly from rest
in each direction.  This module holds what is computed from the telemetry:

* the motor torque of each sample from duty, supply voltage and motor model
  (:class:`app.core.tuning.motor.AxisMotor`);
* per pass, the steady part binned by angle (0.1 rad bins): mean torque, sin and cos of the angle;
* one linear least-squares fit over the bins of both directions::

      tau = [dir > 0] (tau_f_pos + mu_pos |w|) - [dir < 0] (tau_f_neg + mu_neg |w|) + J dw/dt + A sin(th) + B cos(th)

  ``A sin + B cos`` is the gravity torque of an unbalanced roll or pitch joint (the other
  joints held): the same at the same angle in either direction, so the difference of the
  two directions gives the friction and the angle dependence gives gravity.  Yaw (level
  base) has no gravity columns.  Standard errors from the residual variance and the
  normal-equation covariance; the residual RMS is reported beside them;
* breakaway torque of a duty ramp: the onset of motion from a fit of
  ``theta = theta0 + c max(0, t - t0)^2`` to the angle, the torque at ``t0`` less the fitted
  gravity at that angle.  Its standard error: half the torque span of the onset times whose
  fit is within one residual variance of the best (the profile's one-sigma interval), at least
  one duty level of the ramp's staircase, combined with the standard error of the fitted
  gravity at that angle.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.tuning.motor import AxisMotor

#: angle bin of the fit (rad)
BIN_RAD = 0.1
#: dropped after each reversal before a pass counts as steady (s)
SETTLE_S = 0.35
TICK_S = 0.01
FRICTION_KEYS = ("tau_f_pos", "tau_f_neg", "mu_pos", "mu_neg")


def metric_unit(key: str) -> str:
    """The unit in the metric key of a :data:`FRICTION_KEYS` value: ``nm`` (Coulomb) or ``nm_s_rad``."""
    return "nm" if key.startswith("tau") else "nm_s_rad"


@dataclass
class Pass:
    """One constant-rate pass: ``direction`` +1/-1, commanded ``rate_rad_s`` (> 0), ticks."""

    direction: int
    rate_rad_s: float
    tick_from: int
    tick_to: int

    def as_dict(self) -> dict:
        return {"direction": self.direction, "rate_rad_s": self.rate_rad_s, "tick_from": self.tick_from,
                "tick_to": self.tick_to}


@dataclass
class FrictionFit:
    """The fitted values (N m, N m s/rad), their standard errors and the fit's quality."""

    axis: str
    values: dict[str, float]
    se: dict[str, float]
    gravity_nm: tuple[float, float]          # A (sin), B (cos)
    gravity_se_nm: tuple[float, float]
    residual_rms_nm: float
    n_bins: int
    rates_rad_s: list[float] = field(default_factory=list)
    breakaway_nm: dict[str, float] = field(default_factory=dict)
    breakaway_se_nm: dict[str, float] = field(default_factory=dict)
    inertia_kg_m2: float = math.nan
    notes: list[str] = field(default_factory=list)

    def gravity_at(self, theta_rad: float) -> float:
        a, b = self.gravity_nm
        return a * math.sin(theta_rad) + b * math.cos(theta_rad)

    def gravity_se_at(self, theta_rad: float) -> float:
        """Standard error of :meth:`gravity_at` (A and B taken as independent)."""
        sa, sb = self.gravity_se_nm
        return math.hypot(sa * math.sin(theta_rad), sb * math.cos(theta_rad))

    @classmethod
    def from_metrics(cls, axis: str, m: dict) -> FrictionFit:
        """The fit back from its :meth:`metrics` (a finished or replayed ``friction`` result)."""
        return cls(axis, {k: m[f"{k}_{metric_unit(k)}"] for k in FRICTION_KEYS},
                   {k: m[f"{k}_se_{metric_unit(k)}"] for k in FRICTION_KEYS},
                   (m.get("gravity_sin_nm", 0.0), m.get("gravity_cos_nm", 0.0)),
                   (m.get("gravity_sin_se_nm", 0.0), m.get("gravity_cos_se_nm", 0.0)),
                   m["residual_rms_nm"], m["fit_bins"])

    def metrics(self) -> dict:
        """Flat metrics with units in the keys (the test result's metrics)."""
        out: dict = {}
        for k in FRICTION_KEYS:
            out[f"{k}_{metric_unit(k)}"] = self.values[k]
            out[f"{k}_se_{metric_unit(k)}"] = self.se[k]
        out["gravity_sin_nm"], out["gravity_cos_nm"] = self.gravity_nm
        out["gravity_sin_se_nm"], out["gravity_cos_se_nm"] = self.gravity_se_nm
        out["residual_rms_nm"] = self.residual_rms_nm
        out["fit_bins"] = self.n_bins
        out["inertia_kg_m2"] = self.inertia_kg_m2
        out["rates_rad_s"] = list(self.rates_rad_s)
        for d in ("pos", "neg"):
            out[f"breakaway_{d}_nm"] = self.breakaway_nm.get(d, math.nan)
            out[f"breakaway_{d}_se_nm"] = self.breakaway_se_nm.get(d, math.nan)
        return out


def pass_bins(tick, theta, omega, duty, p: Pass, motor: AxisMotor, vbat_v: float, bin_rad: float = BIN_RAD):
    """Angle bins of a pass's steady part: rows of (direction, |rate|, mean torque, mean sin, mean cos,
    mean acceleration).

    The back-EMF of a bin is taken at the bin's mean rate (:func:`bin_torque`; the encoder's rate
    of one sample is a count per tick, far too coarse for a back-EMF torque many times the
    friction)."""
    t0 = p.tick_from + int(round(SETTLE_S / TICK_S))
    sel = (tick >= t0) & (tick <= p.tick_to - 2)
    if sel.sum() < 10:
        return np.zeros((0, 6))
    th, u = theta[sel], duty[sel]
    # the pass's mean rate from a straight line through the angle (quantisation averages out)
    t = (tick[sel] - tick[sel][0]) * TICK_S
    rate = abs(float(np.polyfit(t, th, 1)[0]))
    edges = np.arange(th.min(), th.max() + bin_rad, bin_rad)
    idx = np.digitize(th, edges)
    rows = []
    for b in np.unique(idx):
        m = idx == b
        if m.sum() < 8 or np.ptp(th[m]) < 0.7 * min(bin_rad, float(np.ptp(th))):  # the partial bins at the ends
            continue
        tau, acc = bin_torque(th[m], u[m], motor, vbat_v)
        rows.append((p.direction, rate, tau, float(np.sin(th[m]).mean()), float(np.cos(th[m]).mean()), acc))
    return np.array(rows, float).reshape(-1, 6)


def taper(n: int) -> np.ndarray:
    """Trapezoid weights over ``n`` samples: 0 at both ends, rising over the first quarter and
    falling over the last."""
    q = max(2, n // 4)
    w = np.ones(n)
    ramp = np.arange(q) / q
    w[:q] = ramp
    w[-q:] = ramp[::-1]
    return w


def bin_torque(th, u, motor: AxisMotor, vbat_v: float) -> tuple[float, float]:
    """``(torque, accel)`` of a span of samples (angle ``th``, duty ``u`` applied until the next).

    Duty and rate are averaged with the same trapezoid weights, the rate from the angle
    differences (the weighted mean of differences is the mean angle of the falling ramp less
    that of the rising one, so the encoder's quantisation is dithered away by the motion).
    ``accel`` is the weighted mean acceleration (by parts: the mean rate over the falling ramp
    less that over the rising one): the fit's inertia column, so that a rate loop hunting
    around its reference leaves no ``J dw/dt`` in the friction."""
    w = taper(len(th) - 1)
    v = np.diff(th) / TICK_S
    rate = float(w @ v) / float(w.sum())
    duty = float(w @ u[:-1]) / float(w.sum())
    accel = -float(np.diff(w) @ v[1:]) / (float(w.sum()) * TICK_S)
    return float(motor.torque_nm(duty, vbat_v, rate)), accel


def fit_friction(axis: str, bins: np.ndarray, *, gravity: bool) -> FrictionFit:
    """Least squares over the bins of all passes (see the module docstring)."""
    d, w, tau, s, c, acc = bins.T
    pos, neg = (d > 0).astype(float), (d < 0).astype(float)
    cols = [pos, pos * w, -neg, -neg * w, acc]
    if gravity:
        cols += [s, c]
    X = np.column_stack(cols)
    if len(tau) <= X.shape[1] or pos.sum() < 2 or neg.sum() < 2:
        raise ValueError(f"{axis}: too few steady samples to fit friction ({len(tau)} bins)")
    beta, *_ = np.linalg.lstsq(X, tau, rcond=None)
    resid = tau - X @ beta
    dof = max(1, len(tau) - X.shape[1])
    sigma2 = float(resid @ resid) / dof
    cov = sigma2 * np.linalg.pinv(X.T @ X)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    order = ("tau_f_pos", "mu_pos", "tau_f_neg", "mu_neg")  # the column order above
    values = {k: float(beta[j]) for j, k in enumerate(order)}
    errors = {k: float(se[j]) for j, k in enumerate(order)}
    g = (float(beta[5]), float(beta[6])) if gravity else (0.0, 0.0)
    gse = (float(se[5]), float(se[6])) if gravity else (0.0, 0.0)
    rates = sorted({round(float(x), 4) for x in w})
    return FrictionFit(axis, values, errors, g, gse, math.sqrt(float(np.mean(resid ** 2))), len(tau), rates,
                       inertia_kg_m2=float(beta[4]))


def breakaway(tick, theta, duty, *, tick_from: int, tick_to: int, motor: AxisMotor, vbat_v: float,
              gravity_nm: float, direction: int, gravity_se_nm: float = 0.0) -> tuple[float, float]:
    """Breakaway torque (N m, > 0) of one duty ramp and its standard error (see the module
    docstring); NaNs if it never moved."""
    sel = (tick >= tick_from + 2) & (tick <= tick_to)  # the first samples still carry the previous mode's duty
    t, th, u = tick[sel], theta[sel], duty[sel]
    if len(t) < 10:
        return math.nan, math.nan
    x = direction * (th - th[:5].mean())
    moved = np.nonzero(x > 2.5 * 2 * math.pi / 1024)[0]
    if not moved.size:
        return math.nan, math.nan
    k1 = int(moved[0])
    k_end = min(len(t), k1 + 30)
    tt = (t[:k_end] - t[0]) * TICK_S
    xx = x[:k_end]
    onsets, errs = [], []
    for t0 in tt[:k1 + 1]:
        r = np.clip(tt - t0, 0.0, None) ** 2
        den = float(r @ r)
        if den <= 0:
            continue
        cc = float(r @ xx) / den
        onsets.append(float(t0))
        errs.append(float(((xx - cc * r) ** 2).sum()))
    errs_a, onsets_a = np.asarray(errs), np.asarray(onsets)
    best = int(np.argmin(errs_a))
    t_onset = onsets_a[best]
    k0 = int(np.searchsorted(tt, t_onset))
    # one sigma of the onset: where the fit is within one residual variance of the best
    # (two parameters, t0 and c, over k_end samples)
    var = errs_a[best] / max(1, k_end - 2)
    inside = onsets_a[errs_a <= errs_a[best] + var]
    k_lo, k_hi = int(np.searchsorted(tt, inside.min())), int(np.searchsorted(tt, inside.max()))
    tau = np.array([float(motor.torque_nm(v, vbat_v, 0.0)) for v in u[:k_end]])  # at rest: no back-EMF
    # the ramp is a staircase of duty levels: the onset is known to a level at best, and the
    # encoder's threshold of motion moves it by one level from run to run (measured: seeds 0-5)
    steps = np.abs(np.diff(tau))
    level_nm = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 0.0
    onset_nm = max(abs(tau[k_hi] - tau[k_lo]) / 2.0, level_nm)
    return direction * (tau[k0] - gravity_nm), math.hypot(onset_nm, gravity_se_nm)


def friction_toml(fits: list[FrictionFit]) -> str:
    """``[friction.<axis>]`` tables a params file accepts (negative fitted values written as 0)."""
    lines = []
    for f in fits:
        lines.append(f"[friction.{f.axis}]   # kardan identify friction; +/- one standard error")
        for k in FRICTION_KEYS:
            lines.append(f"{k} = {max(0.0, f.values[k]):.5g}   # +/- {f.se[k]:.2g}")
        lines.append("")
    return "\n".join(lines)


def replace_friction(params_text: str, blocks: str) -> str:
    """A params file's text with its ``[friction.<axis>]`` tables replaced by those in ``blocks``."""
    for m in re.finditer(r"^\[friction\.(\w+)\][^\n]*\n(?:(?!\[)[^\n]*\n?)*", blocks, re.M):
        axis = m.group(1)
        pat = re.compile(rf"^\[friction\.{axis}\][^\n]*\n(?:(?!\[)[^\n]*\n?)*", re.M)
        if not pat.search(params_text):
            raise ValueError(f"the params text has no [friction.{axis}] table")
        block = m.group(0).rstrip("\n") + "\n\n"
        params_text = pat.sub(lambda _m, blk=block: blk, params_text, count=1)
    return params_text


def write_params_with_friction(base: str | Path, blocks: str, out: str | Path) -> Path:
    """Write ``out``: the params file ``base`` with the friction tables of ``blocks``."""
    out = Path(out)
    out.write_text(replace_friction(Path(base).read_text(encoding="utf-8"), blocks), encoding="utf-8")
    return out
