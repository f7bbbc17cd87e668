"""``kardan loop`` over MAVLink: the tuner's experiments through the SERIAL_CONTROL UART passthrough,
against ``kardan sim --mavlink udpin:127.0.0.1:PORT`` in real time over UDP loopback (issue 11:
"works over any link that carries the UART protocol or MAVLink")."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.integration.test_uart_e2e_pty import REPO_ROOT, start_sim, stop_sim
from tests.support.mavlink import free_udp_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def test_loop_margins_over_mavlink_through_the_uart_tunnel(tmp_path):
    port = free_udp_port()
    proc, _pty = start_sim("--mavlink", f"udpin:127.0.0.1:{port}", "--no-truth", "--seed", "0")
    try:
        run = subprocess.run([sys.executable, "-m", "app", "loop", "--axis", "pitch", "--loop", "vel", "--json",
                              "--link", f"mavlink:udpout:127.0.0.1:{port}", "--log-dir", str(tmp_path)],
                             capture_output=True, text=True, cwd=REPO_ROOT, timeout=200)
    finally:
        stop_sim(proc)
    assert run.returncode in (0, 1), run.stderr[-2000:]
    assert "UNSUPPORTED" not in run.stderr
    doc = json.loads(run.stdout)
    text = json.dumps(doc)
    # the velocity loop of the default preset: a crossover and a finite positive phase margin
    assert "phase_margin" in text and "crossover" in text, text[:2000]
    found = []

    def walk(node, key=""):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, k)
        elif isinstance(node, list):
            for v in node:
                walk(v, key)
        elif key.startswith("phase_margin") and isinstance(node, (int, float)):
            found.append(node)

    walk(doc)
    assert found and all(10.0 < pm < 120.0 for pm in found), found


def test_a_mavlink_gimbal_without_the_passthrough_is_a_clear_error(tmp_path):
    """A plain Gimbal Protocol v2 gimbal (no SERIAL_CONTROL): one line, exit 2."""
    script = (
        "import sys, time\n"
        "from plant.device import SimulatedGimbal\n"
        "from plant.mavlink_device import MavlinkGimbalServer\n"
        "from plant.realtime import RealtimeRunner\n"
        "d = SimulatedGimbal(seed=0)\n"
        "s = MavlinkGimbalServer(d, 'udpin:127.0.0.1:{}'.format(sys.argv[1]))\n"
        "s._handlers.pop('SERIAL_CONTROL')\n"
        "s.start(); r = RealtimeRunner(d).start()\n"
        "print('ready', flush=True)\n"
        "time.sleep(120)\n")
    port = free_udp_port()
    gimbal = subprocess.Popen([sys.executable, "-c", script, str(port)], stdout=subprocess.PIPE, text=True,
                              cwd=REPO_ROOT)
    try:
        assert gimbal.stdout.readline().strip() == "ready"
        run = subprocess.run([sys.executable, "-m", "app", "identify", "friction", "--axis", "pitch", "--json",
                              "--link", f"mavlink:udpout:127.0.0.1:{port}", "--log-dir", str(tmp_path)],
                             capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    finally:
        gimbal.kill()
        gimbal.wait(30)
    assert run.returncode == 2
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("kardan: error:")]
    assert len(lines) == 1, run.stderr
    assert "SERIAL_CONTROL" in lines[0] and "Gimbal Protocol v2" in lines[0]
