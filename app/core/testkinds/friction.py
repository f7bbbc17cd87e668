"""``friction``: identify Coulomb and viscous friction per direction, and breakaway, of one axis.

The joint is driven at constant rate (JVEL) from one end of a span to the other and back, at
five rates, over the same angles both ways; then, held at the span's centre, the duty is
ramped slowly from the gravity-holding duty in each direction until the joint breaks away.
The fit is :mod:`app.core.tuning.friction`; the torque comes from the duty, the supply voltage
the device reports and the motor model of the params file (``params["motor"]``, an
:class:`app.core.tuning.motor.AxisMotor` as a dict; a test file may give ``params_file``
instead, default ``assets/gimbal.toml``).

Bounds: the span keeps :data:`MARGIN_RAD` from the joint limits; the fastest rate is
:data:`RATE_SHARE` of the no-load rate (duty headroom for the loop) and at most a span per
second; the whole test fits ``params["budget_s"]`` (default 60 s) of device time.  The
:class:`app.core.tuning.guard.Guard` aborts with the motors off when duty or rate saturate
for more than 0.2 s or the joint comes within 3 deg of a limit.
"""

from __future__ import annotations

import math

import numpy as np

from app.core.testkinds.base import DEG, TICK_S, TestDefinitionError, TestKind, TestResult, TestSpec, register, ticks
from app.core.tuning.friction import Pass, breakaway, fit_friction, pass_bins
from app.core.tuning.guard import Guard, drive
from app.core.tuning.motor import AxisMotor, supply_voltage
from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD

#: distance kept from each joint limit by the constant-rate passes (rad, 9 deg)
MARGIN_RAD = 0.15
#: rates of the passes as fractions of the fastest
FRACTIONS = (0.4, 0.55, 0.7, 0.85, 1.0)
#: fastest pass rate as a share of the no-load rate at the reported supply
RATE_SHARE = 0.55
#: a pass lasts at least this long at the fastest rate (s)
MIN_PASS_S = 2.0
#: device time outside the passes: moves, holds, the two duty ramps (s)
OVERHEAD_S = 19.0
#: device time kept for the duty ramps and the moves after the passes (s)
RESERVE_S = 15.0
#: a duty ramp reaches twice the fitted Coulomb level in this time (s)
RAMP_S = 3.0
#: a ramp ends once the joint has moved this far (rad)
RAMP_TRAVEL_RAD = 0.1


def plan(motor: AxisMotor, vbat_v: float, limits: tuple[float, float], budget_s: float):
    """``(lo, hi, rates)``: the span and the pass rates (rad/s) of one cycle that fits the budget
    (the test repeats the cycle while another one fits)."""
    lo_l, hi_l = limits
    full = hi_l - lo_l - 2 * MARGIN_RAD
    centre = (lo_l + hi_l) / 2
    run_s = budget_s - OVERHEAD_S
    span = full
    while True:
        v_top = min(RATE_SHARE * motor.no_load_rate_rad_s(vbat_v), span / MIN_PASS_S)
        t = sum(2 * span / (f * v_top) + 0.2 for f in FRACTIONS)
        if t <= run_s or span <= 0.6:
            break
        span -= 0.05
    if span <= 0.3:
        raise TestDefinitionError(f"joint range {lo_l * DEG:.0f}..{hi_l * DEG:.0f} deg is too small for friction runs")
    return centre - span / 2, centre + span / 2, [f * v_top for f in FRACTIONS]


def bin_width(axis: str) -> float:
    """Angle bin of the fit: a whole pass for yaw (no gravity to resolve); on roll, whose rate
    loop hunts more and whose back-EMF damping is 16 times pitch's, 0.4 rad; 0.2 rad on pitch."""
    return {"yaw": 10.0, "roll": 0.4}.get(axis, 0.2)


def _hold_duty(engine, n: int = 30) -> np.ndarray:
    s = engine.series(engine.now() - n)
    return np.round(np.mean(s.motor, axis=0)) if len(s) and s.motor is not None else np.zeros(3)


def _move_to(engine, pose, i: int, s: float = 2.0) -> None:
    """JPOS to ``pose``, waiting until axis ``i`` is there (at most ``s``) and 0.4 s more."""
    engine.client.set_setpoint("JPOS", tuple(pose))
    for _ in range(int(s / 0.1)):
        engine.wait(10)
        last = engine.series(engine.now() - 1)
        if len(last) and abs(last.theta[-1, i] - pose[i]) < 0.02:
            break
    engine.wait(40)


