"""``kardan identify friction`` end to end: JSON, the TOML tables loaded back, the recorded
session measured again by replay, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from app.core.replay import analyse_session
from app.core.tuning.friction import replace_friction
from assets import asset_path
from plant.params import load_params

ROOT = Path(__file__).resolve().parents[2]


def _kardan(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "app", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_identify_friction_pitch_json_toml_and_replay(tmp_path):
    out = tmp_path / "friction.toml"
    r = _kardan("identify", "friction", "--axis", "pitch", "--json", "--log-dir", str(tmp_path), "--toml", str(out),
                "--no-plot")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    pitch = doc["axes"]["pitch"]
    assert set(doc["axes"]) == {"pitch"}
    assert pitch["tau_f_pos_nm"] == pytest.approx(0.05, rel=0.15)
    assert pitch["mu_neg_nm_s_rad"] == pytest.approx(0.03, rel=0.15)
    assert pitch["device_s"] <= 60
    # the tables are what a params file accepts
    text = replace_friction(asset_path("gimbal.toml").read_text(encoding="utf-8"), out.read_text(encoding="utf-8"))
    (tmp_path / "p.toml").write_text(text, encoding="utf-8")
    p = load_params(tmp_path / "p.toml")
    assert p.friction[2].tau_f_pos == pytest.approx(pitch["tau_f_pos_nm"], rel=1e-3)
    assert doc["toml"] == out.read_text(encoding="utf-8")
    # replaying the recording measures the same friction
    pairs = analyse_session(doc["session"])
    assert len(pairs) == 1
    live, again = pairs[0]
    assert again.spec.kind == "friction"
    for key in ("tau_f_pos_nm", "tau_f_neg_nm", "mu_pos_nm_s_rad", "mu_neg_nm_s_rad"):
        assert again.metrics[key] == pytest.approx(live[key], rel=1e-6)


def test_identify_bad_params_is_one_line(tmp_path):
    r = _kardan("identify", "friction", "--axis", "yaw", "--params", str(tmp_path / "missing.toml"))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "missing.toml" in r.stderr
