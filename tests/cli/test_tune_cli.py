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


def test_tune_pitch_identifies_measures_and_verifies_without_writing(tmp_path):
    r = _run("--axis", "pitch", "--json", "--link", "direct", tmp_path=tmp_path)
    assert r.returncode in (0, 1), r.stderr
    doc = json.loads(r.stdout)
    # the plant from the duty steps: no-load 17 V / (125 * 0.012) = 11.3 rad/s per duty, friction lowers it
    assert doc["margins_source"].startswith("VEL: measured")
    for d in ("P", "N"):
        m = doc["models"][f"pitch.{d}"]
        assert 4.0 < m["K_rad_s"] < 14.0 and m["source"] == "duty_step+loop"
        v = doc["margins"].get(f"VEL.PITCH.{d}")
        if v is not None and not any(u.startswith(f"VEL.PITCH.{d}") for u in doc["unmet"]):
            assert v["pm_deg"] >= 45 and v["ms"] <= 1.6
    assert [loop["stage"] for loop in doc["loops"]][:2] == ["design", "proposed"]
    assert doc["hunts"] and all("pitch" in probe for probe in doc["hunts"])
    rows = {row["name"]: row for row in doc["verify"]["tests"]}
    if "pitch" not in doc["kept_present"]:
        for name in ("pos step pitch +45 deg", "pos step pitch -45 deg"):
            assert rows[name]["limit_cycle"]["proposed"] is False
            assert rows[name]["settling_time_s"]["proposed"] is not None
            assert rows[name]["overshoot_pct"]["proposed"] <= 10
        assert doc["proposed"]["VEL.PITCH.P"] != doc["present"]["VEL.PITCH.P"]
    assert doc["applied"] is False and doc["saved"] is False  # no --apply: nothing written
    assert doc["device_s"] <= 300


def test_ctrl_c_cancels_the_tune_job_and_writes_the_present_gains_back(monkeypatch):
    """Ctrl-C while the CLI waits for the tune job: the job is cancelled on its lane, the
    present gains are written back, and the CLI fails with the reason (exit 2)."""
    from app.cli import CliError
    from app.cli.tune_cmd import run_tune_job
    from app.core.jobs import Job
    from app.core.links.direct import DirectClient
    from app.core.tuning.autotune import read_gains
    from protocol.types import Gain, GainKey

    client = DirectClient(seed=0)
    client.wait_ticks(1)
    key = GainKey("VEL", "PITCH", "P")
    client.set_gain(key, Gain(0.123, 0.05, 0.0))
    present = read_gains(client)
    waits = []
    real_wait = Job.wait

    def wait(self, timeout_s=None):
        # the first poll after the identification started: the user presses Ctrl-C
        waits.append(self.label)
        if self.label.startswith("measure loops") and len(waits) < 10_000 and not self.token.cancelled:
            raise KeyboardInterrupt
        return real_wait(self, timeout_s)

    monkeypatch.setattr(Job, "wait", wait)
    try:
        with pytest.raises(CliError, match="tune cancelled: interrupted"):
            run_tune_job(client, axes=("pitch",), link="direct")
        assert read_gains(client) == present
        assert client.get_gain(key) == Gain(0.123, 0.05, 0.0)
    finally:
        client.close()


def test_gains_file_is_the_present_set_of_the_tune(monkeypatch, capsys):
    """``--gains SET.toml``: the set is in RAM (confirmed) before the tune starts, so it is the
    present set the A/B compares with; a bad file is a one-line error naming the flag (exit 2)
    before anything is written."""
    from app.cli import main, tune_cmd
    from app.core.gains import load_gain_set
    from app.core.tuning.autotune import TuneOutcome, read_gains

    seen = []

    def fake_job(client, **kw):
        seen.append(read_gains(client))
        out = TuneOutcome(present=seen[-1], proposed=seen[-1])
        out.verify = {"tests": []}
        return out

    monkeypatch.setattr(tune_cmd, "run_tune_job", fake_job)
    hardware = ROOT / "assets/gains/seed-hardware.toml"
    assert main(["tune", "--link", "direct", "--json", "--gains", str(hardware)]) == 1  # (the fake does not verify)
    want = load_gain_set(hardware)
    assert {k: seen[0][k] for k in want} == want
    doc = json.loads(capsys.readouterr().out)
    assert doc["present"]["POS.PITCH.P"]["K"] == want[next(k for k in want if str(k) == "POS.PITCH.P")].K
    bad = ROOT / "assets/tests/seed.toml"  # a test file, not a gain set
    assert main(["tune", "--link", "direct", "--gains", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("kardan: error: --gains: ") and len(seen) == 1


def test_signing_key_reaches_the_mavlink_opener_and_is_refused_on_other_links(monkeypatch, tmp_path, capsys):
    from app.cli import main
    from app.core import links
    from protocol.errors import LinkError

    key = tmp_path / "gimbal.key"
    key.write_text("ab" * 32 + "\n")
    assert main(["tune", "--link", "sim", "--signing-key", str(key)]) == 2
    assert "--signing-key is for mavlink: links" in capsys.readouterr().err
    seen = {}

    def opener(link, **kw):
        seen.update(kw, link=link)
        raise LinkError("no gimbal here")  # stop before any experiment

    monkeypatch.setattr(links, "open_client", opener)
    assert main(["tune", "--link", "mavlink:udpout:127.0.0.1:9", "--signing-key", str(key)]) == 2
    assert seen["link"] == "mavlink:udpout:127.0.0.1:9" and seen["uart"] is True
    assert seen["signing_key"] == bytes.fromhex("ab" * 32)
