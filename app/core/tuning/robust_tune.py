"""Robust tuning (``kardan tune --robust``, issue 12): the gains whose worst case over a varied
set of simulated plants is best.

1. **Nominal set**: the tuner (:func:`app.core.tuning.autotune.run_tune`) on the base plant
   (a lock-step ``direct`` gimbal built from the base params, the sweep's seed).
2. **Candidates**: per tuned axis two scale factors of the *base* set (per axis the nominal
   gains, or the present ones where those score better on the axis's own tests), ``vel`` (the
   velocity PI's K in both directions, Ti kept: the loop's crossover moves with K) and
   ``pos`` (the position P), searched coarse to fine: each stage scales every axis by the
   same factor pair around its present centre (:data:`STAGES`), so one sweep evaluation per
   pair serves all axes; each axis then takes the pair that is best on *its own* tests
   (the seed tests are per axis), the combination is evaluated too and becomes the centre
   of the next, finer stage.
3. **Score** of a set over the cases (:func:`score_rows`, from the rows of
   :func:`app.core.robust.evaluate`, the sweep engine): constraints first, ``violations``
   = cases x position steps that do not settle in the 2 % band or end in a limit cycle,
   plus cases that raised; then ``failed_cases``, the cases in which some test fails a
   limit of the test file; then ``cost`` = the largest *limit utilisation* over the cases
   of the robustness metrics: every stabilisation residual (``residual_peak_deg``) and
   every step overshoot (``overshoot_pct``, the sensitivity-peak proxy of the loop), each
   divided by its limit in the test file (:data:`DEFAULT_LIMITS` where the file gives
   none).  Lower is better, ``(violations, failed_cases, cost)`` compared in that order.
4. The proposal is the best set of all those evaluated (the nominal set is one of them, so
   the proposal's worst case is never worse than the nominal set's on the same cases); its
   numbers in the outcome are the rows of that evaluation, which equal an independent
   :func:`~app.core.robust.evaluate` of it (same cases, same seed).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol.types import GAIN_RANGES, Gain, GainKey

#: the factor pairs (vel, pos) of each stage around the centre, coarse to fine
STAGES: tuple[tuple[float, ...], ...] = ((0.5, 1.0, 2.0), (0.71, 1.0, 1.41), (0.84, 1.0, 1.19))
#: robustness metrics and the limit they are divided by when the test file gives none
DEFAULT_LIMITS = {"residual_peak_deg": 5.0, "overshoot_pct": 10.0}


@dataclass
class Score:
    """A gain set's worst case over the cases (see the module docstring)."""

    violations: int
    cost: float
    #: cases (without an error) in which some test of the file fails one of its limits
    failed_cases: int = 0
    not_settled: int = 0
    limit_cycles: int = 0
    errors: int = 0
    pass_rate: float | None = None
    #: ``<test>.<metric>`` -> {value, limit, ratio, case, params} of its worst case
    worst: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def key(self) -> tuple[int, int, float]:
        return (self.violations, self.failed_cases, self.cost)

    def as_json(self) -> dict[str, Any]:
        return {"violations": self.violations, "failed_cases": self.failed_cases, "cost": _num(self.cost),
                "not_settled": self.not_settled,
                "limit_cycles": self.limit_cycles, "errors": self.errors, "pass_rate": self.pass_rate,
                "worst": self.worst}


def _num(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 6)


def _limit(spec, metric: str) -> float:
    lim = spec.limits.get(metric, {})
    value = lim.get("max", lim.get("abs_max"))
    return float(value) if value else DEFAULT_LIMITS[metric]


