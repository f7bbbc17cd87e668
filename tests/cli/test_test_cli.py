"""``kardan test`` / ``export`` / ``replay`` end to end on the lock-step simulator."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.core import recording as rec
from tests.support.cli import run
from tests.support.paths import REPO_ROOT

REPO = REPO_ROOT


@pytest.fixture(autouse=True)
def _data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("KARDAN_DATA_DIR", str(tmp_path / "data"))



def test_step_json_is_one_object_and_writes_session_metrics_and_plot(capsys, tmp_path):
    code, out, err = run(capsys, "test", "step", "--axis", "roll", "--loop", "pos", "--amplitude", "30",
                         "--duration", "1.5", "--json", "--log-dir", str(tmp_path))
    assert code == 0, err
    doc = json.loads(out)  # exactly one JSON document on stdout
    assert doc["amplitude_deg"] == pytest.approx(30.0)
    for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_deg", "iae_deg_s"):
        assert key in doc
    assert 0 < doc["rise_time_s"] < 1.0 and doc["passed"] is True
    session, metrics, plot = Path(doc["session"]), Path(doc["metrics_file"]), Path(doc["plots"][0])
    assert session.parent == tmp_path and session.suffix == ".kdlog"
    assert json.loads(metrics.read_text())["rise_time_s"] == doc["rise_time_s"]
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(session) in err and "metrics:" in err  # paths go to stderr with --json
    assert rec.open_session(session).end_clean


def test_a_failed_limit_exits_1(capsys, tmp_path):
    code, out, err = run(capsys, "test", "step", "--axis", "yaw", "--loop", "vel", "--amplitude", "-30",
                         "--duration", "1", "--max", "rise_time_s=0.0001", "--log-dir", str(tmp_path))
    assert code == 1
    assert "FAIL" in out and "rise_time_s" in out and "limit failed" in out


def test_stabilise_and_sweep(capsys, tmp_path):
    code, out, _ = run(capsys, "test", "stabilise", "--axis", "yaw", "--freq", "1", "--amplitude", "5",
                       "--duration", "1", "--json", "--min", "attenuation_db=3", "--log-dir", str(tmp_path))
    doc = json.loads(out)
    assert code == 0 and doc["attenuation_db"] > 3 and doc["base_amplitude_deg"] > 3
    assert {"residual_peak_deg", "residual_rms_deg", "phase_deg"} <= set(doc)
    code, out, _ = run(capsys, "test", "sweep", "--axis", "roll", "--freqs", "0.5,1.5", "--amplitude", "5",
                       "--duration", "1", "--json", "--log-dir", str(tmp_path))
    doc = json.loads(out)
    assert code == 0 and [r["freq_hz"] for r in doc["rows"]] == [0.5, 1.5]
    assert all("magnitude_db" in r and "phase_deg" in r for r in doc["rows"])
    assert Path(doc["plots"][0]).stat().st_size > 1000  # the Bode plot
    code, out, _ = run(capsys, "test", "sweep", "--axis", "pitch", "--freqs", "2", "--amplitude", "5",
                       "--duration", "1", "--no-plot", "--log-dir", str(tmp_path))
    assert code == 0 and "2.000 Hz  magnitude" in out and "1/1 tests passed" in out


def test_run_file(capsys, tmp_path):
    f = tmp_path / "mini.toml"
    f.write_text(
        '[meta]\nname = "mini"\n'
        '[[test]]\nkind = "step"\nloop = "att"\naxis = "pitch"\namplitude_deg = 20\nduration_s = 1.0\npre_s = 0.5\n'
        'limits = { rise_time_s = { max = 0.5 } }\n'
        '[[test]]\nkind = "hold"\nduration_s = 0.2\n'
    )
    code, out, err = run(capsys, "test", "run", str(f), "--json", "--log-dir", str(tmp_path))
    assert code == 0, err
    doc = json.loads(out)
    assert doc["name"] == "mini" and [t["kind"] for t in doc["tests"]] == ["step", "hold"]
    assert doc["tests"][0]["passed"] and doc["passed"]


@pytest.mark.parametrize(
    ("argv", "text"),
    [
        (("test", "sweep", "--axis", "roll", "--freqs", "1,x"), "--freqs"),
        (("test", "stabilise", "--axis", "roll", "--freq", "20"), "0..10 Hz"),
        (("test", "step", "--axis", "roll", "--amplitude", "nan"), "finite"),
        (("test", "step", "--axis", "roll", "--max", "rise_time_s"), "KEY=NUMBER"),
        (("test", "run", "/no/such.toml"), "cannot read"),
        (("test", "step", "--axis", "roll", "--link", "bogus"), "unknown link"),
        (("test", "step", "--axis", "roll", "--link", "replay:x.kdlog"), "--analyse"),
        (("export", "/no/such.kdlog", "--to", "csv"), "no such session"),
        (("replay", "/no/such.kdlog", "--headless"), "no such session"),
    ],
)
def test_errors_are_one_line_exit_2(capsys, argv, text):
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert err.startswith("kardan: error:") and text in err and err.count("\n") == 1


def test_export_and_replay_commands(capsys, tmp_path):
    code, out, _ = run(capsys, "test", "step", "--axis", "pitch", "--amplitude", "10", "--duration", "1",
                       "--json", "--log-dir", str(tmp_path))
    session = json.loads(out)["session"]
    code, out, _ = run(capsys, "export", session, "--to", "csv", "-o", str(tmp_path / "o.csv"))
    assert code == 0 and out.splitlines()[0] == str(tmp_path / "o.csv")
    assert (tmp_path / "o.csv").read_text().startswith("t_s,tick,t_rx_s,theta_yaw_rad")
    code, out, _ = run(capsys, "replay", session, "--headless", "--json", "--analyse")
    doc = json.loads(out)
    assert code == 0 and doc["frames"]["rx.T"] > 100 and doc["bad_frames"] == 0
    assert doc["analysis"][0]["reproduced"] is True


CHILD = """
import sys, time
from app.core.experiments import TestEngine, TestSpec
from app.core.links import open_client
client = open_client("sim", log_dir=sys.argv[1])
def progress(_fraction, _label):
    print(client.last_tick, time.monotonic(), flush=True)
