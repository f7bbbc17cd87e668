"""``kardan tune``: identify, design, measure, verify (issue 11 part 3).

1. identify: per axis and direction a ``duty_step`` run (three duty levels chosen from the
   params file's motor constants and the supply voltage the device reports), fitted by
   :func:`app.core.tuning.plant_id.fit_plant`;
2. design: the velocity PI per direction by MIGO on that model
   (:func:`app.core.tuning.design.design_axis`);
3. measure: a ``loop`` test (JVEL, multisine) per axis with those PIs; the plant model is
   refined on the measured response and the cascade designed again on the refined model and
   the measured lines together (:func:`app.core.tuning.loopfit.design_axis_measured`; under
   ``stabilise`` one set for both directions when one meets the rule on both); the
   proposed velocity PIs are measured once more: the margins reported are those measured
   (``margins``; the model's in ``margins_model``).  With what the budget leaves, the loops
   are refined on their own measurements (:func:`refine_loops`: first the axes with a loop
   that misses PM >= 45 deg, Ms <= 1.6 or GM >= 6 dB where the band has a phase crossover,
   designed down; then, the lowest stabilisation frequency first, up: designed again on the
   measurement, or a measured :func:`step_up`); a loop that still misses gets its K and
   integral gain scaled by the largest of :data:`BACKOFF_STEPS` at which the measured
   response, scaled so, meets them, and is measured again when the budget allows
   (otherwise the scaled measured response is reported: ``scaled_from_measurement``);
   the position P of each axis is one level of :data:`K_POS_LEVELS` below the largest at
   which the axis does not hunt at rest after a small step (``hunt`` kind, :func:`search_position`);
4. verify: the seed test file with the present set and with the proposed set, side by side
   (two recorded runs, the A/B pair of the Runs panel); between the two, yaw's P is chosen
   against the present run's measured residual (:mod:`app.core.tuning.residual_probe`:
   the test file's yaw stabilisation test at the rule's P, then at the edge or one level
   lower); the proposed set passes when every
   position step settles in the 2 % band with overshoot <= 10 %, no limit cycle, and every
   stabilisation residual is no worse than the present set's.

The present set is put back after the measurements and the verification; the proposed set
stays in RAM only with ``apply`` and only when the verification passed (``save`` also
stores it).  The public entry point is :func:`run_tune` (keyword arguments only are added).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.core.jobs import JobCancelled
from app.core.testkinds import DEG, TestSpec
from app.core.tuning.guard import ExperimentAborted
from app.core.tuning.refine import (
    any_missing,
    backoff_factor,
    loop_metrics,
    misses,
    refine_loops,
    scaled_response,
    td_limit,
)
from protocol.types import AXES, Gain, GainKey, all_gain_keys

#: start angles (rad) of the positive and negative runs, inside the joint limits with room;
#: roll and pitch runs cross level so that an unbalanced joint's gravity torque averages out
START_RAD = {"yaw": (-1.0, 1.0), "roll": (-0.35, 0.35), "pitch": (-0.35, 0.35)}
#: target no-load rates of the three levels (rad/s): slow enough to stay linear and in range
LEVEL_RATES_RAD_S = (0.5, 0.9, 1.3)
SEED_TESTS = "assets/tests/seed.toml"
#: device-time budget of a whole tune (s; issue 11: the whole gimbal in at most 5 min)
BUDGET_S = 300.0
#: legs per direction of the design (first) and of the proposed set's loop measurement
DESIGN_LEGS = 2
MEASURE_LEGS = 3
#: device time a verification run takes beyond its tests' own (s per test: moves, marks)
VERIFY_OVERHEAD_S = 0.15
#: hunting probes kept in the budget (a bisection over K_POS_LEVELS takes at most four)
HUNT_PROBES = 4
AXES_ALL = ("yaw", "roll", "pitch")


def verify_s(specs) -> float:
    """Device time of one run of the test file ``specs`` (s)."""
    return sum(t.device_ticks() for t in specs) * 0.01 + VERIFY_OVERHEAD_S * len(specs)


def reserve_s(specs, axes=AXES_ALL) -> float:
    """Device time kept after the loop measurements: the hunting probes, the stabilisation
    runs that choose yaw's P (:mod:`app.core.tuning.residual_probe`) and two runs of the test
    file ``specs`` (s; a partial third run with an axis kept is made only when what is left
    allows it)."""
    from app.core.testkinds.hunt import HUNT
    from app.core.tuning.residual_probe import probe_s

    hunts_s = HUNT_PROBES * HUNT.device_ticks(TestSpec("hunt", params=dict(HUNT.param_keys))) * 0.01
    return hunts_s + probe_s(specs, axes, VERIFY_OVERHEAD_S) + 2 * verify_s(specs)


def loop_s(legs: int) -> float:
    """Device time of one velocity-loop measurement with ``legs`` legs per direction (s)."""
    from app.core.testkinds.loop import LOOP

    return LOOP.device_ticks(TestSpec("loop", axis="yaw", loop="vel", params={"legs": legs})) * 0.01


@dataclass
class TuneOutcome:
    models: dict[str, Any] = field(default_factory=dict)
    present: dict[GainKey, Gain] = field(default_factory=dict)
    proposed: dict[GainKey, Gain] = field(default_factory=dict)
    margins: dict[str, Any] = field(default_factory=dict)
    verify: dict[str, Any] = field(default_factory=dict)
    passed: bool = False
    applied: bool = False
    saved: bool = False
    sessions: list[str] = field(default_factory=list)
    device_s: float = 0.0
    #: axes whose tuned gains lost the A/B and that keep the present ones in the proposal
    kept_present: list[str] = field(default_factory=list)
    #: the model's margins of the proposed loops (``margins`` holds the measured VEL ones)
    margins_model: dict[str, Any] = field(default_factory=dict)
    #: every loop measurement: ``{"stage", "axis", "gains", "directions"}``
    loops: list[dict] = field(default_factory=list)
    #: velocity loops whose gains were scaled back after a measurement (``VEL.AXIS.DIR``: factor)
    backoff: dict[str, float] = field(default_factory=dict)
    #: loops whose measured margins miss the targets in the end
    unmet: list[str] = field(default_factory=list)
    #: backed-off loops whose reported margins are the measured response scaled (no budget to measure again)
    scaled_from_measurement: list[str] = field(default_factory=list)
    #: margins of tuned loops that lost the A/B (their axes keep the present gains)
    margins_rejected: dict[str, Any] = field(default_factory=dict)
    #: what went differently (a refused fit, ...)
    notes: list[str] = field(default_factory=list)
    #: the hunting probes of the position-gain search (per probe: axis -> k_pos, residual, hunting)
    hunts: list[dict] = field(default_factory=list)
    #: per axis the index in K_POS_LEVELS of the largest P that did not hunt (-1: none)
    hunt_edges: dict[str, int] = field(default_factory=dict)
    #: the stabilisation runs that chose yaw's P (axis, k_pos, residual_peak_deg, present_deg)
    residual_probes: list[dict] = field(default_factory=list)
    #: the measured frequency response behind each ``margins`` entry of a velocity loop
    #: (``VEL.AXIS.DIR``: :class:`app.core.tuning.frf.LoopResponse`; for the window's Bode view, not in JSON)
    loop_responses: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict:
        def gains(s):
            return {str(k): {"K": g.K, "Ti_s": g.Ti_s, "Td_s": g.Td_s} for k, g in sorted(s.items())}

        return {"models": self.models, "present": gains(self.present), "proposed": gains(self.proposed),
                "margins": self.margins, "verify": self.verify, "passed": self.passed, "applied": self.applied,
                "saved": self.saved, "kept_present": self.kept_present, "sessions": self.sessions,
                "device_s": round(self.device_s, 2), "margins_model": self.margins_model, "loops": self.loops,
                "backoff": self.backoff, "unmet": self.unmet, "hunts": self.hunts,
                "residual_probes": self.residual_probes,
                "scaled_from_measurement": self.scaled_from_measurement, "notes": self.notes,
                "margins_rejected": self.margins_rejected,
                "margins_source": "VEL: measured on the gimbal (loop test, multisine, python-control); "
                                  "POS: computed from the velocity plant refined on the measured loop "
                                  "(the P itself: one level below the largest that does not hunt on the gimbal)"}


def identify_specs(axes, *, gear_ratio, Ke: float, V_batt: float) -> list[TestSpec]:
    """The ``duty_step`` runs of :func:`run_tune`'s identification (bounded, see the kind)."""
    from app.core.tuning.plant_id import duty_levels

    specs = []
    for axis in axes:
        i = AXES.index(axis.upper())
        levels = duty_levels(i, gear_ratio[i], Ke, V_batt, rates_rad_s=LEVEL_RATES_RAD_S)
        for sign, start in zip((1, -1), START_RAD[axis], strict=True):
            specs.append(TestSpec("duty_step", axis=axis, pre_s=1.0, name=f"identify {axis} {'+' if sign > 0 else '-'}",
                                  params={"duties": [round(sign * 1000 * d) for d in levels], "start_rad": start}))
    return specs


