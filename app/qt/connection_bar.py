"""Connection bar: link and baud pickers, connect/disconnect, state, rates, link budget, and on
MAVLink the gimbal's system/component ids and who has gimbal-manager control."""

from __future__ import annotations

from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QComboBox, QHBoxLayout, QLabel, QPushButton, QToolButton, QVBoxLayout, QWidget

from app.core.links import traits_of
from app.core.session import now_s

BAUDS = (115200, 230400, 460800, 921600)
TRATES_HZ = (1, 2, 4, 5, 10, 20, 25, 50, 100)  # divisors of the 100 Hz loop
STATE_COLOURS = {"connected": "#3fbf5f", "connecting": "#e0c040", "reconnecting": "#e09030",
                 "lost": "#e04040", "disconnected": "#909090"}
CONTROL_COLOURS = {True: "#3fbf5f", False: "#e09030", None: "#c0c0c0"}  # in control / someone else / unknown


def serial_ports() -> list[str]:
    """``uart:<device>`` for every serial port pyserial can see (empty when it cannot look)."""
    try:
        from serial.tools import list_ports

        return [f"uart:{p.device}" for p in sorted(list_ports.comports(), key=lambda p: p.device)]
    except Exception:  # an odd platform must not stop the window from opening
        return []


class ConnectionBar(QWidget):
    """Drives ``session.connect()/disconnect()`` and shows what the link is doing."""

    def __init__(self, session, bridge, parent: QWidget | None = None, poll_ms: int = 500) -> None:
        super().__init__(parent)
        self.session = session
        self._last = (now_s(), session.stats.rx_frames)
        self.rx_rate_hz = 0.0
        self._recent: list[str] = []
        layout = QHBoxLayout()
        layout.setContentsMargins(0, 0, 0, 0)
        counters = QHBoxLayout()
        counters.setContentsMargins(0, 0, 0, 0)
        rows = QVBoxLayout(self)
        rows.setContentsMargins(4, 2, 4, 2)
        rows.setSpacing(2)
        rows.addLayout(layout)
        rows.addLayout(counters)
        self.link_box = QComboBox()
        self.link_box.setEditable(True)
        self.link_box.setMinimumContentsLength(18)
        self.link_box.setToolTip("sim, uart:/dev/ttyUSB0, uart:socket://host:port, mavlink:udpin:0.0.0.0:14550")
        self.refresh_ports()
        self.link_box.setCurrentText(session.link)
        self.link_box.currentTextChanged.connect(self._link_edited)
        ports = QToolButton()
        ports.setText("↻")
        ports.setToolTip("Look for serial ports again")
        ports.clicked.connect(self.refresh_ports)
        self.baud_box = QComboBox()
        for b in BAUDS:
            self.baud_box.addItem(str(b), b)
        self.baud_box.setCurrentText(str(session.baud))
        self.baud_box.setToolTip("UART baud rate (uart: links only)")
        self.baud_box.currentIndexChanged.connect(self._baud_chosen)
        self.connect_button = QPushButton("Connect")
        self.connect_button.clicked.connect(self._toggle)
        self.state_label = QLabel()
        self.trate_box = QComboBox()
        for hz in TRATES_HZ:
            self.trate_box.addItem(f"{hz} Hz", hz)
        self.trate_box.setToolTip("Telemetry rate ($TRATE)")
        self.trate_box.setCurrentText(f"{session.telemetry_hz or 50} Hz")
        self.trate_box.currentIndexChanged.connect(self._trate_chosen)
        self.rx_label = QLabel()
        self.budget_label = QLabel()
        self.gimbal_label = QLabel()   # "gimbal sysid 1 compid 154" (MAVLink only)
        self.gimbal_label.setToolTip("MAVLink system and component id of the gimbal found on the link")
        self.control_label = QLabel()  # who has gimbal-manager control, live (MAVLink only)
        self.control_label.setToolTip("Gimbal-manager control (primary/secondary sysid/compid), as the gimbal "
                                      "reports it (green: this Kardan has it, orange: it has not); it changes when "
                                      "another ground station takes control")
        self.control_text: str | None = None
        self.take_control_button = QToolButton()
        self.take_control_button.setText("Take control")
        self.take_control_button.setToolTip("Become the gimbal manager's primary controller again "
                                            "(DO_GIMBAL_MANAGER_CONFIGURE)")
        self.take_control_button.clicked.connect(self.take_control)
        for w in (QLabel("Link"), self.link_box, ports, self.baud_box, self.connect_button, self.state_label,
                  QLabel("Telemetry"), self.trate_box):
            layout.addWidget(w)
        layout.addStretch(1)
        counters.addWidget(self.rx_label)
        self._budget_sep = QLabel("·")
        counters.addWidget(self._budget_sep)
        counters.addWidget(self.budget_label)
        self._gimbal_sep, self._control_sep = QLabel("·"), QLabel("·")
        for w in (self._gimbal_sep, self.gimbal_label, self._control_sep, self.control_label,
                  self.take_control_button):
            counters.addWidget(w)
        counters.addStretch(1)
        self.show_gimbal(session.device_info)
        self.show_control(session.control)
        bridge.event_received.connect(self._on_event)
        self._timer = QTimer(self)
        self._timer.timeout.connect(self.update_stats)
        if poll_ms > 0:  # 0: the caller polls update_stats itself (tests)
            self._timer.start(poll_ms)
        self._show_state(session.state, "")
        self._link_edited(session.link)
        self.update_stats()

    # -- pickers ---------------------------------------------------------------------------
    def add_recent(self, link: str | None) -> None:
        """Offer a link used before (from the settings) in the picker."""
        if link and link not in self._recent:
            self._recent.append(link)
            self.refresh_ports()

    def refresh_ports(self) -> None:
        current = self.link_box.currentText()
        self.link_box.blockSignals(True)
        self.link_box.clear()
        found = ["sim", *serial_ports()]
        self.link_box.addItems(found + [r for r in self._recent if r not in found])
        self.link_box.setCurrentText(current or self.session.link)
        self.link_box.blockSignals(False)

    def _link_edited(self, text: str) -> None:
        traits = traits_of(text)
        self.baud_box.setEnabled(traits is not None and traits.baud)

    def _baud_chosen(self) -> None:
        self.session.baud = int(self.baud_box.currentData())
        self.update_stats()

    def _trate_chosen(self) -> None:
        hz = int(self.trate_box.currentData())
        if self.session.state == "connected":
            self.session.set_telemetry_rate(hz)
        else:
            self.session.telemetry_hz = hz  # sent after the next connect
        self.update_stats()

    def _toggle(self) -> None:
        if self.session.state == "disconnected":
            link = self.link_box.currentText().strip()
            if not link:
                return
            self.session.link = link
            self.session.baud = int(self.baud_box.currentData())
            self.session.connect()
        else:
            self.session.disconnect()

    # -- display ------------------------------------------------------------------------------
    def _on_event(self, event: str, payload) -> None:
        if event == "state":
            self._show_state(*payload)
        elif event == "capabilities":
            reason = payload.get("TRATE")
            self.trate_box.setEnabled(reason is None)
            self.trate_box.setToolTip(reason or "Telemetry rate ($TRATE)")
        elif event == "device_info":
            self.show_gimbal(payload)
        elif event == "control":
            self.show_control(payload)

    def show_gimbal(self, info) -> None:
        """The gimbal's MAVLink ids from ``DeviceInfo``; hidden when it has none (UART)."""
        has_ids = info is not None and info.system_id is not None and info.component_id is not None
        signed = getattr(getattr(self.session, "client", None), "signed", False) is True  # MAVLink 2 signing
        self.gimbal_label.setText((f"gimbal sysid {info.system_id} compid {info.component_id}"
                                   + (" · signed" if signed else "")) if has_ids else "")
        self.gimbal_label.setVisible(has_ids)
        self._gimbal_sep.setVisible(has_ids)

    def show_control(self, text: str | None) -> None:
        """Who has control (the session's ``control`` text); hidden when the link has no such thing."""
        self.control_text = text
        shown = text is not None
        if shown:
            colour = CONTROL_COLOURS[self.session.in_control]
            self.control_label.setText(f"<span style='color:{colour}'>control: {_html(text)}</span>")
        else:
            self.control_label.setText("")
        self.control_label.setVisible(shown)
        self._control_sep.setVisible(shown)
        # offered while someone else (or nobody) has it; in_control is None on links without
        # gimbal-manager control (GimbalClient.in_control), so the button never shows there
        self.take_control_button.setVisible(shown and self.session.in_control is False)

    def take_control(self) -> None:
        self.session.call("take control", lambda client: client.take_control())

    def _show_state(self, state: str, detail: str) -> None:
        colour = STATE_COLOURS.get(state, "#909090")
        self.state_label.setText(f"<b style='color:{colour}'>● {state}</b>")
        self.state_label.setToolTip(detail)
        self.connect_button.setText("Connect" if state == "disconnected" else "Disconnect")
        self.link_box.setEnabled(state == "disconnected")
        if state in ("disconnected", "connecting"):  # nothing known about the next gimbal yet
            self.show_gimbal(None)
            self.show_control(None)

    def update_stats(self) -> None:
        stats = self.session.stats
        t, frames = now_s(), stats.rx_frames
        dt = t - self._last[0]
        if dt > 0.2:
            self.rx_rate_hz = (frames - self._last[1]) / dt
            self._last = (t, frames)
        self.rx_label.setText(f"rx {self.rx_rate_hz:.0f} frames/s · bad {stats.bad_frames + stats.device_rx_bad}"
                              f" · device tx drops {stats.device_tx_drop}")
        # the budget is the UART's: $T/$R sentences against baud/10 bytes/s; MAVLink frames and
        # links (UDP, a radio) are another matter, so nothing is claimed there
        traits = traits_of(self.session.link)
        uart_budget = traits is None or traits.uart_budget
        self.budget_label.setVisible(uart_budget)
        self._budget_sep.setVisible(uart_budget)
        if not uart_budget:
            self.budget_label.setText("")
            self.budget_fits = True
            return
        budget = self.session.budget()
        text = (f"budget {budget.need_bytes_s / 1000:.1f} of {budget.capacity_bytes_s / 1000:.1f} kB/s"
                f" ({100 * budget.load:.0f} %)")
        if not budget.fits:
            self.budget_label.setText(f"<b style='color:#ff5050'>⚠ {text}: telemetry does not fit, "
                                      "lower the rate or raise the baud</b>")
        else:
            self.budget_label.setText(text)
        self.budget_fits = budget.fits


def _html(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
