"""``kardan tune`` (issue 11 part 3) on the default preset and on presets it was never tuned on.

``bench/bench_tune.py --sweep`` runs the same tunes over seeds 0-4 (docs/tuning.md).

One ``run_tune`` per preset on the lock-step ``direct`` link (module-scoped: the four tunes
are the slow part, 10-30 s of wall time each), the present set Table 3.1's hardware column.
The tool is told nothing of the preset: it reads the motor constants of
``assets/gimbal.toml`` and measures.  Asserted on the measured numbers, on every preset:
all three axes tuned, every velocity loop it proposes measured with PM >= 45 deg,
Ms <= 1.6 and GM >= 6 dB on the gimbal, the proposed position steps settle without limit
cycle, the set verified: nowhere worse than the hardware set's stabilisation residual and
at least 30 % better on one axis, the present gains back in RAM afterwards, and the whole
gimbal in at most 300 s of device time.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import pytest

from app.core.gains import apply_and_confirm
from app.core.links.direct import DirectClient
from app.core.tuning.autotune import read_gains, run_tune
from plant.params import Friction, load_params
from protocol.types import Gain, GainKey

ROOT = Path(__file__).resolve().parents[3]
# the module fixture tunes four presets (about 70 s of CPU); pytest-timeout counts it in the
# first test's 300 s, which a loaded machine came close to (138 s)
pytestmark = pytest.mark.timeout(1200)


def _hardware_set() -> dict[GainKey, Gain]:
    doc = tomllib.loads((ROOT / "assets/gains/seed-hardware.toml").read_text())
    return {GainKey(loop, axis, d): Gain(g["K"], g["Ti_s"], g["Td_s"])
            for loop, axes in doc.items() if loop != "meta" for axis, ds in axes.items() for d, g in ds.items()}


def _presets():
    base = load_params(None)
    yaw, roll, pitch = base.friction
    return {
        "default": base,
        "4S 14.8 V": dataclasses.replace(base, V_batt=14.8),
        "200 g camera": base.with_payload(0.2, com_m=(0.0, 0.0, 0.01), box_m=(0.06, 0.05, 0.04)),
        "other friction": dataclasses.replace(base, friction=(Friction(0.30, 0.60, yaw.mu_pos, yaw.mu_neg), roll,
                                                              Friction(0.10, pitch.tau_f_neg, pitch.mu_pos, 0.02))),
    }


@pytest.fixture(scope="module")
def tunes(tmp_path_factory):
    out = {}
    for name, params in _presets().items():
        client = DirectClient(params, seed=0)
        try:
            client.wait_ticks(1)
            apply_and_confirm(client, _hardware_set())
            result = run_tune(client, link="direct", log_dir=tmp_path_factory.mktemp("tune"))
            out[name] = (result, read_gains(client))
        finally:
            client.close()
    return out


PRESETS = list(_presets())


@pytest.mark.parametrize("name", PRESETS)
def test_tune_stays_in_budget_and_writes_nothing_without_apply(tunes, name):
    out, after = tunes[name]
    assert out.device_s <= 300.0
    assert after == out.present == _hardware_set()  # the present set is back; no --apply
    assert not out.applied and not out.saved
    assert out.as_json()["margins_source"].startswith("VEL: measured")


@pytest.mark.parametrize("name", PRESETS)
def test_every_axis_is_tuned_and_every_velocity_loop_meets_the_measured_targets(tunes, name):
    out, _ = tunes[name]
    assert out.kept_present == [] and out.unmet == [], (out.kept_present, out.unmet)
    for axis in ("YAW", "ROLL", "PITCH"):
        for d in ("P", "N"):
            key = f"VEL.{axis}.{d}"
            m = out.margins[key]  # measured on the gimbal: the proposed gains' own loop test
            assert key not in out.scaled_from_measurement
            assert m["pm_deg"] is None or m["pm_deg"] >= 45.0, (key, m)
            assert m["ms"] is not None and m["ms"] <= 1.6, (key, m)
            assert m["gm_db"] is None or m["gm_db"] >= 6.0, (key, m)
            assert m["bins_used"] >= 8
            assert round(out.loop_responses[key].ms, 4) == m["ms"]  # the window's Bode view draws this measurement
        # stabilise: one set for both directions (the firmware switches the set with the
        # sign of the rate reference; a different set kicks the duty at every reversal)
        assert out.proposed[GainKey("VEL", axis, "P")] == out.proposed[GainKey("VEL", axis, "N")]
        assert out.proposed[GainKey("VEL", axis, "P")] != out.present[GainKey("VEL", axis, "P")]
    # the margins reported are those of a loop test run with exactly the proposed gains
    for axis in ("yaw", "roll", "pitch"):
        runs = [loop for loop in out.loops if loop["axis"] == axis
                and all(out.proposed[GainKey("VEL", axis.upper(), d)] == Gain(*g) for d, g in loop["gains"].items())]
        assert runs and runs[-1]["directions"] == {d: out.margins[f"VEL.{axis.upper()}.{d}"] for d in ("P", "N")}


@pytest.mark.parametrize("name", PRESETS)
def test_verdict_rows_match_the_section_3_rule(tunes, name):
    out, _ = tunes[name]
    rows = out.verify["tests"]
    assert len(rows) == 15
    for row in rows:
        if row["kind"] == "step" and row["name"].startswith("pos") and row["axis"] not in out.kept_present:
            assert row["settling_time_s"]["proposed"] is not None, row
            assert row["overshoot_pct"]["proposed"] <= 10.0, row
            assert row["limit_cycle"]["proposed"] is False, row
        if row["kind"] == "stabilise" and out.passed:
            r = row["residual_peak_deg"]
            assert r["proposed"] <= r["present"] * 1.02, row
    assert out.passed == all(not row["failures"] for row in rows)


@pytest.mark.parametrize("name", PRESETS)
def test_position_gain_is_one_level_below_the_largest_that_does_not_hunt_or_yaw_measured(tunes, name):
    from app.core.tuning.autotune import K_POS_LEVELS

    out, _ = tunes[name]
    for axis in ("yaw", "roll", "pitch"):
        probes = [p[axis] for p in out.hunts if axis in p]
        assert probes, axis
        calm = [p["k_pos"] for p in probes if not p["hunting"]]
        hunting = [p["k_pos"] for p in probes if p["hunting"]]
        assert all(h > c for h in hunting for c in calm)  # a bisection: calm below, hunting above
        if axis in out.kept_present or not calm:
            continue
        k_pos = out.proposed[GainKey("POS", axis.upper(), "P")].K
        rule = K_POS_LEVELS[max(K_POS_LEVELS.index(max(calm)) - 1, 0)]
        assert out.proposed[GainKey("POS", axis.upper(), "N")].K == k_pos
        runs = [p for p in out.residual_probes if p["axis"] == axis]
        if axis != "yaw":
            assert k_pos == rule and not runs
            continue
        # yaw: the rule's P measured against the present set's residual first, then the edge
        # (when it lost) or one level lower (when it won by 25 %), taken on the measured residual
        assert runs and runs[0]["k_pos"] == rule
        r0 = runs[0]["present_deg"]
        up = [p for p in runs[1:] if p["k_pos"] == max(calm) and p["residual_peak_deg"] <= r0]
        down = [p for p in runs[1:] if p["k_pos"] < rule and p["residual_peak_deg"] <= 0.9 * r0]
        assert len(runs) <= 2 and k_pos == (up or down or runs[:1])[0]["k_pos"], runs
        row = next(r for r in out.verify["tests"] if r["kind"] == "stabilise" and r["axis"] == "yaw")
        assert row["residual_peak_deg"]["present"] == pytest.approx(r0, abs=1e-4)
        # the measured residual predicts the verification's (same gains, same test)
        chosen = next(p for p in runs if p["k_pos"] == k_pos)
        assert row["residual_peak_deg"]["proposed"] == pytest.approx(chosen["residual_peak_deg"], rel=0.05)


def test_default_and_unseen_presets_beat_the_hardware_set_by_30_percent_on_an_axis(tunes):
    """Section 3 on every preset, all three axes tuned: verified (every position step settles
    in the 2 % band, overshoot <= 10 %, no limit cycle), no stabilisation residual more than
    2 % worse than the hardware set's in the same run, at least 30 % smaller on one axis."""
    for name in PRESETS:
        out, _ = tunes[name]
        assert out.passed, (name, [(r["name"], r["failures"]) for r in out.verify["tests"] if r["failures"]])
        changes = {row["axis"]: row["residual_change_pct"] for row in out.verify["tests"] if row["kind"] == "stabilise"}
        assert set(changes) == {"yaw", "roll", "pitch"}, (name, changes)
        assert min(changes.values()) <= -30.0, (name, changes)
        assert all(math.isfinite(c) and c <= 2.0 for c in changes.values()), (name, changes)
