"""``step``: from a held start pose, a step of ``amplitude_rad`` on one axis.

Loop ``pos`` (joint angle, ``JPOS``), ``vel`` (joint rate, ``JVEL``, re-sent every
0.25 s because the device expires it after 0.5 s) or ``att`` (camera attitude, ``ATT``).
Metrics from :func:`app.core.metrics.step_metrics` on the encoder angle, encoder rate or
IMU attitude, plus the oscillation left after the response
(:func:`app.core.metrics.residual_oscillation`).
"""

from __future__ import annotations

import functools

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
    check_limits,
    register,
    ticks,
)
from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD

LOOPS = {"pos": "JPOS", "vel": "JVEL", "att": "ATT"}
#: JVEL setpoints expire after 0.5 s: re-send at half that
KEEPALIVE_TICKS = 25
#: fastest joint-rate step a test may ask for (rad/s; 360 deg/s)
MAX_RATE_STEP_RAD_S = 2 * np.pi
#: one count of the 10-bit joint encoder (rad): up to 2 counts peak-to-peak a joint is at rest
ENCODER_COUNT_RAD = 2 * np.pi / 1024
#: the camera attitude estimate's floor (telemetry resolution, rad)
ATT_LSB_RAD = 1e-4


def start_pose(spec: TestSpec) -> np.ndarray:
    """Joint pose the step starts from: level, or for a rate step placed so the travel fits."""
    pose = np.zeros(3)
    if spec.loop == "vel":
        i = axis_index(spec.axis)
        lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[i]]
        travel = spec.amplitude_rad * spec.duration_s
        pose[i] = float(np.clip(-travel / 2.0, lo + 0.05, hi - 0.05))
    return pose


def analyse_step(series, spec: TestSpec, tick_step: int, start_value: float) -> TestResult:
    """Step metrics of a span.  ``start_value`` is the commanded value before the step (SI)."""
    i = axis_index(spec.axis)
    pre = series.window(tick_step - ticks(min(spec.pre_s, 0.3)), tick_step)
    post = series.window(tick_step, tick_step + ticks(spec.duration_s))
    signal, ref = {
        "pos": (lambda s: s.theta[:, i], lambda s: s.theta_ref[:, i]),
        "vel": (lambda s: s.omega[:, i], lambda s: s.omega_ref[:, i]),
        "att": (lambda s: s.att[:, i], lambda s: np.full(len(s), np.nan)),
    }[spec.loop]
    target = start_value + spec.amplitude_rad
    if len(post) < 3:
        raise ValueError(f"{spec.name}: only {len(post)} telemetry samples after the step (is telemetry on?)")
    y0 = float(np.mean(signal(pre))) if len(pre) else start_value
    t = (post.tick - tick_step) * TICK_S
    y = signal(post)
    sm = M.step_metrics(t, y, target, y0=y0, t_step_s=0.0)
    ang = "deg_s" if spec.loop == "vel" else "deg"
    integ = "deg" if spec.loop == "vel" else "deg_s"
    metrics = {
        "amplitude_" + ang: spec.amplitude_rad * DEG,
        "rise_time_s": sm.rise_time_s,
        "overshoot_pct": sm.overshoot_pct,
        "settling_time_s": sm.settling_time_s,
        f"steady_state_error_{ang}": sm.steady_state_error * DEG,
        f"iae_{integ}": sm.iae * DEG,
        f"final_value_{ang}": sm.final_value * DEG,
        f"initial_value_{ang}": y0 * DEG,
        f"peak_value_{ang}": sm.peak_value * DEG,
    }
    metrics.update(_residuals(t, post, i, spec.loop))
    if spec.loop != "vel" and post.motor is not None:  # buzz at rest after the step (docs/analysis.md)
        from app.core.analysis.buzz import step_buzz_metrics

        metrics.update(step_buzz_metrics(t, post.motor[:, i], post.theta[:, i],
                                         ref(post) if spec.loop == "pos" else None))
    r = ref(post)
    series_out = {"t_s": t, "y": y * DEG, "ref": np.where(np.isnan(r), np.nan, r * DEG),
                  "target": np.full(t.size, target * DEG)}
    return TestResult(spec, metrics, check_limits(metrics, spec.limits), series_out,
                      ticks=(int(tick_step), int(post.tick[-1])))


def _residuals(t, post, i: int, loop: str) -> dict:
    """Oscillation over the last second: of the joint angle always (a rate step: about its
    straight line), of the camera attitude too for an attitude step (``residual_att_p2p_deg``);
    the verdict is the joint's (the encoder is what resolves a limit cycle)."""
    res = M.residual_oscillation(t, post.theta[:, i], resolution=ENCODER_COUNT_RAD,
                                 detrend=loop == "vel")
    out = {"residual_p2p_deg": res.p2p * DEG, "residual_freq_hz": res.freq_hz, "limit_cycle": res.limit_cycle}
    if loop == "att":
        att = M.residual_oscillation(t, post.att[:, i], resolution=ATT_LSB_RAD)
        out["residual_att_p2p_deg"] = att.p2p * DEG
        out["residual_att_freq_hz"] = att.freq_hz
    return out