def analyse_friction(series, spec: TestSpec, passes: list[Pass], ramps: list[dict], vbat_v: float) -> TestResult:
    """Fit and breakaway from the recorded telemetry of a friction test."""
    i = AXES.index(spec.axis.upper())
    motor = AxisMotor(**spec.params["motor"])
    th, om, duty, tick = series.theta[:, i], series.omega[:, i], series.motor[:, i], series.tick
    bins = np.vstack([pass_bins(tick, th, om, duty, p, motor, vbat_v, bin_width(spec.axis)) for p in passes])
    fit = fit_friction(spec.axis, bins, gravity=spec.axis != "yaw")
    for r in ramps:
        d = "pos" if r["direction"] > 0 else "neg"
        fit.breakaway_nm[d], fit.breakaway_se_nm[d] = breakaway(
            tick, th, duty, tick_from=r["tick_from"], tick_to=r["tick_to"], motor=motor, vbat_v=vbat_v,
            gravity_nm=fit.gravity_at(r["theta_rad"]), direction=r["direction"],
            gravity_se_nm=fit.gravity_se_at(r["theta_rad"]))
    metrics = fit.metrics()
    metrics["vbat_v"] = vbat_v
    sel = (tick >= passes[0].tick_from) & (tick <= (ramps[-1]["tick_to"] if ramps else passes[-1].tick_to))
    series_out = {"t_s": (tick[sel] - tick[sel][0]) * TICK_S, "y": th[sel] * DEG, "ref": om[sel] * DEG,
                  "bins": bins}
    span = (int(passes[0].tick_from), int(ramps[-1]["tick_to"] if ramps else passes[-1].tick_to))
    return TestResult(spec, metrics, [], series_out, ticks=span)