def design_set(models: dict[str, Any], present: dict[GainKey, Gain], objective: str):
    """The proposed set (present values for axes not tuned) and the design margins."""
    from app.core.tuning.design import design_axis

    proposed = dict(present)
    report: dict[str, Any] = {}
    for axis, pair in models.items():
        vel, k_pos, pos_m = design_axis(pair, objective)
        for d, (gain, m) in vel.items():
            proposed[GainKey("VEL", axis.upper(), d)] = gain
            report[f"VEL.{axis.upper()}.{d}"] = m.as_json()
        for d in ("P", "N"):
            proposed[GainKey("POS", axis.upper(), d)] = Gain(k_pos, 0.0, 0.0)
            if pos_m.get(d) is not None:
                report[f"POS.{axis.upper()}.{d}"] = pos_m[d].as_json()
    return proposed, report


def verdict(present_doc: dict, proposed_doc: dict) -> tuple[bool, list[dict]]:
    """Side-by-side rows of the two seed runs and whether the proposed set passes."""
    rows, ok = [], True
    for a, b in zip(present_doc.get("tests", []), proposed_doc.get("tests", []), strict=False):
        row = {"name": b["name"], "kind": b["kind"], "axis": b.get("axis")}
        for key in ("overshoot_pct", "settling_time_s", "limit_cycle", "residual_p2p_deg", "residual_peak_deg",
                    "attenuation_db"):
            if key in b:
                row[key] = {"present": a.get(key), "proposed": b.get(key)}
        fails = []
        if b["kind"] == "step" and b.get("loop") == "pos":
            if b.get("settling_time_s") is None:
                fails.append("does not settle in the 2 % band")
            if (b.get("overshoot_pct") or 0.0) > 10.0:
                fails.append("overshoot above 10 %")
            if b.get("limit_cycle"):
                fails.append("limit cycle")
        if b["kind"] == "stabilise":
            pa, pb = a.get("residual_peak_deg"), b.get("residual_peak_deg")
            if pa is not None and pb is not None and pb > pa * 1.02:
                fails.append("stabilisation residual worse than the present set's")
            if pa and pb is not None:
                row["residual_change_pct"] = round(100.0 * (pb - pa) / pa, 1)
        row["failures"] = fails
        ok = ok and not fails
        rows.append(row)
    return ok and bool(rows), rows


