"""``kardan ping/gains/setpoint/stop/monitor`` on the lock-step sim and on fake links."""

import json
import math
import threading
import time

import pytest

from app.cli import link_cmd
from protocol.links import pipe_pair
from protocol.types import Gain, GainKey
from protocol.uart import FrameDecoder
from protocol.uart import messages as m
from protocol.uart.client import UartClient
from tests.support.cli import run
from tests.support.paths import REPO_ROOT


def test_ping_on_sim(capsys):
    code, out, err = run(capsys, "ping")
    assert code == 0 and "protocol 1" in out and err == ""


def test_gains_get_json_and_table(capsys):
    code, out, _ = run(capsys, "gains", "get", "--json")
    data = json.loads(out)
    assert code == 0 and len(data) == 12 and set(data["POS.PITCH.P"]) == {"K", "Ti_s", "Td_s"}
    code, out, _ = run(capsys, "gains", "get")
    assert code == 0 and len(out.strip().splitlines()) == 13


def test_gains_set_lower_case_and_sign(capsys):
    code, out, err = run(capsys, "gains", "set", "vel", "pitch", "-", "0.812345", "0.05", "0")
    assert code == 0, err
    assert out.strip() == "VEL.PITCH.N: K=0.812345 Ti=0.05 s Td=0 s"


@pytest.mark.parametrize(
    ("argv", "text"),
    [
        (("gains", "set", "vel", "tilt", "p", "1", "0", "0"), "bad gain key"),
        (("gains", "set", "vel", "yaw", "p", "1", "500", "0"), "Ti=500"),
        (("gains", "set", "vel", "yaw", "p", "x", "0", "0"), "not a number"),
        (("setpoint", "fly", "1", "2", "3"), "unknown setpoint mode"),
        (("setpoint", "duty", "2000", "0", "0"), "permille"),
        (("setpoint", "att", "0", "80", "0"), "RANGE"),  # the device NAKs an unreachable attitude
        (("ping", "--link", "uart:/dev/does-not-exist"), "/dev/does-not-exist"),
        (("ping", "--link", "bogus"), "unknown link"),
        (("monitor", "--refresh", "0"), "--refresh"),
    ],
)
def test_errors_are_one_line(capsys, argv, text):
    code, out, err = run(capsys, *argv)
    assert code != 0
    assert err.startswith("kardan: error:") and text in err and err.count("\n") == 1


def test_setpoint_degrees_moves_the_sim(capsys):
    code, out, err = run(capsys, "setpoint", "jpos", "20", "0", "-10", "--wait", "3")
    assert code == 0, err
    line = out.splitlines()[1]
    joints = [float(x) for x in line.split("joints ")[1].split(" deg")[0].split()]
    # Degrees reach the device as radians: the joints head for (20, 0, -10) deg.  Loose
    # bounds: how well the simulated controller tracks is the firmware's test, not this one.
    assert 10 < joints[0] < 30 and abs(joints[1]) < 5 and -20 < joints[2] < -1


def test_setpoint_si_conversion():
    assert link_cmd.setpoint_si("jpos", ["90", "0", "-45"], rad=False) == ("JPOS", (math.pi / 2, 0.0, -math.pi / 4))
    assert link_cmd.setpoint_si("RATE", ["0.5", "0", "0"], rad=True) == ("RATE", (0.5, 0.0, 0.0))
    assert link_cmd.setpoint_si("duty", ["100", "0", "-5"], rad=False) == ("DUTY", (100.0, 0.0, -5.0))


@pytest.fixture
def one_gimbal(monkeypatch):
    """Every command of the test talks to the same lock-step simulated gimbal, like a real
    device that stays powered between commands (the default ``sim`` link is a new one each time)."""
    from app.core.links.sim import make_sim_device, sim_transport

    device = make_sim_device(seed=1)
    monkeypatch.setattr(link_cmd, "_open_client", lambda link, baud, **kw: UartClient(sim_transport(device)))
    return device