class StepKind(TestKind):
    name = "step"
    summary = "a step of joint position, joint velocity or camera attitude"
    required = (("amplitude_deg", "amplitude_deg_s", "amplitude_rad", "amplitude_rad_s"),)
    summary_keys = ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_deg",
                    "steady_state_error_deg_s", "residual_p2p_deg", "residual_freq_hz")
    overlays = True
    span_modes = (("step, joint position", "pos"), ("step, joint velocity", "vel"),
                  ("step, camera attitude", "att"))

    def validate(self, spec: TestSpec) -> None:
        if spec.loop not in LOOPS:
            raise TestDefinitionError(f"unknown loop {spec.loop!r}; use pos, vel or att")
        if spec.amplitude_rad == 0:
            raise TestDefinitionError("step amplitude must not be zero")
        if spec.loop == "vel":
            if abs(spec.amplitude_rad) > MAX_RATE_STEP_RAD_S:
                raise TestDefinitionError(f"rate step {spec.amplitude_rad * DEG:g} deg/s is beyond "
                                          f"+/-{MAX_RATE_STEP_RAD_S * DEG:g} deg/s")
            return
        lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[axis_index(spec.axis)]]
        if abs(spec.amplitude_rad) > hi - lo:
            raise TestDefinitionError(f"step {spec.amplitude_rad * DEG:g} deg is wider than the {spec.axis} "
                                      f"joint range {lo * DEG:.0f}..{hi * DEG:.0f} deg")

    def check_runnable(self, spec: TestSpec) -> None:
        if spec.loop == "vel":
            return
        lo, hi = DEFAULT_JOINT_LIMITS_RAD[AXES[axis_index(spec.axis)]]
        if not lo <= spec.amplitude_rad <= hi:  # a run steps from level
            raise TestDefinitionError(f"step {spec.amplitude_rad * DEG:g} deg from level leaves the {spec.axis} "
                                      f"joint range {lo * DEG:.0f}..{hi * DEG:.0f} deg")

    def default_name(self, spec: TestSpec) -> str:
        unit = "deg/s" if spec.loop == "vel" else "deg"
        return f"{spec.loop} step {spec.axis} {spec.amplitude_rad * DEG:+g} {unit}"

    def json_fields(self, spec: TestSpec) -> dict:
        return {"loop": spec.loop}

    def run(self, engine, spec: TestSpec) -> TestResult:
        client = engine.client
        i = axis_index(spec.axis)
        mode = LOOPS[spec.loop]
        pose = start_pose(spec)
        if spec.loop == "att":
            client.set_setpoint("ATT", (0.0, 0.0, 0.0))
            start = np.zeros(3)
        else:
            client.set_setpoint("JPOS", tuple(pose))
            start = pose.copy() if spec.loop == "pos" else np.zeros(3)
        if spec.loop == "vel":
            # Reach the start pose, then hold zero rate in JVEL so the step starts from the
            # rate loop alone (a position loop's own rate reference would be in the record).
            hold = min(ticks(spec.pre_s), 30)
            engine.wait(ticks(spec.pre_s) - hold)
            zero = functools.partial(client.set_setpoint, "JVEL", (0.0, 0.0, 0.0))
            zero()
            tick_step = engine.wait(hold, keepalive=zero)
        else:
            tick_step = engine.wait(ticks(spec.pre_s))
        if not ticks(spec.pre_s):
            tick_step = engine.now()  # wait(0) returns no fresh tick
        target = start.copy()
        target[i] += spec.amplitude_rad
        engine.mark("test_start", spec, tick_step=tick_step, start_value=float(start[i]))
        client.set_setpoint(mode, tuple(target))
        keep = functools.partial(client.set_setpoint, mode, tuple(target)) if spec.loop == "vel" else None
        engine.wait(ticks(spec.duration_s), keepalive=keep)
        if spec.loop == "vel":
            # stop and hold where it is (the device also does this 0.5 s after the last $SP)
            client.set_setpoint("JVEL", (0.0, 0.0, 0.0))
        result = analyse_step(engine.series(tick_step - 100), spec, tick_step, float(start[i]))
        engine.mark("test_end", spec, metrics=result.as_json())
        return result

    def analyse(self, series, start: dict, end: dict) -> TestResult:
        spec = TestSpec.from_dict(start["spec"])
        return analyse_step(series, spec, int(start["tick_step"]), float(start["start_value"]))

    def measure_span(self, series, tick_from, tick_to, *, axis, loop, freq_hz=None) -> TestResult:
        w = series.window(tick_from, tick_to)
        i = axis_index(axis)
        ref = {"pos": w.theta_ref, "vel": w.omega_ref}.get(loop)
        if ref is not None:
            col = ref[:, i]
            ok = np.isfinite(col)
            if ok.sum() < 2:
                raise ValueError("no $R reference in that span")
            start, target = float(col[ok][0]), float(col[ok][-1])
        else:  # att: no reference on the wire; measure towards where it ended
            sig = w.att[:, i]
            n = max(1, sig.size // 10)
            start, target = float(sig[0]), float(np.mean(sig[-n:]))
        if abs(target - start) < 1e-3:  # 10 telemetry LSBs: anything smaller is noise, not a step
            raise ValueError("the reference does not change in that span: start it at a step")
        spec = TestSpec("step", axis=axis, loop=loop, amplitude_rad=target - start,
                        duration_s=(tick_to - tick_from) * TICK_S, pre_s=0.0, name=f"span {loop} {axis}")
        return analyse_step(series, spec, tick_from, start)

    def plot(self, result: TestResult, fig) -> bool:
        spec, s = result.spec, result.series
        ax = fig.subplots()
        ax.plot(s["t_s"], s["target"], "k--", lw=1, label="setpoint")
        if np.isfinite(s["ref"]).any():
            ax.plot(s["t_s"], s["ref"], "g-", lw=1, label="reference ($R)")
        ax.plot(s["t_s"], s["y"], "b-", lw=1.2, label="response")
        ax.set_xlabel("time since step [s]")
        ax.set_ylabel(f"{spec.axis} [{'deg/s' if spec.loop == 'vel' else 'deg'}]")
        return True

    def overlay(self, result: TestResult):
        s = result.series
        return [("response", s["t_s"], s["y"], False), ("setpoint", s["t_s"], s["target"], True)]


STEP = register(StepKind())
