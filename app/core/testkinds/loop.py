"""``loop``: the frequency response of an axis's velocity or position loop, and its margins.

For each direction the joint moves at a constant bias rate (so the friction keeps one sign
and the direction's gains are the ones measured) with a multisine on top of the loop's
reference: JVEL rate reference (``loop = "vel"``, lines 0.5-40 Hz) or JPOS angle reference
(``loop = "pos"``, a ramp plus lines 0.5-20 Hz), one line every 0.5 Hz of a 2 s period.
The joint crosses the span in legs, alternately in each direction: each leg is 0.6 s of
settling (the multisine already on) and one whole period, ``legs`` per direction (3), so the
bias may be three times faster than one long pass per direction would allow (more
excitation against the encoder's quantisation at the same travel).  The legs of one
direction are averaged (:func:`app.core.tuning.frf.estimate_loop`, one segment a leg);
``L`` comes from the reference and the response the loop closes on (``$R`` and ``$T``),
python-control the margins.

Bounds: the bias rate is the span / 3.1 s (each leg aims at its planned end, within
+/-10 % of that rate), at most :data:`MAX_BIAS_RAD_S` (the span keeps
0.25 rad from each limit: the factory pitch position loop limit-cycles by +/-0.12 rad); the
multisine's peak is 0.8 x the bias (vel: the rate reference never reverses) or
``amplitude_pos_rad`` (pos, default 1.5 deg).  The guard of :mod:`app.core.tuning.guard`
aborts with the motors off on saturated duty or rate, or a joint within 3 deg of a limit.
"""

from __future__ import annotations

import math

import numpy as np

from app.core.testkinds.base import DEG, TICK_S, TestDefinitionError, TestKind, TestResult, TestSpec, register
from app.core.tuning.frf import estimate_loop, line_indices, multisine, plot_bode
from app.core.tuning.guard import CHECK_TICKS, Guard
from protocol.types import AXES, DEFAULT_JOINT_LIMITS_RAD

N_PERIOD = 200          # ticks: 2 s, lines every 0.5 Hz
#: measured periods (legs) per direction
PERIODS = 3
#: settling at the start of each leg (ticks), the multisine already on
SETTLE_TICKS = 60
MARGIN_RAD = 0.25
N_LINES = 24
#: the bias rate is at most this (rad/s)
MAX_BIAS_RAD_S = 0.6
BAND_HZ = {"vel": (0.5, 40.0), "pos": (0.5, 20.0)}
#: seed stabilisation frequencies (Figs 3.9-3.11) and the sweep test's usual ones
STAB_HZ = {"yaw": 1.215, "roll": 2.0, "pitch": 5.0}
SWEEP_HZ = (0.5, 1.0, 2.0, 3.0, 4.0)


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return v


def analyse_loop(series, spec: TestSpec, runs: list[dict]) -> TestResult:
    """Margins per direction from the recorded ``runs`` (legs: ``tick_from``, ``periods``,
    ``direction``, ``ramp_per_tick``; the legs of one direction are averaged)."""
    i = AXES.index(spec.axis.upper())
    lines = line_indices(N_PERIOD, 1.0 / TICK_S, *BAND_HZ[spec.loop], N_LINES)
    per_dir, responses = {}, {}
    for direction in (1, -1):
        rs, ys = [], []
        for run in (r for r in runs if r["direction"] == direction):
            n = int(run.get("periods", PERIODS)) * N_PERIOD
            w = series.window(run["tick_from"], run["tick_from"] + n - 1)
            if spec.loop == "vel":
                r, y = w.omega_ref[:, i], w.omega[:, i]
            else:
                r, y = w.theta_ref[:, i], w.theta[:, i]
            ok = np.isfinite(r)
            r = np.where(ok, r, np.interp(np.arange(len(r)), np.nonzero(ok)[0], r[ok]))
            ramp = run.get("ramp_per_tick", 0.0) * (w.tick - w.tick[0])  # the position reference's bias ramp
            rs.append(r[:n] - ramp[:n] - np.mean(r[:n] - ramp[:n]))
            ys.append(y[:n] - ramp[:n] - np.mean(y[:n] - ramp[:n]))
        if not rs:
            continue
        resp = estimate_loop(np.concatenate(rs), np.concatenate(ys), fs_hz=1.0 / TICK_S, n_period=N_PERIOD,
                             lines=lines)
        d = "+" if direction > 0 else "-"
        responses[d] = resp
        m = resp.metrics()
        m["sensitivity_at_hz"] = {f"{f:g}": resp.sensitivity_at(f) for f in (STAB_HZ[spec.axis], *SWEEP_HZ)}
        per_dir[d] = m

    def worst(key, fn):
        vals = [m[key] for m in per_dir.values() if m[key] is not None and math.isfinite(m[key])]
        return fn(vals) if vals else math.nan

    f_stab = f"{STAB_HZ[spec.axis]:g}"
    s_stab = [m["sensitivity_at_hz"][f_stab] for m in per_dir.values()]
    metrics = {"phase_margin_deg": worst("phase_margin_deg", min), "gain_margin_db": worst("gain_margin_db", min),
               "ms": worst("ms", max), "crossover_hz": worst("crossover_hz", max),
               f"sensitivity_{f_stab}hz": max((v for v in s_stab if math.isfinite(v)), default=math.nan),
               "directions": _clean(per_dir)}
    result = TestResult(spec, metrics, [], {"responses": responses}, ticks=(runs[0]["tick_from"], runs[-1]["tick_to"]))
    return result