def test_stop_and_flash_change_the_device(capsys, one_gimbal):
    fw = one_gimbal.firmware
    key = GainKey("POS", "PITCH", "P")
    factory = fw.get_gain(key)
    assert run(capsys, "setpoint", "jpos", "10", "0", "0")[0] == 0
    one_gimbal.advance_ticks(20)
    assert fw.mode == "JPOS" and any(fw.motor_permille)
    code, out, _ = run(capsys, "stop")
    one_gimbal.advance_ticks(1)
    assert code == 0 and fw.mode == "IDLE" and fw.motor_permille == [0, 0, 0]
    assert run(capsys, "gains", "set", "pos", "pitch", "+", "20", "0", "0")[0] == 0
    assert fw.get_gain(key) == Gain(20.0, 0.0, 0.0) and fw.nv.read() is None  # RAM only
    code, out, _ = run(capsys, "gains", "save")
    assert code == 0 and "save" in out and fw.nv.read()[key] == Gain(20.0, 0.0, 0.0)
    assert run(capsys, "gains", "set", "pos", "pitch", "+", "25", "0", "0")[0] == 0
    code, out, _ = run(capsys, "gains", "load")
    assert code == 0 and "load" in out and fw.get_gain(key) == Gain(20.0, 0.0, 0.0)  # back from flash
    code, out, _ = run(capsys, "gains", "defaults")
    assert code == 0 and "defaults" in out and fw.get_gain(key) == factory != Gain(20.0, 0.0, 0.0)
    assert fw.nv.read()[key] == Gain(20.0, 0.0, 0.0)  # defaults leave the flash alone


def test_monitor_on_sim_stops_by_itself(capsys, monkeypatch):
    clock = SimulatedClock()  # the lock-step sim's device time, and the monitor's clock without the wall's
    monkeypatch.setattr(link_cmd, "_monotonic", clock.monotonic)
    monkeypatch.setattr(link_cmd, "_sleep", clock.sleep)
    code, out, err = run(capsys, "monitor", "--duration", "0.3", "--refresh", "0.1")
    assert code == 0, err
    tables = [t for t in out.split("\n\n") if t.strip()]
    assert len(tables) >= 3
    last = tables[-1].splitlines()
    assert last[0].startswith("link sim  tick ")  # ($S, with the mode, comes once a second)
    assert [row.split()[0] for row in last[4:7]] == ["YAW", "ROLL", "PITCH"]
    assert float(last[0].split("frames/s")[0].split()[-1]) > 0


def silent_link(monkeypatch):
    host, dev = pipe_pair()
    monkeypatch.setattr(link_cmd, "_open_client", lambda link, baud: UartClient(host, timeout_s=0.02))
    return dev


def test_timeout_is_one_line(capsys, monkeypatch):
    silent_link(monkeypatch)
    code, out, err = run(capsys, "ping", "--link", "uart:fake")
    assert code == 2 and "no reply to $PING" in err and err.count("\n") == 1


def test_monitor_reports_link_lost(capsys, monkeypatch):
    host, dev = pipe_pair()
    listening = threading.Event()

    class Client(UartClient):
        def add_listener(self, listener):
            super().add_listener(listener)
            listening.set()

    client = Client(host, timeout_s=0.02)
    monkeypatch.setattr(link_cmd, "_open_client", lambda link, baud: client)

    def device():
        # a sample sent before the monitor listens would not be shown: wait for it, not a timer
        if not listening.wait(30):
            return
        dev.write(m.encode_telemetry_t(7, (0.1, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)))
        deadline = time.monotonic() + 30
        while client.last_tick is None and time.monotonic() < deadline:
            time.sleep(0.005)
        dev.close()  # the cable is pulled once the sample is in

    threading.Thread(target=device, daemon=True).start()
    # the duration only bounds a broken test: the pulled cable ends the monitor
    code, out, err = run(capsys, "monitor", "--link", "uart:fake", "--refresh", "0.05", "--duration", "60")
    assert code == 2 and "link lost" in err
    assert "LINK LOST" in out and "tick 7" in out


