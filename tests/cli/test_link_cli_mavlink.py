"""``kardan ping / setpoint / monitor``: gimbal ids and control holder (MAVLink), pose after ``--wait``."""

from __future__ import annotations

import pytest

from app.cli import link_cmd
from protocol.types import DeviceInfo, TelemetrySample
from tests.support.cli import run
from tests.support.wait import wait_until


class ScriptedClient:
    """Just enough of a GimbalClient for the link commands; telemetry only inside wait_ticks."""

    def __init__(self, info: DeviceInfo, control: str | None = None) -> None:
        self.info = info
        self.device_info = info
        self._control = control
        self.listeners = []
        self.last_tick = 100
        self.on_wait = None   # called at the start of wait_ticks (to look at stdout then)
        self.closed = False
        self.lockstep = False

    def control_text(self) -> str | None:
        return self._control  # None: a link without gimbal-manager control (UART)

    def stats(self) -> dict:
        return {}

    def add_listener(self, fn) -> None:
        self.listeners.append(fn)

    def emit(self, event, payload) -> None:
        for fn in self.listeners:
            fn(event, payload)

    def ping(self) -> DeviceInfo:
        return self.info

    def set_setpoint(self, mode, values) -> None:
        self.target = tuple(values)
        # the device's newest sample when it accepts: still where it was
        self.emit("telemetry", _sample(self.last_tick, (0.0, 0.0, 0.0)))

    def wait_ticks(self, n: int, timeout_s: float = 10.0) -> int:
        if self.on_wait is not None:
            self.on_wait()
        start = self.last_tick
        for i in range(1, n + 1):  # moves linearly to the target over the wait
            self.last_tick = start + i
            self.emit("telemetry", _sample(self.last_tick, tuple(v * i / n for v in self.target)))
        return self.last_tick

    def close(self) -> None:
        self.closed = True


def _sample(tick, theta):
    return TelemetrySample(tick, theta, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), theta, (0.0, 0.0, 0.0))


def use(monkeypatch, client):
    calls = []

    def opener(link, baud, **kwargs):
        calls.append(kwargs)
        return client
    monkeypatch.setattr(link_cmd, "_open_client", opener)
    return calls


def test_ping_shows_mavlink_ids_and_control_without_taking_it(capsys, monkeypatch):
    client = ScriptedClient(DeviceInfo(2, "Acme G3 1.2.0", 7, 154), control="primary: 200/191")
    calls = use(monkeypatch, client)
    code, out, err = run(capsys, "ping", "--link", "mavlink:udpin:0.0.0.0:14550")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("mavlink:udpin:0.0.0.0:14550: protocol 2, firmware Acme G3 1.2.0 (")
    assert lines[1:] == ["gimbal: sysid 7 compid 154", "control: primary: 200/191"]
    assert calls == [{"take_control": False}] and client.closed


def test_ping_over_uart_keeps_its_one_line(capsys, monkeypatch):
    calls = use(monkeypatch, ScriptedClient(DeviceInfo(1, "kardan-fw-2")))
    code, out, _ = run(capsys, "ping", "--link", "uart:/dev/ttyX")
    assert code == 0 and len(out.splitlines()) == 1 and "firmware kardan-fw-2" in out
    assert calls == [{}]  # nothing MAVLink-specific passed to a UART link


def test_setpoint_wait_prints_the_pose_after_the_wait(capsys, monkeypatch):
    client = ScriptedClient(DeviceInfo(1, "fw"))
    seen_before_wait = []
    client.on_wait = lambda: seen_before_wait.append(capsys.readouterr().out)
    calls = use(monkeypatch, client)
    code, out, err = run(capsys, "setpoint", "jpos", "30", "0", "-20", "--wait", "2", "--link", "uart:x")
    assert code == 0, err
    # "accepted" is out before the wait starts; the pose comes after it, from its last tick
    assert seen_before_wait == ["JPOS setpoint yaw 30 roll 0 pitch -20 deg: accepted\n"]
    assert out == "tick 300: joints 30.00 0.00 -20.00 deg, camera attitude 30.00 0.00 -20.00 deg (after 2 s)\n"
    assert calls == [{}]  # a command that moves the gimbal takes control (the default)


