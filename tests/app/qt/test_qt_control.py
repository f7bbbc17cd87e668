"""Who the gimbal is and who has control (MAVLink), and panels that follow the connected link."""

import pytest

from app.core.session import Session
from app.qt.connection_bar import CONTROL_COLOURS
from app.qt.main_window import MainWindow
from tests.support.fake_client import ControlFakeClient, FakeClient

pytestmark = pytest.mark.gui


def shown(widget) -> bool:
    return not widget.isHidden()


@pytest.fixture
def mav_window(qtbot):
    clients = []

    def opener():
        clients.append(ControlFakeClient(rate_hz=0))
        return clients[-1]
    session = Session("mavlink:udpin:0.0.0.0:14550", opener=opener)
    w = MainWindow(session, None, redraw_ms=0)
    qtbot.addWidget(w)
    w.show()
    session.connect()
    yield session, w, clients
    w.close()


def test_ids_and_control_are_shown_and_follow_a_handover(qtbot, mav_window):
    session, w, clients = mav_window
    bar = w.connection_bar
    qtbot.waitUntil(lambda: shown(bar.control_label), timeout=30_000)
    assert bar.gimbal_label.text() == "gimbal sysid 1 compid 154" and shown(bar.gimbal_label)
    assert not shown(bar.take_control_button)  # we have it
    assert "control: primary: 245/190 (this Kardan)" in bar.control_label.text()
    assert CONTROL_COLOURS[True] in bar.control_label.text()
    assert not any("control changed" in m for m in w.messages)  # the first holder is no change
    bar.update_stats()
    assert not shown(bar.budget_label) and bar.budget_fits  # no UART budget claimed over MAVLink
    # another ground station takes control: the label, its colour and a message follow
    clients[0].hand_over("primary: 245/191", in_control=False)
    qtbot.waitUntil(lambda: "245/191" in bar.control_label.text(), timeout=30_000)
    assert CONTROL_COLOURS[False] in bar.control_label.text()
    assert session.control == "primary: 245/191" and session.in_control is False
    qtbot.waitUntil(lambda: any("gimbal control changed: primary: 245/191" in m for m in w.messages),
                    timeout=30_000)
    assert w.statusBar().currentMessage().startswith("⚠ gimbal control changed")  # we lost it: a warning
    # taking it back: offered only now, sent through the session, the label follows the gimbal
    assert shown(bar.take_control_button)
    bar.take_control_button.click()
    qtbot.waitUntil(lambda: "245/190 (this Kardan)" in bar.control_label.text(), timeout=30_000)
    assert ("CONFIGURE",) in clients[0].commands and not shown(bar.take_control_button)
    # disconnected: nothing is known about who has control
    session.disconnect()
    qtbot.waitUntil(lambda: not shown(bar.control_label) and not shown(bar.gimbal_label), timeout=30_000)
    assert session.control is None


def test_window_on_a_connected_session_shows_the_holder(qtbot):
    session = Session("mavlink:x", opener=lambda: ControlFakeClient(rate_hz=0, control="primary: nobody"))
    try:
        session.connect()
        assert session.wait_idle(30)
        w = MainWindow(session, None, redraw_ms=0)
        qtbot.addWidget(w)
        qtbot.waitUntil(lambda: "control: primary: nobody" in w.connection_bar.control_label.text(), timeout=30_000)
        assert w.connection_bar.gimbal_label.text() == "gimbal sysid 1 compid 154"
    finally:
        session.close()


def test_uart_like_link_shows_no_ids_or_control(qtbot, fake_session):
    w = MainWindow(fake_session, None, redraw_ms=0)
    qtbot.addWidget(w)
    w.show()
    bar = w.connection_bar
    assert not shown(bar.gimbal_label) and not shown(bar.control_label)
    assert shown(bar.budget_label) and "budget" in bar.budget_label.text()
    assert fake_session.control is None


