"""The velocity plant refined on a measured loop response (issue 11 part 3).

The duty-step fit (:mod:`app.core.tuning.plant_id`) sees the large-signal plant over a
second of open-loop motion; what the margins depend on is the plant near the velocity
loop's crossover (5-15 Hz).  A ``loop`` test (:mod:`app.core.testkinds.loop`) measures
``L = C P F`` at its lines with a known PI ``C`` and the known (3.8) filter ``F``, so the
measured plant is ``P = L / (C F)``.  :func:`refine_model` fits the model's ``K``, ``tau``
and an extra delay ``lag_s`` (negative: the plant leads the model) to it, by least squares
on the complex logarithm (log gain and phase) over the lines of high coherence, weighted by
the coherence.  The refined model keeps the duty-step dead zone.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from app.core.tuning.design import pi_response, plant_response, vel_filter
from protocol.types import TICK_S

#: lines below this coherence do not enter the fit
FIT_COHERENCE = 0.75
#: time constants (s) and extra delays (s) tried
TAU_GRID_S = np.geomspace(2e-3, 0.3, 50)
LAG_GRID_S = np.arange(-0.012, 0.0305, 0.001)
#: the fit needs at least this many lines at or below this frequency (Hz)
MIN_LINES = 4
MAX_FIT_HZ = 25.0


def measured_plant(resp, gain):
    """``(z1, P, coherence)`` of the plant at the measured lines of ``resp`` (a
    :class:`app.core.tuning.frf.LoopResponse` measured with velocity PI ``gain``)."""
    z1 = np.exp(-1j * 2 * np.pi * np.asarray(resp.freq_hz) * TICK_S)
    return z1, np.asarray(resp.L) / (pi_response(gain, z1) * vel_filter(z1)), np.asarray(resp.coherence)


def refine_model(model, resp, gain):
    """``model`` with ``K``, ``tau`` and ``lag_s`` fitted to the loop measured with ``gain``
    (``source`` = ``duty_step+loop``), or ``model`` itself when too few lines are usable."""
    z1, P, coh = measured_plant(resp, gain)
    f = np.asarray(resp.freq_hz)
    keep = (coh >= FIT_COHERENCE) & (f <= MAX_FIT_HZ) & np.isfinite(P) & (np.abs(P) > 0)
    if keep.sum() < MIN_LINES:
        return model
    z1, P, wgt = z1[keep], P[keep], coh[keep] ** 2
    best = (math.inf, model.K_rad_s, model.tau_s, 0.0)
    for tau in TAU_GRID_S:
        unit = dataclasses.replace(model, K_rad_s=1.0, tau_s=float(tau), delay_ticks=0, lag_s=0.0)
        g0 = plant_response(unit, z1)
        for lag in LAG_GRID_S:
            r = np.log(P / (g0 * np.exp(1j * np.angle(z1) * (lag / TICK_S))))
            log_k = float(np.sum(wgt * r.real) / np.sum(wgt))
            cost = float(np.sum(wgt * ((r.real - log_k) ** 2 + np.angle(np.exp(1j * r.imag)) ** 2)))
            if cost < best[0]:
                best = (cost, math.exp(log_k), float(tau), float(lag))
    _, k, tau, lag = best
    return dataclasses.replace(model, K_rad_s=float(k), tau_s=tau, delay_ticks=0, lag_s=round(lag, 4),
                               source="duty_step+loop")


def line_margins(freq_hz, L) -> tuple[float, float]:
    """``(phase margin deg, Ms)`` of a loop known at lines ``freq_hz`` (ascending): Ms the largest
    ``|1/(1+L)|`` at the lines, the phase margin at the first crossing of ``|L| = 1``, interpolated
    on log frequency (inf when ``|L|`` stays on one side)."""
    L = np.asarray(L, complex)
    ms = float(np.max(1.0 / np.abs(1.0 + L))) if len(L) else math.nan
    mag = np.log(np.abs(L))
    cross = np.nonzero((mag[:-1] >= 0.0) & (mag[1:] < 0.0))[0]
    if not cross.size:
        return math.inf, ms
    k = int(cross[0])
    x = mag[k] / (mag[k] - mag[k + 1])
    ph0, ph1 = np.angle(L[k]), np.angle(L[k]) + np.angle(L[k + 1] / L[k])
    pm = math.degrees(ph0 + x * (ph1 - ph0)) + 180.0
    return float((pm + 180.0) % 360.0 - 180.0), ms


def predicted_lines(resp, gain_measured, gain_new):
    """The loop with PI ``gain_new`` at the lines of ``resp`` (measured with ``gain_measured``):
    ``L C_new / C_measured`` (the plant as measured, no model)."""
    z1 = np.exp(-1j * 2 * np.pi * np.asarray(resp.freq_hz) * TICK_S)
    return np.asarray(resp.L) * pi_response(gain_new, z1) / pi_response(gain_measured, z1)


#: a candidate's K is at most TRUST_K times the largest K the lines were measured with
TRUST_K = 2.5
#: what the refined model must still meet once measured lines decide (a gross check between
#: and beyond the lines: the first-order model misses part of the real loop near crossover)
MODEL_GROSS_RULE = {"pm_deg": 30.0, "gm_db": 4.0, "ms": 2.0}


def _usable(measured):
    return [(r, g) for r, g in measured if len(r.freq_hz) >= 3]


def lines_pass(gain, usable, rule: dict) -> tuple[bool, float]:
    """Whether ``gain`` meets ``rule``'s phase margin and Ms on every measured loop of ``usable``
    as predicted for it (:func:`predicted_lines`), and the worst predicted Ms."""
    pm, ms = math.inf, 0.0
    for resp, g0 in usable:
        p, s_ = line_margins(resp.freq_hz, predicted_lines(resp, g0, gain))
        pm, ms = min(pm, p), max(ms, s_)
    return pm >= rule["pm_deg"] and ms <= rule["ms"], ms


def lines_pass_batch(gains, usable, rule: dict) -> tuple[np.ndarray, np.ndarray]:
    """:func:`lines_pass` of every gain of ``gains``, vectorised: ``(ok, worst Ms)`` arrays."""
    n = len(gains)
    if not n:
        return np.zeros(0, bool), np.zeros(0)
    K = np.array([g.K for g in gains])[:, None]
    ki = np.array([g.K * TICK_S / g.Ti_s if g.Ti_s > 0 else 0.0 for g in gains])[:, None]
    kd = np.array([g.K * g.Td_s / TICK_S for g in gains])[:, None]
    pm, ms = np.full(n, np.inf), np.zeros(n)
    for resp, g0 in usable:
        z1 = np.exp(-1j * 2 * np.pi * np.asarray(resp.freq_hz) * TICK_S)[None, :]
        L = np.asarray(resp.L)[None, :] * (K + ki / (1 - z1) + kd * (1 - z1)) / pi_response(g0, z1)
        ms = np.maximum(ms, np.max(1.0 / np.abs(1.0 + L), axis=1))
        mag = np.log(np.abs(L))
        cross = (mag[:, :-1] >= 0.0) & (mag[:, 1:] < 0.0)
        rows = np.arange(n)
        k = cross.argmax(axis=1)
        has = cross[rows, k]
        x = mag[rows, k] / (mag[rows, k] - mag[rows, k + 1])
        ph0 = np.angle(L[rows, k])
        ph1 = ph0 + np.angle(L[rows, k + 1] / L[rows, k])
        p = (np.degrees(ph0 + x * (ph1 - ph0)) + 180.0 + 180.0) % 360.0 - 180.0
        pm = np.minimum(pm, np.where(has, p, np.inf))
    return (pm >= rule["pm_deg"]) & (ms <= rule["ms"]), ms


def passing_candidates(model, measured, rule: dict | None = None, td_max_s: float | None = None):
    """The velocity PIs meeting ``rule`` (default :data:`app.core.tuning.design.VEL_RULE`) on
    every measured loop of ``measured`` (``[(LoopResponse, gain it was measured with)]``) as
    predicted for the candidate (:func:`predicted_lines`) and :data:`MODEL_GROSS_RULE` on the
    refined ``model`` (which sees between and beyond the lines).  Without measured lines the
    model must meet ``rule``.  When none passes on the lines: the one candidate with the
    lowest predicted Ms."""
    from app.core.tuning.design import VEL_RULE, velocity_candidates

    rule = VEL_RULE if rule is None else rule
    out, worst = [], None
    usable = _usable(measured)
    k_max = TRUST_K * max((g.K for _, g in usable), default=math.inf)
    # the lines predict a loop only near the gain they were measured with
    cands = [c for c in velocity_candidates(model, MODEL_GROSS_RULE if usable else rule, td_max_s) if c[0].K <= k_max]
    if not usable:
        return cands
    oks, mss = lines_pass_batch([g for g, _ in cands], usable, rule)
    for (gain, m), ok, ms in zip(cands, oks, mss, strict=True):
        if ok:
            out.append((gain, m))
        elif worst is None or ms < worst[0]:
            worst = (ms, gain, m)
    return out if out or worst is None else [(worst[1], worst[2])]


def _bounds_ok(model, measured, gain, td_max_s: float | None) -> bool:
    """The trust bound on K, the derivative bound and the flicker bound of ``model``."""
    from app.core.tuning.design import FLICKER_RAD_S, flicker_bound

    usable = _usable(measured)
    td_max_s = model.tau_s / 4 if td_max_s is None else td_max_s
    if not usable or gain.K > TRUST_K * max(g.K for _, g in usable) or gain.Td_s > td_max_s + 1e-9:
        return False
    return gain.K * (1 + gain.Td_s / TICK_S) * FLICKER_RAD_S <= flicker_bound(model)


def _gross_ok(model, gain) -> bool:
    """:data:`MODEL_GROSS_RULE` on ``model``'s loop with ``gain`` (cached)."""
    from app.core.tuning.design import _passes, margins, model_key, velocity_loop

    key = (model_key(model), gain)
    if key not in _GROSS:
        if len(_GROSS) > 200_000:
            _GROSS.clear()
        _GROSS[key] = _passes(margins(velocity_loop(model, gain)), MODEL_GROSS_RULE)
    return _GROSS[key]