def test_setpoint_without_wait_says_the_pose_is_from_acceptance(capsys, monkeypatch):
    use(monkeypatch, ScriptedClient(DeviceInfo(1, "fw")))
    code, out, _ = run(capsys, "setpoint", "att", "0", "0", "-20", "--link", "uart:x")
    assert code == 0
    assert out.splitlines()[1] == ("tick 100: joints 0.00 0.00 0.00 deg, camera attitude 0.00 0.00 0.00 deg "
                                   "(when accepted; --wait S shows where it went)")


def test_setpoint_wait_without_telemetry_says_so(capsys, monkeypatch):
    client = ScriptedClient(DeviceInfo(2, "fw", 1, 154))
    client.wait_ticks = lambda n, timeout_s=10.0: 100 + n  # device time moved, no telemetry stream
    use(monkeypatch, client)
    code, out, _ = run(capsys, "setpoint", "att", "0", "0", "-20", "--wait", "1", "--link", "mavlink:x")
    assert code == 0 and out.splitlines()[1] == "tick 200: no telemetry from the gimbal during the wait"


def test_monitor_shows_the_gimbal_and_follows_the_control_holder():
    state = link_cmd.MonitorState()
    text = link_cmd.render_monitor(state, link="sim", frame_rate_hz=0.0, stats={})
    assert "control" not in text and "gimbal" not in text  # UART: no such line
    state.gimbal = "sysid 1 compid 154"
    state.control = "primary: 245/190 (this Kardan)"
    state("control", "primary: 245/191")
    text = link_cmd.render_monitor(state, link="mavlink:x", frame_rate_hz=0.0, stats={})
    assert text.splitlines()[-1] == "gimbal sysid 1 compid 154  control: primary: 245/191"


# -- end to end: the simulated gimbal behind a real UDP port -------------------------------------
@pytest.fixture
def mavlink_gimbal(make_mavlink_gimbal):
    port, _, server = make_mavlink_gimbal(seed=4)
    return f"mavlink:udpout:127.0.0.1:{port}", port, server


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_cli_over_mavlink_ids_control_and_pose(capsys, mavlink_gimbal):
    from protocol.mavlink.client import open_mavlink_client

    link, port, server = mavlink_gimbal
    code, out, err = run(capsys, "ping", "--link", link, "--baud", "115200")
    assert code == 0, err
    assert out.splitlines()[1:] == ["gimbal: sysid 1 compid 154", "control: primary: nobody"]
    assert server.primary == (0, 0)  # ping only looked
    code, out, err = run(capsys, "setpoint", "att", "10", "0", "-20", "--wait", "1.5", "--link", link)
    assert code == 0, err
    # it took control and gave it back when it exited (the release is a datagram the real-time
    # gimbal handles on its next tick: wait for it rather than race it)
    assert wait_until(lambda: server.primary == (0, 0), timeout_s=30.0), server.primary
    pose = out.splitlines()[1]
    attitude = [float(v) for v in pose.split("camera attitude ")[1].split(" deg")[0].split()]
    assert pose.endswith("(after 1.5 s)")
    assert attitude[0] == pytest.approx(10.0, abs=2.0) and attitude[2] == pytest.approx(-20.0, abs=2.0)
    other = open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=191)  # another ground station
    try:
        code, out, _ = run(capsys, "ping", "--link", link)
        assert out.splitlines()[2] == "control: primary: 245/191"
        code, out, _ = run(capsys, "monitor", "--link", link, "--duration", "0.2", "--refresh", "0.1")
        tables = [t for t in out.split("\n\n") if t.strip()]
        assert code == 0 and tables[-1].splitlines()[-1] == "gimbal sysid 1 compid 154  control: primary: 245/191"
    finally:
        other.close()
