"""The position P of yaw chosen against the present set's measured residual (issue 11 part 3).

The hunting search (:func:`app.core.tuning.autotune.search_position`) bounds each axis's P:
the largest level of :data:`app.core.tuning.autotune.K_POS_LEVELS` that does not hunt after
a 10 deg step (the *edge*), and the rule takes one level below it.  On yaw that is not
enough either way (the seed sweep, ``bench/bench_tune.py --sweep``): where the velocity
gain is held low (the flicker bound of a joint with a small dead zone in one direction, a
step up that missed Ms <= 1.6) the rule's P loses the 1.215 Hz A/B against the hardware set
by 3-10 %, and where the margin is large the rule's P can still hunt after the test file's
45 deg steps (the hunting is intermittent and grows with P; a 10 deg probe calm at P 125
left 45 deg steps at P 100 hunting once in four).  The residual at 1.215 Hz follows P
(about ``P^-0.85``: one level, x1.26, changes it by about 20 %) and repeats from run to run
within 2 % for the same gains, so it is measured:

1. the test file's own stabilisation test of the axis with the proposed set and the rule's
   P (the whole set in place, as the verification runs it);
2. when that residual is above the present set's (measured by the verification's present
   run, which is made first), the same at the edge; the edge is taken when it is not above
   the present set's;
3. when it is at most :data:`DOWN_IF` of the present set's, the same one level lower; that
   level is taken when its residual is at most :data:`DOWN_KEEP` of the present set's (a
   lower P hunts less: the margin is spent on the position loop).

At most two stabilisation runs per axis (:func:`probe_s`, about 12.6 s of device time for
the seed file's yaw test); a second one only when the budget still holds the proposed
verification run after it.
"""

from __future__ import annotations

#: axes whose P is chosen against the measured residual: yaw, whose margin over the hardware
#: set is the thinnest (in the seed sweep roll and pitch beat it by at least 11 % in every run)
PROBE_AXES = ("yaw",)
#: a level lower is tried when the rule's P leaves a residual at most this fraction of the
#: present set's (one level raises it by about 20 %)
DOWN_IF = 0.75
#: ... and kept when the residual there is at most this fraction of the present set's
DOWN_KEEP = 0.9
#: stabilisation runs per axis kept in the budget
PROBES_PER_AXIS = 2


def probe_specs(specs, axes) -> dict:
    """The test file's stabilisation test of each axis of :data:`PROBE_AXES` in ``axes``."""
    out = {}
    for spec in specs:
        if spec.kind == "stabilise" and spec.axis in PROBE_AXES and spec.axis in axes and spec.axis not in out:
            out[spec.axis] = spec
    return out


def spec_s(spec, overhead_s: float) -> float:
    return spec.device_ticks() * 0.01 + overhead_s


def probe_s(specs, axes, overhead_s: float) -> float:
    """Device time kept for the probes (s)."""
    return sum(PROBES_PER_AXIS * spec_s(s, overhead_s) for s in probe_specs(specs, axes).values())


def present_residuals(present_doc: dict) -> dict[str, float]:
    """``residual_peak_deg`` of each stabilisation test of a run's document, by test name."""
    return {t["name"]: t["residual_peak_deg"] for t in present_doc.get("tests", [])
            if t.get("kind") == "stabilise" and t.get("residual_peak_deg") is not None}


def residual_at(engine, client, out, spec, level: float, present_deg: float) -> float:
    """The residual (deg) of stabilisation test ``spec`` with the proposed set and the P of
    ``spec``'s axis at ``level``; the run is appended to ``out.residual_probes``."""
    from app.core.gains import apply_and_confirm
    from app.core.tuning.autotune import _checked
    from protocol.types import Gain, GainKey

    gains = dict(out.proposed)
    for d in ("P", "N"):
        gains[GainKey("POS", spec.axis.upper(), d)] = Gain(level, 0.0, 0.0)
    apply_and_confirm(client, gains)
    r = float(_checked(engine.run(spec)).metrics["residual_peak_deg"])
    out.residual_probes.append({"axis": spec.axis, "k_pos": level, "residual_peak_deg": round(r, 4),
                                "present_deg": round(present_deg, 4)})
    return r


def choose_positions(engine, client, out, specs, axes, present_doc: dict, edges: dict[str, int], levels,
                     fits) -> dict[str, float]:
    """Steps 1-3 of the module docstring for each probed axis; returns the axes whose P
    changed (axis: new P; ``out.proposed`` holds it) and appends every run to
    ``out.residual_probes``.  ``edges``: per axis the index in ``levels`` of the largest P
    that did not hunt (-1: none); ``fits(seconds)``: whether that much device time is still
    free."""
    from app.core.tuning.autotune import VERIFY_OVERHEAD_S
    from protocol.types import Gain, GainKey

    target = present_residuals(present_doc)
    changed = {}
    for axis, spec in probe_specs(specs, axes).items():
        r0, edge = target.get(spec.name), edges.get(axis, -1)
        need = spec_s(spec, VERIFY_OVERHEAD_S)
        if r0 is None or r0 <= 0 or edge < 0 or not fits(need):
            continue
        rule = max(edge - 1, 0)
        pick, r = rule, residual_at(engine, client, out, spec, levels[rule], r0)
        if r > r0 and edge > rule and fits(need):
            if residual_at(engine, client, out, spec, levels[edge], r0) <= r0:
                pick = edge
        elif r <= DOWN_IF * r0 and rule > 0 and fits(need):
            if residual_at(engine, client, out, spec, levels[rule - 1], r0) <= DOWN_KEEP * r0:
                pick = rule - 1
        if pick != rule:
            changed[axis] = levels[pick]
            for d in ("P", "N"):
                out.proposed[GainKey("POS", axis.upper(), d)] = Gain(levels[pick], 0.0, 0.0)
    return changed
