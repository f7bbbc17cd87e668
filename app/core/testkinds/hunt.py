"""``hunt``: does the position loop hunt at rest after a move? (all three axes at once)

From the present pose held in JPOS, every axis of ``axes`` moves at once to the start plus
``m * step_rad`` for each ``m`` of ``pattern`` in turn, holding ``hold_s`` at each (the
default ``(1, 0)``: a step of ``+step_rad`` and back; ``(1, -1, 0)``: steps of one, two and
one ``step_rad``, the middle one the other way).  Over
the last second of each hold the residual oscillation of each joint
(:func:`app.core.metrics.residual_oscillation`, resolution one encoder count, the same test
as the step kind's ``limit_cycle``): a joint whose angle swings over more than two counts
and crosses its mean twice hunts.  ``kardan tune`` runs it at rising position gains to find
where each axis starts hunting.

Bounded: the steps are at most 0.35 rad (20 deg) and the start pose must leave room for them
inside the joint limits (checked before moving); JPOS keeps every joint inside its limits.
"""

from __future__ import annotations

import numpy as np

from app.core import metrics as M
from app.core.testkinds.base import (
    DEG,
    TICK_S,
    TestDefinitionError,
    TestKind,
    TestResult,
    TestSpec,
    axis_index,
    register,
    ticks,
)
from app.core.testkinds.step import ENCODER_COUNT_RAD
from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD

MAX_STEP_RAD = 0.35


class HuntKind(TestKind):
    name = "hunt"
    summary = "position-loop hunting at rest after a small step, all axes at once"
    param_keys = {"axes": ("yaw", "roll", "pitch"), "step_rad": 10.0 / DEG, "hold_s": 1.5, "pattern": (1.0, 0.0)}
    summary_keys = ("hunting",)

    def validate(self, spec: TestSpec) -> None:
        p = spec.params
        p["axes"] = tuple(str(a).lower() for a in p["axes"])
        for a in p["axes"]:
            axis_index(a)
        if not 0 < float(p["step_rad"]) <= MAX_STEP_RAD:
            raise TestDefinitionError(f"hunt: step_rad must be within 0..{MAX_STEP_RAD:g} rad")
        if not 1.2 <= float(p["hold_s"]) <= 5.0:
            raise TestDefinitionError("hunt: hold_s must be within 1.2..5 s (the residual is the last second)")
        p["pattern"] = tuple(float(m) for m in p["pattern"])
        if not 1 <= len(p["pattern"]) <= 4 or any(abs(m) > 1.0 for m in p["pattern"]):
            raise TestDefinitionError("hunt: pattern must be 1..4 multiples of step_rad within -1..1")

    def default_name(self, spec: TestSpec) -> str:
        return f"hunt {' '.join(spec.params['axes'])}"

    def device_ticks(self, spec: TestSpec) -> int:
        return (1 + len(spec.params["pattern"])) * ticks(spec.params["hold_s"]) + 2

    def run(self, engine, spec: TestSpec) -> TestResult:
        client, p = engine.client, spec.params
        step, hold = float(p["step_rad"]), ticks(p["hold_s"])
        start = np.array(engine.series(engine.now()).theta[-1], float)
        idx = [axis_index(a) for a in p["axes"]]
        pattern = p["pattern"]
        for i in idx:
            lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[i]]
            if not all(lo + 0.05 < start[i] + m * step < hi - 0.05 for m in pattern):
                # no room: start where the pattern's span is centred in the range
                start[i] = (lo + hi) / 2 - step * (max(pattern + (0.0,)) + min(pattern + (0.0,))) / 2
        client.set_setpoint("JPOS", tuple(start))
        engine.wait(hold)
        tick0 = engine.now()
        engine.mark("test_start", spec, tick_step=tick0)
        holds = []
        for m in pattern:
            sp = start.copy()
            for i in idx:
                sp[i] += m * step
            client.set_setpoint("JPOS", tuple(sp))
            t_from = engine.now()
            holds.append((t_from, engine.wait(hold)))
        result = analyse_hunt(engine.series(tick0 - 2), spec, holds)
        engine.mark("test_end", spec, metrics=result.as_json(), holds=[list(h) for h in holds])
        return result

    def analyse(self, series, start: dict, end: dict) -> TestResult | None:
        holds = end.get("holds")
        return analyse_hunt(series, TestSpec.from_dict(start["spec"]), [tuple(h) for h in holds]) if holds else None


def analyse_hunt(series, spec: TestSpec, holds) -> TestResult:
    """Per axis the worst residual peak-to-peak (deg) of the holds and whether it hunts."""
    metrics: dict = {"axes": {}}
    any_hunt = False
    for a in spec.params["axes"]:
        i = axis_index(a)
        p2p, hunting = 0.0, False
        for t_from, t_to in holds:
            w = series.window(int(t_from), int(t_to))
            if len(w) < 10:
                continue
            res = M.residual_oscillation((w.tick - t_from) * TICK_S, w.theta[:, i], resolution=ENCODER_COUNT_RAD)
            p2p = max(p2p, float(res.p2p) * DEG)
            hunting = hunting or bool(res.limit_cycle)
        metrics["axes"][a] = {"residual_p2p_deg": round(p2p, 4), "hunting": hunting}
        any_hunt = any_hunt or hunting
    metrics["hunting"] = any_hunt
    ticks_ = (int(holds[0][0]), int(holds[-1][1])) if holds else (0, 0)
    return TestResult(spec, metrics, [], ticks=ticks_)


HUNT = register(HuntKind())
