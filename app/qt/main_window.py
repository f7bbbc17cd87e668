"""The main window: composes the panels around one Session; no gimbal logic of its own."""

from __future__ import annotations

import base64
import logging

from PySide6.QtCore import QByteArray, Qt
from PySide6.QtGui import QKeySequence, QShortcut
from PySide6.QtWidgets import (
    QDockWidget,
    QFrame,
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QPushButton,
    QScrollArea,
    QVBoxLayout,
    QWidget,
)

from app.core.links import traits_of
from app.qt.bridge import SessionBridge
from app.qt.connection_bar import ConnectionBar
from app.qt.gains_panel import GainsPanel
from app.qt.plot_panel import PlotPanel
from app.qt.setpoint_panel import SetpointPanel

log = logging.getLogger(__name__)

STOP_STYLE = ("QPushButton{background:#c81e1e;color:white;font-weight:bold;font-size:16px;"
              "padding:6px 22px;border-radius:4px} QPushButton:pressed{background:#901010}")


class MainWindow(QMainWindow):
    """Main window on a :class:`app.core.session.Session`.

    Parameters
    ----------
    session : Session
    settings : app.core.settings.Settings, optional
        Restored now, saved on close.
    redraw_ms : int
        Plot timer period.
    """

    def __init__(self, session, settings=None, redraw_ms: int = 33) -> None:
        super().__init__()
        self.session = session
        self.settings = settings
        self.messages: list[str] = []
        self.setWindowTitle(f"Kardan — {session.link}")
        self.bridge = SessionBridge(session, self)
        self.bridge.event_received.connect(self._on_event)

        self.connection_bar = ConnectionBar(session, self.bridge)
        self.stop_button = QPushButton("STOP")
        self.stop_button.setStyleSheet(STOP_STYLE)
        self.stop_button.setToolTip("Emergency stop: motors off, mode IDLE (Esc)")
        self.stop_button.clicked.connect(self.stop)
        # Esc anywhere in the window, even while an editor has focus
        self._esc = QShortcut(QKeySequence(Qt.Key.Key_Escape), self)
        self._esc.setContext(Qt.ShortcutContext.ApplicationShortcut)
        self._esc.activated.connect(self.stop)

        self.plot_panel = PlotPanel(session.store, redraw_ms=redraw_ms)
        from app.qt.spectrum_view import attach_spectrum  # checkable live spectrum beside the time plots

        attach_spectrum(self.plot_panel)
        top = QHBoxLayout()
        top.setContentsMargins(0, 0, 0, 0)
        top.addWidget(self.connection_bar, 1)
        top.addWidget(self.stop_button)
        central = QWidget()
        column = QVBoxLayout(central)
        column.setContentsMargins(2, 2, 2, 2)
        column.addLayout(top)
        column.addWidget(self.plot_panel, 1)
        self.setCentralWidget(central)

        self.setpoint_panel = SetpointPanel(session, session.store)
        self.gains_panel = GainsPanel(session, self.bridge)
        self.docks: dict[str, QDockWidget] = {}
        self._add_dock("Setpoints", self.setpoint_panel)
        self._add_dock("Gains", self.gains_panel)
        self.sim_panel = None
        self.pose_view = None
        self._control: str | None = None  # newest control text of this connection
        self._add_optional_panels()

        self.firmware_label = QLabel("firmware: ?")
        self.statusBar().addPermanentWidget(self.firmware_label)
        # a session connected before the window opened: every panel hears what it knows
        if session.device_info is not None:
            self.bridge.event_received.emit("device_info", session.device_info)
        if session.capabilities:
            self.bridge.event_received.emit("capabilities", dict(session.capabilities))
        if session.control is not None:
            self.bridge.event_received.emit("control", session.control)
        if settings is not None:
            self.restore_settings()
            if settings.problem:
                self.show_message(settings.problem, error=True)

    def _add_dock(self, title: str, widget: QWidget, tab_with: str | None = None,
                  scroll: bool = False) -> QDockWidget:
        dock = QDockWidget(title, self)
        dock.setObjectName(f"dock-{title}")  # saveState needs stable names
        if scroll:  # a tall panel must not force the window taller than a laptop screen
            area = QScrollArea()
            area.setWidgetResizable(True)
            area.setFrameShape(QFrame.Shape.NoFrame)
            area.setWidget(widget)
            widget = area
        dock.setWidget(widget)
        dock.setFeatures(QDockWidget.DockWidgetFeature.DockWidgetMovable
                         | QDockWidget.DockWidgetFeature.DockWidgetFloatable)
        self.addDockWidget(Qt.DockWidgetArea.RightDockWidgetArea, dock)
        if tab_with is not None and tab_with in self.docks:
            self.tabifyDockWidget(self.docks[tab_with], dock)
        self.docks[title] = dock
        return dock

    def _add_optional_panels(self) -> None:
        """Panels that need a simulator, the plant's kinematics, a replay or the runs folder; the
        window works without any of them."""
        try:
            from app.qt.pose_view import PoseView

            self.pose_view = PoseView(self.session.store)
            self._add_dock("3D view", self.pose_view)
        except ImportError as exc:  # plant.kinematics not there: the rest of the window works
            log.info("3D view unavailable: %s", exc)
        self._follow_link_kind()
        self.replay_panel = None
        self.runs_panel = None
        try:
            from app.qt.replay_panel import ReplayPanel

            if ReplayPanel.applies_to(self.session.link):
                self.replay_panel = ReplayPanel(self.session)
                # a seek jumps device time: old samples would fold the plots
                self.replay_panel.seeked.connect(lambda _t: self.session.store.clear())
                self._add_dock("Replay", self.replay_panel, tab_with="Setpoints", scroll=True)
        except ImportError as exc:
            log.info("replay panel unavailable: %s", exc)
        try:
            from app.qt.runs_panel import RunsPanel

            self.runs_panel = RunsPanel()
            self._add_dock("Runs", self.runs_panel, tab_with="Gains", scroll=True)
        except (ImportError, OSError) as exc:
            log.info("runs panel unavailable: %s", exc)
        traits = traits_of(self.session.link)
        self.tune_panel = self.loop_panel = None
        if traits is None or not traits.replay:  # a recording cannot be tuned
            from app.qt.tune_panel import TunePanel

            self.tune_panel = TunePanel(self.session, runs_panel=self.runs_panel,
                                        locked=[self.setpoint_panel, self.gains_panel])
            self._add_dock("Tune", self.tune_panel, tab_with="Gains", scroll=True)
            from app.qt.loop_panel import LoopPanel

            self.loop_panel = LoopPanel(self.session, locked=[self.setpoint_panel, self.gains_panel])
            self._add_dock("Loop", self.loop_panel, tab_with="Gains")
        self.tests_panel = None
        try:
            from app.qt.tests_panel import TestsPanel

            self.tests_panel = TestsPanel(self.session, self.bridge, runs_panel=self.runs_panel,
                                          locked=[self.setpoint_panel, self.gains_panel])
            self._add_dock("Tests", self.tests_panel, tab_with="Gains", scroll=True)
        except (ImportError, OSError) as exc:
            log.info("tests panel unavailable: %s", exc)
        self.docks["Gains"].raise_()
        if self.replay_panel is not None:
            self.docks["Replay"].raise_()
        if "3D view" in self.docks:
            self.docks["3D view"].raise_()
        order = [d for d in ("Setpoints", "Gains", "3D view") if d in self.docks]
        sizes = {"Setpoints": 200, "Gains": 400, "3D view": 200}
        self.resizeDocks([self.docks[d] for d in order], [sizes[d] for d in order], Qt.Orientation.Vertical)
        self.resizeDocks([self.docks["Gains"]], [480], Qt.Orientation.Horizontal)

    def _follow_link_kind(self) -> None:
        """The Simulator panel only while the link is the built-in ``sim`` (its knobs reach
        into the in-process device); made on first need, hidden on any other link."""
        traits = traits_of(self.session.link)
        on_sim = traits is not None and traits.simulator
        if on_sim and self.sim_panel is None:
            try:
                from app.qt.sim_panel import SimPanel

                self.sim_panel = SimPanel(self.session, self.bridge)
                self.sim_panel.speed_changed.connect(self.setpoint_panel.set_time_scale)
                self._add_dock("Simulator", self.sim_panel, tab_with="3D view", scroll=True)
            except ImportError as exc:
                log.info("simulator panel unavailable: %s", exc)
        if self.sim_panel is not None:
            self.docks["Simulator"].setVisible(on_sim)
        self.setpoint_panel.set_time_scale(self.sim_panel.speed_spin.value()
                                           if on_sim and self.sim_panel is not None else 1.0)

    # -- actions -----------------------------------------------------------------------
    def stop(self) -> None:
        self.session.stop()
        self.setpoint_panel.stopped()
        self.show_message("STOP sent")

    def show_message(self, text: str, error: bool = False) -> None:
        """One line in the status bar (kept 10 s; errors also logged)."""
        self.messages.append(text)
        if error:
            log.warning(text)
        self.statusBar().showMessage(("⚠ " if error else "") + text, 10_000)

    def _on_event(self, event: str, payload) -> None:
        if event == "error":
            self.show_message(payload, error=True)
        elif event == "device_info":
            self.firmware_label.setText(f"firmware {payload.firmware_id} · protocol v{payload.protocol_version}")
        elif event == "control":
            previous, self._control = self._control, payload
            if previous is not None and payload != previous:  # it changed hands while connected
                self.show_message(f"gimbal control changed: {payload}", error=self.session.in_control is False)
        elif event == "state":
            state, detail = payload
            if state in ("connecting", "disconnected"):
                self._control = None
            if state == "connecting":  # the link picked in the bar: title and panels follow it
                self.setWindowTitle(f"Kardan — {self.session.link}")
                self._follow_link_kind()
            if state == "connected":
                self.show_message(f"connected to {self.session.link}{self._driving_hint()}")
            elif state in ("lost", "reconnecting"):
                self.show_message(f"link {state}: {detail}", error=state == "lost")
        elif event == "capabilities":
            self.setpoint_panel.apply_capabilities(payload)
        elif event == "status":
            self.setpoint_panel.show_device_mode(payload.mode, payload.motors_on)

    def _driving_hint(self) -> str:
        traits = traits_of(self.session.link)
        if traits is not None and traits.replay:
            return ""
        caps = self.session.capabilities
        mode = next((m for m in ("JPOS", "ATT") if caps.get(m) is None), None)
        if mode is None:
            return ""
        return f": pick a mode (e.g. {mode}) and move a slider; STOP or Esc stops the motors"

    # -- settings ------------------------------------------------------------------------
    def restore_settings(self) -> None:
        s = self.settings
        try:
            geometry = s.get("window_geometry")
            if geometry:
                self.restoreGeometry(QByteArray(base64.b64decode(geometry)))
            else:
                self.resize_to_screen()
            state = s.get("window_state")
            if state:
                self.restoreState(QByteArray(base64.b64decode(state)))
            self.plot_panel.restore_state(s.get("plots", {}))
            self.connection_bar.add_recent(s.get("last_link"))
        except (ValueError, TypeError) as exc:
            self.show_message(f"some settings were ignored: {exc}", error=True)

    def resize_to_screen(self, width: int = 1500, height: int = 880) -> None:
        """The default size, shrunk to the screen's free area (a laptop must see STOP)."""
        screen = self.screen()
        if screen is not None:
            free = screen.availableGeometry()
            width, height = min(width, free.width() - 20), min(height, free.height() - 40)
        self.resize(width, height)

    def save_settings(self) -> None:
        s = self.settings
        if s is None:
            return
        s.set("window_geometry", base64.b64encode(bytes(self.saveGeometry())).decode())
        s.set("window_state", base64.b64encode(bytes(self.saveState())).decode())
        s.set("last_link", self.session.link)
        s.set("baud", self.session.baud)
        if self.session.telemetry_hz is not None:
            s.set("telemetry_hz", self.session.telemetry_hz)
        s.set("plots", self.plot_panel.save_state())
        try:
            s.save()
        except OSError as exc:
            log.warning("cannot save settings: %s", exc)

    def closeEvent(self, event) -> None:  # noqa: N802 (Qt override)
        self.save_settings()
        self.bridge.detach()
        self.session.close()
        super().closeEvent(event)
