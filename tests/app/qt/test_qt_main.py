"""Main window: composed panels, STOP, messages, settings; end to end on the simulated gimbal."""

import math
import os

import numpy as np
import pytest
from PySide6.QtCore import Qt

from app.core.gains import GainState
from app.core.session import Session
from app.core.settings import Settings
from app.qt.main_window import MainWindow
from app.qt.pose_view import pose_points, project
from protocol.types import TERMS, Gain, GainKey
from tests.support.fake_client import FakeClient, FakeOpener

pytestmark = pytest.mark.gui
KEY = GainKey("POS", "PITCH", "P")


@pytest.fixture
def window(qtbot, fake_session):
    w = MainWindow(fake_session, Settings(), redraw_ms=0)
    qtbot.addWidget(w)
    w.show()
    return fake_session, w


def test_status_bar_shows_firmware_and_errors(qtbot, window):
    session, w = window
    assert "fake-fw-0.1" in w.firmware_label.text()  # the session connected before the window
    assert "protocol v1" in w.firmware_label.text()
    session.fake.hang = True
    session.set_mode("JPOS")
    qtbot.waitUntil(lambda: any("no reply" in m for m in w.messages), timeout=30_000)
    assert "no reply" in w.statusBar().currentMessage()


def test_stop_button_and_escape(qtbot, window):
    session, w = window
    session.set_mode("RATE")
    session.wait_idle(30)
    w.stop_button.click()
    qtbot.waitUntil(lambda: session.fake.mode == "IDLE", timeout=30_000)
    session.set_mode("JPOS")
    session.wait_idle(30)
    w.gains_panel.table.setFocus()
    qtbot.keyClick(w.gains_panel.table, Qt.Key.Key_Escape)
    qtbot.waitUntil(lambda: session.fake.mode == "IDLE", timeout=30_000)
    assert [c for c in session.fake.commands if c[0] == "STOP"] == [("STOP",), ("STOP",)]


def test_settings_persist_across_windows(qtbot, fake_session):
    w = MainWindow(fake_session, Settings(), redraw_ms=0)
    qtbot.addWidget(w)
    w.plot_panel.set_window_s(42)
    w.plot_panel.set_signal_visible("motor", False)
    w.save_settings()
    assert os.path.exists(Settings().path)
    w2 = MainWindow(fake_session, Settings(), redraw_ms=0)
    qtbot.addWidget(w2)
    assert w2.plot_panel.window_s == 42.0 and "motor" in w2.plot_panel.hidden
    assert Settings().get("last_link") == "fake"


def test_broken_settings_file_is_kept_aside(qtbot, fake_session):
    s = Settings()
    s.path.parent.mkdir(parents=True, exist_ok=True)
    s.path.write_text("window_s = [unclosed")
    w = MainWindow(fake_session, Settings(), redraw_ms=0)
    qtbot.addWidget(w)
    assert any("unusable" in m for m in w.messages)
    assert s.path.with_name("gui.toml.bad").read_text() == "window_s = [unclosed"


def test_lost_link_is_shown_and_reconnects(qtbot):
    opener = FakeOpener()
    clients = opener.clients
    session = Session("fake", opener=opener, backoff_s=(0.01,))
    w = MainWindow(session, None, redraw_ms=0)
    qtbot.addWidget(w)
    session.connect()
    qtbot.waitUntil(lambda: session.state == "connected", timeout=30_000)
    clients[0].kill()
    qtbot.waitUntil(lambda: len(clients) == 2 and "connected" in w.connection_bar.state_label.text(),
                    timeout=30_000)
    assert any("link lost" in m for m in w.messages)
    w.close()


# -- end to end on the simulated gimbal ----------------------------------------------------
@pytest.fixture
def sim_window(qtbot):
    session = Session("sim", telemetry_hz=100, speed=4.0)
    w = MainWindow(session, Settings(), redraw_ms=50)
    qtbot.addWidget(w)
    w.show()
    session.connect()
    qtbot.waitUntil(lambda: session.state == "connected", timeout=30_000)
    qtbot.waitUntil(lambda: w.gains_panel.cell_state(KEY) is GainState.CONFIRMED, timeout=30_000)
    yield session, w
    w.close()


def device(session):
    return session.client.transport.device


