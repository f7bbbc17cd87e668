"""``duty_step``: open-loop duty staircase on one axis, one direction (plant identification).

From a start pose held in JPOS, the motor of ``axis`` gets the signed duties of ``duties``
(permille) in turn, each for ``hold_s`` of device time (0.36 s by default).  DUTY is open
loop on every axis, so the other axes get duty 0 and rest on their gear friction for the
second or so of the run.

Timing is the device's: a level ends ``hold_s`` after the tick at which it began, as the
telemetry reports the ticks, and DUTY is re-sent every :data:`RESEND_TICKS` of device time
(it expires after 0.5 s), so the time a command's reply takes on a link (one tick on the
lock-step simulator, more over a serial port in real time) does not stretch the levels.

Bounded: every duty is within ``max_duty_permille`` (800 by default), and the travel: the
joint is looked at every tick, and the run ends early (duty 0, then JPOS back to the start
pose; ``travel_bound`` in the metrics, the levels measured until then fitted) when a stop at
the next look, a tick later, would let it pass ``margin_rad`` (plus :data:`SLACK_RAD`) from
the joint limit it runs towards (:func:`stop_angle`: the duty 0 takes the longest command
reply of the run, then the joint coasts :data:`COAST_S`). A send leaves the joint unwatched
for a reply, so where one more reply would already be too late a re-send is skipped (DUTY
holds 0.5 s; at most :data:`SKIP_MAX_TICKS` since the last) and a new level is not begun. As
the last resort the guard of :mod:`app.core.tuning.guard`, checked every tick, aborts the
run at once with the motors off (STOP) and a one-line reason when the joint comes within
``margin_rad`` of a joint limit, its rate exceeds ``max_rate_rad_s`` or the duty is
saturated for more than 0.2 s. The result carries the duty and angle series that
:mod:`app.core.tuning.plant_id` fits.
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

#: device ticks between two DUTY sends of a level (a level starts with one)
RESEND_TICKS = 6
#: the run's end is this far inside the guard's abort angle: the prediction takes the rate
#: as it is, and a level's step still raises it for a few ticks (rad, 1.1 deg)
SLACK_RAD = 0.02
#: a re-send is skipped near the end of the range only while the last send is younger (ticks)
SKIP_MAX_TICKS = 30
#: coasting of a joint after its duty goes to 0, as time at the rate it had (s); the
#: simulated joints stop within 0.03 s at 0.7-1.4 rad/s (a sixth of an encoder count more)
COAST_S = 0.035


def stop_angle(theta_rad: float, omega_rad_s: float, ticks_to_stop: int) -> float:
    """Where a joint at ``theta_rad`` moving at ``omega_rad_s`` comes to rest when its duty
    goes to 0 ``ticks_to_stop`` ticks from now and it then coasts :data:`COAST_S`."""
    return theta_rad + omega_rad_s * (ticks_to_stop * TICK_S + COAST_S)


class DutyStepKind(TestKind):
    name = "duty_step"
    summary = "open-loop duty staircase on one axis (plant identification)"
    param_keys = {"duties": (), "hold_s": 0.36, "start_rad": 0.0, "margin_rad": 0.12,
                  "max_rate_rad_s": 6.0, "max_duty_permille": 800.0}
    summary_keys = ("travel_deg", "aborted", "travel_bound")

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
        aborted, bound = "", ""
        sign = 1.0 if sum(p["duties"]) >= 0 else -1.0
        # the run ends before the joint, coasting, would reach the guard's abort angle
        inside = float(p["margin_rad"]) + SLACK_RAD
        end_rad = hi - inside if sign > 0 else lo + inside
        latency = 1  # the longest command reply of the run (device ticks)
        sent = tick0

        def beyond(ticks_to_stop: int) -> bool:
            last = engine.series((client.last_tick or 0) - 1)
            return bool(len(last)) and sign * (
                stop_angle(last.theta[-1, i], last.omega[-1, i], ticks_to_stop) - end_rad) >= 0

        try:
            level_start = tick0
            for n, duty in enumerate(p["duties"], 1):
                cmd = [0.0, 0.0, 0.0]
                cmd[i] = float(duty)
                level_end = level_start + ticks(p["hold_s"])
                send_at, begun = level_start, False
                while (now := client.last_tick) < level_end:
                    # a send leaves the joint unwatched for a reply: near the end of the range
                    # a re-send is skipped (the duty holds 0.5 s) and a new level not begun
                    late = beyond(1 + 2 * latency)
                    if now >= send_at and late and (not begun or now - sent >= SKIP_MAX_TICKS):
                        bound = _bound_text(n, len(p["duties"]), engine, i, lo, hi, float(p["margin_rad"]))
                        break
                    if now >= send_at and not late:
                        client.set_setpoint("DUTY", tuple(cmd))  # re-sent: DUTY expires after 0.5 s
                        latency = max(latency, client.last_tick - now)
                        sent, begun = now, True
                        send_at = max(send_at + RESEND_TICKS, now + 1)
                    engine.wait(1)
                    guard.check()
                    if beyond(1 + latency):  # a stop at the next look, a tick away, would come too late
                        bound = _bound_text(n, len(p["duties"]), engine, i, lo, hi, float(p["margin_rad"]))
                        break
                if bound:
                    break
                level_start = level_end
        except ExperimentAborted as exc:
            aborted = str(exc)  # the guard has stopped the motors (STOP)
        finally:
            if not aborted:
                client.set_setpoint("DUTY", (0.0, 0.0, 0.0))
        tick1 = engine.wait(5)  # the fitted span ends once the joint coasted to rest
        if not aborted:
            client.set_setpoint("JPOS", tuple(pose))
        engine.wait(20)
        if aborted or bound:
            engine.note(f"{spec.name}: {aborted or bound}")
        series = engine.series(tick0 - 2)
        result = analyse_duty(series, spec, tick0, tick1, aborted, bound)
        engine.mark("test_end", spec, metrics=result.as_json())
        return result

    def analyse(self, series, start: dict, end: dict) -> TestResult | None:
        spec = TestSpec.from_dict(start["spec"])
        t1 = int(end.get("metrics", {}).get("tick_end", start["tick_step"] + spec.device_ticks()))
        m = end.get("metrics", {})
        return analyse_duty(series, spec, int(start["tick_step"]), t1, "", m.get("travel_bound") or "")

    def plot(self, result: TestResult, fig) -> bool:
        s = result.series
        ax1, ax2 = fig.subplots(2, 1, sharex=True)
        ax1.plot(s["t_s"], s["duty_permille"], "k-", lw=1)
        ax1.set_ylabel("duty [permille]")
        ax2.plot(s["t_s"], s["y"], "b-", lw=1)
        ax2.set_ylabel(f"{result.spec.axis} angle [deg]")
        ax2.set_xlabel("time [s]")
        return True


def _bound_text(level: int, levels: int, engine, i: int, lo: float, hi: float, margin_rad: float) -> str:
    last = engine.series((engine.client.last_tick or 0) - 1)
    return (f"travel bound: stopped in level {level} of {levels} at {last.theta[-1, i] * DEG:+.1f} deg, "
            f"{last.omega[-1, i] * DEG:+.0f} deg/s (the joint may use {(lo + margin_rad) * DEG:.0f}.."
            f"{(hi - margin_rad) * DEG:.0f} deg)")


def analyse_duty(series, spec: TestSpec, tick0: int, tick1: int, aborted: str, bound: str = "") -> TestResult:
    """The run's series (duty, angle, rate of the axis) and its travel (``bound``: why the
    staircase ended early, empty when every level ran)."""
    i = axis_index(spec.axis)
    w = series.window(tick0, tick1 + 1)
    duty = w.motor[:, i] if w.motor is not None else np.full(len(w), np.nan)
    theta = w.theta[:, i]
    metrics = {"travel_deg": float((np.max(theta) - np.min(theta)) * DEG) if len(w) else 0.0,
               "aborted": aborted, "travel_bound": bound, "tick_end": int(tick1)}
    out = {"t_s": (w.tick - tick0) * TICK_S, "tick": w.tick.astype(float), "duty_permille": duty,
           "theta_rad": theta, "omega_rad_s": w.omega[:, i], "y": theta * DEG}
    failures = [f"aborted: {aborted}"] if aborted else []
    return TestResult(spec, metrics, failures, out, ticks=(int(tick0), int(tick1)))


DUTY_STEP = register(DutyStepKind())
