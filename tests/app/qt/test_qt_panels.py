"""Connection bar, simulator panel and 3D view, each built from its model alone."""

import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from app.core.links import SimTransport
from app.core.session import Session
from app.core.telemetry_store import TelemetryStore
from app.qt import connection_bar as cb
from app.qt.bridge import SessionBridge
from app.qt.connection_bar import ConnectionBar
from protocol.types import ReferenceSample, TelemetrySample
from tests.support.fake_client import FakeClient

pytestmark = pytest.mark.gui


# -- connection bar ---------------------------------------------------------------------
@pytest.fixture
def bar(qtbot, fake_session, monkeypatch):
    clock = {"t": 100.0}
    monkeypatch.setattr(cb, "now_s", lambda: clock["t"])
    fake_session.baud = 115200
    b = ConnectionBar(fake_session, SessionBridge(fake_session), poll_ms=0)
    qtbot.addWidget(b)
    return fake_session, b, clock


def test_budget_warns_when_telemetry_does_not_fit(qtbot, bar):
    session, b, _ = bar
    b.update_stats()
    assert not b.budget_fits and "does not fit" in b.budget_label.text()
    b.trate_box.setCurrentText("50 Hz")
    qtbot.waitUntil(lambda: session.fake.trate_hz == 50, timeout=30_000)
    assert b.budget_fits and "does not fit" not in b.budget_label.text()
    b.baud_box.setCurrentText("921600")
    b.trate_box.setCurrentText("100 Hz")
    assert b.budget_fits and session.baud == 921600


def test_rx_rate_and_counters(bar):
    session, b, clock = bar
    b.update_stats()
    session.fake.emit_ticks(200)  # 200 $T + 200 $R + 2 $S
    clock["t"] += 2.0
    b.update_stats()
    assert b.rx_rate_hz == pytest.approx(201.0)
    assert "rx 201 frames/s" in b.rx_label.text() and "device tx drops 0" in b.rx_label.text()


def test_connect_disconnect_and_link_choice(qtbot, bar, monkeypatch):
    session, b, _ = bar
    monkeypatch.setattr("serial.tools.list_ports.comports",
                        lambda: [SimpleNamespace(device="/dev/ttyFAKE1"), SimpleNamespace(device="/dev/ttyFAKE0")])
    b.refresh_ports()
    items = [b.link_box.itemText(i) for i in range(b.link_box.count())]
    assert items == ["sim", "uart:/dev/ttyFAKE0", "uart:/dev/ttyFAKE1"]
    b.connect_button.click()
    qtbot.waitUntil(lambda: session.state == "disconnected" and b.link_box.isEnabled(), timeout=30_000)
    assert b.connect_button.text() == "Connect" and "disconnected" in b.state_label.text()
    b.link_box.setCurrentText("uart:/dev/ttyFAKE0")
    assert b.baud_box.isEnabled()
    session._opener = lambda: FakeClient(rate_hz=0)
    b.connect_button.click()
    qtbot.waitUntil(lambda: session.state == "connected", timeout=30_000)
    assert session.link == "uart:/dev/ttyFAKE0" and not b.link_box.isEnabled()


# -- simulator panel -----------------------------------------------------------------------
class FakeSimTransport(SimTransport):
    """The simulator's transport on a fake device: what ``SimControl.of`` recognises."""

    def __init__(self, device, runner):
        super().__init__(device)
        self.runner = runner


class FakeSim:
    def __init__(self, params):
        self.params = params
        self.noise_scale = 1.0

    def set_params(self, params):
        self.params = params


@pytest.fixture
def sim_panel(qtbot):
    from app.qt.sim_panel import SimPanel
    from plant.params import load_params

    device = SimpleNamespace(sim=FakeSim(load_params()), lock=threading.RLock())
    runner = SimpleNamespace(speed=1.0)

    def opener():
        client = FakeClient(rate_hz=0)
        client.transport = FakeSimTransport(device, runner)
        return client
    session = Session("sim", opener=opener)
    events = []
    session.add_listener(lambda e, p: events.append((e, p)))
    session.connect()
    assert session.wait_idle(30)
    panel = SimPanel(session, SessionBridge(session))
    qtbot.addWidget(panel)
    yield session, panel, device, runner, events
    session.close()


