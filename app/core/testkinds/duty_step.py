"""``duty_step``: open-loop duty staircase on one axis, one direction (plant identification).

From a start pose held in JPOS, the motor of ``axis`` gets the signed duties of ``duties``
(permille) in turn, each for ``hold_s``.  DUTY is open loop on every axis, so the other
axes get duty 0 and rest on their gear friction for the second or so of the run.  Bounded:
every duty is within ``max_duty_permille`` (800 by default), and the guard of
:mod:`app.core.tuning.guard`, checked every 50 ms, aborts the run at once with the motors
off (STOP) and a one-line reason when the joint comes within ``margin_rad`` of a joint
limit, its rate exceeds ``max_rate_rad_s`` or the duty is saturated for more than 0.2 s.
The result carries the duty and angle series that :mod:`app.core.tuning.plant_id` fits.
"""

from __future__ import annotations

import numpy as np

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
from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD

#: ticks between two guard checks (and DUTY re-sends)
CHECK_TICKS = 5


class DutyStepKind(TestKind):
    name = "duty_step"
    summary = "open-loop duty staircase on one axis (plant identification)"
    param_keys = {"duties": (), "hold_s": 0.3, "start_rad": 0.0, "margin_rad": 0.12,
                  "max_rate_rad_s": 6.0, "max_duty_permille": 800.0}
    summary_keys = ("travel_deg", "aborted")

    def validate(self, spec: TestSpec) -> None:
        p = spec.params
        duties = tuple(float(d) for d in p["duties"])
        if not duties:
            raise TestDefinitionError(f"{spec.name or 'duty_step'}: duties must list at least one duty (permille)")
        if any(abs(d) > float(p["max_duty_permille"]) or abs(d) > 1000 for d in duties):
            raise TestDefinitionError(f"duty_step: every duty must be within +/-{p['max_duty_permille']:g} permille")
        if not 0.05 <= float(p["hold_s"]) <= 5.0:
            raise TestDefinitionError("duty_step: hold_s must be within 0.05..5 s")
        lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[axis_index(spec.axis)]]
        if not lo + p["margin_rad"] < float(p["start_rad"]) < hi - p["margin_rad"]:
            raise TestDefinitionError(f"duty_step: start_rad {p['start_rad']:g} is not inside the {spec.axis} limits")
        p["duties"] = duties

    def default_name(self, spec: TestSpec) -> str:
        sign = "+" if sum(spec.params.get("duties", ())) >= 0 else "-"
        return f"duty step {spec.axis} {sign}"

    def device_ticks(self, spec: TestSpec) -> int:
        return ticks(spec.pre_s) + ticks(spec.params["hold_s"]) * len(spec.params["duties"]) + 30

    def run(self, engine, spec: TestSpec) -> TestResult:
        from app.core.tuning.guard import LIMIT_MARGIN_RAD, ExperimentAborted, Guard

        client, p = engine.client, spec.params
        i = axis_index(spec.axis)
        lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[i]]
        pose = np.zeros(3)
        pose[i] = float(p["start_rad"])
        client.set_setpoint("JPOS", tuple(pose))
        tick0 = engine.wait(ticks(spec.pre_s))
        engine.mark("test_start", spec, tick_step=tick0)
        # the guard aborts margin_rad from a limit (its own margin is inside that)
        inset = max(0.0, float(p["margin_rad"]) - LIMIT_MARGIN_RAD)
        guard = Guard(engine, i, (lo + inset, hi - inset), float(p["max_rate_rad_s"]), what=spec.name or "duty step")
        aborted = ""
        try:
            for duty in p["duties"]:
                cmd = [0.0, 0.0, 0.0]
                cmd[i] = float(duty)
                left = ticks(p["hold_s"])
                while left > 0:
                    client.set_setpoint("DUTY", tuple(cmd))  # re-sent every slice: DUTY expires after 0.5 s
                    n = min(left, CHECK_TICKS)
                    engine.wait(n)
                    left -= n
                    guard.check()
        except ExperimentAborted as exc:
            aborted = str(exc)  # the guard has stopped the motors (STOP)
        finally:
            if not aborted:
                client.set_setpoint("DUTY", (0.0, 0.0, 0.0))
        tick1 = engine.wait(5)  # the fitted span ends once the joint coasted to rest
        if not aborted:
            client.set_setpoint("JPOS", tuple(pose))
        engine.wait(20)
        if aborted:
            engine.note(f"{spec.name}: {aborted}")
        series = engine.series(tick0 - 2)
        result = analyse_duty(series, spec, tick0, tick1, aborted)
        engine.mark("test_end", spec, metrics=result.as_json())
        return result

    def analyse(self, series, start: dict, end: dict) -> TestResult | None:
        spec = TestSpec.from_dict(start["spec"])
        t1 = int(end.get("metrics", {}).get("tick_end", start["tick_step"] + spec.device_ticks()))
        return analyse_duty(series, spec, int(start["tick_step"]), t1, "")

    def plot(self, result: TestResult, fig) -> bool:
        s = result.series
        ax1, ax2 = fig.subplots(2, 1, sharex=True)
        ax1.plot(s["t_s"], s["duty_permille"], "k-", lw=1)
        ax1.set_ylabel("duty [permille]")
        ax2.plot(s["t_s"], s["y"], "b-", lw=1)
        ax2.set_ylabel(f"{result.spec.axis} angle [deg]")
        ax2.set_xlabel("time [s]")
        return True


def analyse_duty(series, spec: TestSpec, tick0: int, tick1: int, aborted: str) -> TestResult:
    """The run's series (duty, angle, rate of the axis) and its travel."""
    i = axis_index(spec.axis)
    w = series.window(tick0, tick1 + 1)
    duty = w.motor[:, i] if w.motor is not None else np.full(len(w), np.nan)
    theta = w.theta[:, i]
    metrics = {"travel_deg": float((np.max(theta) - np.min(theta)) * DEG) if len(w) else 0.0,
               "aborted": aborted, "tick_end": int(tick1)}
    out = {"t_s": (w.tick - tick0) * TICK_S, "tick": w.tick.astype(float), "duty_permille": duty,
           "theta_rad": theta, "omega_rad_s": w.omega[:, i], "y": theta * DEG}
    failures = [f"aborted: {aborted}"] if aborted else []
    return TestResult(spec, metrics, failures, out, ticks=(int(tick0), int(tick1)))


DUTY_STEP = register(DutyStepKind())
