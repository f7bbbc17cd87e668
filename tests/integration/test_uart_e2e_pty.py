"""End to end over a real pseudo-terminal and a TCP socket: ``kardan sim`` in a subprocess."""

import os
import selectors
import signal
import subprocess
import sys
import time

import pytest

from app.core.links import open_client
from protocol.links import open_serial_transport
from protocol.types import Gain, GainKey
from protocol.uart.codec import encode_frame
from protocol.uart.framing import FrameDecoder
from tests.support.paths import REPO_ROOT

pytestmark = pytest.mark.slow


def start_sim(*args):
    """Start ``kardan sim`` and return (process, the link path from its first stdout line)."""
    proc = subprocess.Popen([sys.executable, "-m", "app", "sim", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=REPO_ROOT)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    line = b""
    deadline = time.monotonic() + 120  # a loaded machine is slow to start Python and numpy
    while not line.endswith(b"\n") and time.monotonic() < deadline:
        if sel.select(timeout=1.0):
            chunk = os.read(proc.stdout.fileno(), 1)
            if not chunk:
                break
            line += chunk
    text = line.decode().strip()
    if not text.startswith("uart: "):
        proc.kill()
        raise AssertionError(f"bad first line {text!r}: {proc.stderr.read().decode()}")
    return proc, text[len("uart: "):]


def stop_sim(proc):
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(60)  # a generous bound: a loaded machine is slow to shut down
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.fixture(scope="module")
def pty_sim():
    proc, path = start_sim("--uart", "pty", "--seed", "1")
    yield proc, path
    if proc.poll() is None:
        stop_sim(proc)


def test_pty_ping_gain_readback_and_nak_range(pty_sim):
    _, path = pty_sim
    assert path.startswith("/dev/pts/")
    client = open_client(f"uart:{path}", record=False)
    try:
        info = client.ping()
        assert info.protocol_version == 1 and info.firmware_id.startswith("kardan-sim")
        key = GainKey("VEL", "ROLL", "P")
        client.set_gain(key, Gain(0.654321, 0.0321, 0.0))
        assert client.get_gain(key) == Gain(0.654321, 0.0321, 0.0)
        with pytest.raises(ValueError):  # the client refuses to send it ...
            client.set_gain(key, Gain(1500.0, 0.05, 0.0))
        tick = client.wait_ticks(20, timeout_s=30.0)  # real-time telemetry flows
        assert tick >= 20
    finally:
        client.close()
    # ... so send the bad frame by hand: the device answers NAK RANGE and changes nothing
    raw = open_serial_transport(path)
    try:
        raw.write(encode_frame("GAIN", ("VEL", "ROLL", "P", "1500", "0.05", "0")))
        decoder, replies = FrameDecoder(), []
        deadline = time.monotonic() + 30.0  # bounds a broken test only
        while not replies and time.monotonic() < deadline:
            replies = [f for f in decoder.feed(raw.read(4096, 0.05)) if f.type in ("ACK", "NAK")]
        assert [(f.type, f.fields) for f in replies] == [("NAK", ("GAIN", "RANGE"))]
    finally:
        raw.close()
    client = open_client(f"uart:{path}", record=False)
    try:
        assert client.get_gain(key) == Gain(0.654321, 0.0321, 0.0)
    finally:
        client.close()


def test_pty_is_raw_before_any_client_configures_it(pty_sim):
    # Open the slave with no termios set-up at all: with echo on, the device would read its
    # own telemetry back and answer NAK,T,UNKNOWN; with the raw mode it set, it does not.
    _, path = pty_sim
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    decoder, frames = FrameDecoder(), []

    def enough() -> bool:  # what a fixed 2.5 s window read on a quiet machine, in device time
        return sum(f.type == "T" for f in frames) > 40 and sum(f.type == "S" for f in frames) >= 2

    try:
        deadline = time.monotonic() + 30  # device time, however slow the machine runs it
        while not enough() and time.monotonic() < deadline:
            try:
                frames += decoder.feed(os.read(fd, 65536))
            except BlockingIOError:
                time.sleep(0.02)
    finally:
        os.close(fd)
    assert sum(f.type == "T" for f in frames) > 40
    assert not [f for f in frames if f.type == "NAK"]
    status = [f for f in frames if f.type == "S"]
    assert status and all(s.fields[4] == "0" for s in status)  # rx_bad stays 0


def test_tcp_link_and_clean_exit_on_sigterm():
    proc, url = start_sim("--uart", "tcp:0", "--speed", "2", "--fixed-point", "--baud", "115200")
    try:
        assert url.startswith("socket://127.0.0.1:")
        client = open_client(f"uart:{url}", record=False)
        try:
            info = client.ping()
            assert info.protocol_version == 1 and info.firmware_id.endswith("-iq24")
            client.set_setpoint("JPOS", (0.2, 0.0, 0.0))
        finally:
            client.close()
    finally:
        assert stop_sim(proc) == 0


def test_bad_arguments_are_one_line_errors():
    out = subprocess.run([sys.executable, "-m", "app", "sim", "--uart", "serial:9"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "pty or tcp:PORT" in out.stderr