class LoopKind(TestKind):
    name = "loop"
    summary = "loop frequency response (multisine on the reference) and its margins, per direction"
    param_keys = {"amplitude_pos_rad": 1.5 / DEG, "legs": PERIODS}
    summary_keys = ("crossover_hz", "phase_margin_deg", "gain_margin_db", "ms")

    def validate(self, spec: TestSpec) -> None:
        if spec.loop not in BAND_HZ:
            raise TestDefinitionError(f"loop must be vel or pos, got {spec.loop!r}")
        if not 0 < float(spec.params["amplitude_pos_rad"]) <= 5 / DEG:
            raise TestDefinitionError("amplitude_pos_rad must be within 0..5 deg")
        legs = spec.params["legs"]
        if isinstance(legs, bool) or not isinstance(legs, int) or not 2 <= legs <= 8:
            raise TestDefinitionError(f"legs (measured periods per direction) must be an integer 2..8, got {legs!r}")

    def default_name(self, spec: TestSpec) -> str:
        return f"{spec.loop} loop {spec.axis}"

    def json_fields(self, spec: TestSpec) -> dict:
        return {"loop": spec.loop}

    def device_ticks(self, spec: TestSpec) -> int:
        return 2 * int(spec.params["legs"]) * (SETTLE_TICKS + N_PERIOD) + 170

    def run(self, engine, spec: TestSpec) -> TestResult:
        client = engine.client
        i = AXES.index(spec.axis.upper())
        lo_l, hi_l = DEFAULT_JOINT_LIMITS_RAD[AXES[i]]
        lo, hi = lo_l + MARGIN_RAD, hi_l - MARGIN_RAD
        n_leg = SETTLE_TICKS + N_PERIOD
        v0 = min((hi - lo) / (n_leg * TICK_S * 1.2), MAX_BIAS_RAD_S)
        travel = v0 * n_leg * TICK_S
        ends = {1: (lo + hi) / 2 + travel / 2, -1: (lo + hi) / 2 - travel / 2}
        lines = line_indices(N_PERIOD, 1.0 / TICK_S, *BAND_HZ[spec.loop], N_LINES)
        if spec.loop == "vel":
            ms = multisine(N_PERIOD, lines, 0.8 * v0)
        else:
            ms = multisine(N_PERIOD, lines, float(spec.params["amplitude_pos_rad"]))
        engine.mark("test_start", spec, tick_step=engine.now(), bias_rad_s=v0)
        guard = Guard(engine, i, (lo_l, hi_l), v0 + 0.8 * v0 + 2.0 + (2 * np.pi * 20 * float(
            spec.params["amplitude_pos_rad"]) if spec.loop == "pos" else 0.0), what=f"{spec.loop} loop {spec.axis}")
        start = np.zeros(3)
        start[i] = (lo + hi) / 2 - travel / 2  # the first (+) leg's travel centred in the span
        client.set_setpoint("JPOS", tuple(start))
        engine.wait(80)
        # rest on the rate loop alone first: the factory pitch position loop limit-cycles
        for _ in range(2):
            client.set_setpoint("JVEL", (0.0, 0.0, 0.0))
            engine.wait(20)
        runs = []
        for leg in range(2 * int(spec.params["legs"])):
            direction = 1 if leg % 2 == 0 else -1
            start[i] = float(engine.series(engine.now()).theta[-1, i])
            # each leg aims at its planned end, so the reversals' transients do not add up
            v = min(1.1 * v0, max(0.9 * v0, direction * (ends[direction] - start[i]) / (n_leg * TICK_S)))
            guard.rearm()
            k0 = engine.now()
            k = 0
            checked = 0
            while k < n_leg:
                # the reference is a function of the device tick (a command may cost a tick on some links)
                sp = start.copy()
                x = ms[(k - SETTLE_TICKS) % N_PERIOD]
                if spec.loop == "vel":
                    sp[i] = direction * v + x
                    client.set_setpoint("JVEL", tuple(sp))
                else:
                    sp[i] = start[i] + direction * v * k * TICK_S + x
                    client.set_setpoint("JPOS", tuple(sp))
                if (client.last_tick or 0) - k0 <= k:
                    engine.wait(1)
                k = (client.last_tick or 0) - k0
                if k - checked >= CHECK_TICKS:
                    guard.check()
                    checked = k
            runs.append({"direction": direction, "tick_from": int(k0 + SETTLE_TICKS + 1), "tick_to": int(engine.now()),
                         "periods": 1, "ramp_per_tick": direction * v * TICK_S if spec.loop == "pos" else 0.0})
        client.set_setpoint("JPOS", (0.0, 0.0, 0.0))
        engine.wait(50)
        result = analyse_loop(engine.series(runs[0]["tick_from"] - 10), spec, runs)
        engine.mark("test_end", spec, metrics=result.as_json(), runs=runs)
        return result

    def analyse(self, series, start: dict, end: dict) -> TestResult | None:
        runs = end.get("runs")
        return analyse_loop(series, TestSpec.from_dict(start["spec"]), runs) if runs else None

    def plot(self, result: TestResult, fig) -> bool:
        resp = {d: r for d, r in result.series.get("responses", {}).items() if len(r.freq_hz)}
        if not resp:
            return False
        plot_bode(resp, fig, f"{result.spec.name}, {' and '.join(resp)} direction{'s' if len(resp) > 1 else ''}")
        return True


LOOP = register(LoopKind())