#: time constant (s) and dead zone (unit duty) of the nominal model
NOMINAL_TAU_S = 0.01
NOMINAL_D0 = 0.05


def nominal_model(spec, *, gear_ratio, Ke: float, V_batt: float):
    """The velocity plant a params file's motor constants give for ``spec``'s axis and
    direction (no-load rate per duty ``V / (a Ke)``, :data:`NOMINAL_TAU_S`), used when the
    duty-step fit is refused."""
    from app.core.tuning.plant_id import PlantModel

    i = AXES.index(spec.axis.upper())
    direction = "P" if sum(spec.params["duties"]) >= 0 else "N"
    return PlantModel(spec.axis, direction, float(V_batt / (gear_ratio[i] * Ke)), NOMINAL_D0, NOMINAL_TAU_S, 0,
                      math.nan, (), 0.0, "motor constants")


def _checked(result):
    if result.cancelled:
        raise RuntimeError(f"tune cancelled: {result.cancelled}")
    if result.metrics.get("aborted"):
        raise RuntimeError(f"tune aborted in {result.spec.name}: {result.metrics['aborted']}")
    return result


def _identify(engine, spec):
    """Run one ``duty_step`` and fit it; when friction or gravity held the joint at the low
    levels (no fit), once more with the duties 1.8 times larger (capped at the kind's bound)."""
    from app.core.tuning.plant_id import fit_plant

    try:
        return fit_plant(_checked(engine.run(spec)))
    except ValueError as exc:
        cap = float(spec.params["max_duty_permille"])
        duties = [max(-cap, min(cap, round(d * 1.8))) for d in spec.params["duties"]]
        engine.note(f"{spec.name}: {exc}; again with duties {duties} permille")
        again = TestSpec("duty_step", axis=spec.axis, pre_s=spec.pre_s, name=f"{spec.name} (larger)",
                         params={**spec.params, "duties": duties})
        return fit_plant(_checked(engine.run(again)))