@pytest.mark.slow
def test_sim_end_to_end(qtbot, sim_window):
    session, w = sim_window
    gp = w.gains_panel
    # plots fill from the simulated gimbal's telemetry
    qtbot.waitUntil(lambda: len(session.store.telemetry) > 50 and w.plot_panel.frames > 2, timeout=30_000)
    old_k = session.gains.entry(KEY).confirmed.K
    # edit a gain: the device confirms it, the cell shows it
    gp.table.item(gp._row[KEY], TERMS.index("K")).setText(f"{old_k + 5:g}")
    qtbot.waitUntil(lambda: gp.cell_state(KEY) is GainState.CONFIRMED
                    and session.gains.entry(KEY).confirmed.K == old_k + 5, timeout=30_000)
    assert gp.cell_text(KEY, "K").startswith(f"{old_k + 5:g}")
    assert session.client.get_gain(KEY).K == old_k + 5  # really on the device
    # a value out of range is rejected, the old value stays
    gp.table.item(gp._row[KEY], TERMS.index("K")).setText("5000")
    qtbot.waitUntil(lambda: gp.cell_state(KEY) is GainState.REJECTED
                    and gp.cell_text(KEY, "K").startswith(f"{old_k + 5:g}"), timeout=30_000)
    assert session.client.get_gain(KEY).K == old_k + 5
    # move the pitch joint, then STOP
    sp = w.setpoint_panel
    sp.mode_box.setCurrentText("JPOS")
    sp.set_values_display((0.0, 0.0, 15.0))
    sp.send_button.click()
    qtbot.waitUntil(lambda: abs(session.store.snapshot().channel("theta_rad.PITCH")[1][-1]
                                - math.radians(15.0)) < math.radians(2.0), timeout=30_000)
    # the 3D view draws that pose: its joint angles, its label, and a camera line moved off the rest pose
    pv = w.pose_view
    w.docks["3D view"].show()
    w.docks["3D view"].raise_()
    qtbot.waitUntil(lambda: pv.isVisible() and abs(pv.theta_rad[2] - math.radians(15.0)) < math.radians(2.5),
                    timeout=30_000)
    assert f"pitch {math.degrees(pv.theta_rad[2]):+.1f}°" in pv.label.text()
    drawn = np.column_stack(pv.lines[-1].getData())  # the camera outline
    np.testing.assert_allclose(drawn, project(pose_points(pv.params, pv.theta_rad)[-1]), equal_nan=True)
    assert np.nanmax(np.abs(drawn - project(pose_points(pv.params, np.zeros(3))[-1]))) > 1e-3  # not at rest
    w.stop_button.click()
    qtbot.waitUntil(lambda: session.last_status is not None and session.last_status.mode == "IDLE"
                    and not session.last_status.motors_on, timeout=30_000)
    # the panel follows the device's status, which reaches the GUI thread after the session
    # has it (a loaded run once looked between the two)
    qtbot.waitUntil(lambda: sp.mode == "IDLE", timeout=30_000)


@pytest.mark.slow
def test_sim_panel_reaches_the_device(qtbot, sim_window):
    session, w = sim_window
    panel = w.sim_panel
    assert panel is not None and "Simulator" in w.docks
    dev = device(session)
    panel.mass_spin.setValue(0.5)
    qtbot.waitUntil(lambda: dev.sim.params.payload is not None
                    and dev.sim.params.payload["mass_kg"] == 0.5, timeout=30_000)
    panel.noise_spin.setValue(0.0)
    qtbot.waitUntil(lambda: dev.sim.noise_scale == 0.0, timeout=30_000)
    panel.speed_spin.setValue(2.0)
    qtbot.waitUntil(lambda: session.client.transport.runner.speed == 2.0, timeout=30_000)
    panel.amp_spins["ROLL"].setValue(5.0)
    qtbot.waitUntil(lambda: dev.base_moving(), timeout=30_000)
    panel.stop_base()
    qtbot.waitUntil(lambda: not dev.base_moving(), timeout=30_000)
    assert not any("error" in m.lower() for m in w.messages), w.messages
    assert w.pose_view is not None  # (test_sim_end_to_end checks that it draws the joints)


def test_rejection_reason_is_one_line(qtbot):
    # the model reason is free text from the device or the client; it must stay one line
    s = Session("x", opener=lambda: FakeClient(rate_hz=0))
    try:
        s.connect()
        s.set_gain(KEY, Gain(-1.0, 0.0))
        s.wait_idle(30)
        assert "\n" not in s.gains.entry(KEY).reason
    finally:
        s.close()


