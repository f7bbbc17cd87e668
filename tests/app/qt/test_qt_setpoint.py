"""SetpointPanel on a Session over the fake client."""

import math

import pytest
from PySide6.QtCore import Qt

from app.core.telemetry_store import TelemetryStore
from app.qt.setpoint_panel import SetpointPanel
from protocol.types import TelemetrySample

pytestmark = pytest.mark.gui


@pytest.fixture
def panel(qtbot, fake_session):
    p = SetpointPanel(fake_session, fake_session.store)
    qtbot.addWidget(p)
    return fake_session, p


def sps(session):
    return [c for c in session.fake.commands if c[0] == "SP"]


def test_mode_change_sends_mode(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("JVEL")
    qtbot.waitUntil(lambda: session.fake.mode == "JVEL", timeout=30_000)
    assert p.unit_labels[0].text() == "deg/s" and p.pad.isEnabled()
    p.mode_box.setCurrentText("DUTY")
    assert p.unit_labels[2].text() == "‰" and not p.pad.isEnabled()
    assert p.spins[0].maximum() == 1000.0


def test_jpos_values_go_out_in_rad(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("JPOS")
    p.set_values_display((10.0, -5.0, 20.0))
    assert p.sliders[2].value() == 200
    p.send_button.click()
    qtbot.waitUntil(lambda: len(sps(session)) == 1, timeout=30_000)
    _, mode, vals = sps(session)[0]
    assert mode == "JPOS"
    assert vals == pytest.approx(tuple(math.radians(v) for v in (10.0, -5.0, 20.0)))


def test_jpos_starts_from_the_present_pose(qtbot, panel):
    session, p = panel
    session.store.append_telemetry(TelemetrySample(5, (0.1, 0.0, -0.2), (0, 0, 0), (0, 0, 0), (0, 0, 0),
                                                   (0, 0, 0)))
    p.mode_box.setCurrentText("JPOS")
    assert p.values_display() == pytest.approx((round(math.degrees(0.1), 1), 0.0,
                                                round(math.degrees(-0.2), 1)))


def test_slider_moves_spin_box(panel):
    _, p = panel
    p.mode_box.setCurrentText("ATT")
    p.sliders[1].setValue(-123)
    assert p.spins[1].value() == pytest.approx(-12.3)


def test_hold_pad_resends_while_held_and_stops_on_release(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("RATE")
    p.pad.speed.setValue(45.0)
    p.pad.buttons[(2, +1)].pressed.emit()
    qtbot.waitUntil(lambda: len(sps(session)) >= 3, timeout=30_000)  # re-sent every 100 ms
    assert all(c[1] == "RATE" and c[2] == pytest.approx((0.0, 0.0, math.radians(45.0)))
               for c in sps(session))
    p.pad.buttons[(2, +1)].released.emit()
    qtbot.waitUntil(lambda: session.fake.setpoint == (0.0, 0.0, 0.0), timeout=30_000)
    n = len(sps(session))
    qtbot.wait(300)
    session.wait_idle(30)
    assert len(sps(session)) == n  # nothing more after release


def test_arrow_keys_drive_the_pad(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("JVEL")
    p.show()
    p.pad.setFocus()
    qtbot.keyPress(p.pad, Qt.Key.Key_Left)
    assert p.pad.held == {(0, -1)}
    qtbot.waitUntil(lambda: session.fake.setpoint is not None and session.fake.setpoint[0] < 0, timeout=30_000)
    qtbot.keyRelease(p.pad, Qt.Key.Key_Left)
    qtbot.waitUntil(lambda: session.fake.setpoint == (0.0, 0.0, 0.0), timeout=30_000)


def test_pad_does_nothing_outside_rate_modes(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("JPOS")
    p.pad.press((0, 1))
    session.wait_idle(30)
    assert sps(session) == []


def test_stopped_shows_idle_without_sending(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("RATE")
    p.pad.press((0, 1))
    p.stopped()
    assert p.mode == "IDLE" and not p.pad.held and not p._resend.isActive()


def test_capabilities_disable_modes(qtbot):  # qtbot: a QApplication exists whatever the test order
    store = TelemetryStore(10)

    class NoSession:
        def set_mode(self, mode):
            pass
    p = SetpointPanel(NoSession(), store)
    qtbot.addWidget(p)
    p.apply_capabilities({"JPOS": "joint setpoints are not in MAVLink gimbal v2"})
    item = p.mode_box.model().item(1)
    assert not item.isEnabled() and "MAVLink" in item.toolTip()


def test_calibrate_button(qtbot, panel):
    session, p = panel
    calls = []
    session.fake.calibrate = lambda: calls.append("CAL")
    p.cal_button.click()
    qtbot.waitUntil(lambda: calls == ["CAL"], timeout=30_000)
    p.apply_capabilities({"CAL": "not over MAVLink"})
    assert not p.cal_button.isEnabled() and p.cal_button.toolTip() == "not over MAVLink"


# -- the mode box follows the device ---------------------------------------------------------------

def modes_sent(session):
    session.wait_idle(30)
    return [c for c in session.fake.commands if c[0] == "MODE"]


def test_box_follows_a_mode_changed_elsewhere_without_sending(qtbot, panel):
    session, p = panel
    session.store.append_telemetry(TelemetrySample(5, (0.0, 0.0, 0.0), (0, 0, 0), (0, 0, 0),
                                                   (0.05, -0.1, 0.2), (0, 0, 0)))
    p.show_device_mode("IDLE", False)
    assert p.mode == "IDLE"
    p.show_device_mode("ATT", True)  # e.g. a Tests-dock stabilise run switched the device
    assert p.mode == "ATT" and p.unit_labels[0].text() == "deg" and p.spins[0].isEnabled()
    # the values start from the present attitude, so a Send holds still
    assert p.values_display() == pytest.approx((round(math.degrees(0.05), 1), round(math.degrees(-0.1), 1),
                                                round(math.degrees(0.2), 1)))
    assert "ATT, motors on" in p.device_mode.text()
    p.show_device_mode("IDLE", False)  # a STOP from the CLI or another client
    assert p.mode == "IDLE" and not p.spins[0].isEnabled()
    assert p.sent == [] and modes_sent(session) == [] and sps(session) == []  # no feedback loop


def test_box_shows_the_device_mode_found_at_connect(panel):
    session, p = panel
    p.show_device_mode("JPOS", True)  # the first status: the device was left in JPOS
    assert p.mode == "JPOS" and modes_sent(session) == []


def test_a_status_older_than_a_choice_does_not_undo_it(qtbot, panel):
    session, p = panel
    p.show_device_mode("IDLE", False)
    p.mode_box.setCurrentText("JPOS")
    p.show_device_mode("IDLE", False)  # sent before MODE JPOS reached the device
    assert p.mode == "JPOS"
    p.mode_box.setCurrentText("RATE")  # a second choice while the first is still on its way
    p.show_device_mode("JPOS", True)
    assert p.mode == "RATE"
    p.show_device_mode("RATE", True)
    assert p.mode == "RATE"
    assert p.sent == [("MODE", "JPOS"), ("MODE", "RATE")]  # each asked for once, nothing re-sent
    assert modes_sent(session)[-1] == ("MODE", "RATE")


def test_a_choice_the_device_never_took_gives_way(panel):
    session, p = panel
    p.show_device_mode("IDLE", False)
    p.mode_box.setCurrentText("DUTY")
    p.show_device_mode("IDLE", False)
    p.show_device_mode("IDLE", False)
    assert p.mode == "DUTY"  # the device may still be on its way there
    p.show_device_mode("IDLE", False)  # DISAGREE_STATUSES statuses: it refused
    assert p.mode == "IDLE"
    assert [c[1] for c in modes_sent(session)] == ["DUTY"]


def test_device_leaving_a_rate_mode_stops_the_held_pad(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("RATE")
    p.show_device_mode("RATE", True)
    p.pad.press((0, 1))
    assert p._resend.isActive()
    p.show_device_mode("IDLE", False)  # stopped from elsewhere while a key is held
    assert p.mode == "IDLE" and not p.pad.held and not p._resend.isActive()
    session.wait_idle(30)
    n = len(sps(session))
    qtbot.wait(250)  # two re-send periods
    session.wait_idle(30)
    assert len(sps(session)) == n  # no more RATE setpoints after the device went IDLE


# -- on the simulated gimbal: a Tests-dock run moves the box ------------------------------------------

STABILISE = """
[[test]]
name = "stabilise roll 5 deg 2 Hz"
kind = "stabilise"
axis = "roll"
amplitude_deg = 5
freq_hz = 2
pre_s = 0.2
settle_s = 0.8
duration_s = 1.5
"""


def test_a_tests_dock_stabilise_run_shows_att_in_the_box(qtbot, tmp_path, monkeypatch):
    from app.core.session import Session
    from app.core.settings import Settings
    from app.qt.main_window import MainWindow

    monkeypatch.setenv("KARDAN_DATA_DIR", str(tmp_path / "data"))
    session = Session("sim", telemetry_hz=50)
    w = MainWindow(session, Settings(), redraw_ms=0)
    qtbot.addWidget(w)
    w.show()
    try:
        session.connect()
        qtbot.waitUntil(lambda: session.state == "connected", timeout=60_000)
        p = w.setpoint_panel
        assert p.mode == "IDLE"
        path = tmp_path / "stab.toml"
        path.write_text(STABILISE)
        assert w.tests_panel.load_file(path)
        assert w.tests_panel.run() is not None
        qtbot.waitUntil(lambda: w.tests_panel.outcome is not None, timeout=60_000)
        device = session.client.transport.device
        assert device.firmware.mode == "ATT"
        qtbot.waitUntil(lambda: "ATT, motors on" in p.device_mode.text(), timeout=30_000)
        assert p.mode == "ATT" and p.unit_labels[0].text() == "deg"
        assert p.sent == []  # shown, not commanded by the panel
    finally:
        w.close()
