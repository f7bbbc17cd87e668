"""``hunt``: does the position loop hunt at rest after a move? (all three axes at once)

From the present pose held in JPOS, every axis of ``axes`` steps by ``+step_rad`` at once,
holds ``hold_s``, steps back by ``-step_rad`` (to where it started) and holds again.  Over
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
    param_keys = {"axes": ("yaw", "roll", "pitch"), "step_rad": 10.0 / DEG, "hold_s": 1.5}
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

    def default_name(self, spec: TestSpec) -> str:
        return f"hunt {' '.join(spec.params['axes'])}"

    def device_ticks(self, spec: TestSpec) -> int:
        return 3 * ticks(spec.params["hold_s"]) + 2

    def run(self, engine, spec: TestSpec) -> TestResult:
        client, p = engine.client, spec.params
        step, hold = float(p["step_rad"]), ticks(p["hold_s"])
        start = np.array(engine.series(engine.now()).theta[-1], float)
        idx = [axis_index(a) for a in p["axes"]]
        for i in idx:
            lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[i]]
            if not lo + 0.05 < start[i] + step < hi - 0.05:
                start[i] = (lo + hi) / 2 - step / 2  # no room: start from the middle of the range
        client.set_setpoint("JPOS", tuple(start))
        engine.wait(hold)
        tick0 = engine.now()
        engine.mark("test_start", spec, tick_step=tick0)
        holds = []
        for sign in (1.0, 0.0):
            sp = start.copy()
            for i in idx:
                sp[i] += sign * step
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