def test_last_link_is_offered_in_the_picker(qtbot, fake_session):
    s = Settings()
    s.set("last_link", "uart:/dev/ttyACM7")
    s.save()
    w = MainWindow(fake_session, Settings(), redraw_ms=0)
    qtbot.addWidget(w)
    box = w.connection_bar.link_box
    assert "uart:/dev/ttyACM7" in [box.itemText(i) for i in range(box.count())]
    assert box.currentText() == "fake"  # offered, not chosen


@pytest.mark.slow
def test_sim_hold_pad_moves_and_stops(qtbot, sim_window):
    session, w = sim_window
    sp = w.setpoint_panel
    assert sp._resend.interval() == 25  # speed 4: re-sent every 0.1 s of device time
    sp.mode_box.setCurrentText("JVEL")
    start = session.store.snapshot().channel("theta_rad.YAW")[1][-1]
    sp.pad.speed.setValue(60.0)
    sp.pad.press((0, +1))
    qtbot.waitUntil(lambda: session.store.snapshot().channel("theta_rad.YAW")[1][-1] > start + math.radians(20),
                    timeout=30_000)
    sp.pad.release((0, +1))

    def still():  # the reference holds and the joint no longer moves (encoder rates are too noisy)
        snap = session.store.snapshot()
        ref = snap.channel("theta_ref_rad.YAW")[1][-100:]
        theta = snap.channel("theta_rad.YAW")[1][-100:]
        return (ref.size == 100 and np.ptp(ref) < math.radians(0.5)
                and abs(theta[-1] - theta[0]) < math.radians(1.0))
    qtbot.waitUntil(still, timeout=30_000)
    assert [c for c in sp.sent if c[0] == "SP"][-1][2] == (0.0, 0.0, 0.0)


def test_window_on_a_connected_limited_client_greys_what_it_lacks(qtbot):
    caps = {"JPOS": "joint setpoints are not in MAVLink gimbal v2", "FLASH": "no flash", "TRATE": "fixed rate",
            "CAL": None, "GAINS": None}
    session = Session("mavlink:fake", opener=lambda: FakeClient(rate_hz=0, caps=caps))
    try:
        session.connect()
        assert session.wait_idle(30)
        w = MainWindow(session, None, redraw_ms=0)
        qtbot.addWidget(w)
        assert not w.gains_panel.save_flash_button.isEnabled()
        assert w.gains_panel.save_flash_button.toolTip() == "no flash"
        assert not w.connection_bar.trate_box.isEnabled()
        assert not w.setpoint_panel.mode_box.model().item(1).isEnabled()
        assert w.setpoint_panel.mode_box.model().item(4).isEnabled()  # RATE is offered
    finally:
        session.close()


@pytest.mark.slow
def test_window_over_mavlink_greys_joint_modes_and_edits_gains(qtbot, mavlink_gimbal):
    """The same window on a MAVLink gimbal (the simulated one behind a UDP port)."""
    port, device, _server = mavlink_gimbal
    session = Session(f"mavlink:udpout:127.0.0.1:{port}")
    w = MainWindow(session, None, redraw_ms=50)
    qtbot.addWidget(w)
    try:
        session.connect()
        qtbot.waitUntil(lambda: session.state == "connected", timeout=30_000)
        qtbot.waitUntil(lambda: w.gains_panel.cell_state(KEY) is GainState.CONFIRMED, timeout=30_000)
        modes = w.setpoint_panel.mode_box.model()
        assert not modes.item(1).isEnabled() and "MAVLink" in modes.item(1).toolTip()  # JPOS
        assert modes.item(3).isEnabled()  # ATT
        assert w.sim_panel is None and "protocol v2" in w.firmware_label.text()
        old = session.gains.entry(KEY).confirmed.K
        w.gains_panel.table.item(w.gains_panel._row[KEY], TERMS.index("K")).setText(f"{old + 1:g}")
        qtbot.waitUntil(lambda: session.gains.entry(KEY).state is GainState.CONFIRMED
                        and session.gains.entry(KEY).confirmed.K == old + 1, timeout=30_000)
        qtbot.waitUntil(lambda: len(session.store.telemetry) > 20, timeout=30_000)
        w.setpoint_panel.mode_box.setCurrentText("ATT")
        qtbot.waitUntil(lambda: device.firmware.mode == "ATT", timeout=30_000)
        w.stop_button.click()
        qtbot.waitUntil(lambda: device.firmware.mode == "IDLE", timeout=30_000)
    finally:
        w.close()
