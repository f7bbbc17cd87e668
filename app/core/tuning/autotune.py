"""``kardan tune``: identify, design, verify (issue 11 part 3).

1. identify: per axis and direction a ``duty_step`` run (three duty levels chosen from the
   params file's motor constants and the supply voltage the device reports), fitted by
   :func:`app.core.tuning.plant_id.fit_plant`;
2. design: :mod:`app.core.tuning.design` (velocity PI per direction, then position P);
3. verify: the seed test file with the present set and with the proposed set, side by side
   (two recorded runs, the A/B pair of the Runs panel); the proposed set passes when every
   position step settles in the 2 % band with overshoot <= 10 %, no limit cycle, and every
   stabilisation residual is no worse than the present set's.

The present set is put back after the verification; the proposed set stays in RAM only
with ``apply`` and only when the verification passed (``save`` also stores it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.core.testkinds import DEG, TestSpec
from protocol.types import AXES, Gain, GainKey, all_gain_keys

#: start angles (rad) of the positive and negative runs, inside the joint limits with room;
#: roll and pitch runs cross level so that an unbalanced joint's gravity torque averages out
START_RAD = {"yaw": (-1.0, 1.0), "roll": (-0.35, 0.35), "pitch": (-0.35, 0.35)}
#: target no-load rates of the three levels (rad/s): slow enough to stay linear and in range
LEVEL_RATES_RAD_S = (0.5, 0.9, 1.3)
SEED_TESTS = "assets/tests/seed.toml"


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

    def as_json(self) -> dict:
        def gains(s):
            return {str(k): {"K": g.K, "Ti_s": g.Ti_s, "Td_s": g.Td_s} for k, g in sorted(s.items())}

        return {"models": self.models, "present": gains(self.present), "proposed": gains(self.proposed),
                "margins": self.margins, "verify": self.verify, "passed": self.passed, "applied": self.applied,
                "saved": self.saved, "kept_present": self.kept_present, "sessions": self.sessions,
                "device_s": round(self.device_s, 2),
                "margins_source": "computed from the identified model"}


def identify_specs(axes, *, gear_ratio, Ke: float, V_batt: float) -> list[TestSpec]:
    """The ``duty_step`` runs of :func:`run_tune`'s identification (bounded, see the kind)."""
    from app.core.tuning.plant_id import duty_levels

    specs = []
    for axis in axes:
        i = AXES.index(axis.upper())
        levels = duty_levels(i, gear_ratio[i], Ke, V_batt, rates_rad_s=LEVEL_RATES_RAD_S)
        for sign, start in zip((1, -1), START_RAD[axis], strict=True):
            specs.append(TestSpec("duty_step", axis=axis, pre_s=1.5, name=f"identify {axis} {'+' if sign > 0 else '-'}",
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
            if d in pos_m:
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


def run_tune(client, *, axes=("yaw", "roll", "pitch"), objective: str = "stabilise", params=None,
             apply: bool = False, save: bool = False, link: str = "sim", log_dir=None, progress=None,
             token=None, tests_path: str | Path = SEED_TESTS) -> TuneOutcome:
    """Identify, design and verify on ``client`` (see the module docstring)."""
    from app.core.experiments import TestEngine, load_test_file
    from app.core.gains import apply_and_confirm
    from app.core.testrun import run_tests
    from plant.params import load_params

    p = load_params(params)
    out = TuneOutcome()
    t0 = client.last_tick or client.wait_ticks(1)
    out.present = read_gains(client)
    status = getattr(client, "last_status", None)
    v_batt = status.vbat_v if status is not None and status.vbat_v > 1.0 else p.V_batt

    def stage(lo, hi, label):
        return None if progress is None else (lambda f, text: progress(lo + (hi - lo) * f, f"{label}: {text}"))

    engine = TestEngine(client, progress=stage(0.0, 0.3, "identify"), token=token)
    models: dict[str, list] = {}
    try:
        for spec in identify_specs(axes, gear_ratio=p.motor.gear_ratio, Ke=p.motor.Ke, V_batt=v_batt):
            models.setdefault(spec.axis, []).append(_identify(engine, spec))
    finally:
        engine.close()
    out.models = {f"{m.axis}.{m.direction}": m.as_json() for pair in models.values() for m in pair}
    out.proposed, out.margins = design_set(models, out.present, objective)
    meta, specs = load_test_file(tests_path)
    docs = {}

    def verify(name, gains, lo, hi):
        apply_and_confirm(client, gains)
        run = run_tests(client, specs, link=link, log_dir=log_dir, title=f"tune verify: {name} set",
                        file_meta=meta, progress=stage(lo, hi, f"verify {name}"), token=token, plots=False)
        if run.cancelled:
            raise RuntimeError(f"tune cancelled: {run.cancelled}")
        docs[name] = run.doc
        out.sessions.append(str(run.session))

    try:
        verify("present", out.present, 0.3, 0.55)
        verify("proposed", out.proposed, 0.55, 0.8)
        out.passed, rows = verdict(docs["present"], docs["proposed"])
        failing = {row["axis"] for row in rows if row["failures"]}
        kept = [a for a in axes if a in failing]
        if kept and len(kept) < len(axes):
            # axes whose tuned gains lose to the present ones keep theirs: verify the mix again
            out.proposed = {k: (out.present[k] if k.axis.lower() in kept else g) for k, g in out.proposed.items()}
            out.kept_present = kept
            verify("proposed", out.proposed, 0.8, 1.0)
            out.passed, rows = verdict(docs["present"], docs["proposed"])
    finally:
        apply_and_confirm(client, out.present)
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
