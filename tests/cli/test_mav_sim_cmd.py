"""The simulated gimbal in a subprocess, reached only over UDP loopback.

Runs ``kardan sim --uart tcp:0 --mavlink udpin:127.0.0.1:PORT``: one gimbal behind both links.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time

import pytest

from protocol.errors import CommandRejected
from protocol.mavlink import codec
from protocol.mavlink.client import open_mavlink_client
from protocol.types import Gain, GainKey

pytestmark = pytest.mark.timeout(90)


def test_sim_help_offers_mavlink():
    help_text = subprocess.run([sys.executable, "-m", "app", "sim", "--help"], capture_output=True,
                               text=True, timeout=60).stdout
    assert "--mavlink CONN" in help_text and "--uart" in help_text


@pytest.fixture(scope="module")
def sim_process():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = [sys.executable, "-m", "app", "sim", "--uart", "tcp:0", "--mavlink", f"udpin:127.0.0.1:{port}"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline().strip()  # kardan sim prints "uart: <url>" then "mavlink: <conn>" first
    if not first.startswith("uart: "):
        proc.kill()
        pytest.fail(f"kardan sim printed {first!r} first (exit {proc.wait(timeout=5)}): {proc.stderr.read()}")
    uart = first[len("uart: "):]
    yield port, proc, uart
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


def _client(port: int, **kw):
    return open_mavlink_client(f"udpout:127.0.0.1:{port}", discovery_timeout_s=20.0, **kw)


def test_subprocess_gimbal_end_to_end(sim_process):
    port, proc, _uart = sim_process
    c = _client(port)
    try:
        assert proc.poll() is None, proc.stderr.read()
        assert (c.device_info.system_id, c.device_info.component_id) == (1, 154)
        # attitude setpoint reached
        c.set_setpoint("ATT", (math.radians(20), 0.0, math.radians(-30)))
        c.wait_ticks(200)
        roll, pitch, yaw = (math.degrees(v) for v in codec.euler321_from_quat(c.attitude_status.q))
        assert pitch == pytest.approx(-30, abs=2) and yaw == pytest.approx(20, abs=2)
        # rate setpoint moves
        yaw0 = codec.euler321_from_quat(c.attitude_status.q)[2]
        for _ in range(2):
            c.set_setpoint("RATE", (-0.5, 0.0, 0.0))
            c.wait_ticks(40)
        assert codec.euler321_from_quat(c.attitude_status.q)[2] - yaw0 < -0.2
        # parameter set / read back / rejected set leaves it unchanged
        key = GainKey("POS", "YAW", "P")
        c.set_gain(key, Gain(38.5, 0.0, 0.0))
        assert c.get_gain(key) == Gain(38.5, 0.0, 0.0)
        with pytest.raises(CommandRejected):
            c.set_param("POS_YAW_P_TI", -3.0)
        assert c.get_param("POS_YAW_P_TI") == 0.0
        # handover to a second ground station
        other = _client(port, component_id=191)
        try:
            assert other.in_control
            deadline = time.monotonic() + 30  # bounds a broken test only
            while c.in_control and time.monotonic() < deadline:
                time.sleep(0.05)
            assert c.in_control is False
            with pytest.raises(CommandRejected):
                c.set_setpoint("ATT", (0.0, 0.0, 0.0))
        finally:
            other.close()
    finally:
        c.close()
    assert proc.poll() is None  # the gimbal survived all of it


def test_uart_and_mavlink_drive_the_same_gimbal(sim_process):
    port, proc, uart = sim_process
    from app.core.links import open_client

    key = GainKey("VEL", "PITCH", "N")
    m = _client(port, component_id=195, take_control=False)
    # the gimbal runs in real time in another process: on a loaded machine it may not get the
    # CPU within the protocol's 200 ms, so this test (about both links reaching one gimbal) waits 2 s
    u = open_client(f"uart:{uart}", record=False, timeout_s=2.0)
    try:
        m.set_gain(key, Gain(0.0625, 0.02, 0.0))
        assert u.get_gain(key) == Gain(0.0625, 0.02, 0.0)    # set over MAVLink, read over UART
        u.set_gain(key, Gain(0.07, 0.01, 0.0))
        assert m.get_gain(key) == Gain(0.07, 0.01, 0.0)      # and the other way round
    finally:
        u.close()
        m.close()


# -- MAVLink 2 signing from the command line (issue 13 item 9) ------------------------------------------
SIGNING_KEY = bytes(range(100, 132))


def test_sim_signing_key_and_link_signing_key(tmp_path, capsys):
    import socket

    from protocol.errors import ReplyTimeout
    from tests.support.cli import run

    key_file = tmp_path / "gimbal.key"
    key_file.write_text(SIGNING_KEY.hex() + "\n")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "app", "sim", "--uart", "tcp:0", "--mavlink",
                             f"udpin:127.0.0.1:{port}", "--signing-key", str(key_file)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith("uart: ")
        assert proc.stdout.readline().strip() == f"mavlink: udpin:127.0.0.1:{port}"
        link = f"mavlink:udpout:127.0.0.1:{port}"
        code, out, err = run(capsys, "ping", "--link", link, "--signing-key", str(key_file),
                             "--log-dir", str(tmp_path))
        assert code == 0, err
        assert "gimbal: sysid 1 compid 154" in out
        with pytest.raises(ReplyTimeout):  # without the key the gimbal does not answer
            open_mavlink_client(f"udpout:127.0.0.1:{port}", discovery_timeout_s=1.5)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=60)  # a generous bound: a loaded machine is slow to shut down
    assert "warning" not in err  # loopback only: no network warning


def test_signing_key_errors(tmp_path, capsys):
    from tests.support.cli import run

    bad = tmp_path / "bad.key"
    bad.write_text("not a key")
    code, _out, err = run(capsys, "ping", "--link", "mavlink:udpout:127.0.0.1:9", "--signing-key", str(bad))
    assert code == 2 and "bad.key" in err and len(err.strip().splitlines()) == 1
    code, _out, err = run(capsys, "ping", "--link", "sim", "--signing-key", str(bad))
    assert code == 2 and "mavlink:" in err
    proc = subprocess.run([sys.executable, "-m", "app", "sim", "--uart", "tcp:0", "--mavlink", "udpin:127.0.0.1:0",
                           "--signing-key", str(tmp_path / "missing.key")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "missing.key" in proc.stderr and "Traceback" not in proc.stderr


def test_sim_warns_when_listening_on_the_network_without_a_key(monkeypatch, capsys):
    """``udpin:0.0.0.0`` without ``--signing-key`` says so on stderr (no socket is opened here)."""
    import argparse

    import plant.mavlink_device
    from app.cli import sim_cmd

    class NoSocket:
        kind, name = "mavlink", "-"

        def __init__(self, device, conn, signing_key=None) -> None:
            self.signing_key = signing_key

        def start(self) -> None:
            pass

        def close(self) -> None:
            pass

    monkeypatch.setattr(plant.mavlink_device, "MavlinkGimbalServer", NoSocket)
    from plant.device import SimulatedGimbal

    device = SimulatedGimbal(seed=0)
    for conn, warned in (("udpin:0.0.0.0:14560", True), ("udpin:127.0.0.1:14560", False)):
        args = argparse.Namespace(uart="tcp:0", mavlink=[conn], signing_key=None)
        links = sim_cmd.attach_links(args, device)
        for link in links:
            link.start()
        for link in links:
            link.close()
        err = capsys.readouterr().err
        assert ("open to anyone" in err or "without --signing-key" in err) is warned, err
