"""Fixtures of the Qt tests: isolated settings, sessions on the fake client, the window on the
lock-step simulator."""

import pytest

from app.core.session import Session
from tests.support.fake_client import FakeOpener


@pytest.fixture(autouse=True)
def _qapplication(qapp):
    """Every Qt test has its QApplication, whatever the (random) test order: a widget built
    before any exists aborts the whole interpreter."""
    return qapp


@pytest.fixture(autouse=True)
def _fresh_settings(tmp_path, monkeypatch):
    # never read or write the developer's own settings
    monkeypatch.setenv("KARDAN_CONFIG_DIR", str(tmp_path / "config"))


@pytest.fixture
def fake_session():
    """A connected Session on a FakeClient that emits telemetry only when told (``emit_ticks``)."""
    opener = FakeOpener()
    session = Session("fake", opener=opener, telemetry_hz=100)
    session.connect()
    assert session.wait_idle(30)
    session.fake = opener.clients[0]
    yield session
    session.close()


@pytest.fixture
def lockstep_window(qtbot, tmp_path, monkeypatch):
    """The main window on a connected lock-step ``sim`` session (a run grants device time
    itself), recordings under ``tmp_path``: (session, window)."""
    from app.core.settings import Settings
    from app.qt.main_window import MainWindow

    monkeypatch.setenv("KARDAN_DATA_DIR", str(tmp_path / "data"))
    session = Session("sim", telemetry_hz=50)
    w = MainWindow(session, Settings(), redraw_ms=0)
    qtbot.addWidget(w)
    w.show()
    session.connect()
    qtbot.waitUntil(lambda: session.state == "connected", timeout=60_000)
    yield session, w
    w.close()


@pytest.fixture
def mavlink_gimbal(make_mavlink_gimbal):
    """The simulated gimbal in real time behind ``udpin:127.0.0.1:<port>``: (port, device, server)."""
    return make_mavlink_gimbal(seed=3)
