"""``kardan tune`` end to end on the simulated gimbal (issue 11 part 3)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(*args, tmp_path):
    return subprocess.run([sys.executable, "-m", "app", "tune", *args, "--log-dir", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600,
                          env={**__import__("os").environ, "KARDAN_DATA_DIR": str(tmp_path)})


def test_bad_params_file_is_a_one_line_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[motor.common]\nKt = 'x'\n")
    r = _run("--params", str(bad), tmp_path=tmp_path)
    assert r.returncode == 2
    assert "--params" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_tune_pitch_identifies_designs_and_verifies_without_writing(tmp_path):
    r = _run("--axis", "pitch", "--json", tmp_path=tmp_path)
    assert r.returncode in (0, 1), r.stderr
    doc = json.loads(r.stdout)
    # the plant from the duty steps: no-load 17 V / (125 * 0.012) = 11.3 rad/s per duty, friction lowers it
    for d in ("P", "N"):
        m = doc["models"][f"pitch.{d}"]
        assert 4.0 < m["K_rad_s"] < 11.3
        v = doc["margins"][f"VEL.PITCH.{d}"]
        assert v["pm_deg"] >= 45 and v["ms"] <= 1.6
    # the proposed set settles every pitch position step (the present set is the simulated
    # gimbal's factory set, which no longer limit-cycles: plant/fw_gains.py FACTORY_VEL)
    rows = {row["name"]: row for row in doc["verify"]["tests"]}
    steps = [rows[name] for name in ("pos step pitch +45 deg", "pos step pitch -45 deg")]
    for r in steps:
        assert r["limit_cycle"]["proposed"] is False
        assert r["settling_time_s"]["proposed"] is not None
        assert r["overshoot_pct"]["proposed"] <= 10
    assert doc["applied"] is False and doc["saved"] is False  # no --apply: nothing written
    assert doc["proposed"]["VEL.PITCH.P"] != doc["present"]["VEL.PITCH.P"]
    assert doc["device_s"] <= 300