def test_gains_set_sends_the_exact_frame(monkeypatch, capsys):
    host, dev = pipe_pair()
    seen = []

    def device():
        dec = FrameDecoder()
        while True:
            try:
                data = dev.read(4096, 0.02)
            except Exception:
                return
            for f in dec.feed(data):
                seen.append(f.raw)
                cmd = m.decode_command(f)
                reply = (m.encode_gain_reply(cmd.key, m.Gain(1.5, 0.25, 0)) if isinstance(cmd, m.GainQuery)
                         else m.encode_ack(f.type))
                dev.write(reply)

    threading.Thread(target=device, daemon=True).start()
    monkeypatch.setattr(link_cmd, "_open_client", lambda link, baud: UartClient(host))
    code, out, err = run(capsys, "gains", "set", "POS", "Roll", "+", "1.5", "0.25", "0", "--link", "uart:x")
    assert code == 0, err
    assert seen[0].startswith(b"$GAIN,POS,ROLL,P,1.5,0.25,0*")
    assert out.strip() == "POS.ROLL.P: K=1.5 Ti=0.25 s Td=0 s"


def test_monitor_ctrl_c_exits_cleanly():
    """SIGINT (Ctrl-C) ends the monitor with exit 0 and no traceback."""
    import os
    import signal
    import subprocess
    import sys

    root = REPO_ROOT
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "monitor", "--refresh", "0.05"], cwd=root, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        # A shell may start us with SIGINT ignored; the child must see it like a terminal user's Ctrl-C.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        first = proc.stdout.readline()  # the first table is out: the monitor is running
        assert first.startswith(b"link sim")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)  # a generous bound: a loaded machine is slow to shut down
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert b"Traceback" not in err and err == b""


def test_render_monitor_in_degrees_with_budget():
    from protocol.types import ReferenceSample, StatusSample, TelemetrySample

    state = link_cmd.MonitorState()
    state("telemetry", TelemetrySample(42, (math.pi / 2, 0.0, -math.pi / 4), (math.pi, 0, 0), (0, 0, 0),
                                       (0.1, 0.2, 0.3), (500.0, -20.0, 0.0)))
    state("reference", ReferenceSample(42, (math.pi / 2, 0, 0), (0, 0, 0)))
    state("status", StatusSample(42, "JPOS", True, 12.5, 3, 4))
    text = link_cmd.render_monitor(state, link="uart:x", frame_rate_hz=100.0, stats={"rx_bad": 1, "retries": 2},
                                   rx_bytes_s=46080.0, baud=921600)
    lines = text.splitlines()
    assert "tick 42" in lines[0] and "46.1 of 92.2 kB/s (50 %)" in lines[0] and "mode JPOS" in lines[0]
    assert "host rx_bad 1  retries 2" in lines[1] and "device rx_bad 3 tx_drop 4" in lines[1]
    yaw = lines[4].split()
    assert yaw[0] == "YAW" and float(yaw[1]) == 90.0 and float(yaw[3]) == 180.0 and yaw[-1] == "500"
    assert float(lines[6].split()[1]) == -45.0


# -- issue 13 item 4: bad numbers and links end as one line, exit 2, never a hang or traceback --
@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (("setpoint", "jpos", "0", "0", "0", "--wait", "1e9"), "--wait"),
        (("setpoint", "jpos", "0", "0", "0", "--wait", "nan"), "--wait"),
        (("monitor", "--duration", "nan"), "--duration"),
        (("monitor", "--duration", "-1"), "--duration"),
        (("monitor", "--refresh", "inf"), "--refresh"),
        (("ping", "--link", "mavlink:udpout:127.0.0.1:99999"), "99999"),
        (("ping", "--link", "mavlink:udpin:127.0.0.1"), "HOST:PORT"),
    ],
)
def test_bad_numbers_and_links_are_one_line_errors(capsys, argv, flag):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.startswith("kardan: error:") and flag in err and err.count("\n") == 1, err