def score_rows(rows: list[dict[str, Any]], specs, varied: list[str], *, axis: str | None = None) -> Score:
    """The score of one gain set's rows (one per case); ``axis`` restricts it to that axis's tests."""
    specs = [s for s in specs if axis is None or s.axis == axis]
    violations = not_settled = cycles = errors = failed = 0
    cost = 0.0
    worst: dict[str, dict[str, Any]] = {}
    for row in rows:
        if row.get("error"):
            errors += 1
            continue
        params = {k: row[k] for k in varied if k in row}
        failed += any(not row.get(f"{s.name}.passed", True) for s in specs)
        for s in specs:
            if s.kind == "step" and s.loop == "pos":
                settled = row.get(f"{s.name}.settling_time_s")
                if settled is None or not math.isfinite(settled):
                    not_settled += 1
                if (row.get(f"{s.name}.limit_cycle") or 0.0) > 0.0:
                    cycles += 1
            metric = {"stabilise": "residual_peak_deg", "step": "overshoot_pct"}.get(s.kind)
            if metric is None:
                continue
            key = f"{s.name}.{metric}"
            value = row.get(key)
            limit = _limit(s, metric)
            ratio = math.inf if value is None or not math.isfinite(value) else value / limit
            if key not in worst or ratio > worst[key]["ratio"]:
                worst[key] = {"value": _num(value) if value is not None else None, "limit": limit,
                              "ratio": ratio, "case": row.get("case"), "params": params}
            cost = max(cost, ratio)
    violations = not_settled + cycles + errors
    for w in worst.values():
        w["ratio"] = _num(w["ratio"])
    ok = [r for r in rows if not r.get("error")]
    rate = sum(bool(r.get("passed")) for r in rows) / len(rows) if rows else None
    return Score(violations, cost if ok else math.inf, failed, not_settled, cycles, errors, rate, worst)


def scaled_set(nominal: dict[GainKey, Gain], scales: dict[str, tuple[float, float]]) -> dict[GainKey, Gain]:
    """``nominal`` with, per axis in ``scales`` (``axis -> (vel, pos)``), the VEL K times ``vel``
    and the POS K times ``pos`` (6 significant digits, as the wire carries them; within the
    firmware's range)."""
    lo, hi = GAIN_RANGES["K"]
    out = {}
    for key, g in nominal.items():
        s = scales.get(key.axis.lower())
        if s is None or key.loop not in ("VEL", "POS"):
            out[key] = g
            continue
        k = g.K * (s[0] if key.loop == "VEL" else s[1])
        out[key] = Gain(min(hi, max(lo, float(f"{k:.6g}"))), g.Ti_s, g.Td_s)
    return out


@dataclass
class RobustTuneOutcome:
    cases: list[dict[str, float]]
    varied: list[str]
    axes: tuple[str, ...]
    nominal: dict[GainKey, Gain]
    present: dict[GainKey, Gain]
    proposed: dict[GainKey, Gain]
    scales: dict[str, tuple[float, float]]
    scores: dict[str, Score]
    rows: dict[str, list[dict[str, Any]]]
    candidates: int = 0
    search: list[dict[str, Any]] = field(default_factory=list)
    #: per axis the set the scale factors apply to: "nominal" or "present"
    start: dict[str, str] = field(default_factory=dict)
    nominal_tune: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0
    workers: int = 0

    @property
    def improved(self) -> bool:
        return self.scores["proposed"].key < self.scores["nominal"].key

    @property
    def present_better(self) -> bool:
        """The present set's worst case beats the proposal (the family of the nominal set)."""
        return self.scores["present"].key < self.scores["proposed"].key

    def as_json(self) -> dict[str, Any]:
        def gains(s):
            return {str(k): {"K": g.K, "Ti_s": g.Ti_s, "Td_s": g.Td_s} for k, g in sorted(s.items())}

        return {
            "cases": len(self.cases), "varied": self.varied, "axes": list(self.axes),
            "objective": {"constraints": "every position step settles in the 2 % band, no limit cycle, no case raises",
                          "then": "fewest cases failing a limit of the test file",
                          "cost": "largest value / limit over the cases of residual_peak_deg (stabilise) and "
                                  "overshoot_pct (steps)", "default_limits": DEFAULT_LIMITS},
            "proposed": {"gains": gains(self.proposed), "start": self.start,
                         "scales": {a: {"vel": v, "pos": p} for a, (v, p) in self.scales.items()},
                         "worst": self.scores["proposed"].as_json()},
            "nominal": {"gains": gains(self.nominal), "worst": self.scores["nominal"].as_json(),
                        "tune": self.nominal_tune},
            "present": {"gains": gains(self.present), "worst": self.scores["present"].as_json()},
            "improved": self.improved, "present_better": self.present_better, "candidates": self.candidates,
            "search": self.search,
            "wall_s": round(self.wall_s, 2), "workers": self.workers,
        }


