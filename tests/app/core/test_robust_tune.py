"""Robust tuning (app/core/tuning/robust_tune.py, ``kardan tune --robust``)."""

from __future__ import annotations

import json
import math

import pytest

from app.core.experiments import load_test_file
from app.core.gains import load_gain_set
from app.core.robust import SweepRunner, evaluate, grid_cases, parse_vary
from app.core.tuning import robust_tune as rt
from plant.params import load_params
from protocol.types import GAIN_RANGES, Gain, GainKey

PITCH = """
[meta]
name = "pitch"
[[test]]
name = "pos step pitch"
kind = "step"
loop = "pos"
axis = "pitch"
amplitude_deg = 30
pre_s = 0.5
duration_s = 1.5
limits = { overshoot_pct = { max = 10 }, settling_time_s = { max = 0.6 }, limit_cycle = { max = 0 } }
[[test]]
name = "stab pitch"
kind = "stabilise"
axis = "pitch"
amplitude_deg = 10
freq_hz = 5
pre_s = 0.2
settle_s = 0.6
duration_s = 0.6
limits = { residual_peak_deg = { max = 4.0 } }
"""


@pytest.fixture(scope="module")
def pitch_specs(tmp_path_factory):
    p = tmp_path_factory.mktemp("rt") / "pitch.toml"
    p.write_text(PITCH, encoding="utf-8")
    return p, load_test_file(p)[1]


def _metric_values(row):
    return {k: v for k, v in row.items() if k not in ("wall_s", "gain_set")}


def test_score_counts_violations_and_takes_the_worst_limit_utilisation(pitch_specs):
    _path, specs = pitch_specs
    ok = {"case": 0, "payload_kg": 0.0, "pos step pitch.settling_time_s": 0.3, "pos step pitch.limit_cycle": 0.0,
          "pos step pitch.overshoot_pct": 2.0, "stab pitch.residual_peak_deg": 2.0, "passed": True,
          "pos step pitch.passed": True, "stab pitch.passed": True}
    bad = {**ok, "case": 1, "payload_kg": 0.5, "pos step pitch.settling_time_s": math.nan,
           "pos step pitch.limit_cycle": 1.0, "pos step pitch.overshoot_pct": 9.0,
           "stab pitch.residual_peak_deg": 3.0, "passed": False, "pos step pitch.passed": False}
    slow = {**ok, "case": 3, "stab pitch.passed": False, "passed": False}  # a limit of the file failed
    raised = {"case": 2, "payload_kg": 1.0, "passed": False, "error": "RuntimeError: x"}
    s = rt.score_rows([ok, bad, raised, slow], specs, ["payload_kg"])
    assert (s.not_settled, s.limit_cycles, s.errors, s.violations, s.failed_cases) == (1, 1, 1, 3, 2)
    assert s.cost == pytest.approx(0.9)  # overshoot 9 of 10 beats residual 3 of 4
    assert s.worst["stab pitch.residual_peak_deg"]["params"] == {"payload_kg": 0.5}
    assert s.worst["stab pitch.residual_peak_deg"]["ratio"] == pytest.approx(0.75)
    assert s.pass_rate == pytest.approx(1 / 4)
    assert rt.score_rows([ok], specs, ["payload_kg"]).key == (0, 0, pytest.approx(0.5))
    assert rt.score_rows([ok], specs, ["payload_kg"], axis="yaw").key == (0, 0, 0.0)  # no yaw test
    # constraints first, then failed cases, then the cost
    assert rt.score_rows([ok, slow], specs, ["payload_kg"]).key > rt.score_rows([ok, ok], specs, ["payload_kg"]).key
    assert rt.score_rows([ok], specs, ["payload_kg"]).key < s.key


def test_scaled_set_scales_one_axis_loop_gains_and_keeps_ti():
    nominal = {GainKey("VEL", "PITCH", "P"): Gain(0.4, 0.2, 0.0), GainKey("POS", "PITCH", "N"): Gain(30.0, 0.0, 0.0),
               GainKey("VEL", "ROLL", "P"): Gain(0.8, 0.05, 0.0)}
    out = rt.scaled_set(nominal, {"pitch": (1.5, 0.5)})
    assert out[GainKey("VEL", "PITCH", "P")] == Gain(0.6, 0.2, 0.0)
    assert out[GainKey("POS", "PITCH", "N")] == Gain(15.0, 0.0, 0.0)
    assert out[GainKey("VEL", "ROLL", "P")] == nominal[GainKey("VEL", "ROLL", "P")]
    huge = rt.scaled_set(nominal, {"roll": (1e9, 1.0)})
    assert huge[GainKey("VEL", "ROLL", "P")].K == GAIN_RANGES["K"][1]