def test_sim_panel_knobs_reach_the_device(qtbot, sim_panel):
    session, panel, device, runner, events = sim_panel
    panel.mass_spin.setValue(0.25)
    panel.noise_spin.setValue(0.0)
    panel.speed_spin.setValue(3.0)
    panel.amp_spins["PITCH"].setValue(10.0)
    panel.freq_spins["PITCH"].setValue(2.0)
    assert session.wait_idle(30)
    assert device.sim.params.payload["mass_kg"] == 0.25
    base_mass = device.sim.params.payload["body3_without"].mass_kg
    assert device.sim.params.bodies[2].mass_kg == pytest.approx(base_mass + 0.25)
    assert device.sim.noise_scale == 0.0 and runner.speed == 3.0
    amp, hz = session.client.base["PITCH"]
    assert amp == pytest.approx(math.radians(10.0)) and hz == 2.0
    panel.mass_spin.setValue(0.5)  # replaces the payload, does not add to it
    assert session.wait_idle(30)
    assert device.sim.params.bodies[2].mass_kg == pytest.approx(base_mass + 0.5)
    preset = panel.preset_box.findText("seed-faithful")
    panel.apply_preset(panel.preset_box.itemData(preset))
    assert session.wait_idle(30)
    assert "seed-faithful" in device.sim.params.source
    assert device.sim.params.payload["mass_kg"] == 0.5  # the payload stays on a new preset
    panel.stop_base()
    assert session.wait_idle(30) and session.client.base["PITCH"][0] == 0.0
    assert not [p for e, p in events if e == "error"]


def test_sim_panel_sends_its_knobs_to_a_fresh_simulator_after_reconnecting(qtbot):
    from app.qt.sim_panel import SimPanel
    from plant.params import load_params

    devices, runners = [], []

    def opener():  # every connect is a new simulated gimbal at its power-up values
        devices.append(SimpleNamespace(sim=FakeSim(load_params()), lock=threading.RLock()))
        runners.append(SimpleNamespace(speed=1.0))
        client = FakeClient(rate_hz=0)
        client.transport = FakeSimTransport(devices[-1], runners[-1])
        return client
    session = Session("sim", opener=opener)
    bridge = SessionBridge(session)
    panel = SimPanel(session, bridge)
    qtbot.addWidget(panel)
    try:
        session.connect()
        qtbot.waitUntil(lambda: session.state == "connected", timeout=30_000)
        assert session.wait_idle(30)
        assert session.client.base == {} and devices[0].sim.params.payload is None  # defaults: nothing sent
        panel.mass_spin.setValue(0.25)
        panel.noise_spin.setValue(0.0)
        panel.speed_spin.setValue(3.0)
        panel.amp_spins["ROLL"].setValue(4.0)
        assert session.wait_idle(30)
        session.disconnect()
        qtbot.waitUntil(lambda: session.state == "disconnected", timeout=30_000)
        session.connect()
        qtbot.waitUntil(lambda: len(devices) == 2 and session.state == "connected", timeout=30_000)
        qtbot.waitUntil(lambda: devices[1].sim.noise_scale == 0.0 and runners[1].speed == 3.0, timeout=30_000)
        assert devices[1].sim.params.payload["mass_kg"] == 0.25
        amp, hz = session.client.base["ROLL"]
        assert amp == pytest.approx(math.radians(4.0)) and hz == 1.0 and "PITCH" not in session.client.base
    finally:
        session.close()


def test_sim_panel_on_a_client_without_a_simulator_says_so(qtbot):
    from app.qt.sim_panel import SimPanel

    session = Session("fake", opener=lambda: FakeClient(rate_hz=0))
    events = []
    session.add_listener(lambda e, p: events.append((e, p)))
    try:
        session.connect()
        panel = SimPanel(session, SessionBridge(session))
        qtbot.addWidget(panel)
        panel.noise_spin.setValue(2.0)
        assert session.wait_idle(30)
        assert any(e == "error" and "not an in-process simulated gimbal" in p for e, p in events)
        panel._on_event("capabilities", {"SIM": "hardware has no simulator"})
        assert not panel.isEnabled() and panel.toolTip() == "hardware has no simulator"
    finally:
        session.close()


# -- 3D view ---------------------------------------------------------------------------------
def test_pose_points_follow_the_kinematics():
    from app.qt.pose_view import pose_points
    from plant import kinematics as kin
    from plant.params import load_params

    params = load_params()
    theta = np.array([0.3, -0.2, 0.5])
    camera = pose_points(params, theta)[-2]
    axis = (camera[1] - camera[0]) / np.linalg.norm(camera[1] - camera[0])
    assert np.allclose(axis, kin.camera_rotation(theta)[:, 0])
    assert np.allclose(camera[0], kin.fk_transforms(params, theta)[2][:3, 3])


def test_pose_view_draws_the_newest_pose_and_reference(qtbot):
    from app.qt.pose_view import PoseView

    store = TelemetryStore(100)
    view = PoseView(store, refresh_ms=0)
    qtbot.addWidget(view)
    view.show()
    before = view.lines[-2].getData()[0].copy()
    store.append_telemetry(TelemetrySample(1, (0.5, 0.1, -0.4), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)))
    store.append_reference(ReferenceSample(1, (0.0, 0.0, 0.0), (0, 0, 0)))
    view.refresh()
    assert view.theta_rad == pytest.approx([0.5, 0.1, -0.4])
    assert not np.allclose(view.lines[-2].getData()[0], before)
    assert np.allclose(view.ghosts[-2].getData()[0], before)  # the ghost is the reference (rest) pose
    assert "yaw +28.6°" in view.label.text()