def nominal_tuned_set(base_params, *, seed: int = 0, axes=("yaw", "roll", "pitch"), objective: str = "stabilise",
                      params_path=None, log_dir=None) -> tuple[dict[GainKey, Gain], dict[GainKey, Gain], dict]:
    """(present, nominal tuned, summary): the tuner on a fresh direct-link gimbal of ``base_params``."""
    import tempfile

    from app.core.links.direct import DirectClient
    from app.core.tuning.autotune import run_tune

    client = DirectClient(base_params, seed=seed)
    try:
        with tempfile.TemporaryDirectory(prefix="kardan-robust-tune-") as tmp:
            out = run_tune(client, axes=tuple(axes), objective=objective, params=params_path, link="direct",
                           log_dir=log_dir or tmp)
    finally:
        client.close()
    summary = {"verified": out.passed, "kept_present": list(out.kept_present), "device_s": round(out.device_s, 2)}
    return dict(out.present), dict(out.proposed), summary


def evaluate_sets(sets: list[tuple[str, dict]], cases, *, specs, base_params, seed: int, runner=None
                  ) -> dict[str, list[dict[str, Any]]]:
    """Rows per named gain set: :func:`app.core.robust.evaluate` of each, or with a running
    ``SweepRunner`` every set's cases in one submission (the workers stay busy)."""
    from app.core.robust import evaluate, sweep_jobs

    if runner is None or runner.client is None:
        return {name: evaluate(g, cases, specs=specs, base_params=base_params, seed=seed, gain_set=name)
                for name, g in sets}
    outcome = runner.run(specs, base_params, sweep_jobs(sets, cases), seed)
    if outcome.cancelled:
        raise KeyboardInterrupt
    by: dict[str, list] = {name: [] for name, _ in sets}
    for r in outcome.rows:
        by[r["gain_set"]].append(r)
    return by


