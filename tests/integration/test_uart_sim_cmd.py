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


def _settle(dev, port) -> None:
    """Until the port thread has moved all the device's output (into the pty, or discarded)."""
    deadline = time.monotonic() + 30  # bounds a broken test only
    while (dev.output_pending or port._pending) and time.monotonic() < deadline:
        time.sleep(0.01)


def _read_waiting(fd) -> bytes:
    data = b""
    while True:
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            return data
        if not chunk:
            return data
        data += chunk


def test_a_late_pty_client_gets_fresh_telemetry_not_seconds_of_old():
    dev = SimulatedGimbal(seed=1)
    port = PtyPort(dev)
    port.start()
    try:
        for _ in range(120):  # 12 s of device time with nobody reading: 600 $T/$R pairs
            dev.advance_ticks(10)
            time.sleep(0.001)  # let the port thread move the bytes
        _settle(dev, port)
        fd = os.open(port.name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        try:
            # What waited for a late client.  It may be nothing: when the last of the output
            # came while the pty was full, the port flushed it all (how much the port thread
            # moved between flushes depends on how often a loaded machine let it run).
            stale = _read_waiting(fd)
            dev.advance_ticks(20)  # the device runs on while the client reads
            _settle(dev, port)
            fresh = _read_waiting(fd)
        finally:
            os.close(fd)
    finally:
        port.close()
    assert len(stale) <= PTY_UNREAD_BYTES + 4096
    ticks = [int(f.fields[0]) for f in FrameDecoder().feed(stale + fresh) if f.type == "T"]
    assert len(ticks) < 60  # at most about a second of the default 50 Hz, not 12 s
    assert ticks and ticks[-1] == dev.firmware.tick_count  # and the newest, not the oldest
    assert [int(f.fields[0]) for f in FrameDecoder().feed(fresh) if f.type == "T"] == list(
        range(dev.firmware.tick_count - 18, dev.firmware.tick_count + 1, 2))  # every tick since it read
