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
    qtbot.waitUntil(lambda: session.fake.mode == "JVEL", timeout=3000)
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
    qtbot.waitUntil(lambda: len(sps(session)) == 1, timeout=3000)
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
    qtbot.waitUntil(lambda: len(sps(session)) >= 3, timeout=3000)  # re-sent every 100 ms
    assert all(c[1] == "RATE" and c[2] == pytest.approx((0.0, 0.0, math.radians(45.0)))
               for c in sps(session))
    p.pad.buttons[(2, +1)].released.emit()
    qtbot.waitUntil(lambda: session.fake.setpoint == (0.0, 0.0, 0.0), timeout=3000)
    n = len(sps(session))
    qtbot.wait(300)
    session.wait_idle()
    assert len(sps(session)) == n  # nothing more after release


def test_arrow_keys_drive_the_pad(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("JVEL")
    p.show()
    p.pad.setFocus()
    qtbot.keyPress(p.pad, Qt.Key.Key_Left)
    assert p.pad.held == {(0, -1)}
    qtbot.waitUntil(lambda: session.fake.setpoint is not None and session.fake.setpoint[0] < 0, timeout=3000)
    qtbot.keyRelease(p.pad, Qt.Key.Key_Left)
    qtbot.waitUntil(lambda: session.fake.setpoint == (0.0, 0.0, 0.0), timeout=3000)


def test_pad_does_nothing_outside_rate_modes(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("JPOS")
    p.pad.press((0, 1))
    session.wait_idle()
    assert sps(session) == []


def test_stopped_shows_idle_without_sending(qtbot, panel):
    session, p = panel
    p.mode_box.setCurrentText("RATE")
    p.pad.press((0, 1))
    p.stopped()
    assert p.mode == "IDLE" and not p.pad.held and not p._resend.isActive()


def test_capabilities_disable_modes():
    store = TelemetryStore(10)

    class NoSession:
        def set_mode(self, mode):
            pass
    p = SetpointPanel(NoSession(), store)
    p.apply_capabilities({"JPOS": "joint setpoints are not in MAVLink gimbal v2"})
    item = p.mode_box.model().item(1)
    assert not item.isEnabled() and "MAVLink" in item.toolTip()
    p.deleteLater()


def test_calibrate_button(qtbot, panel):
    session, p = panel
    calls = []
    session.fake.calibrate = lambda: calls.append("CAL")
    p.cal_button.click()
    qtbot.waitUntil(lambda: calls == ["CAL"], timeout=3000)
    p.apply_capabilities({"CAL": "not over MAVLink"})
    assert not p.cal_button.isEnabled() and p.cal_button.toolTip() == "not over MAVLink"
