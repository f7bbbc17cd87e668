"""Velocity plant of one axis and direction from a ``duty_step`` run (issue 11 part 3).

Model (per axis, per direction), duty ``d`` as a fraction of the supply, rate in rad/s::

    tau dω/dt + ω = K (|d| - d0)      while |d| > d0, else the joint sticks (ω = 0)

``K`` (rad/s per unit duty) and the dead zone ``d0`` (Coulomb friction and, on roll and
pitch, the gravity torque at the test pose, over the stall torque) come from a straight
line through the steady rates of the staircase levels (each the slope of the encoder angle
over the level's second half, so the encoder's 0.614 rad/s count flicker averages out);
``tau`` and an input delay of whole samples from a least-squares fit of the simulated angle
to the measured one over the whole run.  Only the link's data is used.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from protocol.types import TICK_S

#: time constants tried by the fit (s): 1 ms .. 0.5 s, log spaced
TAU_GRID_S = np.geomspace(1e-3, 0.5, 60)
#: a fit whose angle error is larger than this (rad, about 9 deg) is refused
MAX_FIT_RMS_RAD = 0.15


@dataclass(frozen=True)
class PlantModel:
    """First-order velocity plant of one axis and direction (see the module docstring)."""

    axis: str
    direction: str  # "P" (positive duty) or "N"
    K_rad_s: float  # steady rate per unit duty
    d0: float  # dead zone, unit duty
    tau_s: float
    delay_ticks: int
    rms_error_rad: float  # of the angle fit
    levels: tuple[tuple[float, float], ...]  # (|duty|, steady |rate| rad/s)
    #: extra delay (s; negative: lead) fitted to a measured loop response
    #: (:func:`app.core.tuning.loopfit.refine_model`); 0 from the duty steps alone
    lag_s: float = 0.0
    #: where the model comes from: ``duty_step`` or ``duty_step+loop`` (refined on the measured loop)
    source: str = "duty_step"

    def as_json(self) -> dict:
        d = asdict(self)
        d["levels"] = [list(x) for x in self.levels]
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def segments(duty: np.ndarray) -> list[tuple[int, int, float]]:
    """``(start, end, duty)`` index ranges where the duty stands at one non-zero value."""
    out = []
    n = len(duty)
    start = 0
    for k in range(1, n + 1):
        if k == n or duty[k] != duty[start]:
            if duty[start] != 0 and k - start >= 6:
                out.append((start, k, float(duty[start])))
            start = k
    return out


def steady_rate(t_s: np.ndarray, theta: np.ndarray) -> float:
    """Slope of the angle over the second half of a level (rad/s)."""
    h = len(t_s) // 2
    return float(np.polyfit(t_s[h:], theta[h:], 1)[0])


def simulate_angle(duty: np.ndarray, K: float, d0: float, tau_s: float, delay: int) -> np.ndarray:
    """Angle (from 0) of the first-order model driven by ``duty`` (unit duty, one sign)."""
    a = math.exp(-TICK_S / tau_s)
    c = tau_s / TICK_S * (1.0 - a)
    u = np.concatenate([np.zeros(delay), duty])[: len(duty)]
    w = 0.0
    theta = np.zeros(len(duty))
    for k in range(1, len(duty)):
        target = K * max(0.0, u[k - 1] - d0)
        theta[k] = theta[k - 1] + TICK_S * (target + c * (w - target))  # mean rate over the sample
        w = a * w + (1.0 - a) * target
    return theta


def fit_plant(result) -> PlantModel:
    """Fit :class:`PlantModel` to a ``duty_step`` result (its series; one direction).

    Raises
    ------
    ValueError
        Fewer than two levels moved the joint (the run aborted early, or friction held it).
    """
    s = result.series
    duty = np.asarray(s["duty_permille"], float) / 1000.0
    theta = np.asarray(s["theta_rad"], float)
    t = np.asarray(s["t_s"], float)
    sign = 1.0 if np.nansum(duty) >= 0 else -1.0
    levels = []
    for a, b, d in segments(duty):
        rate = sign * steady_rate(t[a:b], theta[a:b])
        levels.append((abs(d), rate))
    moving = [(d, r) for d, r in levels if r > 0.05]
    name = f"{result.spec.axis} {'+' if sign > 0 else '-'}"
    if len(moving) < 2:
        raise ValueError(f"{name}: only {len(moving)} duty level(s) moved the joint; cannot fit the plant")
    dd = np.array([m[0] for m in moving])
    rr = np.array([m[1] for m in moving])
    K, c0 = np.polyfit(dd, rr, 1)
    if K <= 0:
        raise ValueError(f"{name}: the rate does not grow with the duty (K = {K:.3g}); check the motor wiring")
    d0 = max(0.0, -c0 / K)
    first = segments(duty)[0][0]
    ud = np.clip(sign * duty[first:], 0.0, None)
    meas = sign * (theta[first:] - theta[first])
    best = (math.inf, 0.02, 0)
    for delay in (0, 1):
        for tau in TAU_GRID_S:
            err = float(np.sqrt(np.mean((simulate_angle(ud, K, d0, tau, delay) - meas) ** 2)))
            if err < best[0]:
                best = (err, float(tau), delay)
    if best[0] > MAX_FIT_RMS_RAD:
        raise ValueError(f"{name}: the first-order model does not fit the run (rms {best[0]:.3g} rad)")
    axis = result.spec.axis
    return PlantModel(axis, "P" if sign > 0 else "N", float(K), float(d0), best[1], best[2], best[0],
                      tuple((float(d), float(r)) for d, r in levels))


def duty_levels(axis_index: int, gear_ratio: float, Ke: float, V_batt: float, *, rates_rad_s=(0.5, 0.9, 1.3),
                max_duty: float = 0.8) -> tuple[float, ...]:
    """Duty levels (unit) predicted to give ``rates_rad_s`` at no load, from the motor constants only.

    The no-load rate per unit duty is ``V / (a Ke)``; friction makes the real rate lower,
    which the fit measures.  The levels are capped at ``max_duty``.
    """
    per_duty = V_batt / (gear_ratio * Ke)
    return tuple(min(max_duty, r / per_duty + 0.04) for r in rates_rad_s)