class FrictionKind(TestKind):
    name = "friction"
    summary = "friction identification: constant-rate JVEL passes both ways and duty ramps"
    param_keys = {"motor": {}, "budget_s": 60.0, "params_file": ""}
    summary_keys = ("tau_f_pos_nm", "tau_f_neg_nm", "mu_pos_nm_s_rad", "mu_neg_nm_s_rad", "residual_rms_nm",
                    "breakaway_pos_nm", "breakaway_neg_nm")

    def validate(self, spec: TestSpec) -> None:
        if not spec.params.get("motor"):  # a test file may name a params file instead (default assets/gimbal.toml)
            from app.core.tuning.motor import axis_motor

            try:
                spec.params["motor"] = axis_motor(spec.axis, spec.params.get("params_file") or None).as_dict()
            except ValueError as exc:
                raise TestDefinitionError(f"params_file: {exc}") from None
        try:
            AxisMotor(**spec.params["motor"])
        except TypeError:
            raise TestDefinitionError("motor must hold Kt, Ke, R, gear_efficiency, gear_ratio, V_nominal") from None
        budget = spec.params["budget_s"]
        if isinstance(budget, bool) or not isinstance(budget, (int, float)) or not 20.0 <= budget <= 600.0:
            raise TestDefinitionError("budget_s must be a number within 20..600 s")

    def default_name(self, spec: TestSpec) -> str:
        return f"friction {spec.axis}"

    def device_ticks(self, spec: TestSpec) -> int:
        return ticks(float(spec.params["budget_s"]))

    def run(self, engine, spec: TestSpec) -> TestResult:
        client = engine.client
        i = AXES.index(spec.axis.upper())
        motor = AxisMotor(**spec.params["motor"])
        status: list = []

        def listen(event, payload):
            if event == "status":
                status.append(payload)

        tick_start = engine.now()
        client.add_listener(listen)
        try:
            vbat, source = supply_voltage(client, status, motor.V_nominal)
        finally:
            client.remove_listener(listen)
        if source != "device":
            engine.note(f"no supply voltage in the device's status: using the params file's {vbat:g} V")
        limits = DEFAULT_JOINT_LIMITS_RAD[AXES[i]]
        try:
            dev = client.get_limits(spec.axis)
            limits = (max(limits[0], dev[0]), min(limits[1], dev[1]))
        except Exception:  # noqa: BLE001 - a link without limit queries keeps the protocol's defaults
            pass
        budget_s = float(spec.params["budget_s"])
        lo, hi, rates = plan(motor, vbat, limits, budget_s)
        engine.mark("test_start", spec, tick_step=tick_start, vbat_v=vbat, span_rad=[lo, hi], rates_rad_s=rates)
        pose = np.zeros(3)
        pose[i] = lo
        _move_to(engine, pose, i)
        guard = Guard(engine, i, limits, 1.5 * max(rates) + 0.5, what=f"friction {spec.axis}")
        passes: list[Pass] = []
        while True:  # whole cycles of the rates while another one fits the budget
            k0 = engine.now()
            passes += self._passes(engine, guard, i, lo, hi, rates)
            used_s, cycle_s = (engine.now() - tick_start) * TICK_S, (engine.now() - k0) * TICK_S
            if used_s + cycle_s + RESERVE_S > budget_s:
                break
        client.set_setpoint("JVEL", (0.0, 0.0, 0.0))
        centre = np.zeros(3)
        centre[i] = (lo + hi) / 2
        _move_to(engine, centre, i)
        s = engine.series(tick_start)
        pre = fit_friction(spec.axis, np.vstack([pass_bins(s.tick, s.theta[:, i], s.omega[:, i], s.motor[:, i], p,
                                                           motor, vbat, bin_width(spec.axis)) for p in passes]),
                           gravity=spec.axis != "yaw")
        ramps = []
        for direction in (1, -1):
            ramps.append(self._ramp(engine, guard, i, motor, vbat, pre, direction))
            _move_to(engine, centre, i, 1.5)
        _move_to(engine, np.zeros(3), i, 1.5)
        result = analyse_friction(engine.series(tick_start), spec, passes, ramps, vbat)
        result.metrics["device_s"] = (engine.now() - tick_start) * TICK_S
        engine.mark("test_end", spec, metrics=result.as_json(), passes=[p.as_dict() for p in passes], ramps=ramps,
                    vbat_v=vbat)
        return result

    @staticmethod
    def _passes(engine, guard: Guard, i: int, lo: float, hi: float, rates) -> list[Pass]:
        client = engine.client
        passes = []
        guard.rearm()
        for rate in rates:
            for direction, end in ((1, hi), (-1, lo)):
                v = np.zeros(3)
                v[i] = direction * rate

                def crossed(end=end, direction=direction, rate=rate) -> bool:
                    s = engine.series(engine.now())
                    return bool(len(s)) and direction * (s.theta[-1, i] + direction * rate * 0.03 - end) >= 0

                k0 = engine.now()
                drive(engine, guard, lambda _k, v=v: client.set_setpoint("JVEL", tuple(v)),
                      ticks(1.5 * (hi - lo) / rate + 1.0), crossed)
                passes.append(Pass(direction, float(rate), int(k0), int(engine.now())))
        return passes

    @staticmethod
    def _ramp(engine, guard: Guard, i: int, motor: AxisMotor, vbat: float, pre, direction: int) -> dict:
        client = engine.client
        # rest on the rate loop alone (a position loop may hunt or limit-cycle around its target)
        guard.rearm()
        drive(engine, guard, lambda _k: client.set_setpoint("JVEL", (0.0, 0.0, 0.0)), 60)
        hold = _hold_duty(engine)
        s = engine.series(engine.now() - 5)
        theta0 = float(np.mean(s.theta[:, i]))
        d_g = motor.duty_for_torque(pre.gravity_at(theta0), vbat)
        level = max(pre.values["tau_f_pos" if direction > 0 else "tau_f_neg"], 0.01)
        rate_permille_s = motor.duty_for_torque(2 * level, vbat) / RAMP_S

        def send(k: int) -> None:
            duty = hold.copy()
            duty[i] = round(d_g + direction * rate_permille_s * k * TICK_S)
            client.set_setpoint("DUTY", tuple(float(x) for x in np.clip(duty, -1000, 1000)))

        def moved() -> bool:
            last = engine.series(engine.now())
            return bool(len(last)) and abs(last.theta[-1, i] - theta0) > RAMP_TRAVEL_RAD

        guard.rearm()
        k0 = engine.now()
        drive(engine, guard, send, ticks(RAMP_S * 1.2), moved, resend_ticks=1)
        k1 = engine.now()
        return {"direction": direction, "tick_from": int(k0), "tick_to": int(k1), "theta_rad": theta0}

    def analyse(self, series, start: dict, end: dict) -> TestResult | None:
        spec = TestSpec.from_dict(start["spec"])
        passes = [Pass(**p) for p in end.get("passes", [])]
        if not passes:
            return None
        return analyse_friction(series, spec, passes, end.get("ramps", []), float(end["vbat_v"]))

    def plot(self, result: TestResult, fig) -> bool:
        bins = result.series.get("bins")
        if bins is None or not len(bins):
            return False
        m = result.metrics
        ax = fig.subplots()
        a, b = m["gravity_sin_nm"], m["gravity_cos_nm"]
        d, w, tau, s, c, acc = bins.T
        friction = tau - (a * s + b * c + m["inertia_kg_m2"] * acc)
        ax.plot(d * w, friction, "o", ms=3, label="bins, gravity removed")
        for sign, d_ in ((1, "pos"), (-1, "neg")):
            tf, mu = m[f"tau_f_{d_}_nm"], m[f"mu_{d_}_nm_s_rad"]
            x = np.linspace(0, max(w) * 1.05, 10)
            ax.plot(sign * x, sign * (tf + mu * x), "k-", lw=1)
        for key, sign in (("breakaway_pos_nm", 1), ("breakaway_neg_nm", -1)):
            if math.isfinite(m.get(key, math.nan)):
                ax.plot([0], [sign * m[key]], "rx", ms=8, label="breakaway" if sign > 0 else None)
        ax.set_xlabel(f"{result.spec.axis} joint rate [rad/s]")
        ax.set_ylabel("friction torque [N m]")
        return True


FRICTION = register(FrictionKind())