def read_gains(client) -> dict[GainKey, Gain]:
    return {k: client.get_gain(k) for k in all_gain_keys()}


class _Measure:
    """Loop measurements of velocity PIs on the device (JVEL multisine, ``loop`` kind)."""

    def __init__(self, client, engine, out: TuneOutcome, t0: int) -> None:
        self.client, self.engine, self.out, self.t0 = client, engine, out, t0

    def used_s(self) -> float:
        return ((self.client.last_tick or 0) - self.t0) * 0.01

    def legs_left(self, until_s: float) -> int:
        """Legs per direction of a measurement that ends by ``until_s`` of device time:
        :data:`MEASURE_LEGS`, else :data:`DESIGN_LEGS` (a shorter, noisier one), else 0."""
        for legs in (MEASURE_LEGS, DESIGN_LEGS):
            if self.used_s() + loop_s(legs) <= until_s:
                return legs
        return 0

    def __call__(self, axis: str, gains: dict[str, Gain], legs: int, stage: str) -> dict[str, Any]:
        from app.core.testkinds.loop import LOOP

        A = axis.upper()
        for d, g in gains.items():
            self.client.set_gain(GainKey("VEL", A, d), g)
        spec = TestSpec("loop", axis=axis, loop="vel", name=f"tune {stage}: vel loop {axis}", params={"legs": legs})
        try:
            result = _checked(self.engine.run(spec))
        except ExperimentAborted as exc:
            raise RuntimeError(f"tune aborted in {spec.name}: {exc}") from None
        resp = result.series["responses"]
        by_dir = {("P" if k == "+" else "N"): v for k, v in resp.items()}
        self.out.loops.append({"stage": stage, "axis": axis, "device_ticks": LOOP.device_ticks(spec),
                               "gains": {d: [g.K, g.Ti_s, g.Td_s] for d, g in gains.items()},
                               "directions": {d: loop_metrics(r) for d, r in by_dir.items()}})
        return by_dir


#: position gains the hunting search tries (1/s)
K_POS_LEVELS = (16.0, 20.0, 25.0, 32.0, 40.0, 50.0, 63.0, 80.0, 100.0, 125.0, 160.0)