def _gross_batch(model, gains) -> list[bool]:
    """:func:`_gross_ok` of every gain of ``gains`` (the loops computed in chunks)."""
    from app.core.tuning.design import Z1, _passes, margins_rows, model_key, pi_response, plant_response, vel_filter

    if len(_GROSS) > 200_000:
        _GROSS.clear()
    mk = model_key(model)
    todo = [g for g in gains if (mk, g) not in _GROSS]
    plant = plant_response(model) * vel_filter()
    for i in range(0, len(todo), 256):
        chunk = todo[i:i + 256]
        L = np.array([pi_response(g, Z1) for g in chunk]) * plant
        for g, m in zip(chunk, margins_rows(L), strict=True):
            _GROSS[(mk, g)] = _passes(m, MODEL_GROSS_RULE)
    return [_GROSS[(mk, g)] for g in gains]


def passes_on(model, measured, gain, td_max_s: float | None) -> bool:
    """Whether ``gain`` (designed on the other direction) is one of :func:`passing_candidates`
    of ``model`` and its ``measured`` lines: the trust bound on K, the derivative bound, the
    flicker bound, the rule on the lines and the gross rule on the model."""
    from app.core.tuning.design import VEL_RULE

    return (_bounds_ok(model, measured, gain, td_max_s) and lines_pass(gain, _usable(measured), VEL_RULE)[0]
            and _gross_ok(model, gain))


