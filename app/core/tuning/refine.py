"""Refining the measured velocity loops of ``kardan tune`` (issue 11 part 3).

What a measured loop misses of the targets (:func:`misses`), the back-off computed on a
measured response (:func:`backoff_factor`), the derivative bound of a direction
(:func:`td_limit`) and the refinement of an axis on its own measurements within the budget
(:func:`refine_loops`: down when a loop misses, up when every direction has room or the
measured loops meet the targets).
"""

from __future__ import annotations

import math

import numpy as np

from protocol.types import Gain

#: back-off factors of a measured loop that misses its targets (K and K Ts/Ti scaled)
BACKOFF_STEPS = (0.9, 0.8, 0.7, 0.6, 0.5)
#: a measured direction with Ms at or below CLIMB_MS, or missing a target, is designed again
#: on that measurement (at most REFINE_STEPS more measurements per axis, :func:`refine_loops`)
CLIMB_MS = 1.5
REFINE_STEPS = 3


def loop_metrics(resp) -> dict:
    """The ``margins`` entry of one measured direction (same keys as the model's)."""
    def val(x):
        return None if x is None or not math.isfinite(x) else round(float(x), 4)

    return {"crossover_hz": val(resp.crossover_hz), "pm_deg": val(resp.phase_margin_deg),
            "gm_db": val(resp.gain_margin_db), "ms": val(resp.ms), "bins_used": int(len(resp.freq_hz))}


def misses(m: dict) -> list[str]:
    """What a measured velocity loop (``loop_metrics``) misses of :data:`design.VEL_TARGET`."""
    from app.core.tuning.design import VEL_TARGET as T

    out = []
    if m["pm_deg"] is not None and m["pm_deg"] < T["pm_deg"]:
        out.append(f"PM {m['pm_deg']:.0f} deg < {T['pm_deg']:g}")
    if m["ms"] is None or m["ms"] > T["ms"]:
        out.append(f"Ms {m['ms']} > {T['ms']:g}")
    if m["gm_db"] is not None and m["gm_db"] < T["gm_db"]:
        out.append(f"GM {m['gm_db']:.1f} dB < {T['gm_db']:g}")
    return out


def scaled_response(resp, factor: float):
    """The measured loop ``resp`` with its PI scaled by ``factor`` (``L factor``), margins again."""
    import dataclasses

    from app.core.tuning.frf import margins as frd_margins

    if factor == 1.0 or len(resp.freq_hz) < 3:
        return resp
    return frd_margins(dataclasses.replace(resp, L=np.asarray(resp.L) * factor))


def backoff_factor(resp) -> float:
    """1.0 when the measured loop ``resp`` meets the targets, else the largest of
    :data:`BACKOFF_STEPS` at which the same response with the PI scaled meets them (the
    smallest when none does)."""
    if not misses(loop_metrics(resp)):
        return 1.0
    for f in BACKOFF_STEPS:
        if not misses(loop_metrics(scaled_response(resp, f))):
            return f
    return BACKOFF_STEPS[-1]


#: a step up multiplies K and K Ts/Ti by this factor
STEP_UP = 1.25


def _stiffer(new: dict, old: dict) -> bool:
    return all(new[d].K >= old[d].K and new[d].K / new[d].Ti_s >= old[d].K / old[d].Ti_s for d in old) and new != old


def step_up(models, gain: Gain, td_max_s: float | None) -> Gain:
    """``gain`` with K and K Ts/Ti :data:`STEP_UP` times larger and the largest derivative
    time of the design grid within ``td_max_s`` (lead for the larger gain), or with its own
    Td when the larger one breaks the encoder-flicker bound of one of ``models`` (the
    directions that use it), or ``gain`` itself when that breaks it too."""
    from app.core.tuning.design import FLICKER_RAD_S, TD_GRID_S, flicker_bound

    td = max([t for t in TD_GRID_S if t <= (td_max_s or 0.0) + 1e-9] + [gain.Td_s])
    for t in dict.fromkeys((td, gain.Td_s)):
        up = Gain(round(gain.K * STEP_UP, 6), gain.Ti_s, t)
        if all(up.K * (1 + t / 0.01) * FLICKER_RAD_S <= flicker_bound(m) for m in models):
            return up
    return gain


def any_missing(resp, gains) -> bool:
    return any(misses(loop_metrics(r)) for r in resp.values()) or len(resp) < len(gains)


def refine_loops(measure, axis, refined, gains, final, objective, td_max, *, climb, reserve_s, budget_s):
    """Up to :data:`REFINE_STEPS` more measurements of one axis while ``reserve_s`` of the
    budget stays free (``climb`` False: only while a loop misses a target).  A direction that
    misses: the axis is designed again on that measurement alone (down: the prediction from
    lines measured near the gain holds).  Every direction with room (Ms <= :data:`CLIMB_MS`):
    designed again on it (up).  When that design is not stiffer, or the loops meet the
    targets without room: a step up (:func:`step_up`) is measured, since the prediction from
    a measurement is pessimistic at higher gain (friction and the encoder make the measured
    plant depend on the gain).  New gains that miss after gains that met the targets: back
    to those, and a step up from them next (after a step up that missed: stop).  Returns
    the gains and their measured responses."""
    from app.core.testkinds.loop import STAB_HZ
    from app.core.tuning.loopfit import design_axis_measured

    def missing(resp):
        return any_missing(resp, gains)

    met = None if missing(final) else (gains, final)
    designed_miss = False
    for _ in range(REFINE_STEPS):
        room = all(r.ms is not None and r.ms <= CLIMB_MS for r in final.values())
        down = missing(final)
        legs = measure.legs_left(budget_s - reserve_s)
        if (not down and not climb) or len(final) < len(gains) or not legs:
            break
        nxt = gains
        if down or (room and not designed_miss):
            vel, _, _ = design_axis_measured(refined, {d: [(final[d], gains[d])] for d in final}, objective,
                                             STAB_HZ[axis], td_max_s=td_max)
            nxt = {d: g for d, (g, _) in vel.items()}
        stepped = not down and not _stiffer(nxt, gains)
        if stepped:
            # the lines, measured at this gain, see no room above it (they are pessimistic
            # there), or a designed climb missed: a step up measured instead (one set for
            # both directions stays one set: the larger derivative bound)
            if len(set(gains.values())) == 1:
                up = step_up(refined, next(iter(gains.values())), max(td_max.values()))
                nxt = {d: up for d in gains}
            else:
                nxt = {m.direction: step_up([m], gains[m.direction], td_max[m.direction]) for m in refined}
        if nxt == gains:
            break
        again = measure(axis, nxt, legs, "settle" if down else "climb")
        if not missing(again):
            gains, final = nxt, again
            met = (gains, final)
        elif met is not None:
            gains, final = met  # the last gains that met the targets stay
            if stepped:
                break
            designed_miss = True
        else:
            gains, final = nxt, again
    return dict(gains), dict(final)


def td_limit(model, refined) -> float:
    """The largest derivative time the design may use on a direction: a quarter of the
    duty-step time constant (lead where the mechanical pole lags) or, when the loop
    measurement found an extra delay, half of the refined lag and time constant together
    (lead against what the loop lags by near the crossover; the loop fit trades one for the
    other).  None on a direction that leads its model (pitch)."""
    lag = refined.lag_s if refined.lag_s > 0 else 0.0
    return max(model.tau_s / 4, (refined.tau_s + lag) / 2 if lag else 0.0)
