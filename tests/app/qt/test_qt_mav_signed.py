"""The connection bar says when the MAVLink link is signed (issue 13 item 9)."""

import pytest

from app.core.session import Session
from app.qt.main_window import MainWindow
from tests.support.fake_client import ControlFakeClient

pytestmark = pytest.mark.gui


class SignedFakeClient(ControlFakeClient):
    signed = True


@pytest.mark.parametrize(("cls", "suffix"), [(SignedFakeClient, " · signed"), (ControlFakeClient, "")])
def test_gimbal_label_shows_signing(qtbot, cls, suffix):
    session = Session("mavlink:udpout:127.0.0.1:14560", opener=lambda: cls(rate_hz=0, control="primary: nobody"))
    try:
        session.connect()
        assert session.wait_idle(30)
        w = MainWindow(session, None, redraw_ms=0)
        qtbot.addWidget(w)
        qtbot.waitUntil(lambda: w.connection_bar.gimbal_label.text().startswith("gimbal sysid"), timeout=30_000)
        assert w.connection_bar.gimbal_label.text() == "gimbal sysid 1 compid 154" + suffix
    finally:
        session.close()