# -- the Simulator panel follows the connected link ---------------------------------------------
def connect_to(qtbot, w, link):
    bar = w.connection_bar
    if w.session.state != "disconnected":
        bar.connect_button.click()
        qtbot.waitUntil(lambda: w.session.state == "disconnected", timeout=30_000)
    bar.link_box.setCurrentText(link)
    bar.connect_button.click()
    # the window has handled the state events too (they reach it queued, after the worker's change)
    qtbot.waitUntil(lambda: w.session.state == "connected" and "● connected<" in bar.state_label.text(),
                    timeout=30_000)


def test_simulator_panel_follows_the_link_kind(qtbot):
    session = Session("sim", opener=lambda: FakeClient(rate_hz=0), speed=4.0)
    w = MainWindow(session, None, redraw_ms=0)
    qtbot.addWidget(w)
    w.show()
    try:
        connect_to(qtbot, w, "sim")
        panel = w.sim_panel
        assert panel is not None and shown(w.docks["Simulator"])
        assert w.setpoint_panel._resend.interval() == 25  # 100 ms / speed 4
        connect_to(qtbot, w, "uart:/dev/ttyFAKE0")
        assert not shown(w.docks["Simulator"]) and w.windowTitle() == "Kardan — uart:/dev/ttyFAKE0"
        assert w.setpoint_panel._resend.interval() == 100  # hardware runs in real time
        connect_to(qtbot, w, "sim")
        assert w.sim_panel is panel and shown(w.docks["Simulator"])  # the same panel, back again
        assert w.setpoint_panel._resend.interval() == 25
    finally:
        w.close()


def test_simulator_panel_appears_when_a_uart_window_switches_to_sim(qtbot):
    session = Session("uart:/dev/ttyFAKE0", opener=lambda: FakeClient(rate_hz=0))
    w = MainWindow(session, None, redraw_ms=0)
    qtbot.addWidget(w)
    w.show()
    try:
        connect_to(qtbot, w, "uart:/dev/ttyFAKE0")
        assert w.sim_panel is None and "Simulator" not in w.docks
        connect_to(qtbot, w, "sim")
        assert w.sim_panel is not None and shown(w.docks["Simulator"])
        # it is tabbed with the 3D view, like a window opened on sim
        assert w.docks["3D view"] in w.tabifiedDockWidgets(w.docks["Simulator"])
    finally:
        w.close()


# -- end to end: the simulated gimbal behind a real UDP port, a second ground station ------------
@pytest.mark.slow
@pytest.mark.timeout(90)
def test_mavlink_window_shows_a_real_handover(qtbot, mavlink_gimbal):
    from protocol.mavlink.client import open_mavlink_client

    port, _device, server = mavlink_gimbal
    session = Session(f"mavlink:udpout:127.0.0.1:{port}")
    w = MainWindow(session, None, redraw_ms=0)
    qtbot.addWidget(w)
    bar = w.connection_bar
    try:
        session.connect()
        qtbot.waitUntil(lambda: session.state == "connected", timeout=30_000)
        qtbot.waitUntil(lambda: "245/190 (this Kardan)" in bar.control_label.text(), timeout=30_000)
        assert bar.gimbal_label.text() == "gimbal sysid 1 compid 154" and server.primary == (245, 190)
        other = open_mavlink_client(f"udpout:127.0.0.1:{port}", component_id=191)  # takes control
        try:
            qtbot.waitUntil(lambda: "control: primary: 245/191" in bar.control_label.text(), timeout=30_000)
            assert CONTROL_COLOURS[False] in bar.control_label.text() and session.in_control is False
            assert any("gimbal control changed: primary: 245/191" in m for m in w.messages)
            other.release_control()
            qtbot.waitUntil(lambda: "control: primary: nobody" in bar.control_label.text(), timeout=30_000)
            bar.take_control_button.click()  # the window takes it back
            qtbot.waitUntil(lambda: server.primary == (245, 190)
                            and "245/190 (this Kardan)" in bar.control_label.text(), timeout=30_000)
        finally:
            other.close()
    finally:
        w.close()