#: the gross check of :func:`passes_on` by model and gain (the same pairs recur at every
#: design step of an axis)
_GROSS: dict = {}


#: the position P the velocity PI's score assumes (1/s); the P itself is found on the
#: gimbal afterwards (:mod:`app.core.testkinds.hunt`)
K_POS_SCORE = 60.0
#: candidates scoring at least this fraction of the best are equals; the largest K of them wins
SCORE_TIE = 0.8


def design_axis_measured(pair, measured: dict, objective: str = "stabilise", f_stab_hz: float = 2.0,
                         td_max_s: dict | None = None):
    """Velocity PI per direction and the axis's position P, chosen together on the measured lines.

    Per direction the candidates are :func:`passing_candidates` (MIGO's constraints on the
    measured lines, a gross check on the refined model).  ``stabilise``: the one whose
    cascade, with a position P of :data:`K_POS_SCORE`, has the most loop gain at the axis's
    stabilisation frequency ``f_stab_hz`` (:func:`app.core.tuning.design.stabilisation_gain`:
    at 1-2 Hz that is mostly the integral gain, at 5 Hz also K), or rather the largest K of
    those scoring at least :data:`SCORE_TIE` of the best; ``track``: the largest K.
    The axis's P from the model's rule (:func:`app.core.tuning.design.design_position`) is
    the floor of the search on the gimbal.  Returns ``({direction: (Gain, Margins)}, k_pos, {direction: Margins})`` like
    :func:`app.core.tuning.design.design_axis`."""
    from app.core.tuning.design import _ki, margins, velocity_loop

    if objective == "stabilise" and len(pair) == 2 and all(measured.get(m.direction) for m in pair):
        common = common_candidates(pair, measured, td_max_s or {})
        if common:
            best = _pick_stabilise(pair, common, f_stab_hz)
            return _with_position(pair, {m.direction: (best, margins(velocity_loop(m, best))) for m in pair})
    vel = {}
    cands = {m.direction: passing_candidates(m, measured.get(m.direction, []),
                                             td_max_s=(td_max_s or {}).get(m.direction)) for m in pair}
    for model in pair:
        if not cands[model.direction]:
            from app.core.tuning.design import design_velocity

            design_velocity(model, objective)  # raises with the rule in the message
    for model in pair:
        meas = measured.get(model.direction, [])
        if objective == "track" or not meas:
            key = (lambda c: (_ki(c[0]), c[0].K)) if objective == "stabilise" else (lambda c: (c[0].K, _ki(c[0])))
            vel[model.direction] = max(cands[model.direction], key=key)
            continue
        best = _pick_stabilise([model], [c[0] for c in cands[model.direction]], f_stab_hz)
        vel[model.direction] = next(c for c in cands[model.direction] if c[0] == best)
    return _with_position(pair, vel)