engine = TestEngine(client, recorder=client.recorder, progress=progress)
engine.run(TestSpec("sweep", axis="pitch", amplitude_rad=0.1, freqs_hz=tuple(range(1, 11)), duration_s=30))
"""


def test_sigkill_during_a_recorded_test_keeps_all_but_the_last_second(tmp_path):
    # A recorded sweep on the sim (about 330 s of device time, several s of wall time) reports each tick it has seen
    # with the time; it is SIGKILLed mid-test.
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    seen = []
    try:
        for line in proc.stdout:
            tick, t = line.split()
            seen.append((int(tick), float(t)))
            if seen[-1][1] - seen[0][1] > 2.0:  # 2 s of recording
                break
        assert proc.poll() is None, "the sweep ended before it could be killed"
    finally:
        kill_t = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    (path,) = tmp_path.glob("*.kdlog")
    s = rec.open_session(path)
    assert not s.end_clean
    tel = rec.decode_telemetry(s)
    assert tel.bad_frames == 0
    # every tick the client had seen more than 1 s before the kill is in the file (the recorder
    # flushes every 0.25 s, within 0.5 s; 1 s leaves room for a loaded machine's scheduling)
    must = max(tick for tick, t in seen if t < kill_t - 1.0)
    assert int(tel.columns["tick"][-1]) >= must
    assert len(tel) > 300


def test_progress_bar_only_on_a_terminal():
    import io

    from app.cli.test_cmd import _Bar

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        bar = _Bar(stream)
        bar(0.5, "pos step pitch")
        bar(1.0, "done")
        bar.done()
    assert "50%" in tty.getvalue() and "100%" in tty.getvalue() and "#" in tty.getvalue()
    assert pipe.getvalue() == ""


# -- issue 10: pass/fail that sees oscillation, gain-set files ---------------------------------------
SEED_FILE = str(REPO / "assets" / "tests" / "seed.toml")
SEED_HARDWARE = str(REPO / "assets" / "gains" / "seed-hardware.toml")


def test_seed_file_passes_with_factory_gains_and_fails_pitch_with_the_seed_hardware_set(capsys, tmp_path):
    code, out, err = run(capsys, "test", "run", SEED_FILE, "--json", "--no-plot", "--log-dir", str(tmp_path))
    assert code == 0, out
    factory = {t["name"]: t for t in json.loads(out)["tests"]}
    assert all(t["passed"] for t in factory.values())
    assert not any(t.get("limit_cycle") for t in factory.values())
    # stabilisation: measured (IMU + encoders, the (3.7) filter undone) and true values side by side
    for name in ("stabilise pitch 10 deg 5 Hz", "stabilise roll 10 deg 2 Hz", "stabilise yaw 10 deg 1.215 Hz"):
        t = factory[name]
        assert t["base_corrected"] is True
        assert abs(t["base_amplitude_deg"] - 10.0) < 0.5, (name, t["base_amplitude_deg"])  # within 5 %
        assert abs(t["true_base_amplitude_deg"] - 10.0) < 0.05
        for key in ("residual_peak_deg", "attenuation_db"):
            assert math.isfinite(t[key]) and math.isfinite(t["true_" + key])
    pitch = factory["stabilise pitch 10 deg 5 Hz"]
    assert pitch["base_amplitude_uncorrected_deg"] < 8.5  # what the uncorrected estimate saw
    code, out, err = run(capsys, "test", "run", SEED_FILE, "--gains", SEED_HARDWARE, "--json", "--no-plot",
                         "--log-dir", str(tmp_path))
    assert code == 1
    tests = {t["name"]: t for t in json.loads(out)["tests"]}
    for name in ("pos step pitch +45 deg", "pos step pitch -45 deg"):
        t = tests[name]
        assert not t["passed"] and t["limit_cycle"] is True and t["residual_p2p_deg"] > 5.0
        assert 5.0 < t["residual_freq_hz"] < 15.0  # the pitch limit cycle near 8-9 Hz
        assert any(f.startswith("residual_p2p_deg") for f in t["failures"])
        assert any(f.startswith("settling_time_s") for f in t["failures"])
    assert all(tests[n]["passed"] for n in tests if "pitch" not in n and "yaw" not in n)


def test_gains_apply_reads_back_and_get_toml_round_trips(capsys, tmp_path):
    from app.core.gains import load_gain_set

    code, out, err = run(capsys, "gains", "apply", SEED_HARDWARE)
    assert code == 0 and "12 gain sets written and read back" in out, err
    code, out, _ = run(capsys, "gains", "get", "--toml")
    assert code == 0
    path = tmp_path / "device.toml"
    path.write_text(out)
    from plant.fw_gains import factory_gains

    assert load_gain_set(path) == factory_gains()  # each command opens a fresh sim: its factory set
    assert load_gain_set(SEED_HARDWARE) != factory_gains()


@pytest.mark.parametrize(("content", "match"), [
    (b'[VEL.PITCH.P]\nK = true\nTi_s = 0.01\n', r"bad\.toml: VEL\.PITCH\.P\.K: expected a finite number, got True"),
    (b'[VEL.PITCH.P]\nK = "0.1"\n', r"VEL\.PITCH\.P\.K: expected a finite number"),
    (b'[VEL.PITCH.P]\nTi_s = 0.01\n', r"VEL\.PITCH\.P: K is missing"),
    ('[VEL.PITCH.P]\nK = 0.1\n'.encode("utf-16"), r"bad\.toml: not UTF-8 text"),
    (b'\x00\x01\x02\xff binary', r"bad\.toml: not UTF-8 text"),
])
def test_bad_gain_files_are_one_line_errors_naming_file_and_key(capsys, tmp_path, content, match):
    import re

    path = tmp_path / "bad.toml"
    path.write_bytes(content)
    for argv in (("gains", "apply", str(path)), ("test", "step", "--axis", "roll", "--gains", str(path))):
        code, out, err = run(capsys, *argv)
        assert code == 2 and re.search(match, err), err
        assert err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("text", ["test = [1, 2]\n", '[[test]]\nkind = "step"\naxis = "pitch"\namplitude_deg = 1e9\n',
                                  '[[test]]\nkind = "step"\naxis = "pitch"\n'])
def test_bad_test_files_exit_2_with_one_line(capsys, tmp_path, text):
    path = tmp_path / "t.toml"
    path.write_text(text)
    code, out, err = run(capsys, "test", "run", str(path))
    assert code == 2 and "t.toml test 1" in err and err.count("\n") == 1
