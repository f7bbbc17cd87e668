"""Cascade design from an identified velocity plant (issue 11 part 3): the rule and its model.

The loop the firmware runs (docs/firmware.md), sampled at Ts = 10 ms, as a discrete model:

* plant: :class:`app.core.tuning.plant_id.PlantModel`, ``K/(tau s + 1)`` with a zero-order
  hold on the duty, the identified delay of whole samples and, once a loop response was
  measured, a fitted extra delay ``lag_s`` (:mod:`app.core.tuning.loopfit`); the encoder's
  raw rate (3.6) is the *mean* rate over the last sample (a backward difference of the angle);
* velocity filter (3.8): ``w = 3/4 w + 1/4 w_raw``; angle filter (3.7): ``1/2, 1/2``;
* velocity PI(D), Algorithm 3.1: ``C(z) = K + K Ts/Ti / (1 - z^-1) + K Td/Ts (1 - z^-1)``
  (Td 0, 2 or 4 ms: :data:`TD_GRID_S`);
* position P on the filtered angle around the closed velocity loop.

Rule for the velocity PI (MIGO, Åström and Hägglund: M-constrained integral gain
optimisation): of every ``(K, Ti)`` on a log grid whose loop has Ms <= 1.5, phase margin
>= 50 deg and gain margin >= 6 dB (:data:`VEL_RULE`: inside the issue's Ms <= 1.6,
PM >= 45 deg, which the *measured* loop must meet, :data:`VEL_TARGET`) and whose
integral time is at most 0.15 s, and whose
proportional and derivative paths pass a one-count step of the rate (0.614 rad/s, 0.154
after (3.8)) as at most :func:`flicker_bound` of duty (encoder quantisation), the one with the largest
integral gain ``K Ts/Ti``: the low-frequency loop gain that holds the camera against the
base's friction and back-EMF drag.  Objective ``track`` takes the largest ``K`` instead.

Rule for the position P (one per axis, both directions' loops): the largest on a log grid
4-160 1/s whose loop (through the closed velocity loop) has phase margin >= 40 deg, gain
margin >= 6 dB, Ms <= 1.7 (:data:`POS_RULE`) and a linear step overshoot <= 8 % on the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.types import TICK_S, Gain

#: one encoder count per sample as a rate (rad/s), after the (3.8) filter's 1/4
FLICKER_RAD_S = 2 * math.pi / 1024 / TICK_S * 0.25
MAX_FLICKER_DUTY = 0.12
#: what the design asks of the model's velocity loop (room below the measured targets)
VEL_RULE = {"pm_deg": 50.0, "gm_db": 6.0, "ms": 1.5}
#: what the measured velocity loop must meet (issue 11 part 3)
VEL_TARGET = {"pm_deg": 45.0, "gm_db": 6.0, "ms": 1.6}
POS_RULE = {"pm_deg": 40.0, "gm_db": 6.0, "ms": 1.7, "overshoot_pct": 8.0}
#: frequencies of the model's response (rad/sample), up to Nyquist
W = np.geomspace(1e-3, math.pi, 1200)
Z1 = np.exp(-1j * W)  # z^-1


@dataclass(frozen=True)
class Margins:
    crossover_hz: float
    pm_deg: float
    gm_db: float
    ms: float

    def as_json(self) -> dict:
        return {k: (None if not math.isfinite(v) else round(v, 4)) for k, v in self.__dict__.items()}


def plant_response(model, z1: np.ndarray = Z1) -> np.ndarray:
    """Duty -> raw encoder rate (mean over the sample) of ``model`` at ``z1 = exp(-jw)``."""
    a = math.exp(-TICK_S / model.tau_s)
    c = model.tau_s / TICK_S * (1.0 - a)
    omega = model.K_rad_s * (1 - a) * z1 / (1 - a * z1)  # rate at the sample instants
    mean = z1 * (model.K_rad_s * (1 - c) + c * omega)
    lag = getattr(model, "lag_s", 0.0)
    return mean * z1 ** model.delay_ticks * np.exp(1j * np.angle(z1) * (lag / TICK_S))


def pi_response(gain: Gain, z1: np.ndarray = Z1) -> np.ndarray:
    """Algorithm 3.1 at ``z1``: ``K + K Ts/Ti / (1 - z^-1) + K Td/Ts (1 - z^-1)`` (derivative on
    the error)."""
    return gain.K + _ki(gain) / (1 - z1) + gain.K * gain.Td_s / TICK_S * (1 - z1)


def vel_filter(z1: np.ndarray = Z1) -> np.ndarray:
    return 0.25 / (1 - 0.75 * z1)


def pos_filter(z1: np.ndarray = Z1) -> np.ndarray:
    return 0.5 / (1 - 0.5 * z1)


VEL_FILTER = vel_filter()
POS_FILTER = pos_filter()


def margins(L: np.ndarray, w: np.ndarray = W) -> Margins:
    """Crossover, phase margin, gain margin (dB) and sensitivity peak of a loop gain on ``w``
    (rad/sample, ascending)."""
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L))
    ms = float(np.max(1.0 / np.abs(1.0 + L)))
    cross = np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if cross.size:
        k = cross[0]
        pm = math.degrees(phase[k]) + 180.0
        pm = (pm + 180.0) % 360.0 - 180.0
        wc = w[k] / TICK_S / (2 * math.pi)
    else:
        pm, wc = math.inf, math.nan
    # phase crossings of -180 deg (+ k 360)
    rel = (phase + math.pi) / (2 * math.pi)
    flips = np.nonzero(np.floor(rel[:-1]) != np.floor(rel[1:]))[0]
    gm = min((-20 * math.log10(mag[k]) for k in flips), default=math.inf)
    return Margins(float(wc), float(pm), float(gm), ms)


def velocity_loop(model, gain: Gain, z1: np.ndarray = Z1) -> np.ndarray:
    return pi_response(gain, z1) * plant_response(model, z1) * vel_filter(z1)


def position_loop(model, vel_gain: Gain, k_pos: float, z1: np.ndarray = Z1) -> np.ndarray:
    """Position loop gain: P, the closed velocity loop (to the angle), the (3.7) filter."""
    cp = pi_response(vel_gain, z1) * plant_response(model, z1)
    theta_per_ref = TICK_S / (1 - z1) * cp / (1 + cp * vel_filter(z1))
    return k_pos * theta_per_ref * pos_filter(z1)


def _passes(m: Margins, rule: dict) -> bool:
    return m.pm_deg >= rule["pm_deg"] and m.gm_db >= rule["gm_db"] and m.ms <= rule["ms"]


def flicker_bound(model) -> float:
    """Duty one encoder count of rate flicker may cause: :data:`MAX_FLICKER_DUTY`, or on a
    joint with a larger dead zone 3 x that dead zone (the friction swallows the buzz)."""
    return max(MAX_FLICKER_DUTY, 3.0 * model.d0)


#: loop gains K * K_plant tried, and integral times (s): at most 0.15 s, so that the integral
#: takes up a friction step (a reversal, a gravity change) within a fraction of a second
LOOP_GAIN_GRID = np.geomspace(0.05, 6.0, 44)
TI_GRID_S = np.geomspace(0.008, 0.15, 30)
#: derivative times tried (s): a little phase lead at the crossover lets K rise at the same Ms
TD_GRID_S = (0.0, 0.002, 0.004)


def velocity_candidates(model, rule: dict | None = None, td_max_s: float | None = None) -> list[tuple[Gain, Margins]]:
    """Every velocity PI(D) on the grid whose loop meets ``rule`` (default :data:`VEL_RULE`) and
    the flicker bound, with Td at most ``td_max_s`` (default a quarter of the model's time
    constant: the derivative makes up for the lag of the mechanical pole; on a joint whose pole
    is far faster than the sample, pitch, it only adds gain to the noise, and in ATT it made
    the 5 Hz residual three times larger)."""
    rule = VEL_RULE if rule is None else rule
    td_max_s = model.tau_s / 4 if td_max_s is None else td_max_s
    key = (model_key(model), tuple(sorted(rule.items())), round(td_max_s, 9))
    if key not in _CANDIDATES:
        if len(_CANDIDATES) > 64:
            _CANDIDATES.clear()
        _CANDIDATES[key] = _velocity_candidates(model, rule, td_max_s)
    return list(_CANDIDATES[key])


#: velocity_candidates' results by model, rule and derivative bound (a tune asks the same
#: ones at every design step of an axis)
_CANDIDATES: dict = {}


def model_key(model) -> tuple:
    """What the loop model of ``model`` depends on (a cache key)."""
    return (model.K_rad_s, model.tau_s, model.delay_ticks, getattr(model, "lag_s", 0.0), model.d0)


def _velocity_candidates(model, rule: dict, td_max_s: float) -> list[tuple[Gain, Margins]]:
    out = []
    plant = plant_response(model) * VEL_FILTER
    for g in LOOP_GAIN_GRID:
        K = float(g / model.K_rad_s)
        for Td in (t for t in TD_GRID_S if t <= td_max_s + 1e-9):
            # the duty kick of a one-count step of the filtered rate: K, and K Td/Ts once
            # through the derivative (the next sample takes it back)
            if K * (1 + Td / TICK_S) * FLICKER_RAD_S > flicker_bound(model):
                continue
            gains = [Gain(round(K, 6), round(float(Ti), 6), Td) for Ti in TI_GRID_S]
            L = np.array([pi_response(gain) for gain in gains]) * plant
            for gain, m in zip(gains, margins_rows(L), strict=True):
                if _passes(m, rule):
                    out.append((gain, m))
    return out


def margins_rows(L: np.ndarray, w: np.ndarray = W) -> list[Margins]:
    """:func:`margins` of every row of ``L`` (loop gains on ``w``), vectorised."""
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L), axis=1)
    ms = np.max(1.0 / np.abs(1.0 + L), axis=1)
    rows = np.arange(L.shape[0])
    cross = (mag[:, :-1] >= 1.0) & (mag[:, 1:] < 1.0)
    k = cross.argmax(axis=1)
    has = cross[rows, k]
    pm = (np.degrees(phase[rows, k]) + 180.0 + 180.0) % 360.0 - 180.0
    pm = np.where(has, pm, np.inf)
    wc = np.where(has, w[k] / TICK_S / (2 * math.pi), np.nan)
    rel = np.floor((phase + math.pi) / (2 * math.pi))
    with np.errstate(divide="ignore"):
        g = np.where(rel[:, :-1] != rel[:, 1:], -20 * np.log10(mag[:, :-1]), np.inf)
    gm = g.min(axis=1)
    return [Margins(float(a), float(b), float(c), float(d)) for a, b, c, d in zip(wc, pm, gm, ms, strict=True)]


def _ki(gain: Gain) -> float:
    return gain.K * TICK_S / gain.Ti_s if gain.Ti_s > 0 else 0.0


def design_velocity(model, objective: str = "stabilise", rule: dict | None = None) -> tuple[Gain, Margins]:
    """The velocity PI by MIGO: the largest integral gain (``stabilise``) or proportional gain
    (``track``) among :func:`velocity_candidates`.

    Raises
    ------
    ValueError
        No PI on the grid meets the rule (the plant is too slow or too delayed for it).
    """
    rule = VEL_RULE if rule is None else rule
    cands = velocity_candidates(model, rule)
    if not cands:
        raise ValueError(f"{model.axis} {model.direction}: no velocity PI meets PM >= {rule['pm_deg']:g} deg, "
                         f"GM >= {rule['gm_db']:g} dB, Ms <= {rule['ms']:g}")
    key = (lambda c: (_ki(c[0]), c[0].K)) if objective == "stabilise" else (lambda c: (c[0].K, _ki(c[0])))
    return max(cands, key=key)


#: position gains tried (1/s)
K_POS_GRID = np.round(np.geomspace(4.0, 160.0, 44), 1)


def step_overshoot_pct(model, vel_gain: Gain, k_pos: float, n: int = 300) -> float:
    """Overshoot of the linear position loop's unit step (time-domain simulation of the model,
    whole-sample delays only)."""
    a = math.exp(-TICK_S / model.tau_s)
    c = model.tau_s / TICK_S * (1.0 - a)
    ki = _ki(vel_gain)
    d = model.delay_ticks + max(0, int(round(getattr(model, "lag_s", 0.0) / TICK_S)))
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


def position_ok(model, vel_gain: Gain, k_pos: float, rule: dict | None = None) -> Margins | None:
    """The position loop's margins when it meets ``rule`` (default :data:`POS_RULE`), else None."""
    rule = POS_RULE if rule is None else rule
    m = margins(position_loop(model, vel_gain, k_pos))
    if not _passes(m, rule) or step_overshoot_pct(model, vel_gain, k_pos) > rule["overshoot_pct"]:
        return None
    return m


