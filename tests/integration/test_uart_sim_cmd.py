"""``kardan sim`` hardening (issue 13): bad numbers and paths are one-line errors, a late pty
client gets fresh telemetry."""

import os
import subprocess
import sys
import time

import pytest

from app.cli.sim_cmd import PTY_UNREAD_BYTES, PtyPort
from plant.device import SimulatedGimbal
from protocol.uart.framing import FrameDecoder
from tests.support.paths import REPO_ROOT


def run_sim(*args):
    return subprocess.run([sys.executable, "-m", "app", "sim", *args], capture_output=True, text=True,
                          cwd=REPO_ROOT, timeout=60)


@pytest.mark.parametrize("args,flag", [
    (("--uart", "tcp:0", "--speed", "inf"), "--speed"),
    (("--uart", "tcp:0", "--speed", "nan"), "--speed"),
    (("--uart", "tcp:0", "--nv", "/nonexistent/dir/nv.json"), "--nv"),
])
def test_bad_speed_and_nv_path_are_one_line_errors(args, flag):
    proc = run_sim(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0] and "Traceback" not in proc.stderr
    assert "uart:" not in proc.stdout  # it never started serving


def test_a_late_pty_client_gets_fresh_telemetry_not_seconds_of_old():
    dev = SimulatedGimbal(seed=1)
    port = PtyPort(dev)
    port.start()
    try:
        for _ in range(120):  # 12 s of device time with nobody reading: 600 $T/$R pairs
            dev.advance_ticks(10)
            time.sleep(0.001)  # let the port thread move the bytes
        deadline = time.monotonic() + 10
        while (dev.output_pending or port._pending) and time.monotonic() < deadline:
            time.sleep(0.01)
        fd = os.open(port.name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        data = b""
        try:
            while True:
                try:
                    chunk = os.read(fd, 65536)
                except BlockingIOError:
                    break
                if not chunk:
                    break
                data += chunk
        finally:
            os.close(fd)
    finally:
        port.close()
    assert len(data) <= PTY_UNREAD_BYTES + 4096
    ticks = [int(f.fields[0]) for f in FrameDecoder().feed(data) if f.type == "T"]
    assert len(ticks) < 60  # at most about a second of the default 50 Hz, not 12 s
    assert ticks and ticks[-1] >= dev.firmware.tick_count - 100  # and the newest, not the oldest