def search_position(engine, client, out: TuneOutcome, axes) -> dict[str, float]:
    """Per axis the position P one level of :data:`K_POS_LEVELS` below the largest at which it
    does not hunt after a small step (``hunt`` test kind, all axes at once, the proposed
    velocity PIs in place): a bisection per axis, about four probes.  An axis that hunts at every level gets the
    lowest (and an entry in ``out.unmet``)."""
    from app.core.gains import apply_and_confirm

    lo = {a: -1 for a in axes}
    hi = {a: len(K_POS_LEVELS) for a in axes}
    apply_and_confirm(client, out.proposed)
    while True:
        probing = {a: (lo[a] + hi[a]) // 2 for a in axes if hi[a] - lo[a] > 1}
        if not probing:
            break
        for a, k in probing.items():
            for d in ("P", "N"):
                client.set_gain(GainKey("POS", a.upper(), d), Gain(K_POS_LEVELS[k], 0.0, 0.0))
        levels = ", ".join(f"{a} {K_POS_LEVELS[k]:g}" for a, k in probing.items())
        spec = TestSpec("hunt", name=f"tune: hunting at P {levels}", params={"axes": tuple(probing)})
        result = _checked(engine.run(spec))
        out.hunts.append({a: {"k_pos": K_POS_LEVELS[k], **result.metrics["axes"][a]} for a, k in probing.items()})
        for a, k in probing.items():
            if result.metrics["axes"][a]["hunting"]:
                hi[a] = k
            else:
                lo[a] = k
    found = {}
    out.hunt_edges.update(lo)
    for a in axes:
        if lo[a] < 0:
            out.unmet.append(f"POS.{a.upper()}: hunts at every P tried (down to {K_POS_LEVELS[0]:g})")
        # one level below the largest calm one: the probe's 10 deg step is not every move
        found[a] = K_POS_LEVELS[max(lo[a] - 1, 0)]
    return found


def measure_and_design(client, engine, out: TuneOutcome, models: dict[str, list], objective: str,
                       t0: int, budget_s: float, keep_s: float) -> dict[str, list]:
    """Stages 2 and 3 of the module docstring: fills ``out.proposed`` (VEL and POS of the tuned
    axes), ``out.margins`` (measured VEL, model POS), ``margins_model``, ``loops``, ``backoff``,
    ``hunts``; returns the refined models per axis."""
    from app.core.testkinds.loop import STAB_HZ
    from app.core.tuning.design import design_axis, margins, scaled, velocity_loop
    from app.core.tuning.loopfit import design_axis_measured, refine_model

    measure = _Measure(client, engine, out, t0)
    refined_all, finals, gains_all, td_all = {}, {}, {}, {}
    for axis, pair in models.items():
        vel0, _, _ = design_axis(pair, objective)
        first = measure(axis, {d: g for d, (g, _) in vel0.items()}, DESIGN_LEGS, "design")
        refined = [refine_model(m, first[m.direction], vel0[m.direction][0]) if m.direction in first else m
                   for m in pair]
        measured = {d: [(first[d], vel0[d][0])] for d in first}
        td_all[axis] = td_max = {m.direction: td_limit(m, r) for m, r in zip(pair, refined, strict=True)}
        vel, _, _ = design_axis_measured(refined, measured, objective, STAB_HZ[axis], td_max_s=td_max)
        gains_all[axis] = {d: g for d, (g, _) in vel.items()}
        finals[axis] = measure(axis, gains_all[axis], MEASURE_LEGS, "proposed")
        refined_all[axis] = refined
    # what the budget leaves: first the axes with a loop that misses a target (down), then
    # the others up, the lowest stabilisation frequency first (yaw: there the low-frequency
    # gain is the residual's and the margin over the hardware set is the smallest)
    order = sorted(models, key=lambda a: STAB_HZ[a])
    for climb in (False, True):
        todo = [a for a in order if climb or any_missing(finals[a], gains_all[a])]
        # settling down, each axis still to come keeps a short (DESIGN_LEGS) measurement
        for i, axis in enumerate(todo):
            gains_all[axis], finals[axis] = refine_loops(
                measure, axis, refined_all[axis], gains_all[axis], finals[axis], objective, td_all[axis],
                climb=climb, reserve_s=keep_s + (0.0 if climb else loop_s(DESIGN_LEGS) * (len(todo) - i - 1)),
                budget_s=budget_s)
    for axis in models:
        A, gains, final = axis.upper(), gains_all[axis], finals[axis]
        # what still misses gets K and K Ts/Ti scaled down together, the factor computed on the
        # measured response (L scales with C); measured again when the budget allows
        factors = {d: backoff_factor(r) for d, r in final.items()}
        if any(f < 1.0 for f in factors.values()):
            for d, f in factors.items():
                if f < 1.0:
                    gains[d] = scaled(gains[d], f)
                    out.backoff[f"VEL.{A}.{d}"] = f
            legs = measure.legs_left(budget_s - keep_s)
            if legs:
                final = measure(axis, gains, legs, "backoff")
            else:
                final = {d: scaled_response(r, factors[d]) for d, r in final.items()}
                out.scaled_from_measurement.extend(f"VEL.{A}.{d}" for d, f in factors.items() if f < 1.0)
        for d, g in gains.items():
            out.proposed[GainKey("VEL", A, d)] = g
        finals[axis] = final
    k_pos = search_position(engine, client, out, tuple(models))
    for axis, refined in refined_all.items():
        A = axis.upper()
        out.models.update({f"{m.axis}.{m.direction}": m.as_json() for m in refined})
        set_position(out, axis, refined, k_pos[axis])
        for m in refined:
            d = m.direction
            g = out.proposed[GainKey("VEL", A, d)]
            out.margins_model[f"VEL.{A}.{d}"] = margins(velocity_loop(m, g)).as_json()
            if d in finals[axis]:
                out.margins[f"VEL.{A}.{d}"] = lm = loop_metrics(finals[axis][d])
                out.loop_responses[f"VEL.{A}.{d}"] = finals[axis][d]
                if misses(lm):
                    out.unmet.append(f"VEL.{A}.{d}: {'; '.join(misses(lm))}")
            else:
                out.unmet.append(f"VEL.{A}.{d}: not measured")
    return refined_all


def set_position(out: TuneOutcome, axis: str, refined, k_pos: float) -> None:
    """The proposed position P of ``axis`` and its ``POS`` margins (the refined models' loop)."""
    from app.core.tuning.design import margins, position_loop

    A = axis.upper()
    for m in refined:
        d = m.direction
        out.proposed[GainKey("POS", A, d)] = Gain(k_pos, 0.0, 0.0)
        out.margins_model[f"POS.{A}.{d}"] = out.margins[f"POS.{A}.{d}"] = margins(
            position_loop(m, out.proposed[GainKey("VEL", A, d)], k_pos)).as_json()


def restore(client, gains: dict[GainKey, Gain]) -> None:
    """Write ``gains`` back, also after a cancel (a job's guarded client refuses writes then:
    its raw client does not)."""
    from app.core.gains import apply_and_confirm

    apply_and_confirm(getattr(client, "raw", client), gains)


def run_tune(client, *, axes=("yaw", "roll", "pitch"), objective: str = "stabilise", params=None,
             apply: bool = False, save: bool = False, link: str = "sim", log_dir=None, progress=None,
             token=None, tests_path: str | Path = SEED_TESTS, budget_s: float = BUDGET_S) -> TuneOutcome:
    """Identify, design, measure and verify on ``client`` (see the module docstring); returns a
    :class:`TuneOutcome`.  ``token`` (a job's cancel token) cancels it: RuntimeError
    ``tune cancelled: ...``, the present set written back."""
    from app.core.experiments import TestEngine, load_test_file
    from app.core.gains import apply_and_confirm
    from app.core.testrun import run_tests
    from app.core.tuning.residual_probe import choose_positions
    from plant.params import load_params

    p = load_params(params)
    meta, specs = load_test_file(tests_path)  # before the measurements: a bad file costs nothing
    out = TuneOutcome()
    t0 = client.last_tick or client.wait_ticks(1)
    out.present = read_gains(client)
    out.proposed = dict(out.present)
    status = getattr(client, "last_status", None)
    v_batt = status.vbat_v if status is not None and status.vbat_v > 1.0 else p.V_batt

    def stage(lo, hi, label):
        return None if progress is None else (lambda f, text: progress(lo + (hi - lo) * f, f"{label}: {text}"))

    engine = TestEngine(client, progress=stage(0.0, 0.1, "identify"), token=token)
    models: dict[str, list] = {}
    try:
        for spec in identify_specs(axes, gear_ratio=p.motor.gear_ratio, Ke=p.motor.Ke, V_batt=v_batt):
            try:
                model = _identify(engine, spec)
            except ValueError as exc:
                # gravity or friction spoils the open-loop fit: start from the motor constants,
                # the loop measurement refines the model (closed loop, gravity held)
                model = nominal_model(spec, gear_ratio=p.motor.gear_ratio, Ke=p.motor.Ke, V_batt=v_batt)
                engine.note(f"{exc}; starting from the motor constants ({model.K_rad_s:.3g} rad/s per duty)")
                out.notes.append(str(exc))
            models.setdefault(spec.axis, []).append(model)
        out.models = {f"{m.axis}.{m.direction}": m.as_json() for pair in models.values() for m in pair}
        engine.progress = stage(0.1, 0.45, "measure loops")
        refined_all = measure_and_design(client, engine, out, models, objective, t0, budget_s,
                                         reserve_s(specs, tuple(models)))
    except JobCancelled as exc:
        raise RuntimeError(f"tune cancelled: {exc.reason}") from None
    finally:
        engine.close()
        restore(client, out.present)
    docs = {}

    def verify(name, gains, lo, hi, tests=None):
        apply_and_confirm(client, gains)
        run = run_tests(client, tests or specs, link=link, log_dir=log_dir, title=f"tune verify: {name} set",
                        file_meta=meta, progress=stage(lo, hi, f"verify {name}"), token=token, plots=False)
        if run.cancelled:
            raise RuntimeError(f"tune cancelled: {run.cancelled}")
        docs[name] = run.doc
        out.sessions.append(str(run.session))

    def fits(seconds: float) -> bool:
        return ((client.last_tick or 0) - t0) * 0.01 + seconds + verify_s(specs) <= budget_s

    try:
        verify("present", out.present, 0.45, 0.65)
        probe_engine = TestEngine(client, progress=stage(0.65, 0.7, "yaw P against the present residual"), token=token)
        try:
            changed = choose_positions(probe_engine, client, out, specs, tuple(models), docs["present"],
                                       out.hunt_edges, K_POS_LEVELS, fits)
        except JobCancelled as exc:
            raise RuntimeError(f"tune cancelled: {exc.reason}") from None
        finally:
            probe_engine.close()
        for axis, k in changed.items():
            set_position(out, axis, refined_all[axis], k)
        verify("proposed", out.proposed, 0.7, 0.95)
        out.passed, rows = verdict(docs["present"], docs["proposed"])
        failing = {row["axis"] for row in rows if row["failures"]}
        kept = [a for a in axes if a in failing]
        redo = [t for t in specs if t.axis not in kept]
        redo_s = sum(t.device_ticks() for t in redo) * 0.01
        if kept and len(kept) < len(axes) and ((client.last_tick or 0) - t0) * 0.01 + redo_s <= budget_s:
            # axes whose tuned gains lose to the present ones keep theirs; the tests of the
            # other axes run again with that mix (the kept axes' rows are the present set's)
            out.proposed = {k: (out.present[k] if k.axis.lower() in kept else g) for k, g in out.proposed.items()}
            out.kept_present = kept
            verify("proposed", out.proposed, 0.95, 1.0, redo)
            for key in [k for k in out.margins if k.split(".")[1].lower() in kept]:
                # the kept axes' margins were those of the tuned gains, which are not proposed
                out.margins_rejected[key] = out.margins.pop(key)
            out.unmet = [u for u in out.unmet if u.split(".")[1].split(":")[0].lower() not in kept]
            out.unmet += [f"{a.upper()}: the present gains kept (their margins were not measured)" for a in kept]
            again = {t["name"]: t for t in docs["proposed"].get("tests", [])}
            docs["proposed"]["tests"] = [again.get(t["name"], t) for t in docs["present"].get("tests", [])]
            out.passed, rows = verdict(docs["present"], docs["proposed"])
    finally:
        restore(client, out.present)
    out.verify = {"tests": rows, "present_session": out.sessions[0], "proposed_session": out.sessions[-1]}
    if out.passed and (apply or save):
        apply_and_confirm(client, out.proposed)
        out.applied = True
        if save:
            client.save_gains()
            out.saved = True
    out.device_s = ((client.last_tick or 0) - t0) * 0.01
    if progress:
        progress(1.0, "done")
    return out


def residual_summary(out: TuneOutcome) -> list[str]:
    """One line per stabilisation test: residual present -> proposed."""
    lines = []
    for row in out.verify.get("tests", []):
        r = row.get("residual_peak_deg")
        if r and r["present"] is not None and r["proposed"] is not None:
            lines.append(f"{row['name']}: residual {r['present']:.3g} -> {r['proposed']:.3g} deg "
                         f"({row.get('residual_change_pct', math.nan):+.0f} %)")
    return lines


__all__ = ["DEG", "TuneOutcome", "design_set", "identify_specs", "run_tune", "verdict"]