def design_position(models, vel_gains, rule: dict | None = None) -> tuple[float, list[Margins]]:
    """The position P (one per axis: both directions' loops must pass) and its margins: the
    largest on :data:`K_POS_GRID` below the first that fails."""
    best = None
    for k_pos in K_POS_GRID:
        ms = [position_ok(model, vg, float(k_pos), rule) for model, vg in zip(models, vel_gains, strict=True)]
        if any(m is None for m in ms):
            if best is not None:
                break
            continue
        best = (float(k_pos), ms)
    if best is None:
        rule = POS_RULE if rule is None else rule
        raise ValueError(f"{models[0].axis}: no position gain meets PM >= {rule['pm_deg']:g} deg, "
                         f"GM >= {rule['gm_db']:g} dB, Ms <= {rule['ms']:g}")
    return best


def design_axis(pair, objective: str = "stabilise"):
    """Velocity PI per direction (:func:`design_velocity`) and one position P for the axis
    (:func:`design_position`).  Returns ``({direction: (Gain, Margins)}, k_pos, {direction: Margins})``."""
    vel = {m.direction: design_velocity(m, objective) for m in pair}
    try:
        k_pos, pos_m = design_position(pair, [vel[m.direction][0] for m in pair])
    except ValueError:  # no P meets the model's rule: 0 (the search on the gimbal decides)
        k_pos, pos_m = 0.0, [None] * len(pair)
    return vel, k_pos, {m.direction: mm for m, mm in zip(pair, pos_m, strict=True)}


def scaled(gain: Gain, factor: float) -> Gain:
    """``gain`` with K and the integral gain K Ts/Ti both scaled by ``factor`` (Ti kept): the
    back-off when a measured loop misses its targets."""
    return Gain(round(gain.K * factor, 6), gain.Ti_s, gain.Td_s)


def stabilisation_gain(model, vel_gain: Gain, k_pos: float, f_hz: float) -> float:
    """``|C P (1 + K_pos / jw)|`` at ``f_hz``: the cascade's loop gain against a base
    disturbance at that frequency (in ATT the velocity error is ``K_pos`` times the attitude
    error less the camera rate, so the position P multiplies the velocity loop's gain)."""
    w = 2 * math.pi * f_hz * TICK_S
    z1 = np.exp(-1j * np.array([w]))
    L = pi_response(vel_gain, z1) * plant_response(model, z1)
    return float(np.abs(L * (1 + k_pos * TICK_S / (1 - z1)))[0])
