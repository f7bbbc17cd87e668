"""``kardan analyse``: output, plots, spans and the one-line errors (exit 2)."""

from __future__ import annotations

import json

import pytest

from tests.support.cli import run
from tests.support.random_setpoints import record_random_session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A 20 s lock-step session of random JPOS steps (seed 1)."""
    return record_random_session(tmp_path_factory.mktemp("analyse-cli"), 20.0, seed=1)


def test_json_holds_every_number_per_axis(session, capsys):
    code, out, _ = run(capsys, "analyse", str(session), "--json")
    assert code == 0
    doc = json.loads(out)
    assert doc["protocol"] == "uart" and doc["fs_hz"] == 100.0 and doc["loop"] == "pos"
    assert doc["methods"]["spectra"]["window"] == "hann" and doc["methods"]["spectra"]["overlap"] == 0.5
    assert "ridge" in doc["methods"]["step_response"]
    for axis in ("yaw", "roll", "pitch"):
        a = doc["axes"][axis]
        s = a["step_response"]
        assert s["windows_used"] > 10 and len(s["mean"]) == len(s["std"]) == len(s["t_s"]) == 100
        assert 0.05 < s["rise_time_s"] < 0.6 and s["overshoot_pct"] >= 0
        assert set(s["mean_response"]) >= {"rise_time_s", "overshoot_pct", "settling_time_s", "peak_time_s"}
        for q in ("gyro", "encoder_rate", "duty"):
            for reg in ("all", "rest", "moving"):
                sp = a["spectra"][q][reg]
                assert len(sp["freq_hz"]) == len(sp["psd"]) == 33 and sp["segments"] > 0
                assert 1 <= len(sp["peaks"]) <= 5
        assert set(a["buzz"]) >= {"sign_flips_per_s", "duty_rms_permille", "joint_p2p_counts", "rest_s"}


def test_text_span_axis_and_plots(session, capsys, tmp_path):
    png = tmp_path / "an.png"
    code, out, _ = run(capsys, "analyse", str(session), "--axis", "roll", "--from", "2", "--to", "18",
                       "--plot", str(png))
    assert code == 0
    assert "roll" in out and "pitch\n" not in out and "span:     2.00..18.00 s" in out
    assert "loop:     pos (theta_ref -> theta)" in out
    for p in (png, tmp_path / "an-spectra.png", tmp_path / "an-spectrogram.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"plot:     {p}" in out


def test_vel_loop_estimates_omega_against_omega_ref(session, capsys):
    code, out, _ = run(capsys, "analyse", str(session), "--json", "--loop", "vel", "--axis", "yaw")
    s = json.loads(out)["axes"]["yaw"]["step_response"]
    assert code == 0 and s["response_s"] == 0.5 and s["window_s"] == 1.5 and s["windows_used"] > 10
    assert s["min_move"] == pytest.approx(0.349, abs=1e-3)  # 20 deg/s of summed reference change
    assert s["rise_time_s"] is not None


@pytest.mark.parametrize("argv,message", [
    (["--from", "5", "--to", "5"], "--to 5 must be after --from 5"),
    (["--from", "500"], "holds 0 samples"),
    (["--plot", "x.jpg"], "give a .png"),
    (["--plot", "/no/such/dir/x.png"], "does not exist"),
])
def test_bad_flags_are_one_line_errors(session, capsys, argv, message):
    code, out, err = run(capsys, "analyse", str(session), *argv)
    assert code == 2 and out == "" and message in err and err.count("\n") == 1


def test_bad_files_are_one_line_errors(capsys, tmp_path):
    code, _, err = run(capsys, "analyse", str(tmp_path / "none.kdlog"))
    assert code == 2 and "no such session file" in err
    junk = tmp_path / "junk.kdlog"
    junk.write_bytes(b"not a session")
    code, _, err = run(capsys, "analyse", str(junk))
    assert code == 2 and "not a Kardan session" in err
    tlog = tmp_path / "alone.tlog"
    tlog.write_bytes(b"")
    code, _, err = run(capsys, "analyse", str(tlog))
    assert code == 2 and "alone.kdlog, which is missing" in err


def test_a_tlog_names_its_session(session, capsys, tmp_path):
    kd = tmp_path / "s.kdlog"
    kd.write_bytes(session.read_bytes())
    (tmp_path / "s.tlog").write_bytes(b"")
    code, out, _ = run(capsys, "analyse", str(tmp_path / "s.tlog"), "--json", "--axis", "yaw")
    assert code == 0 and json.loads(out)["session"] == str(kd)
