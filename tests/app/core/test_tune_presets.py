"""``kardan tune`` (issue 11 part 3) on the default preset and on presets it was never tuned on.

One ``run_tune`` per preset on the lock-step ``direct`` link (module-scoped: the four tunes
are the slow part, about 15 s of wall time each), the present set Table 3.1's hardware
column.  The tool is told nothing of the preset: it reads the motor constants of
``assets/gimbal.toml`` and measures.  Asserted on the measured numbers: every velocity loop
it proposes meets PM >= 45 deg and Ms <= 1.6 on the gimbal (or the tool says which does
not), the proposed position steps settle without limit cycle, a verified set is nowhere
worse than the hardware set's stabilisation residual, the present gains are back in RAM
afterwards, and the whole gimbal takes at most 300 s of device time.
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
def test_proposed_velocity_loops_meet_the_measured_targets(tunes, name):
    out, _ = tunes[name]
    tuned = [a for a in ("yaw", "roll", "pitch") if a not in out.kept_present]
    for axis in tuned:
        for d in ("P", "N"):
            key = f"VEL.{axis.upper()}.{d}"
            m = out.margins[key]
            if any(u.startswith(key) for u in out.unmet):
                continue  # the tool says this loop misses (reported, not hidden)
            assert m["pm_deg"] is None or m["pm_deg"] >= 45.0, (key, m)
            assert m["ms"] is not None and m["ms"] <= 1.6, (key, m)
            assert m["gm_db"] is None or m["gm_db"] >= 6.0, (key, m)
            assert m["bins_used"] >= 8
    # the proposal of a kept axis is its present set, and its tuned margins are not claimed
    for axis in out.kept_present:
        assert all(out.proposed[k] == out.present[k] for k in out.proposed if k.axis.lower() == axis)
        assert not any(k.split(".")[1].lower() == axis for k in out.margins)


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
def test_position_gain_is_one_level_below_the_largest_that_does_not_hunt(tunes, name):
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
        assert k_pos == K_POS_LEVELS[max(K_POS_LEVELS.index(max(calm)) - 1, 0)]
        assert out.proposed[GainKey("POS", axis.upper(), "N")].K == k_pos


def test_default_and_unseen_presets_beat_the_hardware_set_by_30_percent_on_an_axis(tunes):
    """Section 3: no stabilisation residual worse than the hardware set's, at least 30 %
    smaller on one axis: verified on the default (all three axes tuned), 4S and friction
    presets.  On the 200 g payload roll and pitch win too, but the tuned yaw loses its
    residual and the budget leaves no room for the run with yaw kept, so it is not verified
    (docs/tuning.md)."""
    for name in PRESETS:
        out, _ = tunes[name]
        failing = {row["axis"] for row in out.verify["tests"] if row["failures"]}  # empty when verified
        changes = {row["axis"]: row["residual_change_pct"] for row in out.verify["tests"]
                   if row["kind"] == "stabilise" and row["axis"] not in {*out.kept_present, *failing}}
        assert changes and min(changes.values()) <= -30.0, (name, changes)
        assert all(math.isfinite(c) and c <= 2.0 for c in changes.values()), (name, changes)
        if name != "200 g camera":
            assert out.passed, name
    default, _ = tunes["default"]
    assert default.kept_present == [] and not default.unmet  # yaw tuned too, every loop meets the targets
    payload, _ = tunes["200 g camera"]
    yaw = [row for row in payload.verify["tests"] if row["axis"] == "yaw" and row["failures"]]
    assert payload.passed is False and yaw