def test_robust_set_is_no_worse_than_the_nominal_set_and_its_numbers_are_evaluates(pitch_specs):
    _path, specs = pitch_specs
    base = load_params()
    cases = grid_cases([parse_vary("payload_kg=0:0.5:2")])
    out = rt.robust_tune(cases, specs=specs, base_params=base, seed=1, axes=("pitch",), stages=rt.STAGES[:2])
    # the nominal set is the tuner's (it changes pitch on the default preset), the present one the factory set
    assert out.nominal != out.present
    assert out.nominal_tune["device_s"] > 0
    nominal, proposed = out.scores["nominal"], out.scores["proposed"]
    assert proposed.key <= nominal.key
    assert proposed.violations == 0
    assert out.candidates >= 16 and [s["stage"] for s in out.search] == [0, 1]
    # yaw and roll untouched; pitch loop gains: the base set's (nominal or present) scaled by the factors
    v, p = out.scales["pitch"]
    assert out.start["pitch"] in ("nominal", "present")
    base_set = out.present if out.start["pitch"] == "present" else out.nominal
    for key, g in out.proposed.items():
        n = out.nominal[key] if key.axis != "PITCH" else base_set[key]
        if key.axis != "PITCH":
            assert g == n
        else:
            assert g.Ti_s == n.Ti_s and g.K == pytest.approx(n.K * (v if key.loop == "VEL" else p), rel=1e-5)
    # the outcome's numbers are those of an independent evaluation of the chosen set
    again = evaluate(out.proposed, cases, specs=specs, base_params=base, seed=1, gain_set="proposed")
    assert [_metric_values(r) for r in again] == [_metric_values(r) for r in out.rows["proposed"]]
    assert rt.score_rows(again, specs, ["payload_kg"]).as_json() == proposed.as_json()
    doc = out.as_json()
    json.dumps(doc, allow_nan=False)
    assert set(doc) >= {"cases", "varied", "axes", "objective", "proposed", "nominal", "present", "improved",
                        "candidates", "search", "wall_s", "workers"}
    assert doc["proposed"]["worst"]["cost"] <= doc["nominal"]["worst"]["cost"] or proposed.violations < \
        nominal.violations
    assert doc["proposed"]["scales"] == {"pitch": {"vel": v, "pos": p}}
    assert doc["proposed"]["start"] == out.start


def test_evaluate_sets_on_a_cluster_gives_the_rows_of_evaluate(pitch_specs):
    _path, specs = pitch_specs
    base = load_params()
    cases = [{"payload_kg": 0.2}]
    factory = None
    soft = {GainKey("POS", "PITCH", d): Gain(20.0, 0.0, 0.0) for d in "PN"}
    local = rt.evaluate_sets([("a", factory), ("b", soft)], cases, specs=specs, base_params=base, seed=0)
    with SweepRunner(workers=1) as runner:
        # back to back on one cluster, as the search does (each run scatters the specs anew)
        for _ in range(3):
            remote = rt.evaluate_sets([("a", factory), ("b", soft)], cases, specs=specs, base_params=base, seed=0,
                                      runner=runner)
            for name in ("a", "b"):
                assert [_metric_values(r) for r in remote[name]] == [_metric_values(r) for r in local[name]]
    assert local["a"][0]["pos step pitch.overshoot_pct"] != local["b"][0]["pos step pitch.overshoot_pct"]


def test_cli_tune_robust_json_and_out_file(pitch_specs, tmp_path, capsys, monkeypatch):
    from app.cli import main

    path, _specs = pitch_specs
    monkeypatch.setattr(rt, "STAGES", rt.STAGES[:1])
    out_file = tmp_path / "robust.toml"
    rc = main(["tune", "--robust", "--axis", "pitch", "--vary", "payload_kg=0:0.4:2", "--tests", str(path),
               "--workers", "0", "--json", "--out", str(out_file)])
    doc = json.loads(capsys.readouterr().out)
    assert rc == (0 if doc["proposed"]["worst"]["violations"] == 0 else 1)
    assert doc["cases"] == 2 and doc["varied"] == ["payload_kg"] and doc["axes"] == ["pitch"]
    assert len(doc["search"]) == 1
    saved = load_gain_set(out_file)
    assert {str(k): {"K": g.K, "Ti_s": g.Ti_s, "Td_s": g.Td_s} for k, g in sorted(saved.items())} == \
        doc["proposed"]["gains"]
    for bad in (["tune", "--vary", "payload_kg=0:1:2"], ["tune", "--robust"],
                ["tune", "--robust", "--vary", "payload_kg=0:1:2", "--apply"],
                ["tune", "--robust", "--vary", "payload_kg=0:1:2", "--link", "uart:/dev/null"],
                ["tune", "--robust", "--vary", "nope=0:1:2"]):
        assert main(bad) == 2, bad
    assert "only with --robust" in capsys.readouterr().err