def robust_tune(cases: list[dict[str, float]], *, specs, base_params, seed: int = 0, axes=("yaw", "roll", "pitch"),
                objective: str = "stabilise", params_path=None, runner=None, nominal=None, present=None,
                stages=None, progress: Callable[[str], None] | None = None) -> RobustTuneOutcome:
    """The robust search (module docstring) over ``stages`` (default :data:`STAGES`).
    ``nominal`` / ``present`` skip the tuner run (both given: used as they are)."""
    t0 = time.perf_counter()
    stages = STAGES if stages is None else stages
    varied = list(dict.fromkeys(k for c in cases for k in c))
    axes = tuple(dict.fromkeys(a.lower() for a in axes))
    tune_summary: dict[str, Any] = {}
    if nominal is None or present is None:
        present_t, nominal_t, tune_summary = nominal_tuned_set(base_params, seed=seed, axes=axes,
                                                               objective=objective, params_path=params_path)
        nominal = nominal if nominal is not None else nominal_t
        present = present if present is not None else present_t
    say = progress or (lambda text: None)
    say(f"nominal set tuned; evaluating over {len(cases)} cases")

    def run(named):
        return evaluate_sets(named, cases, specs=specs, base_params=base_params, seed=seed, runner=runner)

    rows = run([("present", present), ("nominal", nominal)])
    scores = {name: score_rows(r, specs, varied) for name, r in rows.items()}
    all_nominal = {a: "nominal" for a in axes}
    evaluated: list[tuple[tuple[int, int, float], dict, dict, list, dict]] = [
        (scores["nominal"].key, nominal, {a: (1.0, 1.0) for a in axes}, rows["nominal"], all_nominal)]
    # the family's base, per axis: the nominal gains, or the present ones where those are
    # more robust on the axis's own tests (as the tuner keeps the present gains of an axis
    # whose tuned gains lose its A/B)
    start = {a: ("present" if score_rows(rows["present"], specs, varied, axis=a).key
                 < score_rows(rows["nominal"], specs, varied, axis=a).key else "nominal") for a in axes}
    base = {k: (present.get(k, g) if start.get(k.axis.lower()) == "present" else g) for k, g in nominal.items()}
    n = 0
    centre, centre_rows = {a: (1.0, 1.0) for a in axes}, rows["nominal"]
    if base != nominal:
        centre_rows = run([("base", base)])["base"]
        n += 1
        evaluated.append((score_rows(centre_rows, specs, varied).key, base, dict(centre), centre_rows, start))
    search = []
    for level, factors in enumerate(stages):
        named = []
        for fv in factors:
            for fp in factors:
                if (fv, fp) != (1.0, 1.0):  # the centre itself is evaluated already
                    sc = {a: (centre[a][0] * fv, centre[a][1] * fp) for a in axes}
                    named.append((f"s{level}-{fv:g}-{fp:g}", scaled_set(base, sc), sc))
        got = run([(name, g) for name, g, _ in named])
        n += len(named)
        # each axis: the best pair on its own tests (the centre first: it keeps ties)
        best_axis = {a: (score_rows(centre_rows, specs, varied, axis=a).key, centre[a]) for a in axes}
        for name, g, sc in named:
            r = got[name]
            evaluated.append((score_rows(r, specs, varied).key, g, sc, r, start))
            for a in axes:
                k = score_rows(r, specs, varied, axis=a).key
                if k < best_axis[a][0]:
                    best_axis[a] = (k, sc[a])
        combo = {a: best_axis[a][1] for a in axes}
        same = [got[name] for name, _g, sc in named if sc == combo]
        if combo == centre or same:  # one axis, or every axis chose the same pair: evaluated already
            r = centre_rows if combo == centre else same[0]
            key = score_rows(r, specs, varied).key
        else:
            g = scaled_set(base, combo)
            r = run([("combined", g)])["combined"]
            n += 1
            key = score_rows(r, specs, varied).key
            evaluated.append((key, g, combo, r, start))
        extra = int(combo != centre and not same)
        search.append({"stage": level, "factors": list(factors), "candidates": len(named) + extra,
                       "per_axis": {a: {"vel": round(combo[a][0], 4), "pos": round(combo[a][1], 4),
                                        "violations": best_axis[a][0][0], "failed_cases": best_axis[a][0][1],
                                        "cost": _num(best_axis[a][0][2])}
                                    for a in axes},
                       "combined": {"violations": key[0], "failed_cases": key[1], "cost": _num(key[2])}})
        centre, centre_rows = combo, r
        say(f"stage {level + 1}/{len(stages)}: combined set {key[0]} violations, {key[1]} failed cases, "
            f"cost {_num(key[2])}")
    best = min(evaluated, key=lambda e: e[0])  # first of equals: the nominal set wins ties
    _key, proposed, scales, prow, start = best
    rows["proposed"] = prow
    scores["proposed"] = score_rows(prow, specs, varied)
    workers = runner.n_workers if runner is not None else 0
    return RobustTuneOutcome(cases, varied, axes, nominal, present, proposed,
                             {a: (round(v, 4), round(p, 4)) for a, (v, p) in scales.items()}, scores, rows,
                             candidates=n, search=search, start=start, nominal_tune=tune_summary,
                             wall_s=time.perf_counter() - t0, workers=workers)


__all__ = ["DEFAULT_LIMITS", "STAGES", "RobustTuneOutcome", "Score", "evaluate_sets", "nominal_tuned_set",
           "robust_tune", "scaled_set", "score_rows"]