def common_candidates(pair, measured, td_max_s) -> list:
    """The gains that are candidates of both directions (:func:`passing_candidates` of one,
    :func:`passes_on` the other's model and lines); one set for both directions may take
    the larger direction's derivative bound."""
    from app.core.tuning.design import VEL_RULE

    out, seen = [], set()
    td = max((td_max_s.get(m.direction, m.tau_s / 4) for m in pair), default=None)
    for m, other in (pair, pair[::-1]):
        gains = [g for g, _ in passing_candidates(m, measured[m.direction], td_max_s=td) if g not in seen]
        seen.update(gains)
        # (passing_candidates' fallback, the lowest Ms, may miss the rule on its own lines)
        own, _ = lines_pass_batch(gains, _usable(measured[m.direction]), VEL_RULE)
        meas = measured[other.direction]
        gains = [g for g, ok in zip(gains, own, strict=True) if ok and _bounds_ok(other, meas, g, td)]
        theirs, _ = lines_pass_batch(gains, _usable(meas), VEL_RULE)
        gains = [g for g, ok in zip(gains, theirs, strict=True) if ok]
        out += [g for g, ok in zip(gains, _gross_batch(other, gains), strict=True) if ok]
    return out


def _pick_stabilise(models, gains, f_stab_hz: float):
    """Of ``gains``, the one whose cascade (position P :data:`K_POS_SCORE`) has the most loop
    gain at ``f_stab_hz`` on the weakest of ``models``, or rather the largest K of those
    scoring at least :data:`SCORE_TIE` of the best (the single-frequency score is flat near
    its top; the stiffest set holds a friction-dominated joint better)."""
    from app.core.tuning.design import stabilisation_gain

    score = {g: min(stabilisation_gain(m, g, K_POS_SCORE, f_stab_hz) for m in models) for g in gains}
    top = max(score.values())
    return max((g for g in gains if score[g] >= SCORE_TIE * top), key=lambda g: (g.K, score[g]))


def _with_position(pair, vel):
    from app.core.tuning.design import design_position

    try:
        k_pos, pos_m = design_position(pair, [vel[m.direction][0] for m in pair])
    except ValueError:
        k_pos, pos_m = 0.0, [None, None]
    return vel, k_pos, {m.direction: mm for m, mm in zip(pair, pos_m, strict=True)}