# -- issue 13 item 5: a silent device is reported, and the monitor exits non-zero ----------------
class SimulatedClock:
    """``link_cmd._monotonic`` / ``_sleep`` without waiting on the wall clock."""

    def __init__(self):
        self.t = 1000.0

    def monotonic(self):
        return self.t

    def sleep(self, s):
        self.t += s


def test_monitor_on_a_silent_device_says_so_and_fails(capsys, monkeypatch):
    clock = SimulatedClock()
    monkeypatch.setattr(link_cmd, "_monotonic", clock.monotonic)
    monkeypatch.setattr(link_cmd, "_sleep", clock.sleep)
    host, dev = pipe_pair()  # a device that never sends anything (frozen, e.g. SIGSTOP)
    monkeypatch.setattr(link_cmd, "_open_client", lambda link, baud: UartClient(host))
    code, out, err = run(capsys, "monitor", "--link", "uart:frozen", "--refresh", "0.5", "--duration", "3")
    tables = out.strip().split("\n\n")
    assert len(tables) == 6  # every refresh of the 3 s was shown
    assert ["LINK SILENT" in t for t in tables] == [False, False, True, True, True, True]  # after 1 s
    assert "no telemetry for 3.0 s" in tables[-1]
    assert code == 1 and err.count("\n") == 1 and "silent" in err and "3.0 s" in err


def test_monitor_on_a_talking_device_is_not_silent(capsys, monkeypatch):
    clock = SimulatedClock()
    monkeypatch.setattr(link_cmd, "_monotonic", clock.monotonic)
    host, dev = pipe_pair()
    client = UartClient(host)
    seen = threading.Event()
    client.add_listener(lambda e, p: seen.set() if e == "telemetry" else None)

    def sleep(s):  # the device answers during every refresh
        seen.clear()
        dev.write(m.encode_telemetry_t(int(clock.t), (0.1, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)))
        assert seen.wait(30.0)
        clock.sleep(s)

    monkeypatch.setattr(link_cmd, "_sleep", sleep)
    monkeypatch.setattr(link_cmd, "_open_client", lambda link, baud: client)
    code, out, err = run(capsys, "monitor", "--link", "uart:fake", "--refresh", "0.5", "--duration", "3")
    assert code == 0 and err == "" and "LINK SILENT" not in out


# -- issue 9 item 10: every command that records a session takes --log-dir -------------------------
@pytest.mark.parametrize("argv", [("ping",), ("stop",), ("gains", "get", "--json"),
                                  ("setpoint", "jpos", "0", "0", "0"),
                                  ("monitor", "--duration", "0.1", "--refresh", "0.05")])
def test_recording_commands_take_log_dir(capsys, tmp_path, argv):
    code, out, err = run(capsys, *argv, "--log-dir", str(tmp_path / "logs"))
    assert code == 0, err
    sessions = list((tmp_path / "logs").glob("*.kdlog"))
    assert len(sessions) == 1 and sessions[0].name.endswith("-sim.kdlog")


def test_gui_takes_log_dir_and_refuses_a_bad_link(capsys, monkeypatch, tmp_path):
    import app.qt.app as qt_app

    seen = {}
    monkeypatch.setattr(qt_app, "run", lambda link, **kw: seen.update(link=link, **kw) or 0)
    code, out, err = run(capsys, "gui", "--link", "uart:/dev/ttyX", "--log-dir", str(tmp_path))
    assert code == 0, err
    assert seen["link"] == "uart:/dev/ttyX" and seen["log_dir"] == str(tmp_path)
    code, out, err = run(capsys, "gui", "--link", "mavlink:udpin:0.0.0.0:70000")
    assert code == 2 and "--link" in err and "70000" in err and err.count("\n") == 1
