"""Cascade design from an identified velocity plant (issue 11 part 3): the rule and its model.

The loop the firmware runs (docs/firmware.md), sampled at Ts = 10 ms, as a discrete model:

* plant: :class:`app.core.tuning.plant_id.PlantModel`, ``K/(tau s + 1)`` with a zero-order
  hold on the duty and the identified delay of whole samples; the encoder's raw rate
  (3.6) is the *mean* rate over the last sample (a backward difference of the angle);
* velocity filter (3.8): ``w = 3/4 w + 1/4 w_raw``; angle filter (3.7): ``1/2, 1/2``;
* velocity PI, Algorithm 3.1 with Td = 0: ``C(z) = K + K Ts/Ti / (1 - z^-1)``;
* position P on the filtered angle around the closed velocity loop.

Rule (loop shaping on this model, a grid search): the velocity PI is the one with the
largest integral gain ``K Ts/Ti`` (low-frequency disturbance rejection: what stabilisation
needs) whose loop has phase margin >= 45 deg, gain margin >= 6 dB and Ms <= 1.6 and whose
proportional path passes one encoder count of rate flicker (0.614 rad/s, filtered to 0.154)
as at most :func:`flicker_bound` of duty (encoder quantisation: more shows as buzz and
hunting).
The position P is the largest with phase margin >= 35 deg, gain margin >= 4 dB, Ms <= 2.0
and a linear step overshoot <= 8 % on the model (the issue's targets for that loop are
time-domain ones, checked by the verification: settling, overshoot <= 10 %), and
per direction the velocity PI is picked, among those meeting its rule, as the one that
admits a position P within 20 % of the largest, with the largest integral gain
(:func:`design_axis`).  Objective ``track`` takes the
velocity PI with the largest ``K`` instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.types import TICK_S, Gain

#: one encoder count per sample as a rate (rad/s), after the (3.8) filter's 1/4
FLICKER_RAD_S = 2 * math.pi / 1024 / TICK_S * 0.25
MAX_FLICKER_DUTY = 0.12
VEL_RULE = {"pm_deg": 45.0, "gm_db": 6.0, "ms": 1.6}
POS_RULE = {"pm_deg": 35.0, "gm_db": 4.0, "ms": 2.0, "overshoot_pct": 8.0}
#: frequencies of the model's response (rad/sample), up to Nyquist
W = np.geomspace(1e-3, math.pi, 1500)
Z1 = np.exp(-1j * W)  # z^-1


@dataclass(frozen=True)
class Margins:
    crossover_hz: float
    pm_deg: float
    gm_db: float
    ms: float

    def as_json(self) -> dict:
        return {k: (None if not math.isfinite(v) else round(v, 4)) for k, v in self.__dict__.items()}


def plant_response(model) -> np.ndarray:
    """Duty -> raw encoder rate (mean over the sample) of ``model`` on :data:`W`."""
    a = math.exp(-TICK_S / model.tau_s)
    c = model.tau_s / TICK_S * (1.0 - a)
    omega = model.K_rad_s * (1 - a) * Z1 / (1 - a * Z1)  # rate at the sample instants
    mean = Z1 * (model.K_rad_s * (1 - c) + c * omega)
    return mean * Z1 ** model.delay_ticks


def pi_response(gain: Gain) -> np.ndarray:
    ki = gain.K * TICK_S / gain.Ti_s if gain.Ti_s > 0 else 0.0
    return gain.K + ki / (1 - Z1)


VEL_FILTER = 0.25 / (1 - 0.75 * Z1)
POS_FILTER = 0.5 / (1 - 0.5 * Z1)


def margins(L: np.ndarray) -> Margins:
    """Crossover, phase margin, gain margin (dB) and sensitivity peak of a loop gain on :data:`W`."""
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L))
    ms = float(np.max(1.0 / np.abs(1.0 + L)))
    cross = np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if cross.size:
        k = cross[0]
        pm = math.degrees(phase[k]) + 180.0
        pm = (pm + 180.0) % 360.0 - 180.0
        wc = W[k] / TICK_S / (2 * math.pi)
    else:
        pm, wc = math.inf, math.nan
    # phase crossings of -180 deg (+ k 360)
    rel = (phase + math.pi) / (2 * math.pi)
    flips = np.nonzero(np.floor(rel[:-1]) != np.floor(rel[1:]))[0]
    gm = min((-20 * math.log10(mag[k]) for k in flips), default=math.inf)
    return Margins(float(wc), float(pm), float(gm), ms)


def velocity_loop(model, gain: Gain) -> np.ndarray:
    return pi_response(gain) * plant_response(model) * VEL_FILTER


def position_loop(model, vel_gain: Gain, k_pos: float) -> np.ndarray:
    """Position loop gain: P, the closed velocity loop (to the angle), the (3.7) filter."""
    cp = pi_response(vel_gain) * plant_response(model)
    theta_per_ref = TICK_S / (1 - Z1) * cp / (1 + cp * VEL_FILTER)
    return k_pos * theta_per_ref * POS_FILTER


def _passes(m: Margins, rule: dict) -> bool:
    return m.pm_deg >= rule["pm_deg"] and m.gm_db >= rule["gm_db"] and m.ms <= rule["ms"]


def flicker_bound(model) -> float:
    """Duty one encoder count of rate flicker may cause: :data:`MAX_FLICKER_DUTY`, or on a
    joint with a larger dead zone 2.5 x that dead zone (the friction swallows the buzz)."""
    return max(MAX_FLICKER_DUTY, 2.5 * model.d0)


def velocity_candidates(model) -> list[tuple[Gain, Margins]]:
    """Every velocity PI on the grid whose loop meets :data:`VEL_RULE` and the flicker bound."""
    out = []
    for g in np.geomspace(0.05, 6.0, 36):
        K = float(g / model.K_rad_s)
        if K * FLICKER_RAD_S > flicker_bound(model):
            continue
        for Ti in np.geomspace(0.01, 1.0, 30):
            gain = Gain(round(K, 6), round(float(Ti), 6), 0.0)
            m = margins(velocity_loop(model, gain))
            if _passes(m, VEL_RULE):
                out.append((gain, m))
    return out


def _ki(gain: Gain) -> float:
    return gain.K * TICK_S / gain.Ti_s if gain.Ti_s > 0 else 0.0


def design_velocity(model, objective: str = "stabilise") -> tuple[Gain, Margins]:
    """The velocity PI alone: the largest integral gain (``stabilise``) or proportional gain
    (``track``) among :func:`velocity_candidates`.

    Raises
    ------
    ValueError
        No PI on the grid meets the rule (the plant is too slow or too delayed for it).
    """
    cands = velocity_candidates(model)
    if not cands:
        raise ValueError(f"{model.axis} {model.direction}: no velocity PI meets PM >= {VEL_RULE['pm_deg']:g} deg, "
                         f"GM >= {VEL_RULE['gm_db']:g} dB, Ms <= {VEL_RULE['ms']:g}")
    key = (lambda c: (_ki(c[0]), c[0].K)) if objective == "stabilise" else (lambda c: (c[0].K, _ki(c[0])))
    return max(cands, key=key)


def max_position_gain(model, vel_gain: Gain) -> tuple[float, Margins | None]:
    """The largest position P on :data:`K_POS_GRID` meeting :data:`POS_RULE` (0, None if none)."""
    for k_pos in K_POS_GRID[::-1]:
        L = position_loop(model, vel_gain, float(k_pos))
        m = margins(L)
        if _passes(m, POS_RULE) and step_overshoot_pct(L, model, vel_gain, float(k_pos)) <= POS_RULE["overshoot_pct"]:
            return float(k_pos), m
    return 0.0, None


#: position gains tried (1/s)
K_POS_GRID = np.round(np.geomspace(4.0, 120.0, 40), 1)


def design_axis(pair, objective: str = "stabilise"):
    """Velocity PI per direction and one position P for an axis, chosen together.

    ``stabilise``: of the velocity PIs meeting the rule, per direction those that admit a
    position P within 20 % of the largest any admits (the outer loop's gain rejects a base
    disturbance), and of those the one with the largest integral gain (what overcomes
    Coulomb friction); the axis's P is the smaller of the two directions' maxima.
    ``track``: the velocity PI of :func:`design_velocity` with the largest ``K``, then the
    largest P.  Returns ``({direction: (Gain, Margins)}, k_pos, {direction: Margins})``.
    """
    scored = {}
    for model in pair:
        if objective == "track":
            g, m = design_velocity(model, "track")
            scored[model.direction] = [(max_position_gain(model, g)[0], _ki(g), g, m)]
            continue
        cands = velocity_candidates(model)
        if not cands:
            design_velocity(model)  # raises with the rule in the message
        # the strongest few by integral gain and by K: the position search is the slow part
        pool = sorted(cands, key=lambda c: _ki(c[0]))[-12:] + sorted(cands, key=lambda c: c[0].K)[-12:]
        scored[model.direction] = [(max_position_gain(model, g)[0], _ki(g), g, m) for g, m in pool]
    error = None
    for share in (0.8, 1.0):  # within 20 % of the largest P, the strongest integral; else the largest P
        vel = {}
        for d, rows in scored.items():
            top = max(x[0] for x in rows)
            best = max((x for x in rows if x[0] >= share * top), key=lambda x: (x[1], x[0]))
            vel[d] = (best[2], best[3])
        try:
            k_pos, margins_pos = design_position(pair, [vel[m.direction][0] for m in pair])
        except ValueError as exc:
            error = exc
            continue
        return vel, k_pos, {m.direction: mm for m, mm in zip(pair, margins_pos, strict=True)}
    raise error


def step_overshoot_pct(L: np.ndarray, model, vel_gain: Gain, k_pos: float, n: int = 300) -> float:
    """Overshoot of the linear position loop's unit step (time-domain simulation of the model)."""
    a = math.exp(-TICK_S / model.tau_s)
    c = model.tau_s / TICK_S * (1.0 - a)
    ki = vel_gain.K * TICK_S / vel_gain.Ti_s if vel_gain.Ti_s > 0 else 0.0
    d = model.delay_ticks
    u_hist = [0.0] * (d + 1)
    w = theta = th_f = w_f = integ = 0.0
    peak = 0.0
    for _ in range(n):
        u_applied = u_hist[0]
        mean = model.K_rad_s * u_applied + c * (w - model.K_rad_s * u_applied)
        w = a * w + (1 - a) * model.K_rad_s * u_applied
        theta += TICK_S * mean
        w_f = 0.75 * w_f + 0.25 * mean
        th_f = 0.5 * th_f + 0.5 * theta
        e = k_pos * (1.0 - th_f) - w_f
        integ += ki * e
        u = vel_gain.K * e + integ
        u_hist = u_hist[1:] + [u]
        peak = max(peak, theta)
    return max(0.0, (peak - 1.0) * 100.0)


def design_position(models, vel_gains) -> tuple[float, list[Margins]]:
    """The position P (one per axis: both directions' loops must pass) and its margins."""
    best = None
    for k_pos in K_POS_GRID:
        ms = []
        ok = True
        for model, vg in zip(models, vel_gains, strict=True):
            L = position_loop(model, vg, float(k_pos))
            m = margins(L)
            if not _passes(m, POS_RULE) or step_overshoot_pct(L, model, vg, float(k_pos)) > POS_RULE["overshoot_pct"]:
                ok = False
                break
            ms.append(m)
        if ok:
            best = (float(k_pos), ms)
    if best is None:
        raise ValueError(f"{models[0].axis}: no position gain meets PM >= {POS_RULE['pm_deg']:g} deg, "
                         f"GM >= {POS_RULE['gm_db']:g} dB, Ms <= {POS_RULE['ms']:g}")
    return best
